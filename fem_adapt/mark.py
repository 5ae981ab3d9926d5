"""Marking: from error indicators to the set S of edges that must be split.

Two steps, each a pure function:

1. choose elements: :func:`doerfler` (bulk: the fewest elements carrying a
   fraction ``theta`` of the squared estimate) or :func:`maximum` (every element
   with ``eta_K >= theta max eta``);
2. choose their edges: :func:`element_edges` with ``anisotropic=False`` takes all
   four edges of a marked element; with ``anisotropic=True`` only the edges
   across the direction that needs resolution (from the directional indicators;
   both directions when they are within a factor ``ratio``).

:func:`edges_above` thresholds an edge quantity instead (e.g. the integrated
stress across each edge, :func:`fem_adapt.estimate.edge_flux`, as in the paper's
roof example). :func:`mark` chains the steps.

Edges are skfem's facets: local edge ``k`` of cell ``f`` is ``mesh.t2f[k, f]``.
Splitting local edges ``d`` and ``d + 2`` halves the cell along reference
direction ``d`` (see :mod:`fem_adapt.estimate`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .errors import InvalidProblemError

if TYPE_CHECKING:
    from skfem import MeshQuad1

    from .estimate import Indicators

__all__ = [
    "MARKINGS",
    "Marking",
    "doerfler",
    "edges_above",
    "element_edges",
    "mark",
    "maximum",
]

MARKINGS = ("doerfler", "maximum", "all")
"""Element marking strategies by name (``all`` marks every element: uniform refinement)."""


@dataclass(frozen=True, eq=False)
class Marking:
    """The result of marking.

    Attributes
    ----------
    elements : (M,) bool array
        Marked elements.
    edges : (E,) bool array
        The set S, indexed like ``mesh.facets``.
    direction : (M,) int8 array
        Per element: -1 not marked, 0 or 1 refined across that reference
        direction only, 2 both.
    """

    elements: np.ndarray
    edges: np.ndarray
    direction: np.ndarray

    @property
    def n_elements(self) -> int:
        return int(self.elements.sum())

    @property
    def n_edges(self) -> int:
        return int(self.edges.sum())

    @property
    def split(self) -> np.ndarray:
        """Indices of the edges of S."""
        return np.flatnonzero(self.edges)


def _eta(eta: np.ndarray) -> np.ndarray:
    eta = np.asarray(eta, dtype=np.float64)
    if eta.ndim != 1:
        raise InvalidProblemError(f"indicators must have shape (M,), got {eta.shape}")
    if not np.all(np.isfinite(eta)) or np.any(eta < 0):
        raise InvalidProblemError("indicators must be finite and >= 0")
    return eta


def _theta(theta: float) -> float:
    theta = float(theta)
    if not 0.0 < theta <= 1.0:
        raise InvalidProblemError(f"theta must lie in (0, 1], got {theta}")
    return theta


def doerfler(eta: np.ndarray, theta: float = 0.5) -> np.ndarray:
    """Doerfler (bulk) marking: a minimal set ``K`` with ``sum_K eta^2 >= theta sum eta^2``.

    Elements are taken by decreasing ``eta`` (ties by index, so the result is
    deterministic).

    Parameters
    ----------
    eta : (M,) float array
    theta : float in (0, 1]

    Returns
    -------
    (M,) bool array
    """
    eta = _eta(eta)
    theta = _theta(theta)
    marked = np.zeros(eta.shape[0], dtype=bool)
    total = float(np.sum(eta**2))
    if total == 0.0:
        return marked
    order = np.argsort(-eta, kind="stable")
    cumulative = np.cumsum(eta[order] ** 2)
    # Round-off in the cumulative sum must not drop the last needed element.
    count = int(np.searchsorted(cumulative, theta * total * (1 - 1e-12))) + 1
    marked[order[: min(count, eta.shape[0])]] = True
    return marked


def maximum(eta: np.ndarray, theta: float = 0.5) -> np.ndarray:
    """Maximum marking: ``eta_K >= theta * max(eta)`` (nothing when all are zero).

    Parameters
    ----------
    eta : (M,) float array
        Finite, ``>= 0``.
    theta : float in (0, 1]
        The fraction of the largest indicator an element must reach.

    Returns
    -------
    (M,) bool array

    Raises
    ------
    InvalidProblemError
        ``eta`` not one-dimensional, not finite or negative; ``theta`` outside (0, 1].
    """
    eta = _eta(eta)
    theta = _theta(theta)
    top = float(eta.max(initial=0.0))
    if top == 0.0:
        return np.zeros(eta.shape[0], dtype=bool)
    return eta >= theta * top


def element_edges(
    mesh: MeshQuad1,
    elements: np.ndarray,
    directional: np.ndarray | None = None,
    *,
    anisotropic: bool = True,
    ratio: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The edges S to split for a set of marked elements.

    Parameters
    ----------
    mesh : skfem.MeshQuad1
    elements : (M,) bool array
    directional : (2, M) float array, optional
        Directional indicators (:attr:`fem_adapt.estimate.Indicators.directional`);
        required when ``anisotropic``.
    anisotropic : bool
        Refine a marked element across direction ``d`` only (local edges ``d`` and
        ``d + 2``) when ``directional[d] >= ratio * directional[1 - d]`` (and not
        the other way round, as equal parts would with ``ratio=1``); else, or
        when False, split all four edges.
    ratio : float
        Anisotropy threshold, ``>= 1``.

    Returns
    -------
    edges : (E,) bool array
    direction : (M,) int8 array
        -1 unmarked, 0 or 1 one direction, 2 both.

    Raises
    ------
    InvalidProblemError
        A mesh that is not a quad mesh, ``elements`` or ``directional`` of the
        wrong shape, directional indicators not finite or negative (naming the
        element), ``ratio < 1``.
    """
    t2f = getattr(mesh, "t2f", None)
    if t2f is None or np.shape(t2f)[0] != 4:
        cells = "no t2f" if t2f is None else f"t2f of shape {np.shape(t2f)}"
        raise InvalidProblemError(
            "element_edges expects a skfem MeshQuad1 (quads: t2f of shape (4, M)), got "
            f"{type(mesh).__name__} with {cells}"
        )
    m = t2f.shape[1]
    elements = np.asarray(elements, dtype=bool)
    if elements.shape != (m,):
        raise InvalidProblemError(f"marked elements must have shape ({m},), got {elements.shape}")
    direction = np.where(elements, 2, -1).astype(np.int8)
    if anisotropic:
        if directional is None:
            raise InvalidProblemError("anisotropic marking needs directional indicators")
        d = np.asarray(directional, dtype=np.float64)
        if d.shape != (2, m):
            raise InvalidProblemError(
                f"directional indicators must have shape (2, {m}), got {d.shape}"
            )
        bad = np.flatnonzero(~np.isfinite(d).all(axis=0) | (d < 0).any(axis=0))
        if bad.size:
            raise InvalidProblemError(
                f"directional indicators must be finite and >= 0, got {d[:, bad[0]].tolist()} "
                f"at element {bad[0]} ({bad.size} such elements)"
            )
        if not ratio >= 1:  # NaN too
            raise InvalidProblemError(f"ratio must be >= 1, got {ratio}")
        along0 = (d[0] >= ratio * d[1]) & (d[0] > 0)
        along1 = (d[1] >= ratio * d[0]) & (d[1] > 0)
        # Both hold only for ratio 1 and equal parts: no direction dominates.
        direction[elements & along0 & ~along1] = 0
        direction[elements & along1 & ~along0] = 1
    # Local edge k is split when the element is marked in both directions, or in
    # direction k mod 2 (edges k and k + 2 run along direction k mod 2).
    k = np.arange(4)[:, None]
    take = (direction[None, :] == 2) | (direction[None, :] == k % 2)
    edges = np.zeros(mesh.facets.shape[1], dtype=bool)
    edges[t2f[take]] = True
    return edges, direction


