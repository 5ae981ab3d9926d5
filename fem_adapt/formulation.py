"""Refinement problems: the binary programs of Lyon, Bommes and Kobbelt (2020).

A :class:`RefinementProblem` holds everything a solver needs: the mesh topology,
mandatory edges (the set S), forbidden edges, the penalty of each
y-configuration and the faces where none may go. :func:`formulate` checks the
input in one place; solvers trust it.

Cost convention
---------------
Halfedge ``k`` of face ``f`` runs from ``t[k, f]`` to ``t[k+1, f]``. Its indicator
(the paper's ``t_h``, Eq. 4) is one when ``s_k + s_{k+1} - s_{k+2} - s_{k+3} > 0``;
in the simple scheme that means local edges ``k`` and ``k+1`` are split and the
other two are not: a y-configuration at corner ``k+1``. ``y_costs[k, f]`` is its
penalty. The convention does not depend on the cells' orientation.

Schemes
-------
``"simple"``: 2-refinement, paper Problem 6 (even number of splits per face).
``"three"``: 3-refinement, paper Problem 14 (any split pattern; one or three
split sides set two indicators and so cost twice).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Union

import numpy as np

from .errors import InfeasibleRefinementError, InvalidProblemError, _preview
from .topology import QuadTopology, check_resolution, quad_topology
from .validate import _check_folds

if TYPE_CHECKING:
    from skfem import MeshQuad1

__all__ = [
    "RefinementProblem",
    "formulate",
    "region_costs",
    "as_topology",
    "indicators",
    "evaluate",
    "Scheme",
]

Scheme = Literal["simple", "three"]

#: What the refinement functions take as a mesh: a scikit-fem ``MeshQuad1``, a
#: ``(p, t)`` pair of (2, N) points and (4, M) cells, or a :class:`QuadTopology`.
MeshLike = Union["MeshQuad1", tuple[np.ndarray, np.ndarray], QuadTopology]
#: An edge set: edge indices (as ``mesh.facets`` numbers them) or an (E,) bool mask.
EdgeSet = np.ndarray | Sequence[int]


def as_topology(mesh: MeshLike) -> QuadTopology:
    """Topology of a ``MeshQuad1``, a ``(p, t)`` pair or a :class:`QuadTopology`.

    Meshes and pairs are checked (:func:`~fem_adapt.topology.check_quad_mesh`, no
    hanging vertex, and :func:`~fem_adapt.topology.check_resolution`); a topology
    is taken as it is.
    """
    if isinstance(mesh, QuadTopology):
        return mesh
    if isinstance(mesh, tuple) and len(mesh) == 2:
        p, t = mesh
    else:
        p = getattr(mesh, "p", None)
        t = getattr(mesh, "t", None)
        if p is None or t is None:
            raise InvalidProblemError(
                f"expected a MeshQuad1, a (p, t) pair or a QuadTopology, got {type(mesh).__name__}"
            )
    topo = quad_topology(p, t)
    # A hanging vertex passes the cells' own checks; the refinement would keep it.
    _check_folds(topo)
    check_resolution(topo)
    return topo


@dataclass(frozen=True, eq=False)
class RefinementProblem:
    """One refinement problem.

    Attributes
    ----------
    topology : QuadTopology
    mandatory : (E,) bool array
        Edges that must be split (the set S).
    forbidden : (E,) bool array
        Edges that must not be split (``s_e = 0``).
    y_costs : (4, M) float array
        Penalty of each halfedge indicator (see the module docstring).
    allow_y : (M,) bool array
        Faces where an indicator may be one (Eq. 12 of the paper when False).
    scheme : {"simple", "three"}
    """

    topology: QuadTopology
    mandatory: np.ndarray
    forbidden: np.ndarray
    y_costs: np.ndarray
    allow_y: np.ndarray
    scheme: Scheme = "simple"

    @property
    def per_face(self) -> bool:
        """True when each face charges the same for every rotation of its y."""
        return bool(np.all(self.y_costs == self.y_costs[:1]))

    @property
    def face_costs(self) -> np.ndarray:
        """(M,) penalty per face; only meaningful when :attr:`per_face`."""
        return self.y_costs[0]


def region_costs(
    mesh,
    inside: float,
    outside: float,
    *,
    mask: np.ndarray | None = None,
    where: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Per-face penalties: ``inside`` on a region of faces, ``outside`` elsewhere.

    Parameters
    ----------
    mesh : MeshQuad1, (p, t) or QuadTopology
    inside, outside : float
    mask : (M,) bool array, optional
        The region as a face mask.
    where : callable, optional
        ``where(x, y) -> bool array`` evaluated on face centres.

    Returns
    -------
    (M,) float array
    """
    topo = as_topology(mesh)
    if (mask is None) == (where is None):
        raise InvalidProblemError("region_costs needs exactly one of mask= or where=")
    if mask is None:
        centre = topo.p[:, topo.t].mean(axis=1)
        mask = np.asarray(where(centre[0], centre[1]))
        mask = np.broadcast_to(mask, (topo.n_faces,))
    mask = np.asarray(mask)
    if mask.shape != (topo.n_faces,) or mask.dtype != bool:
        # Face ids of length M, or 0/1 floats, would be taken for a mask silently.
        raise InvalidProblemError(
            f"region mask must be a bool array of shape ({topo.n_faces},), got "
            f"{mask.dtype} of shape {mask.shape}"
        )
    return np.where(mask, float(inside), float(outside))


