"""The fast exact solver of Problem 13: the T-join relaxation of the design note
with Lagrangian multipliers and branching on regions."""

from __future__ import annotations

import dataclasses
import logging
import time
import weakref
from dataclasses import dataclass
from math import lcm

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import (
    InfeasibleRefinementError,
    InvalidProblemError,
    SolverError,
    _check_gap,
    _check_time_limit,
)
from ..matchworker import cpu_count, flush_shared_worker, shared_worker
from ..stripgraph import TURN, StripGraph, flip_parity
from ..tjoin import (
    TJoinCache,
    WholeGraph,
    _inner_components,
    _integer_scale,
    _simple_fraction,
    _Unmatchable,
    fresh_tjoin,
    min_tjoin,
)
from .formulation import StableProblem, StableSolution, _make, evaluate_stable
from .milp import solve_stable_milp
from .regions import (
    DIAG,
    FREE,
    FROZEN,
    I_CM0,
    I_CM1,
    LONG1,
    LONG2,
    OPEN,
    S_M0V1,
    S_M1V2,
    S_V0M0,
    S_V1M1,
)

log = logging.getLogger(__name__)


LABEL_X = -3
LABEL_LAMBDA = -4
#: ``label`` of a region's opening edge in a search graph (its two long edges in one).
LABEL_OPENING = -5


_GRAPH_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _graph_base(problem: StableProblem) -> dict:
    """The state-independent part of the relaxation graph, computed once per problem."""
    cached = _GRAPH_CACHE.get(problem)
    if cached is not None:
        return cached
    base = problem.base
    topo = base.topology
    m, r = topo.n_faces, problem.n_regions
    # Face nodes, then ten nodes per region, then the boundary node (last, as the
    # solver expects).
    b_node = 2 * m + 10 * r
    n_nodes = b_node + 1
    rbase = 2 * m + 10 * np.arange(r)
    re = problem.region_edges
    f0, f1 = topo.edge_faces
    k0, k1 = topo.edge_local
    node0 = 2 * f0 + k0 % 2
    node1 = np.where(f1 >= 0, 2 * f1 + k1 % 2, b_node)
    edge_region = np.full(topo.n_edges, -1, dtype=np.int64)
    if r:
        # Redirect the sides of region edges from A, B, C to the grid / lambda nodes.
        region_of, _ = problem.regions.face_role(m)
        targets = {
            LONG1: (8,),
            LONG2: (9,),
            S_V0M0: (0,),
            S_M0V1: (3,),
            S_V1M1: (2,),
            S_M1V2: (5,),
            I_CM0: (1, 2),
            I_CM1: (3, 4),
        }
        for slot, offs in targets.items():
            e = re[:, slot]
            edge_region[e] = np.arange(r)
            if len(offs) == 2:
                node0[e] = rbase + offs[0]
                node1[e] = rbase + offs[1]
                continue
            # Only this region's side: an edge may border two regions.
            side0_in = region_of[f0[e]] == np.arange(r)
            node_r = rbase + offs[0]
            # Separate writes: an edge between two regions has one side in each.
            node0[e[side0_in]] = node_r[side0_in]
            node1[e[~side0_in]] = node_r[~side0_in]
        # Keep the boundary node second.
        swap = node0 == b_node
        node0, node1 = np.where(swap, node1, node0), np.where(swap, node0, node1)
    faces_turn = np.flatnonzero(base.allow_y & (base.face_costs > 0))
    # Zero-cost turns: contract (merge the face's two nodes) as the plain graph does.
    zero = np.flatnonzero(base.allow_y & (base.face_costs == 0))
    merge = np.arange(n_nodes)
    merge[2 * zero + 1] = 2 * zero
    node_face = np.arange(n_nodes) // 2
    node_face[b_node] = -1
    if r:
        node_face[2 * m : b_node] = np.repeat(problem.regions.faces[:, 0], 10)
    cached = {
        "b_node": b_node,
        "n_nodes": n_nodes,
        "rbase": rbase,
        "node0": merge[node0],
        "node1": merge[node1],
        "edge_region": edge_region,
        "turn_u": merge[2 * faces_turn],
        "turn_v": merge[2 * faces_turn + 1],
        "turn_w": base.face_costs[faces_turn],
        "merge": merge,
        "node_face": node_face,
    }
    _GRAPH_CACHE[problem] = cached
    return cached


def _stable_graph(
    problem: StableProblem, state: np.ndarray
) -> tuple[StripGraph, np.ndarray, float]:
    """Strip graph of the relaxation for region states ``state`` (FROZEN/FREE/OPEN).

    Returns the graph, the region of each graph edge (-1 outside regions) and the
    constant to add to the T-join weight (``|S|`` minus the credits of the
    negative lambda edges, which are chosen by default and flipped).
    """
    gb = _graph_base(problem)
    base = problem.base
    r = problem.n_regions
    n_nodes, b_node, rbase = gb["n_nodes"], gb["b_node"], gb["rbase"]
    node0, node1, merge = gb["node0"], gb["node1"], gb["merge"].copy()
    mandatory = base.mandatory
    forbidden = base.forbidden
    re = problem.region_edges
    if r and (state != FREE).any():
        mandatory = mandatory.copy()
        forbidden = forbidden.copy()
        mandatory[re[state == OPEN][:, [LONG1, LONG2]].ravel()] = True
        forbidden[re[state == FROZEN].ravel()] = True
    ends = np.concatenate([node0[mandatory], node1[mandatory]])
    free_e = np.flatnonzero(~mandatory & ~forbidden)
    us = [node0[free_e], gb["turn_u"]]
    vs = [node1[free_e], gb["turn_v"]]
    ws = [np.ones(free_e.size), gb["turn_w"]]
    ls = [free_e, np.full(gb["turn_u"].size, TURN)]
    regs = [gb["edge_region"][free_e], np.full(gb["turn_u"].size, -1)]
    active = np.flatnonzero(state != FROZEN)
    flips = []
    if active.size:
        rb = rbase[active]
        cr = problem.region_cost[active]
        # Grid cells' zero-cost turns and c = 0 lambda edges merge their two nodes.
        for j in range(4):
            z = problem.grid_allow_y[active, j] & (cr == 0)
            merge[rb[z] + 2 * j + 1] = rb[z] + 2 * j
        pos = cr > 0
        merge[rb[~pos] + 9] = rb[~pos] + 8
        # Grid inner edges (c, L1): G2_1 - G3_0 and (c, L2): G0_0 - G3_1.
        for a, b in ((5, 6), (0, 7)):
            us.append(rb + a)
            vs.append(rb + b)
            ws.append(np.ones(active.size))
            ls.append(np.full(active.size, LABEL_X))
            regs.append(active)
        for j in range(4):
            ok = problem.grid_allow_y[active, j] & (cr > 0)
            us.append(rb[ok] + 2 * j)
            vs.append(rb[ok] + 2 * j + 1)
            ws.append(cr[ok])
            ls.append(np.full(int(ok.sum()), TURN))
            regs.append(active[ok])
        # The lambda edge weighs -c: take it by default (flip its ends' parity) and
        # let the T-join drop it at cost +c.
        us.append(rb[pos] + 8)
        vs.append(rb[pos] + 9)
        ws.append(cr[pos])
        ls.append(np.full(int(pos.sum()), LABEL_LAMBDA))
        regs.append(active[pos])
        flips = [rb[pos] + 8, rb[pos] + 9]
        constant = float(mandatory.sum()) - float(cr.sum())
    else:
        constant = float(mandatory.sum())
    # Region nodes were not merged in the cache; apply this state's merges to all ends.
    u = merge[np.concatenate(us)]
    v = merge[np.concatenate(vs)]
    parity = np.bincount(merge[np.concatenate([ends, *flips])], minlength=n_nodes)
    odd = parity % 2 == 1
    odd[b_node] = False
    keep = u != v
    swap = u == b_node
    u, v = np.where(swap, v, u), np.where(swap, u, v)
    g = StripGraph(
        n_nodes=n_nodes,
        u=u[keep],
        v=v[keep],
        weight=np.concatenate(ws)[keep],
        label=np.concatenate(ls)[keep],
        face=np.empty(0, dtype=np.int64),
        odd=odd,
        node_face=gb["node_face"],
    )
    return g, np.concatenate(regs)[keep], constant


