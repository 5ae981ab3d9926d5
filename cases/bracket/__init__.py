"""Plane-stress L-bracket: linear elasticity with a re-entrant corner, no exact solution.

The L-shaped panel ``(-1, 1)^2`` minus the quadrant ``[0, 1)^2`` (the mesh of
:func:`cases.lshape.lshape_mesh`), clamped along its top edge ``y = 1,
-1 < x < 0`` and pulled down along its right edge ``x = 1, -1 < y < 0`` by a
uniform traction ``(0, -1)``; the rest of the boundary is free. Young's modulus
1, Poisson's ratio 0.3, plane stress (units of your choosing: displacements
scale with ``1 / E``).

The stress is singular at the re-entrant corner ``(0, 0)`` (``sigma ~ r^(l - 1)``
with ``l = 0.5445`` for a 270 degree free corner) and, more weakly, where the
clamped edge ends. Uniform refinement converges like ``DOFs^(-l / 2)`` in the
energy norm, up to pre-asymptotic effects; adaptive Q1 recovers ``DOFs^(-1/2)``.
No exact solution is known, so the history's ``error`` column stays empty and the
estimate stands in for it.

``make_case(element)`` returns a :class:`fem_adapt.adapt.Case`; ``fem-adapt run
bracket`` runs it.
"""

from __future__ import annotations

import numpy as np
from skfem import MeshQuad1

from cases.lshape import lshape_mesh
from fem_adapt.adapt import Case
from solvers.elasticity import Elasticity

__all__ = ["LOAD", "bracket_mesh", "make_case"]

LOAD = (0.0, -1.0)
"""Traction on the loaded edge ``x = 1``: its resultant is ``(0, -1)`` (the edge has length 1)."""


def bracket_mesh(n: int = 2) -> MeshQuad1:
    """The L-shape of :func:`cases.lshape.lshape_mesh` ``(n)`` with the boundaries
    ``"clamped"`` (``y = 1``) and ``"loaded"`` (``x = 1``) named."""
    mesh = lshape_mesh(n)
    facets = mesh.boundary_facets()
    mid = mesh.p[:, mesh.facets[:, facets]].mean(axis=1)
    return MeshQuad1(
        mesh.p,
        mesh.t,
        _boundaries={
            "clamped": facets[np.isclose(mid[1], 1.0)],
            "loaded": facets[np.isclose(mid[0], 1.0)],
        },
    )


def make_case(element: str = "Q1", *, n: int = 2, linear_solver: str = "direct") -> Case:
    """The bracket with Q1 or Q2 vector elements on :func:`bracket_mesh` ``(n)``.

    Parameters
    ----------
    element : {"Q1", "Q2"}
    n : int
        The initial mesh's refinement level (:func:`bracket_mesh`).
    linear_solver : {"direct", "pardiso", "cg"}
        See :func:`solvers.base.linear_solve`.

    Returns
    -------
    fem_adapt.adapt.Case
        The problem and its initial mesh (no exact solution is known), for
        :func:`fem_adapt.adapt.adapt`.
    """
    problem = Elasticity(
        element=element,
        E=1.0,
        nu=0.3,
        plane="stress",
        supports={"clamped": "fixed"},
        traction={"loaded": LOAD},
        linear_solver=linear_solver,
    )
    return Case(
        name="bracket",
        problem=problem,
        mesh=bracket_mesh(n),
        description="plane-stress L-bracket, clamped top, loaded right end",
    )
