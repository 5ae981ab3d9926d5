"""Poisson / diffusion: ``-div(kappa grad u) = f`` with Dirichlet and Neumann data.

``kappa`` is piecewise constant (one value per element, see
:data:`solvers.base.Coefficient`); Dirichlet data are imposed by nodal
interpolation at the boundary DOFs; Neumann data ``g = kappa du/dn`` are
integrated on the named boundaries.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from skfem import BilinearForm, CellBasis, LinearForm, MeshQuad1, asm
from skfem.element import Element
from skfem.helpers import dot, grad

from fem_adapt.errors import InvalidProblemError

from .base import (
    Coefficient,
    FESolution,
    Timer,
    add_facet_loads,
    boundary_facets,
    check_linear_solver,
    element_coefficient,
    evaluate_data,
    lagrange_element,
    solve_condensed,
    zero_flux,
)

__all__ = ["Poisson"]

ScalarData = float | Callable[[np.ndarray, np.ndarray], np.ndarray]


@BilinearForm
def _diffusion(u, v, w):
    return w.kappa * dot(grad(u), grad(v))


@LinearForm
def _load(v, w):
    return w.f * v


@dataclass(frozen=True, eq=False)
class Poisson:
    """``-div(kappa grad u) = f`` on a quad mesh with Q1 or Q2 elements.

    Attributes
    ----------
    element : {"Q1", "Q2"}
    kappa : Coefficient
        Piecewise constant diffusion coefficient (positive).
    source : float or callable
        ``f(x, y)``.
    dirichlet : float or callable or None
        ``u = g_D(x, y)`` on the Dirichlet boundary.
    dirichlet_on : tuple of str, optional
        Names of the Dirichlet boundaries (``mesh.boundaries``); None means every
        boundary facet that is not Neumann.
    neumann_data : mapping of str to float or callable
        ``kappa du/dn = g(x, y)`` on each named boundary.
    exact, exact_grad : callable, optional
        Exact solution ``u(x, y)`` and its gradient ``(2, ...)``; with
        ``exact_grad`` :meth:`error` returns the energy error
        ``sqrt(int kappa |grad(u - u_h)|^2)``.
    linear_solver : {"direct", "pardiso", "cg"}
        See :func:`~solvers.base.linear_solve`; ``pardiso`` needs pypardiso.
    """

    element: str = "Q1"
    kappa: Coefficient = 1.0
    source: ScalarData = 0.0
    dirichlet: ScalarData | None = 0.0
    dirichlet_on: tuple[str, ...] | None = None
    neumann_data: Mapping[str, ScalarData] = field(default_factory=dict)
    exact: Callable | None = None
    exact_grad: Callable | None = None
    linear_solver: str = "direct"

    def __post_init__(self):
        lagrange_element(self.element)  # validates the name
        check_linear_solver(self.linear_solver)

    # -- the FEProblem protocol ---------------------------------------------

    def skfem_element(self) -> Element:
        """``ElementQuad1()`` or ``ElementQuad2()``, as ``element`` names it."""
        return lagrange_element(self.element)

    def coefficient(self, mesh: MeshQuad1) -> np.ndarray:
        """``kappa`` per element, ``(M,)``."""
        kappa = element_coefficient(mesh, self.kappa, "kappa")
        if np.any(kappa <= 0):
            raise InvalidProblemError(f"kappa must be > 0, got min {kappa.min():g}")
        return kappa

    def neumann(self, mesh: MeshQuad1) -> list[tuple[np.ndarray, Callable]]:
        """``(facets, g)`` per entry of ``neumann_data``: the named boundary's
        facets and ``g(x) -> kappa du/dn``.

        Raises
        ------
        InvalidProblemError
            A name that is not one of ``mesh.boundaries``.
        """
        out = []
        for name, g in self.neumann_data.items():
            facets = boundary_facets(mesh, (name,), "neumann_data")
            out.append((facets, lambda x, g=g: evaluate_data(g, x, x.shape[1:], "neumann_data")))
        return out

    def flux_boundary(self, mesh: MeshQuad1) -> list[tuple[np.ndarray, Callable, None]]:
        """The Neumann data, and zero flux where ``dirichlet_on`` leaves a boundary free."""
        parts = [(facets, g, None) for facets, g in self.neumann(mesh)]
        if self.dirichlet_on is not None:
            listed = [boundary_facets(mesh, self.dirichlet_on, "dirichlet_on")]
            listed += [facets for facets, _, _ in parts]
            free = np.setdiff1d(boundary_facets(mesh, None, "boundary"), np.concatenate(listed))
            if free.size:
                parts.append((free, zero_flux, None))
        return parts

    def energy_weight(self, mesh: MeshQuad1) -> np.ndarray:
        """``kappa`` per element: ``|kappa grad e|^2 / kappa`` is the energy density."""
        return self.coefficient(mesh)

    def solve(self, mesh: MeshQuad1) -> FESolution:
        """Assemble and solve on ``mesh`` (Dirichlet DOFs condensed out).

        Parameters
        ----------
        mesh : skfem.MeshQuad1

        Returns
        -------
        FESolution
            ``u`` on a ``CellBasis`` of ``element``, the wall time and the DOF counts.

        Raises
        ------
        InvalidProblemError
            Bad data (a non-positive ``kappa``, a boundary name the mesh lacks,
            data of the wrong shape) or no Dirichlet DOF (pure Neumann).
        SolveError
            The linear solve failed or gave non-finite values.
        """
        with Timer() as timer:
            basis = CellBasis(mesh, self.skfem_element())
            nq = basis.X.shape[1]
            kappa = np.repeat(self.coefficient(mesh)[:, None], nq, axis=1)
            a = asm(_diffusion, basis, kappa=kappa)
            xq = np.asarray(basis.global_coordinates())
            b = asm(_load, basis, f=evaluate_data(self.source, xq, xq.shape[1:], "source"))
            b = add_facet_loads(b, mesh, basis.elem, _load, self.neumann(mesh))
            u = np.zeros(basis.N)
            dirichlet = self._dirichlet_dofs(mesh, basis)
            if self.dirichlet is not None and len(dirichlet):
                u[dirichlet] = evaluate_data(
                    self.dirichlet, basis.doflocs[:, dirichlet], (len(dirichlet),), "dirichlet"
                )
            if len(dirichlet):
                solve_condensed(a, b, u, dirichlet, basis, self.linear_solver)
            else:
                raise InvalidProblemError("pure Neumann problems are not supported")
        return FESolution(
            problem=self,
            basis=basis,
            u=u,
            seconds=timer.seconds,
            info={"dofs": int(basis.N), "dirichlet_dofs": int(len(dirichlet))},
        )

    def flux(self, mesh: MeshQuad1, tind: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """``kappa grad u`` on elements ``tind`` (n,), from ``grad`` (2, n, q)."""
        return self.coefficient(mesh)[tind][:, None] * grad

    def residual(
        self,
        mesh: MeshQuad1,
        tind: np.ndarray,
        x: np.ndarray,
        grad: np.ndarray,
        hess: np.ndarray,
    ) -> np.ndarray:
        """``f + div(kappa grad u)`` (n, q) at points ``x`` (2, n, q) of elements
        ``tind`` (n,), from the Hessian ``hess`` (2, 2, n, q)."""
        kappa = self.coefficient(mesh)[tind][:, None]
        f = evaluate_data(self.source, x, x.shape[1:], "source")
        # kappa is constant on each element, so div(kappa grad u) = kappa laplace(u).
        return f + kappa * (hess[0, 0] + hess[1, 1])

    def error(self, solution: FESolution) -> float | None:
        """Energy norm ``sqrt(int kappa |grad(u - u_h)|^2)`` of the error (the H1
        seminorm for ``kappa = 1``), the norm the estimators measure."""
        if self.exact_grad is None:
            return None
        return h1_seminorm_error(solution, self.exact_grad, weight=self.coefficient(solution.mesh))

    # -- helpers ------------------------------------------------------------

    def _dirichlet_dofs(self, mesh: MeshQuad1, basis: CellBasis) -> np.ndarray:
        if self.dirichlet_on is None:
            facets = boundary_facets(mesh, None, "dirichlet")
            neumann = [f for f, _ in self.neumann(mesh)]
            if neumann:
                facets = np.setdiff1d(facets, np.concatenate(neumann))
        else:
            facets = boundary_facets(mesh, self.dirichlet_on, "dirichlet_on")
        return np.asarray(basis.get_dofs(facets).all(), dtype=np.int64)


def h1_seminorm_error(
    solution: FESolution,
    exact_grad: Callable,
    *,
    extra_order: int = 4,
    weight: np.ndarray | None = None,
) -> float:
    """``|u - u_h|_{H^1}`` with a quadrature ``extra_order`` above the basis's; with
    ``weight`` ``(M,)`` per element, ``sqrt(int weight |grad(u - u_h)|^2)``.

    The exact gradient may be singular at a vertex (the L-shape's corner); a
    Gauss rule never samples vertices, and the higher order keeps the
    quadrature error below the discretisation error.
    """
    basis = solution.basis
    inner = getattr(basis.elem, "elem", basis.elem)
    fine = CellBasis(basis.mesh, basis.elem, intorder=2 * inner.maxdeg + extra_order)
    uh = fine.interpolate(solution.u)
    x = np.asarray(fine.global_coordinates())
    g = np.asarray(exact_grad(x[0], x[1]))
    diff = g - uh.grad
    dx = fine.dx if weight is None else fine.dx * np.asarray(weight)[:, None]
    return float(np.sqrt(np.sum(np.sum(diff**2, axis=tuple(range(diff.ndim - 2))) * dx)))
