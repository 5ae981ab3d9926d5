"""Exact solvers cross-checked against each other and against brute force."""

from __future__ import annotations

import warnings
from pathlib import Path

import meshio
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fem_adapt import (
    InfeasibleRefinementError,
    InvalidProblemError,
    evaluate,
    formulate,
    naive_solution,
    quad_topology,
    region_costs,
    solve,
)
from fem_adapt.meshes import annulus, gmsh_quad_mesh, grid, jittered_grid
from fem_adapt.stripgraph import StripGraph
from fem_adapt.tjoin import solve_tjoin

DATA = Path(__file__).parent / "data"

_GMSH_CACHE: dict = {}


def _gmsh(seed: int):
    key = seed % 6
    if key not in _GMSH_CACHE:
        shape = ("disk", "square", "lshape")[key % 3]
        _GMSH_CACHE[key] = gmsh_quad_mesh(0.45 if shape != "square" else 0.3, shape=shape, seed=key)
    return _GMSH_CACHE[key]


def _star():
    m = meshio.read(DATA / "star.vtk")
    return m.points[:, :2].T.copy(), m.cells_dict["quad"].T.copy()


@st.composite
def instances(draw, max_faces: int = 40):
    """A small random mesh with a random mandatory set and random costs."""
    kind = draw(st.sampled_from(["grid", "jittered", "gmsh", "star", "annulus"]))
    if kind == "grid":
        nx, ny = draw(st.integers(1, 7)), draw(st.integers(1, 6))
        m = grid(nx, ny)
        p, t = m.p, m.t
    elif kind == "jittered":
        nx, ny = draw(st.integers(2, 6)), draw(st.integers(2, 6))
        m = jittered_grid(nx, ny, seed=draw(st.integers(0, 100)))
        p, t = m.p, m.t
    elif kind == "gmsh":
        m = _gmsh(draw(st.integers(0, 5)))
        p, t = m.p, m.t
    elif kind == "star":
        p, t = _star()
    else:
        m, _ = annulus(draw(st.integers(3, 8)), draw(st.integers(1, 4)))
        p, t = m.p, m.t
    topo = quad_topology(p, t)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    density = draw(st.sampled_from([0.03, 0.1, 0.25]))
    mandatory = rng.random(topo.n_edges) < density
    if not mandatory.any():
        mandatory[rng.integers(topo.n_edges)] = True
    cost_kind = draw(st.sampled_from(["const", "face"]))
    if cost_kind == "const":
        c = draw(st.sampled_from([0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 7.0, 100.0]))
    else:
        c = rng.choice([0.0, 0.5, 1.0, 2.0, 5.0, 20.0], size=topo.n_faces)
    forbid = (rng.random(topo.n_edges) < draw(st.sampled_from([0.0, 0.0, 0.05]))) & ~mandatory
    no_y = rng.random(topo.n_faces) < draw(st.sampled_from([0.0, 0.0, 0.1]))
    return topo, mandatory, c, forbid, no_y


def _solve_or_infeasible(problem, method, **kw):
    try:
        return solve(problem, method, **kw)
    except InfeasibleRefinementError:
        return None


def _cross_check(topo, mandatory, c, forbid, no_y, scheme):
    problem = formulate(topo, mandatory, c=c, forbid=forbid, no_y=no_y, scheme=scheme)
    fast = _solve_or_infeasible(problem, "tjoin")
    ref = _solve_or_infeasible(problem, "milp", time_limit=30)
    assert (fast is None) == (ref is None), "one solver says infeasible, the other does not"
    if fast is None:
        return None
    assert ref.optimal
    assert fast.optimal
    assert fast.objective == pytest.approx(ref.objective, abs=1e-6)
    assert fast.bound == pytest.approx(fast.objective, abs=1e-6)
    # The reported objective is recomputed from the mask.
    assert evaluate(problem, fast.split)[0] == pytest.approx(fast.objective)
    if not forbid.any():
        naive = naive_solution(problem)
        assert naive.objective >= fast.objective - 1e-9
    return problem, fast


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(instances())
def test_tjoin_equals_milp_simple(instance):
    _cross_check(*instance, scheme="simple")


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(instances())
def test_tjoin_equals_milp_three(instance):
    _cross_check(*instance, scheme="three")


