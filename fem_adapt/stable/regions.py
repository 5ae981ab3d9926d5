"""y-regions: the three quads of an earlier 1-to-3 split, their edges, roles and
the parametric squares where a y may go (paper Eqs. 11-12)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import (
    InvalidProblemError,
)
from ..topology import QuadTopology

log = logging.getLogger(__name__)


# Slots of a region's edges, (R, 9) arrays.
LONG1, LONG2, S_V0M0, S_M0V1, S_V1M1, S_M1V2, I_CM0, I_CM1, DIAG = range(9)
X, ZERO = 9, 10
REGION_EDGE_NAMES = (
    "long (v2, v3)",
    "long (v3, v0)",
    "short (v0, m0)",
    "short (m0, v1)",
    "short (v1, m1)",
    "short (m1, v2)",
    "inner (c, m0)",
    "inner (c, m1)",
    "diagonal (c, v3)",
)
# Vertex roles, (R, 7) arrays.
V0, V1, V2, V3, M0, M1, C = range(7)
_EDGE_VERTS = np.array(
    [[V2, V3], [V3, V0], [V0, M0], [M0, V1], [V1, M1], [M1, V2], [C, M0], [C, M1], [C, V3]]
)
# The 2 x 2 grid: corner roles (L1 = 7, L2 = 8) and the slot of each local edge.
L1, L2 = 7, 8
GRID_CORNERS = np.array([[V0, M0, C, L2], [V1, M1, C, M0], [V2, L1, C, M1], [V3, L2, C, L1]])
GRID_SLOTS = np.array(
    [
        [S_V0M0, I_CM0, X, ZERO],
        [S_V1M1, I_CM1, I_CM0, S_M0V1],
        [ZERO, X, I_CM1, S_M1V2],
        [ZERO, X, X, ZERO],
    ]
)
# Region face that holds each grid cell (G3 straddles B and C; B is its parent).
GRID_PARENT_ROLE = np.array([2, 0, 1, 1])  # index into faces (A, B, C)
FROZEN, FREE, OPEN = 0, 1, 2


@dataclass(frozen=True, eq=False)
class YRegions:
    """The y-regions of a mesh.

    Attributes
    ----------
    faces : (R, 3) int array
        Faces A (corner square), B, C of each region.
    vertices : (R, 7) int array
        Vertices v0, v1, v2, v3, m0, m1, c (see the diagram of :mod:`fem_adapt.stable`).
    """

    faces: np.ndarray
    vertices: np.ndarray

    @property
    def n_regions(self) -> int:
        return int(self.faces.shape[0])

    @classmethod
    def empty(cls) -> YRegions:
        return cls(np.zeros((0, 3), dtype=np.int64), np.zeros((0, 7), dtype=np.int64))

    def edges(self, topo: QuadTopology) -> np.ndarray:
        """Edge ids of the nine region edges, (R, 9), in the order of the slots."""
        if self.n_regions == 0:
            return np.zeros((0, 9), dtype=np.int64)
        pairs = self.vertices[:, _EDGE_VERTS]  # (R, 9, 2)
        return topo.edge_ids(pairs.reshape(-1, 2)).reshape(-1, 9)

    def face_role(self, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
        """Per face: region id (-1 outside regions) and role 0/1/2 (A/B/C)."""
        region = np.full(n_faces, -1, dtype=np.int64)
        role = np.full(n_faces, -1, dtype=np.int8)
        region[self.faces.ravel()] = np.repeat(np.arange(self.n_regions), 3)
        role[self.faces.ravel()] = np.tile(np.arange(3), self.n_regions)
        return region, role


def parametric_squares(param: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """Faces whose four sides have equal length in the parametric domain (Eq. 11).

    Parameters
    ----------
    param : (2, 4, M) float array
        Corners in the parametric square of the origin quad.
    """
    side = np.linalg.norm(np.roll(param, -1, axis=1) - param, axis=0)  # (4, M)
    return np.ptp(side, axis=0) <= rtol * side.max(axis=0)


def _roles(t: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertex roles of regions given faces (A, X, Y) in any order of X and Y."""
    r = faces.shape[0]
    ta, tx, ty = (t[:, faces[:, j]].T for j in range(3))  # (R, 4) each
    in_x = (ta[:, :, None] == tx[:, None, :]).any(axis=2)
    in_y = (ta[:, :, None] == ty[:, None, :]).any(axis=2)
    rows = np.arange(r)

    def pick(mask, values, what):
        if not np.all(mask.sum(axis=1) == 1):
            bad = faces[np.flatnonzero(mask.sum(axis=1) != 1)[0]]
            raise InvalidProblemError(
                f"faces {bad.tolist()} do not form a y-region (cannot find its {what})"
            )
        return values[rows, np.argmax(mask, axis=1)]

    c = pick(in_x & in_y, ta, "centre")
    pos_v1 = np.argmax(~in_x & ~in_y, axis=1)
    v1 = pick(~in_x & ~in_y, ta, "split corner")
    # In A's own (mesh) orientation: v1 -> m1 -> c -> m0, whichever way cells turn.
    m1 = ta[rows, (pos_v1 + 1) % 4]
    m0 = ta[rows, (pos_v1 + 3) % 4]
    xb = (tx == m1[:, None]).any(axis=1)
    tb = np.where(xb[:, None], tx, ty)
    tc = np.where(xb[:, None], ty, tx)
    b_in_c = (tb[:, :, None] == tc[:, None, :]).any(axis=2)
    v3 = pick(b_in_c & (tb != c[:, None]), tb, "opposite corner")
    v2 = pick((tb != m1[:, None]) & (tb != c[:, None]) & (tb != v3[:, None]), tb, "corner v2")
    v0 = pick((tc != m0[:, None]) & (tc != c[:, None]) & (tc != v3[:, None]), tc, "corner v0")
    return np.stack([v0, v1, v2, v3, m0, m1, c], axis=1), xb