def _propagate(problem: StableProblem, state: np.ndarray) -> np.ndarray | None:
    """Fix regions that the other regions' states force; None when they contradict.

    An opened region splits its long edges, which opens every region holding one
    of them; a frozen region forbids its nine edges, which freezes every region
    with one of them as a long edge.
    """
    if problem.n_regions == 0:
        return state
    re = problem.region_edges
    base = problem.base
    state = state.copy()
    while True:
        split = base.mandatory.copy()
        split[re[state == OPEN][:, [LONG1, LONG2]].ravel()] = True
        banned = base.forbidden.copy()
        banned[re[state == FROZEN].ravel()] = True
        must_open = split[re[:, :DIAG]].any(axis=1)
        must_freeze = banned[re[:, [LONG1, LONG2]]].any(axis=1)
        if (must_open & (must_freeze | (state == FROZEN))).any():
            return None
        if (must_freeze & (state == OPEN)).any():
            return None
        new = state.copy()
        new[must_open] = OPEN
        new[must_freeze] = FROZEN
        if np.array_equal(new, state):
            return state
        state = new


_INNER_SLOTS = [S_V0M0, S_M0V1, S_V1M1, S_M1V2, I_CM0, I_CM1]
#: Lagrangian pairs per region: its six inner slots and its grid's two X edges.
_PAIRS = len(_INNER_SLOTS) + 2
#: Multipliers live on this grid so that every weight scales exactly to integers.
_MU_GRID = 4.0
#: ``backend="auto"`` keeps one fusion-blossom session for a search up to this
#: integer weight scale (its solve time grows with the scale; finer costs go
#: to PyMatching, solve by solve).
_SESSION_SCALE = 16
#: Lagrangian ascent: first step factor, and iterations without a rise of the
#: rounded bound after which a node stops and branches. (12 spent a quarter of a
#: 5e5-face adaptive L-shape round's 14.5 s on a plateau at the optimum; 8 gives
#: the same root bounds on circle fronts of 1.2e4 to 1.1e5 faces, 4 does not.)
_THETA0 = 2.0
_PATIENCE = 8
#: Patience once the incumbent is at most ``_CLOSE_UNITS`` cost units above the
#: rounded bound: there a few branch nodes close the gap for less than the
#: ascent's last steps.
_CLOSE_PATIENCE = 4
_CLOSE_UNITS = 8
#: A step after which the bound fell (it overshot) shrinks the next ones by this
#: factor: on adaptive L-shape rounds the ascent zig-zagged between solutions
#: that break the rules and ones with slack, the bound falling every other step
#: (0.5 made the 100 x 100 circle front take 2000 nodes).
_DROP_DECAY = 0.7
#: Radius (in edges) around a step's changes within which a subgradient step or a
#: dive re-solves a large component (``TJoinCache.solve(near=...)``).
_NEAR_RADIUS = 32.0
# Lagrangian steps at the first node of a block's own search (its multipliers
# come from the root's steps, which ascend all blocks at once).
_BLOCK_ITERATIONS = 2
# split_blocks="auto": the root's gap (in cost units) from which blocks are split.
_SPLIT_GAP_UNITS = 16
# parallel="auto": search graphs from this many nodes share their matchings out
# with a worker process (which takes half a second to start).
_PARALLEL_NODES = 200_000


@dataclass(frozen=True, eq=False)
class _Relaxed:
    """One relaxation solve: the refinement it gives and its Lagrangian terms."""

    split: np.ndarray
    opened: np.ndarray
    x: np.ndarray
    value: float  # the refinement's cost without multipliers (a true cost when feasible)
    bound: float  # the Lagrangian value: a lower bound for the node
    touched: np.ndarray  # regions whose grid is used but that are not opened
    subgradient: np.ndarray  # (R * _PAIRS,) y_e - o_R on the pairs in play, else 0
    slack: np.ndarray  # (R,) sum of mu * (o_R - y_e) per region
    exact: bool = True  # whether the T-join is a minimum one (else ``bound`` may be high)


