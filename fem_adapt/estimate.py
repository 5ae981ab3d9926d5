"""A posteriori error estimators on quad meshes, isotropic and directional.

Every estimator maps a discrete solution (anything with ``problem``, ``basis``
and ``u``, e.g. :class:`solvers.base.FESolution`) to :class:`Indicators`: one
indicator per element plus its split over the element's two reference
directions, so that marking can refine only across the direction where the
error lives.

Estimators
----------
``residual``
    ``eta_K^2 = h_min^2 / (p^2 w_K) ||f + div flux(u_h)||_K^2
    + sum_E c_E |K| / |E| / (p w_E) ||[flux(u_h) . n]||_E^2``: element residuals
    plus flux jumps (``c_E = 1/2`` on interior edges, each shared by two
    elements, ``1`` on boundary edges with a prescribed flux, where the jump is
    ``g - flux . n``: Neumann data, and zero on free boundaries), as
    scikit-fem's example 22 does for triangles, with the anisotropic length
    scales of Kunert: ``h_min`` the cell's thickness (area over its larger
    width) and ``|K| / |E|`` its thickness across ``E`` (both ``h`` on a square
    cell, as in the isotropic estimator). ``w`` is the problem's energy weight
    (``kappa``, or ``E`` for elasticity; ``w_E`` the larger of an edge's two),
    so that the estimate measures the energy norm of the error however the
    coefficient jumps. Element residuals need second derivatives of ``u_h``:
    :func:`hessian` computes them exactly for bilinear (non-affine) cells.
``kelly``
    The jump terms only.
``zz``
    Zienkiewicz-Zhu: ``eta_K^2 = ||G - flux(u_h)||_K^2 / w_K`` with ``G`` the flux
    recovered by area weighted nodal averaging in the solution's own Lagrange
    space.

``kelly`` and ``zz`` are indicators for Q2 rather than estimates: the leading
Q2 gradient error is symmetric across each cell, so nodal averaging and edge
jumps cancel much of it, and their effectivity falls with ``h`` (ZZ: 0.27 to
0.04 from 4 x 4 to 32 x 32 grids on a smooth solution). For a Q2 estimate, and
for stopping on a tolerance, use ``residual`` (about 4 there).

Directions
----------
Reference direction 0 runs from a cell's ``t[0]`` to ``t[1]`` (local edges 0
and 2 run along it), direction 1 from ``t[1]`` to ``t[2]`` (local edges 1 and 3).
``directional[d]`` measures error that varies along direction ``d``: for the
jump based estimators, the jumps across the two edges transversal to ``d``
(local edges ``d + 1`` and ``d + 3``) plus the element residual shared in the
same proportion; for ``zz``, the error of the recovered flux projected on ``d``. Resolving
direction ``d`` means halving the cell along it: split local edges ``d`` and
``d + 2`` (see :mod:`fem_adapt.mark`). In every estimator
``directional[0]**2 + directional[1]**2 == eta**2``.

The estimators read the PDE from ``solution.problem`` through the methods
``flux(mesh, tind, grad)``, ``residual(mesh, tind, x, grad, hess)`` and
``neumann(mesh)``, and, when present, ``flux_boundary(mesh)`` and
``energy_weight(mesh)`` (see :class:`solvers.base.FEProblem`); all loops run
over local DOFs or quadrature points, never over elements or edges.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from skfem import CellBasis, ElementQuad1, ElementQuad2, ElementVector

from .errors import InvalidProblemError
from .topology import _edge_vectors

if TYPE_CHECKING:
    from solvers.base import FESolution

__all__ = [
    "ESTIMATORS",
    "Indicators",
    "edge_flux",
    "energy_weight",
    "estimate",
    "hessian",
    "kelly_estimator",
    "reference_basis",
    "residual_estimator",
    "zz_estimator",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Indicators:
    """Per-element error indicators.

    Attributes
    ----------
    eta : (M,) float array
        ``eta_K >= 0``; the global estimate is ``sqrt(sum eta_K^2)``.
    directional : (2, M) float array
        ``eta_K`` split over the reference directions (module docstring):
        ``directional[0]**2 + directional[1]**2 == eta**2``.
    method : str
        ``"residual"``, ``"kelly"``, ``"zz"`` or a user name.
    """

    eta: np.ndarray
    directional: np.ndarray
    method: str = ""

    @property
    def estimate(self) -> float:
        """The global estimate ``sqrt(sum eta_K^2)``."""
        return float(np.sqrt(np.sum(self.eta**2)))

    @property
    def n_elements(self) -> int:
        return int(self.eta.shape[0])


def _indicators(d2: np.ndarray, method: str) -> Indicators:
    """Build :class:`Indicators` from squared directional contributions ``(2, M)``."""
    d2 = np.maximum(d2, 0.0)
    eta = np.sqrt(d2.sum(axis=0))
    directional = np.sqrt(d2)
    for a in (eta, directional):
        a.setflags(write=False)
    return Indicators(eta=eta, directional=directional, method=method)


# ---------------------------------------------------------------------------
# Reference Lagrange bases with second derivatives
# ---------------------------------------------------------------------------

# 1D Lagrange polynomials on [0, 1] as (value, first, second derivative) callables.
_Q1_1D = (
    (lambda s: 1 - s, lambda s: -np.ones_like(s), lambda s: np.zeros_like(s)),
    (lambda s: s, lambda s: np.ones_like(s), lambda s: np.zeros_like(s)),
)
_Q2_1D = (
    (lambda s: (1 - s) * (1 - 2 * s), lambda s: 4 * s - 3, lambda s: np.full_like(s, 4.0)),
    (lambda s: s * (2 * s - 1), lambda s: 4 * s - 1, lambda s: np.full_like(s, 4.0)),
    (lambda s: 4 * s * (1 - s), lambda s: 4 - 8 * s, lambda s: np.full_like(s, -8.0)),
)
# Local DOF -> (index along direction 0, index along direction 1) into the 1D
# polynomials, in scikit-fem's local order (corners, edge midpoints, centre).
_TENSOR = {
    "Q1": (_Q1_1D, ((0, 0), (1, 0), (1, 1), (0, 1))),
    "Q2": (
        _Q2_1D,
        ((0, 0), (1, 0), (1, 1), (0, 1), (2, 0), (1, 2), (2, 1), (0, 2), (2, 2)),
    ),
}


def _scalar_name(elem) -> str:
    inner = elem.elem if isinstance(elem, ElementVector) else elem
    if type(inner) is ElementQuad1:
        return "Q1"
    if type(inner) is ElementQuad2:
        return "Q2"
    raise InvalidProblemError(
        f"estimators support ElementQuad1 and ElementQuad2 (or ElementVector of them), "
        f"got {type(inner).__name__}"
    )


def reference_basis(
    name: str, x: np.ndarray, *, values_only: bool = False
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Q1 or Q2 reference basis on ``[0, 1]^2`` with derivatives up to order two.

    Parameters
    ----------
    name : {"Q1", "Q2"}
    x : (2, q) float array
        Reference points.
    values_only : bool
        Return ``phi`` only (the derivatives are None).

    Returns
    -------
    phi : (n, q)
    dphi : (2, n, q)
    ddphi : (2, 2, n, q)
        For the ``n`` local DOFs in scikit-fem's order.
    """
    polys, table = _TENSOR[name]
    a, b = np.asarray(x[0], dtype=np.float64), np.asarray(x[1], dtype=np.float64)
    n, q = len(table), a.shape[0]
    if values_only:
        va = [p[0](a) for p in polys]
        vb = [p[0](b) for p in polys]
        phi = np.empty((n, q))
        for k, (i, j) in enumerate(table):
            np.multiply(va[i], vb[j], out=phi[k])
        return phi, None, None
    pa = [[f(a) for f in p] for p in polys]  # [poly][derivative] -> (q,)
    pb = [[f(b) for f in p] for p in polys]
    phi = np.empty((n, q))
    dphi = np.empty((2, n, q))
    ddphi = np.empty((2, 2, n, q))
    for k, (i, j) in enumerate(table):
        phi[k] = pa[i][0] * pb[j][0]
        dphi[0, k] = pa[i][1] * pb[j][0]
        dphi[1, k] = pa[i][0] * pb[j][1]
        ddphi[0, 0, k] = pa[i][2] * pb[j][0]
        ddphi[1, 1, k] = pa[i][0] * pb[j][2]
        ddphi[0, 1, k] = ddphi[1, 0, k] = pa[i][1] * pb[j][1]
    return phi, dphi, ddphi


