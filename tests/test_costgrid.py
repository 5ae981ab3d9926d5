"""Bracketing penalties that are no simple fractions: bounds against brute force."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fem_adapt import formulate, quad_topology, solve
from fem_adapt.costgrid import GRIDS, penalty_value, solve_bracketed
from fem_adapt.meshes import grid, jittered_grid
from fem_adapt.stable import formulate_stable, refine_stable, solve_stable_milp, solve_stable_tjoin


def _exact(v: float) -> bool:
    return float(v * 1000).is_integer()


@settings(max_examples=300, deadline=None)
@given(
    lines=st.lists(st.tuples(st.integers(0, 60), st.integers(-6, 12)), min_size=1, max_size=12),
    c=st.floats(0.01, 9.0, allow_nan=False),
)
def test_chord_bound_against_brute_force(lines, c):
    """Refinements as lines A + c B (B may be negative: an opened region's credit).
    The bound never exceeds the optimum, the value is a true cost, and 'optimal'
    means the optimum."""
    a = np.array([float(x) for x, _ in lines])
    b = np.array([float(y) for _, y in lines])

    def solve_at(cost: np.ndarray):
        k = int(np.argmin(a + cost[0] * b))
        return k, float(a[k] + cost[0] * b[k])

    optimum = float(np.min(a + c * b))
    result = solve_bracketed(c, np.array([c]), solve_at, lambda k: a[k] + c * b[k], monotone=False)
    assert result.bound <= optimum + 1e-9
    assert result.value >= optimum - 1e-9
    assert result.value == pytest.approx(a[result.solution] + c * b[result.solution])
    if result.optimal:
        assert result.value == pytest.approx(optimum, abs=1e-9)
    # Two lines crossing strictly inside the finest grid cell are the only way to miss.
    if not result.optimal:
        q = GRIDS[-1]
        lo, hi = np.floor(c * q) / q, np.ceil(c * q) / q
        assert np.argmin(a + lo * b) != np.argmin(a + hi * b)


@settings(max_examples=200, deadline=None)
@given(
    rows=st.lists(
        st.tuples(st.integers(0, 40), st.integers(0, 5), st.integers(0, 5)), min_size=1, max_size=10
    ),
    c=st.tuples(st.floats(0.01, 5.0), st.floats(0.01, 5.0)),
)
def test_monotone_bound_for_several_penalties(rows, c):
    """Two different inexact penalties, non-negative counts: the rounded-down solve
    bounds the optimum."""
    a = np.array([r[0] for r in rows], dtype=float)
    b = np.array([[r[1], r[2]] for r in rows], dtype=float)
    costs = np.array(c)

    def solve_at(cost: np.ndarray):
        values = a + b @ cost
        k = int(np.argmin(values))
        return k, float(values[k])

    optimum = float(np.min(a + b @ costs))
    result = solve_bracketed(None, costs, solve_at, lambda k: a[k] + b[k] @ costs, monotone=True)
    assert result.bound <= optimum + 1e-9 <= result.value + 2e-9
    if result.optimal:
        assert result.value == pytest.approx(optimum, abs=1e-9)


def test_penalty_value():
    assert penalty_value(np.array([0.0, np.pi, 1.0, np.pi]), _exact) == np.pi
    assert penalty_value(np.array([0.0, 1.0]), _exact) == 1.0  # the one non-zero value
    assert penalty_value(np.array([0.5, 1.0]), _exact) is None
    assert penalty_value(np.array([np.pi, np.e]), _exact) is None


def _circle(mesh, r=0.3):
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    return np.abs(np.hypot(*(mid - 0.5)) - r) < 0.06


@pytest.mark.parametrize("c", [np.pi, np.sqrt(2), 1 / np.sqrt(2), np.e])
def test_simple_t_join_proves_irrational_penalties_optimal(c):
    """c = pi had given 'bound -inf, optimal False' (PyMatching on rounded weights)."""
    mesh = jittered_grid(9, 8, amount=0.2, seed=3)
    problem = formulate(mesh, _circle(mesh), c=c)
    a, b = solve(problem), solve(problem, "milp")
    assert a.optimal and b.optimal
    assert a.objective == pytest.approx(b.objective, rel=1e-12)
    assert a.bound == pytest.approx(a.objective) and a.info["bracket_grid"] in GRIDS


@pytest.mark.parametrize("c", [np.pi, np.sqrt(2)])
def test_stable_rounds_prove_irrational_penalties_optimal(c):
    """The stable search had called rounded-weight searches optimal without proof."""
    from fem_adapt import quad_topology

    mesh, history, regions = grid(10, 10), None, None
    for _ in range(3):
        topo = quad_topology(mesh.p, mesh.t)
        problem = formulate_stable(topo, _circle(mesh), c=c, history=history, regions=regions)
        a, b = solve_stable_tjoin(problem), solve_stable_milp(problem)
        assert a.optimal and b.optimal
        assert a.objective == pytest.approx(b.objective, rel=1e-12)
        out = refine_stable(mesh, _circle(mesh), c=c, history=history, regions=regions)
        mesh, history, regions = out.mesh, out.history, out.regions
    assert regions.n_regions > 0


@pytest.mark.parametrize("backend", ["fusion-blossom", "pymatching"])
def test_an_explicit_backend_rounds_and_says_so(backend):
    """An explicit backend is not bracketed: rounded weights, no proof. fusion-blossom
    had panicked there ('odd weight value', a BaseException)."""
    mesh = grid(8, 8)
    problem = formulate(mesh, [0, 1, 2], c=np.pi)
    rounded = solve(problem, backend=backend)
    assert not rounded.optimal and rounded.bound == -np.inf
    assert rounded.objective >= solve(problem, "milp").objective - 1e-9


def test_penalties_at_the_edges_of_the_integer_weights():
    """Found by a helper's random search; each had given a wrong 'optimal' answer or an
    untyped crash."""
    from fem_adapt import InvalidProblemError
    from fem_adapt.topology import quad_topology

    # Floating-point noise around 0 had been rounded up to a whole split (13 for 11).
    for c in (0.1 * 3 - 0.3, 1e-13, -1e-17):
        problem = formulate(grid(4, 4), [0, 5, 9, 17, 30], c=c)
        a = solve(problem)
        assert a.optimal and a.objective == pytest.approx(11.0)
        assert (
            solve_stable_tjoin(formulate_stable(grid(4, 4), [0, 5, 9, 17, 30], c=c)).objective == 11
        )
    # Half-integers beyond the weight budget: fusion-blossom had panicked (odd weights).
    odd = formulate(grid(1, 3), [1], c=2e8 + 0.5)
    assert solve(odd).objective == pytest.approx(solve(odd, "milp").objective)
    # Weights beyond PyMatching's 2^24: a ValueError had escaped; now solved and proved.
    m = grid(3, 3)
    fe = quad_topology(m.p, m.t).face_edges
    big = formulate(m, fe[[0, 1], 4], c=123456.789, forbid=fe[[2, 3], 4])
    a, b = solve(big), solve(big, "milp")
    assert a.optimal and a.objective == pytest.approx(b.objective)
    # An exact scale (1/1000) whose weights pass 2^24: auto takes fusion-blossom; an
    # explicit PyMatching says why it cannot.
    fine = formulate(m, fe[[0, 1], 4], c=20000.001, forbid=fe[[2, 3], 4])
    a, b = solve(fine), solve(fine, "milp")
    assert a.optimal and a.objective == pytest.approx(b.objective)
    with pytest.raises(InvalidProblemError, match="beyond PyMatching's weights"):
        solve(fine, backend="pymatching")
    # Rounded weights shrink their scale to fit PyMatching, but not below 1: a
    # cost beyond 2^24 itself is a typed error too (PyMatching's ValueError had
    # escaped).
    huge = formulate(grid(6, 6), [0, 7, 20], c=2e7 + 0.5)
    with pytest.raises(InvalidProblemError, match="beyond PyMatching's weights"):
        solve(huge, backend="pymatching")
    stable = formulate_stable(grid(4, 4), [0, 5, 9, 17, 30], c=123456.789)
    a, b = solve_stable_tjoin(stable), solve_stable_milp(stable)
    assert a.optimal and a.objective == pytest.approx(b.objective)
    # An optimum beyond fusion-blossom's 32-bit sums: a typed error, not 'internal error'.
    m = grid(6, 6)
    fe = quad_topology(m.p, m.t).face_edges
    s = np.r_[fe[[0, 1], 0], fe[[0, 1], 14]]
    f = np.setdiff1d(np.r_[fe[[2, 3], 0], fe[[2, 3], 14]], s)
    with pytest.raises(InvalidProblemError, match="beyond fusion-blossom's 32-bit sums"):
        solve(formulate(m, s, c=1e9, forbid=f))


def test_an_irrational_penalty_nothing_pays_is_no_obstacle_to_the_proof():
    """No face may take a y: c = pi had left the stable search unproved."""
    problem = formulate_stable(grid(2, 2), [0], c=np.pi, no_y=np.ones(4, dtype=bool))
    a = solve_stable_tjoin(problem)
    assert a.optimal and a.objective == 3.0


@pytest.mark.parametrize("seed", [1667, 1892])
def test_stable_with_several_inexact_penalties_is_solved_unproved(seed):
    """Per-face c in {2, e, pi}: no single penalty to bracket, so the search runs on
    rounded weights (2^20 scale). Zero weights (opening edges at c = 2) send its
    matchings to PyMatching, whose 2^24 limit the scale passed (a typed error, or
    PyMatching's own ValueError once runs of edges were merged): the rounded
    scale now shrinks to fit. The result is a true refinement, optimal in these
    cases, and not claimed proved."""
    import warnings

    from fem_adapt.stable import evaluate_stable

    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 7))
    mesh = grid(n, n)
    topo = quad_topology(mesh.p, mesh.t)
    out = refine_stable(mesh, np.flatnonzero(rng.random(topo.n_edges) < 0.15), c=1.0)
    t2 = quad_topology(out.mesh.p, out.mesh.t)
    c = np.where(rng.random(t2.n_faces) < 0.5, np.pi, np.e)
    c[out.regions.faces[:, 0]] = 2.0
    no_y = rng.random(t2.n_faces) < rng.uniform(0.2, 0.9)
    s1 = np.flatnonzero(rng.random(t2.n_edges) < rng.uniform(0.02, 0.2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        problem = formulate_stable(
            out.mesh, s1, c=c, history=out.history, regions=out.regions, no_y=no_y
        )
    fast = solve_stable_tjoin(problem)
    best = solve_stable_milp(problem, time_limit=30)
    assert best.optimal
    assert not fast.optimal and fast.bound == -np.inf
    cost, _ = evaluate_stable(problem, fast.split, fast.opened, fast.grid_x)
    assert cost == pytest.approx(fast.objective)
    assert fast.objective == pytest.approx(best.objective)
