"""Error estimators: exactness on patch solutions, directions, Hessians, efficiency."""

from __future__ import annotations

import numpy as np
import pytest
from skfem import CellBasis, ElementQuad1, ElementQuad2, ElementVector, MeshQuad1

from fem_adapt import InvalidProblemError, apply_refinement, formulate, solve
from fem_adapt.adapt import adapt
from fem_adapt.estimate import (
    ESTIMATORS,
    edge_flux,
    estimate,
    hessian,
    kelly_estimator,
    reference_basis,
    residual_estimator,
    zz_estimator,
)
from fem_adapt.meshes import grid, jittered_grid
from solvers.elasticity import Elasticity
from solvers.poisson import Poisson


@pytest.fixture(scope="module")
def y_mesh() -> MeshQuad1:
    """A jittered grid refined once with y-configurations (bilinear, non-affine cells)."""
    mesh = jittered_grid(6, 6, amount=0.3, seed=1)
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    split = np.flatnonzero(np.hypot(*(mid - 0.4)) < 0.3)
    refined = apply_refinement(mesh, solve(formulate(mesh, split, c=1.0)))
    assert (refined.template == 2).any()
    return refined.mesh.with_boundaries({"right": lambda x: np.isclose(x[0], 1.0)})


@pytest.mark.parametrize(("name", "elem"), [("Q1", ElementQuad1()), ("Q2", ElementQuad2())])
def test_reference_basis_matches_scikit_fem(name, elem):
    x = np.random.default_rng(0).uniform(size=(2, 11))
    phi, dphi, ddphi = reference_basis(name, x)
    assert phi.shape[0] == elem.doflocs.shape[0]
    for i in range(phi.shape[0]):
        value, grad = elem.lbasis(x, i)
        np.testing.assert_allclose(phi[i], value, atol=1e-14)
        np.testing.assert_allclose(dphi[:, i], grad, atol=1e-13)
    # Second derivatives against central differences of the first.
    h = 1e-6
    for a in range(2):
        step = np.zeros((2, 1))
        step[a] = h
        fd = (reference_basis(name, x + step)[1] - reference_basis(name, x - step)[1]) / (2 * h)
        np.testing.assert_allclose(ddphi[:, a], fd, atol=1e-7)


def test_hessian_of_a_quadratic_on_bilinear_cells(y_mesh):
    basis = CellBasis(y_mesh, ElementQuad2())
    x, y = basis.doflocs
    u = 1.5 * x**2 + 3.0 * x * y - 0.5 * y**2 + x  # in the Q2 space of bilinear cells
    h = hessian(basis, u)
    assert h.shape == (2, 2, y_mesh.t.shape[1], basis.X.shape[1])
    np.testing.assert_allclose(h[0, 0], 3.0, atol=1e-10)
    np.testing.assert_allclose(h[0, 1], 3.0, atol=1e-10)
    np.testing.assert_allclose(h[1, 0], 3.0, atol=1e-10)
    np.testing.assert_allclose(h[1, 1], -1.0, atol=1e-10)


def test_q1_hessian_on_non_affine_cells_matches_finite_differences(y_mesh):
    # A Q1 function has a non-zero physical Hessian on a non-parallelogram: check
    # it against differences of scikit-fem's own physical gradients.
    elem = ElementQuad1()
    u = np.random.default_rng(2).normal(size=y_mesh.p.shape[1])
    xi = np.array([[0.3, 0.7], [0.6, 0.2]])
    h, step = 1e-6, np.eye(2)[:, :, None] * 1e-6  # step[:, a]

    def grad_at(points):
        b = CellBasis(y_mesh, elem, quadrature=(points, np.ones(points.shape[1])))
        return b.interpolate(u).grad, b.mapping.DF(points)

    _, jac = grad_at(xi)
    d_ref = np.stack(
        [(grad_at(xi + step[:, a])[0] - grad_at(xi - step[:, a])[0]) / (2 * h) for a in range(2)],
        axis=1,
    )  # (2 (i), 2 (a), M, q): d g_i / d xi_a = H_ij J_ja
    inv = np.linalg.inv(jac.transpose(2, 3, 0, 1)).transpose(2, 3, 0, 1)
    fd = np.einsum("iamq,ajmq->ijmq", d_ref, inv)
    basis = CellBasis(y_mesh, elem)
    exact = hessian(basis, u, xi)
    np.testing.assert_allclose(exact, fd, atol=1e-5 * np.abs(exact).max())
    assert np.abs(exact).max() > 1e-2  # not trivially zero


