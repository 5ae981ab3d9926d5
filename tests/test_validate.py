"""validate_refinement: accepts real refinements, names the culprit of broken ones."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from skfem import MeshQuad1

import fem_adapt.validate as validate_mod
from fem_adapt import InvalidMeshError, formulate, naive_solution, quad_topology, solve
from fem_adapt.meshes import annulus, grid, jittered_grid
from fem_adapt.templates import apply_refinement
from fem_adapt.validate import MeshReport, mesh_report, validate_refinement


def ccw_grid(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Counter-clockwise unit-spaced grid [0, nx] x [0, ny] as (p, t)."""
    x, y = np.meshgrid(np.arange(nx + 1.0), np.arange(ny + 1.0), indexing="ij")
    p = np.vstack([x.ravel(), y.ravel()])
    idx = np.arange(p.shape[1]).reshape(nx + 1, ny + 1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    t = np.vstack(
        [idx[i, j].ravel(), idx[i + 1, j].ravel(), idx[i + 1, j + 1].ravel(), idx[i, j + 1].ravel()]
    )
    return p, t


def refine(mesh, split, scheme="simple", naive=False, c=1.0):
    problem = formulate(mesh, split, c=c, scheme=scheme)
    solution = naive_solution(problem) if naive else solve(problem)
    return apply_refinement(mesh, solution), solution


def pairs_of(mesh, edge_ids) -> np.ndarray:
    return np.asarray(mesh.facets[:, edge_ids].T)


# ---------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------


def test_report_of_a_2x2_grid():
    report = mesh_report(grid(2, 2))
    assert report.faces == 4
    assert report.vertices == 9
    assert report.edges == 12
    assert report.valence_histogram == {4: 1}
    assert report.boundary_valence_histogram == {2: 4, 3: 4}
    assert report.area == pytest.approx(1.0)
    assert report.boundary_length == pytest.approx(4.0)
    assert report.min_angle_deg == pytest.approx(90.0)
    assert report.max_angle_deg == pytest.approx(90.0)
    assert report.orientation == -1  # skfem's init_tensor cells are clockwise


def test_report_area_positive_for_both_orientations():
    p, t = ccw_grid(3, 2)
    ccw = mesh_report((p, t), y=7)
    cw = mesh_report((p, t[::-1]))
    assert ccw.orientation == 1 and cw.orientation == -1
    assert ccw.area == pytest.approx(6.0) and cw.area == pytest.approx(6.0)
    assert ccw.y == 7


def test_report_as_dict_is_json():
    d = mesh_report(jittered_grid(4, 3, seed=1), y=2).as_dict()
    text = json.dumps(d)
    assert json.loads(text)["faces"] == 12
    assert set(d) >= {"faces", "vertices", "valence_histogram", "y", "min_angle_deg", "area"}
    assert isinstance(MeshReport(faces=1, vertices=4, edges=4).as_dict(), dict)


def test_min_angle_of_a_rhombus():
    s = np.sqrt(3) / 2
    p = np.array([[0, 0], [1, 0], [1.5, s], [0.5, s]], float).T
    t = np.array([[0, 1, 2, 3]]).T
    report = mesh_report((p, t))
    assert report.min_angle_deg == pytest.approx(60.0)
    assert report.max_angle_deg == pytest.approx(120.0)


# ---------------------------------------------------------------------------
# good refinements pass
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("scheme, pieces", [("simple", 2), ("three", 3)])
@pytest.mark.parametrize("naive", [False, True])
@pytest.mark.parametrize(
    "mesh",
    [grid(4, 3), jittered_grid(5, 4, seed=3), annulus(12, 3)[0]],
    ids=["grid", "jittered", "annulus"],
)
def test_real_refinements_validate(mesh, scheme, pieces, naive):
    topo = quad_topology(mesh.p, mesh.t)
    split = np.flatnonzero(topo.boundary)[::3]
    refined, solution = refine(mesh, split, scheme=scheme, naive=naive)
    report = validate_refinement(
        refined,
        reference=mesh,
        mandatory_pairs=pairs_of(mesh, split),
        y=solution.n_y,
        subdivision=pieces,
    )
    assert report.faces == refined.mesh.t.shape[1]
    assert report.vertices == refined.mesh.p.shape[1]
    assert report.y == solution.n_y
    assert report.area == pytest.approx(mesh_report(mesh).area, rel=1e-12)
    assert 0 < report.min_angle_deg <= 90
    # Refining at thirds leaves no vertex at the midpoint of a split edge.
    if pieces == 3:
        with pytest.raises(InvalidMeshError, match="not split into 2 equal parts"):
            validate_refinement(
                refined, reference=mesh, mandatory_pairs=pairs_of(mesh, split), subdivision=2
            )


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    nx=st.integers(1, 5),
    ny=st.integers(1, 5),
    seed=st.integers(0, 2**16),
    scheme=st.sampled_from(["simple", "three"]),
    c=st.sampled_from([0.0, 0.5, 1.0, 3.0]),
)
def test_random_refinements_validate(nx, ny, seed, scheme, c):
    mesh = jittered_grid(nx, ny, seed=seed) if nx > 1 and ny > 1 else grid(nx, ny)
    n_edges = mesh.facets.shape[1]
    rng = np.random.default_rng(seed)
    split = np.unique(rng.integers(0, n_edges, size=rng.integers(1, 4)))
    refined, solution = refine(mesh, split, scheme=scheme, c=c)
    validate_refinement(
        refined,
        reference=mesh,
        mandatory_pairs=pairs_of(mesh, split),
        y=solution.n_y,
        subdivision=2 if scheme == "simple" else 3,
    )


