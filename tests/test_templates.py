"""Refinement templates: geometry, conformity, inheritance and history composition.

Expected children are written out by hand in the reference square (independently of
the tables in ``fem_adapt.templates``) and rotated here, so a wrong table entry, a
wrong rotation or a wrong placement map makes these tests fail.
"""

from __future__ import annotations

import dataclasses
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from skfem import MeshQuad1

from fem_adapt.errors import InvalidProblemError
from fem_adapt.formulation import formulate
from fem_adapt.solution import make_solution
from fem_adapt.templates import MeshHistory, RefinedMesh, apply_refinement
from fem_adapt.topology import corner_cross_products, quad_topology

H, T1, T2 = Fraction(1, 2), Fraction(1, 3), Fraction(2, 3)
V0, V1, V2, V3 = (0, 0), (1, 0), (1, 1), (0, 1)

# code -> (split local edges in canonical position, children in the reference square)
SIMPLE = {
    0: ((), [[V0, V1, V2, V3]]),
    1: ((0, 2), [[V0, (H, 0), (H, 1), V3], [(H, 0), V1, V2, (H, 1)]]),
    2: (
        (0, 1),
        [[V1, (1, H), (H, H), (H, 0)], [(1, H), V2, V3, (H, H)], [(H, 0), (H, H), V3, V0]],
    ),
    3: (
        (0, 1, 2, 3),
        [
            [V0, (H, 0), (H, H), (0, H)],
            [V1, (1, H), (H, H), (H, 0)],
            [V2, (H, 1), (H, H), (1, H)],
            [V3, (0, H), (H, H), (H, 1)],
        ],
    ),
}
_B1, _B2, _R1, _R2 = (T1, 0), (T2, 0), (1, T1), (1, T2)
_P, _Q = (T2, T1), (T1, T2)
THREE = {
    10: ((), [[V0, V1, V2, V3]]),
    11: (
        (0, 2),
        [[V0, _B1, (T1, 1), V3], [_B1, _B2, (T2, 1), (T1, 1)], [_B2, V1, V2, (T2, 1)]],
    ),
    12: (
        (0, 1),
        [
            [_B2, V1, _R1, _P],
            [_B1, _B2, _P, _Q],
            [_P, _R1, _R2, _Q],
            [V0, _B1, _Q, V3],
            [_Q, _R2, V2, V3],
        ],
    ),
    13: (
        (0, 1, 2, 3),
        [
            [
                (Fraction(i, 3), Fraction(j, 3)),
                (Fraction(i + 1, 3), Fraction(j, 3)),
                (Fraction(i + 1, 3), Fraction(j + 1, 3)),
                (Fraction(i, 3), Fraction(j + 1, 3)),
            ]
            for i in range(3)
            for j in range(3)
        ],
    ),
    14: (
        (0,),
        [
            [V0, _B1, (T1, H), V3],
            [_B1, _B2, (T2, H), (T1, H)],
            [_B2, V1, V2, (T2, H)],
            [(T1, H), (T2, H), V2, V3],
        ],
    ),
    15: (
        (0, 1, 2),
        [
            [V0, _B1, (T1, 1), V3],
            [_B1, _B2, (T2, 1), (T1, 1)],
            [V1, _R1, (Fraction(5, 6), T1), _B2],
            [_R1, _R2, (Fraction(5, 6), T2), (Fraction(5, 6), T1)],
            [_R2, V2, (T2, 1), (Fraction(5, 6), T2)],
            [(Fraction(5, 6), T1), (Fraction(5, 6), T2), (T2, 1), _B2],
        ],
    ),
}
# Interior (new, not on an edge) vertices: how many, and how many of valence 3.
INTERIOR = {0: (0, 0), 1: (0, 0), 2: (1, 1), 3: (1, 0)}
INTERIOR |= {10: (0, 0), 11: (0, 0), 12: (2, 1), 13: (4, 0), 14: (2, 2), 15: (2, 2)}

CASES = [("simple", code, r) for code in SIMPLE for r in range(4)]
CASES += [("three", code, r) for code in THREE for r in range(4)]

