"""Field transfer through the parent map: exact on nested children, nodal elsewhere."""

from __future__ import annotations

import numpy as np
import pytest
from skfem import CellBasis, ElementQuad1, ElementQuad2, ElementVector

from fem_adapt import InvalidProblemError, apply_refinement, formulate, solve
from fem_adapt.estimate import reference_basis
from fem_adapt.meshes import grid, jittered_grid
from fem_adapt.transfer import NESTED_TEMPLATES, transfer_plan

ELEMENTS = {"Q1": ElementQuad1(), "Q2": ElementQuad2()}


def refine(mesh, split, history=None, scheme="simple"):
    return apply_refinement(
        mesh, solve(formulate(mesh, split, c=1.0, scheme=scheme)), history=history
    )


def circle_edges(mesh, centre=(0.4, 0.45), radius=0.3):
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    return np.flatnonzero(np.hypot(mid[0] - centre[0], mid[1] - centre[1]) < radius)


def column_edges(mesh, x0=0.7):
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    return np.flatnonzero(np.abs(mid[0] - x0) < 0.05)


def bilinear(corners, a, b):
    """Bilinear map of quads ``corners`` (2, 4, M) at reference points a, b (q,)."""
    w = ((1 - a) * (1 - b), a * (1 - b), a * b, (1 - a) * b)
    return sum(corners[:, j][:, :, None] * w[j][None, None, :] for j in range(4))


@pytest.fixture(scope="module")
def jittered():
    return jittered_grid(6, 6, amount=0.3, seed=5)


@pytest.fixture(scope="module")
def cases(jittered):
    """Refinements with all simple templates: y, 1-to-2 (a column) and 1-to-4."""
    out = [refine(jittered, circle_edges(jittered)), refine(jittered, column_edges(jittered))]
    codes = set(np.concatenate([r.template for r in out]).tolist())
    assert {0, 1, 2, 3} <= codes
    return out