def _bilinear_geometry(p: np.ndarray, t: np.ndarray, x: np.ndarray):
    """Jacobian ``(2, 2, M, q)`` (``J[i, a] = dx_i / dxi_a``), its inverse, and the
    mixed second derivative ``d^2 x / dxi_0 dxi_1`` ``(2, M)`` of the bilinear maps."""
    corners = p[:, t]  # (2, 4, M)
    _, dpsi, _ = reference_basis("Q1", x)  # (2, 4, q)
    jac = _contract(corners, dpsi)
    det = jac[0, 0] * jac[1, 1] - jac[0, 1] * jac[1, 0]
    inv = np.empty_like(jac)
    inv[0, 0] = jac[1, 1] / det
    inv[1, 1] = jac[0, 0] / det
    inv[0, 1] = -jac[0, 1] / det
    inv[1, 0] = -jac[1, 0] / det
    mixed = corners[:, 0] - corners[:, 1] + corners[:, 2] - corners[:, 3]
    return jac, inv, mixed


def hessian(basis: CellBasis, u: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
    """Exact physical Hessian of a Q1/Q2 field on bilinear cells.

    With ``J`` the Jacobian of the cell map ``F`` and ``g`` the physical gradient,
    ``D^2_xi u = J^T H J + sum_i g_i D^2_xi F_i``; for a bilinear map only the
    mixed derivative of ``F`` is non-zero, so ``H`` follows in closed form. The
    Q1 Hessian is therefore not zero on non-parallelogram cells.

    Parameters
    ----------
    basis : skfem.CellBasis
        Scalar or ``ElementVector`` Q1/Q2 basis.
    u : (N,) float array
    x : (2, q) float array, optional
        Reference points; default ``basis.X`` (the quadrature points).

    Returns
    -------
    (2, 2, M, q) float array, or (2, 2, 2, M, q) for a vector field
        ``[..., i, j, m, k]``: ``d^2 u / dx_i dx_j`` on element ``m`` at point ``k``
        (the leading axis of a vector field is the component).
    """
    return _derivatives(basis, u, x)[1]


def _derivatives(
    basis: CellBasis, u: np.ndarray, x: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Physical gradient and Hessian of ``u`` at reference points ``x`` (default
    ``basis.X``): ``(2, M, q)`` and ``(2, 2, M, q)``, or ``(2, 2, M, q)`` and
    ``(2, 2, 2, M, q)`` for a vector field (component first, as scikit-fem's
    ``interpolate(u).grad``). :func:`hessian` computes the gradient on its way;
    scikit-fem's ``interpolate`` would compute it again, after an ``np.unique``
    of all element DOFs that a scalar basis does not need (0.56 s of a
    4.8e5-quad estimate)."""
    x = basis.X if x is None else x
    name = _scalar_name(basis.elem)
    _, dphi, ddphi = reference_basis(name, x)
    jac, inv, mixed = _bilinear_geometry(basis.mesh.p, basis.mesh.t, x)
    dofs = basis.element_dofs  # (n_local, M)
    vector = isinstance(basis.elem, ElementVector)
    comps = [u[dofs[c::2]] for c in range(2)] if vector else [u[dofs]]
    grads, out = [], []
    for uc in comps:  # (n, M)
        d1 = _contract(uc[None], dphi)[0]  # (2, M, q): d u / d xi_a
        d2 = _contract(uc[None], ddphi.reshape(4, *ddphi.shape[2:]))[0]
        d2 = d2.reshape(2, 2, *d2.shape[1:])  # (2, 2, M, q): a view of its own product
        g = inv[0] * d1[0][None] + inv[1] * d1[1][None]  # g_i = sum_a inv[a, i] d1[a]
        grads.append(g)
        corr = g[0] * mixed[0][:, None] + g[1] * mixed[1][:, None]
        d2[0, 1] -= corr
        d2[1, 0] -= corr
        # H = inv^T d2 inv, 2 x 2 per point: two products of eight terms (a
        # three-operand einsum took 0.21 of the Hessian's 0.47 s at 1.8e5 quads).
        right = [[d2[a, 0] * inv[0, j] + d2[a, 1] * inv[1, j] for j in range(2)] for a in range(2)]
        h = np.empty((2, 2, *d1.shape[1:]))
        for i in range(2):
            for j in range(2):
                h[i, j] = inv[0, i] * right[0][j] + inv[1, i] * right[1][j]
        out.append(h)
    if vector:
        return np.stack(grads), np.stack(out)
    return grads[0], out[0]


def _contract(a: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``out[i, c, m, q] = sum_k a[i, k, m] table[c, k, q]``: per-cell values
    ``a`` (I, K, M) against reference tables ``table`` (C, K, Q), as one matrix
    product (einsum evaluated this term by term, several times slower)."""
    n_i, n_k, n_m = a.shape
    n_c, _, n_q = table.shape
    flat = table.transpose(1, 0, 2).reshape(n_k, n_c * n_q)
    prod = np.matmul(a.transpose(0, 2, 1), flat)  # (I, M, C * Q)
    return prod.reshape(n_i, n_m, n_c, n_q).transpose(0, 2, 1, 3)


# ---------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------


def _problem(solution):
    problem = getattr(solution, "problem", None)
    for name in ("flux", "residual", "neumann"):
        if not callable(getattr(problem, name, None)):
            raise InvalidProblemError(
                f"the solution's problem ({type(problem).__name__}) has no {name}() method; "
                "see solvers.base.FEProblem"
            )
    return problem


def _normal_component(flux: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """``flux . n``: ``(n, q)`` for a vector flux, ``(2, n, q)`` for a tensor (stress)."""
    if flux.ndim == normal.ndim:
        return np.einsum("inq,inq->nq", flux, normal)
    return np.einsum("ijnq,jnq->inq", flux, normal)


def _sq(a: np.ndarray) -> np.ndarray:
    """Pointwise squared norm over leading component axes, ``(n, q)``."""
    return a**2 if a.ndim == 2 else np.sum(a**2, axis=tuple(range(a.ndim - 2)))


_REF_CORNERS = np.array([[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])


@dataclass(frozen=True, eq=False)
class _EdgeTrace:
    """A field's gradient on edges, seen from one side, at Gauss points.

    Points are placed along each edge from the side-0 cell's first vertex, so both
    sides of an interior edge see the same physical points in the same order.
    """

    grad: np.ndarray  # (2, n, q) or (2, 2, n, q)
    tind: np.ndarray  # (n,) cells
    first: np.ndarray  # (n,) each edge's first vertex (the side-0 cell's)
    normal: np.ndarray  # (2, n) unit normal, outward of the side-0 cell
    dx: np.ndarray  # (n, q) length weights
    start: np.ndarray  # (2, n) each edge's first point (the side-0 cell's vertex)
    step: np.ndarray  # (2, n) from there to its last point
    s: np.ndarray  # (q,) Gauss points in [0, 1]

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(2, n, q)``: the shape of a vector per point."""
        return (2, *self.dx.shape)

    @cached_property
    def x(self) -> np.ndarray:
        """(2, n, q) physical points: only data on the boundary reads them, so
        interior edges (most of them) never build this array."""
        return self.start[:, :, None] + self.step[:, :, None] * self.s[None, None, :]


def _gauss(order: int) -> tuple[np.ndarray, np.ndarray]:
    s, w = np.polynomial.legendre.leggauss(order)
    return 0.5 * (s + 1.0), 0.5 * w


def _edge_tables(name: str, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference gradients on the local edges: ``[2 k + reversed]`` -> (2, n, q).

    Returns the element's and the bilinear map's tables, ``(8, 2, n_local, q)``
    and ``(8, 2, 4, q)``.
    """
    phis, psis = [], []
    for k in range(4):
        a, b = _REF_CORNERS[:, k], _REF_CORNERS[:, (k + 1) % 4]
        for sigma in (s, 1.0 - s):
            ref = a[:, None] + sigma[None, :] * (b - a)[:, None]
            phis.append(reference_basis(name, ref)[1])
            psis.append(reference_basis("Q1", ref)[1])
    return np.stack(phis), np.stack(psis)


def _facet_locals(mesh) -> np.ndarray:
    """(2, E) int8: each facet's local edge index in its side-0 and side-1 cells
    (-1 where it has none), for all facets in one pass over ``t2f`` (a search
    of the four local edges per facet and side took three times as long)."""
    t2f, f2t = mesh.t2f, mesh.f2t
    on_side1 = f2t[1][t2f] == np.arange(t2f.shape[1])  # (4, M)
    out = np.full(f2t.shape, -1, dtype=np.int8)
    out[on_side1.astype(np.intp), t2f] = np.arange(4, dtype=np.int8)[:, None]
    return out


def _edge_trace(
    basis,
    u: np.ndarray,
    facets: np.ndarray,
    side: int,
    order: int,
    local: np.ndarray,
) -> _EdgeTrace:
    """Gradient of ``u`` on ``facets`` from cell ``f2t[side]`` (no inverse-map Newton).

    The bilinear map restricted to a cell side is linear, so the reference point
    of a physical edge point is known in closed form: the trace is exact however
    distorted the cells are (scikit-fem's facet bases invert the map by Newton,
    which fails on very flat cells). ``local``: :func:`_facet_locals` of the
    mesh, computed once by a caller that traces several facet sets.
    """
    mesh = basis.mesh
    p, t = mesh.p, mesh.t
    f0 = mesh.f2t[0, facets]
    k0 = local[0, facets].astype(np.intp)
    start = t[k0, f0]  # orientation of every edge: from the side-0 cell's vertex k0
    end = t[(k0 + 1) % 4, f0]
    cells = f0 if side == 0 else mesh.f2t[1, facets]
    k = k0 if side == 0 else local[1, facets].astype(np.intp)
    s, w = _gauss(order)
    grad, det = _side_gradient(basis, u, cells, k, start, s)
    d = p[:, end] - p[:, start]
    length = np.linalg.norm(d, axis=0)
    # Outward normal of the side-0 cell: (dy, -dx) for counter-clockwise cells. The
    # mesh is consistently oriented, so either side's Jacobian sign tells which.
    orient = np.sign(det[:, 0])
    normal = np.stack([d[1], -d[0]]) / length * orient
    return _EdgeTrace(
        grad=grad,
        tind=cells,
        first=start,
        normal=normal,
        dx=length[:, None] * w[None, :],
        start=p[:, start],
        step=d,
        s=s,
    )


def _side_gradient(
    basis, u: np.ndarray, cells: np.ndarray, k: np.ndarray, first: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The physical gradient of ``u`` at the points ``s`` along local edge ``k`` of
    each of ``cells``, counted from the edge's vertex ``first``: ``(2, n, q)`` (or
    ``(2, 2, n, q)``), and the cell map's Jacobian determinant there ``(n, q)``.

    The other side of an edge needs only this: the edge's own geometry (normal,
    length, points) is the side-0 trace's (0.3 s of a 4.8e5-quad estimate).
    """
    p, t = basis.mesh.p, basis.mesh.t
    forward = t[k, cells] == first
    name = _scalar_name(basis.elem)
    # A trace point sits at fraction s (or 1 - s, when the cell runs the edge the
    # other way) along one of four local edges: eight point sets in all, so the
    # reference derivatives are tabulated once and gathered per edge.
    dphi_tab, dpsi_tab = _edge_tables(name, s)
    which = 2 * k + (~forward).astype(np.intp)
    n, q = cells.shape[0], s.shape[0]
    # The edges grouped by point set, so that each group is a slice and one matrix
    # product with its tables (einsum on index subsets took 0.44 of the two
    # traces' 0.75 s at 1.8e5 quads); the results go back to facet order below.
    order = np.argsort(which, kind="stable")
    bounds = np.searchsorted(which[order], np.arange(9))
    grouped = cells[order]
    corners = p[:, t[:, grouped]]  # (2, 4, n)
    dofs = basis.element_dofs[:, grouped]
    vector = isinstance(basis.elem, ElementVector)
    comps = [u[dofs[c::2]] for c in range(2)] if vector else [u[dofs]]
    jac = np.empty((2, 2, n, q))
    g_ref = np.empty((len(comps), 2, n, q))
    for g in range(8):
        lo, hi = int(bounds[g]), int(bounds[g + 1])
        if lo == hi:
            continue
        jac[:, :, lo:hi] = _contract(corners[:, :, lo:hi], dpsi_tab[g])
        for c, uc in enumerate(comps):
            g_ref[c][:, lo:hi] = _contract(uc[None, :, lo:hi], dphi_tab[g])[0]
    det = jac[0, 0] * jac[1, 1] - jac[0, 1] * jac[1, 0]
    # inv[a][i] = d xi_a / d x_i, entry by entry (a stacked (2, 2, n, q) inverse
    # cost 0.5 of the two traces' 2.7 s at 4.8e5 quads in copies alone).
    inv = [[jac[1, 1] / det, -jac[0, 1] / det], [-jac[1, 0] / det, jac[0, 0] / det]]
    # Physical gradient: J^-T grad_ref.
    grads = [
        np.stack([inv[0][i] * g_ref[c][0] + inv[1][i] * g_ref[c][1] for i in range(2)])
        for c in range(len(comps))
    ]
    back = np.empty(n, dtype=np.intp)
    back[order] = np.arange(n)
    grad = (np.stack(grads) if vector else grads[0])[..., back, :]
    return grad, det[back]


def _edge_order(basis) -> int:
    # Enough for the squared jump of a polynomial trace; distorted cells add a
    # little rational variation that one extra point keeps negligible.
    return 3 if _scalar_name(basis.elem) == "Q1" else 4


def _flux_boundary(problem, mesh) -> list[tuple[np.ndarray, Callable, np.ndarray | None]]:
    """``problem.flux_boundary(mesh)``, or its Neumann parts for a problem without it."""
    if callable(getattr(problem, "flux_boundary", None)):
        return list(problem.flux_boundary(mesh))
    return [(facets, g, None) for facets, g in problem.neumann(mesh)]


def energy_weight(solution: FESolution) -> np.ndarray:
    """The problem's energy weight per element: ``kappa`` for diffusion, ``E`` for
    elasticity, so that the estimators measure the energy norm of the error.

    Parameters
    ----------
    solution : solvers.base.FESolution
        Its ``problem.energy_weight(mesh)``, if the problem has one, on its
        ``basis.mesh``.

    Returns
    -------
    (M,) float array
        Positive and finite; ones for a problem without ``energy_weight``.

    Raises
    ------
    InvalidProblemError
        The problem's values are of the wrong shape, not finite or not positive.
    """
    problem = _problem(solution)
    mesh = solution.basis.mesh
    m = mesh.t.shape[1]
    if not callable(getattr(problem, "energy_weight", None)):
        return np.ones(m)
    w = np.asarray(problem.energy_weight(mesh), dtype=np.float64)
    if w.shape != (m,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise InvalidProblemError(
            f"{type(problem).__name__}.energy_weight must give ({m},) positive finite values, "
            f"got shape {w.shape}" + (f", min {w.min():g}" if w.size else "")
        )
    return w


def _facet_integrals(solution) -> tuple[np.ndarray, np.ndarray]:
    """Per facet ``(E,)``: ``||[flux . n]||_E^2`` on interior edges, ``||g - flux . n||_E^2``
    on edges with a prescribed flux (Neumann data or a free boundary; zero on Dirichlet
    edges), and whether the facet is such a boundary edge."""
    problem = _problem(solution)
    basis, u = solution.basis, solution.u
    mesh = basis.mesh
    order = _edge_order(basis)
    local = _facet_locals(mesh)
    values = np.zeros(mesh.facets.shape[1])
    neumann = np.zeros(mesh.facets.shape[1], dtype=bool)
    interior = np.flatnonzero(mesh.f2t[1] >= 0)
    if len(interior):
        trace = _edge_trace(basis, u, interior, 0, order, local)
        other = mesh.f2t[1, interior]
        grad_other, _ = _side_gradient(
            basis, u, other, local[1, interior].astype(np.intp), trace.first, trace.s
        )
        flux = problem.flux(mesh, trace.tind, trace.grad)
        jump_flux = flux - problem.flux(mesh, other, grad_other)
        normal = np.broadcast_to(trace.normal[:, :, None], trace.shape)
        jump = _normal_component(jump_flux, normal)
        values[interior] = np.sum(_sq(jump) * trace.dx, axis=1)
    for facets, g, mask in _flux_boundary(problem, mesh):
        facets = np.asarray(facets, dtype=np.int64)
        if len(facets) == 0:
            continue
        tr = _edge_trace(basis, u, facets, 0, order, local)
        flux = problem.flux(mesh, tr.tind, tr.grad)
        normal = np.broadcast_to(tr.normal[:, :, None], tr.shape)
        r = g(tr.x) - _normal_component(flux, normal)
        if mask is not None:  # only the prescribed components (a roller holds the other)
            r = r * np.asarray(mask, dtype=bool)[..., None]
        values[facets] += np.sum(_sq(r) * tr.dx, axis=1)
        neumann[facets] = True
    return values, neumann


def _edge_weight(mesh, weight: np.ndarray) -> np.ndarray:
    """Per facet: the larger energy weight of its two cells (its cell's on the boundary).

    The larger one keeps the jump term robust across coefficient jumps
    (Bernardi and Verfuerth).
    """
    f0, f1 = mesh.f2t
    return np.where(f1 >= 0, np.maximum(weight[f0], weight[np.maximum(f1, 0)]), weight[f0])


def _cell_sizes(mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge lengths ``(4, M)``, areas ``(M,)`` and mean widths along both directions ``(2, M)``."""
    x, y, ex, ey = _edge_vectors(mesh.p, mesh.t)
    lengths = np.sqrt(ex * ex + ey * ey)
    area = 0.5 * np.abs((x[2] - x[0]) * (y[3] - y[1]) - (y[2] - y[0]) * (x[3] - x[1]))
    widths = np.stack([0.5 * (lengths[0] + lengths[2]), 0.5 * (lengths[1] + lengths[3])])
    return lengths, area, widths


def _jump_terms(solution, degree: int, sizes: tuple | None = None) -> np.ndarray:
    """``c_E |K| / |E| / p ||jump||_E^2`` gathered per cell and direction, ``(2, M)``.

    ``|K| / |E|`` is the cell's thickness across edge ``E`` (``h`` on a square):
    the anisotropic scaling of Kunert's estimator, which keeps the long sides of
    flat cells from being overweighted the way ``h_E`` would. ``sizes``:
    :func:`_cell_sizes` of the mesh, from a caller that needs them too.
    """
    mesh = solution.basis.mesh
    values, neumann = _facet_integrals(solution)
    values = values / _edge_weight(mesh, energy_weight(solution))
    lengths, area, _ = _cell_sizes(mesh) if sizes is None else sizes
    factor = np.where(neumann, 1.0, 0.5)[mesh.t2f]  # interior edges are shared by two
    w = factor * values[mesh.t2f] * area / lengths / degree  # (4, M)
    # Jumps across local edges 1 and 3 measure variation along direction 0.
    return np.stack([w[1] + w[3], w[0] + w[2]])


def _residual_terms(solution, degree: int, sizes: tuple | None = None) -> np.ndarray:
    """``h_min^2 / (p^2 w_K) ||f + div flux||_K^2`` per cell, ``(M,)``.

    ``h_min`` (the cell's thickness, its area over its larger mean width) is
    again the anisotropic scaling: the residual of a flat cell is bounded by its
    thickness, not its length, and a sheared cell is thin though both its
    widths are long. ``sizes`` as for :func:`_jump_terms`.
    """
    problem = _problem(solution)
    basis, u = solution.basis, solution.u
    mesh = basis.mesh
    tind = np.arange(mesh.t.shape[1])
    grad, hess = _derivatives(basis, u)
    x = np.asarray(basis.global_coordinates())
    r = problem.residual(mesh, tind, x, grad, hess)
    r2 = np.sum(_sq(np.asarray(r)) * basis.dx, axis=1)
    _, area, widths = _cell_sizes(mesh) if sizes is None else sizes
    thickness = area / widths.max(axis=0)
    return thickness**2 / degree**2 * r2 / energy_weight(solution)


def _split_like(term: np.ndarray, parts: np.ndarray) -> np.ndarray:
    """Share a per-cell term ``(M,)`` over the directions like ``parts`` ``(2, M)`` (half
    and half where both vanish).

    The element residual has no direction of its own; the jumps of the same cell
    tell where the unresolved variation is (for ``u = u(x)`` both the residual
    ``f = -u''`` and the jumps live along x).
    """
    total = parts.sum(axis=0)
    share = np.divide(parts, total, out=np.full_like(parts, 0.5), where=total > 0)
    return share * term


def _element_name(elem) -> str:
    if isinstance(elem, ElementVector):
        return f"ElementVector({type(elem.elem).__name__})"
    return type(elem).__name__


def _check_solution(solution) -> None:
    """The estimators' input, checked in one place: ``solution.u`` is finite with
    one value per DOF of ``solution.basis``, whose element is one the
    estimators support and the one the solution's problem solves with."""
    basis = getattr(solution, "basis", None)
    n = getattr(basis, "N", None)
    u = np.asarray(getattr(solution, "u", None))
    if n is None or u.ndim != 1 or u.shape[0] != n:
        raise InvalidProblemError(
            f"solution.u has shape {u.shape}, expected ({n},): one value per DOF of solution.basis"
        )
    _scalar_name(basis.elem)
    bad = np.flatnonzero(~np.isfinite(u))
    if bad.size:
        raise InvalidProblemError(
            f"solution.u is not finite: DOF {bad[0]} is {u[bad[0]]} ({bad.size} such DOFs)"
        )
    problem = _problem(solution)
    element_of = getattr(problem, "skfem_element", None)
    if callable(element_of):
        expected, got = _element_name(element_of()), _element_name(basis.elem)
        if expected != got:
            raise InvalidProblemError(
                f"solution.basis has {got}, but its problem ({type(problem).__name__}) "
                f"solves with {expected}"
            )


def _degree(basis) -> int:
    return 1 if _scalar_name(basis.elem) == "Q1" else 2


# ---------------------------------------------------------------------------
# Estimators
# ---------------------------------------------------------------------------


def residual_estimator(solution: FESolution) -> Indicators:
    """Residual estimator: element residuals plus flux jumps (module docstring).

    Parameters
    ----------
    solution : solvers.base.FESolution
        A discrete solution: ``problem``, ``basis`` (a scikit-fem ``CellBasis``
        of ``ElementQuad1``, ``ElementQuad2`` or a vector of them, on a
        ``MeshQuad1``) and ``u`` (one value per DOF).
        ``solution.problem`` provides ``flux``, ``residual`` and ``neumann``.

    Returns
    -------
    Indicators
        Per element: ``eta`` (M,) and its split over the two reference
        directions, ``directional`` (2, M).

    Raises
    ------
    InvalidProblemError
        ``u`` of the wrong length or not finite, an element the estimators do
        not support, or one other than the problem's (:func:`_check_solution`).
    """
    _check_solution(solution)
    p = _degree(solution.basis)
    sizes = _cell_sizes(solution.basis.mesh)
    jumps = _jump_terms(solution, p, sizes)
    residual = _residual_terms(solution, p, sizes)
    return _indicators(jumps + _split_like(residual, jumps), "residual")


def kelly_estimator(solution: FESolution) -> Indicators:
    """Kelly estimator: the flux jump (and Neumann residual) terms only.

    The residual estimator without its element residuals: no second
    derivatives, so cheaper, and for Q2 an indicator rather than an estimate
    (module docstring).

    Parameters
    ----------
    solution : solvers.base.FESolution
        As for :func:`residual_estimator`.

    Returns
    -------
    Indicators
        ``eta`` (M,) and ``directional`` (2, M).

    Raises
    ------
    InvalidProblemError
        As :func:`residual_estimator`.
    """
    _check_solution(solution)
    return _indicators(_jump_terms(solution, _degree(solution.basis)), "kelly")


def _recovered_flux(solution) -> tuple[list[np.ndarray], CellBasis]:
    """Area weighted nodal average of the flux, one scalar Lagrange field per entry.

    Returns the DOF vectors of the recovered flux entries and the scalar basis.
    """
    problem = _problem(solution)
    basis, u = solution.basis, solution.u
    mesh = basis.mesh
    scalar_elem = basis.elem.elem if isinstance(basis.elem, ElementVector) else basis.elem
    scalar = basis.split_bases()[0] if isinstance(basis.elem, ElementVector) else basis
    # The flux at each cell's own DOF locations: a basis whose "quadrature" points
    # are the reference DOF locations.
    locs = scalar_elem.doflocs.T
    at_dofs = CellBasis(mesh, basis.elem, quadrature=(locs, np.ones(locs.shape[1])))
    tind = np.arange(mesh.t.shape[1])
    flux = problem.flux(mesh, tind, at_dofs.interpolate(u).grad)  # (..., M, n_local)
    area = basis.dx.sum(axis=1)  # (M,)
    dofs = scalar.element_dofs  # (n_local, M)
    weight = np.bincount(
        dofs.ravel(), weights=np.broadcast_to(area, dofs.shape).ravel(), minlength=scalar.N
    )
    entries = flux.reshape(-1, *flux.shape[-2:])  # (k, M, n_local)
    recovered = []
    for f in entries:
        s = np.bincount(dofs.ravel(), weights=(f.T * area).ravel(), minlength=scalar.N)
        recovered.append(s / weight)
    return recovered, scalar


def zz_estimator(solution: FESolution) -> Indicators:
    """Zienkiewicz-Zhu recovery estimator ``||G - flux(u_h)||_K``.

    The directional split projects the pointwise error ``e = G - flux`` on the
    unit tangents ``a_d`` of the reference directions, ``|e a_d|^2``, and
    rescales both parts so that they sum to ``eta_K^2`` (on skewed cells the
    projections are not orthogonal).

    Parameters
    ----------
    solution : solvers.base.FESolution
        As for :func:`residual_estimator`.
        ``solution.problem`` provides ``flux``.

    Returns
    -------
    Indicators
        ``eta`` (M,) and ``directional`` (2, M).

    Raises
    ------
    InvalidProblemError
        As :func:`residual_estimator`.
    """
    _check_solution(solution)
    problem = _problem(solution)
    basis, u = solution.basis, solution.u
    mesh = basis.mesh
    recovered, scalar = _recovered_flux(solution)
    tind = np.arange(mesh.t.shape[1])
    flux = problem.flux(mesh, tind, basis.interpolate(u).grad)
    g = np.stack([np.asarray(scalar.interpolate(r)) for r in recovered]).reshape(flux.shape)
    e = g - flux
    dx = basis.dx / energy_weight(solution)[:, None]  # the flux error's energy
    eta2 = np.sum(_sq(e) * dx, axis=1)
    jac, _, _ = _bilinear_geometry(mesh.p, mesh.t, basis.X)
    parts = []
    for d in range(2):
        a = jac[:, d] / np.linalg.norm(jac[:, d], axis=0)  # (2, M, q)
        proj = np.einsum("...inq,inq->...nq", e, a)
        parts.append(np.sum(_sq(proj) * dx, axis=1))
    return _indicators(_split_like(eta2, np.stack(parts)), "zz")


ESTIMATORS: dict[str, Callable] = {
    "residual": residual_estimator,
    "kelly": kelly_estimator,
    "zz": zz_estimator,
}
"""Estimators by name."""


def estimate(solution: FESolution, method: str = "residual") -> Indicators:
    """Run the estimator called ``method`` (a key of :data:`ESTIMATORS`).

    Parameters
    ----------
    solution : solvers.base.FESolution
        As for :func:`residual_estimator`.
    method : {"residual", "kelly", "zz"}
        The estimator (module docstring).

    Returns
    -------
    Indicators
        ``eta`` (M,) and ``directional`` (2, M).

    Raises
    ------
    InvalidProblemError
        An unknown ``method``, or an input the estimator refuses (see
        :func:`residual_estimator`).
    """
    if method not in ESTIMATORS:
        raise InvalidProblemError(f"estimator must be one of {sorted(ESTIMATORS)}, got {method!r}")
    return ESTIMATORS[method](solution)


# ---------------------------------------------------------------------------
# Edge quantities
# ---------------------------------------------------------------------------


def edge_flux(solution: FESolution) -> np.ndarray:
    """Integrated normal flux magnitude across every edge, ``int_E |flux . n| ds``.

    For elasticity that is the integrated traction ``int_E |sigma n| ds``, the
    quantity the paper thresholds in its roof example (Figure 12). Interior
    edges average the two sides.

    Parameters
    ----------
    solution : solvers.base.FESolution
        As for :func:`residual_estimator`.
        ``solution.problem`` provides ``flux``.

    Returns
    -------
    (E,) float array
        One value per edge, indexed like ``mesh.facets``; threshold it with
        :func:`fem_adapt.mark.edges_above` for the set S.

    Raises
    ------
    InvalidProblemError
        As :func:`residual_estimator`.
    """
    _check_solution(solution)
    problem = _problem(solution)
    basis, u = solution.basis, solution.u
    mesh = basis.mesh
    order = _edge_order(basis)
    local = _facet_locals(mesh)
    out = np.zeros(mesh.facets.shape[1])
    interior = mesh.f2t[1] >= 0
    everything = np.arange(mesh.facets.shape[1])
    parts = [(everything, 0, np.where(interior, 0.5, 1.0))]
    if interior.any():
        parts.append((np.flatnonzero(interior), 1, 0.5))
    for facets, side, factor in parts:
        tr = _edge_trace(basis, u, facets, side, order, local)
        flux = problem.flux(mesh, tr.tind, tr.grad)
        normal = np.broadcast_to(tr.normal[:, :, None], tr.shape)
        magnitude = np.sqrt(_sq(_normal_component(flux, normal)))
        out[facets] += factor * np.sum(magnitude * tr.dx, axis=1)
    return out
