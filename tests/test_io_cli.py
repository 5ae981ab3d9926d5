"""Mesh I/O through meshio and the fem-adapt command line tool, end to end."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import meshio
import numpy as np
import pytest

import fem_adapt.io as fio
from fem_adapt import InvalidMeshError, MeshReadError, quad_topology
from fem_adapt.cli import STATS_KEYS, main
from fem_adapt.io import MeshWriteError, read_mesh, stage_mesh, write_mesh
from fem_adapt.meshes import grid
from fem_adapt.validate import validate_refinement

DATA = Path(__file__).parent / "data"
STAR = DATA / "star.vtk"
AIRFOIL = DATA / "n0012_113-33.su2"


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def ccw_grid(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) points and (M, 4) counter-clockwise quads, meshio layout."""
    x, y = np.meshgrid(np.arange(nx + 1.0), np.arange(ny + 1.0), indexing="ij")
    p = np.column_stack([x.ravel(), y.ravel()])
    idx = np.arange(len(p)).reshape(nx + 1, ny + 1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    q = np.column_stack(
        [idx[i, j].ravel(), idx[i + 1, j].ravel(), idx[i + 1, j + 1].ravel(), idx[i, j + 1].ravel()]
    )
    return p, q


def pad3(p: np.ndarray, z: float | np.ndarray = 0.0) -> np.ndarray:
    return np.column_stack([p, np.broadcast_to(z, (len(p),))])


def write(path: Path, points, cells, **kwargs) -> Path:
    meshio.write(path, meshio.Mesh(points, cells, **kwargs))
    return path


def tagged_grid(path: Path, nx: int = 4, ny: int = 3) -> Path:
    """A grid with its bottom (tag 1) and top (tag 2) sides as tagged line cells."""
    p, q = ccw_grid(nx, ny)
    bottom = np.flatnonzero(p[:, 1] == 0)
    top = np.flatnonzero(p[:, 1] == ny)
    lines = np.vstack(
        [np.column_stack([bottom[:-1], bottom[1:]]), np.column_stack([top[:-1], top[1:]])]
    )
    tags = np.r_[np.full(nx, 1), np.full(nx, 2)].astype(np.int32)
    return write(
        path,
        pad3(p),
        [("quad", q), ("line", lines)],
        cell_data={"cell_tags": [np.full(len(q), 7, np.int32), tags]},
    )


def files_in(directory: Path) -> set[str]:
    return {f.name for f in directory.iterdir()}


# ---------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------


def test_read_star():
    mesh = read_mesh(STAR)
    assert mesh.t.shape == (4, 20)
    assert mesh.p.shape == (2, 31)
    assert mesh.boundaries is None
    assert set(mesh.subdomains) == {"1"}
    assert np.array_equal(mesh.subdomains["1"], np.arange(20))


def test_read_airfoil(capfd):
    mesh = read_mesh(AIRFOIL)
    assert mesh.t.shape == (4, 3584)
    assert {k: len(v) for k, v in mesh.boundaries.items()} == {
        "1": 64,
        "2": 176,
        "airfoil": 64,
        "farfield": 176,
    }
    assert np.array_equal(mesh.boundaries["1"], mesh.boundaries["airfoil"])
    # The tags are boundary facets, in skfem's numbering.
    boundary = set(mesh.boundary_facets().tolist())
    assert set(mesh.boundaries["1"].tolist()) | set(mesh.boundaries["2"].tolist()) == boundary
    assert mesh.subdomains is None  # SU2 volume cells carry tag 0: untagged
    # meshio's "tags of string type" warning is not printed.
    assert "Warning" not in capfd.readouterr().err


def test_topology_edges_are_skfem_facets():
    mesh = read_mesh(AIRFOIL)
    assert np.array_equal(quad_topology(mesh.p, mesh.t).edges, mesh.facets)


def test_read_tagged_lines_and_clockwise(tmp_path):
    path = tagged_grid(tmp_path / "g.vtu")
    mesh = read_mesh(path)
    assert sorted(mesh.boundaries) == ["1", "2"]
    assert len(mesh.boundaries["1"]) == 4
    mids = mesh.p[:, mesh.facets[:, mesh.boundaries["2"]]].mean(axis=1)
    assert np.allclose(mids[1], 3.0)
    assert list(mesh.subdomains) == ["7"]
    # The same mesh, clockwise.
    p, q = ccw_grid(2, 2)
    cw = read_mesh(write(tmp_path / "cw.vtk", pad3(p), [("quad", q[:, ::-1])]))
    assert quad_topology(cw.p, cw.t).orientation == -1


def test_read_gmsh_physical_names(tmp_path):
    p, q = ccw_grid(2, 1)
    path = tmp_path / "g.msh"
    mesh = meshio.Mesh(
        pad3(p),
        [("quad", q), ("line", np.array([[0, 2], [2, 4]]))],
        cell_data={
            "gmsh:physical": [np.array([3, 3], np.int32), np.array([5, 5], np.int32)],
            "gmsh:geometrical": [np.array([1, 1], np.int32), np.array([1, 1], np.int32)],
        },
        field_data={"inlet": np.array([5, 1]), "fluid": np.array([3, 2])},
    )
    meshio.write(path, mesh, file_format="gmsh22")
    m = read_mesh(path)
    assert sorted(m.boundaries) == ["5", "inlet"]
    assert sorted(m.subdomains) == ["3", "fluid"]
    assert len(m.boundaries["inlet"]) == 2


def test_constant_z_is_dropped_with_a_warning_unless_it_is_zero(tmp_path, caplog):
    p, q = ccw_grid(2, 2)
    with caplog.at_level(logging.WARNING, logger="fem_adapt"):
        m = read_mesh(write(tmp_path / "z.vtu", pad3(p, 5.0), [("quad", q)]))
    assert m.p.shape == (2, 9)
    # Whatever is written from it lies at z = 0: the user is told.
    assert any("lies in the plane z = 5" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="fem_adapt"):
        read_mesh(write(tmp_path / "z0.vtu", pad3(p, 0.0), [("quad", q)]))
    assert not caplog.records


def test_non_planar_mesh_is_rejected(tmp_path):
    p, q = ccw_grid(2, 2)
    z = np.zeros(len(p))
    z[4] = 0.1
    planar = r"z\.vtu: the mesh does not lie in a plane z = constant.*point 4"
    with pytest.raises(MeshReadError, match=planar):
        read_mesh(write(tmp_path / "z.vtu", pad3(p, z), [("quad", q)]))


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(MeshReadError, match="nothere.vtu: no such file"):
        read_mesh(tmp_path / "nothere.vtu")
    with pytest.raises(MeshReadError, match="is a directory"):
        read_mesh(tmp_path)
    junk = tmp_path / "junk.vtu"
    junk.write_text("this is not xml")
    with pytest.raises(MeshReadError, match="junk.vtu: meshio could not read it as vtu"):
        read_mesh(junk)
    unknown = tmp_path / "mesh.xyz"
    unknown.write_text("1 2 3")
    with pytest.raises(MeshReadError, match="unknown extension '.xyz'"):
        read_mesh(unknown)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root reads anything")
def test_permission_denied(tmp_path):
    path = tagged_grid(tmp_path / "g.vtu")
    path.chmod(0)
    with pytest.raises(MeshReadError, match="cannot read"):
        read_mesh(path)


def test_triangles_are_rejected(tmp_path):
    p, _ = ccw_grid(1, 1)
    tri = np.array([[0, 2, 3], [0, 3, 1]])
    with pytest.raises(MeshReadError, match=r"no quad cells \(found 2 triangle\)"):
        read_mesh(write(tmp_path / "t.vtu", pad3(p), [("triangle", tri)]))


def test_mixed_cells_are_rejected(tmp_path):
    p, q = ccw_grid(2, 1)
    tri = np.array([[2, 4, 5]])
    with pytest.raises(MeshReadError, match="mixed cell types: 2 quad and 1 triangle cells"):
        read_mesh(write(tmp_path / "m.vtu", pad3(p), [("quad", q), ("triangle", tri)]))


def test_quadratic_quads_are_rejected(tmp_path):
    x, y = np.meshgrid([0.0, 0.5, 1.0], [0.0, 0.5, 1.0], indexing="ij")
    p = np.column_stack([x.ravel(), y.ravel()])
    quad9 = np.array([[0, 6, 8, 2, 3, 7, 5, 1, 4]])
    with pytest.raises(MeshReadError, match="only linear quads are supported, found 1 quad9"):
        read_mesh(write(tmp_path / "q9.vtu", pad3(p), [("quad9", quad9)]))


def test_invalid_meshes_name_the_culprit(tmp_path):
    p, q = ccw_grid(2, 1)
    with pytest.raises(InvalidMeshError, match=r"u.vtu: points \[6\] are used by no quad"):
        read_mesh(write(tmp_path / "u.vtu", pad3(np.vstack([p, [9, 9]])), [("quad", q)]))
    dup = np.vstack([p, p[2]])
    q2 = q.copy()
    q2[1, 0] = 6
    with pytest.raises(InvalidMeshError, match="d.vtu: points 2 and 6 are duplicates"):
        read_mesh(write(tmp_path / "d.vtu", pad3(dup), [("quad", q2)]))
    q3 = q.copy()
    q3[1] = q3[1, ::-1]
    with pytest.raises(InvalidMeshError, match=r"i.vtu: cells \[.*\] are inverted"):
        read_mesh(write(tmp_path / "i.vtu", pad3(p), [("quad", q3)]))


def non_manifold(path: Path) -> Path:
    """Three quads sharing edge (0, 1)."""
    p = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [1, -1], [0, -1], [1, 0.5], [0, 0.5]], float)
    q = np.array([[0, 1, 2, 3], [1, 0, 5, 4], [0, 1, 6, 7]])
    return write(path, pad3(p), [("quad", q)])


