"""Problem 13 on a mesh: the stable rules' problem (:func:`formulate_stable`),
the cost of a solution (:func:`evaluate_stable`) and the compensation costs of
the opened-region templates (paper appendix, d^1..d^16)."""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..errors import (
    InfeasibleRefinementError,
    InvalidProblemError,
    MissingRegionsWarning,
    _preview,
)
from ..formulation import (
    EdgeSet,
    MeshLike,
    RefinementProblem,
    _index_mask,
    cost_array,
    formulate,
    indicators,
    snap_noise,
)
from ..solution import relative_gap, solution_summary
from ..topology import QuadTopology

if TYPE_CHECKING:
    from ..templates import MeshHistory
from .regions import (
    DIAG,
    FREE,
    FROZEN,
    GRID_CORNERS,
    GRID_SLOTS,
    I_CM0,
    I_CM1,
    L1,
    L2,
    LONG1,
    LONG2,
    OPEN,
    S_M0V1,
    S_M1V2,
    S_V0M0,
    S_V1M1,
    V0,
    V2,
    V3,
    X,
    YRegions,
    _roles,
    parametric_squares,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class StableProblem:
    """A refinement problem with y-regions under the stable rules (Problem 13).

    Attributes
    ----------
    base : RefinementProblem
        On the current mesh: region faces and non-square faces allow no y, region
        diagonals are forbidden (they vanish when a region opens).
    regions : YRegions
    region_edges : (R, 9) int array
    region_cost : (R,) float array
        Penalty of a y in the region's grid cells, and credit for removing it.
    grid_allow_y : (R, 4) bool array
        Whether G0..G3 are parametric squares where a y may go.
    state : (R,) int array
        ``FROZEN`` / ``FREE`` / ``OPEN`` (0/1/2): forced by the constraints or free.
    """

    base: RefinementProblem
    regions: YRegions
    region_edges: np.ndarray
    region_cost: np.ndarray
    grid_allow_y: np.ndarray
    state: np.ndarray

    @property
    def topology(self) -> QuadTopology:
        return self.base.topology

    @property
    def n_regions(self) -> int:
        return self.regions.n_regions


_CHECK_CHUNK = 1 << 14
"""Faces per block of the history check: its (2, 4, block) temporaries stay in
cache (0.14 to 0.19 s at 5e5 faces, against 0.2 to 0.32 s in one pass)."""


#: How far (relative to a face's radius) a history known to be its mesh's (read
#: from a file, or passed as the reference's) may map off the corners: round-off.
HISTORY_RTOL = 1e-6


def _history_mismatch(p, t, history, rtol: float = 0.5) -> tuple[np.ndarray, float]:
    """Faces whose parametric corners, mapped through their origin quads, land more
    than ``rtol`` times the face's radius from their own corners, and the largest
    distance (NaN where a value is not finite).

    They land on them up to round-off (4e-13 of the radius measured over five
    mixed rounds); a history of another mesh with as many faces lands elsewhere.
    ``p`` (2, N) and ``t`` (4, M) are the mesh's points and cells.
    """
    from ..templates import _bilinear

    far, worst = [], 0.0
    for lo in range(0, t.shape[1], _CHECK_CHUNK):
        part = slice(lo, lo + _CHECK_CHUNK)
        corners = p[:, t[:, part]]  # (2, 4, block)
        off = _bilinear(history.origin_corners[:, :, part], *history.param[:, :, part])
        off -= corners
        off = np.abs(off, out=off).max(axis=(0, 1))
        corners -= corners.mean(axis=1, keepdims=True)
        radius = np.abs(corners, out=corners).max(axis=(0, 1))
        bad = np.flatnonzero(~(off <= rtol * radius))  # NaN too
        if bad.size:
            far.append(lo + bad)
            # np.max keeps a NaN: a non-finite history says so in the message.
            most = float(np.max(off[bad]))
            worst = np.nan if np.isnan(most) or np.isnan(worst) else max(worst, most)
    return (np.concatenate(far) if far else np.zeros(0, dtype=np.int64)), worst


def _check_state(topo: QuadTopology, history, regions: YRegions, geometry: bool = True) -> None:
    """Check that ``history`` and ``regions`` describe the mesh of ``topo``
    (``geometry``: also that the history maps onto its corners).

    A history or regions of another mesh would give a wrong stable problem (or a
    numpy error far from the cause); regions without a history would read the
    region faces as original unit squares.
    """
    m = topo.n_faces
    if history is not None:
        n = getattr(history, "n_faces", None)
        if n is None:
            raise InvalidProblemError(
                f"history must be a MeshHistory, got {type(history).__name__}"
            )
        if n != m:
            raise InvalidProblemError(
                f"history describes {n} faces, the mesh has {m}: it belongs to another mesh"
            )
        if geometry:
            far, worst = _history_mismatch(topo.p, topo.t, history)
            if far.size and np.isnan(worst):
                raise InvalidProblemError(
                    f"history is not finite: the parametric or origin corners of faces "
                    f"{_preview(far)} hold NaN or infinity"
                )
            if far.size:
                raise InvalidProblemError(
                    f"history does not describe this mesh: the parametric corners of faces "
                    f"{_preview(far)} map to points up to {worst:.3g} away from their "
                    "corners (it belongs to another mesh with as many faces)"
                )
    if not isinstance(regions, YRegions):
        raise InvalidProblemError(f"regions must be YRegions, got {type(regions).__name__}")
    r = regions.n_regions
    if r == 0:
        if history is not None:
            # Two of the three children of a y-configuration are the only faces
            # whose parametric sides are not axis-parallel (the other templates
            # cut their parents along parameter lines); outside a region nothing
            # keeps them from being split again, which the stable rules are for.
            side = np.roll(history.param, -1, axis=1) - history.param  # (2, 4, M)
            length = np.abs(side).max(axis=0)
            slanted = np.abs(side).min(axis=0) > 1e-9 * length
            loose = int(np.count_nonzero(slanted.any(axis=0)))
            if loose:
                warnings.warn(
                    f"{loose} faces are children of earlier y-configurations (slanted "
                    "parametric sides) but no y-regions were given: they may be split "
                    "directly, as the simple formulation does; pass the regions of the round "
                    "that made them (refine_stable's .regions, load_state, or "
                    "regions_from_labels)",
                    MissingRegionsWarning,
                    stacklevel=3,
                )
        return
    if history is None:
        raise InvalidProblemError(
            f"{r} y-regions were given without the mesh's history: the regions' parametric "
            "corners are needed (pass history= with regions=)"
        )
    faces = np.asarray(regions.faces)
    verts = np.asarray(regions.vertices)
    if faces.shape != (r, 3) or verts.shape != (r, 7):
        raise InvalidProblemError(
            f"regions.faces must be ({r}, 3) and regions.vertices ({r}, 7), "
            f"got {faces.shape} and {verts.shape}"
        )
    if faces.min() < 0 or faces.max() >= m:
        bad = np.flatnonzero(((faces < 0) | (faces >= m)).any(axis=1))
        raise InvalidProblemError(
            f"y-region {int(bad[0])} names faces {faces[bad[0]].tolist()}, outside "
            f"0..{m - 1}: the regions belong to another mesh"
        )
    count = np.bincount(faces.ravel(), minlength=m)
    if np.any(count > 1):
        raise InvalidProblemError(
            f"faces {_preview(np.flatnonzero(count > 1))} lie in more than one y-region"
        )
    try:
        expected, _ = _roles(topo.t, faces)
    except InvalidProblemError as err:
        raise InvalidProblemError(f"{err}: the regions do not match this mesh") from None
    wrong = np.flatnonzero((expected != verts).any(axis=1))
    if wrong.size:
        k = int(wrong[0])
        raise InvalidProblemError(
            f"y-region {k} (faces {faces[k].tolist()}) has vertices {verts[k].tolist()}, "
            f"the mesh gives {expected[k].tolist()}: the regions belong to another mesh"
        )


def _grid_param(param: np.ndarray, regions: YRegions, t: np.ndarray) -> np.ndarray:
    """Parametric corners of the grid cells, (2, 4, 4 R) in order (region, G0..G3)."""
    r = regions.n_regions
    role_param = np.empty((2, r, 9))
    for j in range(3):
        f = regions.faces[:, j]
        tf = t[:, f]  # (4, R)
        for role in range(7):
            hit = tf == regions.vertices[:, role]
            has = hit.any(axis=0)
            k = np.argmax(hit, axis=0)
            val = param[:, k, f]
            role_param[:, has, role] = val[:, has]
    role_param[:, :, L1] = 0.5 * (role_param[:, :, V2] + role_param[:, :, V3])
    role_param[:, :, L2] = 0.5 * (role_param[:, :, V3] + role_param[:, :, V0])
    g = role_param[:, :, GRID_CORNERS]  # (2, R, 4, 4)
    return g.transpose(0, 3, 1, 2).reshape(2, 4, 4 * r)


def formulate_stable(
    mesh: MeshLike,
    split: EdgeSet,
    *,
    c: float | np.ndarray = 1.0,
    forbid: EdgeSet | None = None,
    no_y: np.ndarray | None = None,
    history: MeshHistory | None = None,
    regions: YRegions | None = None,
    check_history: bool = True,
) -> StableProblem:
    """Build a stable problem (Problem 13) on a mesh with refinement history.

    Parameters
    ----------
    mesh : MeshQuad1, (p, t) or QuadTopology
    split, c, forbid, no_y
        As in :func:`~fem_adapt.formulation.formulate` (costs per face here).
        ``no_y`` on a y-region's first face also bars y from the cells of its
        2 x 2 grid once opened, which can leave no stable refinement at all.
    history : MeshHistory, optional
        Parametric corners of the faces; None means ``mesh`` is the original.
    regions : YRegions, optional
        The y-regions of ``mesh`` (see :func:`apply_stable`); None means none.
    check_history : bool
        Check that ``history`` describes this mesh's geometry (its parametric
        corners, mapped through their origin quads, land on the faces' corners).
        The adaptive loop turns it off for the histories it made itself (the
        previous round's ``apply_stable``, or a saved state it checked when it
        loaded it); the face count and the regions are always checked.

    Returns
    -------
    StableProblem
        The simple problem on the mesh (``base``), the regions with their nine
        edges, costs and forced states, for :func:`~fem_adapt.stable.solve_stable`.

    Raises
    ------
    InfeasibleRefinementError
        A region that must both open (a mandatory edge in it) and stay frozen (a
        forbidden long edge).
    InvalidProblemError
        Per-halfedge costs, an empty S, or a history or regions that do not fit
        the mesh (face count, geometry, region faces and vertex roles).

    Warns
    -----
    MissingRegionsWarning
        A history with y-configuration faces but no regions.
    """
    from ..formulation import as_topology

    topo = as_topology(mesh)
    m = topo.n_faces
    regions = regions if regions is not None else YRegions.empty()
    _check_state(topo, history, regions, geometry=bool(check_history))
    c_arr = cost_array(c)
    if c_arr.ndim == 2:
        raise InvalidProblemError("the stable formulation takes constant or per-face costs")
    if c_arr.shape not in ((), (m,)):
        raise InvalidProblemError(
            f"c must be a scalar or a per-face array ({m},), got shape {c_arr.shape}"
        )
    c_face = snap_noise(np.broadcast_to(c_arr, (m,)).astype(np.float64))
    param = history.param if history is not None else None
    redges = regions.edges(topo)
    # A mandatory diagonal means the region must be refined there: open it instead.
    probe = formulate(topo, split, c=c_face, forbid=forbid)
    mandatory = probe.mandatory.copy()
    forbidden = probe.forbidden.copy()
    state = np.full(regions.n_regions, FREE, dtype=np.int64)
    if regions.n_regions:
        diag = redges[:, DIAG]
        state[mandatory[redges].any(axis=1)] = OPEN
        mandatory[diag] = False
        if forbidden[redges[:, [LONG1, LONG2]]].any(axis=1).any():
            must_freeze = forbidden[redges[:, [LONG1, LONG2]]].any(axis=1)
            clash = must_freeze & (state == OPEN)
            if clash.any():
                bad = np.flatnonzero(clash)
                raise InfeasibleRefinementError(
                    "y-regions must open (a mandatory edge lies in them) but a long edge "
                    "is forbidden",
                    faces=regions.faces[bad].ravel(),
                    edges=redges[bad][:, [LONG1, LONG2]].ravel(),
                )
            state[must_freeze] = FROZEN
        forbidden[diag] = True
    if not mandatory.any() and not (state == OPEN).any():
        raise InvalidProblemError("the mandatory set S is empty: nothing to refine")
    no_y_mask = _index_mask(m, no_y, "no_y", "face")
    user_no_y = no_y_mask.copy()
    region_of, _ = regions.face_role(m)
    no_y_mask |= region_of >= 0
    if param is not None:
        no_y_mask |= ~parametric_squares(param)
    base = RefinementProblem(
        topology=topo,
        mandatory=mandatory,
        forbidden=forbidden,
        y_costs=np.broadcast_to(c_face, (4, m)).copy(),
        allow_y=~no_y_mask,
        scheme="simple",
    )
    if regions.n_regions:
        gp = _grid_param(param if param is not None else _unit_param(m), regions, topo.t)
        grid_allow = parametric_squares(gp).reshape(-1, 4)
        grid_allow &= ~user_no_y[regions.faces[:, 0]][:, None]
        region_cost = c_face[regions.faces[:, 0]]
    else:
        grid_allow = np.zeros((0, 4), dtype=bool)
        region_cost = np.zeros(0)
    return StableProblem(
        base=base,
        regions=regions,
        region_edges=redges,
        region_cost=region_cost,
        grid_allow_y=grid_allow,
        state=state,
    )


def _unit_param(m: int) -> np.ndarray:
    unit = np.array([[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    return np.broadcast_to(unit[:, :, None], (2, 4, m))


@dataclass(frozen=True, eq=False)
class StableSolution:
    """A stable refinement.

    Attributes
    ----------
    problem : StableProblem
    split : (E,) bool array
        Current edges to split (long edges of opened regions included).
    opened : (R,) bool array
    grid_x : (R,) bool array
        Whether the grid's new inner edges (c, L1), (c, L2) are split.
    objective, bound : float
    n_y : int
        y-configurations inserted (outside regions and in opened grids).
    solver : str
    seconds : float
    optimal : bool
    nodes : int
        Branch-and-bound nodes (T-join solves) or MIP nodes.
    info : dict
    """

    problem: StableProblem
    split: np.ndarray
    opened: np.ndarray
    grid_x: np.ndarray
    objective: float
    bound: float
    n_y: int
    solver: str
    seconds: float
    optimal: bool
    nodes: int = 0
    info: dict = field(default_factory=dict)

    @property
    def n_splits(self) -> int:
        return int(self.split.sum()) + 2 * int(self.grid_x.sum())

    @property
    def gap(self) -> float:
        return relative_gap(self.objective, self.bound)

    def summary(self) -> dict:
        return {
            **solution_summary(self),
            "nodes": self.nodes,
            "opened": int(self.opened.sum()),
            "regions": int(self.opened.size),
        }


def _grid_bits(problem: StableProblem, split: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Split bits of the grid cells' local edges, (R, 4, 4)."""
    r = problem.n_regions
    vals = np.zeros((r, 11), dtype=np.int8)
    vals[:, :9] = split[problem.region_edges]
    vals[:, X] = x
    return vals[:, GRID_SLOTS]


def evaluate_stable(
    problem: StableProblem, split: np.ndarray, opened: np.ndarray, x: np.ndarray
) -> tuple[float, int]:
    """Objective and y count of a stable refinement, recomputed from its parts
    (independently of the solver that found it).

    Parameters
    ----------
    problem : StableProblem
    split : (E,) bool array
        Current edges split (opened regions' long edges included).
    opened : (R,) bool array
        The regions opened.
    x : (R,) bool array
        Whether each opened region's grid splits its two new inner edges.

    Returns
    -------
    objective : float
        Splits plus y penalties, minus the credit of each opened region.
    n_y : int
        y-configurations, outside regions and in opened grids.

    Raises
    ------
    InvalidProblemError
        The refinement breaks a rule: a mandatory edge unsplit or a forbidden
        one split, a face with an odd number of splits, a y where none may go,
        a frozen region with a split edge, an opened one without both long
        edges, a region forced open left frozen.
    """
    base = problem.base
    topo = base.topology
    split = np.asarray(split, dtype=bool)
    opened = np.asarray(opened, dtype=bool)
    x = np.asarray(x, dtype=bool)
    if (base.mandatory & ~split).any() or (base.forbidden & split).any():
        raise InvalidProblemError("stable solution breaks a mandatory or forbidden edge")
    region_of, _ = problem.regions.face_role(topo.n_faces)
    outside = region_of < 0
    s = split[topo.face_edges]
    if (s[:, outside].sum(axis=0) % 2).any():
        raise InvalidProblemError("stable solution has a face with odd splits")
    ind = indicators(topo, split)
    ind[:, ~outside] = False
    if (ind.any(axis=0) & ~base.allow_y).any():
        raise InvalidProblemError("stable solution puts a y where none may go")
    objective = float(split.sum()) + float((ind * base.y_costs).sum())
    n_y = int(ind.sum())
    if problem.n_regions:
        re = split[problem.region_edges]
        frozen = ~opened
        if re[frozen].any() or x[frozen].any():
            raise InvalidProblemError("a frozen y-region has split edges")
        if not re[opened][:, [LONG1, LONG2]].all() or problem.state[opened].min(initial=2) == 0:
            raise InvalidProblemError("an opened y-region must split both long edges")
        if (problem.state == OPEN).any() and not opened[problem.state == OPEN].all():
            raise InvalidProblemError("a y-region forced open stayed frozen")
        bits = _grid_bits(problem, split, x)[opened]  # (R', 4, 4)
        if (bits.sum(axis=2) % 2).any():
            raise InvalidProblemError("an opened y-region's grid has a cell with odd splits")
        val = bits + np.roll(bits, -1, 2) - np.roll(bits, -2, 2) - np.roll(bits, -3, 2)
        gind = val > 0
        if (gind.any(axis=2) & ~problem.grid_allow_y[opened]).any():
            raise InvalidProblemError("a y in a grid cell that is not a parametric square")
        cr = problem.region_cost[opened]
        objective += 2 * float(x[opened].sum()) + float((gind.sum(axis=(1, 2)) * cr).sum())
        objective -= float(cr.sum())
        n_y += int(gind.sum())
    return objective, n_y


def _make(problem, split, opened, x, *, solver, seconds, optimal, bound, nodes, info):
    objective, n_y = evaluate_stable(problem, split, opened, x)
    for a in (split, opened, x):
        a.setflags(write=False)
    return StableSolution(
        problem=problem,
        split=split,
        opened=opened,
        grid_x=x,
        objective=objective,
        bound=min(bound, objective),
        n_y=n_y,
        solver=solver,
        seconds=seconds,
        optimal=optimal,
        nodes=nodes,
        info=info,
    )


def compensation_costs() -> list[tuple[int, int]]:
    """Compensation d of the 16 opened-region templates as ``(constant, times c)``.

    For each conforming split of a y-region's faces with both long edges split,
    d = (4 splits of the parent + the 2 x 2 grid's cost) - (2 splits + c for the
    y + the cost Problem 6 charges the y-faces). Derived from the stable rules
    (the region's slots and grid, :mod:`fem_adapt.stable.regions`), not copied:
    tests compare it with the paper's table.
    """
    out = []
    free = [S_V0M0, S_M0V1, S_V1M1, S_M1V2, I_CM0, I_CM1, DIAG]
    # The y faces in P's orientation, as slots per local edge.
    face_slots = {
        "A": [S_V1M1, I_CM1, I_CM0, S_M0V1],
        "B": [S_M1V2, LONG1, DIAG, I_CM1],
        "C": [I_CM0, DIAG, LONG2, S_V0M0],
    }
    for bits in range(2**7):
        s = np.zeros(9, dtype=int)
        s[[LONG1, LONG2]] = 1
        s[free] = [(bits >> i) & 1 for i in range(7)]
        if any(sum(s[j] for j in slots) % 2 for slots in face_slots.values()):
            continue
        left_c = sum(_count_y([s[j] for j in slots]) for slots in face_slots.values())
        left_const = int(s.sum())
        x = 1 - s[DIAG]
        vals = np.concatenate([s, [x, 0]])
        grid = vals[GRID_SLOTS]
        right_c = sum(_count_y(list(row)) for row in grid)
        right_const = int(s[[S_V0M0, S_M0V1, S_V1M1, S_M1V2, I_CM0, I_CM1]].sum()) + 2 * x
        # d = (4 + right) - (2 + c + left)
        out.append((4 + right_const - 2 - left_const, right_c - 1 - left_c))
    return out


def _count_y(bits: list[int]) -> int:
    return sum(
        1
        for k in range(4)
        if bits[k] + bits[(k + 1) % 4] - bits[(k + 2) % 4] - bits[(k + 3) % 4] > 0
    )


def describe_regions(problem: StableProblem) -> str:
    """One line per region state count, for logs."""
    st = problem.state
    return (
        f"{problem.n_regions} y-regions: {int((st == OPEN).sum())} forced open, "
        f"{int((st == FROZEN).sum())} frozen, {int((st == FREE).sum())} free "
        f"(faces {_preview(problem.regions.faces[:, 0])})"
    )