def _index_mask(n: int, value, name: str, what: str = "edge") -> np.ndarray:
    """(n,) bool mask from a bool mask of shape (n,) or 1-D integer ids 0..n-1."""
    if value is None:
        return np.zeros(n, dtype=bool)
    arr = np.asarray(value)
    if arr.dtype == bool:
        if arr.shape != (n,):
            raise InvalidProblemError(
                f"{name} as a mask must have shape ({n},) (one per {what}), got {arr.shape}"
            )
        return arr.copy()
    if arr.size == 0:
        return np.zeros(n, dtype=bool)
    if not np.issubdtype(arr.dtype, np.integer):
        raise InvalidProblemError(
            f"{name} must be {what} indices (integers) or a bool mask, got dtype {arr.dtype}"
        )
    if arr.ndim != 1:
        raise InvalidProblemError(
            f"{name} must be 1-D {what} indices or a bool mask of shape ({n},), got shape "
            f"{arr.shape}"
            + (" (vertex pairs? look them up as edges first)" if what == "edge" else "")
        )
    if n > 2 and arr.size == n and np.isin(arr, (0, 1)).all():
        raise InvalidProblemError(
            f"{name} looks like a 0/1 mask of length {n} given as integers, which would "
            f"mean {what}s 0 and 1; pass it as a bool mask (.astype(bool)) or as indices"
        )
    bad = (arr < 0) | (arr >= n)
    if bad.any():
        raise InvalidProblemError(
            f"{name}: {what} ids {_preview(arr[bad])} out of range, expected 0..{n - 1}"
        )
    mask = np.zeros(n, dtype=bool)
    mask[arr] = True
    return mask


def _edge_mask(topo: QuadTopology, value, name: str) -> np.ndarray:
    return _index_mask(topo.n_edges, value, name)


#: Penalties closer to 0 than this (a split costs 1) are floating-point noise
#: (``0.1 * 3 - 0.3``): they are 0, which the solvers contract, instead of
#: weights that integer matchings would round up to a whole unit.
NOISE = 1e-12


def snap_noise(costs: np.ndarray) -> np.ndarray:
    """``costs`` with entries within :data:`NOISE` of 0 set to 0 (a copy)."""
    return np.where(np.abs(costs) < NOISE, 0.0, costs)


def cost_array(c) -> np.ndarray:
    """``c`` as a float array, or an :class:`InvalidProblemError` saying what it got."""
    try:
        arr = np.asarray(c)
        if arr.dtype.kind == "O":  # Fraction, Decimal, or lists of them
            arr = np.asarray(c, dtype=np.float64)
        if arr.dtype.kind not in "biuf":  # complex, strings
            raise TypeError
        return arr.astype(np.float64)
    except (TypeError, ValueError):
        raise InvalidProblemError(
            f"c must be a number or an array of real numbers, got {type(c).__name__} {c!r:.60}"
        ) from None


def _y_costs(topo: QuadTopology, c) -> np.ndarray:
    m = topo.n_faces
    arr = snap_noise(cost_array(c))
    if arr.ndim == 0:
        arr = np.full((4, m), float(arr))
    elif arr.shape == (m,):
        arr = np.broadcast_to(arr, (4, m)).copy()
    elif arr.shape == (4, m):
        arr = arr.copy()
    else:
        raise InvalidProblemError(
            f"c must be a scalar, a per-face array ({m},) or a per-halfedge array (4, {m}), "
            f"got shape {arr.shape}"
        )
    bad = ~np.isfinite(arr) | (arr < 0)
    if bad.any():
        faces = np.flatnonzero(bad.any(axis=0))
        raise InvalidProblemError(
            f"c must be finite and >= 0 (use no_y= to forbid y-configurations), got "
            f"{arr[:, faces[0]].tolist()} at face {faces[0]} (faces {_preview(faces)})"
        )
    return arr