def test_vector_hessian_components(y_mesh):
    basis = CellBasis(y_mesh, ElementVector(ElementQuad2()))
    x, y = basis.doflocs
    u = np.where(np.arange(basis.N) % 2 == 0, x**2, x * y)
    h = hessian(basis, u)
    np.testing.assert_allclose(h[0, 0, 0], 2.0, atol=1e-10)
    np.testing.assert_allclose(h[1, 0, 1], 1.0, atol=1e-10)
    np.testing.assert_allclose(h[1, 1, 1], 0.0, atol=1e-10)


@pytest.mark.parametrize(
    "elem",
    [ElementQuad1(), ElementQuad2(), ElementVector(ElementQuad1()), ElementVector(ElementQuad2())],
    ids=["Q1", "Q2", "vector Q1", "vector Q2"],
)
def test_the_residual_estimators_gradient_is_scikit_fems(y_mesh, elem):
    # The residual estimator takes the gradient from the Hessian's own pass
    # instead of scikit-fem's interpolate: the same values, in the same layout.
    from fem_adapt.estimate import _derivatives

    basis = CellBasis(y_mesh, elem)
    u = np.random.default_rng(5).normal(size=basis.N)
    grad, hess = _derivatives(basis, u)
    theirs = np.asarray(basis.interpolate(u).grad)
    assert grad.shape == theirs.shape
    np.testing.assert_allclose(grad, theirs, rtol=0, atol=1e-12 * np.abs(theirs).max())
    np.testing.assert_array_equal(hess, hessian(basis, u))


def _poisson(element: str, exact, source=0.0, **kw) -> Poisson:
    return Poisson(element=element, dirichlet=exact, source=source, **kw)


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
@pytest.mark.parametrize("element", ["Q1", "Q2"])
def test_estimators_vanish_on_exact_solutions(y_mesh, method, element):
    u = (lambda x, y: 1 + 2 * x - 3 * y) if element == "Q1" else (lambda x, y: x**2 - y**2 + x * y)
    problem = _poisson(element, u, dirichlet_on=None)
    ind = estimate(problem.solve(y_mesh), method)
    assert ind.eta.shape == (y_mesh.t.shape[1],)
    assert ind.estimate < 1e-10


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_estimators_vanish_on_exact_elasticity(y_mesh, method):
    def disp(x, y):
        return np.stack([0.2 * x - 0.3 * y, 0.05 * x + 0.4 * y])

    sides = y_mesh.with_boundaries({"all": lambda x: np.ones(x.shape[1], dtype=bool)})
    supports = {"all": (lambda x, y: disp(x, y)[0], lambda x, y: disp(x, y)[1])}
    s = Elasticity(supports=supports).solve(sides)
    assert estimate(s, method).estimate < 1e-10


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_directional_parts_sum_to_the_indicator(y_mesh, method):
    s = _poisson("Q1", lambda x, y: np.sin(3 * x) * np.exp(y), source=1.0).solve(y_mesh)
    ind = estimate(s, method)
    assert ind.directional.shape == (2, y_mesh.t.shape[1])
    np.testing.assert_allclose(np.sum(ind.directional**2, axis=0), ind.eta**2, rtol=1e-12)
    assert ind.estimate > 1e-3
    assert ind.method == method


def test_neumann_residual_enters_the_estimate(y_mesh):
    u = lambda x, y: 1 + 2 * x - 3 * y  # noqa: E731
    right = _poisson("Q1", u, neumann_data={"right": 2.0}).solve(y_mesh)
    assert estimate(right, "kelly").estimate < 1e-10
    wrong = _poisson("Q1", u, neumann_data={"right": 5.0}).solve(y_mesh)
    assert estimate(wrong, "kelly").estimate > 0.1


@pytest.mark.parametrize("method", ["residual", "kelly", "zz"])
def test_directional_indicator_finds_the_boundary_layer(method):
    # u varies along x only: the error lives along x, in every cell. Which
    # reference direction is x depends on each cell's corner order.
    mesh = grid(8, 8)
    u = lambda x, y: np.exp(-6.0 * x) + 0 * y  # noqa: E731
    s = _poisson("Q1", u, source=lambda x, y: -36.0 * np.exp(-6.0 * x)).solve(mesh)
    ind = estimate(s, method)
    d0 = mesh.p[:, mesh.t[1]] - mesh.p[:, mesh.t[0]]  # physical vector of direction 0
    along_x = np.where(np.abs(d0[0]) > np.abs(d0[1]), 0, 1)
    cells = np.arange(mesh.t.shape[1])
    x_part = ind.directional[along_x, cells]
    y_part = ind.directional[1 - along_x, cells]
    assert np.sum(x_part**2) > 20 * np.sum(y_part**2)


