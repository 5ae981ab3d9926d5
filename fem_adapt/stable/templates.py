"""Applying a stable solution: the opened regions' 2 x 2 grids and the templates,
and one whole stable round (:func:`refine_stable`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import (
    InvalidProblemError,
    SolverError,
    _check_gap,
    _require_mesh,
)
from ..formulation import EdgeSet, RefinementProblem
from ..topology import QuadTopology
from ..transfer import _pull_back
from .formulation import StableSolution, _grid_param, formulate_stable
from .regions import (
    DIAG,
    GRID_CORNERS,
    GRID_PARENT_ROLE,
    GRID_SLOTS,
    LONG1,
    LONG2,
    X,
    YRegions,
    regions_from_labels,
)
from .search import solve_stable

if TYPE_CHECKING:
    from skfem import MeshQuad1

    from ..templates import MeshHistory, RefinedMesh

log = logging.getLogger(__name__)


#: Template codes of faces made inside opened regions: 20 + the ordinary code of
#: the grid cell they come from (their parent face does not contain them exactly).
GRID_TEMPLATE_OFFSET = 20


@dataclass(frozen=True, eq=False)
class StableRefinedMesh:
    """The result of :func:`apply_stable`: a refined mesh and its y-regions.

    Attributes
    ----------
    refined : RefinedMesh
        Mesh, parent map, history, template codes (``20 + code`` inside opened
        regions), this round's new y-faces (``y_region``) and ``local``.
    regions : YRegions
        All y-regions of the output mesh (frozen ones carried over, new ones), the
        input of the next stable round.
    """

    refined: RefinedMesh
    regions: YRegions

    @property
    def mesh(self) -> MeshQuad1:
        """The refined mesh (``refined.mesh``)."""
        return self.refined.mesh

    @property
    def history(self) -> MeshHistory:
        """The refined mesh's history (``refined.history``), for the next round."""
        return self.refined.history


class _Bare:
    """Just the arrays :func:`apply_refinement` reads from a mesh."""

    def __init__(self, p, t):
        self.p, self.t = p, t
        self.boundaries = None
        self.subdomains = None


def _plain_solution(topo: QuadTopology, split: np.ndarray):
    from ..solution import RefinementSolution

    m = topo.n_faces
    problem = RefinementProblem(
        topology=topo,
        mandatory=split,
        forbidden=np.zeros(topo.n_edges, dtype=bool),
        y_costs=np.zeros((4, m)),
        allow_y=np.ones(m, dtype=bool),
        scheme="simple",
    )
    return RefinementSolution(
        problem=problem,
        split=split,
        y=np.zeros((0, 2), dtype=np.int64),
        objective=0.0,
        bound=0.0,
        solver="stable",
        seconds=0.0,
        optimal=True,
    )