def formulate(
    mesh: MeshLike,
    split: EdgeSet,
    *,
    c: float | np.ndarray = 1.0,
    forbid: EdgeSet | None = None,
    no_y: np.ndarray | None = None,
    scheme: Scheme = "simple",
) -> RefinementProblem:
    """Check the input once and build a :class:`RefinementProblem`.

    Parameters
    ----------
    mesh : MeshQuad1, (p, t) or QuadTopology
    split : edge indices or (E,) bool mask
        The mandatory set S; must not be empty.
    c : float, (M,) or (4, M) array
        Penalty per y-configuration: constant, per face, or per halfedge.
    forbid : edge indices or (E,) bool mask, optional
        Edges that must not be split.
    no_y : (M,) bool mask or face indices, optional
        Faces where no y-configuration may go.
    scheme : {"simple", "three"}

    Returns
    -------
    RefinementProblem
        The checked problem on the mesh's topology, for :func:`fem_adapt.solve.solve`.

    Raises
    ------
    InvalidProblemError
        Malformed input (shapes, ranges, empty S, negative costs, unknown scheme).
    InfeasibleRefinementError
        An edge both mandatory and forbidden.
    """
    topo = as_topology(mesh)
    if scheme not in ("simple", "three"):
        raise InvalidProblemError(f"scheme must be 'simple' or 'three', got {scheme!r}")
    mandatory = _edge_mask(topo, split, "split")
    if not mandatory.any():
        raise InvalidProblemError("the mandatory set S is empty: nothing to refine")
    forbidden = _edge_mask(topo, forbid, "forbid")
    clash = mandatory & forbidden
    if clash.any():
        edges = np.flatnonzero(clash)
        raise InfeasibleRefinementError(
            "edges are both mandatory and forbidden", faces=topo.edge_faces[0, edges], edges=edges
        )
    allow_y = ~_index_mask(topo.n_faces, no_y, "no_y", "face")
    problem = RefinementProblem(
        topology=topo,
        mandatory=mandatory,
        forbidden=forbidden,
        y_costs=_y_costs(topo, c),
        allow_y=allow_y,
        scheme=scheme,
    )
    for a in (problem.mandatory, problem.forbidden, problem.y_costs, problem.allow_y):
        a.setflags(write=False)
    return problem


def indicators(topo: QuadTopology, split: np.ndarray) -> np.ndarray:
    """The paper's halfedge indicators ``t_h`` for a split mask, (4, M) bool."""
    s = split[topo.face_edges].astype(np.int8)  # (4, M)
    val = s + np.roll(s, -1, axis=0) - np.roll(s, -2, axis=0) - np.roll(s, -3, axis=0)
    return val > 0


def evaluate(problem: RefinementProblem, split: np.ndarray) -> tuple[float, np.ndarray]:
    """Objective and y-configurations of a split mask, checking feasibility.

    Parameters
    ----------
    problem : RefinementProblem
    split : (E,) bool array
        The edges split (S among them).

    Returns
    -------
    objective : float
        ``#splits + sum of y_costs over set indicators``.
    y : (K, 2) int array
        Columns: face, corner ``k + 1`` of the set indicator ``k``; for a
        y-configuration that is the corner between its two split edges.

    Raises
    ------
    InvalidProblemError
        If ``split`` violates a constraint (a solver bug, never user input).
    """
    topo = problem.topology
    split = np.asarray(split, dtype=bool)
    if (problem.mandatory & ~split).any():
        raise InvalidProblemError(
            f"mandatory edges {_preview(np.flatnonzero(problem.mandatory & ~split))} not split"
        )
    if (problem.forbidden & split).any():
        raise InvalidProblemError(
            f"forbidden edges {_preview(np.flatnonzero(problem.forbidden & split))} split"
        )
    if problem.scheme == "simple":
        odd = split[topo.face_edges].sum(axis=0) % 2 == 1
        if odd.any():
            raise InvalidProblemError(f"faces {_preview(np.flatnonzero(odd))} have odd splits")
    ind = indicators(topo, split)
    bad = ind.any(axis=0) & ~problem.allow_y
    if bad.any():
        raise InvalidProblemError(f"faces {_preview(np.flatnonzero(bad))} forbid y but have one")
    k, f = np.nonzero(ind)
    objective = float(split.sum()) + float(problem.y_costs[k, f].sum())
    order = np.lexsort((k, f))
    return objective, np.stack([f[order], (k[order] + 1) % 4], axis=1)