def test_refined_meshquad1_and_tuple_inputs_are_accepted():
    mesh = grid(3, 3)
    refined, _ = refine(mesh, [0])
    a = validate_refinement(refined, reference=mesh)
    # A RefinedMesh brings its y count; bare arrays are told it.
    y = refined.n_y_regions
    assert a.y == y > 0
    b = validate_refinement(refined.mesh, reference=(mesh.p, mesh.t), y=y)
    c = validate_refinement((refined.mesh.p, refined.mesh.t), reference=mesh, y=y)
    assert a == b == c
    assert validate_refinement(refined.mesh, reference=mesh).y == 0


def test_repeated_refinement_validates_against_the_original():
    mesh = jittered_grid(4, 4, seed=5)
    first, _ = refine(mesh, [0, 5])
    second_problem = formulate(first.mesh, [1, 2, 3])
    second = apply_refinement(first.mesh, solve(second_problem), history=first.history)
    validate_refinement(second, reference=mesh)
    validate_refinement(second, reference=first.mesh)


# ---------------------------------------------------------------------------
# broken meshes are caught, naming the culprit
# ---------------------------------------------------------------------------


def hanging_node_mesh():
    """A 1x2 coarse cell next to two 1x1 fine cells: vertex 4 hangs on edge (1, 2)."""
    p = np.array([[0, 0], [1, 0], [1, 2], [0, 2], [1, 1], [2, 0], [2, 1], [2, 2]], float).T
    t = np.array([[0, 1, 2, 3], [1, 5, 6, 4], [4, 6, 7, 2]]).T
    reference = (np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float).T, np.array([[0, 1, 2, 3]]).T)
    return p, t, reference


def test_hanging_node_is_caught():
    p, t, reference = hanging_node_mesh()
    # Topologically this mesh is fine: every edge has at most two cells.
    quad_topology(p, t)
    with pytest.raises(
        InvalidMeshError, match=r"not conforming: vertex 4 .* hangs on edge \(1, 2\)"
    ):
        validate_refinement((p, t))
    with pytest.raises(InvalidMeshError, match="hangs"):
        validate_refinement((p, t), reference=reference)


def test_hanging_node_is_caught_in_a_clockwise_mesh():
    p, t, _ = hanging_node_mesh()
    with pytest.raises(InvalidMeshError, match=r"vertex 4 .* hangs"):
        validate_refinement((p, t[::-1]))


def test_hanging_node_boundary_length_check(monkeypatch):
    """Without the geometric test, the boundary length still gives it away."""
    p, t, reference = hanging_node_mesh()
    monkeypatch.setattr(validate_mod, "_FOLD_ANGLE", -1.0)
    validate_refinement((p, t))  # no reference: nothing else notices
    with pytest.raises(InvalidMeshError, match="boundary length 12 differs .* 8"):
        validate_refinement((p, t), reference=reference)