def test_estimate_rejects_unknown_methods(y_mesh):
    s = _poisson("Q1", 0.0).solve(y_mesh)
    with pytest.raises(InvalidProblemError, match="estimator must be one of"):
        estimate(s, "nope")


def test_edge_flux_integrates_the_normal_flux():
    mesh = grid(4, 3)
    s = Poisson(kappa=2.0, dirichlet=lambda x, y: x).solve(mesh)  # flux (2, 0)
    values = edge_flux(s)
    a, b = mesh.p[:, mesh.facets[0]], mesh.p[:, mesh.facets[1]]
    vertical = np.isclose(a[0], b[0])
    length = np.linalg.norm(b - a, axis=0)
    np.testing.assert_allclose(values[vertical], 2.0 * length[vertical], rtol=1e-12)
    np.testing.assert_allclose(values[~vertical], 0.0, atol=1e-12)


def test_edge_flux_of_elasticity_is_the_traction():
    mesh = grid(4, 2, size=(2.0, 1.0)).with_boundaries(
        {
            "left": lambda x: np.isclose(x[0], 0),
            "bottom": lambda x: np.isclose(x[1], 0),
            "right": lambda x: np.isclose(x[0], 2),
        }
    )
    problem = Elasticity(supports={"left": "x", "bottom": "y"}, traction={"right": (3.0, 0.0)})
    values = edge_flux(problem.solve(mesh))
    a, b = mesh.p[:, mesh.facets[0]], mesh.p[:, mesh.facets[1]]
    vertical = np.isclose(a[0], b[0])
    length = np.linalg.norm(b - a, axis=0)
    # sigma = diag(3, 0): |sigma n| = 3 across vertical edges, 0 across horizontal ones.
    np.testing.assert_allclose(values[vertical], 3.0 * length[vertical], rtol=1e-10)
    np.testing.assert_allclose(values[~vertical], 0.0, atol=1e-10)


@pytest.mark.parametrize(
    ("element", "method", "band"),
    [
        ("Q1", "residual", (1.0, 6.0)),
        ("Q1", "kelly", (1.0, 6.0)),
        ("Q1", "zz", (0.5, 2.0)),
        ("Q2", "residual", (1.0, 8.0)),
    ],
)
def test_estimator_is_efficient_on_the_lshape(element, method, band):
    from cases.lshape import make_case

    case = make_case(element)
    result = adapt(case.problem, case.mesh, estimator=method, rounds=12, max_dofs=6000)
    ratio = result.column("estimate") / result.column("error")
    assert len(ratio) >= 6
    # Estimate / true error stays in a fixed band while the error drops tenfold.
    assert band[0] <= ratio.min() and ratio.max() <= band[1], ratio
    assert ratio.max() / ratio.min() < 1.6, ratio
    assert result.column("error")[-1] < 0.2 * result.column("error")[0]


@pytest.mark.parametrize("estimator", [residual_estimator, kelly_estimator, zz_estimator])
def test_estimators_refuse_a_field_of_the_wrong_length(estimator):
    """Kelly had returned plausible indicators for a u one entry too long."""
    import dataclasses

    problem = Poisson(element="Q1")
    solution = problem.solve(grid(4, 4))
    for u in (np.append(solution.u, 0.0), solution.u[:-1], np.zeros((2, solution.basis.N))):
        bad = dataclasses.replace(solution, u=u)
        with pytest.raises(InvalidProblemError, match=r"solution.u has shape .* expected \(25,\)"):
            estimator(bad)


@pytest.mark.parametrize(
    "estimator", [residual_estimator, kelly_estimator, zz_estimator, edge_flux]
)
def test_estimators_check_their_input_in_one_place(estimator):
    """NaN in u had given NaN indicators; a short u, an unsupported element or a
    basis that is not the problem's had raised from deep inside numpy."""
    import dataclasses

    from skfem import ElementTriP1, MeshTri

    solution = Poisson(element="Q1").solve(grid(4, 4))
    nan = solution.u.copy()
    nan[3] = np.nan
    with pytest.raises(InvalidProblemError, match=r"not finite: DOF 3 is nan \(1 such"):
        estimator(dataclasses.replace(solution, u=nan))
    with pytest.raises(InvalidProblemError, match=r"shape \(24,\), expected \(25,\)"):
        estimator(dataclasses.replace(solution, u=solution.u[:-1]))
    elastic = dataclasses.replace(solution, problem=Elasticity(supports={"left": "fixed"}))
    with pytest.raises(
        InvalidProblemError, match=r"has ElementQuad1, but .* solves with ElementVector\(Elem"
    ):
        estimator(elastic)
    tri = CellBasis(MeshTri(), ElementTriP1())
    triangles = dataclasses.replace(solution, basis=tri, u=np.zeros(tri.N))
    with pytest.raises(InvalidProblemError, match="support ElementQuad1 .* got ElementTriP1"):
        estimator(triangles)


