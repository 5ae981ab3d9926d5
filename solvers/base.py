"""The protocol of the adaptive loop's FE problems, and what they share.

A problem is anything with ``solve(mesh) -> FESolution``; the estimators of
:mod:`fem_adapt.estimate` additionally read the PDE through four methods
(``flux``, ``residual``, ``neumann``, ``error``), so that one estimator serves
every problem. Meshes are ``skfem.MeshQuad1``; elements are Lagrange Q1 or Q2
(``ElementQuad1``, ``ElementQuad2``), vector valued through ``ElementVector``.

Array layout (scikit-fem): points ``(2, N)``, cells ``(4, M)``; fields at
quadrature points ``(..., n, q)`` for ``n`` elements or facets and ``q`` points;
a scalar gradient is ``(2, n, q)``, a vector gradient ``(2, 2, n, q)`` with
``grad[i, j] = d u_i / d x_j``.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from scipy.sparse import csr_matrix, triu
from scipy.sparse.linalg import splu
from skfem import (
    CellBasis,
    ElementQuad1,
    ElementQuad2,
    ElementVector,
    FacetBasis,
    MeshQuad1,
    asm,
    condense,
)
from skfem.element import Element

from fem_adapt.errors import FemAdaptError, InvalidProblemError

__all__ = [
    "ELEMENTS",
    "LINEAR_SOLVERS",
    "Coefficient",
    "FEProblem",
    "FESolution",
    "SolveError",
    "boundary_facets",
    "element_coefficient",
    "element_degree",
    "check_linear_solver",
    "lagrange_element",
    "linear_solve",
    "n_dofs",
]

log = logging.getLogger(__name__)

ELEMENTS = ("Q1", "Q2")
"""Element names every problem accepts."""

LINEAR_SOLVERS = ("direct", "pardiso", "cg")
"""The ``linear_solver`` names every problem accepts (:func:`linear_solve`)."""

_PARDISO_HINT = "pip install 'fem-adapt[pardiso]' (pypardiso, which brings Intel MKL)"

Coefficient = float | Callable[[np.ndarray, np.ndarray], np.ndarray] | Mapping[str, float]
"""A piecewise constant coefficient: a number, ``f(x, y)`` evaluated at element
centres, or ``{subdomain name: value}`` (elements in no named subdomain get the
value of the key ``"default"``, else an error)."""


class SolveError(FemAdaptError, RuntimeError):
    """The linear solve failed or produced non-finite values."""


@dataclass(frozen=True, eq=False)
class FESolution:
    """A discrete solution with the basis it lives in.

    Attributes
    ----------
    problem : FEProblem
        The problem that produced it (estimators read the PDE data from it).
    basis : skfem.CellBasis
        The basis of ``u``; ``basis.mesh`` is the mesh that was solved on.
    u : (N,) float array
        Degrees of freedom, ``N = basis.N``.
    seconds : float
        Wall time of assembly plus solve.
    info : dict
        Problem specific details (matrix size, solver name, ...).
    """

    problem: Any
    basis: CellBasis
    u: np.ndarray
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def mesh(self) -> MeshQuad1:
        return self.basis.mesh

    @property
    def n_dofs(self) -> int:
        return int(self.basis.N)

    @property
    def n_elements(self) -> int:
        return int(self.basis.mesh.t.shape[1])


@runtime_checkable
class FEProblem(Protocol):
    """What the adaptive loop and the estimators need from an FE problem."""

    element: str

    def solve(self, mesh: MeshQuad1) -> FESolution:
        """Assemble and solve on ``mesh``."""

    def skfem_element(self) -> Element:
        """The scikit-fem element of the solution (scalar or ``ElementVector``)."""

    def flux(self, mesh: MeshQuad1, tind: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """Flux (``kappa grad u``) or stress of a gradient ``grad`` on elements ``tind``.

        ``tind`` has shape ``(n,)``; ``grad`` ``(2, n, q)`` or ``(2, 2, n, q)``;
        the result has the shape of ``grad``.
        """

    def residual(
        self, mesh: MeshQuad1, tind: np.ndarray, x: np.ndarray, grad: np.ndarray, hess: np.ndarray
    ) -> np.ndarray:
        """Strong residual ``f + div(flux)`` inside the elements, ``(n, q)`` or ``(2, n, q)``.

        ``x`` is ``(2, n, q)``; ``hess`` ``(2, 2, n, q)`` (scalar) or ``(2, 2, 2, n, q)``
        (``hess[c]`` the Hessian of component ``c``).
        """

    def neumann(self, mesh: MeshQuad1) -> list[tuple[np.ndarray, Callable]]:
        """Neumann parts of the boundary as ``(facets, g)``, ``g(x) -> flux . n`` data."""

    # Optional, read by the estimators when present:
    #
    # def flux_boundary(self, mesh) -> list[tuple[np.ndarray, Callable, np.ndarray | None]]:
    #     Every part of the boundary where ``flux . n`` is prescribed: the Neumann
    #     data and the free (natural, zero flux) boundary, as ``(facets, g, mask)``
    #     with ``mask`` None (every component) or a ``(k, len(facets))`` bool
    #     array of the prescribed components (a roller prescribes one). Without
    #     it the estimators take ``neumann`` and treat the rest as Dirichlet.
    #
    # def energy_weight(self, mesh) -> np.ndarray:
    #     ``(M,)`` positive: the coefficient by which a squared flux divided gives
    #     energy (``kappa`` for diffusion, ``E`` for elasticity). The estimators
    #     divide by it, so that they measure the energy norm whatever the
    #     coefficient's jumps or units. Without it, 1.

    def error(self, solution: FESolution) -> float | None:
        """Energy error against the exact solution, or None when it is unknown."""


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def lagrange_element(name: str, *, vector: bool = False) -> Element:
    """The scikit-fem element called ``name`` ("Q1" or "Q2")."""
    if name not in ELEMENTS:
        raise InvalidProblemError(f"element must be one of {ELEMENTS}, got {name!r}")
    elem = ElementQuad1() if name == "Q1" else ElementQuad2()
    return ElementVector(elem) if vector else elem


def element_degree(name: str) -> int:
    """Polynomial degree of a named element."""
    if name not in ELEMENTS:
        raise InvalidProblemError(f"element must be one of {ELEMENTS}, got {name!r}")
    return ELEMENTS.index(name) + 1


def n_dofs(mesh: MeshQuad1, element: Element) -> int:
    """Number of DOFs of ``element`` on ``mesh`` without building a basis."""
    scalar = element.elem if isinstance(element, ElementVector) else element
    dim = 2 if isinstance(element, ElementVector) else 1
    n = (
        scalar.nodal_dofs * mesh.p.shape[1]
        + scalar.facet_dofs * mesh.facets.shape[1]
        + scalar.interior_dofs * mesh.t.shape[1]
    )
    return int(dim * n)


def element_coefficient(mesh: MeshQuad1, value: Coefficient, name: str) -> np.ndarray:
    """Evaluate a piecewise constant coefficient, one value per element, shape ``(M,)``."""
    m = mesh.t.shape[1]
    if isinstance(value, Mapping):
        out = np.full(m, np.nan)
        subdomains = mesh.subdomains or {}
        for key, v in value.items():
            if key == "default":
                continue
            if key not in subdomains:
                raise InvalidProblemError(
                    f"{name}: unknown subdomain {key!r}; the mesh has {sorted(subdomains)}"
                )
            out[np.asarray(subdomains[key], dtype=np.int64)] = float(v)
        missing = np.isnan(out)
        if missing.any():
            if "default" not in value:
                raise InvalidProblemError(
                    f"{name}: {int(missing.sum())} elements lie in no listed subdomain and "
                    "no 'default' value is given"
                )
            out[missing] = float(value["default"])
        return out
    if callable(value):
        centre = mesh.p[:, mesh.t].mean(axis=1)
        out = np.asarray(value(centre[0], centre[1]), dtype=np.float64)
        if out.ndim > 1 or out.size not in (1, m):
            raise InvalidProblemError(
                f"{name}(x, y) must give one value per element, shape ({m},) (or a number), "
                f"got shape {out.shape}"
            )
        out = np.broadcast_to(out, (m,)).copy()
    else:
        out = np.full(m, float(value))
    if not np.all(np.isfinite(out)):
        raise InvalidProblemError(f"{name} is not finite on {int((~np.isfinite(out)).sum())} cells")
    return out


def boundary_facets(mesh: MeshQuad1, names, what: str) -> np.ndarray:
    """Facet ids of the named boundaries (sorted, unique); ``None`` means all boundary facets."""
    if names is None:
        return np.asarray(mesh.boundary_facets(), dtype=np.int64)
    named = mesh.boundaries or {}
    parts = []
    for name in names:
        if name not in named:
            raise InvalidProblemError(
                f"{what}: unknown boundary {name!r}; the mesh has {sorted(named) or 'none'}"
            )
        parts.append(np.asarray(named[name], dtype=np.int64))
    if not parts:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.concatenate(parts))


def zero_flux(x: np.ndarray) -> np.ndarray:
    """The data of a free boundary, scalar: ``flux . n = 0`` at points ``x`` ``(2, n, q)``."""
    return np.zeros(x.shape[1:])


def zero_traction(x: np.ndarray) -> np.ndarray:
    """The data of a free boundary, vector: ``sigma n = 0`` at points ``x`` ``(2, n, q)``."""
    return np.zeros(x.shape)


def evaluate_data(g, x: np.ndarray, shape: tuple[int, ...], name: str = "data") -> np.ndarray:
    """Evaluate data ``g`` (a number, a tuple of numbers or ``g(x, y)``) on points ``x``.

    The value must broadcast to ``shape``; else an :class:`InvalidProblemError`
    names ``name`` with the shapes expected and got.
    """
    if callable(g):
        value = np.asarray(g(x[0], x[1]), dtype=np.float64)
    else:
        value = np.asarray(g, dtype=np.float64)
        if value.ndim == 1:  # a constant vector: one entry per component
            value = value.reshape((-1,) + (1,) * (x.ndim - 1))
    try:
        return np.broadcast_to(value, shape)
    except ValueError:
        what = f"{name}(x, y)" if callable(g) else name
        raise InvalidProblemError(
            f"{what} must give values of shape {tuple(shape)} on points of shape "
            f"{tuple(x.shape)}, got shape {value.shape}"
        ) from None


def check_linear_solver(name: str) -> None:
    """Refuse a ``linear_solver`` that is not one of :data:`LINEAR_SOLVERS`, or
    ``"pardiso"`` without pypardiso installed (before any round is solved).

    Raises
    ------
    InvalidProblemError
    """
    if name not in LINEAR_SOLVERS:
        raise InvalidProblemError(
            f"linear_solver must be one of {', '.join(LINEAR_SOLVERS)}, got {name!r}"
        )
    if name == "pardiso":
        _pypardiso()


def _pypardiso():
    try:
        import pypardiso
    except ImportError as e:
        raise InvalidProblemError(
            f"linear_solver 'pardiso' needs pypardiso, which is not installed ({e}): "
            + _PARDISO_HINT
        ) from None
    return pypardiso


@functools.cache
def _pardiso_solver():
    """One PARDISO handle for the process: making one looks for MKL's library
    with ``ctypes.util.find_library``, which runs ``ldconfig`` (0.2 to 0.3 s,
    more than the solve of a 3e4-DOF system)."""
    return _pypardiso().PyPardisoSolver(mtype=2)


def _pardiso_solve(a: csr_matrix, b: np.ndarray) -> np.ndarray:
    """``a x = b`` by MKL PARDISO as a real symmetric positive definite matrix
    (``mtype=2``, which reads the upper triangle), with PARDISO's own ordering."""
    from pypardiso.pardiso_wrapper import PyPardisoError

    solver = _pardiso_solver()
    upper = triu(a, format="csr")  # (pypardiso sorts its indices if need be)
    try:
        return solver.solve(upper, np.asarray(b, dtype=np.float64))
    # PyPardisoError -4: a zero pivot (not positive definite); ValueError: an empty row.
    except (PyPardisoError, ValueError) as e:
        raise SolveError(
            f"PARDISO failed on a system of size {a.shape[0]} (symmetric positive "
            f"definite mode): {e}"
        ) from None
    finally:
        # Its factors (and internal state) go; the handle stays for the next system.
        solver.free_memory(everything=True)