def test_non_manifold_is_rejected(tmp_path):
    with pytest.raises(InvalidMeshError, match=r"nm.vtu: edges are non-manifold: edge \(0, 1\)"):
        read_mesh(non_manifold(tmp_path / "nm.vtu"))


def test_tagged_line_that_is_not_an_edge(tmp_path):
    p, q = ccw_grid(2, 2)
    path = write(
        tmp_path / "l.vtu",
        pad3(p),
        [("quad", q), ("line", np.array([[0, 3], [0, 8]]))],
        cell_data={"boundary": [np.full(4, -1, np.int32), np.array([1, 1], np.int32)]},
    )
    with pytest.raises(
        MeshReadError, match=r"line cell 1 \(points \[0, 8\], tag 1\) is not an edge"
    ):
        read_mesh(path)


# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------


def refined_airfoil():
    from fem_adapt import formulate, solve
    from fem_adapt.templates import apply_refinement

    mesh = read_mesh(AIRFOIL)
    split = mesh.boundaries["1"]
    return mesh, apply_refinement(mesh, solve(formulate(mesh, split))), split


def test_vtu_round_trip_of_a_tagged_mesh(tmp_path):
    mesh = read_mesh(AIRFOIL).with_subdomains({"front": np.arange(10)})
    path = write_mesh(tmp_path / "a.vtu", mesh)
    assert files_in(tmp_path) == {"a.vtu"}
    back = read_mesh(path)
    assert np.array_equal(back.p, mesh.p) and np.array_equal(back.t, mesh.t)
    for name in ("1", "2"):
        assert np.array_equal(back.boundaries[name], mesh.boundaries[name])
    # The name "front" had no integer: it got the next one, and travels as its alias.
    assert sorted(back.subdomains) == ["1", "front"]
    assert all(np.array_equal(v, np.arange(10)) for v in back.subdomains.values())
    for name in ("airfoil", "farfield"):  # the SU2 marker names, kept by VTU now
        assert np.array_equal(back.boundaries[name], mesh.boundaries[name])


def test_vtu_round_trip_of_a_refined_mesh(tmp_path):
    mesh, refined, split = refined_airfoil()
    path = write_mesh(tmp_path / "r.vtu", refined)
    raw = meshio.read(path)
    quads = [i for i, c in enumerate(raw.cells) if c.type == "quad"][0]
    for name in ("parent", "origin", "template", "y_region"):
        assert name in raw.cell_data, name
    assert np.array_equal(raw.cell_data["parent"][quads], refined.parent)
    param = raw.cell_data["param"][quads]
    assert param.shape == (refined.mesh.t.shape[1], 8)
    assert np.allclose(param[:, 2], refined.history.param[0, 1])  # x of corner 1
    assert np.allclose(param[:, 3], refined.history.param[1, 1])  # y of corner 1
    back = read_mesh(path)
    assert np.array_equal(back.t, refined.mesh.t)
    assert np.allclose(back.p, refined.mesh.p, rtol=0, atol=1e-15)
    assert np.array_equal(back.boundaries["1"], refined.mesh.boundaries["1"])
    assert back.subdomains is None
    validate_refinement(back, reference=mesh, mandatory_pairs=mesh.facets[:, split].T)


