"""Transfer of finite element fields from a mesh to its refinement.

A plan, then an apply (as in DOLFINx)::

    plan = transfer_plan(refined, basis_old, basis_new)
    u_new = plan.apply(u_old)

Every DOF of the refined mesh is a nodal (Lagrange) value at a point of one
child cell; the child's corners in its PARENT's reference square
(:attr:`fem_adapt.templates.RefinedMesh.local`) locate that point in the parent
without any point search, and the parent's basis functions evaluated there give
one sparse row. The plan is that sparse matrix. Cost: linear in the number of
new DOFs, no search structure.

Exactness
---------
1-to-2 and 1-to-4 children (and copies, and the 3-refinement strips and grid)
are axis-parallel rectangles of the parent's reference square: the child map is
the parent map composed with an axis-parallel affine map, which maps Q1 into Q1
and Q2 into Q2. The spaces are nested and nodal interpolation reproduces the old
field exactly. The children of a y-configuration (1-to-3) are general quads of
the reference square, the spaces are not nested, and the transfer is nodal
interpolation: exact at the new DOF locations only.

The template location is exact when the parent map is affine or the child
nested. Otherwise (a y-child of a bilinear cell, or vertices placed through a
non-affine ORIGINAL cell in later rounds) the new DOF's actual position differs
from its template image by a little; a few Newton steps on the parent's
bilinear map, started at the template location, find the exact reference point,
so the transfer is true nodal interpolation at the new DOF locations. A point
a hair outside its parent (the original map bows a straight parent edge) is
evaluated by the parent's polynomial, slightly extrapolated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from scipy.sparse import csr_matrix
from skfem import ElementQuad1, ElementVector
from skfem.assembly import Dofs

from .errors import InvalidProblemError
from .estimate import reference_basis
from .templates import Y_TEMPLATES

if TYPE_CHECKING:
    from skfem import CellBasis

    from .stable import StableRefinedMesh
    from .templates import RefinedMesh

__all__ = ["TransferPlan", "transfer_plan", "NESTED_TEMPLATES"]

NESTED_TEMPLATES: frozenset[int] = frozenset({0, 1, 3, 10, 11, 13})
"""Template codes whose children are nested (the transfer is exact on them)."""

# The rest (y-configurations and the one- and three-sided 3-refinements) hold
# children that are not axis-parallel rectangles of the parent.
assert not NESTED_TEMPLATES & Y_TEMPLATES


@dataclass(frozen=True, eq=False)
class TransferPlan:
    """A linear map from old to new DOF vectors.

    Attributes
    ----------
    matrix : scipy.sparse.csr_matrix, shape (N_new, N_old)
        Per scalar component: row ``j`` holds the old scalar basis functions at
        new DOF ``j``'s location.
    n_components : int
        1 for scalar fields, 2 for ``ElementVector`` fields (DOFs interleaved as
        scikit-fem numbers them: ``dim * scalar_dof + component``).
    nested : (M',) bool array
        Children on which the transfer is exact (computed when first read: the
        geometric check costs about a third of a plan, and a loop never asks).
    """

    matrix: csr_matrix
    n_components: int
    # What ``nested`` is computed from: (old mesh, refined mesh, parent, local,
    # template-nested mask).
    _nested_from: tuple = field(repr=False)

    @cached_property
    def nested(self) -> np.ndarray:
        """(M',) bool array: the children on which the transfer is exact (each lies
        on its parent's bilinear map, so the old field restricted to it is in the
        new space)."""
        mesh_old, mesh_new, parent, local, by_template = self._nested_from
        out = _on_parent_map(mesh_old.p[:, mesh_old.t], mesh_new, parent, local, by_template)
        out.setflags(write=False)
        return out

    @property
    def shape(self) -> tuple[int, int]:
        """``(N_new, N_old)`` counted in DOFs of the (possibly vector) field."""
        n, m = self.matrix.shape
        return (n * self.n_components, m * self.n_components)

    def apply(self, u_old: np.ndarray) -> np.ndarray:
        """Transfer a field to the refined mesh.

        Parameters
        ----------
        u_old : (N_old,) or (N_old, k) array
            DOF values on the old basis (``k`` fields at once), vector fields
            interleaved as scikit-fem numbers them.

        Returns
        -------
        (N_new,) or (N_new, k) array
            DOF values on the new basis.

        Raises
        ------
        InvalidProblemError
            ``u_old`` of another length than the old basis's DOFs.
        """
        u_old = np.asarray(u_old)
        if u_old.ndim not in (1, 2) or u_old.shape[0] != self.shape[1]:
            raise InvalidProblemError(
                f"field must have shape ({self.shape[1]},) or ({self.shape[1]}, k), one row "
                f"per DOF of the old basis ({self.shape[1]} DOFs), got {u_old.shape}"
            )
        c = self.n_components
        if c == 1:
            return self.matrix @ u_old
        out = np.empty((self.shape[0],) + u_old.shape[1:], dtype=np.result_type(u_old, float))
        for i in range(c):
            out[i::c] = self.matrix @ u_old[i::c]
        return out


def _scalar(elem):
    if isinstance(elem, ElementVector):
        return elem.elem, 2
    return elem, 1


def _element_name(elem) -> str:
    from .estimate import _scalar_name

    return _scalar_name(elem)


def _scalar_dofs(basis_or_none, mesh, elem) -> np.ndarray:
    """Scalar element DOFs ``(n_local, M)`` of ``elem`` on ``mesh``."""
    scalar, dim = _scalar(elem)
    if basis_or_none is not None and dim == 1:
        return np.asarray(basis_or_none.element_dofs)
    if type(scalar) is ElementQuad1:
        # scikit-fem numbers Q1 DOFs as the vertices: its Dofs would rebuild ``t``.
        dofs = np.asarray(mesh.t)
    else:
        dofs = np.asarray(Dofs(mesh, scalar).element_dofs)
    if basis_or_none is not None:
        # The interleaving transfer relies on scikit-fem numbering vector DOFs
        # as dim * scalar + component; check it rather than assume it.
        vec = np.asarray(basis_or_none.element_dofs)
        if not all(np.array_equal(vec[c::dim], dim * dofs + c) for c in range(dim)):
            raise InvalidProblemError("unexpected DOF numbering of the vector basis")
    return dofs


_CHUNK = 1 << 15
"""Points per chunk of the transfer's geometry (a few hundred kB of temporaries)."""


def _bilinear_weights(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, ...]:
    return ((1 - a) * (1 - b), a * (1 - b), a * b, (1 - a) * b)


def _corner_sum(corners: np.ndarray, w) -> np.ndarray:
    """``sum_j w[j] * corners[..., j, :]``: corners (2, 4, N), or (4, N) for one
    coordinate, against four weights of shape (N,) (a point of the bilinear map,
    or one of its derivatives). Term by term: an einsum over the corners' axis
    was several times slower on these shapes."""
    return (
        corners[..., 0, :] * w[0]
        + corners[..., 1, :] * w[1]
        + corners[..., 2, :] * w[2]
        + corners[..., 3, :] * w[3]
    )


def _dof_points(mesh, cells: np.ndarray, local_dof: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Points of local DOFs ``local_dof`` of ``cells``: ``sum_j table[local_dof, j] * corner_j``.

    table (n_local, 4): the bilinear weights of each local DOF's reference
    location. A vertex DOF is its corner itself: one gather from the mesh's
    points instead of four (they come in random order, a cache miss each).
    The others gather and add corner by corner, without the (2, 4, n) corners
    that :func:`_corner_sum` takes. Returns (2, n).
    """
    at_corner = (np.count_nonzero(table, axis=1) == 1) & (table.max(axis=1) == 1.0)
    vertex = at_corner[local_dof]
    corner = np.argmax(table, axis=1)[local_dof]
    if vertex.all():
        return mesh.p[:, mesh.t[corner, cells]]
    out = np.empty((2, cells.size))
    at = np.flatnonzero(vertex)
    out[:, at] = mesh.p[:, mesh.t[corner[at], cells[at]]]
    at = np.flatnonzero(~vertex)
    # Corner by corner (an einsum over the gathered (2, 4, n) corners took 80% of
    # this function on a 2e5-cell Q2 round).
    c, w = cells[at], np.ascontiguousarray(table[local_dof[at]].T)  # w (4, n)
    acc = mesh.p[:, mesh.t[0, c]] * w[0]
    for j in range(1, 4):
        acc += mesh.p[:, mesh.t[j, c]] * w[j]
    out[:, at] = acc
    return out


def _bilinear_map(corners: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear map of quads ``corners`` (2, 4, N) at ``xi`` (2, N): point and Jacobian."""
    a, b = xi
    w = _bilinear_weights(a, b)
    da = (-(1 - b), 1 - b, b, -b)
    db = (-(1 - a), -a, a, 1 - a)
    x = _corner_sum(corners, w)
    # (2, 2, N): jac[i, k] = d x_i / d xi_k
    jac = np.stack([_corner_sum(corners, da), _corner_sum(corners, db)], axis=1)
    return x, jac


def _pull_back(
    corners: np.ndarray, target: np.ndarray, xi: np.ndarray, iterations: int = 8
) -> np.ndarray:
    """Solve ``F(xi) = target`` for the bilinear maps ``F`` of ``corners`` by Newton from ``xi``.

    corners (2, 4, N), target (2, N), xi (2, N) -> (2, N). Only points whose
    residual is above round-off are iterated. From the template location (the
    transfer's start: exact for affine cells, within round-off otherwise) a few
    steps converge quadratically; from the cell centre give more ``iterations``.
    """
    scale = float(np.abs(target).max(initial=1.0))
    xi = xi.copy()
    # Most points sit exactly where the template puts them: iterate on the rest only.
    r = target - _corner_sum(corners, _bilinear_weights(*xi))
    np.abs(r, out=r)
    active = np.flatnonzero(np.maximum(r[0], r[1]) > 1e-15 * scale)
    for _ in range(iterations):
        if active.size == 0:
            break
        x, jac = _bilinear_map(corners[:, :, active], xi[:, active])
        r = target[:, active] - x
        moving = np.abs(r).max(axis=0) > 1e-15 * scale
        active, r, jac = active[moving], r[:, moving], jac[:, :, moving]
        det = jac[0, 0] * jac[1, 1] - jac[0, 1] * jac[1, 0]
        # A candidate cell that does not hold the point can send Newton onto the fold
        # of its bilinear map (det 0) or far off it: such a point becomes nan, which
        # _outside rejects, and leaves the iteration.
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            xi[0, active] += (jac[1, 1] * r[0] - jac[0, 1] * r[1]) / det
            xi[1, active] += (jac[0, 0] * r[1] - jac[1, 0] * r[0]) / det
        lost = ~np.isfinite(xi[:, active]).all(axis=0)
        if lost.any():
            xi[:, active[lost]] = np.nan
            active = active[~lost]
    return xi


def _outside(xi: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """(N,) bool: points ``xi`` (2, N) off the reference square, or not finite (a
    failed pull-back: a nan compares False with everything, so it would pass)."""
    return ~np.all((xi >= -tol) & (xi <= 1.0 + tol), axis=0)


def _relocate(mesh_old, cell, xi, target, candidates) -> None:
    """Move points outside their cell's reference square into a candidate cell, in place.

    Only the (few) points outside are tried, candidate column by candidate
    column; a point keeps its cell (and is extrapolated) when no candidate holds it.
    """
    out = np.flatnonzero(_outside(xi))
    for j in range(candidates.shape[1]):
        if out.size == 0:
            return
        alt = candidates[cell[out], j]
        ok = alt >= 0
        idx, alt = out[ok], alt[ok]
        start = np.full((2, idx.size), 0.5)
        trial = _pull_back(mesh_old.p[:, mesh_old.t[:, alt]], target[:, idx], start)
        inside = ~_outside(trial)
        cell[idx[inside]] = alt[inside]
        xi[:, idx[inside]] = trial[:, inside]
        out = np.flatnonzero(_outside(xi))


def _on_parent_map(corners_old: np.ndarray, mesh_new, parent, local, candidate) -> np.ndarray:
    """(M',) bool: ``candidate`` children whose corners are their parent's map of
    their template corners (``corners_old`` (2, 4, M): the old cells' corners).

    A nested template's child is then the parent map composed with an
    axis-parallel affine map, and its space lies in the parent's. Vertices placed
    through a non-affine ORIGINAL cell (a later round's split of a y-child) sit
    off the parent's map: the child's template is nested, its space is not.
    """
    out = np.zeros(parent.size, dtype=bool)
    ids = np.flatnonzero(candidate)
    # Each old cell's extent, once: the tolerance is relative to the parent.
    extent = np.maximum(np.ptp(corners_old[0], axis=0), np.ptp(corners_old[1], axis=0))
    for lo in range(0, ids.size, _CHUNK):
        kids = ids[lo : lo + _CHUNK]
        cells = parent[kids]
        w = _bilinear_weights(local[0][:, kids], local[1][:, kids])  # (4, n) each
        t_new = mesh_new.t[:, kids]
        miss = np.zeros(kids.size)
        for d in range(2):
            # (4, n): the parent's corners, one coordinate
            mapped = _corner_sum(corners_old[d][:, cells], w)
            off = np.abs(mapped - mesh_new.p[d][t_new])
            for k in range(4):  # the child's corners: rows, cheaper than a reduction
                np.maximum(miss, off[k], out=miss)
        out[kids] = miss <= 1e-9 * extent[cells]
    return out


def region_candidates(regions, n_faces: int) -> np.ndarray | None:
    """For each face of a y-region, the other two faces of its region (else -1).

    Parameters
    ----------
    regions : YRegions or None
        The y-regions of the mesh that was refined (``faces`` (R, 3)).
    n_faces : int
        That mesh's number of faces.

    Returns
    -------
    (n_faces, 2) int array, or None without regions
        The ``candidates`` of :func:`transfer_plan` for a stable refinement.
    """
    if regions is None or len(regions.faces) == 0:
        return None
    faces = np.asarray(regions.faces, dtype=np.int64)  # (R, 3)
    out = np.full((n_faces, 2), -1, dtype=np.int64)
    for j in range(3):
        out[faces[:, j]] = faces[:, [(j + 1) % 3, (j + 2) % 3]]
    return out


def transfer_plan(
    refined: RefinedMesh | StableRefinedMesh,
    basis_old: CellBasis,
    basis_new: CellBasis | None = None,
    *,
    candidates: np.ndarray | None = None,
) -> TransferPlan:
    """Build the transfer from ``basis_old`` (on the input mesh) to the refined mesh.

    Parameters
    ----------
    refined : RefinedMesh or StableRefinedMesh
        Needs ``mesh``, ``parent`` and ``local``. A stable refinement's (its
        solution's problem holds the y-regions that may have been opened)
        brings its own ``candidates``.
    basis_old : skfem.CellBasis
        Q1 or Q2 basis (scalar or ``ElementVector``) on the mesh that was refined.
    basis_new : skfem.CellBasis, optional
        The target basis on ``refined.mesh`` with the same element; by default the
        DOF numbering a new basis of that element on ``refined.mesh`` would get
        (so the loop need not build a basis twice).
    candidates : (M, K) int array, optional
        Other old cells that may hold a child's points, ``-1`` for none, for
        refinements whose children are not inside their parent: the grid cells of
        an opened y-region (stable refinement) cover parts of all three region
        faces. A DOF whose point lies outside its parent is looked up in these.
        By default, those of the stable refinement's regions
        (:func:`region_candidates`).

    Returns
    -------
    TransferPlan
        The sparse map, applied with :meth:`TransferPlan.apply`.

    Raises
    ------
    InvalidProblemError
        A refinement without parent maps, or whose ``parent`` / ``local`` do not
        match its mesh; an old basis on another mesh than the refined one (its
        vertices must come first, unmoved); ``basis_new`` with another element
        or on another mesh; ``candidates`` of the wrong shape; a new DOF that no
        candidate cell holds (naming the DOF, its point and its cell).
    """
    if getattr(refined, "local", None) is None and hasattr(refined, "refined"):
        refined = refined.refined  # a StableRefinedMesh
    local = getattr(refined, "local", None)
    if local is None:
        raise InvalidProblemError(
            "the refined mesh has no 'local' coordinates (children in their parents' "
            "reference squares); refine with fem_adapt.templates.apply_refinement"
        )
    mesh_new = refined.mesh
    parent = np.asarray(refined.parent, dtype=np.int64)
    m_new = mesh_new.t.shape[1]
    if parent.shape != (m_new,) or local.shape != (2, 4, m_new):
        raise InvalidProblemError(
            f"refined.parent {parent.shape} and refined.local {local.shape} do not match "
            f"the {m_new} cells of refined.mesh"
        )
    mesh_old = basis_old.mesh
    if parent.size and parent.max() >= mesh_old.t.shape[1]:
        raise InvalidProblemError(
            f"refined.parent names cell {parent.max()}, the old basis's mesh has "
            f"{mesh_old.t.shape[1]} cells"
        )
    # The templates keep the input vertices first and in place: an old basis on
    # another mesh (even one of the same size) would transfer garbage silently.
    # (The refined mesh's first vertices are copies, so equality is exact.)
    n_old_v = mesh_old.p.shape[1]
    p_new = mesh_new.p
    if n_old_v > p_new.shape[1] or not np.array_equal(p_new[:, :n_old_v], mesh_old.p):
        raise InvalidProblemError(
            f"basis_old is not on the mesh that was refined: its {n_old_v} vertices are "
            "not the refined mesh's first ones"
        )
    if candidates is None:
        # Without them, the children of opened regions outside their parent face
        # would be extrapolated from it: a silent error of 1e-2 on smooth fields.
        problem = getattr(getattr(refined, "solution", None), "problem", None)
        regions = getattr(problem, "regions", None)
        n_old = mesh_old.t.shape[1]
        if (
            regions is not None
            and getattr(problem, "topology", None) is not None
            and (problem.topology.n_faces == n_old)
        ):
            candidates = region_candidates(regions, n_old)
    elem = basis_old.elem
    if basis_new is not None:
        if type(basis_new.elem) is not type(elem) or _scalar(basis_new.elem)[0].__class__ is not (
            _scalar(elem)[0].__class__
        ):
            raise InvalidProblemError("basis_old and basis_new must use the same element")
        if basis_new.mesh.t.shape != mesh_new.t.shape:
            raise InvalidProblemError("basis_new does not live on refined.mesh")
    scalar, dim = _scalar(elem)
    name = _element_name(elem)
    old_dofs = _scalar_dofs(basis_old, mesh_old, elem)  # (n, M)
    new_dofs = _scalar_dofs(basis_new, mesh_new, elem)  # (n, M')
    n_old = int(old_dofs.max()) + 1
    n_new = int(new_dofs.max()) + 1

    # One owner cell per new DOF: any cell holding it gives the same value up to
    # round-off (the old field is continuous), so keep the last writer. The points
    # are then visited in cell order (a bucket pass, no sort), so that the gathers
    # from per-cell arrays below stream instead of jumping around.
    flat = new_dofs.T.ravel()  # cell-major
    owner = np.empty(n_new, dtype=np.int64)
    owner[flat] = np.arange(flat.size)
    is_owner = np.zeros(flat.size, dtype=bool)
    is_owner[owner] = True
    position = np.flatnonzero(is_owner)
    dof_of_point = flat[position]
    child, local_dof = np.divmod(position, new_dofs.shape[0])
    # Each point's reference location in its child, then in the parent, one chunk
    # of points at a time: the per-point corner arrays of a whole refinement are
    # tens of MB, and on this scale fresh allocations (page faults) cost more than
    # the arithmetic; chunks stay in cache and reuse their memory.
    # Template coordinates give the parent reference point directly; Newton on the
    # parent's bilinear map then moves it to the DOF's actual position, which
    # differs when vertices were placed through a non-affine original cell.
    weight_table = np.stack(_bilinear_weights(*scalar.doflocs.T), axis=1)  # (n_local_new, 4)
    rows = np.ascontiguousarray(np.asarray(local).transpose(2, 0, 1))  # (M', 2, 4)
    cell = parent[child]
    if candidates is not None:
        candidates = np.asarray(candidates, dtype=np.int64)
        if candidates.ndim != 2 or candidates.shape[0] != mesh_old.t.shape[1]:
            raise InvalidProblemError(
                f"candidates must have shape ({mesh_old.t.shape[1]}, K), got {candidates.shape}"
            )
    n_local_old = old_dofs.shape[0]
    # Written in DOF order (rows of the matrix) straight from the cell-ordered chunks,
    # a row per new DOF, so that the CSR arrays below are contiguous selections.
    phi = np.empty((n_new, n_local_old))
    cols = np.empty((n_new, n_local_old), dtype=old_dofs.dtype)
    # Old corners per cell once: ``cell`` is sorted, so the chunks' gathers stream.
    corners_old = mesh_old.p[:, mesh_old.t]  # (2, 4, M)
    for lo in range(0, n_new, _CHUNK):
        part = slice(lo, lo + _CHUNK)
        kids, wt, cells = child[part], weight_table[local_dof[part]], cell[part]
        xp = np.einsum("ndj,nj->dn", rows[kids], wt)  # (2, n)
        target = _dof_points(mesh_new, kids, local_dof[part], weight_table)
        xp = _pull_back(corners_old[:, :, cells], target, xp)
        if candidates is not None:
            _relocate(mesh_old, cells, xp, target, candidates)  # updates ``cell`` in place
        lost = np.flatnonzero(~np.isfinite(xp).all(axis=0))
        if lost.size:
            # A nan would drop out of the matrix below (|nan| > tol is False) and
            # leave a silently wrong row.
            j = lost[0]
            raise InvalidProblemError(
                f"cannot locate new DOF {int(dof_of_point[lo + j])} (at "
                f"({target[0, j]:.6g}, {target[1, j]:.6g})) in old cell {int(cells[j])}: "
                f"the cell's bilinear map is degenerate there ({lost.size} such DOFs "
                "in this chunk)"
            )
        rows_of_part = dof_of_point[part]
        phi[rows_of_part] = reference_basis(name, xp, values_only=True)[0].T
        cols[rows_of_part] = old_dofs[:, cells].T
    # Lagrange functions vanish at most nested points; drop round-off zeros. Row j
    # holds the kept entries of row j of phi: build the CSR arrays directly (a COO
    # matrix would sort all entries).
    keep = np.abs(phi) > 1e-14  # (N_new, n_local_old)
    indptr = np.zeros(n_new + 1, dtype=np.int64)
    np.cumsum(keep.sum(axis=1), out=indptr[1:])
    matrix = csr_matrix((phi[keep], cols[keep], indptr), shape=(n_new, n_old))
    table = np.zeros(256, dtype=bool)
    table[list(NESTED_TEMPLATES)] = True
    by_template = table[np.asarray(refined.template, dtype=np.int64) & 0xFF]
    return TransferPlan(
        matrix=matrix,
        n_components=dim,
        _nested_from=(mesh_old, mesh_new, parent, np.asarray(local), by_template),
    )
