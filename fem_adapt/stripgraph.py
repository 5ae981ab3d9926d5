"""The strip graph of a refinement problem (design note, "The strip graph").

Two nodes per face: ``2 f`` carries the strip direction through local edges 0
and 2, ``2 f + 1`` the one through edges 1 and 3; node ``2 M`` is the free
boundary node. A split mask is feasible exactly when, with a set of turn
edges, every face node has even degree, so the problem is a minimum T-join
where ``T`` holds the face nodes with an odd number of mandatory edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .formulation import RefinementProblem

__all__ = ["StripGraph", "strip_graph", "flip_parity", "TURN", "STOP"]

#: ``label`` of a turn edge (a y-configuration, cost ``c``).
TURN = -1
#: ``label`` of a stop edge (3-refinement: a strip ending inside a face, cost ``2 c``).
STOP = -2


@dataclass(frozen=True, eq=False)
class StripGraph:
    """Edge list of the strip graph with the mandatory edges removed.

    Attributes
    ----------
    n_nodes : int
        ``2 M + 1``; the last node is the free boundary node.
    u, v : (K,) int arrays
        Edge endpoints; ``v`` is the boundary node for boundary edges.
    weight : (K,) float array
    label : (K,) int array
        Mesh edge id, or :data:`TURN` / :data:`STOP`.
    face : (K,) int array
        The face of ``u`` (for turn and stop edges, the face they belong to).
    odd : (n_nodes,) bool array
        The set T (the boundary node is never in it: it is free).
    node_face : (n_nodes,) int array
        The mesh face each node belongs to (for error messages); ``node // 2``
        by default.

    Faces with a zero penalty have their zero-cost turn (and, for 3-refinement,
    stop) edges contracted: node ``2 f + 1`` is merged into ``2 f`` (or both into
    the boundary node), so no edge weighs zero; the split mask, from which the
    objective is recomputed, is unaffected.
    """

    n_nodes: int
    u: np.ndarray
    v: np.ndarray
    weight: np.ndarray
    label: np.ndarray
    face: np.ndarray
    odd: np.ndarray
    node_face: np.ndarray | None = None

    def __post_init__(self):
        if self.node_face is None:
            nf = np.arange(self.n_nodes) // 2
            nf[-1] = -1
            object.__setattr__(self, "node_face", nf)

    @property
    def boundary_node(self) -> int:
        return self.n_nodes - 1


def flip_parity(odd: np.ndarray, *ends: np.ndarray) -> np.ndarray:
    """Flip ``odd`` (in place) at every node once per occurrence in ``ends``.

    The parity change of taking the edges with those ends. An XOR at the few
    ends, not a count over all nodes: a ``bincount`` with ``minlength`` of a
    million nodes cost 5 to 20 ms per relaxation on a 7.9e5-quad round.
    Returns ``odd``.
    """
    for e in ends:
        np.bitwise_xor.at(odd, e, True)
    return odd


def strip_graph(problem: RefinementProblem) -> StripGraph:
    """Build the strip graph of a per-face-cost problem (vectorized).

    For 3-refinement each face node also gets a stop edge of weight ``2 c_f`` to
    the boundary node (design note, "3-refinement").
    """
    topo = problem.topology
    m = topo.n_faces
    boundary_node = 2 * m
    f0, f1 = topo.edge_faces
    k0, k1 = topo.edge_local
    node0 = 2 * f0 + k0 % 2
    node1 = np.where(f1 >= 0, 2 * f1 + k1 % 2, boundary_node)

    # A turn of cost 0 joins a face's two nodes for free, and in 3-refinement a stop
    # of cost 0 makes them free: contract those edges instead of giving the
    # matching library zero weights (fusion-blossom 0.2 panics on some of them).
    node_map = np.arange(2 * m + 1)
    zero = problem.allow_y & (problem.face_costs == 0)
    zf = np.flatnonzero(zero)
    if problem.scheme == "three":
        node_map[2 * zf] = boundary_node
        node_map[2 * zf + 1] = boundary_node
    else:
        node_map[2 * zf + 1] = 2 * zf
    node0 = node_map[node0]
    node1 = node_map[node1]
    # Keep the boundary node second so that ``u`` is always a face node.
    swap = node0 == boundary_node
    node0, node1 = np.where(swap, node1, node0), np.where(swap, node0, node1)
    face_of_u = np.where(swap, np.where(f1 >= 0, f1, f0), f0)

    mand = problem.mandatory
    parity = np.bincount(node0[mand], minlength=2 * m + 1) + np.bincount(
        node1[mand], minlength=2 * m + 1
    )
    odd = parity % 2 == 1
    odd[boundary_node] = False

    free = ~mand & ~problem.forbidden & (node0 != node1)
    e = np.flatnonzero(free)
    parts_u = [node0[e]]
    parts_v = [node1[e]]
    parts_w = [np.ones(e.size)]
    parts_l = [e]
    parts_f = [face_of_u[e]]

    faces = np.flatnonzero(problem.allow_y & ~zero)
    c = problem.face_costs[faces]
    parts_u.append(2 * faces)
    parts_v.append(2 * faces + 1)
    parts_w.append(c)
    parts_l.append(np.full(faces.size, TURN))
    parts_f.append(faces)
    if problem.scheme == "three":
        for d in (0, 1):
            parts_u.append(2 * faces + d)
            parts_v.append(np.full(faces.size, boundary_node))
            parts_w.append(2 * c)
            parts_l.append(np.full(faces.size, STOP))
            parts_f.append(faces)
    return StripGraph(
        n_nodes=2 * m + 1,
        u=np.concatenate(parts_u).astype(np.int64),
        v=np.concatenate(parts_v).astype(np.int64),
        weight=np.concatenate(parts_w).astype(np.float64),
        label=np.concatenate(parts_l).astype(np.int64),
        face=np.concatenate(parts_f).astype(np.int64),
        odd=odd,
    )
