"""Naive baseline: split every strip (chord) that holds a mandatory edge."""

from __future__ import annotations

import time

import numpy as np

from .errors import InfeasibleRefinementError
from .formulation import RefinementProblem
from .solution import RefinementSolution, make_solution

__all__ = ["naive_solution"]


def naive_solution(problem: RefinementProblem) -> RefinementSolution:
    """Split whole strips: conforming without any y-configuration.

    The baseline the optimal refinement is measured against: every strip
    (chord) that holds an edge of S is split along its whole length.

    Parameters
    ----------
    problem : RefinementProblem
        From :func:`~fem_adapt.formulation.formulate`.

    Returns
    -------
    RefinementSolution
        With ``solver="naive"`` and no y-configuration.

    Raises
    ------
    InfeasibleRefinementError
        When a strip to split holds a forbidden edge.
    """
    start = time.perf_counter()
    strips = problem.topology.strips
    chosen = np.zeros(problem.topology.n_strips, dtype=bool)
    chosen[strips[problem.mandatory]] = True
    split = chosen[strips]
    clash = split & problem.forbidden
    if clash.any():
        edges = np.flatnonzero(clash)
        raise InfeasibleRefinementError(
            "the naive refinement would split forbidden edges (their strips hold mandatory edges)",
            faces=problem.topology.edge_faces[0, edges],
            edges=edges,
        )
    return make_solution(
        problem, split, solver="naive", seconds=time.perf_counter() - start, optimal=False
    )
