"""Exact solver: minimum T-join on the strip graph.

The T-join is solved as a minimum-weight perfect matching with a free boundary
(fusion-blossom's virtual vertices, or PyMatching's boundary).

Localisation
------------
The strip graph of a large mesh is mostly irrelevant: only the part near the
odd nodes T can matter. We solve a *relaxation* on a ball ``B_r`` around T in
which everything outside the ball is contracted into one extra free node
``Omega``. Contracting non-T nodes and dropping their parity can only lower the
optimum, so the relaxation's value is a lower bound; if its optimal T-join uses
no edge to ``Omega`` it is a T-join of the full graph with that value, hence
optimal. Otherwise the radius doubles. No assumption about the ball's shape is
needed for exactness, so the radius is a pure performance choice.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from fractions import Fraction
from math import lcm
from typing import TYPE_CHECKING

import numpy as np
from scipy.sparse import coo_matrix, csc_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from .errors import InfeasibleRefinementError, InvalidProblemError, SolverError
from .formulation import RefinementProblem, evaluate
from .solution import RefinementSolution, make_solution
from .stripgraph import StripGraph, flip_parity, strip_graph

if TYPE_CHECKING:
    from .matchworker import MatchingWorker

__all__ = ["solve_tjoin", "min_tjoin", "BACKENDS", "TJoinSession", "TJoinCache"]

log = logging.getLogger(__name__)

BACKENDS = ("auto", "fusion-blossom", "pymatching")

# ``backend="auto"``: fusion-blossom's solve time grows with the integer weights
# (measured: 0.05 s at scale 1, 0.3 s at scale 64 on one 27k-node stable
# relaxation), PyMatching's does not (0.08 s for both); fractional costs, such as
# Lagrangian multipliers, go to PyMatching.
_AUTO_SCALE = 4

# fusion-blossom stores weights as 32-bit integers; keep every sum well inside.
_WEIGHT_BUDGET = 2**29

# The largest integer weight of one matching edge (fusion-blossom: 32 bits), and
# of all of a matching (its dual sum is 32 bits too); PyMatching's per edge.
_MAX_EDGE_WEIGHT = 2**31 - 1
_PYMATCHING_MAX_WEIGHT = 2**24 - 1

# Removed edges in a :class:`TJoinSession` weigh this, and every finite sum of a
# session's weights stays below it (else the session gives way to min_tjoin):
# fusion-blossom keeps 8 times the weights in 32-bit integers.
_SESSION_BIG = 2**24
# A ball this large (share of the graph) that escapes gives way to the whole graph.
_ESCAPED_WHOLE = 0.1
# A first ball covering this share of the graph becomes the whole graph: T this
# dense on L-shape rounds escapes (strips through faces where no y may turn are
# long), and the escaped ball costs a fifth of the whole solve on top.
_DENSE_WHOLE = 0.12
# With ``min_tjoin(whole=False)`` a first ball larger than this fraction of the
# graph is not tried: the caller's own whole-graph solve (kept for later
# solves) costs little more, and a ball that large that escapes is wasted
# (1.5 s of an 8.3e5-quad stable round's 11.6% ball). That holds where strips
# are long: more than ``_LONG_STRIPS`` of the nodes have degree <= 2 (faces with
# no turn edge), 41 to 53% on adaptive L-shape rounds. On graphs of short
# strips (1 to 8% on grid rounds) balls mostly hold their T-join and the first
# one may cover ``_DENSE_WHOLE``: on 1e4-quad grid rounds (5.5% and 10.2% balls)
# the caller's whole-graph solvers cost 3 to 4 times the ball's solve.
_DENSE_CALLER = 0.05
_LONG_STRIPS = 0.2
#: TJoinCache: components with at least this many nodes get a solver of their own.
_LARGE_COMPONENT = 2000
#: TJoinCache with a worker: components this large may be matched there (a
#: request costs about a millisecond of pickling and pipes).
_REMOTE_COMPONENT = 20000
#: The worker's nodes against this process's, which also runs the search.
_REMOTE_SHARE = 1.0

# ``reduce="auto"`` contracts the graph when this share of its nodes has degree <= 2.
_REDUCE_FRACTION = 0.5


def _integer_scale(weights: np.ndarray, total: float) -> tuple[int, bool]:
    """A factor q making ``q * weights`` integers, and whether that is exact.

    Costs that are simple fractions (0.5, 0.1, 2/3) are represented exactly;
    otherwise they are rounded to the finest grid the weight budget allows and
    the result is flagged as not proven optimal.
    """
    values = np.unique(weights)
    cap = max(1, int(_WEIGHT_BUDGET // max(total, 1.0)))
    if values.size <= 256:
        q = 1
        exact = True
        for v in values.tolist():
            frac = Fraction(v).limit_denominator(1000)
            if abs(float(frac) - v) > 1e-12 * max(1.0, abs(v)):
                exact = False
                break
            q = lcm(q, frac.denominator)
        if exact and q <= cap:
            return q, True
    q = 1 << max(0, min(20, cap.bit_length() - 1))
    return q, bool(np.all(np.abs(np.round(weights * q) - weights * q) < 1e-9))


def _dedupe(a: np.ndarray, b: np.ndarray, w: np.ndarray, n: int) -> np.ndarray:
    """Indices keeping one cheapest edge among parallel ones."""
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    key = lo * n + hi
    order = np.lexsort((w, key))
    first = np.ones(order.size, dtype=bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    return order[first]


def _metric(g: StripGraph, weight: np.ndarray | None = None, symmetric: bool = False) -> csr_matrix:
    """``g`` without its boundary node and removed (infinite) edges as a CSR
    matrix of ``weight`` (default ``g.weight``), for balls around T.

    ``symmetric=True`` stores every edge both ways, for ``dijkstra(directed=True)``
    (which does not transpose the matrix on every call, as ``directed=False``
    does). Parallel edges add up either way: a ball only steers the solve.
    """
    weight = g.weight if weight is None else weight
    keep = (g.v != g.boundary_node) & np.isfinite(weight)
    u, v, w = g.u[keep], g.v[keep], np.maximum(weight[keep], 1e-9)
    if symmetric:
        u, v, w = np.concatenate([u, v]), np.concatenate([v, u]), np.concatenate([w, w])
    return coo_matrix((w, (u, v)), shape=(g.n_nodes, g.n_nodes)).tocsr()


#: Passes of :func:`_ball_exceeds` at most (each one over all the edges).
_BALL_PASSES = 4
#: :func:`_ball_exceeds` tries only a T with at least ``1 / _BALL_GROWTH`` of the limit.
_BALL_GROWTH = 16


def _ball_exceeds(g: StripGraph, odd: np.ndarray, radius: float, limit: float) -> bool:
    """Whether the ball of ``radius`` around the nodes ``odd`` (``g``'s weights,
    without its boundary node) surely holds more than ``limit`` nodes.

    Grows a part of that ball breadth first, a pass over the edges per step,
    along edges of weight at most 1 only and counting each as 1 (so a node
    reached in ``d <= radius`` steps is within ``radius``), for at most
    ``_BALL_PASSES`` steps. True only when that part already holds more than
    ``limit`` nodes; False says nothing. A dense T on an adaptive round (5% of
    a 2.9e5-quad round's nodes are odd) fills a too dense ball in a step or
    two, for a few ms instead of the 0.1 s of the ball's CSR and Dijkstra.
    """
    inside = np.zeros(g.n_nodes, dtype=bool)
    inside[odd] = True
    inside[g.boundary_node] = False
    count = int(np.count_nonzero(inside))
    if count > limit:
        return True
    if count * _BALL_GROWTH < limit:
        # A sparse T would take every pass to learn nothing (0.08 s on a 1e6-quad
        # segment round); a dense one (4 to 5% of an adaptive round's nodes
        # against a limit of 5 to 12%) fills the limit in a step or two. False
        # is always safe: the caller's own ball decides.
        return False
    short = (g.weight <= 1.0) & (g.v != g.boundary_node)
    u, v = g.u[short], g.v[short]
    for _ in range(min(int(np.floor(radius)), _BALL_PASSES)):
        reach_v = inside[u]
        reach_u = inside[v]
        inside[v[reach_v]] = True
        inside[u[reach_u]] = True
        grown = int(np.count_nonzero(inside))
        if grown > limit:
            return True
        if grown == count:
            return False
        count = grown
    return False


def _inner_components(g: StripGraph) -> np.ndarray:
    """(n_nodes,) component label of each node of ``g`` without its boundary node
    (whose edges join nothing; it is a component of its own): the parts whose
    minimum T-joins are independent."""
    b = g.boundary_node
    inner = (g.u != b) & (g.v != b)
    n = g.n_nodes
    ones = np.ones(int(inner.sum()), dtype=np.int8)
    _, comp = connected_components(
        coo_matrix((ones, (g.u[inner], g.v[inner])), shape=(n, n)), directed=False
    )
    return comp


def _edge_degrees(n: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.bincount(u, minlength=n) + np.bincount(v, minlength=n)


def _series_step(
    n: int, u: np.ndarray, v: np.ndarray, w: np.ndarray, through: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Replace each run of ``through`` nodes (degree 2) by one edge; see :func:`_reduce`.

    Returns the new ``u, v, w`` and, per old edge, its new edge or -1.
    """
    in_u, in_v = through[u], through[v]
    inner = in_u & in_v
    _, lab = connected_components(
        coo_matrix((np.ones(int(inner.sum()), dtype=np.int8), (u[inner], v[inner])), shape=(n, n)),
        directed=False,
    )
    run = in_u | in_v
    run_of_edge = np.where(in_u, lab[u], lab[v])
    # Each path of through nodes has exactly two edges out; a cycle has none.
    out = np.flatnonzero(in_u ^ in_v)
    out = out[np.argsort(run_of_edge[out], kind="stable")]
    end = np.where(in_u[out], v[out], u[out])
    first, second = out[0::2], out[1::2]
    runs = run_of_edge[first]
    if not np.array_equal(runs, run_of_edge[second]):  # pragma: no cover - invariant
        raise SolverError("internal error: a run of degree-2 nodes without two ends")
    a, b = end[0::2], end[1::2]
    run_weight = np.bincount(run_of_edge[run], weights=w[run], minlength=n)[runs]
    direct = np.flatnonzero(~run)
    new_u = np.concatenate([u[direct], a])
    new_v = np.concatenate([v[direct], b])
    new_w = np.concatenate([w[direct], run_weight])
    index_of_run = np.full(n, -1, dtype=np.int64)
    index_of_run[runs] = direct.size + np.arange(runs.size)
    new_edge = np.where(run, index_of_run[run_of_edge], -1)
    new_edge[direct] = np.arange(direct.size)
    return new_u, new_v, new_w, new_edge


def _reduce(g: StripGraph) -> tuple[StripGraph, np.ndarray, np.ndarray, float]:
    """Shrink ``g`` to its branch nodes without changing its minimum T-joins.

    Three exact reductions for non-negative weights, repeated while they apply:

    * a node of degree 1 in T is left odd without its edge, so the edge is in
      every T-join: it is taken, and the parity of its other end flips;
    * a node outside T of degree 1 is in no T-join (it would be left odd), so it
      goes with its edge;
    * a node outside T of degree 2 is in a T-join with both its edges or with
      neither, so a run of such nodes becomes one edge weighing the run's sum
      (a closed run is in no minimum T-join and goes).

    Loops and all but the cheapest of parallel edges go too. Adaptive marks
    give strip graphs that are mostly such runs and leaves (strips crossing
    faces where no y may turn), so this removes most nodes before the matching.

    Returns
    -------
    reduced : StripGraph
        ``label`` is the identity; ``node_face`` maps reduced nodes to faces;
        ``odd`` is T after the forced edges.
    group : (K,) int array
        For each edge of ``g``, the edge of ``reduced`` it is part of, or -1.
    forced : (K,) bool array
        Edges of ``g`` in every T-join.
    forced_weight : float
        Their total weight.
    """
    n = g.n_nodes
    u, v, w = g.u, g.v, g.weight
    odd = g.odd.copy()
    forced_weight = 0.0
    free = np.zeros(n, dtype=bool)
    free[g.boundary_node] = True
    nodes = np.arange(n)  # original id of each current node
    # Each pass maps the current edges to the next ones (-1: gone), and may force
    # some of them first. The maps are composed once at the end, from the last
    # (small) edge set back to the first, instead of relabelling every original
    # edge on every pass.
    steps: list[tuple[np.ndarray, np.ndarray | None]] = []

    def keep_only(keep: np.ndarray, taken: np.ndarray | None = None) -> None:
        nonlocal u, v, w
        new_edge = np.full(u.size, -1, dtype=np.int64)
        new_edge[keep] = np.arange(int(keep.sum()))
        steps.append((new_edge, taken))
        u, v, w = u[keep], v[keep], w[keep]

    for _ in range(200):
        deg = _edge_degrees(n, u, v)
        leaf = (deg == 1) & ~free
        changed = False
        if leaf.any():
            take = (leaf & odd)[u] | (leaf & odd)[v]
            taken = np.flatnonzero(take)
            forced_weight += float(w[taken].sum())
            flip_parity(odd, u[taken], v[taken])
            odd[free] = False
            keep_only(~(take | leaf[u] | leaf[v]), take)
            deg = _edge_degrees(n, u, v)
            changed = True
        through = (deg == 2) & ~odd & ~free
        if through.any():
            u, v, w, new_edge = _series_step(n, u, v, w, through)
            steps.append((new_edge, None))
            changed = True
            # Runs may close into loops or run parallel: loops never help, and of
            # parallel edges only the cheapest can.
            keep = np.zeros(u.size, dtype=bool)
            keep[_dedupe(u, v, w, n)] = True
            keep &= u != v
            if not keep.all():
                keep_only(keep)
        if not changed:
            break
        # Renumber the nodes still in play (free node last) so later passes cost
        # what is left, not the whole graph.
        deg = _edge_degrees(n, u, v)
        alive = ((deg > 0) | odd) & ~free
        if alive.sum() < 0.5 * n:
            index = np.full(n, -1, dtype=np.int64)
            index[alive] = np.arange(int(alive.sum()))
            index[free] = int(alive.sum())
            u, v = index[u], index[v]
            odd = np.append(odd[alive], False)
            nodes = np.append(nodes[alive], nodes[free])
            n = nodes.size
            free = np.zeros(n, dtype=bool)
            free[-1] = True
    if not steps:  # nothing to reduce (every face may turn, as on a first round)
        return g, np.arange(g.u.size, dtype=np.int64), np.zeros(g.u.size, dtype=bool), 0.0
    # Back from the final edges: group = final edge of each original one (or -1),
    # forced = taken on some pass (itself or the run it was merged into).
    group = np.arange(u.size, dtype=np.int64)
    forced = np.zeros(u.size, dtype=bool)
    for new_edge, taken in reversed(steps):
        if group.size:
            alive_e = new_edge >= 0
            at = np.maximum(new_edge, 0)
            forced = alive_e & forced[at]
            group = np.where(alive_e, group[at], -1)
        else:  # every edge went (or was forced) on this pass
            forced = np.zeros(new_edge.size, dtype=bool)
            group = np.full(new_edge.size, -1, dtype=np.int64)
        if taken is not None:
            forced |= taken

    deg = _edge_degrees(n, u, v)
    alive = ((deg > 0) | odd) & ~free
    keep_nodes = np.append(np.flatnonzero(alive), np.flatnonzero(free))
    index = np.full(n, -1, dtype=np.int64)
    index[keep_nodes] = np.arange(keep_nodes.size)
    ru, rv = index[u], index[v]
    b = keep_nodes.size - 1
    swap = ru == b
    ru, rv = np.where(swap, rv, ru), np.where(swap, ru, rv)
    reduced = StripGraph(
        n_nodes=int(keep_nodes.size),
        u=ru,
        v=rv,
        weight=w,
        label=np.arange(u.size, dtype=np.int64),
        face=np.empty(0, dtype=np.int64),
        odd=odd[keep_nodes],
        node_face=g.node_face[nodes[keep_nodes]],
    )
    return reduced, group, forced, forced_weight


def _infeasible(problem: RefinementProblem, faces: np.ndarray) -> InfeasibleRefinementError:
    topo = problem.topology
    faces = np.unique(faces)
    fe = topo.face_edges[:, faces].ravel()
    constrained = np.unique(fe[problem.mandatory[fe] | problem.forbidden[fe]])
    return InfeasibleRefinementError(
        "no conforming refinement exists: these faces need an odd number of further splits "
        "but every way out is forbidden (forbidden edges or no-y faces)",
        faces=faces,
        edges=constrained,
    )


class _Subgraph:
    """A ball of the strip graph with free nodes ``boundary`` and ``omega``."""

    def __init__(self, g: StripGraph, inside: np.ndarray):
        self.nodes = np.flatnonzero(inside)
        n = self.nodes.size
        local = np.full(g.n_nodes, -1, dtype=np.int64)
        local[self.nodes] = np.arange(n)
        # Markers for the two kinds of free node until edges get their own.
        self.boundary, self.omega = n, n + 1
        v_is_b = g.v == g.boundary_node
        u_in = inside[g.u]
        v_in = inside[g.v] & ~v_is_b
        lu = local[g.u]
        lv = np.where(v_is_b, self.boundary, local[g.v])
        regular = u_in & (v_in | v_is_b)
        rim_u = u_in & ~v_in & ~v_is_b
        rim_v = v_in & ~u_in
        a = np.concatenate([lu[regular], lu[rim_u], lv[rim_v]])
        b = np.concatenate(
            [lv[regular], np.full(rim_u.sum(), self.omega), np.full(rim_v.sum(), self.omega)]
        )
        idx = np.concatenate(
            [np.flatnonzero(regular), np.flatnonzero(rim_u), np.flatnonzero(rim_v)]
        )
        keep = _dedupe(a, b, g.weight[idx], n + 2)
        a, b, self.edge = a[keep], b[keep], idx[keep]
        self.kind = np.where(b == self.omega, 2, np.where(b == self.boundary, 1, 0))
        # Every edge to a free node gets a free node of its own: the optimum is the
        # same (a path through a free node is two paths ending there) and
        # fusion-blossom slows down badly on one virtual vertex of huge degree.
        to_free = np.flatnonzero(self.kind > 0)
        b = b.copy()
        b[to_free] = n + np.arange(to_free.size)
        self.a, self.b = a, b
        self.weight = g.weight[self.edge]
        self.n = n
        self.n_total = n + to_free.size

    def unmatchable(self, odd_local: np.ndarray) -> np.ndarray:
        """Odd nodes in components with odd |T| and no free node (cannot be matched)."""
        comp, has_free = _free_components(self.n, self.a, self.b)
        return self.nodes[_unmatched(comp, has_free, odd_local)]


def _free_components(n: int, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Components of nodes ``0..n-1`` under the edges ``(a, b)`` with ``b < n``, and
    whether each touches an edge to a free vertex (``b >= n``; ``a`` is always < n)."""
    inner = b < n
    _, comp = connected_components(
        coo_matrix((np.ones(int(inner.sum()), dtype=np.int8), (a[inner], b[inner])), shape=(n, n)),
        directed=False,
    )
    has_free = np.zeros(int(comp.max(initial=-1)) + 1, dtype=bool)
    has_free[comp[a[~inner]]] = True
    return comp, has_free


def _unmatched(comp: np.ndarray, has_free: np.ndarray, odd_local: np.ndarray) -> np.ndarray:
    """The odd nodes of components with an odd count of them and no free vertex."""
    t_count = np.bincount(comp[odd_local], minlength=has_free.size)
    bad = (t_count % 2 == 1) & ~has_free
    return odd_local[bad[comp[odd_local]]]


def _match_fusion(sub: _Subgraph, odd_local: np.ndarray, q: int) -> tuple[np.ndarray, float]:
    import fusion_blossom as fb

    # Weights are positive (zero-cost edges were contracted) unless rounding hit 0;
    # fusion-blossom wants them even (it panicked on rounded odd ones).
    w = 2 * np.maximum((q * sub.weight).round(), 1).astype(np.int64)
    edges = list(zip(sub.a.tolist(), sub.b.tolist(), w.tolist(), strict=True))
    init = fb.SolverInitializer(sub.n_total, edges, list(range(sub.n, sub.n_total)))
    solver = fb.SolverSerial(init)
    solver.solve(fb.SyndromePattern(odd_local.tolist()))
    used = np.asarray(solver.subgraph(), dtype=np.int64)
    primal = int(w[used].sum())
    if primal > _MAX_EDGE_WEIGHT:
        # Its dual sum (32 bits) has overflowed: the matching is not proved.
        raise InvalidProblemError(
            f"the optimum costs about {primal / (2 * q):.4g} (splits plus penalties), beyond "
            f"fusion-blossom's 32-bit sums ({_MAX_EDGE_WEIGHT / (2 * q):.4g}): use a smaller "
            "c, no_y to bar y-configurations, or solver 'milp'"
        )
    dual = solver.sum_dual_variables() / (2 * q)
    return used, float(dual)


def _match_pymatching(sub: _Subgraph, odd_local: np.ndarray, q: int) -> tuple[np.ndarray, float]:
    try:
        import pymatching
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise SolverError("backend 'pymatching' needs PyMatching: pip install PyMatching") from exc
    n = sub.n
    k = sub.a.size
    # Columns are edges; a column with one row is an edge to PyMatching's boundary.
    to_free = sub.b >= n
    rows = np.concatenate([sub.a, sub.b[~to_free]])
    cols = np.concatenate([np.arange(k), np.flatnonzero(~to_free)])
    h = csc_matrix((np.ones(rows.size, dtype=np.uint8), (rows, cols)), shape=(n, k))
    weights = np.maximum((q * sub.weight).round(), 0).astype(np.float64)
    matching = pymatching.Matching(h, weights=weights)
    syndrome = np.zeros(n, dtype=np.uint8)
    syndrome[odd_local] = 1
    correction = matching.decode(syndrome)
    used = np.flatnonzero(correction)
    return used, float(weights[used].sum() / q)


def _has_pymatching() -> bool:
    try:
        import pymatching  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the environment
        return False
    return True


def min_tjoin(
    g: StripGraph,
    *,
    backend: str = "auto",
    localize: bool = True,
    radius: float | None = None,
    reduce: bool | str = "auto",
    whole: bool = True,
    scale: tuple[int, bool] | None = None,
) -> tuple[np.ndarray, float, dict]:
    """Minimum T-join of a strip graph with non-negative weights.

    Parameters
    ----------
    g : StripGraph
    backend, localize, radius, reduce
        As for :func:`solve_tjoin`.
    whole : bool
        Whether a localized solve may end on the whole graph (when T is too
        dense for a ball, or the ball escaped and is already large); False
        raises :class:`WholeGraph` there instead, for a caller that matches
        the whole graph better its own way (before reducing the graph when
        the first ball of the graph as it is is too dense already).
    scale : (int, bool), optional
        ``_integer_scale`` of ``g``'s weights, for a caller that has it already
        (it sorts all the weights: 0.13 s for 3e6 of them).

    Returns
    -------
    used : (K,) int array
        Indices into ``g``'s edge arrays of the T-join's edges.
    value : float
        Its weight (the matching's dual value, in the units of ``g.weight``).
    info : dict
        Rounds, subgraph size, weight scale, and whether the costs were exact.

    Raises
    ------
    _Unmatchable
        Carrying the faces (``g.node_face``) of odd components without a free node.
    WholeGraph
        With ``whole=False``, before a solve on the whole graph.
    """
    if backend not in BACKENDS:
        raise InvalidProblemError(f"backend must be one of {BACKENDS}, got {backend!r}")
    odd = np.flatnonzero(g.odd)
    info: dict = {"backend": backend, "graph_nodes": g.n_nodes, "graph_edges": int(g.u.size)}
    if odd.size == 0:
        info.update(rounds=0, subgraph_nodes=0, odd_nodes=0, scale=1, exact_costs=True)
        return np.empty(0, dtype=np.int64), 0.0, info
    q, exact = scale if scale is not None else _integer_scale(g.weight, float(g.weight.sum()))
    max_weight = float(g.weight.max(initial=1.0))
    if backend == "auto":
        fine = q > _AUTO_SCALE and _has_pymatching()
        # PyMatching's weights stop at 2^24 - 1; fusion-blossom's at 2^31.
        fits = q * max_weight <= _PYMATCHING_MAX_WEIGHT
        backend = "pymatching" if fine and fits else "fusion-blossom"
        info["backend"] = backend
    match = _match_fusion if backend == "fusion-blossom" else _match_pymatching
    if backend == "pymatching":
        q = _pymatching_scale(q, exact, max_weight)
    if 2 * q * max_weight > _MAX_EDGE_WEIGHT:
        # fusion-blossom takes 32-bit weights (it raised OverflowError); PyMatching
        # would round the unit splits away next to such a weight.
        raise InvalidProblemError(
            f"a cost of {max_weight:g} (a y-configuration penalty c, relative to a split's 1) "
            f"is beyond the T-join's integer weights, which allow at most "
            f"{_MAX_EDGE_WEIGHT / (2 * q):.3g}: use a smaller c (above the number of edges "
            "it only ranks refinements by their y count anyway), no_y to bar "
            "y-configurations, or solver 'milp'"
        )
    runs = 0.0  # the share of nodes on runs (degree <= 2), where it matters
    if reduce == "auto" or not whole:
        runs = np.count_nonzero(_edge_degrees(g.n_nodes, g.u, g.v) <= 2) / g.n_nodes
    if reduce == "auto":
        # Worth a pass only where runs are common (y barred from many faces); on a
        # first round nearly every node branches through its turn edge.
        reduce = bool(runs > _REDUCE_FRACTION)
    if whole:
        dense = _DENSE_WHOLE
    else:
        dense = _DENSE_CALLER if runs > _LONG_STRIPS else _DENSE_WHOLE
    # A pair joined through a y costs about c plus a few splits while escaping
    # costs the radius twice, so about c / 2 certifies typical instances at once.
    r = radius if radius is not None else 4.0 + 0.5 * max_weight
    if localize and not whole and _ball_exceeds(g, odd, r, dense * g.n_nodes):
        raise WholeGraph
    if reduce and localize and not whole:
        # Reducing cost more than the whole search on small adaptive rounds, whose
        # balls are too dense anyway. The ball of the graph as it is holds a
        # smaller share of it than the reduced graph's ball does (L-shape rounds
        # of 1e4 to 3e5 quads: 24% against 36%, down to 15% against 15%), so a
        # dense one here is final.
        dist = dijkstra(_metric(g), directed=False, indices=odd, limit=r, min_only=True)
        if np.count_nonzero(np.isfinite(dist)) > dense * g.n_nodes:
            raise WholeGraph
    forced = np.zeros(g.u.size, dtype=bool)
    forced_weight = 0.0
    group = np.arange(g.u.size, dtype=np.int64)
    if reduce:
        g, group, forced, forced_weight = _reduce(g)
        if backend == "pymatching":  # a run of edges became one edge of their sum
            q = _pymatching_scale(q, exact, float(g.weight.max(initial=1.0)))
    odd = np.flatnonzero(g.odd)
    info.update(reduced_nodes=g.n_nodes, reduced_edges=int(g.u.size))
    if odd.size == 0:
        info.update(rounds=0, subgraph_nodes=0, odd_nodes=0, scale=q, exact_costs=exact)
        return np.flatnonzero(forced), forced_weight, info
    if localize and odd.size > dense * g.n_nodes:
        # The first ball holds T itself, so it is too dense already (5% of the
        # nodes on a 3e5-quad stable round): its CSR and Dijkstra would be wasted.
        localize = False
    if localize:
        graph = _metric(g)
    rounds = 0
    while True:
        rounds += 1
        if localize:
            dist = dijkstra(graph, directed=False, indices=odd, limit=r, min_only=True)
            inside = np.isfinite(dist)
            if inside.sum() > (0.4 if rounds > 1 else dense) * g.n_nodes:
                # Most of the graph already: one solve of all of it beats more doublings.
                localize = False
                inside[:] = True
        else:
            inside = np.ones(g.n_nodes, dtype=bool)
        if not localize and not whole:
            raise WholeGraph
        inside[g.boundary_node] = False
        sub = _Subgraph(g, inside)
        local = np.full(g.n_nodes, -1, dtype=np.int64)
        local[sub.nodes] = np.arange(sub.n)
        odd_local = local[odd]
        bad_nodes = sub.unmatchable(odd_local)
        if bad_nodes.size:
            raise _Unmatchable(g.node_face[bad_nodes])
        used, dual = match(sub, odd_local, q)
        escaped = bool(np.any(sub.kind[used] == 2))
        log.debug(
            "tjoin round %d: radius %s, %d of %d nodes, %d odd, omega used: %s",
            rounds,
            r if localize else "inf",
            sub.n,
            g.n_nodes - 1,
            odd.size,
            escaped,
        )
        if not escaped:
            break
        if not localize:  # pragma: no cover - the full graph has no omega edges
            raise SolverError("internal error: omega used on the full graph")
        r *= 2.0
        if sub.n > _ESCAPED_WHOLE * g.n_nodes:
            # Odd nodes this dense that still escape sit on long strips (faces
            # where no y may turn): doubling again would cover most of the graph.
            localize = False
    info.update(
        rounds=rounds,
        radius=float(r) if localize else np.inf,
        subgraph_nodes=int(sub.n),
        odd_nodes=int(odd.size),
        scale=q,
        exact_costs=exact,
    )
    in_join = np.zeros(g.u.size, dtype=bool)
    in_join[sub.edge[used]] = True
    joined = forced | ((group >= 0) & in_join[np.maximum(group, 0)])
    return np.flatnonzero(joined), dual + forced_weight, info


class _FusionPanic(Exception):
    """fusion-blossom panicked (a Rust panic surfaces as a BaseException)."""


def _pymatching_scale(q: int, exact: bool, max_weight: float) -> int:
    """The integer scale for PyMatching, whose weights stop at 2^24 - 1.

    Rounded costs (``exact`` False: nothing is proved with them anyway) take the
    finest power of two that fits; exact ones that do not fit raise (zero
    weights, which fusion-blossom cannot take, leave no other backend).
    """
    if q * max_weight <= _PYMATCHING_MAX_WEIGHT:
        return q
    if not exact and max_weight <= _PYMATCHING_MAX_WEIGHT:
        return 1 << max(0, int(np.floor(np.log2(_PYMATCHING_MAX_WEIGHT / max_weight))))
    raise InvalidProblemError(
        f"a cost of {max_weight:g} at the integer scale {q} is beyond PyMatching's "
        f"weights (at most {_PYMATCHING_MAX_WEIGHT}): use backend 'fusion-blossom' if "
        "no weight is zero, costs with a smaller common denominator, or solver 'milp'"
    )


def fresh_tjoin(g: StripGraph, weight: np.ndarray, odd: np.ndarray, backend: str = "auto"):
    """A minimum T-join of ``g``'s edges for ``weight`` (``inf``: absent) and T = ``odd``.

    One :func:`min_tjoin` on a graph built for this solve. Negative weights use
    the standard transformation, as in :class:`TJoinSession`; zero weights go to
    PyMatching (fusion-blossom takes none). Returns a (K,) bool mask.
    """
    neg = np.flatnonzero(weight < 0)
    odd = odd.copy()
    if neg.size:  # taken by default; the matching may drop them at |w|
        flip_parity(odd, g.u[neg], g.v[neg])
        weight = np.abs(weight)
    odd[g.boundary_node] = False
    keep = np.flatnonzero(np.isfinite(weight))
    w = weight[keep]
    sub = StripGraph(
        n_nodes=g.n_nodes,
        u=g.u[keep],
        v=g.v[keep],
        weight=w,
        label=g.label[keep],
        face=g.face,
        odd=odd,
        node_face=g.node_face,
    )
    used, _, _ = min_tjoin(sub, backend="pymatching" if np.any(w == 0) else backend)
    mask = np.zeros(g.u.size, dtype=bool)
    mask[keep[used]] = True
    mask[neg] ^= True
    return mask


class TJoinSession:
    """Minimum T-joins of one strip graph's edge set under changing weights and T.

    Building fusion-blossom's graph (Python lists, initializer, solver) costs as
    much as a solve on it; a branch and bound solves hundreds of T-joins on one
    edge set whose weights and odd set change a little each time. The session
    builds the solver once and passes each solve's changes as fusion-blossom
    dynamic weights.

    * An infinite weight removes an edge: it gets a weight no T-join of the
      other edges reaches, and a T-join that needs one raises
      :class:`_Unmatchable`.
    * Negative weights use the standard transformation (the edge is taken by
      default, its ends change parity, and the matching may drop it at ``|w|``).
    * Parallel edges are one matching edge weighing the cheapest of them (two
      parallel edges in a T-join form a cycle, which never pays), so the
      matching's edge stays the cheapest whatever the weights do.
    * The matching runs on a ball around T with an ``Omega`` exit as
      :func:`min_tjoin` does; a T outside the ball or a used exit rebuilds the
      session on a ball twice as wide.
    * fusion-blossom 0.2 panics on some graphs with zero weights; such a solve
      goes to PyMatching (:func:`fresh_tjoin`) and the next one builds afresh.

    Parameters
    ----------
    g : StripGraph
        The edge set (``u``, ``v``) and the first weights and T.
    scale : int
        Every weight times ``scale`` must be an integer (``_integer_scale``);
        a weight that is not raises :class:`ValueError`.
    radius : float, optional
        First ball radius (default ``4 + max(w) / 2``); None with
        ``localize=False`` matches on the whole graph.
    """

    def __init__(self, g: StripGraph, scale: int, radius: float | None = None, localize=True):
        self.g = g
        self.q = int(scale)
        finite = g.weight[np.isfinite(g.weight)]
        self.radius = radius if radius is not None else 4.0 + 0.5 * float(finite.max(initial=1.0))
        self.localize = localize
        self._solver = None
        self.builds = 0
        self.solves = 0
        self.fallbacks = 0

    def _integers(self, weight: np.ndarray) -> np.ndarray:
        """fusion-blossom weights (even integers) of ``weight >= 0``; removed edges get BIG.

        Checks only that each weight is a multiple of ``1 / scale``; the caller
        checks the sum (:meth:`_check_sum`).
        """
        w = 2.0 * self.q * weight
        finite = np.isfinite(w)
        wf = np.where(finite, w, 0.0)
        iw = np.rint(wf)
        if np.any(np.abs(iw - wf) > 1e-6):
            raise ValueError("weights must be multiples of 1 / scale")
        return np.where(finite, iw, _SESSION_BIG).astype(np.int64)

    @staticmethod
    def _check_sum(finite_sum: int) -> None:
        if finite_sum >= _SESSION_BIG:
            raise ValueError("weights too large for fusion-blossom's 32-bit sums")

    def _member_weights(self, weight: np.ndarray) -> np.ndarray:
        """The groups' integer weights for ``weight``, converting only the members
        whose weight changed since the last solve (most of a large component's
        edges keep theirs from one solve to the next)."""
        wm = weight[self._member]
        moved = np.flatnonzero(wm != self._wm)
        if moved.size == 0:
            return self._gw
        m = wm.size
        if moved.size > m // 8:
            iw = self._integers(wm)
            isum = int(iw[np.isfinite(wm)].sum())
            self._check_sum(isum)
            gw = np.minimum.reduceat(iw, self._start)
        else:
            new = self._integers(wm[moved])
            old = self._iw[moved]
            isum = self._isum + int(new[np.isfinite(wm[moved])].sum())
            isum -= int(old[np.isfinite(self._wm[moved])].sum())
            self._check_sum(isum)
            iw, gw = self._iw, self._gw  # this session's own arrays: update in place
            iw[moved] = new
            groups = np.unique(self._group_of[moved])
            # The cheapest member of every group that moved, over all its members.
            members, offsets = _segments(self._bounds, groups)
            gw[groups] = np.minimum.reduceat(iw[members], offsets)
        self._wm, self._iw, self._gw, self._isum = wm, iw, gw, isum
        return gw

    def _build(self, weight: np.ndarray, odd: np.ndarray) -> None:
        import fusion_blossom as fb

        g = self.g
        b_node = g.boundary_node
        odd_nodes = np.flatnonzero(odd)
        if self.localize:
            dist = dijkstra(
                _metric(g, weight),
                directed=False,
                indices=odd_nodes,
                limit=self.radius,
                min_only=True,
            )
            inside = np.isfinite(dist)
            if inside.sum() > _DENSE_WHOLE * g.n_nodes:
                self.localize = False
        if not self.localize:
            inside = np.ones(g.n_nodes, dtype=bool)
        inside[b_node] = False
        nodes = np.flatnonzero(inside)
        n = nodes.size
        local = np.full(g.n_nodes, -1, dtype=np.int64)
        local[nodes] = np.arange(n)
        u_in, v_in = inside[g.u], inside[g.v]
        v_is_b = g.v == b_node
        # Edges by their ends in the ball: both, one and the boundary, one and
        # outside (an exit to Omega; ``u`` may be the outside end).
        regular = u_in & v_in
        to_free = (u_in & ~v_in) | (v_in & ~u_in & ~v_is_b)
        a = np.where(u_in, local[g.u], local[g.v])
        # Every free end is its own vertex below; key the exits by (end, kind).
        kind_b = np.where(v_is_b, n, n + 1)
        bb = np.where(regular, local[g.v], kind_b)
        member = np.flatnonzero(regular | to_free)
        lo = np.minimum(a[member], bb[member])
        hi = np.maximum(a[member], bb[member])
        key = lo * (n + 2) + hi
        order = np.argsort(key, kind="stable")
        member = member[order]
        key = key[order]
        if member.size == 0:  # T is there, edges are not
            raise _Unmatchable(g.node_face[odd_nodes])
        start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        k = start.size
        ga, gb = a[member[start]], bb[member[start]]
        free_end = gb >= n
        vb = gb.copy()
        vb[free_end] = n + np.arange(int(free_end.sum()))
        self._nodes, self._inside, self._local = nodes, inside, local
        self._member, self._start = member, start
        self._group_of = np.repeat(np.arange(k), np.diff(np.append(start, member.size)))
        self._exit = np.zeros(k, dtype=bool)
        self._exit[free_end] = gb[free_end] == n + 1
        self._n = n
        self._bounds = np.append(start, member.size)
        self._wm = weight[member]
        iw = self._integers(self._wm)
        self._isum = int(iw[np.isfinite(self._wm)].sum())
        self._check_sum(self._isum)
        group_w = np.minimum.reduceat(iw, start)
        # The weights the solver was built with (dynamic weights are relative to
        # these), and the last solve's.
        self._group_w = group_w
        self._iw, self._gw = iw, group_w.copy()
        edges = list(zip(ga.tolist(), vb.tolist(), group_w.tolist(), strict=True))
        n_total = n + int(free_end.sum())
        # Components of the ball without its free vertices: one with an odd count
        # of T and no free vertex cannot be matched (fusion-blossom panics there).
        self._comp, self._comp_free = _free_components(n, ga, vb)
        init = fb.SolverInitializer(n_total, edges, list(range(n, n_total)))
        self._solver = fb.SolverSerial(init)
        self.builds += 1
        log.debug(
            "tjoin session build %d: %d of %d nodes (radius %s), %d odd",
            self.builds,
            n,
            g.n_nodes - 1,
            self.radius if self.localize else "inf",
            odd_nodes.size,
        )

    def _call(self, method, *args):
        try:
            return method(*args)
        except (KeyboardInterrupt, SystemExit):  # pragma: no cover
            raise
        except BaseException as exc:  # noqa: BLE001 - pyo3 panics derive from BaseException
            self._solver = None
            raise _FusionPanic(str(exc)) from None

    #: Solved in this process (a :class:`~fem_adapt.matchworker.RemoteSession` is not).
    remote = False

    def start(self, weight: np.ndarray, odd: np.ndarray):
        """The function that solves (as :meth:`RemoteSession.start
        <fem_adapt.matchworker.RemoteSession.start>`, which solves meanwhile)."""
        return lambda: self.solve(weight, odd)

    def solve(self, weight: np.ndarray, odd: np.ndarray) -> np.ndarray:
        """Edges of a minimum T-join for ``weight`` (one per edge of ``g``) and T = ``odd``.

        Returns a (K,) bool mask over ``g``'s edges.
        """
        import fusion_blossom as fb

        g = self.g
        b_node = g.boundary_node
        neg = weight < 0
        odd = odd.copy()
        if neg.any():
            flip_parity(odd, g.u[neg], g.v[neg])
            weight = np.abs(weight)
        odd[b_node] = False
        odd_nodes = np.flatnonzero(odd)
        used = np.zeros(g.u.size, dtype=bool)
        if odd_nodes.size == 0:
            return used ^ neg
        while True:
            if self._solver is None or not self._inside[odd_nodes].all():
                self._build(weight, odd)
            local_odd = self._local[odd_nodes]
            bad = _unmatched(self._comp, self._comp_free, local_odd)
            if bad.size:
                raise _Unmatchable(g.node_face[self._nodes[bad]])
            group_w = self._member_weights(weight)
            changed = np.flatnonzero(group_w != self._group_w)
            self._solver.clear()
            try:
                self._call(
                    self._solver.solve,
                    fb.SyndromePattern(
                        defect_vertices=local_odd.tolist(),
                        dynamic_weights=list(
                            zip(changed.tolist(), group_w[changed].tolist(), strict=True)
                        ),
                    ),
                )
                chosen = np.asarray(self._call(self._solver.subgraph), dtype=np.int64)
            except _FusionPanic:
                # fusion-blossom 0.2 panics on some zero weights ("entered unreachable
                # code"): this solve goes to PyMatching, the next builds afresh.
                self.fallbacks += 1
                return fresh_tjoin(g, weight, odd) ^ neg
            self.solves += 1
            blocked = chosen[group_w[chosen] >= _SESSION_BIG]
            if blocked.size:
                # Only removed edges fix T's parity there. The ball is a relaxation of
                # the whole graph, so (exit or not) no T-join of the others exists.
                raise _Unmatchable(g.node_face[g.u[self._member[self._start[blocked]]]])
            if self._exit[chosen].any():
                self.radius *= 2.0
                if self._n > _ESCAPED_WHOLE * g.n_nodes:  # as in min_tjoin
                    self.localize = False
                self._solver = None
                continue
            break
        # The cheapest member of each chosen group (the first of equals).
        if chosen.size:
            members, offsets = _segments(self._bounds, chosen)
            is_min = self._iw[members] == group_w[self._group_of[members]]
            first_min = np.minimum.reduceat(np.where(is_min, members, self._member.size), offsets)
            used[self._member[first_min]] = True
        return used ^ neg


def _counting_order(key: np.ndarray, n_keys: int) -> np.ndarray:
    """``np.argsort(key, kind="stable")`` for integers ``0 <= key < n_keys``.

    A counting sort: building a CSR matrix with ``key`` as rows and positions
    as columns puts each row's columns in their order, in O(len + n_keys)
    (numpy's stable sort of int64 is a merge sort: the two orders of a
    7.9e5-quad stable round's cache, 1.9e6 nodes and 2e6 edges, took 70 ms
    that way and take 30 ms this way).
    """
    m = key.size
    ones = np.ones(m, dtype=np.int8)
    rows = csr_matrix((ones, (key, np.arange(m))), shape=(n_keys, m))
    return rows.indices.astype(np.int64, copy=False)


def _segments(bounds: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``bounds[i]:bounds[i + 1]`` for every ``i`` in ``ids``, concatenated,
    and where each segment starts in the result (for ``reduceat``: ``ids`` non-empty)."""
    sizes = bounds[ids + 1] - bounds[ids]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return np.repeat(bounds[ids] - offsets, sizes) + np.arange(int(sizes.sum())), offsets


def _gather(order: np.ndarray, start: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """``order[start[i]:start[i + 1]]`` for every ``i`` in ``ids``, concatenated."""
    return order[_segments(start, ids)[0]]


class TJoinCache:
    """Minimum T-joins of one edge set, re-solving only the components that changed.

    Without the free boundary node a strip graph falls apart into many
    components (57k on a 110k-face L-shape stable round, the largest with 47k
    of 284k nodes), and a minimum T-join is the union of the components' own.
    A Lagrangian step or a branch changes the weights and T of a few regions
    only, so only the components holding a change are matched again: each large
    one in a :class:`TJoinSession` of its own, kept for the next time it
    changes, and the small ones together in one more session, kept as well:
    it holds the small components live at its first solve, and each solve
    gives it T only in those that changed (the matching never crosses between
    components, whose exits to the boundary are vertices of their own), so
    that no solve pays for building a matching of the small ones again. A
    small component outside it that changes is matched in a part of its own,
    as before. The others keep their previous T-join. A solve with ``near``
    may re-solve a large one only around its changes (:meth:`_near`), which
    the next exact solve undoes.

    Parameters
    ----------
    g : StripGraph
        The edge set (loops not allowed).
    scale : int
        As for :class:`TJoinSession`.
    large : int, optional
        Components with at least this many nodes (default ``_LARGE_COMPONENT``)
        get a session of their own.
    worker : MatchingWorker, optional
        A second process (:mod:`fem_adapt.matchworker`): components of at least
        ``remote`` nodes are shared out between it and this process, largest
        first, each to the one with fewer nodes so far, and a solve matches the
        worker's while this process matches its own.
    remote : int, optional
        The smallest component (in nodes) that may go to the worker; default
        ``_REMOTE_COMPONENT``.
    """

    def __init__(
        self,
        g: StripGraph,
        scale: int,
        large: int | None = None,
        worker: MatchingWorker | None = None,
        remote: int | None = None,
    ):
        self.g, self.q = g, int(scale)
        self.large = _LARGE_COMPONENT if large is None else large
        self.worker = worker
        self.remote = _REMOTE_COMPONENT if remote is None else remote
        n = g.n_nodes
        self.comp = _inner_components(g)
        self.n_comp = int(self.comp.max()) + 1
        self.size = np.bincount(self.comp, minlength=self.n_comp)
        self.edge_comp = self.comp[g.u]  # ``u`` is never the boundary node
        # Nodes and edges grouped by component, for gathering a few components
        # without passes over the whole graph.
        self._node_order = _counting_order(self.comp, self.n_comp)
        self._node_start = np.concatenate([[0], np.cumsum(self.size)])
        self._edge_order = _counting_order(self.edge_comp, self.n_comp)
        self._edge_start = np.concatenate(
            [[0], np.cumsum(np.bincount(self.edge_comp, minlength=self.n_comp))]
        )
        self.weight: np.ndarray | None = None
        self.odd: np.ndarray | None = None
        # Per component: holds an odd node (of the last T), its negative edges.
        self._odd_live: np.ndarray | None = None
        self._n_negative: np.ndarray | None = None
        self.used = np.zeros(g.u.size, dtype=bool)
        # The weights, T and T-join of the last exact solve of each component.
        self._proved = (g.weight.copy(), np.zeros(n, dtype=bool), np.zeros(g.u.size, dtype=bool))
        # component -> (edges, nodes, session), kept once the session has solved it
        self.sessions: dict[int, tuple] = {}
        # Components whose T-join came from a local re-solve (not proved minimum).
        self.stale = np.zeros(self.n_comp, dtype=bool)
        self._unit_metric: dict[int, object] = {}  # component -> unit-weight CSR (_metric)
        self.solves = 0
        self.builds = 0
        self._local = np.zeros(n, dtype=np.int64)  # scratch: graph node -> part node
        # The small components' sessions, each (edges, nodes, session, member mask
        # over components, component of each edge, of each node); None: not built
        self._small: list[tuple] | None = None

    def seed(self, weight: np.ndarray, odd: np.ndarray, used: np.ndarray) -> None:
        """Start from a known minimum T-join ``used`` of ``weight`` and T = ``odd``."""
        self.weight = weight.copy()
        self.odd = odd.copy()
        self.odd[self.g.boundary_node] = False
        self._n_negative = None
        self.used = used.copy()
        self._proved = (self.weight.copy(), self.odd.copy(), self.used.copy())

    def _part(
        self,
        changed: np.ndarray,
        weight: np.ndarray,
        odd: np.ndarray,
        localize: bool = True,
        remote: bool = False,
    ) -> tuple:
        """The components ``changed`` (mask) as a session of their own (in the
        worker with ``remote``)."""
        g = self.g
        ids = np.flatnonzero(changed)
        ids = ids[ids != self.comp[g.boundary_node]]
        edges = np.sort(_gather(self._edge_order, self._edge_start, ids))
        nodes = np.append(
            np.sort(_gather(self._node_order, self._node_start, ids)), g.boundary_node
        )
        # Local numbers through one kept buffer: only these nodes' entries are read.
        self._local[nodes] = np.arange(nodes.size)
        sub = StripGraph(
            n_nodes=int(nodes.size),
            u=self._local[g.u[edges]],
            v=self._local[g.v[edges]],
            weight=weight[edges],
            label=g.label[edges],
            # The edges' own faces (the array may hold more edges than ``g``:
            # the search graph's loops), not the whole graph's, which the
            # worker would be sent.
            face=g.face[edges] if g.face.size >= g.u.size else g.face,
            odd=odd[nodes],
            node_face=g.node_face[nodes],
        )
        self.builds += 1
        if remote:
            from .matchworker import RemoteSession

            return edges, nodes, RemoteSession(self.worker, sub, self.q, localize=localize)
        return edges, nodes, TJoinSession(sub, self.q, localize=localize)

    def _place(self, ids: np.ndarray) -> dict[int, bool]:
        """Whether each new large component ``ids`` goes to the worker: largest
        first, to whichever side has fewer nodes so far (the worker on a tie:
        this process also runs the search around the matchings)."""
        load = [0, 0]  # nodes matched here and in the worker
        for _, _, session in self.sessions.values():
            load[int(session.remote)] += session.g.n_nodes
        place = {}
        for c in ids[np.argsort(-self.size[ids], kind="stable")].tolist():
            size = int(self.size[c])
            remote = (
                self.worker is not None
                and not self.worker.broken
                and size >= self.remote
                and load[1] <= _REMOTE_SHARE * load[0]
            )
            load[int(remote)] += size
            place[c] = remote
        return place

    def _small_sessions(self, members: np.ndarray, weight: np.ndarray, odd: np.ndarray):
        """Sessions over the small components ``members`` (a component mask).

        As few as keep each one's integer weights well inside a session's sum
        limit (a quarter of it, for the weights' later changes): one session of
        them all reached it near a few million quads.
        """
        units = 2.0 * self.q * np.abs(np.where(np.isfinite(weight), weight, 0.0))
        per_comp = np.bincount(self.edge_comp, weights=units, minlength=self.n_comp)
        ids = np.flatnonzero(members)
        chunk = np.floor(np.cumsum(per_comp[ids]) / (_SESSION_BIG / 4)).astype(np.int64)
        sessions = []
        for k in np.unique(chunk).tolist():
            mask = np.zeros(self.n_comp, dtype=bool)
            mask[ids[chunk == k]] = True
            edges, nodes, session = self._part(mask, weight, odd, localize=False)
            # (The boundary node, last of nodes, is in no member component.)
            sessions.append((edges, nodes, session, mask, self.edge_comp[edges], self.comp[nodes]))
        return sessions

    @staticmethod
    def _small_solve(kept: tuple, inside: np.ndarray, weight: np.ndarray, odd: np.ndarray):
        """Match the components ``inside`` (a component mask) of one kept session again.

        The session sees T only there; elsewhere its weights are made
        non-negative, so that no default-taken negative edge puts T back.
        Returns the function giving ``((edges, nodes, None), used)`` for those
        components, a part and its T-join as :meth:`solve` keeps them.
        """
        edges, nodes, session, _, edge_comp, node_comp = kept
        e_in = inside[edge_comp]
        n_in = inside[node_comp]
        w = weight[edges]
        w = np.where(e_in, w, np.abs(w))
        used = session.solve(w, odd[nodes] & n_in)
        result = (edges[e_in], nodes[n_in], None), used[e_in]
        return lambda: result

    def _near(self, c: int, weight: np.ndarray, odd: np.ndarray, radius: float):
        """A T-join of component ``c`` that re-solves only around what changed:
        the function that returns it (its session's :meth:`~TJoinSession.start`).

        The component's last exactly solved T-join J is kept outside the nodes
        within ``radius`` (unit edge lengths) of a weight or parity that changed
        since (so that the errors of successive local solves do not add up); inside,
        the component's session matches T' = T xor odd(J outside) and the
        result is that matching xor J outside. Its parity is right by
        construction, so it is a T-join, but not proved minimum: the caller
        marks the component stale.
        """
        edges, nodes, session = self.sessions[c]
        sub = session.g
        b = sub.n_nodes - 1  # _part puts the boundary node last
        w, t = weight[edges], odd[nodes]
        pw, pt, pu = self._proved
        prev_w, prev_t, prev_used = pw[edges], pt[nodes], pu[edges]
        moved = np.flatnonzero(w != prev_w)
        seeds = np.unique(np.concatenate([sub.u[moved], sub.v[moved], np.flatnonzero(t != prev_t)]))
        seeds = seeds[seeds != b]
        if seeds.size == 0:
            return prev_used.copy
        # An edge that became dearer by d may send the T-join around it on a detour
        # of up to d edges: the ball grows with the largest change.
        delta = np.abs(w[moved] - prev_w[moved])
        radius = radius + float(delta[np.isfinite(delta)].max(initial=0.0))
        metric = self._unit_metric.get(c)
        if metric is None:
            metric = _metric(sub, np.ones(sub.u.size), symmetric=True)
            metric.data[:] = 1.0  # parallel edges too
            self._unit_metric[c] = metric
        dist = dijkstra(metric, directed=True, indices=seeds, limit=radius, min_only=True)
        inside = np.isfinite(dist)
        inside[b] = True  # the boundary node is free anyway
        kept = prev_used & ~(inside[sub.u] & inside[sub.v])
        target = flip_parity(t, sub.u[kept], sub.v[kept])  # t: a copy (fancy index)
        target[b] = False
        finish = session.start(w, target)
        return lambda: finish() ^ kept

    def solve(
        self,
        weight: np.ndarray,
        odd: np.ndarray,
        near: float | None = None,
        moved: np.ndarray | None = None,
    ) -> np.ndarray:
        """A (K,) bool mask of a minimum T-join's edges; as :meth:`TJoinSession.solve`.

        With ``near`` (a radius in edges), a large component that already has a
        solver is re-solved only within that distance of its changes
        (:meth:`_near`): a T-join, not necessarily a minimum one, for a caller
        that only needs a good one (a subgradient step, a dive). The next solve
        without ``near`` matches such components whole again.

        ``moved``, when given, promises that ``weight`` differs from the last
        solve's only at these edges and ``odd`` not at all, so that no pass
        over the whole graph looks for the changes (a Lagrangian step changes
        a tenth of the edges at most).
        """
        g = self.g
        hinted = moved is not None and self._n_negative is not None
        if hinted:
            moved = np.unique(moved[weight[moved] != self.weight[moved]])
            odd = self.odd
        else:
            odd = odd.copy()
            odd[g.boundary_node] = False
        changed = np.zeros(self.n_comp, dtype=bool)
        if self.weight is None:
            changed[:] = True
        elif hinted:
            changed[self.edge_comp[moved]] = True
        else:
            changed[self.edge_comp[weight != self.weight]] = True
            changed[self.comp[np.flatnonzero(odd != self.odd)]] = True
        if near is None and self.weight is not None:
            changed |= self.stale
        changed[self.comp[g.boundary_node]] = False
        # A component without odd nodes or negative weights takes no edge. Most
        # components of a stable round are such (410k of 420k, a third of the
        # nodes, on an 8.2e5-quad L-shape round): no solver sees them.
        # (Kept only once the solves succeed: a failed one leaves the cache as it was.)
        if hinted:  # T as before: only the negative weights that moved count again
            odd_live, n_negative = self._odd_live, self._n_negative.copy()
            turned = (weight[moved] < 0).astype(np.int64) - (self.weight[moved] < 0)
            np.add.at(n_negative, self.edge_comp[moved], turned)
        else:
            odd_live = np.zeros(self.n_comp, dtype=bool)
            odd_live[self.comp[np.flatnonzero(odd)]] = True
            n_negative = np.bincount(self.edge_comp[weight < 0], minlength=self.n_comp)
        live = odd_live | (n_negative > 0)
        empty = changed & ~live
        changed &= live
        ids = np.flatnonzero(changed)
        parts = []
        nearby = []
        # New sessions join self.sessions once their solve succeeds, so that every
        # kept one has an exact solve for _near to start from.
        built = {}
        large = ids[self.size[ids] >= self.large]
        place = self._place(
            np.array([c for c in large.tolist() if c not in self.sessions], dtype=np.int64)
        )
        for c in large.tolist():
            if c in self.sessions:
                if near is not None:
                    nearby.append(c)
                else:
                    parts.append(self.sessions[c])
                continue
            one = np.zeros(self.n_comp, dtype=bool)
            one[c] = True
            # The whole component: a ball around its T escaped on L-shape rounds
            # (and was built again twice as wide) more often than not.
            built[c] = self._part(one, weight, odd, localize=False, remote=place[c])
            parts.append(built[c])
        small = changed & (self.size < self.large)
        small_jobs = []
        if small.any():
            if self._small is None:
                self._small = self._small_sessions(live & (self.size < self.large), weight, odd)
            outside = small.copy()
            for kept in self._small:
                inside = small & kept[3]
                outside &= ~kept[3]
                if inside.any():
                    small_jobs.append((kept, inside))
            if outside.any():
                parts.append(self._part(outside, weight, odd))
        log.debug(
            "tjoin cache: %d changed components, %d nodes (%d near), %d builds so far",
            ids.size,
            int(self.size[ids].sum()),
            len(nearby),
            self.builds,
        )
        # All parts first: a part that cannot be matched leaves the cache as it was.
        # The jobs are listed in the order of the solves without a worker (small
        # components first), whose first error is raised; _run_jobs sends the
        # worker's first and collects them last, so that both processes match at once.
        jobs = [
            (False, lambda k=kept, i=inside: self._small_solve(k, i, weight, odd))
            for kept, inside in small_jobs
        ]
        jobs += [
            (session.remote, lambda e=edges, n=nodes, s=session: s.start(weight[e], odd[n]))
            for edges, nodes, session in parts
        ]
        jobs += [
            (self.sessions[c][2].remote, lambda c=c: self._near(c, weight, odd, near))
            for c in nearby
        ]
        results = _run_jobs(jobs)
        n_small = len(small_jobs)
        joins = results[n_small : n_small + len(parts)]
        near_joins = results[n_small + len(parts) :]
        for part, used in results[:n_small]:
            parts.append(part)
            joins.append(used)
        pw, pt, pu = self._proved
        for (edges, nodes, _), used in zip(parts, joins, strict=True):
            self.used[edges] = used
            pw[edges], pt[nodes], pu[edges] = weight[edges], odd[nodes], used
        for c, used in zip(nearby, near_joins, strict=True):
            self.used[self.sessions[c][0]] = used
        if empty.any():
            none = empty[self.edge_comp]
            self.used[none] = pu[none] = False
            pw[none] = weight[none]
            pt[empty[self.comp]] = False
        self.sessions.update(built)
        self.stale[ids] = self.stale[empty] = False
        self.stale[nearby] = True
        if self.weight is None:
            self.weight = weight.copy()
        elif hinted:
            self.weight[moved] = weight[moved]
        else:  # into the same buffer: a fresh one per solve costs its page faults again
            np.copyto(self.weight, weight)
        self.odd = odd
        self._odd_live, self._n_negative = odd_live, n_negative
        self.solves += 1
        return self.used.copy()


def _run_jobs(jobs: list) -> list:
    """Run ``(remote, start)`` jobs, where ``start()`` returns the function that
    gives the job's result.

    The remote ones start first and are collected last, in the order they were
    sent (they match in the worker meanwhile). Every job runs, whatever fails,
    so that each session sees the same solves with a worker as without one;
    the error of the first job that failed (in the list's order) is raised.
    """
    errors: dict[int, Exception] = {}
    finish: dict[int, Callable] = {}
    for i, (remote, start) in enumerate(jobs):
        if remote:
            try:
                finish[i] = start()
            except Exception as exc:  # noqa: BLE001 - raised below
                errors[i] = exc
    results: list = [None] * len(jobs)
    for i, (remote, start) in enumerate(jobs):
        if not remote:
            try:
                results[i] = start()()
            except Exception as exc:  # noqa: BLE001 - raised below
                errors[i] = exc
    for i, done in finish.items():  # (in the order they were sent)
        try:
            results[i] = done()
        except Exception as exc:  # noqa: BLE001 - raised below
            errors[i] = exc
    if errors:
        raise errors[min(errors)]
    return results


class _Unmatchable(Exception):
    def __init__(self, faces: np.ndarray):
        self.faces = faces


class WholeGraph(Exception):  # noqa: N818 - a signal, not an error
    """:func:`min_tjoin` with ``whole=False`` would have matched the whole graph."""


def solve_tjoin(
    problem: RefinementProblem,
    *,
    backend: str = "auto",
    localize: bool = True,
    radius: float | None = None,
    reduce: bool | str = "auto",
) -> RefinementSolution:
    """Solve a per-face-cost problem exactly as a minimum T-join.

    Parameters
    ----------
    problem : RefinementProblem
        Its costs must be per face (:attr:`RefinementProblem.per_face`).
    backend : {"auto", "fusion-blossom", "pymatching"}
        The matching library; ``"auto"`` (default) takes fusion-blossom for
        integer-like costs and PyMatching when costs need a fine integer scale;
        costs that are no simple fractions are bracketed on a grid and solved
        exactly there (:mod:`fem_adapt.costgrid`).
    localize : bool
        Solve on balls around T with the exactness certificate of the module
        docstring (default); False solves on the whole graph.
    radius : float, optional
        First ball radius; by default ``4 + max(c) / 2``; it doubles until
        the certificate holds.
    reduce : bool or "auto"
        Contract runs of degree-2 nodes and prune dangling ones first (exact, see
        :func:`_reduce`); ``"auto"`` (default) does so when at least half of
        the nodes could go; False matches on the strip graph as built.

    Returns
    -------
    RefinementSolution
        ``optimal`` is True unless costs had to be rounded to integers (an
        explicit backend) or the bracketing grids could not separate the
        optimum (then ``bound`` is the chord's).

    Raises
    ------
    InfeasibleRefinementError
        Naming the faces whose parity cannot be repaired.
    InvalidProblemError
        Per-halfedge costs, an unknown backend, or a penalty beyond the integer
        weights of the matching (at most about 1e9 per edge).
    """
    if not problem.per_face:
        raise InvalidProblemError(
            "the strip-graph T-join needs per-face costs; per-halfedge costs need solver 'milp' "
            "(or 'auto')"
        )
    start = time.perf_counter()
    g = strip_graph(problem)
    kw = {"localize": localize, "radius": radius, "reduce": reduce}
    scale = _integer_scale(g.weight, float(g.weight.sum()))
    if backend == "auto" and not scale[1]:
        return _solve_bracketed(problem, start, **kw)
    return _solve_strip_graph(problem, g, start, backend=backend, scale=scale, **kw)


def _solve_strip_graph(
    problem: RefinementProblem, g: StripGraph, start: float, *, backend: str, **kw
) -> RefinementSolution:
    try:
        used, dual, info = min_tjoin(g, backend=backend, **kw)
    except _Unmatchable as err:
        raise _infeasible(problem, err.faces) from None
    labels = g.label[used]
    split = problem.mandatory.copy()
    split[labels[labels >= 0]] = True
    exact = info["exact_costs"]
    solution = make_solution(
        problem,
        split,
        solver="tjoin",
        seconds=time.perf_counter() - start,
        optimal=exact,
        bound=float(problem.mandatory.sum()) + dual if exact else None,
        info=info,
    )
    if exact and abs(solution.objective - solution.bound) > 1e-6 * max(1.0, solution.objective):
        raise SolverError(
            f"internal error: T-join objective {solution.objective} differs from its dual "
            f"bound {solution.bound}"
        )
    return solution


def _simple_fraction(value: float) -> bool:
    return _integer_scale(np.array([value]), abs(value) + 1.0)[1]


def _solve_bracketed(problem: RefinementProblem, start: float, **kw) -> RefinementSolution:
    """Penalties without a small integer scale (``c = pi``): the exact solves at the
    neighbouring grid values bracket the optimum (:mod:`fem_adapt.costgrid`)."""
    from .costgrid import penalty_value, solve_bracketed

    costs = problem.y_costs

    def solve_at(c: np.ndarray):
        near = dataclasses.replace(problem, y_costs=c)
        solution = _solve_strip_graph(near, strip_graph(near), start, backend="auto", **kw)
        return solution, solution.bound

    result = solve_bracketed(
        penalty_value(costs[:, problem.allow_y], _simple_fraction),
        costs,
        solve_at,
        lambda solution: evaluate(problem, solution.split)[0],
        monotone=bool(np.all(costs >= 0)),
    )
    log.debug("bracketed penalties on the grid 1/%d: %s", result.grid, result)
    return make_solution(
        problem,
        result.solution.split,
        solver="tjoin",
        seconds=time.perf_counter() - start,
        optimal=result.optimal,
        bound=result.bound,
        info={**result.solution.info, "bracket_grid": result.grid, "exact_costs": False},
    )
