"""The L-shape case: exact solution, mesh, and the convergence rates of the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import dblquad

from cases.lshape import ENERGY_NORM, exact, exact_grad, lshape_mesh, make_case
from fem_adapt.adapt import adapt, convergence_rate
from fem_adapt.validate import mesh_report


def test_exact_solution_vanishes_on_the_reentrant_edges():
    s = np.linspace(1e-6, 1.0, 50)
    np.testing.assert_allclose(exact(0 * s, s), 0.0, atol=1e-14)  # x = 0, y > 0
    np.testing.assert_allclose(exact(s, 0 * s), 0.0, atol=1e-14)  # y = 0, x > 0
    # phi = 3 pi / 4 on the diagonal x = -y < 0... = pi/2 + pi/4 from the y axis.
    r = 0.5
    assert exact(np.array([-r]), np.array([0.0]))[0] == pytest.approx(
        r ** (2 / 3) * math.sin(2 / 3 * math.pi / 2)
    )
    assert np.all(exact(-s, -s) > 0)


def test_exact_solution_is_harmonic_and_its_gradient_right():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 0, size=(2, 20))  # third quadrant, inside the domain
    h = 1e-4
    lap = exact(x + h, y) + exact(x - h, y) + exact(x, y + h) + exact(x, y - h) - 4 * exact(x, y)
    np.testing.assert_allclose(lap / h**2, 0.0, atol=1e-5)
    fd = np.stack(
        [
            (exact(x + h, y) - exact(x - h, y)) / (2 * h),
            (exact(x, y + h) - exact(x, y - h)) / (2 * h),
        ]
    )
    np.testing.assert_allclose(exact_grad(x, y), fd, rtol=1e-6)


def test_energy_norm():
    # |grad u|^2 = (4/9) r^(-2/3) over three unit squares at the corner.
    square, _ = dblquad(lambda y, x: (x * x + y * y) ** (-1 / 3), 0, 1, 0, 1, epsabs=1e-10)
    assert ENERGY_NORM == pytest.approx(math.sqrt(3 * 4 / 9 * square), rel=1e-6)


def test_mesh():
    mesh = lshape_mesh(2)
    report = mesh_report(mesh)
    assert report.faces == 12 and report.area == pytest.approx(3.0)
    assert report.boundary_length == pytest.approx(8.0)
    assert np.any(np.all(mesh.p == 0.0, axis=0))  # the corner is a vertex
    centres = mesh.p[:, mesh.t].mean(axis=1)
    assert not np.any((centres[0] > 0) & (centres[1] > 0))
    assert len(mesh.boundaries["dirichlet"]) == len(mesh.boundary_facets())


def run(element: str, max_dofs: int, **kw):
    case = make_case(element)
    result = adapt(case.problem, case.mesh, rounds=60, max_dofs=max_dofs, **kw)
    return result, convergence_rate(result.column("dofs"), result.column("error"))


def test_adaptive_q1_rate():
    result, rate = run("Q1", 20000)
    assert result.column("dofs")[-1] > 5000
    assert rate >= 0.45, rate  # optimal 0.5


def test_uniform_q1_rate():
    result, rate = run("Q1", 15000, uniform=True)
    assert len(result.rows) >= 5
    assert rate <= 0.36, rate  # theory 1/3
    assert rate >= 0.30, rate


def test_adaptive_q2_rate():
    result, rate = run("Q2", 20000)
    assert result.column("dofs")[-1] > 5000
    assert rate >= 0.9, rate  # optimal 1


def test_adaptive_beats_uniform():
    adaptive, _ = run("Q1", 4000)
    uniform, _ = run("Q1", 4000, uniform=True)
    assert adaptive.column("error")[-1] < 0.5 * uniform.column("error")[-1]
