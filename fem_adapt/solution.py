"""The result of a refinement solve: one object, whatever the solver."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .formulation import RefinementProblem, evaluate

__all__ = ["RefinementSolution", "make_solution"]


@dataclass(frozen=True, eq=False)
class RefinementSolution:
    """A refinement chosen by a solver.

    Attributes
    ----------
    problem : RefinementProblem
    split : (E,) bool array
        Edges to split.
    y : (K, 2) int array
        Set indicators as (face, corner); for a y-configuration the corner lies
        between its two split edges.
    objective : float
        ``#splits + sum of penalties`` of ``split``, recomputed from the mask.
    bound : float
        A proven lower bound on the optimum (equals ``objective`` when optimal).
    solver : str
        ``"tjoin"``, ``"milp"``, ``"naive"``, ...
    seconds : float
        Wall time of the solve (formulation excluded).
    optimal : bool
        Whether the solver proved optimality.
    info : dict
        Solver specific details (graph sizes, branch nodes, status text, ...).
    """

    problem: RefinementProblem
    split: np.ndarray
    y: np.ndarray
    objective: float
    bound: float
    solver: str
    seconds: float
    optimal: bool
    info: dict = field(default_factory=dict)

    @property
    def n_splits(self) -> int:
        return int(self.split.sum())

    @property
    def n_y(self) -> int:
        return int(self.y.shape[0])

    @property
    def gap(self) -> float:
        """Relative gap ``(objective - bound) / max(|objective|, 1)``."""
        return relative_gap(self.objective, self.bound)

    def summary(self) -> dict:
        """Plain numbers for logs and JSON."""
        return solution_summary(self)


def relative_gap(objective: float, bound: float) -> float:
    """``(objective - bound) / max(|objective|, 1)``, as solutions report it."""
    return (objective - bound) / max(abs(objective), 1.0)


def solution_summary(solution) -> dict:
    """The plain numbers every solution object reports (solver, splits, y, ...)."""
    return {
        "solver": solution.solver,
        "splits": solution.n_splits,
        "y": solution.n_y,
        "objective": solution.objective,
        "bound": solution.bound,
        "gap": solution.gap,
        "optimal": solution.optimal,
        "seconds": solution.seconds,
    }


def make_solution(
    problem: RefinementProblem,
    split: np.ndarray,
    *,
    solver: str,
    seconds: float,
    optimal: bool,
    bound: float | None = None,
    info: dict | None = None,
) -> RefinementSolution:
    """Check ``split`` against the problem and wrap it with its objective."""
    split = np.asarray(split, dtype=bool).copy()
    objective, y = evaluate(problem, split)
    if bound is None:
        bound = objective if optimal else -np.inf
    split.setflags(write=False)
    y.setflags(write=False)
    return RefinementSolution(
        problem=problem,
        split=split,
        y=y,
        objective=objective,
        bound=float(min(bound, objective)),
        solver=solver,
        seconds=float(seconds),
        optimal=optimal,
        info=dict(info or {}),
    )