@pytest.mark.parametrize("ext", ["vtk", "msh", "su2", "mesh"])
def test_round_trip_other_formats(tmp_path, ext):
    mesh = read_mesh(AIRFOIL)
    back = read_mesh(write_mesh(tmp_path / f"a.{ext}", mesh))
    assert np.allclose(back.p, mesh.p, rtol=0, atol=1e-12)
    assert np.array_equal(back.t, mesh.t)
    for name in ("1", "2"):
        assert np.array_equal(back.boundaries[name], mesh.boundaries[name])
    if ext in ("msh", "su2"):  # physical / marker names survive
        assert np.array_equal(back.boundaries["airfoil"], mesh.boundaries["1"])
    assert files_in(tmp_path) == {f"a.{ext}"}


def test_xdmf_needs_h5py_or_writes_both_files(tmp_path):
    mesh = grid(2, 2)
    try:
        import h5py  # noqa: F401
    except ImportError:
        with pytest.raises(MeshWriteError, match="needs the Python package h5py"):
            write_mesh(tmp_path / "a.xdmf", mesh)
        assert files_in(tmp_path) == set()
    else:
        write_mesh(tmp_path / "a.xdmf", mesh)
        assert files_in(tmp_path) == {"a.xdmf", "a.h5"}
        assert read_mesh(tmp_path / "a.xdmf").t.shape == mesh.t.shape


@pytest.fixture
def sidecar_format():
    """A meshio format writing a main file and an .h5 sidecar, like XDMF."""

    def writer(filename, mesh):
        Path(filename).with_suffix(".h5").write_text("heavy data")
        Path(filename).write_text(f"light data -> {Path(filename).with_suffix('.h5').name}")

    meshio.register_format("fake-sidecar", [".fks"], None, {"fake-sidecar": writer})
    yield
    meshio.deregister_format("fake-sidecar")


def test_sidecar_files_are_moved_together(tmp_path, sidecar_format):
    write_mesh(tmp_path / "out.fks", grid(1, 1))
    assert files_in(tmp_path) == {"out.fks", "out.h5"}
    # The main file still names its sidecar by the final name.
    assert (tmp_path / "out.fks").read_text() == "light data -> out.h5"


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    target = tmp_path / "out.vtu"

    def broken(filename, mesh, **kwargs):
        Path(filename).write_text("half a file")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(fio.meshio, "write", broken)
    with pytest.raises(MeshWriteError, match="out.vtu: could not write vtu: disk on fire"):
        write_mesh(target, grid(2, 2))
    assert files_in(tmp_path) == set()
    # An existing file is left untouched.
    target.write_text("previous")
    with pytest.raises(MeshWriteError):
        write_mesh(target, grid(2, 2))
    assert target.read_text() == "previous"
    assert files_in(tmp_path) == {"out.vtu"}


def test_staged_write_is_invisible_until_commit(tmp_path):
    staged = stage_mesh(tmp_path / "s.vtu", grid(2, 2))
    assert not (tmp_path / "s.vtu").exists()
    assert staged.staged_path.exists()
    staged.commit()
    assert files_in(tmp_path) == {"s.vtu"}
    with stage_mesh(tmp_path / "t.vtu", grid(2, 2)):
        pass  # leaving without commit discards
    assert files_in(tmp_path) == {"s.vtu"}


def test_write_errors(tmp_path):
    mesh = grid(2, 2)
    with pytest.raises(MeshWriteError, match="nodir does not exist"):
        write_mesh(tmp_path / "nodir" / "a.vtu", mesh)
    with pytest.raises(MeshWriteError, match="unknown extension '.xyz'"):
        write_mesh(tmp_path / "a.xyz", mesh)
    with pytest.raises(MeshWriteError, match="stl format cannot store quad cells"):
        write_mesh(tmp_path / "a.stl", mesh)
    # Both had been written without an error, and could not be read back.
    with pytest.raises(MeshWriteError, match="only the points of a quad mesh to h5m"):
        write_mesh(tmp_path / "a.h5m", mesh)
    with pytest.raises(MeshWriteError, match="cannot read back the cgns"):
        write_mesh(tmp_path / "a.cgns", mesh)
    with pytest.raises(ValueError, match="must have shape"):
        write_mesh(tmp_path / "a.vtu", mesh, cell_data={"bad": np.zeros(3)})
    assert files_in(tmp_path) == set()


@pytest.mark.parametrize("ext", [".vtu", ".xdmf"])
def test_unsigned_cell_data_beside_boundary_lines(tmp_path, ext):
    """Its placeholder on the boundary lines was -1: 'out of bounds for uint8'."""
    if ext == ".xdmf":
        pytest.importorskip("h5py")
    mesh = grid(2, 2).with_boundaries({"left": lambda x: x[0] == 0})
    flags = np.array([1, 0, 255, 7], dtype=np.uint8)
    write_mesh(tmp_path / f"a{ext}", mesh, cell_data={"flags": flags})
    raw = meshio.read(tmp_path / f"a{ext}")
    quads = [i for i, block in enumerate(raw.cells) if block.type == "quad"][0]
    assert np.array_equal(np.ravel(raw.cell_data["flags"][quads]), flags)


def test_overlapping_subdomains_are_said_to_be_lost(tmp_path, caplog):
    """A cell in two subdomains keeps one tag: that had gone unsaid."""
    mesh = grid(3, 1).with_subdomains({"fluid": np.array([0, 1]), "heated": np.array([1, 2])})
    with caplog.at_level("WARNING", logger="fem_adapt"):
        write_mesh(tmp_path / "a.vtu", mesh)
    assert "cell 1 is in 'fluid' and 'heated', and keeps the second" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="fem_adapt"):
        write_mesh(tmp_path / "b.vtu", grid(3, 1).with_subdomains({"fluid": np.array([0, 1])}))
    assert "overlapping" not in caplog.text


def test_extra_cell_data(tmp_path):
    mesh = grid(2, 2)
    write_mesh(
        tmp_path / "a.vtu", mesh, cell_data={"error": np.arange(4.0), "flag": np.ones(4, bool)}
    )
    raw = meshio.read(tmp_path / "a.vtu")
    assert np.array_equal(raw.cell_data["error"][0], np.arange(4.0))
    assert np.array_equal(raw.cell_data["flag"][0], np.ones(4))


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_version(capsys):
    code, out, err = run(capsys, "--version")
    assert code == 0
    assert out.startswith("fem-adapt ") and err == ""


