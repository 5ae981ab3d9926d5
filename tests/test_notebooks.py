"""The notebooks are examples, so they are tests: every code cell runs, in order.

Cells are executed in one namespace (as a kernel would) without Jupyter, on
matplotlib's Agg backend; the test then checks what the notebook shows.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


def run_notebook(path: Path) -> dict:
    """Execute the code cells of ``path``; returns the namespace they leave."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = json.loads(path.read_text(encoding="utf-8"))["cells"]
    namespace: dict = {"__name__": "__notebook__"}
    for k, cell in enumerate(cells):
        if cell["cell_type"] != "code":
            continue
        source = "".join(cell["source"])
        exec(compile(source, f"{path.name}, cell {k}", "exec"), namespace)  # noqa: S102
    plt.close("all")
    return namespace


def test_every_notebook_is_listed():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == ["bracket.ipynb", "lshape.ipynb"]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_lshape_notebook_runs_and_shows_the_rates():
    from fem_adapt.adapt import convergence_rate

    ns = run_notebook(NOTEBOOKS / "lshape.ipynb")
    runs = ns["runs"]
    assert set(runs) == {"adaptive Q1", "uniform Q1", "adaptive Q1, simple", "adaptive Q2"}

    def rate(label):
        r = runs[label]
        return convergence_rate(r.column("dofs"), r.column("error"))

    # The rates the notebook prints, against the theory (issue 4's bands).
    assert rate("adaptive Q1") >= 0.45
    assert rate("adaptive Q1, simple") >= 0.45
    assert rate("uniform Q1") <= 0.36
    assert rate("adaptive Q2") >= 0.9
    # The mesh its last cell draws is refined towards the re-entrant corner: cells
    # beside it are typically 60 (stable) to a hundred (simple) times smaller than
    # cells away from it.
    mesh = runs["adaptive Q1"].mesh
    x, y = mesh.p[:, mesh.t]  # (4, M) each
    area = 0.5 * np.abs((x * np.roll(y, -1, axis=0) - np.roll(x, -1, axis=0) * y).sum(axis=0))
    dist = np.hypot(x.mean(axis=0), y.mean(axis=0))
    assert np.median(area[dist < 0.05]) < 0.03 * np.median(area[dist > 0.5])


def test_bracket_notebook_runs_and_shows_the_rates():
    from fem_adapt.adapt import convergence_rate

    ns = run_notebook(NOTEBOOKS / "bracket.ipynb")
    runs = ns["runs"]
    assert set(runs) == {"stable", "simple", "uniform"}

    def rate(label):
        r = runs[label]
        return convergence_rate(r.column("dofs"), r.column("estimate"))

    # What the notebook prints: the stable loop near the optimal 0.5, uniform
    # refinement held back by the corner (about l / 2 asymptotically, l = 0.5445).
    assert rate("stable") >= 0.44
    assert rate("uniform") <= 0.38
    assert rate("stable") > rate("simple")
    # The zoomed pictures show the corner cells.
    for ax in ns["axs"]:
        assert ax.get_xlim() == (-0.25, 0.25) and len(ax.collections[-1].get_segments()) > 100
    assert all(r["min_angle_deg"] >= 44.99 for r in runs["stable"].rows)
