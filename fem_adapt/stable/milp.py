"""Problem 13 as a binary program, solved by HiGHS: the exact reference."""

from __future__ import annotations

import logging
import time

import numpy as np
from scipy.optimize import Bounds, milp

from ..errors import (
    InfeasibleRefinementError,
    SolverError,
    _check_gap,
    _check_time_limit,
)
from ..milp import RowBuilder, _highs_outcome
from .formulation import StableProblem, StableSolution, _make
from .regions import (
    FROZEN,
    GRID_SLOTS,
    I_CM0,
    I_CM1,
    LONG1,
    LONG2,
    OPEN,
    S_M0V1,
    S_M1V2,
    S_V0M0,
    S_V1M1,
)

log = logging.getLogger(__name__)


def solve_stable_milp(
    problem: StableProblem, *, time_limit: float = 60.0, gap: float = 0.0
) -> StableSolution:
    """Solve Problem 13 with HiGHS: exact, for reference.

    Variables: ``s_e``, ``t_h`` and parity pairs of the faces outside regions; per
    region ``o`` (opened), ``x`` (grid inner edges), the grid cells' ``t`` and
    parity pairs.

    Parameters
    ----------
    problem : StableProblem
        From :func:`~fem_adapt.stable.formulate_stable`.
    time_limit : float
        Seconds HiGHS may take; on the limit its incumbent comes back with
        ``optimal=False`` and HiGHS's bound.
    gap : float
        HiGHS's relative gap tolerance in [0, 1) (0: prove the optimum).

    Returns
    -------
    StableSolution
        With ``solver="milp"``, HiGHS's bound and node count, and its status in
        ``info``.

    Raises
    ------
    InvalidProblemError
        A ``time_limit`` or ``gap`` out of range.
    InfeasibleRefinementError
        HiGHS proved the problem infeasible.
    SolverError
        HiGHS found no refinement within the time limit.
    """
    time_limit = _check_time_limit(time_limit)
    gap = _check_gap(gap)
    start = time.perf_counter()
    base = problem.base
    topo = base.topology
    e_n, m, r = topo.n_edges, topo.n_faces, problem.n_regions
    region_of, _ = problem.regions.face_role(m)
    outside = np.flatnonzero(region_of < 0)
    mo = outside.size
    off_t = e_n
    off_ab = off_t + 4 * mo
    off_o = off_ab + 2 * mo
    off_x = off_o + r
    off_gt = off_x + r
    off_gab = off_gt + 16 * r
    n_var = off_gab + 8 * r

    cost = np.zeros(n_var)
    cost[:e_n] = 1.0
    cost[off_t:off_ab] = base.y_costs[:, outside].ravel()
    cost[off_o:off_x] = -problem.region_cost
    cost[off_x:off_gt] = 2.0
    cost[off_gt:off_gab] = np.repeat(problem.region_cost, 16)
    lb = np.zeros(n_var)
    ub = np.ones(n_var)
    lb[:e_n] = base.mandatory
    ub[:e_n] = ~base.forbidden
    ub[off_t:off_ab] = np.broadcast_to(base.allow_y[outside], (4, mo)).ravel()
    lb[off_o:off_x] = problem.state == OPEN
    ub[off_o:off_x] = problem.state != FROZEN
    ub[off_gt:off_gab] = np.repeat(problem.grid_allow_y, 4, axis=1).ravel()

    rows = RowBuilder()
    fe = topo.face_edges[:, outside]
    t_idx = off_t + np.arange(4)[:, None] * mo + np.arange(mo)
    rows.indicators(fe, t_idx)
    rows.parity(fe, np.vstack([off_ab + np.arange(mo), off_ab + mo + np.arange(mo)]))
    if r:
        ridx = np.arange(r)
        o = off_o + ridx
        x = off_x + ridx
        re = problem.region_edges
        for slot in (LONG1, LONG2):
            rows.add([(re[:, slot], 1.0), (o, -1.0)], 0.0, 0.0)
        for slot in (S_V0M0, S_M0V1, S_V1M1, S_M1V2, I_CM0, I_CM1):
            rows.add([(re[:, slot], 1.0), (o, -1.0)], -np.inf, 0.0)
        rows.add([(x, 1.0), (o, -1.0)], -np.inf, 0.0)
        slot_var = np.concatenate([re, x[:, None], np.full((r, 1), -1)], axis=1)  # (R, 11)
        for j in range(4):
            s_idx = slot_var[:, GRID_SLOTS[j]].T  # (4, R)
            gt = off_gt + ridx * 16 + j * 4
            rows.indicators(s_idx, gt + np.arange(4)[:, None])
            gab = off_gab + ridx * 8 + j * 2
            rows.parity(s_idx, np.vstack([gab, gab + 1]))
    res = milp(
        cost,
        constraints=rows.constraint(n_var),
        integrality=np.ones(n_var),
        bounds=Bounds(lb, ub),
        options={"time_limit": float(time_limit), "mip_rel_gap": gap, "disp": False},
    )
    seconds = time.perf_counter() - start
    if res.status == 2:
        raise InfeasibleRefinementError("HiGHS proved the stable problem infeasible")
    if res.x is None:
        raise SolverError(f"HiGHS found no stable refinement within {time_limit} s")
    xv = res.x > 0.5
    optimal, bound = _highs_outcome(res, gap)
    return _make(
        problem,
        xv[:e_n].copy(),
        xv[off_o:off_x].copy(),
        xv[off_x:off_gt].copy(),
        solver="milp",
        seconds=seconds,
        optimal=optimal,
        bound=float(bound),
        nodes=int(getattr(res, "mip_node_count", 0) or 0),
        info={"status": int(res.status), "message": str(res.message), "gap_tolerance": gap},
    )