def _lagrange_pairs(
    problem: StableProblem, g: StripGraph, reg: np.ndarray, in_play: np.ndarray, edge_pos
):
    """Pairs (region, graph edge) of the valid constraints ``y_e <= o_R``.

    A region that is not opened keeps all its edges unsplit, so each of its inner
    edges (and its grid's X edges) may only be used when it is opened. Only the
    regions ``in_play`` take part (free ones whose ``o_R`` an edge carries).
    ``edge_pos`` gives the graph edge whose use splits each mesh edge (or -1).
    Returns the global pair ids (``R * _PAIRS + slot``) and their graph edges.
    """
    r = problem.n_regions
    n_inner = len(_INNER_SLOTS)
    pid = np.arange(r * n_inner)
    pe = edge_pos[problem.region_edges[:, _INNER_SLOTS].ravel()]
    ok = (pe >= 0) & in_play[pid // n_inner]
    pid = (pid // n_inner) * _PAIRS + pid % n_inner
    xe = np.flatnonzero(g.label == LABEL_X)
    xr = reg[xe]
    rbase = _graph_base(problem)["rbase"]
    x_slot = n_inner + (g.u[xe] != rbase[xr] + 5)
    okx = in_play[xr]
    ids = np.concatenate([pid[ok], (xr * _PAIRS + x_slot)[okx]])
    edges = np.concatenate([pe[ok], xe[okx]])
    return ids, edges


def _cost_unit(problem: StableProblem) -> tuple[int, bool]:
    """An integer ``q`` with every cost (splits, y-faces, regions) a multiple of
    ``1 / q``, and whether that is exact (``_integer_scale``)."""
    # Faces that may take no y never pay their penalty: only the others count.
    base = problem.base
    costs = np.concatenate([[1.0], base.face_costs[base.allow_y], problem.region_cost])
    return _integer_scale(costs, float(np.abs(costs).sum()))


def _edge_positions(g: StripGraph, n_edges: int) -> np.ndarray:
    """The graph edge of each mesh edge (``label``), -1 where it has none."""
    edge_pos = np.full(n_edges, -1, dtype=np.int64)
    mesh_edge = np.flatnonzero(g.label >= 0)
    edge_pos[g.label[mesh_edge]] = mesh_edge
    return edge_pos


def _lambda_edges(g: StripGraph, reg: np.ndarray, r: int) -> np.ndarray:
    """Each region's lambda edge in ``g``, -1 where it has none."""
    lam = np.full(r, -1, dtype=np.int64)
    le = np.flatnonzero(g.label == LABEL_LAMBDA)
    lam[reg[le]] = le
    return lam


class _Search:
    """The relaxation graph of one branch and bound, and each node's changes to it.

    A node's state only freezes or opens some regions that are free at the
    root, so one graph, the root state's, serves the whole search: freezing a
    region removes its nine edges and its grid (infinite weights); opening one
    makes its long edges mandatory (removed, their ends change parity). Every
    relaxation is then the root graph with other weights and another T, and a
    :class:`~fem_adapt.tjoin.TJoinSession` keeps one matching solver for all of
    them (a fresh fusion-blossom graph costs as much as the solve on it).
    PyMatching (fine fractional costs), or a session that cannot take the
    weights, falls back to :func:`min_tjoin` per solve.

    The root graph is shrunk first: a free region's lambda pair (nodes 8 and 9,
    both odd after the flip of the -c edge, with edges ``X -long1- 8 -lambda-
    9 -long2- Y``) admits exactly two T-joins, the lambda edge alone (closed,
    cost c) or both long edges (opened, cost 2). So the three edges become one
    *opening edge* ``X - Y`` of weight ``2 - c`` (it may be negative or zero),
    used exactly when the region opens, and the two odd nodes go: the matching
    has two defects fewer per region (12.8k of 21.7k on a 110k-face L-shape
    round). Regions whose long edge ends at another region's lambda pair keep
    the pair.
    """

    def __init__(
        self,
        problem: StableProblem,
        root_state: np.ndarray,
        backend: str,
        parallel: bool | str = False,
    ):
        g, reg, _ = _stable_graph(problem, root_state)
        self.problem, self.root_state, self.backend = problem, root_state, backend
        r = problem.n_regions
        re = problem.region_edges
        rbase = _graph_base(problem)["rbase"]
        cost = problem.region_cost
        n_edges = problem.topology.n_edges
        lam = _lambda_edges(g, reg, r)
        long_pos = (
            _edge_positions(g, n_edges)[re[:, [LONG1, LONG2]]]
            if r
            else np.zeros((0, 2), dtype=np.int64)
        )
        odd = g.odd.copy()
        self.opening = np.full(r, -1, dtype=np.int64)
        if r:
            # The pair's nodes (8 and 9, or 8 alone where c = 0 merged them).
            pair = np.zeros(g.n_nodes, dtype=bool)
            pair[rbase + 8] = True
            pair[rbase + 9] = True
            l1, l2 = long_pos[:, 0], long_pos[:, 1]
            ok = (root_state == FREE) & (l1 >= 0) & (l2 >= 0) & ((cost == 0) | (lam >= 0))
            ends = np.zeros((r, 2), dtype=np.int64)
            if g.u.size == 0:  # every edge fixed: nothing to reduce
                ok[:] = False
            for k, e in enumerate((l1, l2) if ok.any() else ()):
                ee = np.maximum(e, 0)
                # The end of a long edge away from its region's pair.
                own = (g.u[ee] == rbase + 8) | (g.u[ee] == rbase + 9)
                ends[:, k] = np.where(own, g.v[ee], g.u[ee])
                ok &= own | (g.v[ee] == rbase + 8) | (g.v[ee] == rbase + 9)
            ok &= ~pair[ends[:, 0]] & ~pair[ends[:, 1]]
            red = np.flatnonzero(ok)
            drop = np.zeros(g.u.size, dtype=bool)
            drop[l1[red]] = True
            drop[l2[red]] = True
            drop[lam[red][lam[red] >= 0]] = True
            flipped = red[cost[red] > 0]
            odd[rbase[flipped] + 8] ^= True
            odd[rbase[flipped] + 9] ^= True
            x, y = ends[red, 0], ends[red, 1]
            # Loops (X back to X) last, so that the other edges are a prefix of
            # the graph: the matchings' weights are then a view, not a gather.
            last = np.argsort(x == y, kind="stable")
            red, x, y = red[last], x[last], y[last]
            swap = x == g.boundary_node
            x, y = np.where(swap, y, x), np.where(swap, x, y)
            keep = np.flatnonzero(~drop)
            self.opening[red] = keep.size + np.arange(red.size)
            g = StripGraph(
                n_nodes=g.n_nodes,
                u=np.concatenate([g.u[keep], x]),
                v=np.concatenate([g.v[keep], y]),
                weight=np.concatenate([g.weight[keep], 2.0 - cost[red]]),
                label=np.concatenate([g.label[keep], np.full(red.size, LABEL_OPENING)]),
                face=g.face,
                odd=odd,
                node_face=g.node_face,
            )
            reg = np.concatenate([reg[keep], red])
            self.reduced = ok
            lam = _lambda_edges(g, reg, r)
        else:
            self.reduced = np.zeros(0, dtype=bool)
        self.g, self.reg, self.lam = g, reg, lam
        edge_pos = _edge_positions(g, n_edges)
        if r:
            # A long edge of a region with an opening edge splits when that edge is
            # used; it may be another region's inner edge, whose pair it carries.
            red = np.flatnonzero(self.reduced)
            edge_pos[re[red, LONG1]] = self.opening[red]
            edge_pos[re[red, LONG2]] = self.opening[red]
        self.nine = edge_pos[re] if r else np.zeros((0, 9), dtype=np.int64)
        self.long = (
            np.where(self.reduced[:, None], self.opening[:, None], self.nine[:, [LONG1, LONG2]])
            if r
            else np.zeros((0, 2), dtype=np.int64)
        )
        self.gadget = np.flatnonzero((g.label < 0) & (reg >= 0))
        # Regions whose lambda edge was flipped (active at the root, c > 0, kept).
        self.flipped = (root_state != FROZEN) & (cost > 0) & ~self.reduced
        self.lambda_nodes = np.stack([rbase + 8, rbase + 9], axis=1)
        in_play = (root_state == FREE) & ((lam >= 0) | (self.opening >= 0))
        self.pairs = _lagrange_pairs(problem, g, reg, in_play, edge_pos)
        self.loops = np.flatnonzero(g.u == g.v)  # an opening edge from X back to X
        # The graph without loops, which the matchings take (the same object when
        # there are none): its edges are the first ``n_links`` of ``g``.
        self.n_links = n_links = g.u.size - self.loops.size
        if np.any(self.loops < n_links):  # pragma: no cover - invariant
            raise SolverError("internal error: a loop before the last edges of the search graph")
        self.link_graph = (
            g
            if self.loops.size == 0
            else dataclasses.replace(g, u=g.u[:n_links], v=g.v[:n_links], label=g.label[:n_links])
        )
        unit, exact = _cost_unit(problem)
        scale = lcm(int(unit), int(_MU_GRID))
        self.session = None
        self.use_session = backend == "fusion-blossom" or (
            backend == "auto" and exact and scale <= _SESSION_SCALE
        )
        self.scale = scale
        self.worker = None  # a second process for the cache's matchings
        if self.use_session and (
            parallel is True or (parallel == "auto" and _worker_pays(g.n_nodes))
        ):
            self.worker = shared_worker()
            self.worker.warm()
        self.seed = None  # the first solve, from which the cache starts
        # While a block of regions is searched on its own (_blocks): its mask.
        self.block: np.ndarray | None = None
        self._block_label: np.ndarray | None = None
        self._block_size: np.ndarray | None = None  # each block's largest component
        # multiplied()'s buffer: its base, the edges it added to, its version,
        # and the version the cache last solved (-1: another weight array).
        self._buffer = self._buffer_base = self._buffer_edges = None
        self._buffer_version = 0
        self._cache_version = -1
        self._last_node = None  # (state, node(state))

    def node(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Weights, T, mandatory mesh edges and constant of the relaxation at ``state``.

        The arrays are read-only: the last state's are kept, since a Lagrangian
        ascent asks for one state's again and again (each a copy of the whole
        graph's weights otherwise).
        """
        last = self._last_node
        if last is not None and np.array_equal(last[0], state):
            return last[1]
        out = self._node(state)
        for a in out[:3]:
            a.flags.writeable = False
        self._last_node = (state.copy(), out)
        return out

    def _node(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        problem, g = self.problem, self.g
        fixed = self.root_state != FREE
        if np.any(state[fixed] != self.root_state[fixed]):  # pragma: no cover - invariant
            raise SolverError("internal error: a node changes a region fixed at the root")
        changed = state != self.root_state
        weight = g.weight.copy()
        odd = g.odd.copy()
        frozen = changed & (state == FROZEN)
        if frozen.any():
            e = self.nine[frozen].ravel()
            weight[e[e >= 0]] = np.inf
            weight[self.gadget[frozen[self.reg[self.gadget]]]] = np.inf
            odd[self.lambda_nodes[frozen & self.flipped].ravel()] ^= True
        opened = changed & (state == OPEN)
        if opened.any():
            e = self.long[opened].ravel()
            now = np.zeros(g.u.size, dtype=bool)
            now[e[e >= 0]] = True  # an edge may be long for two regions: once
            e = np.flatnonzero(now)
            weight[e] = np.inf
            flip_parity(odd, g.u[e], g.v[e])
            odd[g.boundary_node] = False
        mandatory = problem.base.mandatory.copy()
        if (state == OPEN).any():  # the root's opened regions too
            mandatory[problem.region_edges[state == OPEN][:, [LONG1, LONG2]].ravel()] = True
        active = state != FROZEN
        cost = problem.region_cost
        # A free region with an opening edge pays its -c only through that edge.
        constant = (
            float(mandatory.sum())
            - float(cost[active].sum())
            + float(cost[self.reduced & (state == FREE)].sum())
        )
        return weight, odd, mandatory, constant

    def multiplied(
        self, base: np.ndarray, edges: np.ndarray, add: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``base`` (a node's weights) plus ``add`` at ``edges`` (repeats add up).

        Written into one kept buffer, whose last additions are undone first when
        ``base`` is the last call's too: a Lagrangian step touches the pair edges
        only, and a copy of the whole graph's weights per step cost more than
        the rest of the step's arithmetic. Returns the weights and, when the
        base is the last call's, the edges whose weight may have changed since
        (None otherwise), for :meth:`tjoin`'s ``moved``.
        """
        buf = self._buffer
        if buf is None or buf.shape != base.shape:
            buf = self._buffer = np.empty_like(base)
            self._buffer_base = None
        if self._buffer_base is base:
            last = self._buffer_edges
            buf[last] = base[last]
        else:
            np.copyto(buf, base)
            last = None
        np.add.at(buf, edges, add)
        self._buffer_base, self._buffer_edges = base, edges
        self._buffer_version += 1
        return buf, None if last is None else np.concatenate([last, edges])

    def tjoin(
        self,
        weight: np.ndarray,
        odd: np.ndarray,
        near: float | None = None,
        moved: np.ndarray | None = None,
    ) -> np.ndarray:
        """Indices of a minimum T-join's edges (``inf`` weights are absent edges).

        With ``near``, large components may be re-solved only near their changes
        (:meth:`~fem_adapt.tjoin.TJoinCache.solve`): a T-join, not proved minimum.
        ``moved``: from :meth:`multiplied`, with ``weight`` its buffer; passed
        on to the cache only if the cache's last solve was of the buffer's
        previous weights.
        """
        hint = None
        if moved is not None and weight is self._buffer:
            if self._cache_version == self._buffer_version - 1:
                hint = moved[moved < self.n_links]
        self._cache_version = -1  # until a cache solve of this buffer succeeds
        # A loop changes no parity: it belongs in the T-join exactly when it pays.
        loops = self.loops[weight[self.loops] < 0]
        w = weight[: self.n_links]
        g = self.link_graph
        started = self.seed is not None or self.session is not None
        first = not started and np.all(w > 0) and np.all(np.isfinite(w))
        if first:
            # The common first solve (most searches end there): the graph as it is,
            # on a ball around T. Where T is too dense for a ball, a session's
            # cache matches the whole graph as well, component by component, and
            # keeps those solvers for the rest of the search.
            try:
                used, _, _ = min_tjoin(
                    dataclasses.replace(g, weight=w, odd=odd),
                    backend=self.backend,
                    whole=not self.use_session,
                )
            except WholeGraph:
                pass
            else:
                in_join = np.zeros(self.n_links, dtype=bool)
                in_join[used] = True
                self.seed = (w.copy(), odd.copy(), in_join)
                return np.concatenate([used, loops])
        if self.use_session and (first or started or np.any(w == 0)):
            # Later solves, a dense first one, or zero weights (min_tjoin would
            # round them up): one matching solver per large component, re-solving
            # only what changed since the last solve.
            if self.session is None:
                self.session = TJoinCache(
                    dataclasses.replace(self.link_graph, weight=self.g.weight[: self.n_links]),
                    self.scale,
                    worker=self.worker,
                )
                if self.seed is not None:
                    self.session.seed(*self.seed)
            try:
                used = np.flatnonzero(self.session.solve(w, odd, near=near, moved=hint))
                if weight is self._buffer:
                    self._cache_version = self._buffer_version
                return np.concatenate([used, loops])
            except ValueError:
                self.use_session = False  # weights off the session's grid: solve afresh
        in_join = fresh_tjoin(g, w, odd, self.backend)
        if self.seed is None:
            self.seed = (w.copy(), odd.copy(), in_join.copy())
        return np.concatenate([np.flatnonzero(in_join), loops])


def _relaxation(
    search: _Search, state: np.ndarray, mu: np.ndarray | None = None, near: float | None = None
) -> _Relaxed:
    problem, g, reg = search.problem, search.g, search.reg
    weight, odd, mandatory, constant = search.node(state)
    plain_weight = weight
    r = problem.n_regions
    ids = edges = moved = None
    mu_region = np.zeros(r)
    mu_constant = 0.0
    if mu is not None and r:
        ids, edges = search.pairs
        keep = (state[ids // _PAIRS] == FREE) & np.isfinite(weight[edges])
        ids, edges = ids[keep], edges[keep]
        m = mu[ids]
        mu_region = np.bincount(ids // _PAIRS, weights=m, minlength=r)
        # -mu * o_R: on the opening edge (o_R = 1 when it is used), or, with a
        # lambda pair (o_R = 1 - lambda dropped), a constant plus mu on lambda.
        lam, opening = search.lam, search.opening
        with_opening = np.flatnonzero((opening >= 0) & (mu_region != 0))
        with_lambda = np.flatnonzero((lam >= 0) & (opening < 0) & (mu_region != 0))
        weight, moved = search.multiplied(
            weight,
            np.concatenate([edges, opening[with_opening], lam[with_lambda]]),
            np.concatenate([m, -mu_region[with_opening], mu_region[with_lambda]]),
        )
        mu_constant = float(mu_region[with_lambda].sum())
    used = search.tjoin(weight, odd, near, moved)
    split = mandatory.copy()
    labels = g.label[used]
    split[labels[labels >= 0]] = True
    x = np.zeros(r, dtype=bool)
    x[reg[used][labels == LABEL_X]] = True
    dropped = np.zeros(r, dtype=bool)
    dropped[reg[used][labels == LABEL_LAMBDA]] = True
    opened = (state != FROZEN) & ~dropped
    if r:
        # Regions with c = 0 have no lambda edge: opened when the long edges split.
        zero_c = (problem.region_cost == 0) & (state == FREE)
        opened[zero_c] = split[problem.region_edges[zero_c][:, LONG1]]
        with_edge = search.reduced & (state == FREE)
        opened[with_edge] = False
        opened[reg[used][labels == LABEL_OPENING]] = True
        split[problem.region_edges[opened][:, [LONG1, LONG2]].ravel()] = True
    value = float(plain_weight[used].sum()) + constant
    lagrangian = float(weight[used].sum()) + constant - mu_constant
    touched = np.zeros(r, dtype=bool)
    subgradient = np.zeros(r * _PAIRS)
    slack = np.zeros(r)
    if r:
        inner = split[problem.region_edges[:, _INNER_SLOTS]].any(axis=1)
        touched = (inner | x) & ~opened
        if ids is not None:
            in_join = np.zeros(g.u.size, dtype=bool)
            in_join[used] = True
            s = in_join[edges].astype(float) - opened[ids // _PAIRS]
            subgradient[ids] = s
            slack = np.bincount(ids // _PAIRS, weights=-mu[ids] * s, minlength=r)
    if search.block is not None:
        # A search of one block of regions: the others' rules, steps and slack
        # are not its business. Their multipliers stay as they are, and their
        # terms leave the bound (the Lagrangian is the value minus every
        # region's slack), which is then this block's Lagrangian plus the others'
        # values: it compares with the values of this search's refinements.
        outside = ~search.block
        lagrangian += float(slack[outside].sum())
        touched &= search.block
        subgradient[np.repeat(outside, _PAIRS)] = 0.0
        slack = np.where(outside, 0.0, slack)
    exact = near is None or search.session is None or not search.session.stale.any()
    return _Relaxed(split, opened, x, value, lagrangian, touched, subgradient, slack, exact)


def _lagrange(
    search: _Search,
    state: np.ndarray,
    mu: np.ndarray,
    upper: float,
    iterations: int,
    on_feasible,
    first: _Relaxed | None = None,
    rounded=float,
    patience: int | None = None,
    close: float = 0.0,
    gap_hint: float | None = None,
    allowed=lambda upper: 0.0,
) -> tuple[float, np.ndarray, _Relaxed]:
    """Best Lagrangian bound of a node by projected subgradient steps (Polyak).

    ``on_feasible(relaxed)`` is called with every iterate that obeys the stable
    rules (its ``value`` is a true cost) and returns the updated upper bound.
    ``first``, when given, is the relaxation at ``mu`` already solved;
    ``rounded`` rounds a bound up to the next attainable cost; the steps stop
    after ``patience`` (default ``_PATIENCE``) iterations without a rise of the
    rounded bound, or after ``_CLOSE_PATIENCE`` once the incumbent is at most
    ``close`` above the rounded bound. Three steps without a rise of the best
    bound halve the step and return to the best multipliers (Held-Karp); a
    step after which the bound fell shrinks the step by ``_DROP_DECAY``.
    The steps after the first re-solve large components only within
    ``_NEAR_RADIUS`` of what changed since their last exact solve; their
    bounds steer the steps, and the best multipliers are solved again exactly
    before their bound stops the steps or is returned.
    ``gap_hint`` stands in for the gap to the incumbent in the step length while
    there is none (a block's search starts without one; 5% of the whole
    mesh's value there sent the multipliers far off: one local solve of the
    largest component took 0.34 s and its bound fell by 5%).
    ``allowed(upper)`` is how far under the incumbent ``upper`` a bound may
    stay and still stop the steps (the search's gap tolerance; 0 for exact).
    Returns the best bound (of an exact solve), its multipliers (on the
    ``_MU_GRID``) and its relaxation.
    """
    best_bound, best_mu, best = -np.inf, mu, None
    # The steps after the first re-solve large components near their changes only
    # (a T-join, maybe not a minimum one, so its bound may be too high); a bound
    # that decides anything is solved again exactly first.
    proved = (-np.inf, mu, None)

    def prove():
        nonlocal best_bound, best_mu, best, proved, upper
        if best is not None and not best.exact:
            again = _relaxation(search, state, best_mu)
            if not again.touched.any():
                upper = on_feasible(again)
            if again.bound > proved[0]:
                proved = (again.bound, best_mu, again)
        best_bound, best_mu, best = proved

    theta = _THETA0
    last_gain = 0  # iteration of the last rise of the rounded bound
    last_rise = 0  # iteration of the last rise of the bound (or of the last step cut)
    mu_cont = mu.astype(float)
    prev_bound = None
    for it in range(iterations):
        if it == 0 and first is not None:
            out = first
        else:
            out = _relaxation(search, state, mu, near=None if it == 0 else _NEAR_RADIUS)
        if not out.touched.any():
            upper = on_feasible(out)
        if out.exact and out.bound > proved[0]:
            proved = (out.bound, mu, out)
        if out.bound > best_bound + 1e-9:
            last_rise = it
            if rounded(out.bound) > rounded(best_bound):
                last_gain = it
            best_bound, best_mu, best = out.bound, mu, out
        log.debug(
            "lagrange %d: bound %.4f, best %.4f, upper %.4f, %d touched",
            it,
            out.bound,
            best_bound,
            upper,
            int(out.touched.sum()),
        )
        if rounded(best_bound) >= upper - allowed(upper) - 1e-9:
            prove()
            if rounded(best_bound) >= upper - allowed(upper) - 1e-9:
                break
        wait = _PATIENCE if patience is None else patience
        if upper - rounded(best_bound) <= close + 1e-9:
            wait = min(wait, _CLOSE_PATIENCE)
        if it - last_gain >= wait:
            break  # a plateau: branching gains more than further steps
        s = out.subgradient
        s = np.where((mu_cont <= 0) & (s < 0), 0.0, s)
        norm = float(s @ s)
        if norm == 0:
            break
        if np.isfinite(upper):
            gap = upper - out.bound
        else:  # no incumbent yet: the caller's estimate, or a guess
            gap = gap_hint if gap_hint is not None else 0.05 * abs(out.bound) + 1.0
        # The steps accumulate in continuous multipliers; the relaxation takes them
        # rounded to the grid (any multipliers give a valid bound), so that steps
        # shorter than the grid still add up instead of rounding to nothing.
        mu_cont = np.maximum(0.0, mu_cont + theta * gap / norm * s)
        mu = np.round(mu_cont * _MU_GRID) / _MU_GRID
        if prev_bound is not None and out.bound < prev_bound - 1e-9:
            theta *= _DROP_DECAY
        prev_bound = out.bound
        if it - last_rise >= 3:
            # Held-Karp: a stall halves the step and goes back to the best multipliers.
            # (A fixed decay instead left the bound of a 100 x 100 circle front 1%
            # low, or not, depending on the path: 150 to 1050 nodes for 30 to 50 root
            # steps; with this, 190 to 234 nodes for 30 to 60 steps.)
            theta *= 0.5
            last_rise = it
            prove()  # go back to multipliers whose bound is real
            mu_cont = best_mu.astype(float)
            mu = best_mu
    prove()
    return best_bound, best_mu, best


def _blocks(search: _Search) -> np.ndarray:
    """(R,) block of each region: regions linked through the components of the
    search graph that their edges (grid, gadget, opening and mesh edges) lie in.

    Without the boundary node the graph falls apart into components whose
    minimum T-joins are independent, and a region's rules and multipliers
    concern its own edges only: the relaxation, the rules and the objective are
    sums over blocks, and so is the optimum.
    """
    if search._block_label is not None:
        return search._block_label
    g, r = search.g, search.problem.n_regions
    # The matchings' cache has the components already (its graph is this one
    # without the loops, which join no two nodes): 0.14 s on a 7.9e5-quad round.
    comp = search.session.comp if search.session is not None else _inner_components(g)
    # Each edge's component by its end that is no boundary node. (An opening
    # edge whose long edges both end at the boundary is a loop there: it links
    # its region to the boundary's own component, which may merge such regions
    # into one block. Safe, only fewer splits.)
    edge_comp = comp[np.where(g.u == g.boundary_node, g.v, g.u)]
    own = np.flatnonzero(search.reg >= 0)
    nine = search.nine
    rows = np.repeat(np.arange(r), nine.shape[1])
    cols = nine.ravel()
    ok = cols >= 0
    links_r = np.concatenate([search.reg[own], rows[ok]])
    links_c = np.concatenate([edge_comp[own], edge_comp[cols[ok]]])
    m = int(comp.max()) + 1
    graph = coo_matrix(
        (np.ones(links_r.size, dtype=np.int8), (links_r, r + links_c)), shape=(r + m, r + m)
    )
    _, label = connected_components(graph, directed=False)
    search._block_label = label[:r]
    # Each block's largest component, for the order of the blocks' searches.
    size = np.bincount(comp, minlength=m)
    search._block_size = np.zeros(int(label.max()) + 1, dtype=np.int64)
    np.maximum.at(search._block_size, label[links_r], size[links_c])
    return search._block_label


def _gapped_blocks(search: _Search, out: _Relaxed) -> np.ndarray:
    """The blocks (:func:`_blocks`) where ``out`` breaks a rule or keeps slack,
    the one with the largest component first (its first exact relaxation then
    re-matches whatever local steps left stale in it, before the smaller
    blocks' searches, which leave it alone)."""
    label = _blocks(search)
    gapped = np.unique(label[out.touched | (out.slack > 1e-9)])
    return gapped[np.argsort(-search._block_size[gapped], kind="stable")]


def _dive(search: _Search, state, out, fix, mu, on_feasible, steps: int) -> int:
    """Primal heuristic: set the regions that break the rules to ``fix``, solve again.

    Repeated until a refinement obeys the rules (it is offered to
    ``on_feasible``) or ``steps`` relaxations are spent. Started at the root for
    the first incumbents, and from a node's best Lagrangian solution, whose few
    violations such a dive usually settles. A frozen dive that leaves some
    faces' parity no way out opens the regions holding those faces instead.
    Returns the relaxations solved.
    """
    problem = search.problem
    solved = 0
    for _ in range(steps):
        fixed = state.copy()
        fixed[out.touched] = fix
        fixed = _propagate(problem, fixed)
        if fixed is None:
            break
        try:
            new = _relaxation(search, fixed, mu, near=_NEAR_RADIUS)
        except _Unmatchable as err:
            if fix != FROZEN:
                break
            stuck = np.zeros(problem.topology.n_faces, dtype=bool)
            stuck[err.faces[err.faces >= 0]] = True
            fixed = state.copy()
            fixed[out.touched] = FROZEN
            fixed[out.touched & stuck[problem.regions.faces].any(axis=1)] = OPEN
            fixed = _propagate(problem, fixed)
            if fixed is None:
                break
            try:
                new = _relaxation(search, fixed, mu, near=_NEAR_RADIUS)
            except _Unmatchable:
                break
        state, out = fixed, new
        solved += 1
        if not out.touched.any():
            on_feasible(out)
            break
    return solved


def solve_stable_tjoin(
    problem: StableProblem,
    *,
    backend: str = "auto",
    node_limit: int = 2000,
    time_limit: float = 60.0,
    root_iterations: int = 30,
    node_iterations: int = 1,
    slack_iterations: int = 3,
    max_branch: int = 16,
    skip_frozen_dive: bool = True,
    repair_every: int = 20,
    split_blocks: bool | str = "auto",
    parallel: bool | str = "auto",
    gap: float = 0.0,
) -> StableSolution:
    """Exact stable solver: Lagrangian T-join bounds, branching on regions.

    The relaxation (design note) lets a region's grid carry strips without the
    region being opened. Each branch-and-bound node strengthens it by Lagrangian
    relaxation of the valid constraints ``y_e <= o_R`` (an inner or grid edge of
    region R is split only if R is opened): the multipliers are weights on the
    strip graph, so every bound is one T-join, and projected subgradient steps
    (``root_iterations`` at the root, ``node_iterations`` from the parent's
    multipliers elsewhere) raise it. A node whose solution still breaks the
    rules in regions ``r1..rk`` (at most ``max_branch``, most broken first) is
    partitioned into ``k + 1`` children: ``r1`` frozen; ``r1`` opened and ``r2``
    frozen; ...; all of them opened. Nodes are explored best bound first and
    pruned against the incumbent, which a dive provides up front (every
    violating region opened, or, with ``skip_frozen_dive`` only when that finds
    nothing, every one frozen). Exact when the search ends;
    on a node or time limit the incumbent is returned with the smallest open
    bound and ``optimal=False``.

    All relaxations of a search share one graph (:class:`_Search`): after the
    first, only the components of the strip graph that a step or a branch
    changed are matched again, each large one in a fusion-blossom solver kept
    for the whole search (:class:`~fem_adapt.tjoin.TJoinCache`). Subgradient
    steps and dives re-solve a large component only near its changes (a
    T-join, not proved minimum: 30 to 40 ms instead of 200 ms for 2.4e5 nodes);
    every bound that is returned, prunes or stops the steps comes from an
    exact solve.

    Parameters
    ----------
    problem : StableProblem
    backend : {"auto", "fusion-blossom", "pymatching"}
        Matching library of every relaxation (:func:`fem_adapt.tjoin.min_tjoin`);
        ``"auto"`` keeps fusion-blossom solvers for the search when the costs
        are simple fractions, and solves each relaxation afresh otherwise.
    node_limit, time_limit : int, float
        Stop the search there and return the incumbent with its bound.
    root_iterations, node_iterations : int
        Lagrangian steps at the root (at most) and at every other node. The
        root's 30 (40 before block searches took over from it on wide gaps):
        the 7.9e5-quad adaptive rounds 12.5 -> 11.0 s and 8.4 -> 7.7 s (same
        nodes), the 1.2e4-quad circle front 53 -> 51 nodes; 24 took that front
        to 199 nodes.
    slack_iterations : int
        Further steps at a node whose refinement obeys the rules but whose bound
        the multipliers' slack keeps under the incumbent (0: none), before it is
        branched on its slack regions. On a 7.9e5-quad adaptive round (root gap
        17 units) 3 steps took the search from 96 nodes and 37 s to fewer.
    max_branch : int
        At most this many regions split a node.
    skip_frozen_dive : bool
        Run the all-frozen dive only when the all-open dive found nothing.
    repair_every : int
        At the root, at every ``repair_every``-th node, and at every node whose
        bound is no higher than its parent's, dive from the best Lagrangian
        solution (its violating regions opened, or frozen) for an incumbent,
        unless the node is pruned anyway; 0 turns it off. On a 316 x 316 circle
        front this takes the incumbent from 2.0% to 0.5% above the bound within
        90 s. On 3e5-quad adaptive rounds the root bound is often the optimum and
        the root's dives miss it by a few units; the first child that keeps that
        bound finds it (9 nodes instead of 20).
    split_blocks : {"auto", True, False}
        When the root's violations lie in several independent blocks of regions
        (no component of the strip graph holds regions of two), search each
        block on its own, the others held still, and put the blocks' optima
        together: on the 7.9e5-quad adaptive L-shape rounds 39 nodes become 23
        and 29 become 16 (a joint search branches on one block under every
        branch of another). Each block's search costs a few relaxations to
        start, so ``"auto"`` splits only when the root leaves a gap of at least
        ``_SPLIT_GAP_UNITS`` cost units (the 7.9e5-quad rounds: 21 and 23; rounds
        that a joint search closes in 6 to 9 nodes: 2 to 14, where splitting took
        20% longer). ``info["blocks"]`` counts the blocks searched.
    parallel : {"auto", True, False}
        Match the strip graph's large components in two processes at once: a
        worker process (:mod:`fem_adapt.matchworker`, one per process, kept
        for later searches) takes half of them, largest first. Same
        refinement, bound and nodes as without it. ``"auto"``: with at least
        two cores, on search graphs of ``_PARALLEL_NODES`` nodes or more, and
        only with fusion-blossom's kept solvers. ``info["remote"]`` counts the
        components matched in the worker.
    gap : float
        Relative optimality tolerance: nodes whose bound lies within ``gap *
        max(|incumbent|, 1)`` of the incumbent are pruned, so the search may stop
        with a refinement up to that far above the optimum (``solution.gap``
        says how far it is proved to be; ``optimal`` is True only when that is
        0). 0, the default, proves the optimum. For fronts whose relaxation
        keeps a real gap (the circle rims of bench_stable), or to cut the
        block searches of very large rounds.

    Returns
    -------
    StableSolution
        With ``nodes``, ``bound`` and ``info["root_bound"]``. A penalty without a
        small integer scale (``c = pi``) is bracketed between its neighbours on a
        grid of 1/16 (then 1/256), each solved exactly, which proves the optimum
        when both agree (:mod:`fem_adapt.costgrid`); ``info["bracket_grid"]``
        says which grid did.

    Raises
    ------
    InvalidProblemError
        An option out of range, naming it and its value.
    InfeasibleRefinementError
        No stable refinement satisfies the mandatory and forbidden edges (or the
        regions' forced states contradict each other).
    SolverError
        A limit came before any refinement was found.
    """
    for name, value, least in (
        ("node_limit", node_limit, 1),
        ("root_iterations", root_iterations, 1),  # every node solves one relaxation
        ("node_iterations", node_iterations, 1),
        ("slack_iterations", slack_iterations, 0),
        ("max_branch", max_branch, 1),
        ("repair_every", repair_every, 0),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise InvalidProblemError(f"{name} must be an integer >= {least}, got {value!r}")
    time_limit = _check_time_limit(time_limit)
    gap = _check_gap(gap)
    if not isinstance(skip_frozen_dive, (bool, np.bool_)):
        raise InvalidProblemError(
            f"skip_frozen_dive must be True or False, got {skip_frozen_dive!r}"
        )
    for name, value in (("split_blocks", split_blocks), ("parallel", parallel)):
        if not (
            isinstance(value, (bool, np.bool_)) or (isinstance(value, str) and value == "auto")
        ):
            raise InvalidProblemError(f"{name} must be 'auto', True or False, got {value!r}")
    options = {
        "node_limit": node_limit,
        "root_iterations": root_iterations,
        "node_iterations": node_iterations,
        "slack_iterations": slack_iterations,
        "max_branch": max_branch,
        "skip_frozen_dive": skip_frozen_dive,
        "repair_every": repair_every,
        "split_blocks": split_blocks if split_blocks == "auto" else bool(split_blocks),
        "parallel": parallel if parallel == "auto" else bool(parallel),
        "rel_gap": gap,
    }
    try:
        if backend == "auto" and not _cost_unit(problem)[1]:
            bracketed = _solve_bracketed(problem, time_limit, options)
            if bracketed is not None:
                return bracketed
        return _branch_and_bound(problem, backend=backend, time_limit=time_limit, **options)
    finally:
        flush_shared_worker()  # the searches' sessions are gone: free the worker's


def _with_costs(problem: StableProblem, costs: np.ndarray) -> StableProblem:
    """``problem`` with its face penalties and region penalties (concatenated, as
    in :func:`_all_costs`) replaced."""
    y = problem.base.y_costs
    base = dataclasses.replace(problem.base, y_costs=costs[: y.size].reshape(y.shape))
    return dataclasses.replace(problem, base=base, region_cost=costs[y.size :])


def _all_costs(problem: StableProblem) -> np.ndarray:
    return np.concatenate([problem.base.y_costs.ravel(), problem.region_cost])


def _solve_bracketed(problem: StableProblem, time_limit: float, options: dict):
    """The stable optimum for a penalty ``c`` without a small integer scale, from
    exact solves at its neighbours on a grid (:mod:`fem_adapt.costgrid`); None
    when the penalties take several such values (an opened region's credit makes
    the optimum non-monotone in them, so only the chord of one penalty bounds it)."""
    from ..costgrid import penalty_value, solve_bracketed

    start = time.perf_counter()
    costs = _all_costs(problem)
    allowed = np.concatenate(
        [
            np.broadcast_to(problem.base.allow_y, problem.base.y_costs.shape).ravel(),
            np.ones(problem.n_regions, dtype=bool),
        ]
    )
    penalty = penalty_value(costs[allowed], _simple_fraction)
    if penalty is None:
        return None
    nodes = []

    def solve_at(c: np.ndarray):
        near = _with_costs(problem, c)
        # A grid the weight budget cannot take exactly is solved rounded, unproved.
        backend = "auto" if _cost_unit(near)[1] else "pymatching"
        left = max(1.0, time_limit - (time.perf_counter() - start))
        solution = _branch_and_bound(near, backend=backend, time_limit=left, **options)
        nodes.append(solution.nodes)
        return solution, solution.bound

    def true_value(solution: StableSolution) -> float:
        return evaluate_stable(problem, solution.split, solution.opened, solution.grid_x)[0]

    result = solve_bracketed(penalty, costs, solve_at, true_value, monotone=False)
    found = result.solution
    return _make(
        problem,
        found.split.copy(),
        found.opened.copy(),
        found.grid_x.copy(),
        solver="tjoin",
        seconds=time.perf_counter() - start,
        optimal=result.optimal,
        bound=result.bound,
        nodes=int(sum(nodes)),
        info={**found.info, "bracket_grid": result.grid},
    )


def _branch_and_bound(
    problem: StableProblem,
    *,
    backend: str,
    node_limit: int,
    time_limit: float,
    root_iterations: int,
    node_iterations: int,
    slack_iterations: int,
    max_branch: int,
    skip_frozen_dive: bool,
    repair_every: int,
    split_blocks: bool | str,
    parallel: bool | str = False,
    rel_gap: float = 0.0,
) -> StableSolution:
    import heapq

    start = time.perf_counter()
    r = problem.n_regions
    best = None
    best_value = np.inf
    nodes = 0
    limited = False
    # Every refinement's cost is a multiple of 1 / unit (the costs are simple
    # fractions), so a bound rounds up to the next multiple.
    unit, exact_unit = _cost_unit(problem)
    if not exact_unit:
        unit = np.inf
    close = _CLOSE_UNITS / unit if np.isfinite(unit) else 0.0

    def rounded(bound: float) -> float:
        if not np.isfinite(unit) or not np.isfinite(bound):
            return bound
        return float(np.ceil(bound * unit - 1e-6) / unit)

    # Nodes whose bound is within the gap tolerance of the incumbent are pruned;
    # their bounds stay in the result. A node pruned under an incumbent v keeps
    # bound >= v - gap * max(|v|, 1), and later incumbents only fall, so the
    # result is within gap of the optimum (as solution.gap measures it). The
    # block searches share out one fixed tolerance (``block_allowance``).
    block_allowance = None

    def allowed(value: float) -> float:
        if block_allowance is not None:
            return block_allowance
        return rel_gap * max(abs(value), 1.0) if np.isfinite(value) else 0.0

    def on_feasible(out: _Relaxed) -> float:
        nonlocal best, best_value
        if out.value < best_value - 1e-9:
            best_value, best = out.value, (out.split, out.opened, out.x)
        return best_value

    # Two quick dives give the first incumbents: fix every violating region open,
    # or every one frozen, until no region violates. Neither is part of the proof.
    zero = np.zeros(r * _PAIRS)
    root_state = _propagate(problem, problem.state)
    root_out = None  # the root's relaxation at zero multipliers, shared with the search
    search = None
    if root_state is not None:
        search = _Search(problem, root_state, backend, parallel)
        try:
            root_out = _relaxation(search, root_state, zero)
            nodes += 1
        except _Unmatchable:
            pass  # the search below reports it
    if root_out is not None and not root_out.touched.any():
        on_feasible(root_out)
    elif root_out is not None:
        for fix in (OPEN, FROZEN):
            if best is not None and skip_frozen_dive:
                break
            steps = min(max(1, r), node_limit // 4 - nodes)
            nodes += _dive(search, root_state, root_out, fix, zero, on_feasible, steps)

    counter = 0
    root_bound = -np.inf
    gap_hint = None  # a block's search: the root's gap, for steps without an incumbent

    def explore(state0: np.ndarray, mu0: np.ndarray):
        """Best-first search from ``state0``: the incumbent ends in ``best``.

        The whole problem's search (``search.block`` None) or one block's.
        Returns the smallest bound of the nodes left open (``best_value`` when
        none) and None; or, for the whole problem's search when its first
        node's violations lie in several independent blocks of regions (see
        :func:`_blocks`), ``best_value`` and that node ``(state, mu, out,
        bound, gapped blocks)`` instead of its children.
        """
        whole = search.block is None
        first_iterations = root_iterations if whole else _BLOCK_ITERATIONS
        nonlocal counter, nodes, limited, root_bound
        # Among equal bounds the newest node first: a depth-first tie-break.
        heap: list[tuple[float, int, np.ndarray, np.ndarray]] = [(-np.inf, 0, state0, mu0)]
        first = True
        pruned = np.inf  # the least bound of the nodes pruned within the tolerance
        while heap:
            if nodes >= node_limit or time.perf_counter() - start > time_limit:
                limited = True
                break
            lb, _, state, mu = heapq.heappop(heap)
            if lb >= best_value - allowed(best_value) - 1e-9:
                pruned = min(pruned, lb)
                continue
            state = _propagate(problem, state)
            if state is None:
                if first:
                    raise InfeasibleRefinementError(
                        "the y-regions' states contradict each other: no stable refinement",
                        faces=problem.regions.faces.ravel(),
                    )
                continue
            try:
                bound, mu, out = _lagrange(
                    search,
                    state,
                    mu,
                    best_value,
                    first_iterations if first else node_iterations,
                    on_feasible,
                    first=root_out
                    if first and whole and np.array_equal(state, root_state)
                    else None,
                    rounded=rounded,
                    close=close,
                    gap_hint=gap_hint,
                    allowed=allowed,
                )
                nodes += 1
                if (
                    not first
                    and slack_iterations
                    and not out.touched.any()
                    and rounded(bound) < best_value - 1e-9
                ):
                    # The refinement obeys the rules; only the multipliers' slack keeps
                    # the bound low. A few steps lower them, where branching on the
                    # slack regions would split the node into up to max_branch + 1.
                    more = _lagrange(
                        search,
                        state,
                        mu,
                        best_value,
                        slack_iterations,
                        on_feasible,
                        first=out,
                        rounded=rounded,
                        close=close,
                        gap_hint=gap_hint,
                        allowed=allowed,
                    )
                    if more[0] > bound:
                        bound, mu, out = more
            except _Unmatchable:
                if first and whole:
                    raise InfeasibleRefinementError(
                        "no stable refinement satisfies the constraints",
                        edges=np.flatnonzero(problem.base.mandatory | problem.base.forbidden),
                    ) from None
                continue
            bound = rounded(bound)
            if first and whole:
                root_bound = bound
            # A node that keeps its parent's bound is where the optimum most likely
            # sits; one that is pruned anyway cannot improve the incumbent.
            if (
                out.touched.any()
                and repair_every
                and bound < best_value - 1e-9
                and (first or nodes % repair_every == 0 or bound <= lb)
            ):
                for fix in (OPEN, FROZEN):
                    _dive(search, state, out, fix, mu, on_feasible, 4)
            log.debug(
                "stable node %d: bound %.3f (parent %.3f), incumbent %.3f, %d regions break "
                "rules, %.2f s",
                nodes,
                bound,
                lb,
                best_value,
                int(out.touched.sum()),
                time.perf_counter() - start,
            )
            bound = max(bound, lb)  # the parent's bound holds for its children too
            if bound >= best_value - allowed(best_value) - 1e-9:
                pruned = min(pruned, bound)
                first = False
                continue
            wide = split_blocks is True or (
                split_blocks == "auto"
                and np.isfinite(unit)
                and best_value - bound >= _SPLIT_GAP_UNITS / unit - 1e-9
            )
            # (Only with the kept per-component solvers: the other blocks' T-joins
            # must stay the same within a block's search, which a fresh matching
            # of the whole graph per relaxation does not promise when ties break
            # another way.)
            kept = search.session is not None and search.use_session
            if first and whole and wide and kept:
                gapped = _gapped_blocks(search, out)
                if gapped.size > 1:
                    return best_value, (state, mu, out, bound, gapped)
            first = False
            if out.touched.any():
                score = np.bincount(
                    np.arange(r * _PAIRS) // _PAIRS,
                    weights=np.maximum(out.subgradient, 0),
                    minlength=r,
                )
                candidates = np.flatnonzero(out.touched)
                candidates = candidates[np.argsort(-score[candidates], kind="stable")]
            else:
                # A refinement that obeys the rules but whose multipliers keep slack.
                candidates = np.flatnonzero(out.slack > 1e-9)
                candidates = candidates[np.argsort(-out.slack[candidates], kind="stable")]
                if candidates.size == 0:  # pragma: no cover - then bound == value
                    continue
            prefix = state.copy()
            for j in candidates[:max_branch]:
                child = prefix.copy()
                child[j] = FROZEN
                counter += 1
                heapq.heappush(heap, (bound, -counter, child, mu))
                prefix[j] = OPEN
            counter += 1
            heapq.heappush(heap, (bound, -counter, prefix, mu))
        open_bounds = [lb for lb, _, _, _ in heap if lb < best_value]
        return min([best_value, pruned, *open_bounds]), None

    bound, forked = explore(problem.state.copy(), zero)
    blocks_searched = 0
    if forked is not None:
        # The root's violations lie in independent blocks of regions (no strip
        # graph component holds regions of two), so the optimum is each block's
        # optimum: each is searched on its own, the others held still at the
        # root's state and multipliers. A joint search branches on one block
        # under every branch of another, solving the same sub-searches again
        # and again.
        state0, mu0, out0, bound0, gapped = forked
        label = _blocks(search)
        free = state0 == FREE
        fixed = state0.copy()  # each block's optimum, put together at the end
        # The other blocks obey the rules without slack: this refinement is their optimum.
        settled = free & ~np.isin(label, gapped)
        fixed[settled] = np.where(out0.opened[settled], OPEN, FROZEN)
        # The root search's incumbent (its dives' and relaxations'), kept if a
        # block's search stops short or its optimum is put together worse.
        joint = best, best_value
        gap = 0.0
        if np.isfinite(best_value):
            gap_hint = max(best_value - bound0, 1.0)
        # Each block's search may leave an equal share of the tolerance, taken at
        # the least max(|v|, 1) over [bound0, incumbent], where the objective will
        # lie: the blocks' gaps add up to at most the whole one.
        if rel_gap and np.isfinite(best_value):
            lo, hi = bound0, best_value
            least = 1.0 if lo <= 1 and hi >= -1 else min(abs(lo), abs(hi))
            block_allowance = rel_gap * least / gapped.size
        for b in gapped.tolist():
            mask = label == b
            search.block = mask
            best, best_value = None, np.inf
            before = nodes
            try:
                # Every search starts from the root's state, so that the other
                # blocks' components keep their matching (fixing a finished block
                # would match it again at the next start). Its first relaxation
                # is exact: every other component, stale after local steps or
                # not, is then matched exactly and stays so, and values compare.
                block_bound, _ = explore(state0, mu0)
            finally:
                search.block = None
            blocks_searched += nodes > before
            if best is None:
                if not limited:  # pragma: no cover - the joint incumbent has a refinement
                    raise SolverError("internal error: a block's search found no refinement")
                break
            take = mask & free
            fixed[take] = np.where(best[1][take], OPEN, FROZEN)
            gap += best_value - min(block_bound, best_value)
        else:
            final_state = _propagate(problem, fixed)
            try:
                final = None if final_state is None else _relaxation(search, final_state)
            except _Unmatchable:  # pragma: no cover - invariant
                final = None
            if final is None or final.touched.any():  # pragma: no cover - invariant
                raise SolverError("internal error: the blocks' optima do not fit together")
            if final.value < joint[1] - 1e-9 or not limited:
                joint = (final.split, final.opened, final.x), final.value
            bound0 = max(bound0, final.value - gap)
        best, best_value = joint
        bound = bound0
    if best is None:
        if limited:
            raise SolverError(
                f"the stable branch and bound found no refinement within {node_limit} nodes / "
                f"{time_limit} s"
            )
        raise InfeasibleRefinementError("no stable refinement satisfies the constraints")
    bound = min(bound, best_value)
    if not exact_unit:
        # The relaxations matched rounded weights: no bound is proved.
        bound, limited = -np.inf, True
    # Proved optimal: the search ended and no node was left within the tolerance.
    proved = not limited and bound >= best_value - 1e-9
    split, opened, x = best
    log.debug("stable tjoin: %d nodes, %d regions, %s", nodes, r, "limited" if limited else "exact")
    return _make(
        problem,
        split,
        opened,
        x,
        solver="tjoin",
        seconds=time.perf_counter() - start,
        optimal=proved,
        bound=bound,
        nodes=nodes,
        info={
            "gap_tolerance": float(rel_gap),
            "regions": r,
            "root_bound": float(root_bound),
            "blocks": blocks_searched,
            "remote": _remote_components(search),
        },
    )


def warm_worker_for(n_faces: int) -> bool:
    """Start the matching worker now if a search on ``n_faces`` quads will use it.

    Its interpreter takes about half a second to import; an adaptive loop
    calls this after each round, so that the import overlaps the next round's
    FE solve instead of delaying its search. Returns whether it is (being)
    started.
    """
    if not _worker_pays(2 * n_faces):  # (two strip-graph nodes a face)
        return False
    worker = shared_worker()
    worker.warm()
    return not worker.broken


def _worker_pays(n_nodes: int) -> bool:
    """``parallel="auto"``: whether a search graph of ``n_nodes`` nodes uses the worker."""
    return n_nodes >= _PARALLEL_NODES and cpu_count() >= 2


def _remote_components(search: _Search | None) -> int:
    """Components whose matchings the search's worker process did."""
    cache = None if search is None else search.session
    if cache is None:
        return 0
    return sum(1 for _, _, session in cache.sessions.values() if session.remote)


def solve_stable(
    problem: StableProblem, method: str = "auto", *, time_limit: float = 60.0, gap: float = 0.0
) -> StableSolution:
    """Solve a stable problem: ``auto``/``tjoin`` (exact, fast) or ``milp`` (reference).

    Parameters
    ----------
    problem : StableProblem
        From :func:`~fem_adapt.stable.formulate_stable`.
    method : {"auto", "tjoin", "milp"}
        ``auto`` and ``tjoin``: :func:`solve_stable_tjoin`; ``milp``:
        :func:`~fem_adapt.stable.solve_stable_milp` (HiGHS).
    time_limit : float
        Seconds; on the limit the incumbent comes back with ``optimal=False``.
    gap : float
        Relative optimality tolerance in [0, 1) (0, the default: prove the optimum).

    Returns
    -------
    StableSolution
        The split edges, opened regions and grid edges, with objective, bound
        and branch-and-bound nodes.

    Raises
    ------
    InvalidProblemError
        An unknown ``method``, or a ``time_limit`` or ``gap`` out of range.
    InfeasibleRefinementError
        No stable refinement satisfies the mandatory and forbidden edges.
    SolverError
        The limit came before any refinement was found.
    """
    if method in ("auto", "tjoin"):
        return solve_stable_tjoin(problem, time_limit=time_limit, gap=gap)
    if method == "milp":
        return solve_stable_milp(problem, time_limit=time_limit, gap=gap)
    raise InvalidProblemError(f"method must be 'auto', 'tjoin' or 'milp', got {method!r}")