def _energy_error_by_cell(solution, exact_grad, kappa) -> np.ndarray:
    """``int_K kappa |grad(u - u_h)|^2`` per cell, by a fine quadrature."""
    fine = CellBasis(solution.mesh, solution.basis.elem, intorder=8)
    x = np.asarray(fine.global_coordinates())
    diff = exact_grad(*x) - fine.interpolate(solution.u).grad
    return np.sum(kappa[:, None] * np.sum(diff**2, axis=0) * fine.dx, axis=1)


@pytest.mark.parametrize("method", sorted(ESTIMATORS))
def test_estimators_measure_energy_across_a_coefficient_jump(method):
    """kappa = 1 | 100: the same effectivity on both sides. Unweighted, the residual
    estimator had been 10 times less efficient on the stiff side (|kappa grad e|, not
    kappa^(1/2) |grad e|), and Doerfler marking had put half its cells there where the
    true error has almost none."""
    kappa = lambda x, y: np.where(x < 0.5, 1.0, 100.0)  # noqa: E731
    w = lambda x, y: np.sin(2 * np.pi * x) * np.sin(np.pi * y)  # noqa: E731

    def exact_grad(x, y):  # u = w / kappa: continuous, and so is kappa du/dx
        g = np.stack(
            [
                2 * np.pi * np.cos(2 * np.pi * x) * np.sin(np.pi * y),
                np.pi * np.sin(2 * np.pi * x) * np.cos(np.pi * y),
            ]
        )
        return g / kappa(x, y)

    mesh = grid(16, 16)
    problem = Poisson(kappa=kappa, source=lambda x, y: 5 * np.pi**2 * w(x, y), dirichlet=0.0)
    s = problem.solve(mesh)
    err2 = _energy_error_by_cell(s, exact_grad, problem.coefficient(mesh))
    eta2 = estimate(s, method).eta ** 2
    left = mesh.p[0, mesh.t].mean(axis=0) < 0.5
    eff = [np.sqrt(eta2[side].sum() / err2[side].sum()) for side in (left, ~left)]
    assert 0.6 < eff[1] / eff[0] < 1.6, eff


def test_the_stiff_side_of_an_elastic_body_is_not_overweighted():
    """Elasticity divides by E: scaling E scales the estimate like the energy norm."""
    mesh = grid(6, 6).with_boundaries(
        {"left": lambda x: np.isclose(x[0], 0.0), "right": lambda x: np.isclose(x[0], 1.0)}
    )
    etas = []
    for e in (1.0, 200.0):
        problem = Elasticity(E=e, supports={"left": "fixed"}, traction={"right": (0.0, -1.0)})
        s = problem.solve(mesh)
        etas.append(estimate(s, "residual").estimate)
    # u ~ 1 / E, so the energy norm sqrt(u . f) ~ 1 / sqrt(E).
    np.testing.assert_allclose(etas[1], etas[0] / np.sqrt(200.0), rtol=1e-9)