def test_cli_split_edges_file(tmp_path, capsys):
    src = tagged_grid(tmp_path / "in.vtu")
    mesh = read_mesh(src)
    a, b = mesh.facets[:, 0]
    c, d = mesh.facets[:, 7]
    edges = tmp_path / "edges.txt"
    edges.write_text(f"# edges to split\n{a} {b}\n\n{c},{d}   # trailing comment\n")
    out = tmp_path / "out.vtu"
    stats = tmp_path / "stats.json"
    code, stdout, err = run(
        capsys, "refine", src, "-o", out, "--split-edges", edges, "--stats-json", stats
    )
    assert (code, err) == (0, "")
    assert "faces" in stdout and "solver" in stdout and "written" in stdout
    data = json.loads(stats.read_text())
    assert set(STATS_KEYS) <= set(data)
    assert data["splits"] >= 2 and data["solver"] in ("tjoin", "milp")
    assert data["objective"] == data["splits"] + data["y"]  # c = 1
    refined = read_mesh(out)
    assert refined.t.shape[1] == data["faces"] and refined.p.shape[1] == data["vertices"]
    validate_refinement(refined, reference=mesh, mandatory_pairs=[[a, b], [c, d]], subdivision=2)
    assert sorted(refined.boundaries) == ["1", "2"]
    assert files_in(tmp_path) == {"in.vtu", "edges.txt", "out.vtu", "stats.json"}


def test_cli_star_split_where(tmp_path, capsys):
    out = tmp_path / "star.vtu"
    code, stdout, err = run(
        capsys, "refine", STAR, "-o", out, "--split-where", "np.hypot(x, y) < 0.6", "--quiet"
    )
    assert (code, stdout, err) == (0, "", "")
    star = read_mesh(STAR)
    mid = star.p[:, star.facets].mean(axis=1)
    split = np.flatnonzero(np.hypot(mid[0], mid[1]) < 0.6)
    assert split.size
    refined = read_mesh(out)
    validate_refinement(refined, reference=star, mandatory_pairs=star.facets[:, split].T)
    assert list(refined.subdomains) == ["1"]  # material tag inherited


HISTORY_WARNING = "load_state cannot continue from this file"
THIN_WARNING = "y-configurations in thin quads"


def only_history_warnings(err: str, *more: str) -> bool:
    """stderr holds the warning that the format drops the history, the warnings
    ``more``, one line each, and nothing else."""
    lines = err.splitlines()
    wanted = [HISTORY_WARNING, *more]
    return len(lines) == len(wanted) and all(any(w in line for line in lines) for w in wanted)


@pytest.mark.parametrize(
    "extra, solver",
    [([], "tjoin"), (["--naive"], "naive"), (["--solver", "milp", "--time-limit", "30"], "milp")],
)
def test_cli_airfoil_split_boundary(tmp_path, capsys, extra, solver):
    out = tmp_path / "air.su2"
    stats = tmp_path / "s.json"
    code, stdout, err = run(
        capsys,
        "refine",
        AIRFOIL,
        "-o",
        out,
        "--split-boundary",
        "1",
        "--stats-json",
        stats,
        *extra,
    )
    # Without -c the y-configurations go into the airfoil's boundary-layer quads.
    thin = () if solver == "naive" else (THIN_WARNING,)
    assert code == 0 and only_history_warnings(err, *thin), err
    data = json.loads(stats.read_text())
    assert data["solver"] == solver
    assert (data["min_angle_deg"] < 1.0) == bool(thin) and data["mandatory"] == 64
    airfoil = read_mesh(AIRFOIL)
    refined = read_mesh(out)
    assert len(refined.boundaries["airfoil"]) == 128
    validate_refinement(
        refined,
        reference=airfoil,
        mandatory_pairs=airfoil.facets[:, airfoil.boundaries["1"]].T,
        subdivision=2,
    )


def test_cli_three_and_union_of_options(tmp_path, capsys):
    src = tagged_grid(tmp_path / "in.vtu")
    out = tmp_path / "out.vtk"
    code, _, err = run(
        capsys,
        "refine",
        src,
        "-o",
        out,
        "--split-boundary",
        "2",
        "--split-where",
        "(x < 0.6) & (y == 0)",
        "--three",
        "-c",
        "0.5",
        "-v",
    )
    assert code == 0
    assert "INFO" in err  # -v logs progress
    mesh = read_mesh(src)
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    split = np.union1d(mesh.boundaries["2"], np.flatnonzero((mid[0] < 0.6) & (mid[1] == 0)))
    validate_refinement(
        read_mesh(out), reference=mesh, mandatory_pairs=mesh.facets[:, split].T, subdivision=3
    )


