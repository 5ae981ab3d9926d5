"""Reference solver: the paper's binary program, solved by HiGHS (scipy.optimize.milp).

Exact for every cost type (per-halfedge included), but exponential in the worst
case; tests compare the fast solvers against it.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import coo_matrix

from .errors import InfeasibleRefinementError, SolverError
from .formulation import RefinementProblem
from .solution import RefinementSolution, make_solution

__all__ = ["solve_milp", "RowBuilder"]


class RowBuilder:
    """Sparse constraint rows of the paper's face constraints, vectorized per face.

    Variable index arrays have one column per face; ``-1`` stands for a constant
    zero (an edge known to stay unsplit).
    """

    def __init__(self):
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.lo: list[np.ndarray] = []
        self.hi: list[np.ndarray] = []
        self.n = 0

    def add(self, terms: list[tuple[np.ndarray, float]], lo: float, hi: float) -> None:
        """One row per face: ``lo <= sum coef * x[idx] <= hi`` (idx -1 terms dropped)."""
        k = len(terms[0][0])
        r = self.n + np.arange(k)
        for idx, coef in terms:
            idx = np.asarray(idx)
            keep = idx >= 0
            self.rows.append(r[keep])
            self.cols.append(idx[keep])
            self.vals.append(np.full(int(keep.sum()), float(coef)))
        self.lo.append(np.full(k, lo))
        self.hi.append(np.full(k, hi))
        self.n += k

    def indicators(self, s_idx: np.ndarray, t_idx: np.ndarray) -> None:
        """Eq. 4 for every halfedge k: ``2 t_k - s_k - s_k+1 + s_k+2 + s_k+3 >= 0``."""
        for k in range(4):
            self.add(
                [
                    (t_idx[k], 2.0),
                    (s_idx[k], -1.0),
                    (s_idx[(k + 1) % 4], -1.0),
                    (s_idx[(k + 2) % 4], 1.0),
                    (s_idx[(k + 3) % 4], 1.0),
                ],
                0.0,
                np.inf,
            )

    def parity(self, s_idx: np.ndarray, ab_idx: np.ndarray) -> None:
        """Eq. 3: ``s_0 + s_1 + s_2 + s_3 - 2 a - 4 b = 0``."""
        self.add(
            [(s_idx[k], 1.0) for k in range(4)] + [(ab_idx[0], -2.0), (ab_idx[1], -4.0)], 0.0, 0.0
        )

    def constraint(self, n_var: int) -> LinearConstraint:
        a = coo_matrix(
            (np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
            shape=(self.n, n_var),
        ).tocsr()
        return LinearConstraint(a, np.concatenate(self.lo), np.concatenate(self.hi))


def _highs_outcome(res, gap: float) -> tuple[bool, float]:
    """Whether a HiGHS result ``res`` (scipy's ``milp``) is proved optimal, and its bound.

    With a gap tolerance HiGHS says "optimal" for "within it": proved only where
    the dual bound meets the objective. Without a reported bound, a proved
    optimum bounds itself and anything else has none.
    """
    bound = getattr(res, "mip_dual_bound", None)
    optimal = res.status == 0 and (gap == 0 or (bound is not None and bound >= res.fun - 1e-9))
    if bound is None or not np.isfinite(bound):
        bound = res.fun if res.status == 0 and gap == 0 else -np.inf
    return optimal, float(bound)


def solve_milp(
    problem: RefinementProblem, *, time_limit: float = 60.0, mip_rel_gap: float = 0.0
) -> RefinementSolution:
    """Solve Problem 6 (scheme "simple") or Problem 14 (scheme "three") with HiGHS.

    Variables: ``s_e`` per edge, ``t_h`` per halfedge (Eq. 4) and, for the
    simple scheme, ``a_f, b_f`` per face for the parity constraint (Eq. 3).

    Parameters
    ----------
    problem : RefinementProblem
    time_limit : float
        Seconds; on time-out the best solution found is returned with
        ``optimal=False`` and the dual bound HiGHS reached.
    mip_rel_gap : float
        Relative gap at which HiGHS stops (0 proves optimality).

    Raises
    ------
    InfeasibleRefinementError
        When HiGHS proves infeasibility.
    SolverError
        When the time limit passes before any feasible solution is found.
    """
    start = time.perf_counter()
    topo = problem.topology
    n_e, m = topo.n_edges, topo.n_faces
    simple = problem.scheme == "simple"
    fe = topo.face_edges  # (4, M)
    off_t = n_e
    off_a = n_e + 4 * m
    n_var = off_a + (2 * m if simple else 0)

    cost = np.zeros(n_var)
    cost[:n_e] = 1.0
    cost[off_t:off_a] = problem.y_costs.ravel()  # t index off_t + k * m + f
    lb = np.zeros(n_var)
    ub = np.ones(n_var)
    lb[:n_e] = problem.mandatory
    ub[:n_e] = ~problem.forbidden
    ub[off_t:off_a] = np.broadcast_to(problem.allow_y, (4, m)).ravel()

    rows = RowBuilder()
    faces = np.arange(m)
    t_idx = off_t + np.arange(4)[:, None] * m + faces
    rows.indicators(fe, t_idx)
    if simple:
        rows.parity(fe, np.vstack([off_a + faces, off_a + m + faces]))
    res = milp(
        cost,
        constraints=rows.constraint(n_var),
        integrality=np.ones(n_var),
        bounds=Bounds(lb, ub),
        options={"time_limit": float(time_limit), "mip_rel_gap": mip_rel_gap, "disp": False},
    )
    seconds = time.perf_counter() - start
    if res.status == 2:
        raise InfeasibleRefinementError(
            "HiGHS proved that no refinement satisfies the constraints",
            edges=np.flatnonzero(problem.mandatory | problem.forbidden),
        )
    if res.x is None:
        raise SolverError(
            f"HiGHS found no feasible refinement within {time_limit} s (status {res.status}: "
            f"{res.message})"
        )
    split = res.x[:n_e] > 0.5
    optimal, bound = _highs_outcome(res, mip_rel_gap)
    return make_solution(
        problem,
        split,
        solver="milp",
        seconds=seconds,
        optimal=optimal,
        bound=float(bound),
        info={"status": int(res.status), "message": str(res.message), "mip_gap": res.mip_gap},
    )
