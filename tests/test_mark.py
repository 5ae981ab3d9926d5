"""Marking: Doerfler and maximum strategies, isotropic and anisotropic edge sets."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fem_adapt import InvalidProblemError, apply_refinement, formulate, solve
from fem_adapt.estimate import Indicators, edge_flux
from fem_adapt.mark import doerfler, edges_above, element_edges, mark, maximum
from fem_adapt.meshes import grid, jittered_grid
from solvers.poisson import Poisson


@given(
    st.lists(st.floats(0.0, 10.0, allow_nan=False), min_size=1, max_size=30),
    st.floats(0.05, 1.0),
)
@settings(max_examples=200, deadline=None)
def test_doerfler_marks_a_minimal_bulk(values, theta):
    eta = np.array(values)
    marked = doerfler(eta, theta)
    total = np.sum(eta**2)
    if total == 0:
        assert not marked.any()
        return
    got = np.sum(eta[marked] ** 2)
    assert got >= theta * total * (1 - 1e-9)
    # Minimal: the same number of the largest indicators is needed, one fewer is not.
    k = int(marked.sum())
    top = np.sort(eta**2)[::-1]
    assert top[: k - 1].sum() < theta * total * (1 - 1e-12) or k == 1
    # The marked elements are the largest ones.
    if k < len(eta):
        assert eta[marked].min() >= eta[~marked].max()


def test_doerfler_is_deterministic_on_ties():
    eta = np.ones(10)
    marked = doerfler(eta, 0.35)
    assert marked.tolist() == [True] * 4 + [False] * 6


def test_maximum_marking():
    eta = np.array([0.1, 1.0, 0.5, 0.49, 0.0])
    assert maximum(eta, 0.5).tolist() == [False, True, True, False, False]
    assert not maximum(np.zeros(3), 0.5).any()


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5])
def test_theta_is_checked(bad):
    with pytest.raises(InvalidProblemError, match="theta"):
        doerfler(np.ones(3), bad)


def test_indicators_are_checked():
    with pytest.raises(InvalidProblemError, match="finite"):
        doerfler(np.array([1.0, np.nan]), 0.5)
    with pytest.raises(InvalidProblemError, match="shape"):
        maximum(np.ones((2, 2)), 0.5)


@pytest.fixture(scope="module")
def mesh():
    return jittered_grid(5, 4, seed=4)


def test_directional_indicators_ratio_and_cells_are_checked(mesh):
    """NaN or negative directional parts, ratio NaN and triangles had passed or
    raised numpy's IndexError."""
    from skfem import MeshTri

    m = mesh.t.shape[1]
    marked = np.ones(m, dtype=bool)
    for bad in (np.nan, -0.5):
        directional = np.ones((2, m))
        directional[0, 5] = bad
        with pytest.raises(InvalidProblemError, match=r"finite and >= 0, got .* at element 5 \(1 "):
            element_edges(mesh, marked, directional)
    with pytest.raises(InvalidProblemError, match="ratio must be >= 1, got nan"):
        element_edges(mesh, marked, np.ones((2, m)), ratio=np.nan)
    tri = MeshTri()
    with pytest.raises(
        InvalidProblemError, match=r"MeshQuad1 .* got MeshTri1 with t2f of shape \(3,"
    ):
        element_edges(tri, np.ones(tri.t.shape[1], dtype=bool), anisotropic=False)


def test_isotropic_edges_are_all_edges_of_marked_elements(mesh):
    marked = np.zeros(mesh.t.shape[1], dtype=bool)
    marked[[0, 7, 13]] = True
    edges, direction = element_edges(mesh, marked, anisotropic=False)
    expected = np.zeros(mesh.facets.shape[1], dtype=bool)
    expected[mesh.t2f[:, marked].ravel()] = True
    assert np.array_equal(edges, expected)
    assert set(direction[marked]) == {2} and set(direction[~marked]) == {-1}


def test_anisotropic_edges_follow_the_direction(mesh):
    m = mesh.t.shape[1]
    marked = np.zeros(m, dtype=bool)
    marked[[1, 2, 3]] = True
    directional = np.ones((2, m))
    directional[:, 1] = (5.0, 1.0)  # error along direction 0: split local edges 0 and 2
    directional[:, 2] = (1.0, 5.0)  # along direction 1: local edges 1 and 3
    directional[:, 3] = (1.5, 1.0)  # comparable: all four
    edges, direction = element_edges(mesh, marked, directional, ratio=2.0)
    assert direction[[1, 2, 3]].tolist() == [0, 1, 2]
    expected = np.zeros(mesh.facets.shape[1], dtype=bool)
    expected[mesh.t2f[[0, 2], 1]] = True
    expected[mesh.t2f[[1, 3], 2]] = True
    expected[mesh.t2f[:, 3]] = True
    assert np.array_equal(edges, expected)


