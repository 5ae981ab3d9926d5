"""Quad meshes for tests, cases and benchmarks, as ``skfem.MeshQuad1``."""

from __future__ import annotations

import numpy as np
from skfem import MeshQuad1

__all__ = ["grid", "jittered_grid", "annulus", "gmsh_quad_mesh"]


def grid(nx: int, ny: int, *, size: tuple[float, float] = (1.0, 1.0)) -> MeshQuad1:
    """Structured ``nx`` x ``ny`` grid of the rectangle ``[0, size[0]] x [0, size[1]]``.

    Cells are clockwise, as scikit-fem's ``init_tensor`` makes them.

    Parameters
    ----------
    nx, ny : int
        Cells along x and y.
    size : (float, float)
        The rectangle's width and height.

    Returns
    -------
    skfem.MeshQuad1
        ``nx * ny`` quads.
    """
    return MeshQuad1.init_tensor(np.linspace(0, size[0], nx + 1), np.linspace(0, size[1], ny + 1))


def jittered_grid(nx: int, ny: int, *, amount: float = 0.25, seed: int = 0) -> MeshQuad1:
    """Grid of the unit square with interior vertices moved by up to ``amount`` cell widths.

    Cells stay convex for ``amount < 0.25``: every corner's cross product is at
    least ``(1 - 4 amount) h_x h_y``, since each edge vector moves by at most
    ``2 amount`` cell widths per coordinate (at 0.25, the default, with
    probability one). Larger amounts may fold cells (at 0.4, about every other
    8 x 8 grid has a non-convex cell).

    Parameters
    ----------
    nx, ny : int
        Cells along x and y.
    amount : float
        Largest move of a vertex, per coordinate, in cell widths.
    seed : int
        Of the random moves (the same seed gives the same mesh).

    Returns
    -------
    skfem.MeshQuad1
        ``nx * ny`` quads, the boundary vertices in place.
    """
    m = grid(nx, ny)
    rng = np.random.default_rng(seed)
    p = m.p.copy()
    interior = (p[0] > 0) & (p[0] < 1) & (p[1] > 0) & (p[1] < 1)
    h = np.array([[1.0 / nx], [1.0 / ny]])
    p[:, interior] += amount * h * rng.uniform(-1, 1, size=(2, int(interior.sum())))
    return MeshQuad1(p, m.t)


def annulus(
    n_around: int, n_along: int, *, r_inner: float = 1.0, r_outer: float = 2.0
) -> tuple[MeshQuad1, np.ndarray]:
    """The paper's "cylinder" as a planar annulus, clockwise cells.

    Parameters
    ----------
    n_around : int
        Cells around the annulus (the inner loop's edges).
    n_along : int
        Cells from the inner to the outer circle.
    r_inner, r_outer : float
        The radii.

    Returns
    -------
    mesh : MeshQuad1
        ``n_around * n_along`` quads.
    inner : (n_around, 2) int array
        The vertex pairs of the inner boundary loop.
    """
    theta = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    radius = np.linspace(r_inner, r_outer, n_along + 1)
    rr, tt = np.meshgrid(radius, theta, indexing="ij")
    p = np.vstack([(rr * np.cos(tt)).ravel(), (rr * np.sin(tt)).ravel()])
    idx = np.arange(p.shape[1]).reshape(n_along + 1, n_around)
    i, j = np.meshgrid(np.arange(n_along), np.arange(n_around), indexing="ij")
    jn = (j + 1) % n_around
    t = np.vstack(
        [idx[i, j].ravel(), idx[i, jn].ravel(), idx[i + 1, jn].ravel(), idx[i + 1, j].ravel()]
    )
    inner = np.stack([idx[0], np.roll(idx[0], -1)], axis=1)
    return MeshQuad1(p, t), inner


def gmsh_quad_mesh(size: float = 0.3, *, shape: str = "disk", seed: int = 0) -> MeshQuad1:
    """Unstructured all-quad mesh from gmsh (recombined, Blossom), made in-process.

    Parameters
    ----------
    size : float
        Target element size.
    shape : {"disk", "square", "lshape"}
    seed : int
        Perturbs the size field a little, so different seeds give different meshes.
    """
    import gmsh

    rng = np.random.default_rng(seed)
    gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("quad")
        occ = gmsh.model.occ
        if shape == "disk":
            occ.addDisk(0, 0, 0, 1, 1)
        elif shape == "square":
            occ.addRectangle(0, 0, 0, 1, 1)
        elif shape == "lshape":
            a = occ.addRectangle(-1, -1, 0, 2, 2)
            b = occ.addRectangle(0, 0, 0, 1, 1)
            occ.cut([(2, a)], [(2, b)])
        else:
            raise ValueError(f"shape must be 'disk', 'square' or 'lshape', got {shape!r}")
        occ.synchronize()
        h = size * (1 + 0.2 * rng.uniform())
        gmsh.option.setNumber("Mesh.MeshSizeMin", h)
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.option.setNumber("Mesh.RecombineAll", 1)
        gmsh.option.setNumber("Mesh.Algorithm", 8)
        gmsh.option.setNumber("Mesh.RecombinationAlgorithm", 1)
        gmsh.option.setNumber("Mesh.RandomSeed", int(seed))
        gmsh.model.mesh.generate(2)
        node_tags, coords, _ = gmsh.model.mesh.getNodes()
        types, _, elem_nodes = gmsh.model.mesh.getElements(2)
    finally:
        gmsh.finalize()
    quads = [en for ty, en in zip(types, elem_nodes, strict=True) if ty == 3]
    if len(quads) != 1 or len(types) != 1:
        raise RuntimeError("gmsh did not produce an all-quad mesh")
    order = np.argsort(node_tags)
    xy = coords.reshape(-1, 3)[order, :2].T
    t = np.searchsorted(node_tags[order], quads[0]).reshape(-1, 4).T
    used = np.unique(t)
    remap = np.full(xy.shape[1], -1)
    remap[used] = np.arange(used.size)
    return MeshQuad1(np.ascontiguousarray(xy[:, used]), remap[t])
