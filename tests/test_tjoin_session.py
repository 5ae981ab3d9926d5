"""TJoinSession and TJoinCache against brute force on small random graphs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fem_adapt.stripgraph import StripGraph
from fem_adapt.tjoin import TJoinCache, TJoinSession, _Unmatchable

WEIGHTS = [-1.5, -0.5, 0.0, 0.25, 1.0, 2.0, np.inf]


def _brute_force(u, v, weight, odd, n_nodes):
    """Cheapest edge subset (inf edges absent) with odd degree exactly at ``odd``."""
    best = np.inf
    for bits in itertools.product((0, 1), repeat=u.size):
        take = np.array(bits, dtype=bool)
        if np.isinf(weight[take]).any():
            continue
        deg = np.bincount(u[take], minlength=n_nodes) + np.bincount(v[take], minlength=n_nodes)
        if np.array_equal((deg % 2 == 1)[:-1], odd[:-1]):
            best = min(best, float(weight[take].sum()))
    return best


@st.composite
def graphs(draw):
    n = draw(st.integers(2, 7))  # face nodes; node n is the free boundary node
    k = draw(st.integers(1, 11))
    u = np.array(draw(st.lists(st.integers(0, n - 1), min_size=k, max_size=k)))
    v = np.array(draw(st.lists(st.integers(0, n), min_size=k, max_size=k)))
    loop = u == v
    v[loop] = n  # no loops: those become boundary edges
    steps = []
    for _ in range(draw(st.integers(1, 4))):
        w = np.array(draw(st.lists(st.sampled_from(WEIGHTS), min_size=k, max_size=k)))
        odd = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)) + [False])
        steps.append((w, odd))
    return n + 1, u, v, steps


def _strip_graph(graph) -> StripGraph:
    """The drawn graph with the first step's T and finite weights (as absolute values)."""
    n_nodes, u, v, steps = graph
    w0, odd0 = steps[0]
    return StripGraph(
        n_nodes=n_nodes,
        u=u,
        v=v,
        weight=np.where(np.isfinite(w0), np.abs(w0), 1.0),
        label=np.arange(u.size),
        face=np.zeros(u.size, dtype=np.int64),
        odd=odd0,
    )


