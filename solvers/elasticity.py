"""Plane linear elasticity: ``-div sigma(u) = f``, plane stress or plane strain.

``sigma = 2 mu eps(u) + lam tr(eps(u)) I`` with Lame parameters from Young's
modulus ``E`` (piecewise constant) and Poisson's ratio ``nu``. In scikit-fem 12
``plane_stress(E, nu)`` already returns the (plane stress) Lame parameters and
``lame_parameters(E, nu)`` the 3D ones, which are the plane strain ones; the two
must not be chained.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from skfem import BilinearForm, CellBasis, LinearForm, MeshQuad1, asm
from skfem.element import Element
from skfem.helpers import ddot, dot, sym_grad, trace
from skfem.models.elasticity import lame_parameters, plane_stress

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
    zero_traction,
)

__all__ = ["Elasticity", "lame"]

VectorData = tuple[float, float] | Callable[[np.ndarray, np.ndarray], np.ndarray]
Support = str | tuple


@BilinearForm
def _stiffness(u, v, w):
    eu, ev = sym_grad(u), sym_grad(v)
    return 2.0 * w.mu * ddot(eu, ev) + w.lam * trace(eu) * trace(ev)


@LinearForm
def _load(v, w):
    return dot(w.f, v)


def lame(e: np.ndarray | float, nu: float, plane: str) -> tuple[np.ndarray, np.ndarray]:
    """Lame parameters ``(lam, mu)`` of a plane problem.

    Parameters
    ----------
    e : float or (M,) float array
        Young's modulus.
    nu : float
        Poisson's ratio.
    plane : {"stress", "strain"}
        Plane stress uses scikit-fem's ``plane_stress(E, nu)``, which already
        returns Lame parameters (passing them on to ``lame_parameters`` would
        be wrong); plane strain uses ``lame_parameters(E, nu)``.

    Returns
    -------
    lam, mu : float or (M,) float array

    Raises
    ------
    InvalidProblemError
        An unknown ``plane``.
    """
    if plane == "stress":
        return plane_stress(e, nu)
    if plane == "strain":
        return lame_parameters(e, nu)
    raise InvalidProblemError(f"plane must be 'stress' or 'strain', got {plane!r}")


@dataclass(frozen=True, eq=False)
class Elasticity:
    """Plane linear elasticity with Q1 or Q2 vector elements.

    Attributes
    ----------
    element : {"Q1", "Q2"}
    E : Coefficient
        Young's modulus, piecewise constant.
    nu : float
        Poisson's ratio, ``-1 < nu < 0.5``.
    plane : {"stress", "strain"}
    body_force : (fx, fy) or callable
        ``f(x, y) -> (2, ...)``.
    supports : mapping of str to support
        Per named boundary: ``"fixed"`` (both components zero), ``"x"`` or ``"y"``
        (that component zero: a roller), or ``(gx, gy)`` with each entry None
        (free), a number or ``g(x, y)``.
    traction : mapping of str to (tx, ty) or callable
        ``sigma n = t(x, y)`` on each named boundary.
    exact, exact_grad : callable, optional
        Exact displacement ``(2, ...)`` and gradient ``(2, 2, ...)``.
    linear_solver : {"direct", "pardiso", "cg"}
        See :func:`~solvers.base.linear_solve`; ``pardiso`` needs pypardiso.
    """

    element: str = "Q1"
    E: Coefficient = 1.0
    nu: float = 0.3
    plane: str = "strain"
    body_force: VectorData = (0.0, 0.0)
    supports: Mapping[str, Support] = field(default_factory=dict)
    traction: Mapping[str, VectorData] = field(default_factory=dict)
    exact: Callable | None = None
    exact_grad: Callable | None = None
    linear_solver: str = "direct"

    def __post_init__(self):
        lagrange_element(self.element)
        check_linear_solver(self.linear_solver)
        if not -1.0 < self.nu < 0.5:
            raise InvalidProblemError(f"nu must lie in (-1, 0.5), got {self.nu}")
        lame(1.0, self.nu, self.plane)
        if not self.supports:
            raise InvalidProblemError("supports must name at least one boundary")

    def skfem_element(self) -> Element:
        """``ElementVector`` of ``ElementQuad1()`` or ``ElementQuad2()``."""
        return lagrange_element(self.element, vector=True)

    def parameters(self, mesh: MeshQuad1) -> tuple[np.ndarray, np.ndarray]:
        """``(lam, mu)`` per element, each ``(M,)``, from ``E``, ``nu`` and ``plane``.

        Raises
        ------
        InvalidProblemError
            A non-positive ``E`` (or one of the wrong shape, see
            :data:`solvers.base.Coefficient`).
        """
        e = element_coefficient(mesh, self.E, "E")
        if np.any(e <= 0):
            raise InvalidProblemError(f"E must be > 0, got min {e.min():g}")
        return lame(e, self.nu, self.plane)

    def neumann(self, mesh: MeshQuad1) -> list[tuple[np.ndarray, Callable]]:
        """``(facets, g)`` per entry of ``traction``: the named boundary's facets and
        ``g(x) -> sigma n`` (2, ...).

        Raises
        ------
        InvalidProblemError
            A name that is not one of ``mesh.boundaries``.
        """
        out = []
        for name, g in self.traction.items():
            facets = boundary_facets(mesh, (name,), "traction")
            out.append((facets, lambda x, g=g: evaluate_data(g, x, x.shape, "traction")))
        return out

    def solve(self, mesh: MeshQuad1) -> FESolution:
        """Assemble and solve on ``mesh`` (supported DOFs condensed out).

        Parameters
        ----------
        mesh : skfem.MeshQuad1

        Returns
        -------
        FESolution
            ``u`` (DOFs interleaved as scikit-fem numbers vector fields) on a
            ``CellBasis`` of ``ElementVector``, the wall time and the DOF counts.

        Raises
        ------
        InvalidProblemError
            Bad data (a non-positive ``E``, a boundary name the mesh lacks, data
            of the wrong shape) or supports that fix no DOF.
        SolveError
            The linear solve failed or gave non-finite values.
        """
        with Timer() as timer:
            basis = CellBasis(mesh, self.skfem_element())
            nq = basis.X.shape[1]
            lam, mu = self.parameters(mesh)
            a = asm(
                _stiffness,
                basis,
                lam=np.repeat(lam[:, None], nq, axis=1),
                mu=np.repeat(mu[:, None], nq, axis=1),
            )
            xq = np.asarray(basis.global_coordinates())
            b = asm(_load, basis, f=evaluate_data(self.body_force, xq, xq.shape, "body_force"))
            b = add_facet_loads(b, mesh, basis.elem, _load, self.neumann(mesh))
            u = np.zeros(basis.N)
            fixed = self._supports(mesh, basis, u)
            solve_condensed(a, b, u, fixed, basis, self.linear_solver)
        return FESolution(
            problem=self,
            basis=basis,
            u=u,
            seconds=timer.seconds,
            info={"dofs": int(basis.N), "fixed_dofs": int(len(fixed))},
        )

    def _support_values(self, name: str, spec: Support) -> tuple:
        """``(gx, gy)`` of a support, None for a free component."""
        if isinstance(spec, str):
            values = {"fixed": (0.0, 0.0), "x": (0.0, None), "y": (None, 0.0)}.get(spec)
            if values is None:
                raise InvalidProblemError(
                    f"supports[{name!r}] must be 'fixed', 'x', 'y' or (gx, gy), got {spec!r}"
                )
            return values
        values = tuple(spec)
        if len(values) != 2:
            raise InvalidProblemError(f"supports[{name!r}] must have two entries")
        return values

    def flux_boundary(self, mesh: MeshQuad1) -> list[tuple[np.ndarray, Callable, np.ndarray]]:
        """Where ``sigma n`` is prescribed: the tractions, and zero wherever no support
        holds a component (free edges, and the free component of a roller)."""
        fixed = np.zeros((2, mesh.facets.shape[1]), dtype=bool)
        for name, spec in self.supports.items():
            facets = boundary_facets(mesh, (name,), "supports")
            for c, g in enumerate(self._support_values(name, spec)):
                fixed[c, facets] |= g is not None
        parts = []
        loaded = np.zeros(mesh.facets.shape[1], dtype=bool)
        for facets, g in self.neumann(mesh):
            loaded[facets] = True
            parts.append((facets, g, ~fixed[:, facets]))
        boundary = np.zeros(mesh.facets.shape[1], dtype=bool)
        boundary[boundary_facets(mesh, None, "boundary")] = True
        free = np.flatnonzero(boundary & ~loaded & ~fixed.all(axis=0))
        if free.size:
            parts.append((free, zero_traction, ~fixed[:, free]))
        return parts

    def energy_weight(self, mesh: MeshQuad1) -> np.ndarray:
        """Young's modulus per element: ``|sigma(e)|^2 / E`` scales like the energy density."""
        return element_coefficient(mesh, self.E, "E")

    def _supports(self, mesh: MeshQuad1, basis: CellBasis, u: np.ndarray) -> np.ndarray:
        """Fixed DOFs of all supports; writes their prescribed values into ``u``."""
        fixed = []
        for name, spec in self.supports.items():
            facets = boundary_facets(mesh, (name,), "supports")
            values = self._support_values(name, spec)
            dofs = basis.get_dofs(facets)
            for c, g in enumerate(values):
                if g is None:
                    continue
                ids = np.asarray(dofs.all(f"u^{c + 1}"), dtype=np.int64)
                u[ids] = evaluate_data(g, basis.doflocs[:, ids], (len(ids),), "supports")
                fixed.append(ids)
        if not fixed:
            raise InvalidProblemError("the supports fix no degree of freedom")
        return np.unique(np.concatenate(fixed))

    def stress(self, mesh: MeshQuad1, tind: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """``sigma`` of a displacement gradient ``(2, 2, n, q)`` on elements ``tind``."""
        lam, mu = self.parameters(mesh)
        lam, mu = lam[tind][:, None], mu[tind][:, None]
        eps = 0.5 * (grad + grad.transpose(1, 0, 2, 3))
        sigma = 2.0 * mu * eps
        tr = eps[0, 0] + eps[1, 1]
        sigma[0, 0] += lam * tr
        sigma[1, 1] += lam * tr
        return sigma

    flux = stress

    def residual(
        self,
        mesh: MeshQuad1,
        tind: np.ndarray,
        x: np.ndarray,
        grad: np.ndarray,
        hess: np.ndarray,
    ) -> np.ndarray:
        """``f + div(sigma(u))`` (2, n, q) at points ``x`` (2, n, q) of elements
        ``tind`` (n,), from the components' Hessians ``hess`` (2, 2, 2, n, q)."""
        lam, mu = self.parameters(mesh)
        lam, mu = lam[tind][:, None], mu[tind][:, None]
        f = evaluate_data(self.body_force, x, x.shape, "body_force")
        # div sigma_i = mu laplace(u_i) + (lam + mu) d_i div(u), Lame constant per element.
        lap = hess[:, 0, 0] + hess[:, 1, 1]  # (2, n, q)
        grad_div = hess[0, 0] + hess[1, 1]  # row i: d_i d_0 u_0 + d_i d_1 u_1
        return f + mu * lap + (lam + mu) * grad_div

    def error(self, solution: FESolution) -> float | None:
        """Energy norm ``sqrt(int sigma(e) : eps(e))`` of the error ``e = u - u_h``."""
        if self.exact_grad is None:
            return None
        basis = solution.basis
        fine = CellBasis(basis.mesh, basis.elem, intorder=2 * basis.elem.elem.maxdeg + 4)
        uh = fine.interpolate(solution.u)
        x = np.asarray(fine.global_coordinates())
        diff = np.asarray(self.exact_grad(x[0], x[1])) - uh.grad
        tind = np.arange(basis.mesh.t.shape[1])
        sigma = self.stress(basis.mesh, tind, diff)
        eps = 0.5 * (diff + diff.transpose(1, 0, 2, 3))
        return float(np.sqrt(np.sum(np.einsum("ijnq,ijnq->nq", sigma, eps) * fine.dx)))