UNIT = np.array([[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
TRAPEZOID = np.array([[0.0, 3.0, 2.0, 0.5], [0.0, 0.0, 1.5, 1.5]])
GENERAL = np.array([[0.0, 2.0, 2.5, 0.3], [0.0, 0.2, 1.8, 1.5]])  # no two sides parallel
CCW = np.array([[0], [1], [2], [3]])
CW = CCW[::-1].copy()
QUADS = {
    "unit-ccw": (UNIT, CCW),
    "unit-cw": (UNIT, CW),
    "trapezoid-ccw": (TRAPEZOID, CCW),
    "trapezoid-cw": (TRAPEZOID, CW),
    "general-ccw": (GENERAL, CCW),
}


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def rotate(point, r):
    x, y = Fraction(point[0]), Fraction(point[1])
    for _ in range(r):
        x, y = 1 - y, x
    return (x, y)


def expected_children(scheme, code, r):
    split, children = (SIMPLE if scheme == "simple" else THREE)[code]
    local = sorted({(k + r) % 4 for k in split})
    return local, [[rotate(q, r) for q in child] for child in children]


def bilinear(corners, a, b):
    """Map of one quad ``corners`` (2, 4) at reference points ``a, b`` (scalars or arrays)."""
    w = ((1 - a) * (1 - b), a * (1 - b), a * b, (1 - a) * b)
    return sum(np.multiply.outer(corners[:, j], w[j]) for j in range(4))


def map_corners(corners, param):
    """Map of quads ``corners`` (2, 4, M) at the parametric corners ``param`` (2, 4, M)."""
    a, b = param
    w = ((1 - a) * (1 - b), a * (1 - b), a * b, (1 - a) * b)
    return sum(corners[:, j, None, :] * w[j] for j in range(4))


def canonical(quads):
    """Children as a sorted list of corner tuples, each cyclically shifted to start lowest.

    Keeps the rotational sense, so a reversed child does not compare equal.
    """
    out = []
    for quad in quads:
        pts = [tuple(round(float(c), 9) for c in q) for q in quad]
        i = min(range(4), key=lambda j: pts[j])
        out.append(tuple(pts[i:] + pts[:i]))
    return sorted(out)


def solution_for(mesh, mask, scheme):
    """A checked solution; ``formulate`` needs a non-empty S, so an empty mask gets an empty S."""
    mask = np.asarray(mask, dtype=bool)
    problem = formulate(mesh, split=mask if mask.any() else ~mask, scheme=scheme)
    if not mask.any():
        problem = dataclasses.replace(problem, mandatory=mask.copy())
    return make_solution(problem, mask, solver="test", seconds=0, optimal=False)


def single(quad, scheme, local_split, **mesh_kw):
    p, t = QUADS[quad]
    mesh = MeshQuad1(p.copy(), t.copy(), **mesh_kw)
    topo = quad_topology(mesh.p, mesh.t)
    mask = np.zeros(topo.n_edges, dtype=bool)
    mask[topo.face_edges[list(local_split), 0]] = True
    return mesh, topo, solution_for(mesh, mask, scheme)


def signed_areas(p, t):
    x, y = p[:, t]
    return 0.5 * (x * np.roll(y, -1, axis=0) - np.roll(x, -1, axis=0) * y).sum(axis=0)


def on_segment(x, a, b, tol=1e-12):
    """Whether points x (2, K) lie on segment a-b."""
    d = (b - a)[:, None]
    rel = x - a[:, None]
    cross = d[0] * rel[1] - d[1] * rel[0]
    dot = (d * rel).sum(axis=0)
    length2 = float((d * d).sum())
    return (np.abs(cross) <= tol * length2) & (dot >= -tol * length2) & (dot <= length2 * (1 + tol))


def check_positions(refined: RefinedMesh, original_p, original_t):
    """Every corner equals the ORIGINAL quad's bilinear map at its parametric coordinates."""
    h = refined.history
    np.testing.assert_array_equal(h.origin_corners, original_p[:, original_t[:, h.origin]])
    x = refined.mesh.p[:, refined.mesh.t]  # (2, 4, M')
    np.testing.assert_allclose(x, map_corners(h.origin_corners, h.param), rtol=0, atol=1e-12)


def check_conforming(refined: RefinedMesh, domain_area, boundary_on):
    """Valid, conforming, hole-free mesh: no hanging nodes, duplicates or lost area."""
    p, t = refined.mesh.p, refined.mesh.t
    topo = quad_topology(p, t)  # raises on duplicates, unused points, bad orientation
    assert (np.bincount(topo.face_edges.ravel(), minlength=topo.n_edges) <= 2).all()
    # A hanging node would leave edges seen by one face only inside the domain.
    mid = p[:, topo.edges[:, topo.boundary]].mean(axis=1)
    assert boundary_on(mid).all()
    np.testing.assert_allclose(np.abs(signed_areas(p, t)).sum(), domain_area, rtol=1e-12)
    return topo


def grid_mesh(nx=4, ny=3, *, seed=0, named=True):
    base = MeshQuad1.init_tensor(np.linspace(0, nx, nx + 1), np.linspace(0, ny, ny + 1))
    p = base.p.copy()
    inner = (p[0] > 0) & (p[0] < nx) & (p[1] > 0) & (p[1] < ny)
    p[:, inner] += np.random.default_rng(seed).uniform(-0.2, 0.2, (2, int(inner.sum())))
    mesh = MeshQuad1(p, base.t.copy())
    if named:
        mesh = mesh.with_boundaries(
            {
                "left": lambda x: np.isclose(x[0], 0),
                "bottom": lambda x: np.isclose(x[1], 0),
                "outer": lambda x: np.isclose(x[0], 0) | np.isclose(x[0], nx) | (x[1] > ny - 1e-9),
            }
        ).with_subdomains({"right": lambda x: x[0] > nx / 2})
    return mesh


def on_rectangle(nx, ny):
    def inside(x):
        return (
            np.isclose(x[0], 0) | np.isclose(x[0], nx) | np.isclose(x[1], 0) | np.isclose(x[1], ny)
        )

    return inside


def star(topo, v):
    return (topo.edges == v).any(axis=0)


def strip(topo, s):
    return topo.strips == s


def mixed_simple_mask(topo):
    """Stars of two diagonal vertices of one face, XOR a strip: even on every face."""
    t = topo.t
    face = 5  # interior face of the 4x3 grid
    mask = star(topo, t[0, face]) ^ star(topo, t[2, face])
    mask ^= strip(topo, topo.strips[topo.face_edges[0, 0]])
    return mask


# ---------------------------------------------------------------------------
# single-face templates
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("quad", sorted(QUADS))
@pytest.mark.parametrize(("scheme", "code", "r"), CASES)
def test_template_on_one_quad(quad, scheme, code, r):
    local, children = expected_children(scheme, code, r)
    mesh, topo, sol = single(quad, scheme, local)
    out = apply_refinement(mesh, sol)
    p_out, t_out = out.mesh.p, out.mesh.t
    assert t_out.shape == (4, len(children))
    np.testing.assert_array_equal(p_out[:, :4], mesh.p)  # old vertices keep their indices
    np.testing.assert_array_equal(out.parent, 0)
    np.testing.assert_array_equal(out.template, code)
    np.testing.assert_array_equal(out.history.origin, 0)
    # Parametric corners: exactly the hand-written children, in the same rotational sense.
    param = out.history.param
    got = canonical(
        [list(zip(param[0, :, c], param[1, :, c], strict=True)) for c in range(t_out.shape[1])]
    )
    assert got == canonical(children)
    # Positions: the parent's bilinear map at those reference points.
    check_positions(out, mesh.p, mesh.t)
    # Area preserved, every child oriented like the parent.
    parent_area = signed_areas(mesh.p, mesh.t)[0]
    np.testing.assert_allclose(signed_areas(p_out, t_out).sum(), parent_area, rtol=1e-12)
    sign = np.sign(corner_cross_products(mesh.p, mesh.t)[0, 0])
    assert (np.sign(corner_cross_products(p_out, t_out)) == sign).all()
    # New vertices: edge points then interior points; valences of the interior ones.
    n_edge_points = len(local) * (1 if scheme == "simple" else 2)
    n_interior, n_valence3 = INTERIOR[code]
    assert p_out.shape[1] == 4 + n_edge_points + n_interior
    out_topo = quad_topology(p_out, t_out)
    valence = np.bincount(out_topo.edges.ravel(), minlength=p_out.shape[1])
    interior = valence[4 + n_edge_points :]
    assert int((interior == 3).sum()) == n_valence3
    assert (interior >= 3).all()
    # Edge points lie on their parent edge at 1/2 or 1/3, 2/3 (from edges[0, e]).
    n = 2 if scheme == "simple" else 3
    e_split = np.flatnonzero(sol.split)
    for rank, e in enumerate(e_split):
        a, b = mesh.p[:, topo.edges[0, e]], mesh.p[:, topo.edges[1, e]]
        for j in range(1, n):
            np.testing.assert_allclose(
                p_out[:, 4 + rank * (n - 1) + j - 1], a + (b - a) * j / n, atol=1e-12
            )
    # Only y-like templates carry a region, one per parent face.
    is_y = code in (2, 12, 14, 15)
    np.testing.assert_array_equal(out.y_region, 0 if is_y else -1)
    assert out.solution is sol


@pytest.mark.parametrize(("scheme", "code", "r"), CASES)
def test_template_boundaries_and_subdomains(scheme, code, r):
    local, children = expected_children(scheme, code, r)
    p, t = QUADS["trapezoid-cw"]
    topo = quad_topology(p, t)
    all_edges = topo.face_edges[:, 0]
    names = {"all": all_edges.copy()}
    if local:
        names["cut"] = all_edges[[local[0]]]
    whole = [k for k in range(4) if k not in local]
    if whole:
        names["whole"] = all_edges[[whole[0]]]
    mesh, topo, sol = single(
        "trapezoid-cw", scheme, local, _boundaries=names, _subdomains={"s": np.array([0])}
    )
    out = apply_refinement(mesh, sol)
    assert set(out.mesh.boundaries) == set(names)
    facets = out.mesh.facets  # computed by skfem: the ids must index these
    x = out.mesh.p
    n = 2 if scheme == "simple" else 3
    for name, parent_edges in names.items():
        ids = np.asarray(out.mesh.boundaries[name])
        expected_count = sum(
            n if k in local else 1 for k in range(4) if all_edges[k] in parent_edges
        )
        assert len(ids) == len(set(ids.tolist())) == expected_count
        # Exactly the output facets lying on those parent edges, nothing elsewhere.
        on_any = np.zeros(facets.shape[1], dtype=bool)
        for e in parent_edges:
            a, b = mesh.p[:, topo.edges[0, e]], mesh.p[:, topo.edges[1, e]]
            on_any |= on_segment(x[:, facets[0]], a, b) & on_segment(x[:, facets[1]], a, b)
        np.testing.assert_array_equal(np.sort(ids), np.flatnonzero(on_any))
    np.testing.assert_array_equal(out.mesh.subdomains["s"], np.arange(len(children)))


# ---------------------------------------------------------------------------
# grids
# ---------------------------------------------------------------------------


def test_grid_mixed_simple():
    mesh = grid_mesh()
    topo = quad_topology(mesh.p, mesh.t)
    sol = solution_for(mesh, mixed_simple_mask(topo), "simple")
    out = apply_refinement(mesh, sol)
    assert set(np.unique(out.template).tolist()) == {0, 1, 2, 3}
    out_topo = check_conforming(out, 12.0, on_rectangle(4, 3))
    check_positions(out, mesh.p, mesh.t)
    np.testing.assert_array_equal(out.history.origin, out.parent)
    # Orientation kept: init_tensor cells are clockwise.
    assert topo.orientation == out_topo.orientation == -1
    # Children per parent, contiguous and in face order.
    counts = {0: 1, 1: 2, 2: 3, 3: 4}
    bits = sol.split[topo.face_edges]
    n_split = bits.sum(axis=0)
    adjacent = (bits & np.roll(bits, -1, axis=0)).any(axis=0)
    code = np.where(n_split == 4, 3, np.where(n_split == 0, 0, np.where(adjacent, 2, 1)))
    np.testing.assert_array_equal(
        out.parent, np.repeat(np.arange(topo.n_faces), [counts[c] for c in code])
    )
    np.testing.assert_array_equal(out.template, code[out.parent])
    # y regions: one id per y face, shared by its three children, in face order.
    y_faces = np.flatnonzero(code == 2)
    expected = np.full(topo.n_faces, -1)
    expected[y_faces] = np.arange(len(y_faces))
    np.testing.assert_array_equal(out.y_region, expected[out.parent])
    assert np.bincount(out.y_region[out.y_region >= 0]).tolist() == [3] * len(y_faces)
    # Vertex numbering: old, then edge midpoints in edge order, then interior points.
    n = mesh.p.shape[1]
    split = np.flatnonzero(sol.split)
    np.testing.assert_array_equal(out.mesh.p[:, :n], mesh.p)
    mid = mesh.p[:, topo.edges[:, split]].mean(axis=1)
    np.testing.assert_allclose(out.mesh.p[:, n : n + len(split)], mid, atol=1e-12)
    assert out.mesh.p.shape[1] == n + len(split) + int(np.isin(code, (2, 3)).sum())


def test_grid_boundaries_and_subdomains_inherited():
    mesh = grid_mesh()
    topo = quad_topology(mesh.p, mesh.t)
    for scheme, mask in (
        ("simple", mixed_simple_mask(topo)),
        ("three", np.random.default_rng(3).random(topo.n_edges) < 0.5),
    ):
        out = apply_refinement(mesh, solution_for(mesh, mask, scheme))
        expected = boundary_sets(out)
        assert set(out.mesh.boundaries) == set(expected)
        for name, facets in expected.items():
            assert len(facets) > 0
            np.testing.assert_array_equal(out.mesh.boundaries[name], facets)
        right = np.zeros(topo.n_faces, dtype=bool)
        right[mesh.subdomains["right"]] = True
        np.testing.assert_array_equal(
            out.mesh.subdomains["right"], np.flatnonzero(right[out.parent])
        )


def test_no_boundaries_stay_none():
    mesh = grid_mesh(named=False)
    topo = quad_topology(mesh.p, mesh.t)
    out = apply_refinement(mesh, solution_for(mesh, mixed_simple_mask(topo), "simple"))
    assert out.mesh.boundaries is None
    assert out.mesh.subdomains is None


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.floats(0.05, 0.95))
def test_grid_random_three(seed, density):
    mesh = grid_mesh(seed=seed % 7)
    topo = quad_topology(mesh.p, mesh.t)
    mask = np.random.default_rng(seed).random(topo.n_edges) < density
    if not mask.any():
        mask[0] = True
    out = apply_refinement(mesh, solution_for(mesh, mask, "three"))
    check_conforming(out, 12.0, on_rectangle(4, 3))
    check_positions(out, mesh.p, mesh.t)
    n, per = mesh.p.shape[1], 2
    split = np.flatnonzero(mask)
    a, b = mesh.p[:, topo.edges[0, split]], mesh.p[:, topo.edges[1, split]]
    pts = out.mesh.p[:, n : n + per * len(split)].reshape(2, len(split), per)
    np.testing.assert_allclose(pts[:, :, 0], a + (b - a) / 3, atol=1e-12)
    np.testing.assert_allclose(pts[:, :, 1], a + 2 * (b - a) / 3, atol=1e-12)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.integers(0, 10**6), min_size=1, max_size=6), st.booleans())