def bad_cases(tmp_path: Path) -> dict[str, tuple[list, str]]:
    """name -> (refine arguments without -o, expected culprit in the message)."""
    good = tagged_grid(tmp_path / "good.vtu")
    p, q = ccw_grid(2, 1)
    tri = write(tmp_path / "tri.vtu", pad3(p), [("triangle", np.array([[0, 2, 3]]))])
    mixed = write(
        tmp_path / "mixed.vtu", pad3(p), [("quad", q[:1]), ("triangle", np.array([[2, 4, 5]]))]
    )
    unused = write(tmp_path / "unused.vtu", pad3(np.vstack([p, [9, 9]])), [("quad", q)])
    dup_q = q.copy()
    dup_q[1, 0] = 6
    dup = write(tmp_path / "dup.vtu", pad3(np.vstack([p, p[2]])), [("quad", dup_q)])
    inv_q = q.copy()
    inv_q[1] = inv_q[1, ::-1]
    inverted = write(tmp_path / "inv.vtu", pad3(p), [("quad", inv_q)])
    nm = non_manifold(tmp_path / "nm.vtu")
    # The right cell split in two, the left one not: vertex 6 hangs on edge (1, 4).
    hp = np.array([[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1], [1, 0.5], [2, 0.5]], float)
    hq = np.array([[0, 1, 4, 3], [1, 2, 7, 6], [6, 7, 5, 4]])
    hanging = write(tmp_path / "hanging.vtu", pad3(hp), [("quad", hq)])
    junk = tmp_path / "junk.vtk"
    junk.write_text("# vtk DataFile Version 3.0\nnot really\nASCII\nDATASET POLYHEDRA\n")
    edges = {
        "range": "0 1\n3 999\n",
        "not_edge": "# first edge is fine\n0 1\n0 6\n",
        "malformed": "0 1\n\n1 2 3\n",
        "negative": "0 -1\n",
        "superscript": "0 1\n\u00b2 1\n",  # str.isdigit() accepts it, int() does not
        "huge": "0 1\n99999999999999999999999 1\n",  # beyond int64
        "giant": "0 " + "9" * 5000 + "\n",  # beyond Python's 4300-digit int()
    }
    files = {}
    for name, text in edges.items():
        files[name] = tmp_path / f"{name}.txt"
        files[name].write_text(text, encoding="utf-8")
    where = ["--split-where", "x > 0"]
    return {
        "missing": ([tmp_path / "missing.vtu", *where], "missing.vtu: no such file"),
        "garbage": ([files["range"], *where], "unknown extension '.txt'"),
        "junk": ([junk, *where], "junk.vtk: meshio could not read it as vtk"),
        "triangles": ([tri, *where], "tri.vtu: no quad cells (found 1 triangle)"),
        "mixed": ([mixed, *where], "mixed cell types: 1 quad and 1 triangle"),
        "non_manifold": ([nm, *where], "non-manifold: edge (0, 1) is shared by 3"),
        "hanging": ([hanging, *where], "hanging.vtu: the mesh is not conforming: vertex 6"),
        "unused": ([unused, *where], "points [6] are used by no quad"),
        "duplicate": ([dup, *where], "points 2 and 6 are duplicates"),
        "inverted": ([inverted, *where], "inverted"),
        "edge_range": ([good, "--split-edges", files["range"]], "range.txt:2: vertex index out"),
        "huge_index": ([good, "--split-edges", files["huge"]], "huge.txt:2: vertex index out"),
        "giant_index": ([good, "--split-edges", files["giant"]], "(5000 digits)"),
        "not_edge": ([good, "--split-edges", files["not_edge"]], "not_edge.txt:3: vertices [0, 6]"),
        "malformed": ([good, "--split-edges", files["malformed"]], "malformed.txt:3: expected two"),
        "negative": ([good, "--split-edges", files["negative"]], "negative.txt:1: expected two"),
        "superscript": (
            [good, "--split-edges", files["superscript"]],
            "superscript.txt:2: expected two",
        ),
        "no_edges_file": ([good, "--split-edges", tmp_path / "nope.txt"], "nope.txt: no such file"),
        "empty_s": ([good, "--split-where", "x > 1e9"], "S is empty (--split-where 'x > 1e9'"),
        "empty_file": ([good, "--split-edges", tmp_path / "good.vtu.empty"], "S is empty"),
        "no_s": ([good], "at least one of --split-edges, --split-boundary, --split-where"),
        "unknown_tag": ([good, "--split-boundary", "wall"], "'wall': unknown boundary tag; the"),
        "bad_expr": ([good, "--split-where", "x >"], "--split-where 'x >': invalid syntax"),
        "expr_name": ([good, "--split-where", "z > 0"], "name 'z' is not defined"),
        "expr_type": ([good, "--split-where", "x + 1"], "must give a bool array"),
        "bad_c": ([good, *where, "-c", "-1"], "argument -c: expected a finite number >= 0"),
        "bad_solver": ([good, *where, "--solver", "magic"], "argument --solver: invalid choice"),
        "naive_and_solver": ([good, *where, "--naive", "--solver", "milp"], "not allowed with"),
        "bad_limit": ([good, *where, "--time-limit", "0"], "argument --time-limit"),
        "bad_output": (
            [good, *where, "--stats-json", tmp_path / "no" / "s.json"],
            "does not exist",
        ),
    }


CASES = [
    "missing",
    "garbage",
    "junk",
    "triangles",
    "mixed",
    "non_manifold",
    "unused",
    "duplicate",
    "inverted",
    "hanging",
    "edge_range",
    "huge_index",
    "giant_index",
    "not_edge",
    "malformed",
    "negative",
    "superscript",
    "no_edges_file",
    "empty_s",
    "empty_file",
    "no_s",
    "unknown_tag",
    "bad_expr",
    "expr_name",
    "expr_type",
    "bad_c",
    "bad_solver",
    "naive_and_solver",
    "bad_limit",
    "bad_output",
]


@pytest.mark.parametrize("case", CASES)
def test_cli_bad_input(tmp_path, capsys, case):
    (tmp_path / "good.vtu.empty").write_text("# nothing here\n\n")
    args, culprit = bad_cases(tmp_path)[case]
    before = files_in(tmp_path)
    out = tmp_path / "out.vtu"
    stats = tmp_path / "stats.json"
    argv = ["refine", args[0], "-o", out, *args[1:]]
    if "--stats-json" not in argv:
        argv += ["--stats-json", stats]
    code, stdout, err = run(capsys, *argv)
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("fem-adapt: error: ")
    assert culprit in lines[0]
    assert stdout == ""
    # Nothing written: no output, no stats, no temporary leftovers.
    assert files_in(tmp_path) == before


def test_cli_refuses_an_unknown_output_format_before_the_solve(tmp_path, capsys, monkeypatch):
    """-o out.txt had been refused only after the refinement was solved."""
    import fem_adapt.stable

    def no_solve(*args, **kwargs):
        raise AssertionError("solved before the output format was checked")

    monkeypatch.setattr(fem_adapt.stable, "refine_stable", no_solve)
    src = tagged_grid(tmp_path / "in.vtu")
    for name in ("out.txt", "out"):
        code, _, err = run(capsys, "refine", src, "--split-where", "x > 0", "-o", tmp_path / name)
        assert code == 2 and "cannot write this file type" in err, err
    assert files_in(tmp_path) == {"in.vtu"}


def test_cli_no_command(capsys):
    code, _, err = run(capsys)
    assert code == 2
    assert err.startswith("fem-adapt: error: ") and len(err.splitlines()) == 1


def test_cli_failure_keeps_existing_output(tmp_path, capsys):
    good = tagged_grid(tmp_path / "good.vtu")
    out = tmp_path / "out.vtu"
    out.write_text("previous result")
    code, _, _ = run(capsys, "refine", good, "-o", out, "--split-where", "x > 1e9")
    assert code == 2
    assert out.read_text() == "previous result"


def test_cli_internal_error(tmp_path, capsys, monkeypatch):
    import fem_adapt.templates

    def boom(*args, **kwargs):
        raise RuntimeError("template table corrupted")

    monkeypatch.setattr(fem_adapt.templates, "apply_refinement", boom)
    good = tagged_grid(tmp_path / "good.vtu")
    code, _, err = run(capsys, "refine", good, "-o", tmp_path / "o.vtu", "--split-boundary", "1")
    assert code == 1
    assert err.splitlines() == ["fem-adapt: internal error: RuntimeError: template table corrupted"]
    assert not (tmp_path / "o.vtu").exists()