def _brute_force(problem) -> float | None:
    """Enumerate every split set of the free edges (at most 2^16)."""
    topo = problem.topology
    free = np.flatnonzero(~problem.mandatory & ~problem.forbidden)
    assert free.size <= 16
    codes = np.arange(2**free.size)
    bits = (codes[:, None] >> np.arange(free.size)) & 1
    split = np.broadcast_to(problem.mandatory, (codes.size, topo.n_edges)).copy()
    split[:, free] = bits.astype(bool)
    s = split[:, topo.face_edges].astype(int)  # (K, 4, M)
    val = s + np.roll(s, -1, axis=1) - np.roll(s, -2, axis=1) - np.roll(s, -3, axis=1)
    ind = val > 0
    ok = ~(ind.any(axis=1) & ~problem.allow_y).any(axis=1)
    if problem.scheme == "simple":
        ok &= (s.sum(axis=1) % 2 == 0).all(axis=1)
    cost = split.sum(axis=1) + (ind * problem.y_costs[None]).sum(axis=(1, 2))
    return float(cost[ok].min()) if ok.any() else None


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    nx=st.integers(1, 3),
    ny=st.integers(1, 2),
    seed=st.integers(0, 10**6),
    scheme=st.sampled_from(["simple", "three"]),
    halfedge=st.booleans(),
)
def test_solvers_equal_brute_force(nx, ny, seed, scheme, halfedge):
    m = grid(nx, ny)
    topo = quad_topology(m.p, m.t)
    rng = np.random.default_rng(seed)
    mandatory = rng.random(topo.n_edges) < 0.25
    mandatory[rng.integers(topo.n_edges)] = True
    shape = (4, topo.n_faces) if halfedge else (topo.n_faces,)
    c = rng.choice([0.0, 0.5, 1.0, 2.0, 3.0], size=shape)
    problem = formulate(topo, mandatory, c=c, scheme=scheme)
    best = _brute_force(problem)
    for method in ("auto", "milp") + (() if halfedge else ("tjoin",)):
        got = _solve_or_infeasible(problem, method)
        if best is None:
            assert got is None
        else:
            assert got.objective == pytest.approx(best), method


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(8, 30),
    c=st.sampled_from([0.0, 1.0, 3.0, 10.0, 40.0]),
    seed=st.integers(0, 10**6),
    scheme=st.sampled_from(["simple", "three"]),
)
def test_localized_tjoin_equals_full_graph(n, c, seed, scheme):
    """The ball relaxation with its certificate equals the whole-graph optimum."""
    m = jittered_grid(n, n, seed=seed)
    topo = quad_topology(m.p, m.t)
    rng = np.random.default_rng(seed)
    mid = topo.p[:, topo.edges].mean(axis=1)
    centre = rng.uniform(0.2, 0.8, size=2)
    mandatory = np.abs(np.hypot(mid[0] - centre[0], mid[1] - centre[1]) - 0.15) < 0.5 / n
    mandatory |= rng.random(topo.n_edges) < 0.002
    if not mandatory.any():
        mandatory[0] = True
    problem = formulate(topo, mandatory, c=c, scheme=scheme)
    full = solve_tjoin(problem, localize=False)
    small_ball = solve_tjoin(problem, radius=1.0)
    other = solve_tjoin(problem, backend="pymatching", localize=False)
    assert small_ball.objective == pytest.approx(full.objective)
    assert other.objective == pytest.approx(full.objective)
    assert small_ball.info["subgraph_nodes"] <= full.info["subgraph_nodes"]


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(instances(), st.sampled_from([0.3, 0.7, 0.95, 1.0]), st.integers(0, 2**32 - 1))
def test_series_reduction_keeps_the_optimum(instance, no_y_density, seed):
    """Contracting degree-2 runs and pruning dangling nodes changes no optimum.

    Dense no-y masks (adaptive rounds) make the strip graph mostly such runs.
    """
    topo, mandatory, c, forbid, _ = instance
    no_y = np.random.default_rng(seed).random(topo.n_faces) < no_y_density
    problem = formulate(topo, mandatory, c=c, forbid=forbid, no_y=no_y)
    try:
        plain = solve_tjoin(problem, reduce=False, localize=False)
    except InfeasibleRefinementError:
        with pytest.raises(InfeasibleRefinementError):
            solve_tjoin(problem)
        return
    for kw in ({}, {"localize": False}, {"backend": "pymatching"}):
        reduced = solve_tjoin(problem, reduce=True, **kw)
        assert reduced.objective == pytest.approx(plain.objective)
        assert reduced.bound == pytest.approx(plain.objective)
        assert evaluate(problem, reduced.split)[0] == pytest.approx(plain.objective)