def test_grid_random_simple(picks, reverse):
    mesh = grid_mesh()
    t = mesh.t[::-1].copy() if reverse else mesh.t  # counter-clockwise variant
    mesh = MeshQuad1(mesh.p, t)
    topo = quad_topology(mesh.p, mesh.t)
    mask = np.zeros(topo.n_edges, dtype=bool)
    for i in picks:  # XOR of stars and strips keeps every face even
        mask ^= star(topo, i % topo.n_vertices) if i % 2 else strip(topo, i % topo.n_strips)
    if not mask.any():
        mask = strip(topo, 0)
    out = apply_refinement(mesh, solution_for(mesh, mask, "simple"))
    out_topo = check_conforming(out, 12.0, on_rectangle(4, 3))
    assert out_topo.orientation == topo.orientation
    check_positions(out, mesh.p, mesh.t)


# ---------------------------------------------------------------------------
# history
# ---------------------------------------------------------------------------


def all_edges_solution(mesh, scheme):
    topo = quad_topology(mesh.p, mesh.t)
    return solution_for(mesh, np.ones(topo.n_edges, dtype=bool), scheme)


@pytest.mark.parametrize("quad", ["general-ccw", "trapezoid-cw"])
@pytest.mark.parametrize(("scheme", "k"), [("simple", 4), ("three", 9)])
def test_second_round_grid_composes(quad, scheme, k):
    mesh, _, sol = single(quad, scheme, range(4))
    first = apply_refinement(mesh, sol)
    second = apply_refinement(
        first.mesh, all_edges_solution(first.mesh, scheme), history=first.history
    )
    assert second.mesh.t.shape[1] == k * k
    np.testing.assert_array_equal(second.history.origin, 0)
    # Corners of the grandchildren: the cells of the 1/k grid of the ORIGINAL quad.
    param = second.history.param
    got = canonical([list(zip(param[0, :, c], param[1, :, c], strict=True)) for c in range(k * k)])
    grid = [
        [
            (Fraction(i, k), Fraction(j, k)),
            (Fraction(i + 1, k), Fraction(j, k)),
            (Fraction(i + 1, k), Fraction(j + 1, k)),
            (Fraction(i, k), Fraction(j + 1, k)),
        ]
        for i in range(k)
        for j in range(k)
    ]
    assert got == canonical(grid)
    check_positions(second, mesh.p, mesh.t)
    check_conforming(
        second, abs(signed_areas(mesh.p, mesh.t)[0]), lambda x: np.ones(x.shape[1], bool)
    )