def test_cli_invalid_refinement_is_not_written(tmp_path, capsys, monkeypatch):
    """If validation fails (a template bug), the output is not written."""
    import fem_adapt.templates

    real = fem_adapt.templates.apply_refinement

    def shifted(mesh, solution, **kwargs):
        refined = real(mesh, solution, **kwargs)
        p = refined.mesh.p
        # Slide a new vertex along the bottom side: area and boundary length are
        # unchanged, only the midpoint check notices.
        new_on_bottom = np.flatnonzero((p[1] == 0) & (np.arange(p.shape[1]) >= mesh.p.shape[1]))
        p[0, new_on_bottom[0]] += 0.1
        return refined

    monkeypatch.setattr(fem_adapt.templates, "apply_refinement", shifted)
    good = tagged_grid(tmp_path / "good.vtu")
    out = tmp_path / "o.vtu"
    code, _, err = run(capsys, "refine", good, "-o", out, "--split-boundary", "1")
    # The input was fine: a refinement failing its check is an internal error.
    assert code == 1
    assert err.startswith(
        "fem-adapt: internal error: OutputCheckFailed: the refined mesh of round 1 fails its "
        "check: mandatory edge"
    )
    assert len(err.splitlines()) == 1 and "is not split into 2 equal parts" in err
    assert not out.exists()


def test_cli_stats_commit_failure_removes_the_mesh(tmp_path, capsys, monkeypatch):
    """Output and stats are all or nothing, even if the last rename fails."""
    real = fio.StagedWrite.commit

    def commit(self):
        if self.path.suffix == ".json":
            self.discard()
            raise MeshWriteError(f"{self.path}: cannot write: disk full")
        return real(self)

    monkeypatch.setattr(fio.StagedWrite, "commit", commit)
    good = tagged_grid(tmp_path / "good.vtu")
    argv = ["refine", good, "-o", tmp_path / "o.vtu", "--split-boundary", "1"]
    code, _, err = run(capsys, *argv, "--stats-json", tmp_path / "s.json")
    assert code == 2
    assert err.splitlines() == [f"fem-adapt: error: {tmp_path / 's.json'}: cannot write: disk full"]
    assert files_in(tmp_path) == {"good.vtu"}


def gmsh_rectangle(path: Path) -> Path:
    """A recombined rectangle saved by gmsh itself, with named physical groups."""
    gmsh = pytest.importorskip("gmsh")
    gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("rectangle")
        gmsh.model.occ.addRectangle(0, 0, 0, 2, 1)
        gmsh.model.occ.synchronize()
        curves = [c for _, c in gmsh.model.getEntities(1)]
        gmsh.model.addPhysicalGroup(1, curves[:1], 11, name="inlet")
        gmsh.model.addPhysicalGroup(1, curves[1:], 12, name="walls")
        gmsh.model.addPhysicalGroup(2, [1], 5, name="fluid")
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.3)
        gmsh.option.setNumber("Mesh.RecombineAll", 1)
        gmsh.option.setNumber("Mesh.Algorithm", 8)
        gmsh.model.mesh.generate(2)
        gmsh.write(str(path))
    finally:
        gmsh.finalize()
    return path


def test_read_gmsh41_file_and_refine_a_named_boundary(tmp_path, capsys):
    path = gmsh_rectangle(tmp_path / "rect.msh")
    mesh = read_mesh(path)
    assert sorted(mesh.boundaries) == ["11", "12", "inlet", "walls"]
    assert sorted(mesh.subdomains) == ["5", "fluid"]
    assert len(mesh.subdomains["fluid"]) == mesh.t.shape[1]
    assert np.array_equal(mesh.boundaries["inlet"], mesh.boundaries["11"])
    out = tmp_path / "out.msh"
    code, _, err = run(capsys, "refine", path, "-o", out, "--split-boundary", "inlet")
    assert code == 0 and only_history_warnings(err), err
    refined = read_mesh(out)
    assert len(refined.boundaries["inlet"]) == 2 * len(mesh.boundaries["inlet"])
    assert sorted(refined.subdomains) == ["5", "fluid"]
    validate_refinement(
        refined,
        reference=mesh,
        mandatory_pairs=mesh.facets[:, mesh.boundaries["inlet"]].T,
        subdivision=2,
    )


@pytest.mark.parametrize(
    "kind", ["output is input", "stats is output", "stats is a round file", "output via ./"]
)
def test_cli_refuses_outputs_that_overwrite_the_input_or_each_other(tmp_path, capsys, kind):
    good = tagged_grid(tmp_path / "good.vtu")
    original = good.read_bytes()
    out = tmp_path / "out.vtu"
    extra = []
    if kind == "output is input":
        out = good
    elif kind == "output via ./":
        out = tmp_path / "." / "good.vtu"
    elif kind == "stats is output":
        extra = ["--stats-json", str(out)]
    else:
        extra = ["--rounds", "2", "--stats-json", str(tmp_path / "out_round2.vtu")]
    before = files_in(tmp_path)
    code, stdout, err = run(capsys, "refine", good, "-o", out, "--split-where", "x < 0.5", *extra)
    assert code == 2, err
    assert "would overwrite" in err and len(err.splitlines()) == 1
    assert stdout == ""
    assert files_in(tmp_path) == before
    assert good.read_bytes() == original


@pytest.mark.parametrize("suffix", [".msh", ".su2", ".mesh"])
def test_cli_warns_when_the_format_drops_the_refinement_history(tmp_path, capsys, suffix):
    good = tagged_grid(tmp_path / "good.vtu")
    out = tmp_path / f"out{suffix}"
    code, _, err = run(capsys, "refine", good, "-o", out, "--split-where", "x < 0.5")
    assert code == 0, err
    assert out.exists()
    assert "WARNING" in err and "load_state cannot continue from this file" in err
    # A format that keeps it says nothing.
    code, _, err = run(capsys, "refine", good, "-o", tmp_path / "o.vtu", "--split-where", "x < 0.5")
    assert code == 0 and "WARNING" not in err


def test_cli_warns_when_y_configurations_make_thin_quads_degenerate(tmp_path, capsys):
    """The airfoil's boundary-layer quads are thin: a y there leaves corners of
    hundredths of a degree. refine says so; a larger c avoids them."""
    out = tmp_path / "air.vtu"
    code, _, err = run(capsys, "refine", AIRFOIL, "-o", out, "--split-boundary", "1", "-c", "10")
    assert code == 0
    assert THIN_WARNING in err and "input's smallest is 53.9 deg" in err
    code, _, err = run(capsys, "refine", AIRFOIL, "-o", out, "--split-boundary", "1", "-c", "100")
    assert code == 0 and err == ""