# fusion-blossom 0.2 panics here ("entered unreachable code", zero weights): the
# session must fall back to PyMatching for the solve.
_PANIC = (
    6,
    np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 4]),
    np.array([5, 5, 5, 5, 5, 1, 2, 3, 5, 0]),
    [(np.array([-1.5] * 8 + [0.0, 0.0]), np.zeros(6, dtype=bool))],
)


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(graphs(), st.sampled_from(["session", "whole", "cache"]))
@example(_PANIC, "session")
@example(_PANIC, "cache")
def test_session_and_cache_equal_brute_force(graph, kind):
    """Parallel, boundary, negative, zero and removed edges, over several solves."""
    n_nodes, u, v, steps = graph
    g = _strip_graph(graph)
    if kind == "cache":
        solver = TJoinCache(g, 4, large=3)
    else:
        solver = TJoinSession(g, 4, localize=kind == "session", radius=0.5)
    for weight, odd in steps:
        best = _brute_force(u, v, weight, odd, n_nodes)
        if not np.isfinite(best):
            with pytest.raises(_Unmatchable):
                solver.solve(weight, odd)
            continue
        used = solver.solve(weight, odd)
        assert np.isfinite(weight[used]).all()
        assert float(weight[used].sum()) == pytest.approx(best)
        deg = np.bincount(u[used], minlength=n_nodes) + np.bincount(v[used], minlength=n_nodes)
        assert np.array_equal((deg % 2 == 1)[:-1], odd[:-1])


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(graphs(), st.sampled_from([0.5, 1.0, 3.0]))
def test_cache_near_solves_are_tjoins_and_the_next_exact_solve_is_minimum(graph, radius):
    """A local re-solve gives some T-join; the exact solve after it, the minimum one."""
    n_nodes, u, v, steps = graph
    g = _strip_graph(graph)
    solver = TJoinCache(g, 4, large=3)
    for weight, odd in steps:
        best = _brute_force(u, v, weight, odd, n_nodes)
        for near in (radius, None):
            if not np.isfinite(best):
                with pytest.raises(_Unmatchable):
                    solver.solve(weight, odd, near=near)
                continue
            used = solver.solve(weight, odd, near=near)
            assert np.isfinite(weight[used]).all()
            deg = np.bincount(u[used], minlength=n_nodes) + np.bincount(v[used], minlength=n_nodes)
            assert np.array_equal((deg % 2 == 1)[:-1], odd[:-1])
            if near is None:
                assert float(weight[used].sum()) == pytest.approx(best)
            else:
                assert float(weight[used].sum()) >= best - 1e-9


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(graphs(), st.integers(0, 2**31 - 1))
def test_cache_told_which_weights_moved_equals_brute_force(graph, seed):
    """Solves told the edges whose weight may have moved since the last solve
    (with repeats and unmoved edges among them, T kept, as a Lagrangian step
    gives them), near or exact, weigh what brute force finds; a solve that
    cannot be matched leaves the hint relative to the last one that could."""
    n_nodes, u, v, steps = graph
    rng = np.random.default_rng(seed)
    g = _strip_graph(graph)
    solver = TJoinCache(g, 4, large=3)
    odd = steps[0][1]
    last = None  # the weights of the last solve that succeeded
    for weight, _ in steps + steps[::-1]:
        moved = None
        if last is not None:
            moved = np.flatnonzero(weight != last)
            extra = rng.integers(0, u.size, size=3)
            moved = np.concatenate([moved, moved, extra])
        best = _brute_force(u, v, weight, odd, n_nodes)
        for near in (1.0, None) if rng.random() < 0.5 else (None,):
            if not np.isfinite(best):
                with pytest.raises(_Unmatchable):
                    solver.solve(weight, odd, near=near, moved=moved)
                continue
            used = solver.solve(weight, odd, near=near, moved=moved)
            last, moved = weight, np.zeros(0, dtype=np.int64)
            deg = np.bincount(u[used], minlength=n_nodes) + np.bincount(v[used], minlength=n_nodes)
            assert np.array_equal((deg % 2 == 1)[:-1], odd[:-1])
            if near is None:
                assert float(weight[used].sum()) == pytest.approx(best)


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.integers(0, 2**31 - 1), st.sampled_from([True, False]))
def test_session_follows_a_few_weight_changes_at_a_time(seed, localize):
    """Long runs of solves that change one to three weights each (the session
    converts only those), on a graph with many parallel edges: every solve
    weighs what a T-join built from scratch weighs."""
    from fem_adapt.tjoin import fresh_tjoin

    rng = np.random.default_rng(seed)
    n = 30  # face nodes; node n is the boundary node
    pairs = rng.integers(0, n, size=(60, 2))
    pairs[:, 1] = np.where(pairs[:, 0] == pairs[:, 1], n, pairs[:, 1])
    # Every pair three times: parallel edges whose cheapest member moves around.
    u = np.repeat(pairs[:, 0], 3)
    v = np.repeat(pairs[:, 1], 3)
    k = u.size
    weight = rng.choice([0.25, 0.5, 1.0, 2.0, 3.0], size=k)
    odd = np.zeros(n + 1, dtype=bool)
    odd[rng.choice(n, size=10, replace=False)] = True
    g = StripGraph(
        n_nodes=n + 1,
        u=u,
        v=v,
        weight=weight.copy(),
        label=np.arange(k),
        face=np.zeros(k, dtype=np.int64),
        odd=odd,
    )
    session = TJoinSession(g, 4, localize=localize, radius=1.0)
    for _ in range(25):
        moved = rng.choice(k, size=rng.integers(1, 4), replace=False)
        weight[moved] = rng.choice([0.25, 0.5, 1.0, 2.0, 3.0, 8.0, np.inf, -1.0], size=moved.size)
        if rng.random() < 0.3:
            flip = rng.choice(n, size=2, replace=False)
            odd[flip] ^= True
        try:
            expected = fresh_tjoin(g, weight, odd)
        except _Unmatchable:
            with pytest.raises(_Unmatchable):
                session.solve(weight, odd)
            continue
        used = session.solve(weight, odd)
        assert np.isfinite(weight[used]).all()
        assert float(weight[used].sum()) == pytest.approx(float(weight[expected].sum()))
        deg = np.bincount(u[used], minlength=n + 1) + np.bincount(v[used], minlength=n + 1)
        assert np.array_equal((deg % 2 == 1)[:-1], odd[:-1])