def test_second_round_y_uses_the_original_map():
    # First round: y at corner v1 of a quad without parallel sides.
    mesh, _, sol = single("general-ccw", "simple", (0, 1))
    first = apply_refinement(mesh, sol)
    assert first.mesh.t.shape[1] == 3
    second = apply_refinement(
        first.mesh, all_edges_solution(first.mesh, "simple"), history=first.history
    )
    assert second.mesh.t.shape[1] == 12
    np.testing.assert_array_equal(second.parent, np.repeat([0, 1, 2], 4))
    check_positions(second, mesh.p, mesh.t)
    corners = mesh.p[:, mesh.t[:, 0]]
    # Hand-computed parametric centres of the three children (v1, m1, c, m0),
    # (m1, v2, v3, c), (m0, c, v3, v0) of the first round: the mean of their corners.
    centres = [(0.75, 0.25), (0.625, 0.75), (0.25, 0.375)]
    param = second.history.param
    param_pts = {
        (round(float(param[0, q, c]), 12), round(float(param[1, q, c]), 12))
        for c in range(12)
        for q in range(4)
    }
    assert set(centres) <= param_pts
    new_interior = second.mesh.p[:, -3:]  # one interior point per face of the first round
    for a, b in centres:
        gap = np.linalg.norm(new_interior - bilinear(corners, a, b)[:, None], axis=0)
        assert gap.min() < 1e-12
    # The straight-sided child's own bilinear centre is a different point here, so
    # the check above really distinguishes the original map.
    child = first.mesh.p[:, first.mesh.t[:, 1]]
    assert np.linalg.norm(child.mean(axis=1) - bilinear(corners, 0.625, 0.75)) > 1e-3


