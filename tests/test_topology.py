"""share_facets: scikit-fem's facet arrays from the topology, equal to its own."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from skfem import CellBasis, ElementQuad2, MeshQuad1, MeshTri
from skfem.assembly import Dofs

from fem_adapt import InvalidMeshError, apply_refinement, formulate, quad_topology, solve
from fem_adapt.meshes import grid, jittered_grid
from fem_adapt.stable import refine_stable
from fem_adapt.topology import share_facets


def _copy(mesh) -> MeshQuad1:
    return MeshQuad1(mesh.p.copy(), mesh.t.copy())


def _assert_same_facets(shared, own) -> None:
    for name in ("facets", "t2f", "f2t"):
        a, b = getattr(shared, name), getattr(own, name)
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    np.testing.assert_array_equal(shared.boundary_facets(), own.boundary_facets())
    np.testing.assert_array_equal(
        Dofs(shared, ElementQuad2()).element_dofs, Dofs(own, ElementQuad2()).element_dofs
    )


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(2, 9),
    seed=st.integers(0, 10_000),
    fraction=st.floats(0.0, 0.6),
    stable=st.booleans(),
)
def test_shared_facets_equal_scikit_fems_own(n, seed, fraction, stable):
    # Refined meshes (y-configurations, 1-to-2, 1-to-4, opened regions) have
    # cells in template order, not grid order: the numbering must still match.
    rng = np.random.default_rng(seed)
    mesh = jittered_grid(n, n + 1, amount=0.2, seed=seed)
    split = np.union1d(np.flatnonzero(rng.random(mesh.facets.shape[1]) < fraction), [seed % 7])
    if stable:
        first = refine_stable(mesh, split, c=1.0)
        m1 = first.mesh
        again = np.union1d(np.flatnonzero(rng.random(m1.facets.shape[1]) < fraction), [seed % 5])
        out = refine_stable(m1, again, c=1.0, history=first.history, regions=first.regions).mesh
    else:
        out = apply_refinement(mesh, solve(formulate(mesh, split, c=1.0))).mesh
    shared, own = _copy(out), _copy(out)
    assert share_facets(shared)
    _assert_same_facets(shared, own)


def test_share_facets_leaves_other_meshes_alone():
    mesh = jittered_grid(3, 3, seed=1)
    # Facets built already: kept as they are (the very arrays).
    built = _copy(mesh)
    facets = built.facets
    assert not share_facets(built)
    assert built.facets is facets
    # Not a quad mesh: scikit-fem builds its own.
    tri = MeshTri()
    assert not share_facets(tri)
    assert not hasattr(tri, "_facets")
    # A topology of another mesh is refused, not shared.
    grid = jittered_grid(3, 4)
    other = quad_topology(grid.p.copy(), grid.t.copy())
    fresh = _copy(mesh)
    with pytest.raises(InvalidMeshError, match="not of this mesh"):
        share_facets(fresh, other)
    assert not hasattr(fresh, "_facets")


def test_a_basis_on_a_shared_mesh_solves_the_same():
    # Through scikit-fem's assembly and boundary DOFs, not only the arrays.
    from skfem import BilinearForm, LinearForm, condense
    from skfem import solve as fe_solve
    from skfem.helpers import dot, grad

    mesh = refine_stable(jittered_grid(5, 5, seed=3), np.arange(0, 60, 3), c=1.0).mesh

    @BilinearForm
    def laplace(u, v, w):
        return dot(grad(u), grad(v))

    @LinearForm
    def load(v, w):
        return w.x[0] * v

    def run(m):
        basis = CellBasis(m, ElementQuad2())
        a, b = laplace.assemble(basis), load.assemble(basis)
        return fe_solve(*condense(a, b, D=basis.get_dofs()))

    shared, own = _copy(mesh), _copy(mesh)
    assert share_facets(shared)
    np.testing.assert_array_equal(run(shared), run(own))


@pytest.mark.parametrize("nx, ny", [(1, 1), (3, 5), (7, 2)])
def test_strips_are_the_chords_of_the_grid_and_computed_on_demand(nx, ny):
    """Opposite edges of every face share a strip; a structured nx x ny grid has
    nx + ny strips (its rows and columns of edges); the ids are computed on first
    use, read-only, and the same on a second read."""
    mesh = grid(nx, ny)
    topo = quad_topology(mesh.p, mesh.t, keep=False)
    assert "strips" not in vars(topo)  # not built with the topology
    strips = topo.strips
    fe = topo.face_edges
    assert np.array_equal(strips[fe[0]], strips[fe[2]])
    assert np.array_equal(strips[fe[1]], strips[fe[3]])
    assert topo.n_strips == nx + ny == np.unique(strips).size
    assert not strips.flags.writeable and topo.strips is strips