def test_t_junction_next_to_a_split_cell_is_caught():
    """Face 0 of a 2x1 grid split in two, face 1 left coarse: a T-junction."""
    p, t = ccw_grid(2, 1)  # vertex (i, j) is 2 * i + j; faces [0, 2, 3, 1], [2, 4, 5, 3]
    mid_left, mid_right = p.shape[1], p.shape[1] + 1  # (0, 0.5) and (1, 0.5)
    p = np.hstack([p, [[0.0, 1.0], [0.5, 0.5]]])
    t = np.array([[0, 2, mid_right, mid_left], [mid_left, mid_right, 3, 1], [2, 4, 5, 3]]).T
    with pytest.raises(InvalidMeshError, match=rf"vertex {mid_right} .* hangs on edge \(2, 3\)"):
        validate_refinement((p, t), reference=ccw_grid(2, 1))


def test_inverted_cell_is_caught():
    p, t = ccw_grid(3, 3)
    centre = 5  # interior vertex (1, 1)
    assert np.allclose(p[:, centre], [1, 1])
    p = p.copy()
    p[:, centre] = [2.5, 2.5]  # past the opposite corners of its cells
    with pytest.raises(InvalidMeshError, match=r"cells \[.*\] are inverted, non-convex or degen"):
        validate_refinement((p, t))


def test_bow_tie_cell_is_caught():
    p, t = ccw_grid(2, 2)
    t = t.copy()
    t[[1, 2], 3] = t[[2, 1], 3]  # self-intersecting corner order in cell 3
    with pytest.raises(InvalidMeshError, match=r"cell 3"):
        validate_refinement((p, t))


def test_mixed_orientation_is_caught():
    p, t = ccw_grid(3, 2)
    t = t.copy()
    t[:, 4] = t[::-1, 4]  # cell 4 turns clockwise
    with pytest.raises(
        InvalidMeshError, match=r"cells \[4\] are inverted: their orientation is clock"
    ):
        validate_refinement((p, t))


def test_lost_area_is_caught():
    p, t = ccw_grid(3, 3)
    # Drop the corner cell at (2, 2)-(3, 3) and its now unused corner vertex: an
    # L-shape has the same perimeter as the square, only the area tells.
    corner = int(np.flatnonzero((p[0] == 3) & (p[1] == 3))[0])
    keep = ~np.any(t == corner, axis=0)
    t = t[:, keep]
    p = np.delete(p, corner, axis=1)
    t = np.where(t > corner, t - 1, t)
    validate_refinement((p, t))  # a valid mesh in its own right
    with pytest.raises(InvalidMeshError, match="total area 8 differs from the input's 9"):
        validate_refinement((p, t), reference=ccw_grid(3, 3))


def test_moved_boundary_is_caught():
    p, t = ccw_grid(2, 2)
    p2 = p.copy()
    p2[0, 1] = -0.5  # boundary vertex (0, 1) pushed outwards: cells stay convex
    validate_refinement((p2, t))
    with pytest.raises(InvalidMeshError, match="total area 4.5 differs from the input's 4"):
        validate_refinement((p2, t), reference=(p, t))


def test_unsplit_mandatory_edge_is_caught():
    mesh = grid(3, 3)
    refined, _ = refine(mesh, [0])
    topo = quad_topology(mesh.p, mesh.t)
    # An edge far from the split edge 0, in another strip, stays an edge.
    survivors = quad_topology(refined.mesh.p, refined.mesh.t).edges
    keys = set(map(tuple, survivors.T.tolist()))
    untouched = [e for e in range(topo.n_edges) if tuple(topo.edges[:, e]) in keys]
    assert untouched
    e = untouched[0]
    a, b = topo.edges[:, e]
    validate_refinement(refined, reference=mesh, mandatory_pairs=pairs_of(mesh, [0]))
    with pytest.raises(InvalidMeshError, match=rf"mandatory edge \({a}, {b}\) was not split"):
        validate_refinement(refined, reference=mesh, mandatory_pairs=pairs_of(mesh, [0, e]))


def test_unsplit_mandatory_edge_hand_built():
    p, t = ccw_grid(1, 1)  # 0 (0,0), 1 (0,1), 2 (1,0), 3 (1,1)
    # Split the bottom edge (0, 2) and the top edge (1, 3): two cells side by side.
    p2 = np.hstack([p, [[0.5, 0.5], [0.0, 1.0]]])
    t2 = np.array([[0, 4, 5, 1], [4, 2, 3, 5]]).T
    validate_refinement((p2, t2), reference=(p, t), mandatory_pairs=[[0, 2], [3, 1]], subdivision=2)
    with pytest.raises(InvalidMeshError, match=r"mandatory edge \(0, 1\) was not split"):
        validate_refinement((p2, t2), reference=(p, t), mandatory_pairs=[[0, 2], [0, 1]])