def boundary_sets(out):
    """Expected output facets of each grid boundary name, from geometry alone."""
    facets, x = out.mesh.facets, out.mesh.p
    mid = x[:, facets].mean(axis=1)
    boundary = quad_topology(x, out.mesh.t).boundary
    return {
        "left": np.flatnonzero(np.isclose(mid[0], 0) & boundary),
        "bottom": np.flatnonzero(np.isclose(mid[1], 0) & boundary),
        "outer": np.flatnonzero(
            (np.isclose(mid[0], 0) | np.isclose(mid[0], 4) | np.isclose(mid[1], 3)) & boundary
        ),
    }


@pytest.mark.parametrize(
    ("first_scheme", "second_scheme"), [("simple", "three"), ("three", "simple")]
)
def test_second_round_on_grid(first_scheme, second_scheme):
    mesh = grid_mesh()
    topo = quad_topology(mesh.p, mesh.t)
    rng = np.random.default_rng(11)
    if first_scheme == "simple":
        mask = mixed_simple_mask(topo)
    else:
        mask = rng.random(topo.n_edges) < 0.4
    first = apply_refinement(mesh, solution_for(mesh, mask, first_scheme))
    topo1 = quad_topology(first.mesh.p, first.mesh.t)
    if second_scheme == "simple":
        mask1 = star(topo1, topo1.n_vertices - 1) ^ strip(topo1, 1) ^ star(topo1, 7)
    else:
        mask1 = rng.random(topo1.n_edges) < 0.4
    second = apply_refinement(
        first.mesh, solution_for(first.mesh, mask1, second_scheme), history=first.history
    )
    check_conforming(second, 12.0, on_rectangle(4, 3))
    check_positions(second, mesh.p, mesh.t)
    np.testing.assert_array_equal(second.history.origin, first.parent[second.parent])
    for name, expect in boundary_sets(second).items():
        np.testing.assert_array_equal(second.mesh.boundaries[name], expect)
    right = np.zeros(topo.n_faces, dtype=bool)
    right[mesh.subdomains["right"]] = True
    np.testing.assert_array_equal(
        second.mesh.subdomains["right"], np.flatnonzero(right[second.history.origin])
    )


