"""Check that a refined quad mesh is a valid, conforming refinement of its input.

:func:`validate_refinement` is the last line of defence between a refinement and
a user's solver: it re-derives everything from the output arrays instead of
trusting the templates, so that a bug anywhere upstream surfaces as one
:class:`~fem_adapt.errors.InvalidMeshError` naming the culprit rather than as a
singular stiffness matrix later. :func:`mesh_report` computes the statistics
shown by the command line tool.

All checks are vectorised over cells, edges and boundary vertices.
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .errors import InvalidMeshError, _preview
from .topology import QuadTopology, _edge_vectors, corner_cross_products, quad_topology

__all__ = ["MeshReport", "aspect_ratios", "mesh_report", "validate_refinement"]

logger = logging.getLogger(__name__)

# Two boundary edges leaving a vertex closer than this angle (radians) overlap.
# Round-off on directions is ~1e-16; genuine meshes never come near 1e-9 rad.
_FOLD_ANGLE = 1e-9
# Relative (to the bounding-box diagonal) tolerance for locating split points.
_POINT_RTOL = 1e-9


@dataclass(frozen=True)
class MeshReport:
    """Statistics of a quad mesh.

    Attributes
    ----------
    faces : int
        Number of cells.
    vertices : int
        Number of vertices.
    edges : int
        Number of edges.
    valence_histogram : dict of int to int
        Valence (number of incident edges) -> number of *interior* vertices.
    boundary_valence_histogram : dict of int to int
        The same for boundary vertices.
    y : int
        Number of y-configurations inserted by the refinement (given by the caller,
        it cannot be recovered from the output mesh alone).
    min_angle_deg, max_angle_deg : float
        Extreme corner angles over all cells, in degrees.
    area : float
        Total area (positive whatever the orientation).
    boundary_length : float
        Total length of the boundary edges.
    orientation : int
        +1 for counter-clockwise cells, -1 for clockwise.
    """

    faces: int
    vertices: int
    edges: int
    valence_histogram: dict[int, int] = field(default_factory=dict)
    boundary_valence_histogram: dict[int, int] = field(default_factory=dict)
    y: int = 0
    min_angle_deg: float = float("nan")
    max_angle_deg: float = float("nan")
    area: float = 0.0
    boundary_length: float = 0.0
    orientation: int = 1

    def as_dict(self) -> dict:
        """Plain Python numbers, ready for :func:`json.dumps`.

        Histogram keys are kept as ints; :mod:`json` writes them as strings.
        """
        d = asdict(self)
        d["valence_histogram"] = {int(k): int(v) for k, v in self.valence_histogram.items()}
        d["boundary_valence_histogram"] = {
            int(k): int(v) for k, v in self.boundary_valence_histogram.items()
        }
        return d


def _arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """``(p, t)`` of a RefinedMesh, MeshQuad1, QuadTopology or ``(p, t)`` pair."""
    if isinstance(mesh, tuple) and len(mesh) == 2:
        p, t = mesh
    else:
        # A RefinedMesh wraps the MeshQuad1 in ``.mesh``; unwrap it first.
        inner = getattr(mesh, "mesh", None)
        if inner is not None and hasattr(inner, "t"):
            mesh = inner
        p = getattr(mesh, "p", None)
        t = getattr(mesh, "t", None)
        if p is None or t is None:
            raise InvalidMeshError(
                f"expected a RefinedMesh, a MeshQuad1 or a (p, t) pair, got {type(mesh).__name__}"
            )
    p = np.asarray(p, dtype=np.float64)
    t = np.asarray(t)
    if t.ndim != 2 or t.shape[0] != 4:
        rows = t.shape[0] if t.ndim == 2 else t.ndim
        raise InvalidMeshError(
            f"cells must be quads (an array of shape (4, M)), got shape {t.shape}"
            + (f": {rows}-vertex cells" if t.ndim == 2 else "")
        )
    return p, t


def _corner_angles(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Interior angle at each corner in radians, shape (4, M)."""
    x = p[:, t]
    nxt = np.roll(x, -1, axis=1) - x
    prv = np.roll(x, 1, axis=1) - x
    cross = nxt[0] * prv[1] - nxt[1] * prv[0]
    dot = np.einsum("ikm,ikm->km", nxt, prv)
    return np.arctan2(np.abs(cross), dot)