def test_off_centre_split_is_caught():
    p, t = ccw_grid(1, 1)
    p2 = np.hstack([p, [[0.4, 0.4], [0.0, 1.0]]])
    t2 = np.array([[0, 4, 5, 1], [4, 2, 3, 5]]).T
    validate_refinement((p2, t2), reference=(p, t), mandatory_pairs=[[0, 2]])
    with pytest.raises(InvalidMeshError, match=r"\(0, 2\) is not split into 2 equal parts"):
        validate_refinement((p2, t2), reference=(p, t), mandatory_pairs=[[0, 2]], subdivision=2)


def test_renumbered_input_vertices_are_caught():
    p, t = ccw_grid(1, 1)
    p2 = np.hstack([p, [[0.5, 0.5], [0.0, 1.0]]])
    t2 = np.array([[0, 4, 5, 1], [4, 2, 3, 5]]).T
    perm = np.array([1, 0, 2, 3, 4, 5])  # swap vertices 0 and 1
    inv = np.argsort(perm)
    with pytest.raises(InvalidMeshError, match=r"does not keep the input vertices: .*\[0, 1\]"):
        validate_refinement((p2[:, perm], inv[t2]), reference=(p, t), mandatory_pairs=[[0, 2]])


def test_mandatory_pair_out_of_range():
    p, t = ccw_grid(1, 1)
    with pytest.raises(InvalidMeshError, match="outside 0..3"):
        validate_refinement((p, t), reference=(p, t), mandatory_pairs=[[0, 7]])


def test_non_quad_cells_are_rejected():
    p = np.array([[0, 0], [1, 0], [0, 1]], float).T
    with pytest.raises(InvalidMeshError, match=r"quads .*\(3, 1\)"):
        validate_refinement((p, np.array([[0, 1, 2]]).T))


def test_non_manifold_edge_is_caught():
    # Three quads share edge (0, 1); the third overlaps the first.
    p = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [1, -1], [0, -1], [1, 0.5], [0, 0.5]], float).T
    t = np.array([[0, 1, 2, 3], [1, 0, 5, 4], [0, 1, 6, 7]]).T
    with pytest.raises(InvalidMeshError, match=r"non-manifold: edge \(0, 1\) is shared by 3"):
        validate_refinement((p, t))


def test_unused_point_is_caught():
    p, t = ccw_grid(1, 1)
    with pytest.raises(InvalidMeshError, match=r"points \[4\] are used by no quad"):
        validate_refinement((np.hstack([p, [[5.0], [5.0]]]), t))


def test_duplicate_point_is_caught():
    p, t = ccw_grid(2, 1)  # faces [0, 2, 3, 1], [2, 4, 5, 3]
    p = np.hstack([p, p[:, 2:3]])  # point 6 duplicates point 2 ...
    t = t.copy()
    t[0, 1] = 6  # ... and face 1 uses it: the faces no longer share an edge
    with pytest.raises(InvalidMeshError, match="points 2 and 6 are duplicates"):
        validate_refinement((p, t))


def test_not_a_mesh():
    with pytest.raises(InvalidMeshError, match="expected a RefinedMesh"):
        validate_refinement(42)


def test_meshquad1_report_matches_tuple():
    m = jittered_grid(3, 3, seed=2)
    assert mesh_report(m) == mesh_report((m.p, m.t)) == mesh_report(MeshQuad1(m.p, m.t))


def test_aspect_ratios_of_rectangles_and_their_rotations():
    from fem_adapt.validate import aspect_ratios

    p = np.array(
        [[0.0, 4.0, 4.0, 0.0, 5.0, 6.0, 6.0, 5.0], [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0]]
    )
    t = np.array([[0, 1, 2, 3], [4, 5, 6, 7]]).T
    np.testing.assert_allclose(aspect_ratios(p, t), [4.0, 1.0])
    # Where the cell starts, and a rotation of the plane, change nothing.
    np.testing.assert_allclose(aspect_ratios(p, np.roll(t, 1, axis=0)), [4.0, 1.0])
    c, s = np.cos(0.7), np.sin(0.7)
    np.testing.assert_allclose(aspect_ratios(np.array([[c, -s], [s, c]]) @ p, t), [4.0, 1.0])


