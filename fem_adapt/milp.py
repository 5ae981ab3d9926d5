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

__all__ = ["solve_milp"]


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

    faces = np.arange(m)
    rows, cols, vals = [], [], []
    # Eq. 4: 2 t_h - s_k - s_{k+1} + s_{k+2} + s_{k+3} >= 0, row k * m + f.
    for k in range(4):
        r = k * m + faces
        rows += [r] * 5
        cols += [off_t + k * m + faces, fe[k], fe[(k + 1) % 4], fe[(k + 2) % 4], fe[(k + 3) % 4]]
        vals += [np.full(m, 2.0), -np.ones(m), -np.ones(m), np.ones(m), np.ones(m)]
    n_rows = 4 * m
    lo = [np.zeros(4 * m)]
    hi = [np.full(4 * m, np.inf)]
    if simple:
        # Eq. 3: s_0 + s_1 + s_2 + s_3 - 2 a_f - 4 b_f = 0.
        r = n_rows + faces
        for k in range(4):
            rows.append(r)
            cols.append(fe[k])
            vals.append(np.ones(m))
        rows += [r, r]
        cols += [off_a + faces, off_a + m + faces]
        vals += [np.full(m, -2.0), np.full(m, -4.0)]
        n_rows += m
        lo.append(np.zeros(m))
        hi.append(np.zeros(m))
    a = coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_rows, n_var)
    ).tocsr()
    res = milp(
        cost,
        constraints=LinearConstraint(a, np.concatenate(lo), np.concatenate(hi)),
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
    optimal = res.status == 0
    bound = getattr(res, "mip_dual_bound", None)
    if bound is None or not np.isfinite(bound):
        bound = res.fun if optimal else -np.inf
    return make_solution(
        problem,
        split,
        solver="milp",
        seconds=seconds,
        optimal=optimal,
        bound=float(bound),
        info={"status": int(res.status), "message": str(res.message), "mip_gap": res.mip_gap},
    )