@pytest.mark.parametrize("kind", ["a directory", "under a file"])
def test_cli_output_path_that_cannot_be_a_file(tmp_path, capsys, kind):
    good = tagged_grid(tmp_path / "good.vtu")
    if kind == "a directory":
        (tmp_path / "adir").mkdir()
        out, expected = tmp_path / "adir", "it is a directory, expected a file name"
    else:
        (tmp_path / "afile").write_text("x")
        out, expected = tmp_path / "afile" / "x.vtu", "afile is not a directory"
    code, _, err = run(capsys, "refine", good, "-o", out, "--split-where", "x < 0.5")
    assert code == 2 and expected in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_cli_time_limit_must_be_positive_with_one_message(tmp_path, capsys, value):
    good = tagged_grid(tmp_path / "good.vtu")
    argv = ["refine", good, "-o", tmp_path / "o.vtu", "--split-where", "x < 0.5"]
    code, _, err = run(capsys, *argv, f"--time-limit={value}")
    assert code == 2 and f"expected a finite number > 0, got '{value}'" in err, err


def test_cli_y_max_aspect_keeps_y_configurations_out_of_thin_quads(tmp_path, capsys):
    out, stats = tmp_path / "air.vtu", tmp_path / "air.json"
    argv = ["refine", AIRFOIL, "-o", out, "--split-boundary", "1", "-c", "10"]
    code, _, err = run(capsys, *argv, "--y-max-aspect", "2", "--stats-json", stats)
    assert code == 0 and err == ""
    data = json.loads(stats.read_text())
    assert data["y_max_aspect"] == 2 and data["y"] > 0 and data["min_angle_deg"] > 20
    for bad in ("0.5", "0", "-1", "nan"):  # one message for all (it had named "> 0" for some)
        code, _, err = run(capsys, *argv, "--y-max-aspect", bad)
        assert code == 2 and "expected a finite number >= 1" in err


def test_reading_a_vtu_without_cells_says_so(tmp_path):
    path = tmp_path / "empty.vtu"
    meshio.write(path, meshio.Mesh(np.zeros((3, 3)), [("quad", np.zeros((0, 4), dtype=int))]))
    with pytest.raises(MeshReadError, match="empty.vtu: .*it holds no cells"):
        read_mesh(path)


def test_cli_y_max_aspect_over_stable_rounds_keeps_regions_openable(tmp_path, capsys):
    """Round 2 on: the bar leaves y-regions alone (their quads are a y's pieces;
    barring them would bar their grids too and leave no stable refinement), and
    the corners stay over 20 degrees round after round."""
    stats = tmp_path / "s.json"
    code, _, err = run(
        capsys,
        "refine",
        AIRFOIL,
        "-o",
        tmp_path / "air.vtu",
        "--split-boundary",
        "1",
        "-c",
        "10",
        "--y-max-aspect",
        "2",
        "--rounds",
        "3",
        "--stats-json",
        stats,
    )
    assert code == 0, err
    rounds = json.loads(stats.read_text())
    assert [r["formulation"] for r in rounds] == ["stable"] * 3
    assert rounds[-1]["opened"] > 0
    assert min(r["min_angle_deg"] for r in rounds) > 20


def test_sigterm_during_refine_rounds_leaves_no_stages(tmp_path):
    """kill / timeout send SIGTERM: refine --rounds had left a hidden .part
    directory per written round, each holding a whole mesh."""
    import signal
    import subprocess
    import sys
    import time

    from fem_adapt.io import write_mesh

    write_mesh(tmp_path / "g.vtu", grid(120, 120))
    cmd = [
        sys.executable,
        "-m",
        "fem_adapt.cli",
        "refine",
        "g.vtu",
        "--rounds",
        "12",
        "--split-where",
        "np.abs(np.hypot(x - 0.5, y - 0.5) - 0.3) < 0.02",
        "-o",
        "out.vtu",
        "--quiet",
    ]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".*.part")) and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert proc.poll() is None, "finished before any stage appeared: make the job longer"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "terminated" in err
    assert not list(tmp_path.glob(".*")), list(tmp_path.iterdir())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.vtu"]


@pytest.mark.parametrize("ext", ["vtu", "vtk", "xdmf"])
def test_tag_names_survive_data_formats(tmp_path, capsys, ext):
    """VTU, VTK and XDMF had kept only the integer tags: a second refine named by
    --split-boundary bottom had failed ('the input has tags 1, 2')."""
    mesh = (
        grid(4, 4)
        .with_boundaries({"bottom": lambda x: np.isclose(x[1], 0), "left": lambda x: x[0] < 1e-9})
        .with_subdomains({"core": lambda x: x[0] < 0.5})
    )
    write_mesh(tmp_path / f"in.{ext}", mesh)
    back = read_mesh(tmp_path / f"in.{ext}")
    for name in ("bottom", "left"):
        assert np.array_equal(np.sort(back.boundaries[name]), np.sort(mesh.boundaries[name]))
    assert np.array_equal(np.sort(back.subdomains["core"]), np.sort(mesh.subdomains["core"]))
    first, second = tmp_path / f"a.{ext}", tmp_path / f"b.{ext}"
    code, _, err = run(
        capsys, "refine", tmp_path / f"in.{ext}", "--split-boundary", "left", "-o", first, "--quiet"
    )
    assert code == 0, err
    code, _, err = run(
        capsys, "refine", first, "--split-boundary", "bottom", "-o", second, "--quiet"
    )
    assert code == 0, err
    assert {"bottom", "left"} <= set(read_mesh(second).boundaries)


@pytest.mark.parametrize("scheme, rounds", [("--simple", 3), ("--three", 2)])
def test_cli_later_rounds_on_bilinear_quads(tmp_path, capsys, scheme, rounds):
    """Later rounds split edges of y-children of the star mesh's bilinear quads,
    whose points lie off the straight edges; the output check expects them
    where the templates put them (it refused round 3 before)."""
    out = tmp_path / "o.vtu"
    code, _, err = run(
        capsys, "refine", STAR, "--split-where", "x>0", scheme, "--rounds", str(rounds), "-o", out
    )
    assert code == 0, err
    assert out.exists()


def test_cli_xdmf_companion_files_are_protected(tmp_path, capsys):
    """XDMF keeps its data in <stem>.h5: no other output may take that name, for an
    XDMF output or input (the JSON had overwritten the input's data)."""
    pytest.importorskip("h5py")
    out = tmp_path / "b.xdmf"
    code, _, err = run(
        capsys, "refine", STAR, "--split-where", "x>0", "-o", out,
        "--stats-json", tmp_path / "b.h5",
    )  # fmt: skip
    assert code == 2 and "would overwrite -o's b.h5" in err
    assert not out.exists() and not (tmp_path / "b.h5").exists()
    code, _, err = run(capsys, "refine", STAR, "--split-where", "x>0", "-o", out)
    assert code == 0, err
    data = (tmp_path / "b.h5").read_bytes()
    code, _, err = run(
        capsys, "refine", out, "--split-where", "x>0", "-o", tmp_path / "c.vtu",
        "--stats-json", tmp_path / "b.h5",
    )  # fmt: skip
    assert code == 2 and "would overwrite the input's" in err
    assert (tmp_path / "b.h5").read_bytes() == data


