"""Quad mesh topology: edges, face-edge incidence, opposite faces, strips.

Arrays follow scikit-fem's layout: points ``p`` (2, N), cells ``t`` (4, M).
Local edge ``k`` of face ``f`` joins ``t[k, f]`` and ``t[(k + 1) % 4, f]``, exactly
as scikit-fem numbers the facets of a quadrilateral, and the edge list equals
``MeshQuad1.facets`` (sorted vertex pairs in lexicographic order).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .errors import InvalidMeshError, _preview

__all__ = [
    "QuadTopology",
    "quad_topology",
    "check_quad_mesh",
    "check_resolution",
    "corner_cross_products",
    "share_facets",
]


def _frozen(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


def corner_cross_products(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Cross product of the two edges leaving each corner, shape (4, M).

    For a bilinear quad the Jacobian determinant at corner ``k`` equals this value,
    and since the determinant is affine in each reference coordinate, all four
    positive means the map is orientation preserving on the whole cell.
    """
    _, _, ex, ey = _edge_vectors(p, t)
    return _corner_cross(ex, ey)


def _edge_vectors(p: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Corner coordinates ``x``, ``y`` and edge vectors ``ex``, ``ey`` (edge k from
    corner k to k + 1), each (4, M)."""
    x, y = p[0][t], p[1][t]
    return x, y, x[[1, 2, 3, 0]] - x, y[[1, 2, 3, 0]] - y


def _corner_cross(ex: np.ndarray, ey: np.ndarray) -> np.ndarray:
    """(4, M): at corner k, cross(edge k - 1, edge k)."""
    return ex[[3, 0, 1, 2]] * ey - ex * ey[[3, 0, 1, 2]]


#: Largest coordinate magnitude accepted: its square, times the few factors of
#: area and angle computations, stays far below the float range (1.8e308).
_MAX_COORDINATE = 1e150
#: Smallest extent of a mesh accepted: squared lengths and areas of its cells stay
#: far above the smallest normal float (2.2e-308) after many rounds of splits.
_MIN_EXTENT = 1e-100


def check_quad_mesh(p: np.ndarray, t: np.ndarray, *, allow_unused: bool = False) -> None:
    """Check arrays describe a 2D quad mesh fem-adapt can refine.

    Parameters
    ----------
    p : (2, N) float array
    t : (4, M) int array
    allow_unused : bool
        Accept points that no cell uses.

    Raises
    ------
    InvalidMeshError
        Naming the first offending cells or points: wrong shapes, indices out of
        range, repeated vertices in a cell, unused or duplicate points, cells with
        mixed-sign corner Jacobians (non-convex or self-intersecting), cells
        whose orientation disagrees with the rest of the mesh, coordinates
        beyond 1e150 or a mesh spanning less than 1e-100.
    """
    p = np.asarray(p)
    t = np.asarray(t)
    if p.ndim != 2 or p.shape[0] != 2:
        raise InvalidMeshError(f"points must have shape (2, N), got {p.shape}")
    if t.ndim != 2 or t.shape[0] != 4:
        raise InvalidMeshError(f"cells must have shape (4, M) (quads), got {t.shape}")
    if t.shape[1] == 0:
        raise InvalidMeshError("the mesh has no cells")
    if not np.issubdtype(t.dtype, np.integer):
        raise InvalidMeshError(f"cell indices must be integers, got dtype {t.dtype}")
    if p.dtype.kind not in "biuf":
        raise InvalidMeshError(f"points must be real numbers, got dtype {p.dtype}")
    if not np.all(np.isfinite(p)):
        bad = np.flatnonzero(~np.all(np.isfinite(p), axis=0))
        raise InvalidMeshError(f"points {_preview(bad)} have non-finite coordinates")
    if p.size and float(np.abs(p).max()) > _MAX_COORDINATE:  # float32: no overflow
        # Areas and cross products square the coordinates: beyond 1e150 they overflow,
        # and orientation checks and angles fail far from the cause.
        bad = np.flatnonzero(np.abs(p).max(axis=0) > _MAX_COORDINATE)
        raise InvalidMeshError(
            f"points {_preview(bad)} have coordinates up to {np.abs(p).max():.3g}, expected "
            f"at most {_MAX_COORDINATE:g} in magnitude (products of coordinates would "
            "overflow): rescale the mesh"
        )
    extent = float(np.ptp(p, axis=1).max(initial=0.0)) if p.size else 0.0
    if 0 < extent < _MIN_EXTENT:
        # Squared lengths and corner Jacobians underflow to zero there: every cell
        # would look degenerate, far from the cause.
        raise InvalidMeshError(
            f"the mesh spans only {extent:.3g}, expected at least {_MIN_EXTENT:g} (squared "
            "lengths and areas would underflow): rescale the mesh"
        )
    n = p.shape[1]
    out = (t < 0) | (t >= n)
    if out.any():
        cells = np.flatnonzero(out.any(axis=0))
        raise InvalidMeshError(
            f"cells {_preview(cells)} reference points outside 0..{n - 1} "
            f"(e.g. cell {cells[0]} has {t[:, cells[0]].tolist()})"
        )
    ts = np.sort(t, axis=0)
    repeated = np.any(ts[1:] == ts[:-1], axis=0)
    if repeated.any():
        cells = np.flatnonzero(repeated)
        raise InvalidMeshError(
            f"cells {_preview(cells)} repeat a vertex (cell {cells[0]}: {t[:, cells[0]].tolist()})"
        )
    used = np.zeros(n, dtype=bool)
    used[t.ravel()] = True
    if not allow_unused and not used.all():
        # (A point that only vertex or line elements of a file hold is no part of it.)
        raise InvalidMeshError(f"points {_preview(np.flatnonzero(~used))} are used by no quad")
    # Duplicate points: two distinct indices with identical coordinates.
    order = np.lexsort((p[1], p[0]))
    same = np.all(p[:, order[1:]] == p[:, order[:-1]], axis=0)
    if same.any():
        i = np.flatnonzero(same)[0]
        a, b = sorted((int(order[i]), int(order[i + 1])))
        raise InvalidMeshError(
            f"points {a} and {b} are duplicates at ({p[0, a]:.6g}, {p[1, a]:.6g})"
            f" ({int(same.sum())} duplicate pairs in all)"
        )
    cross = corner_cross_products(p, t)
    positive = cross > 0
    negative = cross < 0
    mixed = ~(positive.all(axis=0) | negative.all(axis=0))
    if mixed.any():
        cells = np.flatnonzero(mixed)
        raise InvalidMeshError(
            f"cells {_preview(cells)} are inverted, non-convex or degenerate: corner Jacobians "
            f"of cell {cells[0]} are {np.round(cross[:, cells[0]], 12).tolist()}, expected "
            "four of one sign"
        )
    ccw = positive[0]
    if ccw.any() and not ccw.all():
        minority = ccw if ccw.sum() < (~ccw).sum() else ~ccw
        cells = np.flatnonzero(minority)
        raise InvalidMeshError(
            f"cells {_preview(cells)} are inverted: their orientation is "
            f"{'counter-clockwise' if ccw[cells[0]] else 'clockwise'}, "
            "opposite to the rest of the mesh"
        )


#: Thinnest cell a refinement accepts, relative to the magnitude of its
#: coordinates: 2^-44 (5.7e-14), where a split point's rounding (eps |x|) is 0.4%
#: of the cell's thickness, and 1.2% for its children of a third (which the next
#: round checks again). Cells of 1e-16 to 3e-16 of their coordinates came out of
#: the templates inverted or with duplicate points.
_MIN_RELATIVE_THICKNESS = 2.0**-44


def check_resolution(topo: QuadTopology) -> None:
    """Check that every cell is thick enough, relative to its coordinates, for the
    points that split it to be represented in double precision.

    Else the templates' output fails its checks far from the cause (inverted
    children, duplicate points). For a refinement's input only: its output's
    cells are thinner by design. Near the origin the coordinates are small too,
    so only :func:`check_quad_mesh`'s bounds on the coordinates apply.

    Parameters
    ----------
    topo : QuadTopology

    Raises
    ------
    InvalidMeshError
        Naming the cells thinner than ``2^-44`` times the magnitude of their
        coordinates, and the thinnest one's thickness.
    """
    x, y, ex, ey = _edge_vectors(topo.p, topo.t)
    longest = np.sqrt((ex * ex + ey * ey).max(axis=0))
    # The smallest corner cross product over the longest edge: a lower bound of the
    # cell's height (its corner triangles' heights).
    cross = np.abs(_corner_cross(ex, ey)).min(axis=0)
    thickness = cross / longest
    magnitude = np.maximum(np.abs(x).max(axis=0), np.abs(y).max(axis=0))
    thin = thickness < _MIN_RELATIVE_THICKNESS * magnitude
    if thin.any():
        cells = np.flatnonzero(thin)
        c = cells[np.argmin(thickness[cells] / magnitude[cells])]
        raise InvalidMeshError(
            f"cells {_preview(cells)} are too thin for their coordinates: cell {c} is "
            f"{thickness[c]:.3g} thick at coordinates of {magnitude[c]:.3g}, expected at least "
            f"{_MIN_RELATIVE_THICKNESS:.3g} times the coordinates (its split points would "
            "not be representable in double precision): move the mesh towards the origin "
            "or coarsen it there"
        )


@dataclass(frozen=True, eq=False)
class QuadTopology:
    """Edges, incidences and strips of a quad mesh.

    Attributes
    ----------
    p : (2, N) float array
        Vertex coordinates.
    t : (4, M) int array
        Cells; either orientation, the same for all cells.
    edges : (2, E) int array
        Edge vertex pairs, sorted; equal to ``MeshQuad1.facets``.
    face_edges : (4, M) int array
        ``face_edges[k, f]`` is the edge joining ``t[k, f]`` and ``t[k+1, f]``.
    edge_faces : (2, E) int array
        The faces on either side of each edge; ``-1`` in row 1 for boundary edges.
    edge_local : (2, E) int array
        The local index of the edge in each of ``edge_faces``; ``-1`` where none.
    boundary : (E,) bool array
        Boundary edges.
    orientation : int
        +1 when cells are counter-clockwise, -1 when clockwise.
    strips : (E,) int array
        Strip (chord) id of each edge: edges joined through opposite sides of
        faces. Computed on first use (only the naive baseline and tests read
        it; it was 0.2 to 0.3 s of a 1.3e6-quad topology's build).
    n_strips : int
    """

    p: np.ndarray
    t: np.ndarray
    edges: np.ndarray
    face_edges: np.ndarray
    edge_faces: np.ndarray
    edge_local: np.ndarray
    boundary: np.ndarray
    orientation: int

    @cached_property
    def strips(self) -> np.ndarray:
        _, strips = _strips(self.face_edges, self.n_edges)
        _frozen(strips)
        return strips

    @cached_property
    def n_strips(self) -> int:
        # connected_components numbers the strips 0 .. n - 1, each holding an edge.
        return int(self.strips.max(initial=-1)) + 1

    @property
    def n_faces(self) -> int:
        """M, the number of cells."""
        return self.t.shape[1]

    @property
    def n_edges(self) -> int:
        """E, the number of edges."""
        return self.edges.shape[1]

    @property
    def n_vertices(self) -> int:
        """N, the number of vertices."""
        return self.p.shape[1]

    def neighbour(self, local: int | np.ndarray | None = None) -> np.ndarray:
        """Face across each local edge, shape (4, M) (or (M,) for one ``local``); -1 on boundary."""
        f = np.arange(self.n_faces)
        e = self.face_edges
        other = np.where(self.edge_faces[0, e] == f, self.edge_faces[1, e], self.edge_faces[0, e])
        return other if local is None else other[local]

    def find_edges(self, pairs: np.ndarray) -> np.ndarray:
        """Edge index of each vertex pair, -1 where the pair is not an edge, shape (K,).

        Parameters
        ----------
        pairs : (K, 2) int array of vertex indices, in either order; a pair with an
            index outside 0..N-1 (a vertex another mesh added) is no edge.
        """
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        n = self.n_vertices
        # Out of range, a key min * n + max could equal a real edge's: (c, n + j) is
        # the key of (c + 1, j).
        inside = ((pairs >= 0) & (pairs < n)).all(axis=1)
        keys = np.minimum(pairs[:, 0], pairs[:, 1]) * n + np.maximum(pairs[:, 0], pairs[:, 1])
        all_keys = self.edges[0].astype(np.int64) * n + self.edges[1]  # sorted
        idx = np.minimum(np.searchsorted(all_keys, keys), len(all_keys) - 1)
        return np.where(inside & (all_keys[idx] == keys), idx, -1)

    def edge_ids(self, pairs: np.ndarray) -> np.ndarray:
        """Edge index of each vertex pair, shape (K,).

        Parameters
        ----------
        pairs : (K, 2) int array of vertex indices, in either order.

        Raises
        ------
        InvalidMeshError
            Naming the pairs that are not edges of the mesh.
        """
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        n = self.n_vertices
        bad = (pairs < 0) | (pairs >= n)
        if bad.any():
            rows = np.flatnonzero(bad.any(axis=1))
            raise InvalidMeshError(
                f"edge lines {_preview(rows + 1)} name vertices outside 0..{n - 1} "
                f"(line {rows[0] + 1}: {pairs[rows[0]].tolist()})"
            )
        idx = self.find_edges(pairs)
        missing = idx < 0
        if missing.any():
            rows = np.flatnonzero(missing)
            raise InvalidMeshError(
                f"edge lines {_preview(rows + 1)} are not edges of the mesh "
                f"(line {rows[0] + 1}: vertices {pairs[rows[0]].tolist()})"
            )
        return idx


def _strips(face_edges: np.ndarray, n_edges: int) -> tuple[int, np.ndarray]:
    """Strip (chord) id of every edge: edges joined through opposite sides of faces."""
    links = np.concatenate([face_edges[[0, 2]], face_edges[[1, 3]]], axis=1)
    graph = coo_matrix(
        (np.ones(links.shape[1], dtype=np.int8), (links[0], links[1])), shape=(n_edges, n_edges)
    )
    n_strips, strips = connected_components(graph, directed=False)
    return int(n_strips), strips


#: The topologies of the last few meshes built, newest last: (p, t) as weak
#: references, whether the mesh was checked, the topology. The adaptive loop
#: builds each mesh's topology three times otherwise (validation of the round
#: that made it, as output; the next round's refinement; its validation, as input).
_RECENT: list[tuple[weakref.ref, weakref.ref, list, QuadTopology]] = []
_RECENT_SIZE = 2


def _recent(p, t) -> tuple[list, QuadTopology] | None:
    """The kept topology of exactly these arrays, if they cannot have changed since:
    the same objects, still read-only (the build freezes them)."""
    if not (isinstance(p, np.ndarray) and isinstance(t, np.ndarray)):
        return None
    if p.flags.writeable or t.flags.writeable:
        return None
    for i, (p_ref, t_ref, checked, topo) in enumerate(_RECENT):
        if p_ref() is p and t_ref() is t:
            _RECENT.append(_RECENT.pop(i))  # the most recently used is kept longest
            return checked, topo
    return None


def _remember(p, t, topo: QuadTopology, checked: bool) -> None:
    """Keep ``topo`` for the arrays as given (frozen here, as the topology's own are)."""
    if not (isinstance(p, np.ndarray) and isinstance(t, np.ndarray)):
        return
    _frozen(p, t)
    _RECENT[:] = [entry for entry in _RECENT if entry[0]() is not None and entry[1]() is not None]
    _RECENT.append((weakref.ref(p), weakref.ref(t), [checked], topo))
    del _RECENT[:-_RECENT_SIZE]


def quad_topology(
    p: np.ndarray, t: np.ndarray, *, check: bool = True, keep: bool = True
) -> QuadTopology:
    """Build the topology of a quad mesh.

    Parameters
    ----------
    p : (2, N) float array
    t : (4, M) int array
    check : bool
        Run :func:`check_quad_mesh` first (shapes, ranges, orientation).
    keep : bool
        Keep the topology for these arrays (below); False for a mesh that is
        not used again (a template's scratch mesh), so that it does not push
        another one out.

    Raises
    ------
    InvalidMeshError
        For invalid arrays, or an edge shared by more than two cells.

    Notes
    -----
    ``p`` and ``t`` are made read-only (as given, and as converted). The
    topologies of the last two meshes are kept, keyed by these array objects,
    and returned again for the same, still read-only, ones.
    """
    given = (p, t)
    kept = _recent(p, t)
    if kept is not None:
        checked, topo = kept
        if check and not checked[0]:
            check_quad_mesh(p, t)
            checked[0] = True
        return topo
    if check:  # on the arrays as given: a cast first would truncate float cell indices
        check_quad_mesh(p, t)
    p = np.ascontiguousarray(p, dtype=np.float64)
    t = np.ascontiguousarray(t, dtype=np.int64)
    n, m = p.shape[1], t.shape[1]
    a = t
    b = np.roll(t, -1, axis=0)
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    keys = (lo * n + hi).ravel()  # halfedge (k, f) at k * m + f
    # One sort of the halfedge keys gives the edges (sorted, as scikit-fem's facets)
    # and each edge's halfedges; np.unique plus a second argsort did it in two.
    order = np.argsort(keys)
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.concatenate([[True], sorted_keys[1:] != sorted_keys[:-1]]))
    counts = np.diff(np.append(starts, keys.size))
    if counts.max(initial=0) > 2:
        bad = np.flatnonzero(counts > 2)
        k0 = int(sorted_keys[starts[bad[0]]])
        faces = np.flatnonzero((keys == k0).reshape(4, m).any(axis=0))
        raise InvalidMeshError(
            f"edges are non-manifold: edge ({k0 // n}, {k0 % n}) is shared by "
            f"{counts[bad[0]]} cells {faces.tolist()}, expected at most 2 "
            f"({len(bad)} such edges in all)"
        )
    uniq = sorted_keys[starts]
    edges = np.vstack([uniq // n, uniq % n])
    edge_of_sorted = np.cumsum(np.concatenate([[False], sorted_keys[1:] != sorted_keys[:-1]]))
    inverse = np.empty(keys.size, dtype=np.int64)
    inverse[order] = edge_of_sorted
    face_edges = inverse.reshape(4, m)
    # The two halfedges of an edge, the smaller index first (the order a stable sort gives).
    paired = counts == 2
    h_a = order[starts]
    h_b = order[np.minimum(starts + 1, keys.size - 1)]
    h_first = np.where(paired, np.minimum(h_a, h_b), h_a)
    h_second = np.where(paired, np.maximum(h_a, h_b), -1)
    edge_faces = np.vstack([h_first % m, np.where(h_second >= 0, h_second % m, -1)])
    edge_local = np.vstack([h_first // m, np.where(h_second >= 0, h_second // m, -1)])
    boundary = counts == 1
    # Two cells sharing an edge must traverse it in opposite directions.
    interior = np.flatnonzero(~boundary)
    f0, f1 = edge_faces[:, interior]
    k0, k1 = edge_local[:, interior]
    same_dir = t[k0, f0] == t[k1, f1]
    if same_dir.any():
        e = interior[np.flatnonzero(same_dir)[0]]
        raise InvalidMeshError(
            f"cells {edge_faces[0, e]} and {edge_faces[1, e]} traverse their shared edge "
            f"({edges[0, e]}, {edges[1, e]}) in the same direction: orientation is not "
            "consistent (one of them is inverted)"
        )
    cross = corner_cross_products(p, t[:, :1])
    orientation = 1 if cross[0, 0] > 0 else -1
    arrays = (p, t, edges, face_edges, edge_faces, edge_local, boundary)
    _frozen(*arrays)
    topo = QuadTopology(
        p=p,
        t=t,
        edges=edges,
        face_edges=face_edges,
        edge_faces=edge_faces,
        edge_local=edge_local,
        boundary=boundary,
        orientation=orientation,
    )
    if keep:
        _remember(*given, topo, check)
    return topo


#: scikit-fem's local facets of a quadrilateral (``RefQuad.facets``), which the
#: topology's local edges match: edge k joins corners k and k + 1.
_SKFEM_QUAD_FACETS = [[0, 1], [1, 2], [2, 3], [0, 3]]


def share_facets(mesh, topo: QuadTopology | None = None) -> bool:
    """Give a scikit-fem quad mesh its topology's edges as its facets.

    scikit-fem builds ``mesh.facets``, ``mesh.t2f`` and ``mesh.f2t`` on their
    first use (a solve's boundary DOFs, a Q2 basis, an estimator's facet
    jumps) with ``np.unique`` over columns: 0.7 s for 1.8e5 quads. The
    topology holds the same arrays (sorted vertex pairs in lexicographic
    order, local edge ``k`` between corners ``k`` and ``k + 1``, the first
    cell of an edge its lowest local-major index) and builds them in 0.13 s,
    or not at all when the mesh's topology is kept already (an adaptive
    round's validation builds it).

    Parameters
    ----------
    mesh : skfem.MeshQuad1
        Changed in place: only scikit-fem's lazily built facet arrays, with the
        values it would compute itself.
    topo : QuadTopology, optional
        Of ``mesh``; by default :func:`quad_topology` of its arrays (unchecked).

    Returns
    -------
    bool
        Whether the facets were set: not when ``mesh`` has them already, is not
        a ``MeshQuad1``, or scikit-fem numbers its quad facets otherwise.

    Raises
    ------
    InvalidMeshError
        When ``topo`` is not the topology of ``mesh``.
    """
    from skfem import MeshQuad1

    if type(mesh) is not MeshQuad1 or hasattr(mesh, "_facets"):
        return False
    refdom = getattr(getattr(mesh, "elem", None), "refdom", None)
    if np.asarray(getattr(refdom, "facets", [])).tolist() != _SKFEM_QUAD_FACETS:
        return False  # a scikit-fem that numbers them otherwise builds its own
    if topo is None:
        topo = quad_topology(mesh.p, mesh.t, check=False)
    elif not np.array_equal(topo.t, mesh.t):
        raise InvalidMeshError(
            f"the topology is not of this mesh: its cells {topo.t.shape} differ from the "
            f"mesh's {mesh.t.shape}"
        )
    # scikit-fem's own dtypes: facets as t, t2f as np.unique's inverse, f2t int32.
    mesh._facets = topo.edges.astype(mesh.t.dtype)
    mesh._t2f = topo.face_edges.astype(np.intp)
    mesh._f2t = topo.edge_faces.astype(np.int32)
    return True