def test_equal_directions_with_ratio_one_split_both_ways():
    # Both tests hold for ratio 1 and equal parts; the second one had won (direction 1).
    mesh = grid(1, 1)
    edges, direction = element_edges(mesh, np.ones(1, dtype=bool), np.ones((2, 1)), ratio=1.0)
    assert direction.tolist() == [2] and edges.all()
    _, direction = element_edges(mesh, np.ones(1, dtype=bool), np.array([[1.0], [0.5]]), ratio=1.0)
    assert direction.tolist() == [0]


@pytest.mark.parametrize("amount", [0.1, 0.2, 0.249])
def test_jittered_grid_cells_are_convex_below_a_quarter(amount):
    for seed in range(10):
        m = jittered_grid(8, 8, amount=amount, seed=seed)
        x = m.p[:, m.t]
        e = np.roll(x, -1, axis=1) - x
        turn = e[0] * np.roll(e[1], -1, axis=0) - e[1] * np.roll(e[0], -1, axis=0)
        # grid() cells run clockwise: every corner turns the same way as the cell.
        assert (turn * np.sign(turn.sum(axis=0))).min() >= (1 - 4 * amount) / 64 - 1e-12


def test_anisotropic_split_halves_the_cell_along_its_direction():
    # Splitting local edges 0 and 2 of a cell cuts it across direction 0 (1-to-2).
    mesh = grid(1, 1)
    marked = np.ones(1, dtype=bool)
    edges, _ = element_edges(mesh, marked, np.array([[4.0], [1.0]]))
    refined = apply_refinement(mesh, solve(formulate(mesh, edges)))
    assert refined.mesh.t.shape[1] == 2
    d0 = mesh.p[:, mesh.t[1, 0]] - mesh.p[:, mesh.t[0, 0]]
    # Both children are half as long as the parent along direction 0.
    x = refined.mesh.p[:, refined.mesh.t]
    extent = np.abs(np.einsum("i,ikm->km", d0 / np.linalg.norm(d0), x))
    np.testing.assert_allclose(np.ptp(extent, axis=0), 0.5)


def test_mark_combines_both_steps(mesh):
    rng = np.random.default_rng(0)
    m = mesh.t.shape[1]
    eta = rng.uniform(size=m)
    ind = Indicators(eta=eta, directional=np.stack([eta / np.sqrt(2)] * 2))
    marking = mark(mesh, ind, strategy="doerfler", theta=0.4, anisotropic=True)
    assert np.array_equal(marking.elements, doerfler(eta, 0.4))
    assert marking.n_edges == len(marking.split) > 0
    everything = mark(mesh, ind, strategy="all")
    assert everything.edges.all() and everything.elements.all()
    with pytest.raises(InvalidProblemError, match="marking must be one of"):
        mark(mesh, ind, strategy="random")
    with pytest.raises(InvalidProblemError, match="shape"):
        mark(mesh, Indicators(eta=eta[:-1], directional=np.ones((2, m - 1))))
    with pytest.raises(InvalidProblemError, match="directional"):
        element_edges(mesh, marking.elements, np.ones((2, m + 1)))
    # (p, t) arrays: an AttributeError on t2f before.
    with pytest.raises(InvalidProblemError, match="expects a skfem MeshQuad1.*got tuple"):
        element_edges((mesh.p, mesh.t), marking.elements, anisotropic=False)


def test_threshold_on_edge_flux():
    # The roof example's rule: split the edges carrying much flux.
    mesh = grid(4, 4)
    s = Poisson(dirichlet=lambda x, y: x**2).solve(mesh)
    values = edge_flux(s)
    split = edges_above(values, 0.3)
    assert 0 < split.sum() < len(split)
    assert values[split].min() > 0.3 >= values[~split].max()
    with pytest.raises(InvalidProblemError, match="shape"):
        edges_above(np.ones((2, 2)), 0.0)


def test_edges_above_refuses_nan_values_and_thresholds():
    # NaN compares False, so its edge would silently stay out of S.
    values = np.array([0.1, np.nan, 2.0, np.nan])
    with pytest.raises(InvalidProblemError, match=r"edge 1 is NaN \(2 such edges\)"):
        edges_above(values, 0.5)
    with pytest.raises(InvalidProblemError, match="threshold is NaN"):
        edges_above(np.array([0.1, 2.0]), float("nan"))
    # Infinite values are ordered and stay allowed.
    assert edges_above(np.array([np.inf, -np.inf, 1.0]), 0.5).tolist() == [True, False, True]