def linear_solve(
    a: csr_matrix, b: np.ndarray, method: str = "direct", *, points: np.ndarray | None = None
) -> np.ndarray:
    """Solve ``a x = b`` (symmetric positive definite after condensation).

    ``direct`` is SuperLU in symmetric mode: minimum degree ordering of
    ``A^T + A`` and diagonal pivots. Without symmetric mode SuperLU pivots off
    the diagonal and destroys the ordering (30x slower on adapted meshes); the
    default COLAMD ordering ignores the symmetry. ``pardiso`` is Intel MKL's
    PARDISO (through pypardiso, an optional dependency) in its symmetric
    positive definite mode: a supernodal Cholesky with nested dissection, on
    every core. On the adaptive L-shape's systems, on two cores, it took 3.6 s
    against SuperLU's 9.6 s at 4.8e5 Q1 DOFs, 6.6 against 26.9 s at 7.9e5, and
    9.1 against 17.3 s at 8e5 Q2 DOFs; 1.0 to 1.5 times less below 1e5 DOFs
    (``bench/RESULTS_linear.md``).
    ``cg`` is conjugate gradients with a Jacobi preconditioner.

    ``points`` (2, N), the DOF locations, renumber the unknowns lexicographically
    before the factorization. Minimum degree breaks its many ties by index, and
    refinement appends new vertices at the end: on adapted meshes that numbering
    made the factorization 5x (at 1.7e5 DOFs) to 100x (at 5e5) slower and denser
    than on the same mesh renumbered in space.

    Parameters
    ----------
    a : (n, n) sparse matrix
    b : (n,) float array
    method : {"direct", "pardiso", "cg"}
    points : (2, n) float array, optional
        The unknowns' locations, for the renumbering (``direct`` only).

    Returns
    -------
    (n,) float array

    Raises
    ------
    SolveError
        A singular factorization, cg without convergence, or non-finite values.
    InvalidProblemError
        An unknown ``method``, or ``pardiso`` without pypardiso.
    """
    check_linear_solver(method)
    perm = None
    if points is not None and method == "direct":
        points = np.asarray(points)
        perm = np.lexsort((points[1], points[0]))
        a = a[perm][:, perm]
        b = np.asarray(b)[perm]
    if method == "direct":
        try:
            lu = splu(
                a.tocsc(),
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        except RuntimeError as e:  # SuperLU: "Factor is exactly singular"
            raise SolveError(
                f"the direct solver failed on a system of size {a.shape[0]}: {e}"
            ) from e
        x = lu.solve(np.asarray(b, dtype=np.float64))
    elif method == "pardiso":
        x = _pardiso_solve(a, b)
    else:  # cg
        from scipy.sparse import diags
        from scipy.sparse.linalg import cg

        d = a.diagonal()
        x, info = cg(a, b, rtol=1e-12, maxiter=20 * a.shape[0], M=diags(1.0 / d))
        if info != 0:
            raise SolveError(f"cg did not converge ({info} iterations)")

    x = np.asarray(x, dtype=np.float64)
    if perm is not None:
        out = np.empty_like(x)
        out[perm] = x
        x = out
    if not np.all(np.isfinite(x)):
        raise SolveError(
            f"the linear solve returned {int((~np.isfinite(x)).sum())} non-finite values "
            f"(singular or badly scaled system of size {a.shape[0]})"
        )
    return x


def add_facet_loads(b: np.ndarray, mesh: MeshQuad1, elem: Element, form, loads) -> np.ndarray:
    """``b`` plus ``form`` assembled on every ``(facets, g)`` of ``loads`` with ``f = g(x)``."""
    for facets, g in loads:
        if len(facets):
            fb = FacetBasis(mesh, elem, facets=facets)
            b = b + asm(form, fb, f=g(np.asarray(fb.global_coordinates())))
    return b


def solve_condensed(
    a: csr_matrix, b: np.ndarray, u: np.ndarray, fixed: np.ndarray, basis, method: str
) -> None:
    """Solve for the free DOFs of ``u`` in place; the ``fixed`` ones keep their values."""
    a_i, b_i, _, interior = condense(a, b, x=u, D=fixed)
    u[interior] = linear_solve(a_i, b_i, method, points=basis.doflocs[:, interior])


class Timer:
    """Wall time of a block: ``with Timer() as t: ...; t.seconds``."""

    def __enter__(self) -> Timer:
        self._start = time.perf_counter()
        self.seconds = 0.0
        return self

    def __exit__(self, *exc) -> None:
        self.seconds = time.perf_counter() - self._start
