"""Mesh pictures: what is drawn, what is shaded, and the CLI's --png."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fem_adapt.cli import main
from fem_adapt.errors import InvalidProblemError
from fem_adapt.io import MeshWriteError
from fem_adapt.meshes import grid
from fem_adapt.plot import mesh_png, plot_mesh, refined_window, y_faces
from fem_adapt.stable import refine_stable

DATA = Path(__file__).parent / "data"


def _refined():
    mesh = grid(12, 12)
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    return refine_stable(mesh, np.flatnonzero(np.hypot(*(mid - 0.5)) < 0.25), c=1.0)


def _orange_pixels(path: Path) -> int:
    import matplotlib.image as mpimg

    rgb = mpimg.imread(path)[:, :, :3]
    # tab:orange at alpha 0.6 over white: red high, green mid, blue low.
    return int(np.count_nonzero((rgb[..., 0] > 0.9) & (rgb[..., 2] < 0.6) & (rgb[..., 1] < 0.85)))


def test_plot_mesh_shades_the_y_faces(tmp_path):
    out = _refined()
    shade = y_faces(out)
    assert 0 < shade.sum() < shade.size
    assert np.array_equal(shade, out.refined.y_region >= 0)
    plot_mesh(out.mesh, tmp_path / "shaded.png", shade=shade)
    plot_mesh(out.mesh, tmp_path / "plain.png")
    assert (tmp_path / "shaded.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert _orange_pixels(tmp_path / "shaded.png") > 1000
    assert _orange_pixels(tmp_path / "plain.png") == 0
    assert [p.name for p in tmp_path.iterdir()] != [] and not list(tmp_path.glob(".*part"))


def test_plot_mesh_draws_each_edge_once_and_only_those_in_the_window():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mesh = grid(10, 10)
    fig, ax = plt.subplots()
    plot_mesh(mesh, ax=ax)
    (lines,) = ax.collections
    assert len(lines.get_segments()) == mesh.facets.shape[1]
    fig2, ax2 = plt.subplots()
    plot_mesh(mesh, ax=ax2, window=(0.0, 0.25, 0.0, 0.25))
    seg = np.array(ax2.collections[-1].get_segments())  # (E, 2, 2)
    assert 0 < len(seg) < mesh.facets.shape[1] / 4
    assert np.all(seg.min(axis=1) <= 0.25 + 1e-12)
    assert ax2.get_xlim() == (0.0, 0.25)
    plt.close(fig)
    plt.close(fig2)


def test_plot_mesh_names_bad_input(tmp_path):
    mesh = grid(3, 3)
    bad = [
        (dict(shade=np.ones(8, dtype=bool)), "shade must be a \\(9,\\) bool"),
        (dict(shade=np.ones(9)), "bool array"),
        (dict(window=(1, 0, 0, 1)), "xmin < xmax"),
        (dict(window=(0, 1)), "window must be"),
        (dict(window=(0, np.inf, 0, 1)), "window must be finite"),
        (dict(dpi=0), "dpi must be an integer >= 1"),
    ]
    for kwargs, message in bad:
        with pytest.raises(InvalidProblemError, match=message):
            plot_mesh(mesh, tmp_path / "x.png", **kwargs)
    with pytest.raises(InvalidProblemError, match="got tuple"):
        plot_mesh((mesh.p, mesh.t))
    with pytest.raises(InvalidProblemError, match="RefinedMesh"):
        y_faces(mesh)
    with pytest.raises(MeshWriteError, match="does not exist"):
        plot_mesh(mesh, tmp_path / "no" / "x.png")
    assert list(tmp_path.iterdir()) == []
    assert mesh_png(mesh)[:4] == b"\x89PNG"


def test_cli_refine_png(tmp_path, capsys):
    su2 = str(DATA / "n0012_113-33.su2")
    base = ["refine", su2, "--split-boundary", "1", "-c", "10", "--y-max-aspect", "2", "--quiet"]
    out, png = tmp_path / "a.vtu", tmp_path / "a.png"
    window = ["--png-window", "-0.1", "1.1", "-0.3", "0.3"]
    assert main([*base[:-1], "-o", str(out), "--png", str(png), *window]) == 0
    assert out.exists() and _orange_pixels(png) > 100
    assert f"also       {png}" in capsys.readouterr().out
    # Without a window the picture frames the refined cells, not the 1000-wide far field.
    auto = tmp_path / "auto.png"
    assert main([*base, "-o", str(tmp_path / "auto.vtu"), "--png", str(auto)]) == 0
    assert _orange_pixels(auto) > 100
    (tmp_path / "auto.vtu").unlink()
    auto.unlink()
    refused = [
        (["-o", str(tmp_path / "b.vtu"), *window], "--png-window needs --png"),
        (["-o", str(tmp_path / "b.vtu"), "--png", str(tmp_path / "b.vtu")], "would overwrite"),
        (
            [
                "-o",
                str(tmp_path / "b.vtu"),
                "--png",
                str(tmp_path / "b.png"),
                "--png-window",
                "1",
                "0",
                "0",
                "1",
            ],
            "xmin < xmax",
        ),  # fmt: skip
        (["-o", str(tmp_path / "b.vtu"), "--png", str(tmp_path / "no" / "b.png")], "not exist"),
        (["-o", str(tmp_path / "b.vtu"), "--png", str(tmp_path / "b.pdf")], "name it *.png"),
        (
            [
                "-o",
                str(tmp_path / "b.vtu"),
                "--png",
                str(tmp_path / "b.png"),
                "--three",
                "--stable",
            ],
            "--stable does not combine with --three",
        ),  # fmt: skip
    ]
    for args, message in refused:
        capsys.readouterr()
        assert main([*base, *args]) != 0
        assert message in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "a.vtu"]


def test_plot_mesh_leaves_the_matplotlib_backend_alone(tmp_path):
    """It had switched the caller's backend to Agg (inline plots in Jupyter)."""
    import matplotlib

    before = matplotlib.get_backend()
    plot_mesh(grid(3, 3), tmp_path / "a.png")
    mesh_png(grid(3, 3))
    assert matplotlib.get_backend() == before


def test_refined_window_frames_what_changed():
    """The airfoil's far field is 1000 wide; its refinement hugs a chord of 1."""
    from fem_adapt.io import read_mesh

    mesh = read_mesh(DATA / "n0012_113-33.su2")
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    near = np.flatnonzero(np.hypot(mid[0] - 0.5, mid[1]) < 0.55)
    out = refine_stable(mesh, near[:40], c=10.0)
    x0, x1, y0, y1 = refined_window(out)
    assert (x1 - x0) < 0.01 * np.ptp(mesh.p[0]) and x0 < x1 and y0 < y1
    core = out.refined
    changed = ~np.isin(np.asarray(core.template, dtype=np.int64) & 0xFF, (0, 10))
    pts = core.mesh.p[:, core.mesh.t[:, changed].ravel()]
    assert x0 <= pts[0].min() and pts[0].max() <= x1 and y0 <= pts[1].min() and pts[1].max() <= y1
    # Nothing refined (every cell a copy): the whole mesh.
    import dataclasses

    copies = dataclasses.replace(core, template=np.zeros_like(core.template))
    p = core.mesh.p
    assert refined_window(copies) == (p[0].min(), p[0].max(), p[1].min(), p[1].max())
    with pytest.raises(InvalidProblemError, match="RefinedMesh"):
        refined_window(mesh)
