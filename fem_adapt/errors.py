"""Typed errors raised by fem-adapt.

Every error names its culprit (which cell, which edge, expected vs got) so that a
user can find the problem in the input without reading a traceback.
"""

from __future__ import annotations

from collections.abc import Sequence
from numbers import Real

import numpy as np

__all__ = [
    "FemAdaptError",
    "InvalidMeshError",
    "InvalidProblemError",
    "InfeasibleRefinementError",
    "MeshReadError",
    "SolverError",
    "MissingRegionsWarning",
]


def _preview(values: Sequence[int] | np.ndarray, limit: int = 8) -> str:
    values = [int(v) for v in np.asarray(values).ravel()]
    head = ", ".join(str(v) for v in values[:limit])
    more = f", ... ({len(values)} in all)" if len(values) > limit else ""
    return f"[{head}{more}]"


def _real(value):
    """``value`` (a 0-d array too) if it is a real number and no bool, else None."""
    value = value.item() if getattr(value, "shape", None) == () else value
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (Real, np.number)):
        return None
    return value


def _check_time_limit(time_limit) -> float:
    """``time_limit`` as a positive float (a 0-d array too); InvalidProblemError otherwise."""
    limit = _real(time_limit)
    if limit is None or not limit > 0:
        raise InvalidProblemError(f"time_limit must be a positive number, got {time_limit!r}")
    return float(limit)


def _check_gap(gap) -> float:
    """``gap`` (a relative optimality tolerance) as a float in [0, 1); InvalidProblemError
    otherwise."""
    value = _real(gap)
    if value is None or not 0 <= value < 1:
        raise InvalidProblemError(
            f"gap must be a relative tolerance in [0, 1) (0: prove the optimum), got {gap!r}"
        )
    return float(value)


class FemAdaptError(Exception):
    """Base class of every error fem-adapt raises on purpose."""


class InvalidMeshError(FemAdaptError, ValueError):
    """The mesh is not a valid 2D all-quad, manifold, consistently oriented mesh."""


class InvalidProblemError(FemAdaptError, ValueError):
    """The refinement problem is malformed (edge ids out of range, wrong cost shape, ...)."""


class MeshReadError(FemAdaptError, OSError):
    """A mesh file could not be read or holds cells fem-adapt cannot refine."""


class SolverError(FemAdaptError, RuntimeError):
    """A solver failed for a reason other than infeasibility (time limit, missing library)."""


class InfeasibleRefinementError(FemAdaptError):
    """No refinement satisfies the constraints.

    Attributes
    ----------
    faces : numpy.ndarray
        Faces whose constraints cannot be met together.
    edges : numpy.ndarray
        Mandatory or forbidden edges involved.
    """

    def __init__(self, message: str, faces=(), edges=()):
        self.faces = np.asarray(faces, dtype=np.int64)
        self.edges = np.asarray(edges, dtype=np.int64)
        details = []
        if self.faces.size:
            details.append(f"faces {_preview(self.faces)}")
        if self.edges.size:
            details.append(f"edges {_preview(self.edges)}")
        super().__init__(message + (" (" + "; ".join(details) + ")" if details else ""))


class MissingRegionsWarning(UserWarning):
    """A stable round got a history with y-configuration faces but no y-regions.

    Those faces are then refined like any others, so the angles they already
    lost may shrink further (the stable rules only guard regions they know of).
    """


class EstimatorWarning(UserWarning):
    """A stopping tolerance compared against an estimator that underestimates the error.

    Kelly and ZZ indicators of Q2 solutions lose efficiency as the mesh is
    refined (:mod:`fem_adapt.estimate`), so ``tol`` would stop too early.
    """


def _require_mesh(mesh, caller: str) -> None:
    """``caller`` needs a mesh object with ``p`` and ``t`` (not, say, a (p, t) tuple)."""
    if not (hasattr(mesh, "p") and hasattr(mesh, "t")):
        raise InvalidProblemError(
            f"{caller} expects a mesh with p and t (skfem MeshQuad1), got {type(mesh).__name__}"
        )