def _bare_graph(u, v, weight, odd) -> StripGraph:
    """A strip graph of ``odd.size`` nodes (the boundary node last) with these
    edges, each its own label and face."""
    u, v = np.asarray(u, dtype=np.int64), np.asarray(v, dtype=np.int64)
    odd = np.asarray(odd, dtype=bool)
    return StripGraph(
        n_nodes=odd.size,
        u=u,
        v=v,
        weight=np.asarray(weight, dtype=float),
        label=np.arange(u.size),
        face=np.arange(u.size),
        odd=odd,
        node_face=np.arange(odd.size),
    )


@pytest.mark.parametrize("length", [1, 2, 5])
def test_series_reduction_that_removes_every_edge(length):
    """A path between two odd nodes: its leaves take every edge, none is left to match."""
    from fem_adapt.tjoin import min_tjoin

    n = length + 2  # the path's nodes and the (unused) boundary node, last
    odd = np.zeros(n, dtype=bool)
    odd[[0, length]] = True
    g = _bare_graph(np.arange(length), np.arange(1, length + 1), np.arange(1.0, length + 1), odd)
    used, value, info = min_tjoin(g, reduce=True)
    assert info["reduced_edges"] == 0
    assert np.array_equal(np.sort(used), np.arange(length))
    assert value == length * (length + 1) / 2
    plain, plain_value, _ = min_tjoin(g, reduce=False)
    assert np.array_equal(np.sort(plain), np.arange(length)) and plain_value == value


def test_series_reduction_shrinks_strip_graphs_without_turns():
    """On a grid where y may go only into a few faces, runs vanish from the graph."""
    m = grid(60, 60)
    topo = quad_topology(m.p, m.t)
    rng = np.random.default_rng(3)
    mandatory = rng.random(topo.n_edges) < 0.01
    no_y = rng.random(topo.n_faces) < 0.97
    problem = formulate(topo, mandatory, c=2.0, no_y=no_y)
    reduced = solve_tjoin(problem)
    plain = solve_tjoin(problem, reduce=False, localize=False)
    ref = solve(problem, "milp", time_limit=60)
    assert reduced.info["reduced_nodes"] < 0.25 * reduced.info["graph_nodes"]
    assert reduced.objective == pytest.approx(plain.objective)
    if ref.optimal:
        assert reduced.objective == pytest.approx(ref.objective)


def test_cylinder_row_of_table_1():
    """Paper Table 1, "Cylinder (15)": 19 x 16 quads, one loop mandatory, c = 1."""
    mesh, inner = annulus(19, 16)
    topo = quad_topology(mesh.p, mesh.t)
    problem = formulate(topo, topo.edge_ids(inner), c=1.0)
    sol = solve(problem)
    splits_per_face = sol.split[topo.face_edges].sum(axis=0)
    faces_out = int(
        topo.n_faces + (splits_per_face == 2).sum() + 3 * (splits_per_face == 4).sum() + sol.n_y
    )
    assert (faces_out, sol.n_y) == (356, 18)
    assert sol.solver == "tjoin" and sol.optimal


def test_design_note_cylinder_objective():
    """Design note: 19 x 10 cylinder, left loop mandatory, c = 1: 56 = 38 splits + 18 y."""
    mesh, inner = annulus(19, 10)
    topo = quad_topology(mesh.p, mesh.t)
    sol = solve(formulate(topo, topo.edge_ids(inner), c=1.0))
    assert (sol.objective, sol.n_splits, sol.n_y) == (56, 38, 18)