def test_no_y_in_thin_quads_keeps_the_airfoils_corners():
    """With y barred from quads of aspect ratio over 2, the airfoil's refinement
    places every y in a quad of aspect ratio at most 2 and keeps corners of
    tens of degrees (0.006 degrees without)."""
    from pathlib import Path

    from fem_adapt.io import read_mesh
    from fem_adapt.templates import apply_refinement
    from fem_adapt.validate import aspect_ratios

    mesh = read_mesh(Path(__file__).parent / "data" / "n0012_113-33.su2")
    topo = quad_topology(mesh.p, mesh.t)
    split = np.zeros(topo.n_edges, dtype=bool)
    split[mesh.boundaries["airfoil"]] = True
    aspect = aspect_ratios(mesh.p, mesh.t)
    free = solve(formulate(topo, split, c=10.0))
    barred = solve(formulate(topo, split, c=10.0, no_y=aspect > 2))
    assert barred.y.size and np.all(aspect[barred.y[:, 0]] <= 2)
    assert np.any(aspect[free.y[:, 0]] > 2)
    angle = {
        name: mesh_report(apply_refinement(mesh, sol).mesh).min_angle_deg
        for name, sol in (("free", free), ("barred", barred))
    }
    assert angle["barred"] > 20 > 1 > angle["free"], angle


def test_mandatory_pairs_in_the_wrong_layout_or_off_the_input_are_errors():
    """(2, K) pairs were reshaped into other pairs and could pass; pairs that are
    not edges of the input passed as well."""
    mesh = grid(4, 4)
    topo = quad_topology(mesh.p, mesh.t)
    split = np.zeros(topo.n_edges, dtype=bool)
    split[[0, 7]] = True
    solution = solve(formulate(mesh, split))
    refined = apply_refinement(mesh, solution)
    validate_refinement(refined, reference=mesh, mandatory_pairs=mesh.facets[:, split].T)
    wrong = mesh.facets[:, np.flatnonzero(~solution.split)[:4]]  # (2, 4): not split
    with pytest.raises(InvalidMeshError, match=r"shape \(K, 2\), got \(2, 4\)"):
        validate_refinement(refined, reference=mesh, mandatory_pairs=wrong)
    with pytest.raises(InvalidMeshError, match="was not split"):
        validate_refinement(refined, reference=mesh, mandatory_pairs=wrong.T)
    with pytest.raises(InvalidMeshError, match="not edges of the reference mesh"):
        validate_refinement(refined, reference=mesh, mandatory_pairs=[[0, 24]])


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("zero_one", "looks like a 0/1 mask"),
        ("pairs", r"must be 1-D edge indices .* got shape \(2, 2\)"),
    ],
)
def test_s_as_integers_that_mean_something_else_is_an_error(value, message):
    mesh = grid(4, 4)
    n = mesh.facets.shape[1]
    s = np.r_[1, np.zeros(n - 1, dtype=int)] if value == "zero_one" else mesh.facets[:, :2]
    from fem_adapt.errors import InvalidProblemError

    with pytest.raises(InvalidProblemError, match=message):
        formulate(mesh, s)


@pytest.mark.parametrize("no_y", [[-1], [1.5], np.ones(1, dtype=bool), [10**6]])
def test_stable_no_y_is_checked_like_formulates(no_y):
    from fem_adapt.errors import InvalidProblemError
    from fem_adapt.stable import refine_stable

    mesh = grid(4, 4)
    with pytest.raises(InvalidProblemError, match="no_y"):
        refine_stable(mesh, [0, 7], no_y=no_y)


def test_float_cell_indices_are_refused_not_truncated():
    from fem_adapt.validate import aspect_ratios

    mesh = grid(3, 3)
    t = mesh.t.astype(float) + 0.3
    with pytest.raises(InvalidMeshError, match="cell indices must be integers"):
        quad_topology(mesh.p, t)
    with pytest.raises(InvalidMeshError, match="cell indices must be integers"):
        formulate((mesh.p, t), [0])
    with pytest.raises(InvalidMeshError, match="cell indices must be integers"):
        aspect_ratios(mesh.p, t)
    with pytest.raises(InvalidMeshError, match=r"expected p \(2, N\) and t \(4, M\)"):
        aspect_ratios(mesh.p, mesh.t.T)