def apply_stable(
    mesh: MeshQuad1, solution: StableSolution, *, history: MeshHistory | None = None
) -> StableRefinedMesh:
    """Refine with a stable solution: open regions become their parent's 2 x 2 grid.

    Faces outside opened regions get the ordinary templates; each opened region
    is replaced by its grid cells G0..G3 refined by the ordinary templates, the
    halves of its long edges unsplit. The pieces are joined along their shared
    edges (no point search).

    Parameters
    ----------
    mesh : MeshQuad1
        The mesh the problem was formulated on.
    solution : StableSolution
    history : MeshHistory, optional
        Of ``mesh``; None when it is the original mesh.

    Returns
    -------
    StableRefinedMesh
        The refined mesh with its parent map, history and template codes
        (``refined``) and every y-region of the output (``regions``).

    Raises
    ------
    InvalidProblemError
        ``mesh`` not a MeshQuad1, or not the mesh the solution was formulated on.
    """
    from skfem import MeshQuad1

    from ..templates import (
        MeshHistory,
        RefinedMesh,
        apply_refinement,
        facet_ids,
        inherit_subdomains,
    )

    prob = solution.problem
    topo = prob.topology
    p, t = topo.p, topo.t
    m, n = topo.n_faces, topo.n_vertices
    _require_mesh(mesh, "apply_stable")
    if not (np.array_equal(mesh.t, t) and np.array_equal(mesh.p, p)):
        # The templates build on the problem's own arrays; another mesh would be
        # ignored without a word.
        raise InvalidProblemError(
            "the solution was formulated on another mesh: mesh's points and cells must "
            f"be the problem's ({p.shape[1]} points, {m} cells)"
        )
    regions = prob.regions
    opened = np.flatnonzero(solution.opened)
    # The grid needs parametric corners; the ordinary templates keep their fast
    # path for an original mesh.
    hist = history if history is not None or not opened.size else MeshHistory.identity(p, t)
    in_open = np.zeros(m, dtype=bool)
    in_open[regions.faces[opened].ravel()] = True

    # The ordinary templates everywhere but in the opened regions, whose faces are
    # left out (the grid cells take their place) while their split edges still get
    # their points: the long edges' midpoints L1, L2 and the short edges' midpoints
    # are the grid's. Only the diagonal (c, v3) has no place in the grid.
    split_all = solution.split.copy()
    split_all[prob.region_edges[opened, DIAG]] = False
    out1 = apply_refinement(
        _Bare(p, t), _plain_solution(topo, split_all), history=history, omit=in_open
    )
    p1 = out1.mesh.p
    mid = np.full(topo.n_edges, -1, dtype=np.int64)
    split_ids = np.flatnonzero(split_all)
    mid[split_ids] = n + np.arange(split_ids.size)

    # Opened regions: the grid cells, refined like any four quads.
    ro = opened.size
    if ro:
        verts = regions.vertices[opened]
        re = prob.region_edges[opened]
        grid_param = _grid_param(hist.param, YRegions(regions.faces[opened], verts), t)
        a_faces = regions.faces[opened, 0]
        l_ids = np.stack([mid[re[:, LONG1]], mid[re[:, LONG2]]], axis=1)  # (Ro, 2)
        if np.any(l_ids < 0):  # pragma: no cover - an opened region splits its long edges
            raise SolverError("internal error: an opened region with an unsplit long edge")
        corners = hist.origin_corners[:, :, a_faces]  # (2, 4, Ro)
        p_g = p1
        roles = np.concatenate([verts, l_ids], axis=1)  # (Ro, 9)
        t_g = roles[:, GRID_CORNERS].reshape(4 * ro, 4).T
        topo_g = quad_topology_unchecked(p_g, t_g)
        vals = np.zeros((ro, 11), dtype=bool)
        vals[:, :9] = solution.split[re]
        vals[:, X] = solution.grid_x[opened]
        bits = vals[:, GRID_SLOTS].reshape(4 * ro, 4).T  # (4, 4 Ro)
        split_g = np.zeros(topo_g.n_edges, dtype=bool)
        split_g[topo_g.face_edges[bits]] = True
        hist_g = MeshHistory(
            origin=np.repeat(hist.origin[a_faces], 4),
            param=grid_param,
            origin_corners=np.repeat(corners, 4, axis=2),
        )
        out2 = apply_refinement(_Bare(p_g, t_g), _plain_solution(topo_g, split_g), history=hist_g)
        # Join: a split edge shared with the outside, or a long edge of another
        # opened region, has its midpoint already.
        n_g = p_g.shape[1]
        g_split = np.flatnonzero(split_g)
        g_cur = topo.find_edges(topo_g.edges[:, g_split].T)
        dup_target = np.where(g_cur >= 0, mid[np.maximum(g_cur, 0)], -1)
        n2 = out2.mesh.p.shape[1]
        remap = np.arange(n2, dtype=np.int64)
        new_ids = np.arange(n_g, n2)
        is_dup = np.zeros(n2, dtype=bool)
        is_dup[n_g + np.flatnonzero(dup_target >= 0)] = True
        keep_new = new_ids[~is_dup[n_g:]]
        remap[keep_new] = n_g + np.arange(keep_new.size)
        dup_pos = np.flatnonzero(dup_target >= 0)
        remap[n_g + dup_pos] = dup_target[dup_pos]
        fresh = (g_cur >= 0) & (dup_target < 0)
        mid[g_cur[fresh]] = remap[n_g + np.flatnonzero(fresh)]
        p_out = np.concatenate([p_g, out2.mesh.p[:, keep_new]], axis=1)
        t2 = remap[out2.mesh.t]
        t_out = np.concatenate([out1.mesh.t, t2], axis=1)
        g_parent = regions.faces[
            opened[np.arange(4 * ro) // 4], GRID_PARENT_ROLE[np.arange(4 * ro) % 4]
        ]
        parent = np.concatenate([out1.parent, g_parent[out2.parent]])
        origin = np.concatenate([out1.history.origin, out2.history.origin])
        param = np.concatenate([out1.history.param, out2.history.param], axis=2)
        ocorners = np.concatenate(
            [out1.history.origin_corners, out2.history.origin_corners], axis=2
        )
        template = np.concatenate(
            [out1.template, (out2.template + GRID_TEMPLATE_OFFSET).astype(np.int8)]
        )
        y2 = np.where(out2.y_region >= 0, out2.y_region + out1.n_y_regions, -1)
        y_region = np.concatenate([out1.y_region, y2])
        # Grid children: corners in their parent's reference square.
        m1 = out1.mesh.t.shape[1]
        child_param = out2.history.param  # (2, 4, K)
        par_param = hist.param[:, :, parent[m1:]]  # (2, 4, K)
        k = child_param.shape[2]
        points = child_param.transpose(0, 2, 1).reshape(2, -1)
        loc2 = (
            _pull_back(np.repeat(par_param, 4, axis=2), points, np.full(points.shape, 0.5), 30)
            .reshape(2, k, 4)
            .transpose(0, 2, 1)
        )
        local = np.concatenate([out1.local, loc2], axis=2)
    else:
        p_out, t_out = p1, out1.mesh.t
        parent = out1.parent
        origin, param = out1.history.origin, out1.history.param
        ocorners, template = out1.history.origin_corners, out1.template
        y_region, local = out1.y_region, out1.local

    # Named boundaries and subdomains, through the split edges' midpoints.
    boundaries = None
    named = getattr(mesh, "boundaries", None)
    if named:

        def pieces(facets: np.ndarray) -> np.ndarray:
            """The output edges ``(K', 2)`` the input edges ``facets`` became."""
            ends = topo.edges[:, facets]
            cut = mid[facets] >= 0
            return np.concatenate(
                [
                    ends[:, ~cut].T,
                    np.stack([ends[0, cut], mid[facets[cut]]], axis=1),
                    np.stack([mid[facets[cut]], ends[1, cut]], axis=1),
                ]
            )

        # The output boundary is the input boundary's pieces: enough to number
        # the output facets without building the output topology (a full sort).
        outer = pieces(np.flatnonzero(topo.boundary))
        boundaries = {
            name: np.sort(
                facet_ids(t_out, p_out.shape[1], outer, pieces(np.asarray(f, dtype=np.int64)))
            )
            for name, f in named.items()
        }
    subdomains = inherit_subdomains(getattr(mesh, "subdomains", None), parent, m)
    out_mesh = MeshQuad1(p_out, t_out, _boundaries=boundaries, _subdomains=subdomains)
    out_hist = MeshHistory(origin=origin, param=param, origin_corners=ocorners)
    refined = RefinedMesh(
        mesh=out_mesh,
        parent=parent,
        history=out_hist,
        template=template,
        y_region=y_region,
        solution=solution,
        local=local,
    )
    # Regions of the output: frozen ones (their faces were copied) and new ones.
    frozen = np.flatnonzero(~solution.opened)
    # A frozen region's faces are unsplit: one child each, found by its parent.
    carried_faces = np.searchsorted(out1.parent, regions.faces[frozen])
    new = regions_from_labels(t_out, param, y_region)
    next_regions = YRegions(
        faces=np.concatenate([carried_faces.reshape(-1, 3), new.faces]),
        vertices=np.concatenate([regions.vertices[frozen], new.vertices]),
    )
    return StableRefinedMesh(refined=refined, regions=next_regions)


def quad_topology_unchecked(p, t):
    from ..topology import quad_topology

    # A scratch mesh (the opened regions' grids): not kept, so that the loop's
    # meshes stay kept (quad_topology keeps two).
    return quad_topology(p, t, check=False, keep=False)


def refine_stable(
    mesh: MeshQuad1,
    split: EdgeSet,
    *,
    c: float | np.ndarray = 1.0,
    history: MeshHistory | None = None,
    regions: YRegions | None = None,
    forbid: EdgeSet | None = None,
    no_y: np.ndarray | None = None,
    method: str = "auto",
    time_limit: float = 60.0,
    topology: QuadTopology | None = None,
    gap: float = 0.0,
    check_history: bool = True,
) -> StableRefinedMesh:
    """Formulate, solve and apply one stable round.

    Parameters
    ----------
    mesh : skfem.MeshQuad1
    split : (E,) bool array or edge ids
        The mandatory set S (edges as ``mesh.facets``).
    c, forbid, no_y, history, regions
        As for :func:`formulate_stable`.
    method : {"auto", "tjoin", "milp"}
        As for :func:`solve_stable`; ``time_limit`` bounds it, ``gap`` is its
        relative optimality tolerance (0: the optimum).
    topology : QuadTopology, optional
        ``mesh``'s topology, if already built.
    check_history : bool
        As for :func:`formulate_stable`.

    Returns
    -------
    StableRefinedMesh
        ``.refined`` (RefinedMesh, its ``solution`` a :class:`StableSolution`) and
        ``.regions`` for the next round: pass ``history=out.history,
        regions=out.regions`` with ``out.mesh``.

    Raises
    ------
    InvalidProblemError, InfeasibleRefinementError
        From :func:`formulate_stable`; also when ``mesh`` is not a MeshQuad1.
    SolverError
        The search found no refinement within its limits.
    """
    from ..formulation import as_topology

    _require_mesh(mesh, "refine_stable")  # before the solve, which apply_stable would waste
    _check_gap(gap)
    topo = topology if topology is not None else as_topology(mesh)
    problem = formulate_stable(
        topo,
        split,
        c=c,
        forbid=forbid,
        no_y=no_y,
        history=history,
        regions=regions,
        check_history=check_history,
    )
    solution = solve_stable(problem, method, time_limit=time_limit, gap=gap)
    return apply_stable(mesh, solution, history=history)
