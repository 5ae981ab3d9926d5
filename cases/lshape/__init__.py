"""Poisson on the L-shaped domain with the corner singularity.

Domain ``(-1, 1)^2`` minus the quadrant ``[0, 1)^2``; ``-laplace(u) = 0`` with
Dirichlet data from the exact solution ``u = r^(2/3) sin(2 phi / 3)``, where
``phi`` is the angle measured from the edge ``x = 0, y > 0`` into the domain
(counter-clockwise), so ``phi`` runs over ``[0, 3 pi / 2]`` and ``u`` vanishes
on both edges at the re-entrant corner. ``grad u ~ r^(-1/3)``: u is in
``H^(1 + 2/3 - eps)`` only, so uniform Q1 converges like ``DOFs^(-1/3)`` in the
energy norm and adaptive Q1 / Q2 recover ``DOFs^(-1/2)`` / ``DOFs^(-1)``.

``make_case(element)`` returns a :class:`fem_adapt.adapt.Case`; ``fem-adapt run
lshape`` runs it.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import quad
from skfem import MeshQuad1

from fem_adapt.adapt import Case
from solvers.poisson import Poisson

__all__ = ["ALPHA", "ENERGY_NORM", "exact", "exact_grad", "lshape_mesh", "make_case"]

ALPHA = 2.0 / 3.0


def _phi(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Angle from the positive y axis, counter-clockwise, in ``[0, 2 pi)``."""
    return np.mod(np.arctan2(y, x) - 0.5 * np.pi, 2 * np.pi)


def exact(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``u = r^(2/3) sin(2 phi / 3)``."""
    r = np.hypot(x, y)
    return r**ALPHA * np.sin(ALPHA * _phi(x, y))


def exact_grad(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``grad u = (2/3) r^(-1/3) (sin(a phi) e_r + cos(a phi) e_phi)``, shape ``(2, ...)``."""
    r = np.hypot(x, y)
    theta = np.arctan2(y, x)
    phi = _phi(x, y)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = ALPHA * r ** (ALPHA - 1)
    s, c = np.sin(ALPHA * phi), np.cos(ALPHA * phi)
    # e_r = (cos t, sin t), e_phi = (-sin t, cos t): phi grows with theta.
    gx = scale * (s * np.cos(theta) - c * np.sin(theta))
    gy = scale * (s * np.sin(theta) + c * np.cos(theta))
    return np.stack([gx, gy])


def _energy_norm() -> float:
    """``|u|_{H^1}``: ``|grad u|^2 = (4/9) r^(-2/3)`` over three unit squares at the corner.

    On ``[0, 1]^2`` in polar coordinates, ``int r^(-2/3) = 2 int_0^(pi/4) (3/4)
    cos(t)^(-4/3) dt``.
    """
    square = 2.0 * quad(lambda t: 0.75 * math.cos(t) ** (-4.0 / 3.0), 0.0, math.pi / 4)[0]
    return math.sqrt(3.0 * (4.0 / 9.0) * square)


ENERGY_NORM = _energy_norm()
"""``|u|_{H^1(Omega)}`` of the exact solution."""


def lshape_mesh(n: int = 2) -> MeshQuad1:
    """The L-shape as three unit squares of ``n x n`` quads each, counter-clockwise.

    The re-entrant corner ``(0, 0)`` is a vertex; the boundary is tagged as
    ``"dirichlet"``.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    s = np.linspace(-1.0, 1.0, 2 * n + 1)
    x, y = np.meshgrid(s, s, indexing="ij")  # vertex (i, j) at (s_i, s_j)
    idx = np.arange(x.size).reshape(x.shape)
    i, j = np.meshgrid(np.arange(2 * n), np.arange(2 * n), indexing="ij")
    keep = ~((i >= n) & (j >= n))  # drop the cells of the quadrant x > 0, y > 0
    i, j = i[keep], j[keep]
    t = np.vstack([idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]])
    used = np.unique(t)
    remap = np.full(x.size, -1)
    remap[used] = np.arange(used.size)
    p = np.vstack([x.ravel()[used], y.ravel()[used]])
    mesh = MeshQuad1(p, remap[t])
    return MeshQuad1(p, remap[t], _boundaries={"dirichlet": mesh.boundary_facets()})


def make_case(element: str = "Q1", *, n: int = 2, linear_solver: str = "direct") -> Case:
    """The L-shape case with Q1 or Q2 elements on :func:`lshape_mesh` ``(n)``.

    Parameters
    ----------
    element : {"Q1", "Q2"}
    n : int
        The initial mesh's refinement level (:func:`lshape_mesh`).
    linear_solver : {"direct", "pardiso", "cg"}
        See :func:`solvers.base.linear_solve`.

    Returns
    -------
    fem_adapt.adapt.Case
        The problem, its initial mesh and the exact solution's energy norm
        (for relative errors), for :func:`fem_adapt.adapt.adapt`.
    """
    problem = Poisson(
        element=element,
        kappa=1.0,
        source=0.0,
        dirichlet=exact,
        exact=exact,
        exact_grad=exact_grad,
        linear_solver=linear_solver,
    )
    return Case(
        name="lshape",
        problem=problem,
        mesh=lshape_mesh(n),
        exact_norm=ENERGY_NORM,
        description="Poisson on the L-shape, u = r^(2/3) sin(2 phi / 3)",
    )
