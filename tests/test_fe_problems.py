"""FE problems of the adaptive loop: patch tests on refined meshes with y-configurations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skfem import CellBasis, MeshQuad1

from fem_adapt import InvalidProblemError, apply_refinement, formulate, solve
from fem_adapt.meshes import grid, jittered_grid
from solvers.base import FEProblem, SolveError, linear_solve, n_dofs
from solvers.elasticity import Elasticity, lame
from solvers.poisson import Poisson


def with_sides(mesh: MeshQuad1) -> MeshQuad1:
    """The mesh with its four sides named (the domain is a rectangle at the origin)."""
    xmax, ymax = mesh.p[0].max(), mesh.p[1].max()
    tests = {
        "left": lambda x: np.isclose(x[0], 0.0),
        "right": lambda x: np.isclose(x[0], xmax),
        "bottom": lambda x: np.isclose(x[1], 0.0),
        "top": lambda x: np.isclose(x[1], ymax),
    }
    return mesh.with_boundaries(tests)


def refine_twice(mesh: MeshQuad1) -> MeshQuad1:
    """Two rounds of refinement around a circle: y-configurations, history placement."""
    history = None
    for radius in (0.3, 0.15):
        mid = mesh.p[:, mesh.facets].mean(axis=1)
        split = np.flatnonzero(np.hypot(mid[0] - 0.4, mid[1] - 0.45) < radius)
        refined = apply_refinement(mesh, solve(formulate(mesh, split, c=1.0)), history=history)
        assert np.isin(refined.template, [2]).any(), "the test mesh needs y-configurations"
        mesh, history = refined.mesh, refined.history
    return mesh


@pytest.fixture(scope="module")
def y_mesh() -> MeshQuad1:
    """A distorted (bilinear cells) mesh refined twice with y-configurations."""
    return with_sides(refine_twice(jittered_grid(6, 6, amount=0.3, seed=3)))


@pytest.fixture(scope="module")
def y_grid() -> MeshQuad1:
    """A refined rectangle [0, 2] x [0, 1] whose cells stay aligned with x = 1."""
    return with_sides(refine_twice(grid(4, 2, size=(2.0, 1.0))))


def test_problems_satisfy_the_protocol():
    assert isinstance(Poisson(), FEProblem)
    assert isinstance(Elasticity(supports={"left": "fixed"}), FEProblem)


@pytest.mark.parametrize("element", ["Q1", "Q2"])
def test_n_dofs_matches_the_basis(y_mesh, element):
    for problem in (Poisson(element=element), Elasticity(element=element, supports={"a": "x"})):
        elem = problem.skfem_element()
        assert n_dofs(y_mesh, elem) == CellBasis(y_mesh, elem).N


# ---------------------------------------------------------------------------
# Poisson
# ---------------------------------------------------------------------------


def test_poisson_q1_patch_test(y_mesh):
    def u(x, y):
        return 1.0 + 2.0 * x - 3.0 * y

    s = Poisson(element="Q1", dirichlet=u).solve(y_mesh)
    assert np.abs(s.u - u(*s.basis.doflocs)).max() < 1e-12
    grad = lambda x, y: np.stack([2.0 + 0 * x, -3.0 + 0 * y])  # noqa: E731
    assert Poisson(element="Q1", dirichlet=u, exact_grad=grad).error(s) < 1e-12


@pytest.mark.parametrize(
    ("u", "f"),
    [
        (lambda x, y: x**2 + x * y - y**2 + x, 0.0),  # harmonic
        (lambda x, y: x**2 + y**2, -4.0),
    ],
)
def test_poisson_q2_patch_test(y_mesh, u, f):
    # Q2 on bilinear cells holds every quadratic (products of Q1 functions).
    s = Poisson(element="Q2", dirichlet=u, source=f).solve(y_mesh)
    assert np.abs(s.u - u(*s.basis.doflocs)).max() < 1e-11


@pytest.mark.parametrize("element", ["Q1", "Q2"])
def test_piecewise_coefficient_and_neumann(y_grid, element):
    # kappa = 1 on x < 1, 4 on x > 1; u piecewise linear with a continuous flux 1.
    def u(x, y):
        return np.where(x < 1.0, x, 1.0 + (x - 1.0) / 4.0) + 0.0 * y

    kappa = lambda x, y: np.where(x < 1.0, 1.0, 4.0)  # noqa: E731
    problem = Poisson(
        element=element,
        kappa=kappa,
        dirichlet=u,
        dirichlet_on=("left", "top", "bottom"),
        neumann_data={"right": 1.0},  # kappa du/dn = 4 * 1/4
    )
    s = problem.solve(y_grid)
    assert np.abs(s.u - u(*s.basis.doflocs)).max() < 1e-11
    # Wrong Neumann data changes the solution: the data are really used.
    wrong = Poisson(
        element=element,
        kappa=kappa,
        dirichlet=u,
        dirichlet_on=("left", "top", "bottom"),
        neumann_data={"right": 2.0},
    ).solve(y_grid)
    assert np.abs(wrong.u - u(*wrong.basis.doflocs)).max() > 1e-2


def test_subdomain_coefficients():
    mesh = grid(2, 1, size=(2.0, 1.0))
    mesh = MeshQuad1(mesh.p, mesh.t, _subdomains={"a": np.array([0])})
    kappa = Poisson(kappa={"a": 3.0, "default": 1.0}).coefficient(mesh)
    assert kappa.tolist() == [3.0, 1.0]
    with pytest.raises(InvalidProblemError, match="unknown subdomain"):
        Poisson(kappa={"b": 1.0}).coefficient(mesh)
    with pytest.raises(InvalidProblemError, match="default"):
        Poisson(kappa={"a": 1.0}).coefficient(mesh)


def test_poisson_errors(y_mesh):
    with pytest.raises(InvalidProblemError, match="element"):
        Poisson(element="Q3")
    with pytest.raises(InvalidProblemError, match="unknown boundary 'nope'"):
        Poisson(neumann_data={"nope": 1.0}).solve(y_mesh)
    with pytest.raises(InvalidProblemError, match="kappa must be > 0"):
        Poisson(kappa=-1.0).solve(y_mesh)
    # Data of the wrong shape had raised numpy's broadcast error, naming nothing.
    m = y_mesh.t.shape[1]
    with pytest.raises(
        InvalidProblemError, match=rf"kappa\(x, y\) .* \({m},\) .* got shape \(3,\)"
    ):
        Poisson(kappa=lambda x, y: np.ones(3)).solve(y_mesh)
    with pytest.raises(InvalidProblemError, match=r"source\(x, y\) must give .* got shape \(3,\)"):
        Poisson(source=lambda x, y: np.ones(3)).solve(y_mesh)
    # ... while a value that broadcasts is taken, as before.
    one = Poisson(kappa=lambda x, y: np.full(1, 2.0)).solve(y_mesh)
    assert np.allclose(one.u, Poisson(kappa=2.0).solve(y_mesh).u)


def test_singular_system_is_a_solve_error():
    from scipy.sparse import csr_matrix

    with pytest.raises(SolveError, match="singular|failed"):
        linear_solve(csr_matrix(np.zeros((3, 3))), np.ones(3))


# ---------------------------------------------------------------------------
# Elasticity
# ---------------------------------------------------------------------------

ALL_SIDES = ("left", "right", "bottom", "top")


@pytest.mark.parametrize("plane", ["stress", "strain"])
def test_elasticity_q1_patch_test(y_mesh, plane):
    def disp(x, y):
        return np.stack([0.1 + 0.2 * x - 0.3 * y, -0.2 + 0.05 * x + 0.4 * y])

    supports = {s: (lambda x, y: disp(x, y)[0], lambda x, y: disp(x, y)[1]) for s in ALL_SIDES}
    problem = Elasticity(element="Q1", E=200.0, nu=0.3, plane=plane, supports=supports)
    s = problem.solve(y_mesh)
    x = s.basis.doflocs
    expected = np.where(np.arange(s.basis.N) % 2 == 0, disp(*x)[0], disp(*x)[1])
    assert np.abs(s.u - expected).max() < 1e-12


def test_elasticity_q2_patch_test_with_body_force(y_mesh):
    e, nu = 10.0, 0.25
    lam, mu = lame(e, nu, "strain")

    def disp(x, y):
        return np.stack([x**2, x * y])

    # -div sigma for u = (x^2, x y): ((5 mu + 3 lam), 0) with the sign flipped.
    force = (-(5.0 * mu + 3.0 * lam), 0.0)
    supports = {s: (lambda x, y: disp(x, y)[0], lambda x, y: disp(x, y)[1]) for s in ALL_SIDES}
    problem = Elasticity(element="Q2", E=e, nu=nu, body_force=force, supports=supports)
    s = problem.solve(y_mesh)
    x = s.basis.doflocs
    expected = np.where(np.arange(s.basis.N) % 2 == 0, disp(*x)[0], disp(*x)[1])
    assert np.abs(s.u - expected).max() < 1e-10


@pytest.mark.parametrize("element", ["Q1", "Q2"])
@pytest.mark.parametrize("plane", ["stress", "strain"])
def test_uniaxial_tension_plane_stress_and_strain(y_grid, element, plane):
    # A bar pulled by T on the right, on rollers left (ux = 0) and bottom (uy = 0):
    # sigma_xx = T is the only stress. Plane stress: eps_xx = T/E, eps_yy = -nu T/E;
    # plane strain: eps_xx = (1 - nu^2) T/E, eps_yy = -nu (1 + nu) T/E. Feeding
    # plane_stress()'s Lame parameters to lame_parameters() again breaks both.
    e, nu, traction = 100.0, 0.3, 2.0
    problem = Elasticity(
        element=element,
        E=e,
        nu=nu,
        plane=plane,
        supports={"left": "x", "bottom": "y"},
        traction={"right": (traction, 0.0)},
    )
    s = problem.solve(y_grid)
    if plane == "stress":
        exx, eyy = traction / e, -nu * traction / e
    else:
        exx, eyy = (1 - nu**2) * traction / e, -nu * (1 + nu) * traction / e
    x = s.basis.doflocs
    expected = np.where(np.arange(s.basis.N) % 2 == 0, exx * x[0], eyy * x[1])
    assert np.abs(s.u - expected).max() < 1e-12


def test_lame_parameters():
    e, nu = 3.0, 0.25
    assert lame(e, nu, "stress") == pytest.approx((e * nu / (1 - nu**2), e / (2 * (1 + nu))))
    assert lame(e, nu, "strain") == pytest.approx(
        (e * nu / ((1 + nu) * (1 - 2 * nu)), e / (2 * (1 + nu)))
    )
    with pytest.raises(InvalidProblemError, match="plane"):
        lame(e, nu, "shell")


def test_elasticity_energy_error_is_zero_for_the_exact_solution(y_mesh):
    def disp(x, y):
        return np.stack([0.2 * x - 0.3 * y, 0.05 * x + 0.4 * y])

    def grad(x, y):
        one = np.ones_like(x)
        return np.array([[0.2 * one, -0.3 * one], [0.05 * one, 0.4 * one]])

    supports = {s: (lambda x, y: disp(x, y)[0], lambda x, y: disp(x, y)[1]) for s in ALL_SIDES}
    problem = Elasticity(supports=supports, exact_grad=grad)
    assert problem.error(problem.solve(y_mesh)) < 1e-12
    off = Elasticity(supports=supports, exact_grad=lambda x, y: 2 * grad(x, y))
    assert off.error(problem.solve(y_mesh)) > 0.1


def test_elasticity_errors(y_mesh):
    with pytest.raises(InvalidProblemError, match="supports"):
        Elasticity()
    with pytest.raises(InvalidProblemError, match="nu"):
        Elasticity(nu=0.5, supports={"left": "fixed"})
    with pytest.raises(InvalidProblemError, match="'fixed', 'x', 'y'"):
        Elasticity(supports={"left": "z"}).solve(y_mesh)
    with pytest.raises(InvalidProblemError, match=r"body_force must give .* got shape \(3, 1, 1\)"):
        Elasticity(supports={"left": "fixed"}, body_force=(1.0, 2.0, 3.0)).solve(y_mesh)


def test_poisson_error_is_the_energy_norm():
    """kappa = 4 had left the error at |u - u_h|_H1 while the estimate measured energy
    (the efficiency doubled)."""
    u = lambda x, y: np.sin(np.pi * x) * np.sin(np.pi * y)  # noqa: E731

    def grad_u(x, y):
        return np.stack(
            [
                np.pi * np.cos(np.pi * x) * np.sin(np.pi * y),
                np.pi * np.sin(np.pi * x) * np.cos(np.pi * y),
            ]
        )

    mesh = grid(8, 8)
    errors = []
    for kappa in (1.0, 4.0):
        problem = Poisson(
            kappa=kappa, source=lambda x, y, k=kappa: 2 * np.pi**2 * k * u(x, y), exact_grad=grad_u
        )
        errors.append(problem.error(problem.solve(mesh)))
    np.testing.assert_allclose(errors[1], 2.0 * errors[0], rtol=1e-10)


# ---------------------------------------------------------------------------
# Linear solvers
# ---------------------------------------------------------------------------


def test_unknown_linear_solver_is_refused_when_the_problem_is_made():
    for make in (Poisson, lambda **kw: Elasticity(supports={"left": "fixed"}, **kw)):
        with pytest.raises(InvalidProblemError, match="one of direct, pardiso, cg, got 'lu'"):
            make(linear_solver="lu")
    with pytest.raises(InvalidProblemError, match="got 'lu'"):
        linear_solve(np.eye(2), np.ones(2), "lu")


def test_pardiso_without_pypardiso_says_how_to_get_it(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pypardiso", None)  # import raises ImportError
    with pytest.raises(InvalidProblemError, match=r"needs pypardiso.*fem-adapt\[pardiso\]"):
        Poisson(linear_solver="pardiso")


@pytest.mark.parametrize("element", ["Q1", "Q2"])
def test_pardiso_solves_as_superlu_does(y_mesh, element):
    """Poisson and plane elasticity (with body force) on a mesh with y-configurations:
    PARDISO's solution equals SuperLU's to round-off, and twice in a row bit for bit."""
    pytest.importorskip("pypardiso")
    problems = (
        Poisson(element=element, source=lambda x, y: 1.0 + x * y),
        Elasticity(
            element=element, supports={"left": "fixed"}, body_force=lambda x, y: (0.0 * x, -1.0 + y)
        ),
    )
    for problem in problems:
        reference = problem.solve(y_mesh).u
        fast = replace(problem, linear_solver="pardiso")
        u = fast.solve(y_mesh).u
        assert np.abs(reference).max() > 1e-3  # a solution worth comparing
        np.testing.assert_allclose(u, reference, rtol=0, atol=1e-10 * np.abs(reference).max())
        assert np.array_equal(u, fast.solve(y_mesh).u)


def test_pardiso_refuses_a_matrix_that_is_not_positive_definite():
    pytest.importorskip("pypardiso")
    from scipy.sparse import csr_matrix

    indefinite = csr_matrix(np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(SolveError, match="PARDISO failed on a system of size 2 .*-4"):
        linear_solve(indefinite, np.ones(2), "pardiso")
    with pytest.raises(SolveError, match="PARDISO failed on a system of size 3 .*empty row"):
        linear_solve(csr_matrix(np.zeros((3, 3))), np.ones(3), "pardiso")


@settings(max_examples=15, deadline=None)
@given(
    nx=st.integers(2, 9),
    ny=st.integers(2, 9),
    amount=st.floats(0.0, 0.2),
    seed=st.integers(0, 10_000),
    element=st.sampled_from(["Q1", "Q2"]),
    contrast=st.floats(1e-3, 1e3),
)
def test_pardiso_and_superlu_agree_on_random_meshes(nx, ny, amount, seed, element, contrast):
    """Jittered meshes, a coefficient jumping by ``contrast`` across x = 0.5 and a
    source: PARDISO's and SuperLU's solutions agree to round-off of the system's
    conditioning (both are direct)."""
    pytest.importorskip("pypardiso")
    mesh = with_sides(jittered_grid(nx, ny, amount=amount, seed=seed))
    problem = Poisson(
        element=element,
        kappa=lambda x, y: np.where(x < 0.5, 1.0, contrast),
        source=lambda x, y: np.cos(3.0 * x) + y,
        dirichlet_on=("left", "bottom"),
    )
    reference = problem.solve(mesh).u
    u = replace(problem, linear_solver="pardiso").solve(mesh).u
    scale = np.abs(reference).max()
    assert scale > 0
    tolerance = 1e-9 * scale * max(contrast, 1 / contrast)
    np.testing.assert_allclose(u, reference, rtol=0, atol=tolerance)