def test_empty_named_sets_stay_empty():
    base = grid_mesh(named=False)
    mesh = MeshQuad1(
        base.p,
        base.t,
        _boundaries={"none": np.array([], dtype=np.int64)},
        _subdomains={"none": np.array([], dtype=np.int64)},
    )
    topo = quad_topology(mesh.p, mesh.t)
    out = apply_refinement(mesh, solution_for(mesh, mixed_simple_mask(topo), "simple"))
    assert out.mesh.boundaries["none"].size == 0
    assert out.mesh.subdomains["none"].size == 0


def test_identity_history_equals_none():
    mesh = grid_mesh()
    topo = quad_topology(mesh.p, mesh.t)
    sol = solution_for(mesh, mixed_simple_mask(topo), "simple")
    a = apply_refinement(mesh, sol)
    b = apply_refinement(mesh, sol, history=MeshHistory.identity(mesh.p, mesh.t))
    np.testing.assert_array_equal(a.mesh.t, b.mesh.t)
    np.testing.assert_array_equal(a.mesh.p, b.mesh.p)
    for field in ("origin", "param", "origin_corners"):
        np.testing.assert_array_equal(getattr(a.history, field), getattr(b.history, field))


def test_identity_history_layout():
    mesh = grid_mesh()
    h = MeshHistory.identity(mesh.p, mesh.t)
    m = mesh.t.shape[1]
    np.testing.assert_array_equal(h.origin, np.arange(m))
    np.testing.assert_array_equal(h.param[:, :, 3], UNIT)
    np.testing.assert_array_equal(h.origin_corners, mesh.p[:, mesh.t])
    np.testing.assert_allclose(h.positions(), mesh.p[:, mesh.t], atol=1e-15)


