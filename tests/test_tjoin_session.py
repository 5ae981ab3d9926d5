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
