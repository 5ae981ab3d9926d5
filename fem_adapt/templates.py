"""Refinement templates: turn a split mask into a conforming quad mesh.

A :class:`~fem_adapt.solution.RefinementSolution` says which edges to split;
:func:`apply_refinement` replaces every face by the children of the template its
split pattern selects and returns the new mesh together with where each new face
lies in the *original* input mesh (:class:`MeshHistory`), so that repeated
refinement places vertices through the original quads' bilinear maps instead of
through ever more distorted intermediate cells.

Reference square
----------------
Face corners ``t[0..3]`` sit at ``v0=(0,0)``, ``v1=(1,0)``, ``v2=(1,1)``, ``v3=(0,1)``
of the reference square; local edge ``k`` runs from ``v_k`` to ``v_{k+1}``. The
templates are written counter-clockwise in that square, so children inherit the
parent's orientation whichever way the input cells turn.

Template codes
--------------
Scheme ``"simple"`` (edges split at the midpoint):
``0`` copy, ``1`` 1-to-2, ``2`` 1-to-3 (y), ``3`` 1-to-4.
Scheme ``"three"`` (edges split at 1/3 and 2/3):
``10`` copy, ``11`` three strips, ``12`` two adjacent sides (one valence-3
vertex), ``13`` 3x3 grid, ``14`` one side (two valence-3 vertices), ``15`` three
sides (two valence-3 vertices).

Every template is a table built once at import from exact rational coordinates;
the children of all faces sharing a split pattern are then produced together with
numpy fancy indexing, so the cost is linear in the mesh size with no Python loop
per face or edge.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import TYPE_CHECKING

import numpy as np
from skfem import MeshQuad1

from .errors import InvalidProblemError, _preview, _require_mesh

if TYPE_CHECKING:
    from .solution import RefinementSolution

__all__ = [
    "MeshHistory",
    "RefinedMesh",
    "apply_refinement",
    "TEMPLATE_NAMES",
    "Y_TEMPLATES",
]

TEMPLATE_NAMES: dict[int, str] = {
    0: "copy",
    1: "1-to-2",
    2: "1-to-3 (y)",
    3: "1-to-4",
    10: "copy (3-refinement)",
    11: "three strips",
    12: "two adjacent sides (3-refinement)",
    13: "3x3 grid",
    14: "one side (3-refinement)",
    15: "three sides (3-refinement)",
}
"""Name of each template code stored in :attr:`RefinedMesh.template`."""

Y_TEMPLATES: frozenset[int] = frozenset({2, 12, 14, 15})
"""Template codes with valence-3 interior vertices (the paper's y-configurations).

Their children get a :attr:`RefinedMesh.y_region` id, one id per parent face.
"""

_PIECES = {"simple": 2, "three": 3}

# ---------------------------------------------------------------------------
# Template tables
# ---------------------------------------------------------------------------

_Point = tuple[Fraction, Fraction]
_CORNERS: tuple[_Point, ...] = tuple(
    (Fraction(x), Fraction(y)) for x, y in ((0, 0), (1, 0), (1, 1), (0, 1))
)


def _pt(x, y) -> _Point:
    return (Fraction(x), Fraction(y))


def _rotate(point: _Point, r: int) -> _Point:
    """Rotate a reference point by ``r`` quarter turns about the centre.

    One quarter turn maps ``v_k`` to ``v_{k+1}`` and so local edge ``k`` to ``k+1``.
    """
    x, y = point
    for _ in range(r % 4):
        x, y = 1 - y, x
    return (x, y)


def _label(point: _Point, n: int) -> tuple:
    """Classify a reference point: corner, point ``j`` of ``n - 1`` on a local edge, or interior.

    Edge point ``("e", k, j)`` lies at fraction ``j / n`` from ``v_k`` towards ``v_{k+1}``.
    """
    x, y = point
    for k, c in enumerate(_CORNERS):
        if point == c:
            return ("v", k)
    # Fraction along local edge k from v_k, for points on that edge.
    on_edge = ((y == 0, x), (x == 1, y), (y == 1, 1 - x), (x == 0, 1 - y))
    for k, (on, s) in enumerate(on_edge):
        if on:
            j = s * n
            if j.denominator != 1 or not 0 < j < n:
                raise AssertionError(f"template point {point} is not an edge point for n={n}")
            return ("e", k, int(j))
    return ("i", x, y)


def _signed_area(quad: list[_Point]) -> Fraction:
    s = Fraction(0)
    for i in range(4):
        (x0, y0), (x1, y1) = quad[i], quad[(i + 1) % 4]
        s += x0 * y1 - x1 * y0
    return s / 2


def _weights(point: _Point) -> list[float]:
    """Bilinear weights of the four corners at a reference point."""
    a, b = point
    return [float((1 - a) * (1 - b)), float(a * (1 - b)), float(a * b), float((1 - a) * b)]


@dataclass(frozen=True)
class _Table:
    """One template in one rotation, ready for vectorized use.

    Local points: 0..3 the corners, then ``edge_points`` (``(k, j)``, sorted), then
    the interior points in order of first appearance.
    """

    code: int
    children: np.ndarray  # (nc, 4) local point indices, counter-clockwise in the reference
    edge_points: tuple[tuple[int, int], ...]
    child_weights: np.ndarray  # (nc, 4, 4): [child, child corner, parent corner]
    interior_weights: np.ndarray  # (ni, 4)
    interior_edges: np.ndarray  # (ne, 2) local point pairs of edges inside the parent

    @property
    def n_children(self) -> int:
        return self.children.shape[0]

    @property
    def n_interior(self) -> int:
        return self.interior_weights.shape[0]


def _build_table(code: int, children: list[list[_Point]], split: set[int], n: int) -> _Table:
    """Turn a template in reference coordinates into a :class:`_Table`, checking it."""
    labels = [[_label(q, n) for q in child] for child in children]
    edge_points = sorted({lab[1:] for child in labels for lab in child if lab[0] == "e"})
    expected = sorted((k, j) for k in split for j in range(1, n))
    # Conformity with the neighbours: exactly the points of the split edges appear.
    if edge_points != expected:
        raise AssertionError(f"template {code}: edge points {edge_points}, expected {expected}")
    interior: list[tuple] = []
    for child in labels:
        for lab in child:
            if lab[0] == "i" and lab not in interior:
                interior.append(lab)
    index = {("v", k): k for k in range(4)}
    index.update({("e", k, j): 4 + i for i, (k, j) in enumerate(edge_points)})
    index.update({lab: 4 + len(edge_points) + i for i, lab in enumerate(interior)})
    area = Fraction(0)
    for child in children:
        a = _signed_area(child)
        if a <= 0:
            raise AssertionError(f"template {code}: child {child} is not counter-clockwise")
        area += a
    if area != 1:
        raise AssertionError(f"template {code}: children cover area {area}, expected 1")
    # Each edge inside the parent must be shared by exactly two children, each
    # sub-edge of the parent's sides by one: the template itself is conforming.
    uses: dict[frozenset, int] = {}
    for child in labels:
        for i in range(4):
            key = frozenset((child[i], child[(i + 1) % 4]))
            uses[key] = uses.get(key, 0) + 1
    inner = []
    for key, count in uses.items():
        a, b = (_ref_of(lab, n) for lab in key)
        on_side = any(_on_side(a, k) and _on_side(b, k) for k in range(4))
        if count != (1 if on_side else 2):
            raise AssertionError(f"template {code}: edge {set(key)} used {count} times")
        if not on_side:
            inner.append(sorted(index[lab] for lab in key))
    return _Table(
        code=code,
        children=np.array([[index[lab] for lab in child] for child in labels], dtype=np.int64),
        edge_points=tuple(edge_points),
        child_weights=np.array([[_weights(q) for q in child] for child in children]),
        interior_weights=np.array([_weights(lab[1:]) for lab in interior]).reshape(-1, 4),
        interior_edges=np.array(sorted(inner), dtype=np.int64).reshape(-1, 2),
    )


def _ref_of(label: tuple, n: int) -> _Point:
    if label[0] == "v":
        return _CORNERS[label[1]]
    if label[0] == "e":
        k, j = label[1:]
        (x0, y0), (x1, y1) = _CORNERS[k], _CORNERS[(k + 1) % 4]
        s = Fraction(j, n)
        return (x0 + s * (x1 - x0), y0 + s * (y1 - y0))
    return label[1:]


def _on_side(point: _Point, k: int) -> bool:
    x, y = point
    return (y == 0, x == 1, y == 1, x == 0)[k]


def _canonical_simple() -> list[tuple[int, set[int], list[list[_Point]]]]:
    v0, v1, v2, v3 = _CORNERS
    m = [
        _pt(Fraction(1, 2), 0),
        _pt(1, Fraction(1, 2)),
        _pt(Fraction(1, 2), 1),
        _pt(0, Fraction(1, 2)),
    ]
    c = _pt(Fraction(1, 2), Fraction(1, 2))
    v = list(_CORNERS)
    return [
        (0, set(), [[v0, v1, v2, v3]]),
        (1, {0, 2}, [[v0, m[0], m[2], v3], [m[0], v1, v2, m[2]]]),
        (2, {0, 1}, [[v1, m[1], c, m[0]], [m[1], v2, v3, c], [m[0], c, v3, v0]]),
        (3, {0, 1, 2, 3}, [[v[k], m[k], c, m[k - 1]] for k in range(4)]),
    ]


def _canonical_three() -> list[tuple[int, set[int], list[list[_Point]]]]:
    v0, v1, v2, v3 = _CORNERS
    f = Fraction
    b1, b2 = _pt(f(1, 3), 0), _pt(f(2, 3), 0)
    r1, r2 = _pt(1, f(1, 3)), _pt(1, f(2, 3))
    t1, t2 = _pt(f(2, 3), 1), _pt(f(1, 3), 1)  # edge 2 runs from v2 to v3
    g = [[_pt(f(i, 3), f(j, 3)) for j in range(4)] for i in range(4)]
    big_p, big_q = _pt(f(2, 3), f(1, 3)), _pt(f(1, 3), f(2, 3))
    i1, i2 = _pt(f(1, 3), f(1, 2)), _pt(f(2, 3), f(1, 2))
    c1, c2 = _pt(f(5, 6), f(1, 3)), _pt(f(5, 6), f(2, 3))
    return [
        (10, set(), [[v0, v1, v2, v3]]),
        (11, {0, 2}, [[v0, b1, t2, v3], [b1, b2, t1, t2], [b2, v1, v2, t1]]),
        (
            12,
            {0, 1},
            [
                [b2, v1, r1, big_p],
                [b1, b2, big_p, big_q],
                [big_p, r1, r2, big_q],
                [v0, b1, big_q, v3],
                [big_q, r2, v2, v3],
            ],
        ),
        (
            13,
            {0, 1, 2, 3},
            [
                [g[i][j], g[i + 1][j], g[i + 1][j + 1], g[i][j + 1]]
                for j in range(3)
                for i in range(3)
            ],
        ),
        (14, {0}, [[v0, b1, i1, v3], [b1, b2, i2, i1], [b2, v1, v2, i2], [i1, i2, v2, v3]]),
        (
            15,
            {0, 1, 2},
            [
                [v0, b1, t2, v3],
                [b1, b2, t1, t2],
                # Right column [2/3, 1] x [0, 1]: the one-side template turned so
                # that its split side is the column's x = 1 side (edge 1).
                [v1, r1, c1, b2],
                [r1, r2, c2, c1],
                [r2, v2, t1, c2],
                [c1, c2, t1, b2],
            ],
        ),
    ]


def _build_tables(scheme: str) -> list[_Table | None]:
    """Tables indexed by split pattern ``sum(s_k << k)``; None for patterns the scheme forbids."""
    n = _PIECES[scheme]
    canon = _canonical_simple() if scheme == "simple" else _canonical_three()
    tables: list[_Table | None] = [None] * 16
    for code, split, children in canon:
        for r in range(4):
            rotated = {(k + r) % 4 for k in split}
            pattern = sum(1 << k for k in rotated)
            if tables[pattern] is not None:
                continue  # symmetric templates: keep the smallest rotation
            kids = [[_rotate(q, r) for q in child] for child in children]
            tables[pattern] = _build_table(code, kids, rotated, n)
    return tables


_TABLES: dict[str, list[_Table | None]] = {s: _build_tables(s) for s in _PIECES}


# ---------------------------------------------------------------------------
# History
# ---------------------------------------------------------------------------

_UNIT_CORNERS = np.array([[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])


def _child_reference(tables: list[_Table | None]):
    """All children's corners in their parent's reference square, by pattern.

    Returns ``(ref (2, 4, K), code (K,) int8, offset (16,))``: the children of
    pattern ``k`` are rows ``offset[k] .. offset[k] + n_children - 1``.
    """
    refs, codes, offset, start = [], [], np.zeros(len(tables), dtype=np.int64), 0
    for k, tab in enumerate(tables):
        offset[k] = start
        if tab is None:
            continue
        refs.append(np.einsum("cqj,dj->dqc", tab.child_weights, _UNIT_CORNERS))
        codes.append(np.full(tab.n_children, tab.code, dtype=np.int8))
        start += tab.n_children
    return np.concatenate(refs, axis=2), np.concatenate(codes), offset


_CHILD_REF = {s: _child_reference(tables) for s, tables in _TABLES.items()}


def _bilinear(corners: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear map of quads ``corners`` (2, 4, K) at reference points ``a, b`` (..., K).

    Returns shape (2, ..., K): point ``[..., i]`` is mapped by quad ``i``.
    """
    shape = (2,) + (1,) * (np.ndim(a) - 1) + (corners.shape[2],)
    w = ((1 - a) * (1 - b), a * (1 - b), a * b, (1 - a) * b)
    out = corners[:, 0].reshape(shape) * w[0]
    for j in range(1, 4):
        out += corners[:, j].reshape(shape) * w[j]
    return out


def _freeze(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


@dataclass(frozen=True, eq=False)
class MeshHistory:
    """Where each face of a mesh lies in the ORIGINAL input mesh.

    Attributes
    ----------
    origin : (M,) int array
        Face of the original mesh containing this face.
    param : (2, 4, M) float array
        This face's corners in the parametric square ``[0, 1]^2`` of its origin quad.
    origin_corners : (2, 4, M) float array
        Physical corners of the origin quad; they define its bilinear map.
    """

    origin: np.ndarray
    param: np.ndarray
    origin_corners: np.ndarray

    def __post_init__(self):
        m = np.shape(self.origin)
        if len(m) != 1:
            raise InvalidProblemError(f"history origin must have shape (M,), got {m}")
        for name in ("param", "origin_corners"):
            shape = np.shape(getattr(self, name))
            if shape != (2, 4, m[0]):
                raise InvalidProblemError(
                    f"history {name} must have shape (2, 4, {m[0]}), got {shape}"
                )

    @property
    def n_faces(self) -> int:
        return int(self.origin.shape[0])

    @classmethod
    def identity(cls, p: np.ndarray, t: np.ndarray) -> MeshHistory:
        """History of an original mesh: every face is its own origin.

        Parameters
        ----------
        p : (2, N) float array
        t : (4, M) int array
        """
        p = np.asarray(p, dtype=np.float64)
        t = np.asarray(t)
        m = t.shape[1]
        param = np.ascontiguousarray(np.broadcast_to(_UNIT_CORNERS[:, :, None], (2, 4, m)))
        origin = np.arange(m, dtype=np.int64)
        corners = p[:, t]
        _freeze(origin, param, corners)
        return cls(origin=origin, param=param, origin_corners=corners)

    def positions(self) -> np.ndarray:
        """Physical corners (2, 4, M) implied by the history (the origin maps at ``param``)."""
        return _bilinear(self.origin_corners, self.param[0], self.param[1])


@dataclass(frozen=True, eq=False)
class RefinedMesh:
    """The result of :func:`apply_refinement`.

    Attributes
    ----------
    mesh : skfem.MeshQuad1
        The output mesh; named boundaries and subdomains inherited from the input.
    parent : (M',) int array
        Input face each output face came from (children of a face are contiguous).
    history : MeshHistory
        Composed history of the output faces, to pass to the next refinement.
    template : (M',) int8 array
        Code of the template that produced the face (see :data:`TEMPLATE_NAMES`).
    y_region : (M',) int array
        Id ``0..R-1`` of the y-configuration face (a template of
        :data:`Y_TEMPLATES`) the face belongs to in this round, ``-1`` otherwise.
    solution : RefinementSolution
        The solution that was applied.
    local : (2, 4, M') float array
        Corners of each output face in its PARENT's reference square ``[0, 1]^2``
        (``v0=(0,0)``, ``v1=(1,0)``, ``v2=(1,1)``, ``v3=(0,1)`` for the parent's
        ``t[0..3]``), in the output face's corner order; exact template
        coordinates, for transferring fields through the parent map. None only
        for objects built by hand.
    """

    mesh: MeshQuad1
    parent: np.ndarray
    history: MeshHistory
    template: np.ndarray
    y_region: np.ndarray
    solution: RefinementSolution
    local: np.ndarray | None = None

    @property
    def n_y_regions(self) -> int:
        return int(self.y_region.max(initial=-1)) + 1


# ---------------------------------------------------------------------------
# Apply
# ---------------------------------------------------------------------------


def _exclusive_cumsum(counts: np.ndarray) -> np.ndarray:
    out = np.zeros(len(counts), dtype=np.int64)
    np.cumsum(counts[:-1], out=out[1:])
    return out


def _facet_ranks(
    lo_all: np.ndarray,
    hi_all: np.ndarray,
    n_vertices: int,
    q_lo: np.ndarray,
    q_hi: np.ndarray,
    start: np.ndarray | None = None,
) -> np.ndarray:
    """Index of edges ``(q_lo, q_hi)`` in the lexicographic list of all edges ``(lo_all, hi_all)``.

    skfem numbers facets by sorting the vertex pairs, so this is the output facet id.
    Sorting every output edge would cost a full sort; instead count edges per lower
    vertex (linear) and sort only the edges whose lower vertex some query shares.
    ``start``: the number of distinct edges below each lower vertex, when the
    lists hold edges more than once (then the caller knows it); by default each
    edge is listed once.
    """
    if start is None:
        start = _exclusive_cumsum(np.bincount(lo_all, minlength=n_vertices))
    mark = np.zeros(n_vertices, dtype=bool)
    mark[q_lo] = True
    sel = mark[lo_all]
    keys = np.unique(lo_all[sel] * n_vertices + hi_all[sel])
    q = q_lo * n_vertices + q_hi
    pos = np.searchsorted(keys, q)
    if keys.size == 0 or not np.array_equal(keys[np.minimum(pos, len(keys) - 1)], q):
        raise AssertionError("a looked-up pair is not an edge of the mesh")
    return start[q_lo] + pos - np.searchsorted(keys, q_lo * n_vertices)


_CHUNK = 1 << 16
"""Faces handled at once: keeps temporaries in cache-sized, reused buffers."""


class _Origins:
    """Origin data of the input faces, without materializing the identity history.

    For an original mesh (no history) the parametric corners are the unit square
    and the origin corners are the cells themselves; building those arrays for
    every face would only add memory traffic.
    """

    def __init__(self, p: np.ndarray, t: np.ndarray, history: MeshHistory | None):
        self.p, self.t, self.history = p, t, history

    @property
    def identity(self) -> bool:
        return self.history is None

    def param(self, faces: np.ndarray) -> np.ndarray:
        if self.history is None:
            return np.broadcast_to(_UNIT_CORNERS[:, :, None], (2, 4, len(faces)))
        return self.history.param[:, :, faces]

    def corners(self, faces: np.ndarray) -> np.ndarray:
        if self.history is None:
            return self.p[:, self.t[:, faces]]
        return self.history.origin_corners[:, :, faces]

    def all_corners(self) -> np.ndarray:
        if self.history is None:
            return self.p[:, self.t]
        return self.history.origin_corners

    def origin(self, faces: np.ndarray) -> np.ndarray:
        if self.history is None:
            return faces
        return self.history.origin[faces]


def _check_inputs(mesh, solution, history):
    problem = getattr(solution, "problem", None)
    if not hasattr(solution, "split") or not hasattr(problem, "topology"):
        raise InvalidProblemError(
            f"apply_refinement expects a solution (from solve), got {type(solution).__name__}"
        )
    _require_mesh(mesh, "apply_refinement")
    topo = problem.topology
    p = np.asarray(mesh.p, dtype=np.float64)
    t = np.asarray(mesh.t)
    if p.shape != topo.p.shape or t.shape != topo.t.shape or not np.array_equal(t, topo.t):
        raise InvalidProblemError(
            f"the solution was computed for another mesh: its topology has "
            f"{topo.n_vertices} vertices and {topo.n_faces} cells, the mesh "
            f"{p.shape[1]} vertices and {t.shape[1]} cells (or different cells)"
        )
    moved = np.flatnonzero((p != np.asarray(topo.p)).any(axis=0))
    if moved.size:
        v = int(moved[0])
        raise InvalidProblemError(
            f"the solution was computed for another mesh: vertex {v} is at "
            f"{tuple(p[:, v].tolist())} in the mesh, at {tuple(np.asarray(topo.p)[:, v].tolist())} "
            f"in the solution's topology ({moved.size} such vertices)"
        )
    split = np.asarray(solution.split, dtype=bool)
    if split.shape != (topo.n_edges,):
        raise InvalidProblemError(
            f"solution.split must have shape ({topo.n_edges},), got {split.shape}"
        )
    if history is not None:
        if not isinstance(history, MeshHistory):
            raise InvalidProblemError(
                f"history must be a MeshHistory or None, got {type(history).__name__}"
            )
        if history.n_faces != topo.n_faces:
            raise InvalidProblemError(
                f"history describes {history.n_faces} faces, the mesh has {topo.n_faces}"
            )
    return topo, p, t, split, _Origins(p, t, history)


def _chunks(n: int):
    for lo in range(0, n, _CHUNK):
        yield slice(lo, min(lo + _CHUNK, n))


def apply_refinement(
    mesh: MeshQuad1,
    solution: RefinementSolution,
    *,
    history: MeshHistory | None = None,
    omit: np.ndarray | None = None,
) -> RefinedMesh:
    """Refine a quad mesh with the templates selected by a split mask.

    Parameters
    ----------
    mesh : skfem.MeshQuad1
        The mesh the solution's problem was formulated on (same ``p`` and ``t``).
    solution : RefinementSolution
        Edges to split (``solution.split``) and the scheme (``solution.problem.scheme``).
    history : MeshHistory, optional
        Where the faces of ``mesh`` lie in the original mesh, e.g. the ``history``
        of a previous :class:`RefinedMesh`. None means ``mesh`` is the original
        (equivalent to ``MeshHistory.identity(mesh.p, mesh.t)``).
    omit : (M,) bool array, optional
        Cells to leave out of the output, for a caller that puts other cells in
        their place (the stable refinement's opened y-regions). Their split edges
        still get their points; their own split pattern is not checked. Not with
        named boundaries (their facets could lie on the omitted cells).

    Returns
    -------
    RefinedMesh
        Old vertices keep their indices; then come the edge points (per split
        edge, in edge order, from ``edges[0, e]`` towards ``edges[1, e]``), then the
        interior points face by face. Children of each face are contiguous, in
        face order, and share the parent's orientation. Every new vertex is placed
        by the bilinear map of the ORIGINAL quad containing it.

    Raises
    ------
    InvalidProblemError
        If the solution belongs to another mesh, the history has the wrong size,
        or (scheme ``"simple"``) a face has an odd number of split edges.
    """
    topo, p, t, split, src = _check_inputs(mesh, solution, history)
    scheme = solution.problem.scheme
    tables = _TABLES[scheme]
    n = _PIECES[scheme]
    per_edge = n - 1
    n_vertices, n_faces = p.shape[1], t.shape[1]
    edges = topo.edges
    face_edges = topo.face_edges

    if omit is None:
        omit = np.zeros(n_faces, dtype=bool)
    else:
        omit = np.asarray(omit, dtype=bool)
        if omit.shape != (n_faces,):
            raise InvalidProblemError(f"omit must have shape ({n_faces},), got {omit.shape}")
        if getattr(mesh, "boundaries", None):
            raise InvalidProblemError("omit cannot be combined with named boundaries")
    bits = split[face_edges].astype(np.uint8)
    pattern = (bits[0] | (bits[1] << 1) | (bits[2] << 2) | (bits[3] << 3)).astype(np.intp)
    valid = np.array([tab is not None for tab in tables])
    if not (valid[pattern] | omit).all():
        bad = np.flatnonzero(~(valid[pattern] | omit))
        raise InvalidProblemError(
            f"faces {_preview(bad)} have an odd number of split edges, which scheme "
            f"{scheme!r} cannot refine (face {bad[0]} splits local edges "
            f"{np.flatnonzero(bits[:, bad[0]]).tolist()})"
        )
    n_children_tab = np.array([tab.n_children if tab else 0 for tab in tables], dtype=np.int64)
    n_interior_tab = np.array([tab.n_interior if tab else 0 for tab in tables], dtype=np.int64)
    is_y_tab = np.array([bool(tab) and tab.code in Y_TEMPLATES for tab in tables])

    n_children = np.where(omit, 0, n_children_tab[pattern])
    child_start = _exclusive_cumsum(n_children)
    n_out = int(n_children.sum())
    n_interior = np.where(omit, 0, n_interior_tab[pattern])
    split_ids = np.flatnonzero(split)
    n_split = len(split_ids)
    interior_base = n_vertices + per_edge * n_split
    interior_start = interior_base + _exclusive_cumsum(n_interior)
    n_points = interior_base + int(n_interior.sum())
    index_dtype = np.int32 if n_points < 2**31 else np.int64

    # First new point of each split edge; points of an edge are consecutive.
    edge_base = np.full(topo.n_edges, -1, dtype=np.int64)
    edge_base[split_ids] = n_vertices + per_edge * np.arange(n_split, dtype=np.int64)

    p_out = np.empty((2, n_points))
    p_out[:, :n_vertices] = p
    edge_xy = p_out[:, n_vertices:interior_base].reshape(2, n_split, per_edge)
    s = (np.arange(1, n) / n)[:, None]  # (per_edge, 1)
    for sl in _chunks(n_split):
        e = split_ids[sl]
        if src.identity:
            # The bilinear map of a face restricted to a side is the linear
            # interpolation of its end points.
            xa, xb = p[:, edges[0, e]], p[:, edges[1, e]]
            edge_xy[:, sl] = xa[:, :, None] + (xb - xa)[:, :, None] * s.T
            continue
        # Seen from the first face of each edge: on the sides of its parametric
        # square an origin map is linear, so the neighbour would give the same point.
        f = topo.edge_faces[0, e]
        k = topo.edge_local[0, e]
        k_next = (k + 1) % 4
        forward = t[k, f] == edges[0, e]
        pp = src.param(f)
        cols = np.arange(len(f))
        pa = pp[:, np.where(forward, k, k_next), cols]  # param of edges[0, e]
        pb = pp[:, np.where(forward, k_next, k), cols]
        par = pa[:, None, :] + s * (pb - pa)[:, None, :]  # (2, per_edge, S)
        xy = _bilinear(src.corners(f), par[0], par[1])
        edge_xy[:, sl] = xy.transpose(0, 2, 1)

    t_out = np.empty((4, n_out), dtype=index_dtype)
    param_out = np.empty((2, 4, n_out))
    # Children share their parent's origin quad.
    corners_out = np.repeat(src.all_corners(), n_children, axis=2)
    parent = np.repeat(np.arange(n_faces, dtype=np.int64), n_children)
    # Template and reference corners of every child, gathered from one table of
    # all (pattern, child) pairs rather than written group by group.
    child_ref_all, code_all, child_offset = _CHILD_REF[scheme]
    child_row = child_offset[pattern][parent] + (np.arange(n_out) - child_start[parent])
    template_out = code_all[child_row]
    local_out = child_ref_all[:, :, child_row]
    has_boundaries = bool(getattr(mesh, "boundaries", None))
    inner_lo: list[np.ndarray] = []
    inner_hi: list[np.ndarray] = []

    kept = np.flatnonzero(~omit)
    # Groups of equal pattern, in face order.
    order = kept[np.argsort(pattern[kept], kind="stable")]
    group_end = np.cumsum(np.bincount(pattern[kept], minlength=16))
    for code in range(16):
        group = order[(group_end[code - 1] if code else 0) : group_end[code]]
        if len(group) == 0:
            continue
        tab = tables[code]
        nc, n_in, n_e = tab.n_children, tab.n_interior, len(tab.edge_points)
        # Child corner weights on the parent corners, rows ordered (child, corner).
        weights = tab.child_weights.reshape(nc * 4, 4)
        child_ref = np.einsum("cqj,dj->dqc", tab.child_weights, _UNIT_CORNERS)  # (2, 4, nc)
        for sl in _chunks(len(group)):
            faces = group[sl]
            pos = child_start[faces][:, None] + np.arange(nc)  # (F, nc), increasing
            pp = None if src.identity else src.param(faces)  # (2, 4, F)
            if code == 0:
                # Unsplit faces are copied: skip the index tables and the composition.
                t_out[:, pos[:, 0]] = t[:, faces]
                param_out[:, :, pos[:, 0]] = src.param(faces)
                continue
            local = np.empty((4 + n_e + n_in, len(faces)), dtype=np.int64)
            local[:4] = t[:, faces]
            for i, (kk, j) in enumerate(tab.edge_points):
                e = face_edges[kk, faces]
                fwd = t[kk, faces] == edges[0, e]
                # Edge points are numbered along edges[0, e] -> edges[1, e]; the
                # face may run along the edge the other way.
                local[4 + i] = edge_base[e] + np.where(fwd, j - 1, n - 1 - j)
            if n_in:
                ids = interior_start[faces] + np.arange(n_in)[:, None]  # (ni, F)
                local[4 + n_e :] = ids
                if pp is None:
                    wpar = np.broadcast_to(
                        (tab.interior_weights @ _UNIT_CORNERS.T).T[:, :, None],
                        (2, n_in, len(faces)),
                    )
                else:
                    wpar = np.matmul(tab.interior_weights, pp)  # (2, ni, F)
                p_out[:, ids] = _bilinear(src.corners(faces), wpar[0], wpar[1])
            t_out[:, pos] = local[tab.children.T].transpose(0, 2, 1)
            # Compose: child corner (reference of the parent) -> parametric
            # square of the origin; for an original mesh that is the reference.
            if pp is None:
                param_out[:, :, pos] = child_ref[:, :, None, :]
            else:
                composed = np.matmul(weights, pp).reshape(2, nc, 4, len(faces))
                param_out[:, :, pos] = composed.transpose(0, 2, 3, 1)
            if has_boundaries and len(tab.interior_edges):
                pairs = local[tab.interior_edges.T]  # (2, ne, F)
                inner_lo.append(np.minimum(pairs[0], pairs[1]).ravel())
                inner_hi.append(np.maximum(pairs[0], pairs[1]).ravel())

    is_y = is_y_tab[pattern] & ~omit
    y_of_face = np.where(is_y, np.cumsum(is_y) - 1, -1)
    y_region = np.repeat(y_of_face, n_children)

    boundaries = None
    if getattr(mesh, "boundaries", None) is not None:
        boundaries = _map_boundaries(
            mesh.boundaries, topo, split, edge_base, n, n_points, inner_lo, inner_hi
        )
    subdomains = inherit_subdomains(getattr(mesh, "subdomains", None), parent, n_faces)

    out_history = MeshHistory(
        origin=src.origin(parent), param=param_out, origin_corners=corners_out
    )
    _freeze(out_history.origin, param_out, corners_out, parent, template_out, y_region, local_out)
    out_mesh = MeshQuad1(p_out, t_out, _boundaries=boundaries, _subdomains=subdomains)
    return RefinedMesh(
        mesh=out_mesh,
        parent=parent,
        history=out_history,
        template=template_out,
        y_region=y_region,
        solution=solution,
        local=local_out,
    )


def inherit_subdomains(
    subdomains: dict | None, parent: np.ndarray, n_faces: int
) -> dict[str, np.ndarray] | None:
    """Subdomains of a refined mesh: a child belongs to its parent's subdomains.

    Parameters
    ----------
    subdomains : dict name -> (K,) cell indices of the input, or None
    parent : (M',) int array
        Input cell of each output cell.
    n_faces : int
        Number of input cells.
    """
    if subdomains is None:
        return None
    out = {}
    for name, cells in subdomains.items():
        inside = np.zeros(n_faces, dtype=bool)
        inside[np.asarray(cells, dtype=np.int64)] = True
        out[name] = np.flatnonzero(inside[parent])
    return out


def facet_ids(
    t: np.ndarray, n_vertices: int, boundary_pairs: np.ndarray, pairs: np.ndarray
) -> np.ndarray:
    """Facet ids (scikit-fem's sorted order) of vertex ``pairs`` of the quad mesh ``t``.

    Parameters
    ----------
    t : (4, M) int array
        A conforming, consistently oriented quad mesh.
    n_vertices : int
    boundary_pairs : (B, 2) int array
        The mesh's boundary edges (each once, either order): an interior edge is
        in two cells, a boundary edge in one, which fixes the number of distinct
        edges per lower vertex without sorting all of them.
    pairs : (K, 2) int array
        The edges to look up; each must be an edge of ``t``.

    Returns
    -------
    (K,) int array
        As ``quad_topology(p, t).edge_ids(pairs)``, in time linear in ``M``
        plus a sort of the edges at the queries' lower vertices only.
    """
    a = np.asarray(t, dtype=np.int64)
    b = np.roll(a, -1, axis=0)
    lo_all, hi_all = np.minimum(a, b).ravel(), np.maximum(a, b).ravel()
    boundary_pairs = np.asarray(boundary_pairs, dtype=np.int64).reshape(-1, 2)
    twice = np.bincount(lo_all, minlength=n_vertices) + np.bincount(
        boundary_pairs.min(axis=1), minlength=n_vertices
    )
    if np.any(twice % 2):
        raise AssertionError("boundary_pairs is not the boundary of the mesh")
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return _facet_ranks(
        lo_all,
        hi_all,
        n_vertices,
        pairs.min(axis=1),
        pairs.max(axis=1),
        start=_exclusive_cumsum(twice // 2),
    )


def _map_boundaries(
    named: dict,
    topo,
    split: np.ndarray,
    edge_base: np.ndarray,
    n: int,
    n_points: int,
    inner_lo: list[np.ndarray],
    inner_hi: list[np.ndarray],
) -> dict[str, np.ndarray]:
    """Output facet ids of the sub-edges of each named set of input facets."""
    edges = topo.edges
    n_pieces = np.where(split, n, 1).astype(np.int64)
    sub_start = _exclusive_cumsum(n_pieces)
    n_sub = int(n_pieces.sum())
    # Sub-edge endpoints: the chain edges[0] -> edge points -> edges[1] of every edge.
    sub_a = np.empty(n_sub, dtype=np.int64)
    sub_b = np.empty(n_sub, dtype=np.int64)
    whole = np.flatnonzero(~split)
    sub_a[sub_start[whole]] = edges[0, whole]
    sub_b[sub_start[whole]] = edges[1, whole]
    cut = np.flatnonzero(split)
    chain = [edges[0, cut]] + [edge_base[cut] + j for j in range(n - 1)] + [edges[1, cut]]
    for j in range(n):
        sub_a[sub_start[cut] + j] = chain[j]
        sub_b[sub_start[cut] + j] = chain[j + 1]
    sub_lo = np.minimum(sub_a, sub_b)
    sub_hi = np.maximum(sub_a, sub_b)

    # Sub-edge indices of each name's facets.
    members: dict[str, np.ndarray] = {}
    needed = np.zeros(n_sub, dtype=bool)
    for name, facets in named.items():
        facets = np.asarray(facets, dtype=np.int64).ravel()
        counts = n_pieces[facets]
        offsets = np.repeat(sub_start[facets] - _exclusive_cumsum(counts), counts)
        idx = offsets + np.arange(int(counts.sum()), dtype=np.int64)
        members[name] = idx
        needed[idx] = True
    q = np.flatnonzero(needed)
    rank = np.full(n_sub, -1, dtype=np.int64)
    if len(q):
        # Every output edge exactly once: the sub-edges of the input edges plus
        # the edges each template adds inside its face.
        lo_all = np.concatenate([sub_lo, *inner_lo])
        hi_all = np.concatenate([sub_hi, *inner_hi])
        rank[q] = _facet_ranks(lo_all, hi_all, n_points, sub_lo[q], sub_hi[q])
    return {name: np.sort(rank[idx]) for name, idx in members.items()}
