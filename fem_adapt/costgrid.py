"""Exact optima for penalties that are no simple fractions, by bracketing them.

The matching solvers take integer weights: a penalty such as ``c = pi`` has no
small integer scale, and rounding it would give the optimum of another problem.
Instead the penalty is bracketed on a grid of ``1 / q``,
``c_lo = floor(q c) / q <= c <= c_hi = ceil(q c) / q``, and both neighbours
are solved exactly. Every refinement ``R`` costs ``A_R + c B_R`` (splits plus
``c`` times a signed count of singularities), so the optimum
``f(c) = min_R (A_R + c B_R)`` is concave in ``c``, and lies above its chord::

    f(c) >= f(c_lo) + (c - c_lo) / (c_hi - c_lo) * (f(c_hi) - f(c_lo))

The two refinements found are feasible at ``c`` and bound ``f(c)`` from above.
When they cost the same as a function of ``c`` (the usual case: the optimum
does not change between neighbouring grid values), upper and lower bound meet
and the refinement is proved optimal at ``c``; otherwise a finer grid follows.
Where all costs are non-negative (no credits) the optimum also grows with each
cost, so ``f(c_lo)`` alone is a lower bound as well, whatever the costs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["GRIDS", "Bracketed", "penalty_value", "solve_bracketed"]

#: The grids tried in turn (fusion-blossom's time grows with the scale).
GRIDS = (16, 256)


@dataclass(frozen=True)
class Bracketed:
    """The best refinement of the bracketing solves and what is proved about it.

    Attributes
    ----------
    solution : Any
        The solver's solution (of a bracketing problem) with the least true cost.
    value : float
        Its cost at the true penalties.
    bound : float
        A lower bound of the true optimum (``value`` when ``optimal``).
    optimal : bool
    grid : int
        The last grid ``q`` solved.
    """

    solution: Any
    value: float
    bound: float
    optimal: bool
    grid: int


def penalty_value(costs: np.ndarray, exact: Callable[[float], bool]) -> float | None:
    """The penalty to bracket: the one value of ``costs`` that is no simple fraction
    (``exact`` says which are), else the one non-zero value (a simple fraction whose
    scale the weight budget of a large problem cannot take), else None."""
    values = np.unique(costs).tolist()
    inexact = [v for v in values if not exact(v)]
    if len(inexact) == 1:
        return inexact[0]
    nonzero = [v for v in values if v != 0]
    return nonzero[0] if not inexact and len(nonzero) == 1 else None


def solve_bracketed(
    penalty: float | None,
    costs: np.ndarray,
    solve_at: Callable[[np.ndarray], tuple[Any, float]],
    true_value: Callable[[Any], float],
    *,
    monotone: bool,
) -> Bracketed:
    """Bracket ``costs`` on the grids of :data:`GRIDS` (module docstring).

    Parameters
    ----------
    penalty : float or None
        The single inexact penalty of ``costs`` (:func:`penalty_value`); only
        its entries are bracketed and the chord bound applies. None brackets
        every entry and needs ``monotone``.
    costs : float array
        The costs as given (any shape).
    solve_at : callable
        ``solve_at(costs') -> (solution, lower bound at costs')``, an exact (or
        bounded) solve with other costs of the same shape.
    true_value : callable
        ``true_value(solution) -> float``, its cost at ``costs``.
    monotone : bool
        Whether the optimum grows with every cost (no negative terms), so that
        the solve at the rounded-down costs bounds the true optimum.
    """
    if penalty is None and not monotone:
        raise ValueError("several inexact penalties are bracketed only for monotone costs")
    best, best_value, bound, q = None, np.inf, -np.inf, GRIDS[0]
    on = costs == penalty if penalty is not None else np.ones(costs.shape, dtype=bool)
    for q in GRIDS:
        lo = np.where(on, np.floor(costs * q) / q, costs)
        hi = np.where(on, np.ceil(costs * q) / q, costs)
        found = []
        for c in (lo, hi):
            solution, lower = solve_at(c)
            found.append(lower)
            value = true_value(solution)
            if value < best_value:
                best, best_value = solution, value
        if monotone:
            bound = max(bound, found[0])
        if penalty is not None:
            c_lo, c_hi = float(np.floor(penalty * q) / q), float(np.ceil(penalty * q) / q)
            share = (penalty - c_lo) / (c_hi - c_lo) if c_hi > c_lo else 0.0
            bound = max(bound, found[0] + share * (found[1] - found[0]))
        if best_value <= bound + 1e-9 * max(1.0, abs(best_value)):
            return Bracketed(best, best_value, best_value, True, q)
    return Bracketed(best, best_value, min(bound, best_value), False, q)