def find_regions(t: np.ndarray, faces: np.ndarray) -> YRegions:
    """Regions from their faces, (R, 3) with the corner square A first.

    The order of the other two does not matter; it is fixed to (B, C) here.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.shape[0] == 0:
        return YRegions.empty()
    verts, xb = _roles(np.asarray(t), faces)
    ordered = np.where(xb[:, None], faces, faces[:, [0, 2, 1]])
    return YRegions(faces=ordered, vertices=verts)


def regions_from_labels(t: np.ndarray, param: np.ndarray, label: np.ndarray) -> YRegions:
    """Regions from a per-face region label (``-1`` outside), A found as the parametric square.

    Parameters
    ----------
    t : (4, M) int array
    param : (2, 4, M) float array
        Parametric corners (history), to tell the corner square A.
    label : (M,) int array
        Faces with the same label >= 0 form one region (exactly three each).
    """
    label = np.asarray(label)
    faces = np.flatnonzero(label >= 0)
    if faces.size == 0:
        return YRegions.empty()
    order = faces[np.argsort(label[faces], kind="stable")]
    if order.size % 3 or not np.all(label[order].reshape(-1, 3) == label[order[::3], None]):
        raise InvalidProblemError("y-region labels must come in groups of exactly three faces")
    groups = order.reshape(-1, 3)
    square = parametric_squares(param[:, :, groups.ravel()]).reshape(-1, 3)
    if not np.all(square.sum(axis=1) >= 1):
        bad = groups[np.flatnonzero(square.sum(axis=1) == 0)[0]]
        raise InvalidProblemError(f"y-region {bad.tolist()} has no parametric-square corner face")
    first = np.argmax(square, axis=1)
    rows = np.arange(groups.shape[0])[:, None]
    perm = (first[:, None] + np.arange(3)) % 3
    return find_regions(t, groups[rows, perm])