# ---------------------------------------------------------------------------
# RefinedMesh.local (added to templates.py for the transfer)
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("scheme", ["simple", "three"])
def test_local_places_children_in_their_parents(jittered, scheme):
    r = refine(jittered, circle_edges(jittered), scheme=scheme)
    assert r.local.shape == (2, 4, r.mesh.t.shape[1])
    assert not r.local.flags.writeable
    assert r.local.min() >= 0.0 and r.local.max() <= 1.0
    # Through the parent's bilinear map, the local corners are the children's corners
    # (first round: vertices are placed by the parents' own maps).
    parents = jittered.p[:, jittered.t[:, r.parent]]  # (2, 4, M')
    a, b = r.local
    w = ((1 - a) * (1 - b), a * (1 - b), a * b, (1 - a) * b)
    mapped = sum(parents[:, j][:, None, :] * w[j][None] for j in range(4))  # (2, 4, M')
    np.testing.assert_allclose(mapped, r.mesh.p[:, r.mesh.t], atol=1e-14)
    # Children tile their parent's reference square.
    u, v = r.local
    area = 0.5 * np.abs((u[2] - u[0]) * (v[3] - v[1]) - (v[2] - v[0]) * (u[3] - u[1]))
    np.testing.assert_allclose(np.bincount(r.parent, weights=area), 1.0, atol=1e-14)
    copies = r.template == (10 if scheme == "three" else 0)
    unit = np.array([[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    assert np.array_equal(
        r.local[:, :, copies], np.broadcast_to(unit[:, :, None], (2, 4, copies.sum()))
    )


def test_local_is_relative_to_the_parent_not_the_origin(jittered):
    first = refine(jittered, circle_edges(jittered))
    second = refine(first.mesh, circle_edges(first.mesh, radius=0.15), history=first.history)
    # param composes down to the original cell; local does not.
    children = second.template == 3
    assert children.any()
    np.testing.assert_allclose(np.ptp(second.local[0, :, children], axis=1), 0.5)
    assert not np.allclose(second.local, second.history.param)


# ---------------------------------------------------------------------------
# Exactness
# ---------------------------------------------------------------------------


def evaluate_both(r, basis_old, basis_new, u_old, u_new, name, points):
    """Old field (through parent coordinates) and new field at reference points of children."""
    phi_new, _, _ = reference_basis(name, points)
    new = np.einsum("km,kq->mq", u_new[basis_new.element_dofs], phi_new)
    xp = bilinear(r.local, points[0], points[1])  # (2, M', q) in the parents
    phi_old, _, _ = reference_basis(name, xp.reshape(2, -1))
    phi_old = phi_old.reshape(-1, *xp.shape[1:])
    old = np.einsum("kmq,km->mq", phi_old, u_old[basis_old.element_dofs[:, r.parent]])
    return old, new


@pytest.mark.parametrize("name", ["Q1", "Q2"])
def test_transfer_is_exact_on_nested_children(jittered, cases, name):
    rng = np.random.default_rng(7)
    points = rng.uniform(size=(2, 13))
    for r in cases:
        old_b = CellBasis(jittered, ELEMENTS[name])
        new_b = CellBasis(r.mesh, ELEMENTS[name])
        u_old = rng.normal(size=old_b.N)
        plan = transfer_plan(r, old_b, new_b)
        u_new = plan.apply(u_old)
        old, new = evaluate_both(r, old_b, new_b, u_old, u_new, name, points)
        nested = np.isin(r.template, list(NESTED_TEMPLATES))
        assert np.array_equal(plan.nested, nested)
        assert np.abs(old - new)[nested].max() < 1e-12
        # 1-to-3 children are not nested: a generic field is not reproduced inside them.
        y = r.template == 2
        if y.any():
            assert np.abs(old - new)[y].max() > 1e-3


@pytest.mark.parametrize("name", ["Q1", "Q2"])
def test_transfer_is_nodal_interpolation(jittered, cases, name):
    # Independent check: scikit-fem's point search (fine at this size) evaluates the
    # old field at the new DOF locations. On y-children of bilinear cells the Q2
    # edge-midpoint DOFs are not at their template image, so this also checks the
    # Newton correction of the pull-back.
    rng = np.random.default_rng(8)
    for r in cases:
        old_b = CellBasis(jittered, ELEMENTS[name])
        new_b = CellBasis(r.mesh, ELEMENTS[name])
        u_old = rng.normal(size=old_b.N)
        u_new = transfer_plan(r, old_b, new_b).apply(u_old)
        expected = old_b.probes(new_b.doflocs) @ u_old
        assert np.abs(u_new - expected).max() < 1e-11


def test_fields_in_the_space_transfer_exactly_everywhere(jittered, cases):
    # x and y are in Q1, x^2 and x y in Q2 on bilinear cells, including y-children.
    for r in cases:
        for name, fields in (("Q1", ("x", "y")), ("Q2", ("x**2", "x*y", "y**2"))):
            old_b = CellBasis(jittered, ELEMENTS[name])
            new_b = CellBasis(r.mesh, ELEMENTS[name])
            plan = transfer_plan(r, old_b, new_b)
            for f in fields:
                value = lambda p, f=f: eval(f, {}, {"x": p[0], "y": p[1]})  # noqa: E731
                got = plan.apply(value(old_b.doflocs))
                assert np.abs(got - value(new_b.doflocs)).max() < 1e-12, (name, f)


def test_vector_fields(jittered, cases):
    r = cases[0]
    old_b = CellBasis(jittered, ElementVector(ElementQuad2()))
    new_b = CellBasis(r.mesh, ElementVector(ElementQuad2()))
    plan = transfer_plan(r, old_b, new_b)
    assert plan.shape == (new_b.N, old_b.N)

    def field(basis):
        x, y = basis.doflocs
        return np.where(np.arange(basis.N) % 2 == 0, x**2 - y, x * y + 1.0)

    np.testing.assert_allclose(plan.apply(field(old_b)), field(new_b), atol=1e-12)
    # Several fields at once.
    stacked = np.column_stack([field(old_b), 2 * field(old_b)])
    np.testing.assert_allclose(plan.apply(stacked)[:, 1], 2 * field(new_b), atol=1e-12)


def test_default_target_numbering_is_the_basis_numbering(jittered, cases):
    r = cases[0]
    for elem in (ElementQuad2(), ElementVector(ElementQuad1())):
        old_b = CellBasis(jittered, elem)
        u = np.random.default_rng(1).normal(size=old_b.N)
        with_basis = transfer_plan(r, old_b, CellBasis(r.mesh, elem)).apply(u)
        without = transfer_plan(r, old_b).apply(u)
        assert np.array_equal(with_basis, without)


def test_second_round_on_an_affine_mesh_is_exact_on_nested_children():
    # Grid cells are affine: the history placement and the parent map agree.
    mesh = grid(6, 6)
    first = refine(mesh, circle_edges(mesh))
    second = refine(first.mesh, circle_edges(first.mesh, radius=0.2), history=first.history)
    old_b = CellBasis(first.mesh, ElementQuad2())
    new_b = CellBasis(second.mesh, ElementQuad2())
    u_old = np.random.default_rng(3).normal(size=old_b.N)
    u_new = transfer_plan(second, old_b, new_b).apply(u_old)
    points = np.random.default_rng(4).uniform(size=(2, 9))
    old, new = evaluate_both(second, old_b, new_b, u_old, u_new, "Q2", points)
    nested = np.isin(second.template, list(NESTED_TEMPLATES))
    assert np.abs(old - new)[nested].max() < 1e-12


def test_transfer_errors(jittered, cases):
    r = cases[0]
    old_b = CellBasis(jittered, ElementQuad1())
    plan = transfer_plan(r, old_b)
    with pytest.raises(InvalidProblemError, match="DOFs"):
        plan.apply(np.zeros(old_b.N + 1))
    with pytest.raises(InvalidProblemError, match="same element"):
        transfer_plan(r, old_b, CellBasis(r.mesh, ElementQuad2()))
    with pytest.raises(InvalidProblemError, match="cells"):
        transfer_plan(r, CellBasis(grid(2, 2), ElementQuad1()))


def test_transfer_of_a_large_refinement_is_exact():
    # No global point search (scikit-fem's probes would build an all-candidates
    # matrix for these 1.6e5 children); its time is in bench/, not here. Several
    # chunks of points: the chunk boundaries must not show.
    mesh = grid(200, 200)
    r = refine(mesh, np.arange(mesh.facets.shape[1]))
    old_b = CellBasis(mesh, ElementQuad1())
    plan = transfer_plan(r, old_b)
    u = plan.apply(mesh.p[0])
    np.testing.assert_allclose(u, r.mesh.p[0], atol=1e-14)


def test_stable_refinement_transfer_uses_the_region_faces(monkeypatch):
    # Opened y-regions become their parent's 2 x 2 grid: those children straddle the
    # region's three faces, and only the candidates make the transfer nodal.
    from fem_adapt.stable import GRID_TEMPLATE_OFFSET, refine_stable
    from fem_adapt.transfer import region_candidates

    m0 = jittered_grid(6, 6, amount=0.2, seed=2)
    first = refine_stable(m0, circle_edges(m0, centre=(0.45, 0.45)), c=1.0)
    m1 = first.mesh
    second = refine_stable(
        m1,
        circle_edges(m1, centre=(0.45, 0.45), radius=0.2),
        c=1.0,
        history=first.history,
        regions=first.regions,
    )
    r = second.refined
    assert (r.template >= GRID_TEMPLATE_OFFSET).any()
    candidates = region_candidates(first.regions, m1.t.shape[1])
    old_b, new_b = CellBasis(m1, ElementQuad2()), CellBasis(r.mesh, ElementQuad2())
    u = np.random.default_rng(0).normal(size=old_b.N)
    expected = old_b.probes(new_b.doflocs) @ u
    got = transfer_plan(r, old_b, new_b, candidates=candidates).apply(u)
    assert np.abs(got - expected).max() < 1e-11
    # The plan is built in chunks of points (vertex and edge DOFs mixed, relocated
    # points among them): any chunk size gives the same matrix.
    import fem_adapt.transfer as transfer_module

    whole = transfer_plan(r, old_b, new_b, candidates=candidates).matrix
    monkeypatch.setattr(transfer_module, "_CHUNK", 7)
    chunked = transfer_plan(r, old_b, new_b, candidates=candidates).matrix
    assert (whole != chunked).nnz == 0
    # Without them, points outside the parent are extrapolated: wrong.
    none = np.full_like(candidates, -1)
    assert np.abs(transfer_plan(r, old_b, new_b, candidates=none).apply(u) - expected).max() > 1e-2
    # By default a stable refinement brings its own (its solution's regions); the
    # README's plain call had transferred such an error silently.
    for refined in (r, second):
        assert np.abs(transfer_plan(refined, old_b, new_b).apply(u) - expected).max() < 1e-11
    # A basis on another mesh is named as such (the default candidates had raised
    # IndexError before that check).
    with pytest.raises(InvalidProblemError, match="refined.parent names cell"):
        transfer_plan(second, CellBasis(grid(2, 2), ElementQuad1()))
    with pytest.raises(InvalidProblemError, match="candidates"):
        transfer_plan(r, old_b, new_b, candidates=candidates[:-1])


def test_transfer_refuses_an_old_basis_on_another_mesh():
    """A basis on a mesh of the same size but other vertices transferred garbage."""
    mesh = grid(4, 4)
    refined = apply_refinement(mesh, solve(formulate(mesh, [0, 7])))
    other = jittered_grid(4, 4, seed=1)
    assert other.t.shape == mesh.t.shape
    with pytest.raises(InvalidProblemError, match="basis_old is not on the mesh that was refined"):
        transfer_plan(refined, CellBasis(other, ElementQuad1()))
    transfer_plan(refined, CellBasis(mesh, ElementQuad1()))  # the right one is fine


def test_nested_flag_holds_only_where_children_lie_on_their_parents_map():
    """Later rounds on a jittered grid place vertices through the ORIGINAL cell's map:
    a 1-to-4 child of a y-child is then off its parent's map, and the transfer there is
    nodal interpolation, not exact. Such cells had been flagged nested."""
    mesh, history = jittered_grid(5, 5, amount=0.3, seed=4), None
    rng = np.random.default_rng(5)
    off_map = 0
    for k in range(4):
        r = refine(mesh, circle_edges(mesh, centre=(0.3, 0.3), radius=0.3 / (k + 1)), history)
        old_b = CellBasis(mesh, ElementQuad2())
        u_old = rng.normal(size=old_b.N)
        plan = transfer_plan(r, old_b)
        new_b = CellBasis(r.mesh, ElementQuad2(), quadrature=(rng.uniform(size=(2, 5)), np.ones(5)))
        x = np.asarray(new_b.global_coordinates()).reshape(2, -1)
        # Independent: scikit-fem's point search evaluates the old field at the points.
        old = (old_b.probes(x) @ u_old).reshape(r.mesh.t.shape[1], -1)
        new = np.asarray(new_b.interpolate(plan.apply(u_old)))
        template_nested = np.isin(r.template, list(NESTED_TEMPLATES))
        assert not (plan.nested & ~template_nested).any()
        assert np.abs(old - new)[plan.nested].max() < 1e-10
        off = template_nested & ~plan.nested
        off_map += int(off.sum())
        if off.any():  # really not reproduced there: the flag was right to drop them
            assert np.abs(old - new)[off].max() > 1e-6
        mesh, history = r.mesh, r.history
    assert off_map > 0  # the case arises


def test_a_failed_pull_back_is_outside_and_silent():
    # A candidate cell that does not hold the point can drive Newton onto the fold
    # of its bilinear map: the point must come back non-finite (no RuntimeWarning)
    # and count as outside, so that no cell takes it with a nan location (a nan
    # fails every comparison, and |nan| > tol dropped its row's entries silently).
    import warnings

    from fem_adapt.transfer import _outside, _pull_back

    # Corners on one line: det = 0 everywhere; and a folded (bow-tie) quad.
    flat = np.array([[[0.0, 1.0, 2.0, 3.0]], [[0.0, 0.0, 0.0, 0.0]]]).transpose(0, 2, 1)
    bowtie = np.array([[[0.0, 1.0, 0.0, 1.0]], [[0.0, 0.0, 1.0, 1.0]]]).transpose(0, 2, 1)
    corners = np.concatenate([flat, bowtie], axis=2)  # (2, 4, 2)
    # On the bow-tie, y = b and x = a + b - 2ab: at b = 0.5 every a gives x = 0.5,
    # so (0.25, 0.5) has no preimage and the Jacobian is singular on that line.
    target = np.array([[0.5, 0.25], [1.0, 0.5]])
    start = np.full((2, 2), 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        xi = _pull_back(corners, target, start, iterations=20)
    assert not np.isfinite(xi).any()
    assert _outside(xi).all()
    assert _outside(np.array([[np.nan, 0.5], [0.5, np.nan]])).all()
    assert not _outside(np.array([[0.0, 1.0 + 1e-12, 0.5], [1.0, 0.0, 0.5]])).any()
    assert _outside(np.array([[1.1, -0.1], [0.5, 0.5]])).all()


def test_a_dof_no_cell_can_locate_is_an_error(jittered, cases, monkeypatch):
    import fem_adapt.transfer as transfer_module

    real = transfer_module._pull_back

    def failing(corners, target, xi, iterations=8):
        out = real(corners, target, xi, iterations)
        out[:, :1] = np.nan  # the first point of every chunk fails
        return out

    monkeypatch.setattr(transfer_module, "_pull_back", failing)
    with pytest.raises(InvalidProblemError, match=r"cannot locate new DOF \d+ .* old cell \d+"):
        transfer_plan(cases[0], CellBasis(jittered, ElementQuad2()))
