"""The L-bracket case: elasticity through the adaptive loop, checked by statics."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from skfem import BilinearForm, FacetBasis, LinearForm, asm
from skfem.helpers import dot
from skfem.models.elasticity import linear_elasticity, plane_stress

from cases.bracket import LOAD, bracket_mesh, make_case
from fem_adapt.adapt import adapt, convergence_rate
from fem_adapt.cli import main


def _reactions(solution):
    """Forces the clamp exerts on the panel: ``K u - f`` at the clamped DOFs, assembled
    here with scikit-fem's own elasticity form (independently of the solver's)."""
    basis = solution.basis
    mesh = basis.mesh
    k = asm(BilinearForm(linear_elasticity(*plane_stress(1.0, 0.3))), basis)
    fb = FacetBasis(mesh, basis.elem, facets=mesh.boundaries["loaded"])
    f = asm(LinearForm(lambda v, w: dot(np.array(LOAD)[:, None, None], v)), fb)
    r = k @ solution.u - f
    clamped = basis.get_dofs(mesh.boundaries["clamped"])
    free = np.setdiff1d(np.arange(basis.N), clamped.flatten())
    x = basis.doflocs
    return r, clamped, free, x


@pytest.mark.parametrize("element", ["Q1", "Q2"])
def test_bracket_is_in_equilibrium(element):
    """The clamp's reactions cancel the load's force and moment; the free DOFs carry none."""
    case = make_case(element, n=3)
    solution = case.problem.solve(case.mesh)
    r, clamped, free, x = _reactions(solution)
    assert np.abs(r[free]).max() < 1e-10
    assert np.all(solution.u[clamped.flatten()] == 0.0)  # both components held
    rx, ry = (np.asarray(clamped.all(f"u^{c}")) for c in (1, 2))
    assert r[rx].sum() == pytest.approx(-LOAD[0], abs=1e-10)
    assert r[ry].sum() == pytest.approx(-LOAD[1], abs=1e-10)
    # Moment about the origin: the load's resultant (0, -1) acts at (1, -0.5).
    moment = (x[0, ry] * r[ry]).sum() - (x[1, rx] * r[rx]).sum()
    assert moment == pytest.approx(-(1.0 * LOAD[1] - (-0.5) * LOAD[0]), abs=1e-10)
    # The load bends the lower arm down: its loaded end moves down, the clamp not at all.
    p = solution.mesh.p
    ends = np.flatnonzero(np.isclose(p[0], 1.0))
    assert ends.size and np.all(solution.u[solution.basis.nodal_dofs[1, ends]] < 0)


def test_bracket_mesh_names_its_edges():
    mesh = bracket_mesh(2)
    mid = {k: mesh.p[:, mesh.facets[:, f]].mean(axis=1) for k, f in mesh.boundaries.items()}
    assert len(mesh.boundaries["clamped"]) == len(mesh.boundaries["loaded"]) == 2
    assert np.allclose(mid["clamped"][1], 1.0) and np.all(mid["clamped"][0] < 0)
    assert np.allclose(mid["loaded"][0], 1.0) and np.all(mid["loaded"][1] < 0)


def test_adaptive_bracket_beats_uniform_and_refines_the_corner():
    """Stable adaptive Q1 recovers the optimal rate of the estimate (0.5); uniform
    refinement is held back by the corner singularity."""
    case = make_case("Q1")
    adaptive = adapt(case.problem, case.mesh, refine="stable", max_dofs=15000, progress=False)
    uniform = adapt(case.problem, case.mesh, uniform=True, rounds=6, progress=False)

    def rate(result, skip):
        rows = result.rows[skip:]
        return convergence_rate([r["dofs"] for r in rows], [r["estimate"] for r in rows])

    assert rate(adaptive, 4) > 0.45
    assert rate(uniform, 2) < 0.38
    assert all(r["error"] is None for r in adaptive.rows)
    mesh = adaptive.solution.mesh
    size = np.sqrt(np.abs(_areas(mesh)))
    centre = mesh.p[:, mesh.t].mean(axis=1)
    near = np.hypot(*centre) < 0.05
    assert near.any() and size[near].max() < 0.2 * size.max()


def _areas(mesh):
    x, y = mesh.p[:, mesh.t]
    return 0.5 * ((x[0] - x[2]) * (y[1] - y[3]) - (x[1] - x[3]) * (y[0] - y[2]))


def test_fem_adapt_run_bracket(tmp_path, capsys):
    out = tmp_path / "bracket"
    assert main(["run", "bracket", "--out", str(out), "--max-dofs", "2000", "--quiet"]) == 0
    with open(out / "history.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 4 and all(r["error"] == "" for r in rows)
    estimates = [float(r["estimate"]) for r in rows]
    assert np.all(np.diff(estimates) < 0)
    assert (out / "convergence.png").stat().st_size > 0