def test_coordinates_whose_products_overflow_are_refused():
    """A grid scaled by 1e200 had passed the input checks and then been called
    inverted, naming cells of the refined mesh."""
    from fem_adapt import InvalidMeshError, check_quad_mesh

    m = grid(4, 4)
    check_quad_mesh(1e140 * m.p, m.t)  # large but safe
    with pytest.raises(InvalidMeshError, match=r"coordinates up to 1e\+200, expected at most"):
        check_quad_mesh(1e200 * m.p, m.t)
    with pytest.raises(InvalidMeshError, match="rescale"):
        formulate(MeshQuad1(-1e160 * m.p, m.t), [0])


def test_split_points_of_later_rounds_follow_the_original_maps():
    """Three simple rounds on the star mesh (bilinear quads): the third splits
    edges of y-children, whose points the templates place through the ORIGINAL
    quad's map, about 1e-7 of the edge's length off the straight edge. With the
    input's history the check expects them there; on the chord it does not."""
    from pathlib import Path

    from fem_adapt.io import read_mesh
    from fem_adapt.templates import apply_refinement

    mesh = read_mesh(Path(__file__).parent / "data" / "star.vtk")
    history = None
    for round_ in range(3):
        topo = quad_topology(mesh.p, mesh.t)
        mid = topo.p[:, topo.edges].mean(axis=1)
        split = mid[0] > 0
        refined = apply_refinement(mesh, solve(formulate(topo, split, c=1.0)), history=history)
        pairs = topo.edges[:, split].T
        validate_refinement(
            refined, reference=mesh, mandatory_pairs=pairs, subdivision=2, history=history
        )
        if round_ == 2:
            with pytest.raises(InvalidMeshError, match="is not split into 2 equal parts"):
                validate_refinement(refined, reference=mesh, mandatory_pairs=pairs, subdivision=2)
            # The output's history instead of the input's: named, not blamed on the mesh.
            with pytest.raises(InvalidMeshError, match="the reference mesh has"):
                validate_refinement(
                    refined, reference=mesh, mandatory_pairs=pairs, subdivision=2,
                    history=refined.history,
                )  # fmt: skip
        mesh, history = refined.mesh, refined.history


@pytest.mark.parametrize("offset", [1e5, 1e6, 1e8])
def test_translated_mesh_far_from_the_origin_validates(offset):
    """Coordinates near 1e5 round new points to ~1e-11: the area and length
    checks allow for that instead of reporting overlapping cells."""
    from pathlib import Path

    from fem_adapt.io import read_mesh
    from fem_adapt.templates import apply_refinement

    star = read_mesh(Path(__file__).parent / "data" / "star.vtk")
    mesh = MeshQuad1(star.p + offset, star.t)
    topo = quad_topology(mesh.p, mesh.t)
    split = np.ones(topo.n_edges, dtype=bool)
    refined = apply_refinement(mesh, solve(formulate(topo, split, c=1.0)))
    validate_refinement(refined, reference=mesh, mandatory_pairs=topo.edges.T, subdivision=2)


def test_formulate_refuses_an_input_with_a_hanging_vertex():
    """The right cell is split in two, the left one not: vertex 6 hangs on edge
    (1, 4). The cells pass their own checks; the input check names the vertex."""
    p = np.array([[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1], [1, 0.5], [2, 0.5]], float).T
    t = np.array([[0, 1, 4, 3], [1, 2, 7, 6], [6, 7, 5, 4]]).T
    with pytest.raises(InvalidMeshError, match=r"vertex 6 at \(1, 0.5\) hangs on edge \(1, 4\)"):
        formulate((p, t), [0])
    with pytest.raises(InvalidMeshError, match="hangs on edge"):
        formulate(MeshQuad1(p, t), [0])