# ---------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------


def test_solution_of_another_mesh_is_rejected():
    mesh = grid_mesh()
    other = grid_mesh(5, 3)
    sol = all_edges_solution(other, "simple")
    with pytest.raises(InvalidProblemError, match="another mesh"):
        apply_refinement(mesh, sol)
    # The same cells on other points had been refined silently (apply_stable refused).
    from skfem import MeshQuad1

    same = all_edges_solution(mesh, "simple")
    moved = MeshQuad1(mesh.p * np.array([[1.0], [-1.0]]), mesh.t)
    with pytest.raises(InvalidProblemError, match=r"another mesh: vertex \d+ is at"):
        apply_refinement(moved, same)


def test_history_of_wrong_size_is_rejected():
    mesh = grid_mesh()
    sol = all_edges_solution(mesh, "simple")
    small = grid_mesh(2, 2)
    with pytest.raises(InvalidProblemError, match="history"):
        apply_refinement(mesh, sol, history=MeshHistory.identity(small.p, small.t))
    with pytest.raises(InvalidProblemError, match="shape"):
        MeshHistory(
            origin=np.arange(3), param=np.zeros((2, 4, 2)), origin_corners=np.zeros((2, 4, 3))
        )


def test_odd_face_is_rejected_by_the_simple_scheme():
    mesh, topo, sol = single("unit-ccw", "simple", (0, 2))
    odd = np.zeros(topo.n_edges, dtype=bool)
    odd[topo.face_edges[0, 0]] = True
    with pytest.raises(InvalidProblemError, match="odd"):
        apply_refinement(mesh, dataclasses.replace(sol, split=odd))


