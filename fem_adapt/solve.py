"""One entry point for every refinement solver."""

from __future__ import annotations

import logging
from typing import Literal

from .errors import InvalidProblemError, _check_gap, _check_time_limit
from .formulation import RefinementProblem
from .milp import solve_milp
from .naive import naive_solution
from .solution import RefinementSolution
from .tjoin import solve_tjoin

__all__ = ["solve", "METHODS"]

log = logging.getLogger(__name__)

Method = Literal["auto", "tjoin", "milp", "naive"]
METHODS = ("auto", "tjoin", "milp", "naive")


def solve(
    problem: RefinementProblem,
    method: Method = "auto",
    *,
    time_limit: float = 60.0,
    backend: str = "auto",
    gap: float = 0.0,
) -> RefinementSolution:
    """Solve a refinement problem.

    Parameters
    ----------
    problem : RefinementProblem
    method : {"auto", "tjoin", "milp", "naive"}
        ``auto`` takes the exact T-join when the costs are per face, and the MIP
        (exact, slower) for per-halfedge costs.
    time_limit : float
        For ``milp``.
    backend : str
        Matching library for ``tjoin``.
    gap : float
        For ``milp``: stop once the refinement is proved within this relative
        gap of the optimum (0, the default: prove the optimum). The T-join is
        exact in one solve and ignores it.

    Returns
    -------
    RefinementSolution
        The split mask, y-configurations, objective, bound and ``optimal``.

    Raises
    ------
    InvalidProblemError
        Not a RefinementProblem, an unknown method, per-halfedge costs with
        ``tjoin``, or a penalty beyond the T-join's integer weights.
    InfeasibleRefinementError
        No conforming refinement splits S (odd parity that nothing may repair),
        naming the faces.
    SolverError
        The MIP found no solution within ``time_limit``, or an internal check failed.
    """
    if not isinstance(problem, RefinementProblem):
        raise InvalidProblemError(
            f"solve expects a RefinementProblem (from formulate), got {type(problem).__name__}"
        )
    if method not in METHODS:
        raise InvalidProblemError(f"method must be one of {METHODS}, got {method!r}")
    time_limit = _check_time_limit(time_limit)
    gap = _check_gap(gap)
    if method == "auto":
        method = "tjoin" if problem.per_face else "milp"
        log.debug("auto solver picked %s", method)
    if method == "tjoin":
        return solve_tjoin(problem, backend=backend)
    if method == "milp":
        return solve_milp(problem, time_limit=time_limit, mip_rel_gap=gap)
    return naive_solution(problem)