def test_far_from_the_origin_a_moved_boundary_point_is_still_caught():
    """The rounding allowance far from the origin counts the boundary only: a new
    boundary point pushed out by 1e-6 (1e5 times its rounding) fails."""
    from fem_adapt.templates import apply_refinement

    base = grid(32, 32)
    mesh = MeshQuad1(base.p + 1e5, base.t)
    topo = quad_topology(mesh.p, mesh.t)
    refined = apply_refinement(mesh, solve(formulate(topo, np.ones(topo.n_edges, bool), c=1.0)))
    validate_refinement(refined, reference=mesh)
    p = refined.mesh.p.copy()
    bottom = np.flatnonzero((p[1] == 1e5) & (np.arange(p.shape[1]) >= mesh.p.shape[1]))
    p[1, bottom[3]] -= 1e-6
    with pytest.raises(InvalidMeshError, match="total area"):
        validate_refinement((p, refined.mesh.t), reference=mesh)


def test_topologies_of_recent_meshes_are_kept_for_the_same_frozen_arrays():
    from fem_adapt.errors import InvalidMeshError
    from fem_adapt.topology import quad_topology

    mesh = grid(5, 4)
    p, t = np.array(mesh.p), np.array(mesh.t)
    first = quad_topology(p, t)
    assert not p.flags.writeable and not t.flags.writeable  # the build froze them
    assert quad_topology(p, t) is first and quad_topology(p, t, check=False) is first
    # Other arrays with the same values, or the same ones made writable again: built anew.
    assert quad_topology(p.copy(), t.copy()) is not first
    x0 = float(p[0, 0])
    p.setflags(write=True)
    p[0, 0] -= 0.01
    moved = quad_topology(p, t)
    assert moved is not first and moved.p[0, 0] == x0 - 0.01
    # Only the last two meshes are kept.
    others = [(np.array(m.p), np.array(m.t)) for m in (grid(2, 2), grid(3, 2))]
    for pair in others:
        quad_topology(*pair)
    assert quad_topology(p, t) is not moved
    # A topology built unchecked is checked when a checked one is asked for.
    extra_p = np.hstack([np.array(mesh.p), [[9.0], [9.0]]])  # an unused vertex
    extra_t = np.array(mesh.t)
    unchecked = quad_topology(extra_p, extra_t, check=False)
    with pytest.raises(InvalidMeshError, match="used by no quad"):
        quad_topology(extra_p, extra_t)
    assert quad_topology(extra_p, extra_t, check=False) is unchecked


def test_the_loop_builds_each_meshs_topology_once(monkeypatch):
    """Refinement, validation as output, next refinement, validation as reference:
    one build per mesh (the stable templates' scratch grid is not kept)."""
    import fem_adapt.topology as topology
    from cases.lshape import make_case
    from fem_adapt.adapt import adapt

    built = []
    real = topology.QuadTopology

    def counting(**fields):  # quad_topology's one construction of a topology
        built.append(fields["t"].shape[1])
        return real(**fields)

    monkeypatch.setattr(topology, "QuadTopology", counting)
    case = make_case("Q1")
    result = adapt(case.problem, case.mesh, rounds=5)
    sizes = [r["elements"] for r in result.rows]
    # Every mesh solved once its topology is built, and the last refined one (not solved).
    kept = [n for n in built if n in sizes or n == result.rows[-1]["refined_elements"]]
    assert sorted(kept) == sorted(set(kept)) and set(sizes) <= set(kept)


def test_a_mesh_too_small_for_floats_is_refused_naming_its_extent():
    from fem_adapt import check_quad_mesh

    mesh = grid(3, 3)
    with pytest.raises(InvalidMeshError, match=r"spans only 1e-120, expected at least 1e-100"):
        check_quad_mesh(mesh.p * 1e-120, mesh.t)
    check_quad_mesh(mesh.p * 1e-90, mesh.t)  # small, and fine
    # Before: every cell's corner Jacobians underflowed to 0 ("degenerate").
    with pytest.raises(InvalidMeshError, match="spans only"):
        formulate(MeshQuad1(mesh.p * 1e-200, mesh.t), [0])


def test_cells_too_thin_for_their_coordinates_are_refused_before_the_refinement():
    from fem_adapt.topology import check_resolution

    mesh = grid(3, 3)
    far = MeshQuad1(mesh.p * 3e-9 + 1e6, mesh.t)  # cells of 1e-9 at 1e6: 1e-15 of them
    with pytest.raises(InvalidMeshError, match=r"cells \[0, 1, .*too thin for their coordinates"):
        formulate(far, [0])
    # The same cells at the origin, or ten times larger there, are fine.
    check_resolution(quad_topology(mesh.p * 3e-9, mesh.t))
    check_resolution(quad_topology(mesh.p * 3e-5 + 1e6, mesh.t))