def aspect_ratios(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Aspect ratio of each quad, shape (M,): the longer over the shorter of the
    mean lengths of its two pairs of opposite sides (1 for a square).

    A y-configuration in a quad of large aspect ratio leaves very sharp corners
    (0.006 degrees in the boundary layer of the bundled airfoil C-grid), so
    ``no_y=aspect_ratios(p, t) > A`` keeps them out of thin quads.
    """
    p = np.asarray(p)
    t = np.asarray(t)
    if p.ndim != 2 or p.shape[0] != 2 or t.ndim != 2 or t.shape[0] != 4:
        raise InvalidMeshError(f"expected p (2, N) and t (4, M), got {p.shape} and {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise InvalidMeshError(f"cell indices must be integers, got dtype {t.dtype}")
    if t.size and (t.min() < 0 or t.max() >= p.shape[1]):
        raise InvalidMeshError(f"cells reference points outside 0..{p.shape[1] - 1}")
    _, _, ex, ey = _edge_vectors(p.astype(np.float64), t)
    side = np.sqrt(ex * ex + ey * ey)  # side k from corner k
    a = side[0] + side[2]
    b = side[1] + side[3]
    return np.maximum(a, b) / np.minimum(a, b)


def _cell_areas(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Signed area of each cell, (M,); positive for counter-clockwise cells.

    Half the cross product of the diagonals: exact for any quad and, being built
    from coordinate differences, free of the cancellation the shoelace formula
    suffers far from the origin.
    """
    d1 = p[:, t[2]] - p[:, t[0]]
    d2 = p[:, t[3]] - p[:, t[1]]
    return 0.5 * (d1[0] * d2[1] - d1[1] * d2[0])


def _boundary_halfedges(topo: QuadTopology) -> tuple[np.ndarray, np.ndarray]:
    """Start and end vertices of boundary edges, traversed as their cell does."""
    b = np.flatnonzero(topo.boundary)
    f = topo.edge_faces[0, b]
    k = topo.edge_local[0, b]
    return topo.t[k, f], topo.t[(k + 1) % 4, f]


def _histogram(values: np.ndarray) -> dict[int, int]:
    keys, counts = np.unique(values, return_counts=True)
    return {int(k): int(c) for k, c in zip(keys, counts, strict=True)}


#: Area and boundary length per topology, kept while it lives: a refined mesh's
#: are computed by its validation, and the next round's validation compares
#: its own output with them (it had computed the reference's whole report).
_MEASURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _area_and_boundary(topo: QuadTopology) -> tuple[float, float]:
    kept = _MEASURES.get(topo)
    if kept is None:
        p = topo.p
        e = topo.edges[:, topo.boundary]
        length = float(np.linalg.norm(p[:, e[1]] - p[:, e[0]], axis=0).sum())
        kept = _MEASURES[topo] = (float(abs(_cell_areas(p, topo.t).sum())), length)
    return kept


def _report(topo: QuadTopology, y: int) -> MeshReport:
    p, t = topo.p, topo.t
    valence = np.bincount(topo.edges.ravel(), minlength=topo.n_vertices)
    on_boundary = np.zeros(topo.n_vertices, dtype=bool)
    on_boundary[topo.edges[:, topo.boundary].ravel()] = True
    angles = np.degrees(_corner_angles(p, t))
    area, length = _area_and_boundary(topo)
    return MeshReport(
        faces=topo.n_faces,
        vertices=topo.n_vertices,
        edges=topo.n_edges,
        valence_histogram=_histogram(valence[~on_boundary]),
        boundary_valence_histogram=_histogram(valence[on_boundary]),
        y=int(y),
        min_angle_deg=float(angles.min()),
        max_angle_deg=float(angles.max()),
        area=area,
        boundary_length=length,
        orientation=topo.orientation,
    )


def mesh_report(mesh, *, y: int = 0) -> MeshReport:
    """Statistics of a quad mesh.

    Parameters
    ----------
    mesh : RefinedMesh, skfem.MeshQuad1 or (p, t) pair
    y : int
        Number of y-configurations to record in the report.

    Returns
    -------
    MeshReport

    Raises
    ------
    InvalidMeshError
        When the mesh is not a valid quad mesh (see :func:`~fem_adapt.topology.quad_topology`).
    """
    p, t = _arrays(mesh)
    return _report(quad_topology(p, t), y)


def _check_folds(topo: QuadTopology) -> None:
    """Raise if two boundary edges leave one vertex in the same direction.

    A hanging vertex ``m`` on the edge ``(a, b)`` of a coarse cell makes the
    three edges ``(a, b)``, ``(a, m)`` and ``(m, b)`` boundary edges of the
    topology. At ``a`` the boundary then arrives along ``b -> a`` and leaves along
    ``a -> m``: the boundary folds back onto itself, a zero angle no genuine
    boundary has. Every (incoming, outgoing) pair at a vertex is tested, so
    vertices where the boundary touches itself are covered too.
    """
    p = topo.p
    start, end = _boundary_halfedges(topo)
    nb = start.size
    if nb == 0:
        return
    n = topo.n_vertices
    out_order = np.argsort(start, kind="stable")
    count_out = np.bincount(start, minlength=n)
    first_out = np.cumsum(count_out) - count_out
    # Pair each incoming halfedge j (ending at v) with every outgoing one at v.
    rep = count_out[end]
    j = np.repeat(np.arange(nb), rep)
    offset = np.arange(rep.sum()) - np.repeat(np.cumsum(rep) - rep, rep)
    o = out_order[first_out[end[j]] + offset]
    u = p[:, end[o]] - p[:, start[o]]  # leaving v
    w = p[:, start[j]] - p[:, end[j]]  # incoming edge reversed: also leaving v
    cross = u[0] * w[1] - u[1] * w[0]
    dot = np.einsum("ij,ij->j", u, w)
    folded = np.arctan2(np.abs(cross), dot) <= _FOLD_ANGLE
    if not folded.any():
        return
    bad = np.flatnonzero(folded)
    i = bad[0]
    v = int(end[j[i]])
    lu, lw = np.linalg.norm(u[:, i]), np.linalg.norm(w[:, i])
    short, long_ = ((start[o[i]], end[o[i]]), (start[j[i]], end[j[i]]))
    if lu > lw:
        short, long_ = long_, short
    hanging = int(short[1] if short[0] == v else short[0])
    far = int(long_[1] if long_[0] == v else long_[0])
    raise InvalidMeshError(
        f"the mesh is not conforming: vertex {hanging} at ({p[0, hanging]:.6g}, "
        f"{p[1, hanging]:.6g}) hangs on edge ({min(v, far)}, {max(v, far)}) (boundary edges "
        f"({int(short[0])}, {int(short[1])}) and ({int(long_[0])}, {int(long_[1])}) overlap "
        f"at vertex {v}; {bad.size} such vertices in all)"
    )


def _check_close(
    name: str, got: float, expected: float, rtol: float, hint: str, atol: float = 0.0
) -> None:
    allowed = max(rtol * abs(expected), atol, np.finfo(float).tiny)
    if abs(got - expected) > allowed:
        raise InvalidMeshError(
            f"total {name} {got:.17g} differs from the input's {expected:.17g} by "
            f"{abs(got - expected):.3g} (relative "
            f"{abs(got - expected) / max(abs(expected), 1e-300):.3g}; "
            f"allowed {allowed:.3g}: rtol {rtol:g}"
            + (
                f", or the rounding of coordinates this far from the origin, {atol:.3g}"
                if atol
                else ""
            )
            + f"): {hint}"
        )


def _check_mandatory(
    topo: QuadTopology,
    pairs: np.ndarray,
    reference_p: np.ndarray | None,
    subdivision: int | None,
    reference_topo: QuadTopology | None = None,
    history=None,
) -> None:
    p = topo.p
    n = topo.n_vertices
    pairs = np.asarray(pairs)
    if pairs.size == 0:
        return
    if not np.issubdtype(pairs.dtype, np.integer):
        raise InvalidMeshError(f"mandatory_pairs must be integer vertex indices, got {pairs.dtype}")
    if pairs.shape == (2,):
        pairs = pairs[None, :]
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        hint = " (vertex pairs as columns? pass mesh.facets[:, S].T)" if pairs.shape[0] == 2 else ""
        raise InvalidMeshError(f"mandatory_pairs must have shape (K, 2), got {pairs.shape}{hint}")
    pairs = pairs.astype(np.int64)
    if reference_p is not None:
        n_ref = reference_p.shape[1]
        limit = n_ref
        # The pairs name input vertices; that only means something in the output
        # if the refinement kept the input vertices first and in place.
        scale = max(float(np.ptp(reference_p, axis=1).max(initial=0.0)), 1.0)
        if n < n_ref or not np.allclose(p[:, :n_ref], reference_p, rtol=0, atol=1e-12 * scale):
            moved = (
                np.arange(n_ref)
                if n < n_ref
                else np.flatnonzero(
                    np.any(np.abs(p[:, :n_ref] - reference_p) > 1e-12 * scale, axis=0)
                )
            )
            raise InvalidMeshError(
                f"the refinement does not keep the input vertices: input vertices "
                f"{_preview(moved)} are missing or moved in the output"
            )
    else:
        limit = n
    out = (pairs < 0) | (pairs >= limit)
    if out.any():
        rows = np.flatnonzero(out.any(axis=1))
        raise InvalidMeshError(
            f"mandatory pairs {_preview(rows)} name vertices outside 0..{limit - 1} "
            f"(pair {rows[0]}: {pairs[rows[0]].tolist()})"
        )
    if reference_topo is not None:
        foreign = reference_topo.find_edges(pairs) < 0
        if foreign.any():
            rows = np.flatnonzero(foreign)
            raise InvalidMeshError(
                f"mandatory pairs {_preview(rows)} are not edges of the reference mesh "
                f"(pair {rows[0]}: {pairs[rows[0]].tolist()})"
            )
    unsplit = topo.find_edges(pairs) >= 0
    if unsplit.any():
        rows = np.flatnonzero(unsplit)
        a, b = pairs[rows[0]]
        raise InvalidMeshError(
            f"mandatory edge ({a}, {b}) was not split: it is still an edge of the refined "
            f"mesh ({rows.size} unsplit mandatory edges in all, pairs {_preview(rows)})"
        )
    if subdivision is None:
        return
    if isinstance(subdivision, bool) or not isinstance(subdivision, (int, np.integer)):
        raise InvalidMeshError(f"subdivision must be an integer >= 2, got {subdivision!r}")
    if subdivision < 2:
        raise InvalidMeshError(f"subdivision must be >= 2, got {subdivision}")
    frac = np.arange(1, subdivision) / subdivision  # (s-1,)
    if history is None:  # (with one, _check_history required the reference)
        a, b = p[:, pairs[:, 0]], p[:, pairs[:, 1]]
        expected = a[:, :, None] + (b - a)[:, :, None] * frac  # (2, K, s-1)
    else:
        expected = _division_points(reference_topo, history, pairs, frac)
    flat = expected.reshape(2, -1)
    diag = float(np.linalg.norm(np.ptp(p, axis=1)))
    dist, _ = cKDTree(p.T).query(flat.T, distance_upper_bound=_POINT_RTOL * max(diag, 1e-300))
    missing = ~np.isfinite(dist).reshape(pairs.shape[0], subdivision - 1).all(axis=1)
    if missing.any():
        rows = np.flatnonzero(missing)
        a0, b0 = pairs[rows[0]]
        where = ", ".join(f"({x:.6g}, {y:.6g})" for x, y in expected[:, rows[0]].T)
        raise InvalidMeshError(
            f"mandatory edge ({a0}, {b0}) is not split into {subdivision} equal parts: no "
            f"output vertex at {where} ({rows.size} such edges in all, pairs {_preview(rows)})"
        )


def _check_history(history, ref_topo: QuadTopology | None) -> None:
    """``history`` must be the reference mesh's: one entry per cell, mapping onto
    its corners (else a division check would blame the refinement)."""
    from .stable.formulation import HISTORY_RTOL, _history_mismatch

    if ref_topo is None:
        raise InvalidMeshError("history describes the reference mesh: pass reference= with it")
    n = getattr(history, "n_faces", None)
    if n != ref_topo.n_faces:
        raise InvalidMeshError(
            f"history describes {n} cells, the reference mesh has {ref_topo.n_faces}: pass "
            "the history the reference mesh was refined with (not the output's)"
        )
    far, worst = _history_mismatch(ref_topo.p, ref_topo.t, history, rtol=HISTORY_RTOL)
    if far.size:
        raise InvalidMeshError(
            f"history does not describe the reference mesh: cells {_preview(far)} map to "
            f"points up to {worst:.3g} away from their corners"
        )


def _division_points(topo: QuadTopology, history, pairs: np.ndarray, frac: np.ndarray):
    """Where the templates put the points dividing input edges ``pairs`` at ``frac``:
    through the bilinear map of the ORIGINAL quad of a face holding the edge, at
    the division of the edge's parametric segment. Off the straight edge where
    that map is not affine along it (a later round's split of a y-child's edge).
    Returns (2, K, len(frac))."""
    from .templates import _bilinear

    e = topo.find_edges(pairs)
    f = topo.edge_faces[0, e]
    corner = topo.t[:, f]  # (4, K)
    param = history.param[:, :, f]  # (2, 4, K)
    cols = np.arange(f.size)
    pa = param[:, np.argmax(corner == pairs[:, 0], axis=0), cols]  # (2, K)
    pb = param[:, np.argmax(corner == pairs[:, 1], axis=0), cols]
    at = pa[:, None, :] + frac[:, None] * (pb - pa)[:, None, :]  # (2, s-1, K)
    return _bilinear(history.origin_corners[:, :, f], at[0], at[1]).transpose(0, 2, 1)


def validate_refinement(
    refined,
    *,
    reference=None,
    mandatory_pairs: np.ndarray | None = None,
    y: int | None = None,
    rtol: float = 1e-12,
    subdivision: int | None = None,
    history=None,
) -> MeshReport:
    """Check a refined mesh and return its statistics.

    Checks, in this order: every cell is a quad; indices in range, no repeated,
    unused or duplicate vertices (:func:`~fem_adapt.topology.check_quad_mesh`);
    every corner Jacobian has the sign of the mesh orientation (which also rules
    out mixed orientation); every edge lies in at most two cells, traversed in
    opposite directions (:func:`~fem_adapt.topology.quad_topology`); no hanging
    vertex (no two boundary edges overlap); with ``reference``, total area and
    boundary length equal the input's; with ``mandatory_pairs``, no mandatory
    edge survives as an edge of the output.

    Parameters
    ----------
    refined : RefinedMesh, skfem.MeshQuad1 or (p, t) pair
        The mesh to check.
    reference : skfem.MeshQuad1 or (p, t) pair, optional
        The input mesh. Its sides must be straight, so that refinement keeps the
        area; a hanging vertex adds the length of the edge it hangs on, twice,
        to the boundary length, so this comparison catches non-conformity the
        geometric test might miss.
    mandatory_pairs : (K, 2) int array, optional
        Vertex pairs of input edges that had to be split. The refinement keeps
        input vertex indices, so none of the pairs may be an output edge. With
        ``reference`` the output is first checked to start with the input
        vertices, unmoved.
    y : int, optional
        Number of y-configurations, recorded in the report (default: the
        ``n_y_regions`` of a RefinedMesh, else 0).
    rtol : float
        Relative tolerance of the area and boundary-length comparisons.
    subdivision : int, optional
        Also require output vertices splitting each mandatory edge into this many
        equal parts: 2 for 2-refinement (the midpoint), 3 for 3-refinement. By
        default only "no longer an edge" is checked.
    history : MeshHistory, optional
        Of ``reference``, when it is itself a refinement: the templates place
        new points through the ORIGINAL quads' bilinear maps, so the equal
        division of an edge is that of its parametric segment, mapped. It lies
        off the straight edge where the map is not affine along the edge (the
        edges of y-children of a non-parallelogram quad, split in a later
        round). Needs ``reference``.

    Returns
    -------
    MeshReport
        Statistics of ``refined``.

    Raises
    ------
    InvalidMeshError
        At the first failed check, naming the cells, edges or vertices involved.
    """
    p, t = _arrays(refined)
    # check_quad_mesh, then the topology, kept as checked: the next round's
    # validation, with this mesh as its reference, takes it as it is.
    topo = quad_topology(p, t)
    # check_quad_mesh accepts four equal-signed Jacobians per cell; confirm the
    # sign is the mesh's (it is, unless the orientation test above changes).
    cross = corner_cross_products(topo.p, topo.t) * topo.orientation
    if not (cross > 0).all():
        cells = np.flatnonzero(~(cross > 0).all(axis=0))
        raise InvalidMeshError(
            f"cells {_preview(cells)} have non-positive corner Jacobians: cell {cells[0]} has "
            f"{np.round(cross[:, cells[0]], 12).tolist()} (orientation {topo.orientation:+d})"
        )
    _check_folds(topo)
    if y is None:
        y = int(getattr(refined, "n_y_regions", 0))
    report = _report(topo, y)
    ref_p = ref_topo = None
    if reference is not None:
        ref_p, ref_t = _arrays(reference)
        ref_topo = quad_topology(ref_p, ref_t)
        ref_area, ref_length = _area_and_boundary(ref_topo)
        # Far from the origin a new point's coordinates round to eps * |x|. Inner
        # points move no total area (both sides share them); a boundary point's
        # error moves it by the error times its boundary edges, and the boundary
        # length by the error. (A mesh shifted by 1e5 missed rtol 1e-12 so.)
        rounding = 16.0 * np.finfo(float).eps * float(np.abs(p).max(initial=0.0))
        _check_close(
            "area",
            report.area,
            ref_area,
            rtol,
            "cells overlap, or part of the domain is not covered",
            atol=2.0 * rounding * report.boundary_length,
        )
        _check_close(
            "boundary length",
            report.boundary_length,
            ref_length,
            rtol,
            "the refinement is not conforming (a hanging vertex or a gap between cells) "
            "or moved the boundary",
            atol=rounding * int(topo.boundary.sum()),
        )
    if history is not None:
        _check_history(history, ref_topo)
    if mandatory_pairs is not None:
        _check_mandatory(topo, mandatory_pairs, ref_p, subdivision, ref_topo, history)
    logger.debug("validated refinement: %s", report)
    return report