def edges_above(values: np.ndarray, threshold: float) -> np.ndarray:
    """Edges whose quantity exceeds ``threshold``: the set S from an edge quantity,
    such as the integrated traction of :func:`fem_adapt.estimate.edge_flux`
    (the paper's roof example, Figure 12).

    Parameters
    ----------
    values : (E,) float array
        Indexed like ``mesh.facets``.
    threshold : float

    Returns
    -------
    (E,) bool array
        ``values > threshold``.

    Raises
    ------
    InvalidProblemError
        ``values`` not one-dimensional or with a NaN (naming the edge), or a NaN
        ``threshold``: NaN is above no threshold, so its edges would silently
        stay unsplit.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1:
        raise InvalidProblemError(f"edge values must have shape (E,), got {values.shape}")
    bad = np.flatnonzero(np.isnan(values))
    if bad.size:
        raise InvalidProblemError(
            f"edge values must not be NaN: edge {bad[0]} is NaN ({bad.size} such edges)"
        )
    if np.isnan(threshold):
        raise InvalidProblemError("the edge threshold is NaN")
    return values > threshold


def mark(
    mesh: MeshQuad1,
    indicators: Indicators,
    *,
    strategy: str = "doerfler",
    theta: float = 0.5,
    anisotropic: bool = True,
    ratio: float = 2.0,
) -> Marking:
    """Mark elements and turn them into the edge set S.

    Parameters
    ----------
    mesh : skfem.MeshQuad1
    indicators : Indicators
        ``eta`` (M,) and ``directional`` (2, M).
    strategy : {"doerfler", "maximum", "all"}
    theta : float
        Bulk fraction (Doerfler) or fraction of the maximum (maximum).
    anisotropic, ratio
        See :func:`element_edges` (ignored for ``"all"``, which splits every edge).

    Returns
    -------
    Marking
        The marked elements (M,), the edge set S (E,) and each element's
        direction (M,).

    Raises
    ------
    InvalidProblemError
        Indicators of the wrong length, not finite or negative; an unknown
        ``strategy``; ``theta`` outside (0, 1]; and as :func:`element_edges`.
    """
    m = mesh.t.shape[1]
    eta = _eta(indicators.eta)
    if eta.shape != (m,):
        raise InvalidProblemError(f"indicators must have shape ({m},), got {eta.shape}")
    if strategy == "doerfler":
        elements = doerfler(eta, theta)
    elif strategy == "maximum":
        elements = maximum(eta, theta)
    elif strategy == "all":
        elements = np.ones(m, dtype=bool)
        anisotropic = False
    else:
        raise InvalidProblemError(f"marking must be one of {MARKINGS}, got {strategy!r}")
    edges, direction = element_edges(
        mesh, elements, indicators.directional, anisotropic=anisotropic, ratio=ratio
    )
    for a in (elements, edges, direction):
        a.setflags(write=False)
    return Marking(elements=elements, edges=edges, direction=direction)