def test_omitted_cells_leave_their_points_and_only_their_children_out():
    """``omit``: the other cells come out as without it; split edges keep their points."""
    from fem_adapt.meshes import jittered_grid
    from fem_adapt.solve import solve

    mesh = jittered_grid(6, 5, seed=3)
    topo = quad_topology(mesh.p, mesh.t)
    solution = solve(formulate(topo, [3, 17, 40], c=1.0))
    full = apply_refinement(mesh, solution)
    omit = np.zeros(topo.n_faces, dtype=bool)
    omit[[0, 7, 8, 20]] = True
    part = apply_refinement(mesh, solution, omit=omit)
    kept = ~omit[full.parent]
    assert not omit[part.parent].any()
    assert np.array_equal(part.parent, full.parent[kept])
    # Same points (every split edge's point, even next to omitted cells only).
    edge_points = topo.n_vertices + int(solution.split.sum())
    assert np.allclose(part.mesh.p[:, :edge_points], full.mesh.p[:, :edge_points])
    # Children of kept cells: the same corners and parametric data.
    assert np.allclose(part.mesh.p[:, part.mesh.t], full.mesh.p[:, full.mesh.t[:, kept]])
    assert np.array_equal(part.history.param, full.history.param[:, :, kept])
    assert np.array_equal(part.template, full.template[kept])
    with pytest.raises(InvalidProblemError, match=r"omit must have shape \(30,\)"):
        apply_refinement(mesh, solution, omit=omit[:-1])
    named = MeshQuad1(mesh.p, mesh.t, _boundaries={"b": np.array([0, 1])})
    with pytest.raises(InvalidProblemError, match="named boundaries"):
        apply_refinement(named, solution, omit=omit)


def test_solve_and_apply_name_the_wrong_object():
    from fem_adapt import InvalidProblemError, apply_refinement, formulate, solve
    from fem_adapt.meshes import grid

    mesh = grid(3, 3)
    problem = formulate(mesh, [0])
    for wrong in (None, mesh):
        with pytest.raises(InvalidProblemError, match="solve expects a RefinementProblem"):
            solve(wrong)
    with pytest.raises(InvalidProblemError, match="expects a solution .*got RefinementProblem"):
        apply_refinement(mesh, problem)
    with pytest.raises(InvalidProblemError, match="expects a mesh with p and t"):
        apply_refinement(None, solve(problem))