def test_session_refuses_weights_past_fusion_blossoms_sums_and_stays_usable():
    """Weights whose integer sum could overflow raise ValueError (the search then
    solves afresh), at the first solve and after a small change alike; a solve
    with sane weights afterwards is still right."""
    from fem_adapt.tjoin import _SESSION_BIG

    n = 4
    # Twelve more copies of the edge 0-4: enough edges that one change is
    # converted on its own.
    u = np.array([0, 1, 2, 0, 1] + [0] * 12)
    v = np.array([1, 2, 3, 4, 4] + [4] * 12)
    odd = np.array([True, False, False, True, False])
    weight = np.ones(u.size)
    g = StripGraph(
        n_nodes=n + 1,
        u=u,
        v=v,
        weight=weight,
        label=np.arange(u.size),
        face=np.zeros(u.size, dtype=np.int64),
        odd=odd,
    )
    huge = weight.copy()
    huge[2] = _SESSION_BIG  # times 2 (even integers) alone passes the limit
    with pytest.raises(ValueError, match="too large"):
        TJoinSession(g, 1, localize=False).solve(huge, odd)
    session = TJoinSession(g, 1, localize=False)
    assert float(weight[session.solve(weight, odd)].sum()) == 3.0  # the path 0-1-2-3
    with pytest.raises(ValueError, match="too large"):
        session.solve(huge, odd)
    cheap = weight.copy()
    cheap[[0, 1, 2]] = 0.5
    assert float(cheap[session.solve(cheap, odd)].sum()) == 1.5


@pytest.mark.parametrize("stable", [False, True])
def test_a_penalty_beyond_the_integer_weights_is_named(stable):
    """c = 1e12 had ended in fusion-blossom's OverflowError (an internal error in the
    CLI); 1e9 still solves."""
    from fem_adapt import InvalidProblemError, formulate, solve
    from fem_adapt.meshes import grid
    from fem_adapt.stable import refine_stable

    mesh = grid(8, 8)
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    split = np.hypot(*(mid - 0.5)) < 0.2

    def run(c):
        if stable:
            return refine_stable(mesh, split, c=c).refined.solution
        return solve(formulate(mesh, split, c=c))

    assert run(1e9).optimal
    with pytest.raises(InvalidProblemError, match=r"cost of 1e\+12 .* at most 1.07e\+09"):
        run(1e12)


def test_cache_splits_the_small_components_sessions_by_their_weight_sum(monkeypatch):
    """One kept session over all small components had passed fusion-blossom's
    sum limit (ValueError, and the stable search solved afresh from there on)."""
    from fem_adapt import tjoin
    from fem_adapt.tjoin import fresh_tjoin

    monkeypatch.setattr(tjoin, "_SESSION_BIG", 2**12)  # 100 components of 72 units each
    m = 100
    a = np.arange(m) * 2
    b = 2 * m  # the boundary node
    u = np.concatenate([a, a, a + 1])
    v = np.concatenate([a + 1, np.full(m, b), np.full(m, b)])
    weight = np.full(u.size, 3.0)
    odd = np.zeros(b + 1, dtype=bool)
    odd[a] = True
    g = StripGraph(
        n_nodes=b + 1,
        u=u,
        v=v,
        weight=weight.copy(),
        label=np.arange(u.size),
        face=np.zeros(u.size, dtype=np.int64),
        odd=odd,
    )
    cache = TJoinCache(g, 4)
    cache.seed(weight, odd, fresh_tjoin(g, weight, odd))
    rng = np.random.default_rng(3)
    for _ in range(4):
        weight = weight.copy()
        weight[rng.choice(u.size, size=5, replace=False)] = rng.choice([0.25, 1.0, 5.0], size=5)
        used = cache.solve(weight, odd)
        assert float(weight[used].sum()) == pytest.approx(
            float(weight[fresh_tjoin(g, weight, odd)].sum())
        )
    assert len(cache._small) > 1


@settings(max_examples=200, deadline=None)
@given(n_keys=st.integers(1, 50), data=st.data())
def test_counting_order_is_numpys_stable_argsort(n_keys, data):
    """The cache's counting sort of component labels gives numpy's stable order
    (ties in their first order), for any labels, repeats and empty ones included."""
    from fem_adapt.tjoin import _counting_order

    key = np.array(data.draw(st.lists(st.integers(0, n_keys - 1), max_size=300)), dtype=np.int64)
    order = _counting_order(key, n_keys)
    assert order.dtype == np.int64
    assert np.array_equal(order, np.argsort(key, kind="stable"))