def test_large_c_reproduces_naive_and_small_c_is_local():
    m = grid(20, 20)
    topo = quad_topology(m.p, m.t)
    mid = topo.p[:, topo.edges].mean(axis=1)
    mandatory = np.hypot(mid[0] - 0.5, mid[1] - 0.5) < 0.2
    problem = formulate(topo, mandatory, c=1e3)
    naive = naive_solution(problem)
    sol = solve(problem)
    assert sol.n_y == 0 and sol.objective == naive.objective
    cheap = solve(formulate(topo, mandatory, c=1.0))
    assert cheap.n_splits < naive.n_splits and cheap.n_y > 0


def test_per_halfedge_costs_pick_the_cheap_rotation():
    """A single quad, two adjacent mandatory edges: only one y is possible, at corner 1."""
    m = grid(1, 1)
    topo = quad_topology(m.p, m.t)
    e0, e1 = topo.face_edges[0, 0], topo.face_edges[1, 0]
    costs = np.array([[1.5], [9.0], [9.0], [9.0]])
    sol = solve(formulate(topo, [e0, e1], c=costs))
    assert sol.solver == "milp"
    assert sol.y.tolist() == [[0, 1]]
    assert sol.objective == 2 + 1.5
    # Only the rotation that is used is charged: dearer than two more splits, it goes.
    costs[0] = 3.0
    sol = solve(formulate(topo, [e0, e1], c=costs))
    assert sol.n_y == 0 and sol.objective == 4
    # Per halfedge costs equal in each face reduce to the fast path.
    assert solve(formulate(topo, [e0, e1], c=np.full((4, 1), 2.0))).solver == "tjoin"


def test_region_costs_move_singularities_out():
    m = grid(16, 16)
    topo = quad_topology(m.p, m.t)
    mid = topo.p[:, topo.edges].mean(axis=1)
    mandatory = (np.abs(mid[0] - 0.5) < 0.13) & (np.abs(mid[1] - 0.5) < 0.13)
    costs = region_costs(topo, 1e3, 1.0, where=lambda x, y: np.hypot(x - 0.5, y - 0.5) < 0.3)
    sol = solve(formulate(topo, mandatory, c=costs))
    centre = topo.p[:, topo.t[:, sol.y[:, 0]]].mean(axis=1)
    assert sol.n_y > 0
    assert (np.hypot(centre[0] - 0.5, centre[1] - 0.5) >= 0.3).all()
    # Face ids of length M, or 0/1 floats, had been taken for a mask.
    ids = np.arange(topo.n_faces) % 3
    for mask in (ids, ids / 2.0):
        with pytest.raises(InvalidProblemError, match="region mask must be a bool array"):
            region_costs(topo, 1e3, 1.0, mask=mask)


def test_infeasible_three_mandatory_one_forbidden():
    m = grid(1, 1)
    topo = quad_topology(m.p, m.t)
    e = topo.face_edges[:, 0]
    with pytest.raises(InfeasibleRefinementError) as err:
        solve(formulate(topo, e[:3], forbid=e[3:]))
    assert err.value.faces.tolist() == [0]
    assert set(err.value.edges.tolist()) == set(e.tolist())
    with pytest.raises(InfeasibleRefinementError):
        solve(formulate(topo, e[:3], forbid=e[3:]), "milp")


def test_infeasible_no_y_face():
    m = grid(1, 1)
    topo = quad_topology(m.p, m.t)
    e = topo.face_edges[:, 0]
    # Two adjacent mandatory edges, the other two forbidden: only a y would do.
    with pytest.raises(InfeasibleRefinementError, match="faces"):
        solve(formulate(topo, e[:2], forbid=e[2:], no_y=[0]))
    # With the y allowed it is feasible.
    assert solve(formulate(topo, e[:2], forbid=e[2:])).n_y == 1