def test_free_boundaries_enter_the_estimate():
    """A boundary with no data is natural (zero flux, zero traction) and its residual
    counts, as if it were listed with zero data; it had been left out."""
    sides = {
        "left": lambda x: np.isclose(x[0], 0.0),
        "right": lambda x: np.isclose(x[0], 1.0),
        "bottom": lambda x: np.isclose(x[1], 0.0),
        "top": lambda x: np.isclose(x[1], 1.0),
    }
    mesh = grid(6, 6).with_boundaries(sides)
    u = lambda x, y: np.cos(np.pi * x) * np.sin(np.pi * y)  # noqa: E731
    f = lambda x, y: 2 * np.pi**2 * u(x, y)  # noqa: E731
    implicit = Poisson(source=f, dirichlet=0.0, dirichlet_on=("bottom", "top"))
    explicit = Poisson(
        source=f,
        dirichlet=0.0,
        dirichlet_on=("bottom", "top"),
        neumann_data={"left": 0.0, "right": 0.0},
    )
    a, b = implicit.solve(mesh), explicit.solve(mesh)
    np.testing.assert_allclose(a.u, b.u)
    for method in ("residual", "kelly"):
        np.testing.assert_allclose(estimate(a, method).eta, estimate(b, method).eta, rtol=1e-12)
    # Elasticity: a roller's free component and the unsupported edges.
    load = {"right": (0.0, -1.0)}
    rolled = Elasticity(supports={"left": "x", "bottom": "y"}, traction=load)
    listed = Elasticity(supports={"left": "x", "bottom": "y"}, traction={**load, "top": (0.0, 0.0)})
    a, b = rolled.solve(mesh), listed.solve(mesh)
    np.testing.assert_allclose(a.u, b.u)
    ea, eb = estimate(a, "kelly").eta, estimate(b, "kelly").eta
    np.testing.assert_allclose(ea, eb, rtol=1e-12)
    # The roller's own component is held, so only the other one's residual counts:
    # a solution with both components free there would differ.
    free = Elasticity(supports={"bottom": "fixed"}, traction=load).solve(mesh)
    parts = free.problem.flux_boundary(mesh)
    left = mesh.boundaries["left"]
    masks = [mask[:, np.isin(facets, left)] for facets, _, mask in parts]
    assert np.concatenate(masks, axis=1).all()  # unsupported: both components natural
    parts = rolled.flux_boundary(mesh)
    masks = [mask[:, np.isin(facets, left)] for facets, _, mask in parts]
    held = np.concatenate(masks, axis=1)
    assert held.shape[1] == len(left) and not held[0].any() and held[1].all()


def test_residual_scale_is_the_cells_thickness_on_sheared_cells():
    """u = sin(pi y) on a 4 x 64 grid sheared by x += s y: the same error for every s.
    The smaller mean width had kept growing with the shear (effectivity 4.9 to 28)."""
    u = lambda x, y: np.sin(np.pi * y) + 0 * x  # noqa: E731
    eff = []
    for shear in (0.0, 8.0):
        base = grid(4, 64)
        mesh = MeshQuad1(np.stack([base.p[0] + shear * base.p[1], base.p[1]]), base.t)
        s = Poisson(source=lambda x, y: np.pi**2 * u(x, y), dirichlet=u).solve(mesh)
        fine = CellBasis(mesh, s.basis.elem, intorder=8)
        x = np.asarray(fine.global_coordinates())
        g = np.stack([0 * x[0], np.pi * np.cos(np.pi * x[1])])
        err = np.sqrt(np.sum(np.sum((g - fine.interpolate(s.u).grad) ** 2, axis=0) * fine.dx))
        eff.append(estimate(s, "residual").estimate / err)
    assert eff[1] < 1.5 * eff[0], eff


def test_a_rollers_reaction_is_not_a_residual():
    """Uniaxial tension on rollers is solved exactly: every estimator vanishes. The
    rollers' reactions (the held components of sigma n) are no residual; counting them
    gives an estimate of order one."""
    sides = {
        "left": lambda x: np.isclose(x[0], 0.0),
        "right": lambda x: np.isclose(x[0], 1.0),
        "bottom": lambda x: np.isclose(x[1], 0.0),
    }
    mesh = jittered_grid(5, 5, amount=0.2, seed=2).with_boundaries(sides)
    problem = Elasticity(supports={"left": "x", "bottom": "y"}, traction={"right": (1.0, 0.0)})
    s = problem.solve(mesh)
    for method in sorted(ESTIMATORS):
        assert estimate(s, method).estimate < 1e-10, method


@pytest.mark.parametrize("kind", ["grid", "jittered", "refined"])
def test_facet_locals_name_each_facets_local_edge_on_both_sides(kind, y_mesh):
    from fem_adapt.estimate import _facet_locals

    mesh = {"grid": grid(5, 3), "jittered": jittered_grid(6, 6, seed=4), "refined": y_mesh}[kind]
    local = _facet_locals(mesh)
    f2t, t2f = mesh.f2t, mesh.t2f
    for side in (0, 1):
        has = f2t[side] >= 0
        cells, facets = f2t[side, has], np.flatnonzero(has)
        # The definition: t2f[k, cell] == facet.
        np.testing.assert_array_equal(t2f[local[side, has], cells], facets)
    assert np.all(local[1, f2t[1] < 0] == -1) and np.all(local >= -1) and np.all(local < 4)