def test_cli_missing_regions_warning_is_one_log_line(tmp_path, capsys):
    """A --simple output refined with the stable default: the library's warning
    comes through the log in CLI terms, not as Python's file:line form."""
    first = tmp_path / "s.vtu"
    code, _, err = run(capsys, "refine", STAR, "--split-where", "x>0", "--simple", "-o", first)
    assert code == 0, err
    code, _, err = run(capsys, "refine", first, "--split-where", "x>0.5", "-o", tmp_path / "t.vtu")
    assert code == 0, err
    lines = [line for line in err.splitlines() if "y-configurations" in line]
    assert len(lines) == 1 and lines[0].startswith("fem-adapt: WARNING: ")
    assert "--simple or --three" in lines[0]
    assert "MissingRegionsWarning" not in err and "formulate_stable(" not in err


def test_cli_xdmf_input_data_under_another_name_is_protected(tmp_path, capsys):
    """An XDMF input whose data file is not <its stem>.h5 (renamed after writing):
    the data file it refers to counts among the input's files."""
    pytest.importorskip("h5py")
    data = tmp_path / "data.xdmf"
    code, _, err = run(capsys, "refine", STAR, "--split-where", "x>0", "-o", data)
    assert code == 0, err
    moved = tmp_path / "in.xdmf"
    data.rename(moved)  # in.xdmf still refers to data.h5
    before = (tmp_path / "data.h5").read_bytes()
    code, _, err = run(capsys, "refine", moved, "--split-where", "x>0", "-o", data)
    assert code == 2 and "would overwrite the input's" in err and "data.h5" in err
    assert (tmp_path / "data.h5").read_bytes() == before


def _far_mesh(path, base, size: float, offset: float = 1e6):
    """``base`` (a unit-square mesh) scaled to cells of ``size`` and moved by ``offset``."""
    n = round(np.sqrt(base.t.shape[1]))
    p = base.p * (size * n) + offset
    points = np.vstack([p, np.zeros((1, p.shape[1]))]).T
    meshio.write(path, meshio.Mesh(points, [("quad", base.t.T)]))
    return f"x < {offset + size * n / 2!r}"


def test_cli_rounds_stop_clearly_where_cells_get_too_thin_for_their_coordinates(tmp_path, capsys):
    from fem_adapt.meshes import jittered_grid

    out = tmp_path / "out.vtu"
    # Cells of 1e-14 of their coordinates: the templates' output came out with
    # degenerate children (an internal error, exit 1, before this check).
    src = tmp_path / "thin.vtu"
    where = _far_mesh(src, jittered_grid(6, 6, seed=2), 1e-8)
    code, _, err = run(capsys, "refine", src, "--split-where", where, "-o", out, "--rounds", "4")
    assert code == 2 and f"{src}: cells" in err and "too thin for their coordinates" in err
    # Cells of 1e-13: the first round's pass; its children, about a third as thick,
    # do not, and the round that would split them again says so.
    src = tmp_path / "far.vtu"
    where = _far_mesh(src, grid(6, 6), 1e-7)
    code, _, err = run(capsys, "refine", src, "--split-where", where, "-o", out, "--rounds", "4")
    assert code == 2
    assert "round 2 (the output of round 1): cells" in err and "too thin" in err
    assert not out.exists() and sorted(tmp_path.iterdir()) == [src, tmp_path / "thin.vtu"]
    code, _, err = run(capsys, "refine", src, "--split-where", where, "-o", out)
    assert code == 0 and out.exists()


def test_cli_noise_options_before_or_after_the_command(tmp_path, capsys):
    src = tagged_grid(tmp_path / "in.vtu")
    out = tmp_path / "out.vtu"
    args = [src, "--split-boundary", "1", "-o", out]
    # -v before the command had been refused ("unrecognized arguments").
    code, _, err = run(capsys, "-v", "refine", *args)
    assert code == 0 and "INFO: read" in err
    out.unlink()
    code, _, err = run(capsys, "refine", *args, "-v")
    assert code == 0 and "INFO: read" in err
    out.unlink()
    code, stdout, err = run(capsys, "--quiet", "refine", *args)
    assert code == 0 and stdout == "" and "INFO" not in err
    out.unlink()
    code, _, err = run(capsys, "-v", "refine", *args, "--quiet")
    assert code == 2 and "-v/--verbose and --quiet exclude each other" in err
    assert not out.exists()


def test_cli_output_names_ending_in_a_separator_are_refused(tmp_path, capsys):
    src = tagged_grid(tmp_path / "in.vtu")
    for flag, name in (("-o", "out.vtu/"), ("--stats-json", "s.json/"), ("--png", "p.png/")):
        given = f"{tmp_path}/{name}"  # (tmp_path / name would drop the separator)
        args = ["refine", src, "--split-boundary", "1", "-o", tmp_path / "out.vtu"]
        if flag == "-o":
            args[-1] = given
        else:
            args += [flag, given]
        code, _, err = run(capsys, *args)
        # Path() drops the separator: "out.vtu/" had silently become the file out.vtu.
        assert code == 2 and f"{flag} {given}" in err and "path separator" in err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["in.vtu"]


def test_cli_split_where_without_builtins_says_which_names_there_are(tmp_path, capsys):
    src = tagged_grid(tmp_path / "in.vtu")
    out = tmp_path / "out.vtu"
    code, _, err = run(capsys, "refine", src, "--split-where", "abs(x) < 0.5", "-o", out)
    assert code == 2 and "NameError" in err and "x, y and np only" in err and "np.abs" in err
    code, _, _ = run(capsys, "refine", src, "--split-where", "np.abs(x) < 0.5", "-o", out)
    assert code == 0


def test_a_truncated_file_is_called_malformed_not_left_to_numpy(tmp_path):
    p, q = ccw_grid(3, 3)
    good = tmp_path / "good.vtk"
    meshio.write(good, meshio.Mesh(pad3(p), [("quad", q)]), binary=False)
    lines = good.read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("POINTS"))
    # Drop one line of coordinates: the POINTS count no longer matches the data.
    (tmp_path / "cut.vtk").write_text("\n".join(lines[: at + 1] + lines[at + 2 :]) + "\n")
    with pytest.raises(MeshReadError, match=r"cut\.vtk: .*malformed or truncated \(its counts"):
        read_mesh(tmp_path / "cut.vtk")
    assert read_mesh(good).t.shape == (4, 9)