def test_mandatory_and_forbidden_edge():
    m = grid(2, 2)
    with pytest.raises(InfeasibleRefinementError, match="both mandatory and forbidden") as err:
        formulate(m, [3, 4], forbid=[4])
    assert err.value.edges.tolist() == [4]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"split": []}, "empty"),
        ({"split": [10**6]}, "out of range"),
        ({"split": [-1]}, "out of range"),
        ({"split": [0], "c": -1.0}, ">= 0"),
        ({"split": [0], "c": np.ones(7)}, "shape"),
        ({"split": [0], "scheme": "four"}, "scheme"),
        ({"split": [0], "no_y": [99]}, "out of range"),
        ({"split": np.ones(3, dtype=bool)}, "shape"),
    ],
)
def test_bad_problem_input(kwargs, match):
    with pytest.raises(InvalidProblemError, match=match):
        formulate(grid(2, 2), **kwargs)


def test_min_tjoin_whole_false_signals_a_dense_t_and_agrees_otherwise():
    """``whole=False`` raises WholeGraph where T is too dense for a ball (the
    stable search then matches per component) and gives the same optimum where
    a ball certifies it."""
    from fem_adapt.stripgraph import strip_graph
    from fem_adapt.tjoin import WholeGraph, min_tjoin

    m = grid(40, 40)
    topo = quad_topology(m.p, m.t)
    rng = np.random.default_rng(5)
    dense = formulate(topo, rng.random(topo.n_edges) < 0.2, c=1.0)
    with pytest.raises(WholeGraph):
        min_tjoin(strip_graph(dense), whole=False)
    _, _, info = min_tjoin(strip_graph(dense))
    assert info["subgraph_nodes"] == info["graph_nodes"] - 1  # it did match everything
    sparse = formulate(topo, [int(topo.face_edges[0, 820])], c=1.0)
    g = strip_graph(sparse)
    used, value, info = min_tjoin(g, whole=False)
    assert info["subgraph_nodes"] < 0.1 * g.n_nodes
    _, plain_value, _ = min_tjoin(g, localize=False)
    assert value == plain_value
    # A first ball of 5-12% of the graph: matched as a ball by default, and with
    # whole=False too where strips are short (every face may take a y) ...
    mid = strip_graph(
        formulate(topo, np.random.default_rng(1).choice(topo.n_edges, 8, replace=False), c=1.0)
    )
    _, mid_value, info = min_tjoin(mid)
    assert info["rounds"] == 1 and 0.05 < info["subgraph_nodes"] / mid.n_nodes < 0.12
    _, value, info = min_tjoin(mid, whole=False)
    assert info["rounds"] == 1 and value == mid_value
    # ... but not where 40% of the faces take no y (long strips, where such balls
    # escape): the caller's whole-graph solve costs little more.
    rng = np.random.default_rng(0)
    no_y = rng.random(topo.n_faces) < 0.4
    long_strips = strip_graph(
        formulate(topo, rng.choice(topo.n_edges, 6, replace=False), c=1.0, no_y=no_y)
    )
    with pytest.raises(WholeGraph):
        min_tjoin(long_strips, whole=False)


