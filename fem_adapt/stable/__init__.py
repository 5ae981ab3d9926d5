"""Stable refinement over many rounds (paper section 5, Problem 13).

A *y-region* is the three quads of an earlier 1-to-3 split of a parent quad P::

        v3 ----------- v2          A = (v1, m1, c, m0)   the corner square
        |  \\     B     |          B = (m1, v2, v3, c)
        |    \\         m1         C = (m0, c, v3, v0)
        |  C   c ----- |
        |      |   A   |          long edges (v2, v3), (v3, v0): unsplit sides of P
        v0 --- m0 ---- v1         short edges: the halves of P's split sides

(in P's orientation; v1 is the corner between the split sides, v3 the corner
opposite it). The stable rules give every region two states: *frozen* (none of
its nine edges split) or *opened* (both long edges split; the region becomes
P's regular 2 x 2 grid G0..G3, refined further like any four quads, with the
halves of the long edges unsplit)::

        G0 = (v0, m0, c, L2)   G1 = (v1, m1, c, m0)
        G2 = (v2, L1, c, m1)   G3 = (v3, L2, c, L1)     L1, L2: long-edge midpoints

Cost of an opened region: its two long-edge splits, plus the splits and
y-configurations of G0..G3, minus the penalty c of the singularity it removes.
The grid's two new inner edges (c, L1) and (c, L2) are split together (parity of
G3) and cost 2. Where a y-configuration may go is restricted to parametric
squares (paper Eqs. 11-12).

The stages, a module each: :mod:`.regions` (the y-regions and parametric
squares), :mod:`.formulation` (Problem 13 on a mesh, a solution's cost, the
compensation costs), the solvers :mod:`.milp` (the binary program, HiGHS: the
reference) and :mod:`.search` (exact: the T-join relaxation of the design note
with branching on regions), and :mod:`.templates` (applying a solution; one
whole round).
"""

from .formulation import (
    HISTORY_RTOL,
    StableProblem,
    StableSolution,
    compensation_costs,
    describe_regions,
    evaluate_stable,
    formulate_stable,
)
from .milp import solve_stable_milp
from .regions import (
    FREE,
    FROZEN,
    OPEN,
    REGION_EDGE_NAMES,
    YRegions,
    find_regions,
    parametric_squares,
    regions_from_labels,
)
from .search import solve_stable, solve_stable_tjoin, warm_worker_for
from .templates import GRID_TEMPLATE_OFFSET, StableRefinedMesh, apply_stable, refine_stable

__all__ = [
    "YRegions",
    "StableProblem",
    "StableSolution",
    "find_regions",
    "regions_from_labels",
    "parametric_squares",
    "formulate_stable",
    "evaluate_stable",
    "solve_stable",
    "solve_stable_milp",
    "solve_stable_tjoin",
    "compensation_costs",
    "apply_stable",
    "refine_stable",
    "StableRefinedMesh",
    "describe_regions",
    "warm_worker_for",
    "HISTORY_RTOL",
    "GRID_TEMPLATE_OFFSET",
    "REGION_EDGE_NAMES",
    "FROZEN",
    "FREE",
    "OPEN",
]