def test_min_tjoin_whole_false_signals_before_reducing(monkeypatch):
    """Where most faces take no y (the graph is mostly runs, so it would be
    reduced) and T is dense, ``whole=False`` signals before the reduction's
    cost; where T is sparse it still reduces and matches a ball."""
    import fem_adapt.tjoin as tjoin_module
    from fem_adapt.stripgraph import strip_graph
    from fem_adapt.tjoin import WholeGraph, min_tjoin

    m = grid(40, 40)
    topo = quad_topology(m.p, m.t)
    rng = np.random.default_rng(2)
    no_y = rng.random(topo.n_faces) < 0.8
    dense = strip_graph(formulate(topo, rng.random(topo.n_edges) < 0.1, c=1.0, no_y=no_y))
    sparse = strip_graph(formulate(topo, [388], c=1.0, no_y=no_y))
    _, value, info = min_tjoin(sparse, whole=False)
    assert info["reduced_nodes"] < sparse.n_nodes and info["subgraph_nodes"] < 0.05 * sparse.n_nodes
    assert value == min_tjoin(sparse, localize=False, reduce=False)[1]
    _, _, info = min_tjoin(dense)
    assert info["reduced_nodes"] < dense.n_nodes  # the graph is one to reduce

    def no_reduction(g):
        raise AssertionError("reduced a graph whose first ball is too dense")

    monkeypatch.setattr(tjoin_module, "_reduce", no_reduction)
    with pytest.raises(WholeGraph):
        min_tjoin(dense, whole=False)


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(2, 40),
    data=st.data(),
    radius=st.floats(0.0, 6.0),
    limit=st.floats(0.0, 40.0),
)
def test_ball_exceeds_only_where_the_ball_does(n, data, radius, limit):
    """``_ball_exceeds`` may only say True where the Dijkstra ball of ``radius``
    around T (the boundary node left out) holds more than ``limit`` nodes.

    The ball of the true distances: parallel edges count at their cheapest
    (``_metric``, which only steers the solve, adds them up, so its ball may be
    smaller: a falsified example had edges of 0.5 and 1.0 between two nodes).
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    from fem_adapt.tjoin import _ball_exceeds

    k = data.draw(st.integers(0, 3 * n))
    ends = st.integers(0, n - 2)  # node n - 1 is the boundary node
    u = np.array(data.draw(st.lists(ends, min_size=k, max_size=k)), dtype=np.int64)
    v = np.array(data.draw(st.lists(st.integers(0, n - 1), min_size=k, max_size=k)), dtype=np.int64)
    keep = u != v
    u, v = u[keep], v[keep]
    weights = st.sampled_from([0.25, 0.5, 1.0, 2.0, 3.0, np.inf])
    w = np.array(data.draw(st.lists(weights, min_size=u.size, max_size=u.size)), dtype=float)
    odd = np.zeros(n, dtype=bool)
    odd[data.draw(st.lists(ends, max_size=n))] = True
    g = _bare_graph(u, v, w, odd)
    seeds = np.flatnonzero(odd)
    if _ball_exceeds(g, seeds, radius, limit):
        ok = (v != n - 1) & np.isfinite(w)
        lo, hi, wk = np.minimum(u, v)[ok], np.maximum(u, v)[ok], w[ok]
        order = np.lexsort((wk, hi, lo))  # per pair, the cheapest first
        lo, hi, wk = lo[order], hi[order], wk[order]
        first = np.r_[True, (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])][: lo.size]
        metric = csr_matrix((wk[first], (lo[first], hi[first])), shape=(n, n))
        dist = dijkstra(metric, directed=False, indices=seeds, limit=radius, min_only=True)
        inside = np.isfinite(dist)
        inside[n - 1] = False
        assert np.count_nonzero(inside) > limit


@pytest.mark.parametrize(
    "weight, radius, expected",
    [(1.0, 1.0, True), (0.5, 1.0, True), (3.0, 1.0, False), (3.0, 3.5, False), (1.0, 0.9, False)],
)
def test_ball_exceeds_steps_along_short_edges_within_the_radius(weight, radius, expected):
    """A path 0 - 1 - 2 (node 3 the boundary node), T = {0}, more than 1 node
    asked for: only an edge of weight <= 1 is a step, and only within the radius."""
    from fem_adapt.tjoin import _ball_exceeds

    g = _bare_graph([0, 1, 2], [1, 2, 3], [weight, weight, 1.0], [True, False, False, False])
    assert _ball_exceeds(g, np.array([0]), radius, 1.0) is expected


def test_ball_exceeds_does_not_step_through_the_boundary_node():
    """Nodes 0 and 1 both meet the boundary node 2 only: T = {0} reaches nothing."""
    from fem_adapt.tjoin import _ball_exceeds

    g = _bare_graph([0, 1], [2, 2], np.ones(2), [True, False, False])
    assert not _ball_exceeds(g, np.array([0]), 4.0, 1.0)
    assert _ball_exceeds(g, np.array([0, 1]), 4.0, 1.0)


def test_dense_t_signals_without_the_balls_dijkstra(monkeypatch):
    """A T whose ball is surely too dense raises WholeGraph before the ball's
    CSR and Dijkstra (0.16 s on a 7.9e5-quad stable round's graph), and the
    cheap check finds it so."""
    import fem_adapt.tjoin as tjoin_module
    from fem_adapt.stripgraph import strip_graph
    from fem_adapt.tjoin import WholeGraph, _ball_exceeds, min_tjoin

    m = grid(40, 40)
    topo = quad_topology(m.p, m.t)
    g = strip_graph(formulate(topo, np.random.default_rng(5).random(topo.n_edges) < 0.02, c=1.0))
    odd = np.flatnonzero(g.odd)
    assert odd.size < 0.05 * g.n_nodes  # T alone is not too dense; its ball is
    assert _ball_exceeds(g, odd, 4.5, 0.12 * g.n_nodes)
    assert not _ball_exceeds(g, odd, 0.5, 0.12 * g.n_nodes)  # no step within 0.5

    def no_metric(*args, **kwargs):
        raise AssertionError("built the ball's CSR for a T surely too dense")

    monkeypatch.setattr(tjoin_module, "_metric", no_metric)
    with pytest.raises(WholeGraph):
        min_tjoin(g, whole=False)


def test_bad_arguments_get_typed_errors_naming_them(tmp_path):
    """Each had escaped as a raw ValueError, TypeError, AttributeError or IndexError."""
    from skfem import Basis, ElementQuad1

    from fem_adapt import apply_refinement
    from fem_adapt.errors import FemAdaptError
    from fem_adapt.io import write_mesh
    from fem_adapt.stable import refine_stable
    from fem_adapt.state import save_state
    from fem_adapt.transfer import transfer_plan
    from fem_adapt.validate import validate_refinement

    m = grid(4, 4)
    n = m.t.shape[1]
    split = [3, 7]
    refined = apply_refinement(m, solve(formulate(m, split)))
    stable = refine_stable(m, split)
    cases = [
        (lambda: refine_stable(m, split, c=np.ones(n + 1)), rf"per-face array \({n},\)"),
        (lambda: refine_stable(m, split, c="x"), "c must be a number .* got str"),
        (lambda: formulate(m, split, c=1 + 1j), "c must be a number .* got complex"),
        (lambda: formulate((m.p.astype(str), m.t), split), "points must be real numbers"),
        (lambda: solve(formulate(m, split), "milp", time_limit="a"), "time_limit must be"),
        (
            lambda: save_state(tmp_path / "a.vtu", stable, stable.history, stable.regions),
            r"refined mesh itself \(out.mesh\)",
        ),
        (lambda: save_state(tmp_path / "b.vtu", stable.mesh, "h", None), "MeshHistory, got str"),
        (
            lambda: save_state(tmp_path / "c.vtu", stable.mesh, stable.history, "r"),
            "YRegions or None, got str",
        ),
        (
            lambda: write_mesh(tmp_path / "d.vtu", m, cell_data={1: np.ones(n)}),
            "names must be strings, got int",
        ),
        (
            lambda: validate_refinement(
                refined, reference=m, mandatory_pairs=m.facets[:, split].T, subdivision=2.5
            ),
            "subdivision must be an integer",
        ),
        (
            lambda: transfer_plan(refined, Basis(m, ElementQuad1())).apply(1.0),
            r"field must have shape \(25,\)",
        ),
    ]
    for call, message in cases:
        with pytest.raises(FemAdaptError, match=message):
            call()
    assert not list(tmp_path.iterdir())  # and no file was written
    # ... while real numbers of other types are still taken (a review of the checks).
    from fractions import Fraction

    half = solve(formulate(m, split, c=0.5)).objective
    assert solve(formulate(m, split, c=Fraction(1, 2))).objective == half
    assert solve(formulate(m, split, c=[Fraction(1, 2)] * n)).objective == half
    assert refine_stable(m, split, c=Fraction(1, 2)).refined.solution.objective == (
        refine_stable(m, split, c=0.5).refined.solution.objective
    )
    assert solve(formulate(m, split), "milp", time_limit=np.array(5.0)).optimal
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # float32 points had overflowed a cast
        formulate((m.p.astype(np.float32), m.t), split)
