"""Refinement history on disk: a study can stop, and go on later.

The history (origin face, parametric corners, origin quad corners) and the
y-regions (region id and role A/B/C of each face) travel as per-cell data of the
mesh file, so any meshio format with cell data (VTU, VTK, XDMF) keeps them.
"""

from __future__ import annotations

import os
from pathlib import Path

import meshio
import numpy as np

from .errors import InvalidProblemError, MeshReadError
from .stable import YRegions, find_regions
from .templates import MeshHistory

__all__ = ["state_cell_data", "save_state", "load_state", "saved_state"]

_KEYS = ("origin", "param", "origin_corners", "y_region_id", "y_role")


def state_cell_data(history: MeshHistory, regions: YRegions | None) -> dict[str, np.ndarray]:
    """Per-cell arrays of the refinement state, first axis M.

    ``param`` and ``origin_corners`` are (M, 8): columns ``x0, y0, ..., x3, y3``.
    ``y_region_id`` is -1 outside regions; ``y_role`` is 0/1/2 for A/B/C.
    """
    m = history.n_faces
    regions = regions if regions is not None else YRegions.empty()
    region, role = regions.face_role(m)
    return {
        "origin": np.asarray(history.origin, dtype=np.int64),
        "param": np.asarray(history.param).transpose(2, 1, 0).reshape(m, 8),
        "origin_corners": np.asarray(history.origin_corners).transpose(2, 1, 0).reshape(m, 8),
        "y_region_id": region,
        "y_role": role.astype(np.int64),
    }


def save_state(path: str | os.PathLike, mesh, history: MeshHistory, regions: YRegions | None):
    """Write ``mesh`` with its refinement state (atomic, see :func:`fem_adapt.io.write_mesh`)."""
    from .io import write_mesh

    t = mesh[1] if isinstance(mesh, tuple) else mesh.t
    m = np.asarray(t).shape[1]
    if history.n_faces != m:
        raise InvalidProblemError(
            f"the history describes {history.n_faces} faces, the mesh has {m}: it is the "
            "history of another mesh (pass the one refine returned with this mesh)"
        )

    write_mesh(path, mesh, cell_data=state_cell_data(history, regions))


def load_state(path: str | os.PathLike):
    """Read a mesh written by :func:`save_state`.

    Returns
    -------
    mesh : MeshQuad1
    history : MeshHistory
    regions : YRegions

    Raises
    ------
    MeshReadError
        If the file lacks the state arrays.
    """
    from .io import read_mesh

    path = Path(path)
    mesh = read_mesh(path)
    history, regions = _read_state(path, mesh, required=True)
    return mesh, history, regions


def saved_state(path: str | os.PathLike, mesh) -> tuple[MeshHistory | None, YRegions | None]:
    """The refinement state stored with ``mesh`` in ``path``, or ``(None, None)``.

    For a mesh already read with :func:`fem_adapt.io.read_mesh`: a file written
    by :func:`save_state` (or ``fem-adapt refine``) gives its history and
    y-regions; a file without any of the state arrays gives none; one with only
    some of them raises :class:`~fem_adapt.errors.MeshReadError`.
    """
    from .io import _DATA_FORMATS, _format_of

    path = Path(path)
    if _format_of(path, None, writing=False) not in _DATA_FORMATS:
        return None, None  # no named cell data in such files (.msh, .su2, ...)
    return _read_state(path, mesh, required=False)


def _read_state(path: Path, mesh, required: bool):
    from .io import _meshio_console

    with _meshio_console():
        raw = meshio.read(path)
    present = [key for key in _KEYS if key in raw.cell_data]
    if not present and not required:
        return None, None
    blocks = [i for i, cb in enumerate(raw.cells) if cb.type == "quad"]
    data = {}
    for key in _KEYS:
        if key not in raw.cell_data:
            raise MeshReadError(f"{path}: no refinement state (cell data {key!r} missing)")
        data[key] = np.concatenate([np.asarray(raw.cell_data[key][i]) for i in blocks])
    t_file = np.concatenate([raw.cells[i].data for i in blocks]).T
    if t_file.shape != mesh.t.shape or not np.array_equal(t_file, mesh.t):
        raise MeshReadError(f"{path}: cells were reordered on reading; state cannot be matched")
    m = mesh.t.shape[1]
    history = MeshHistory(
        origin=data["origin"].astype(np.int64).ravel(),
        param=np.asarray(data["param"], dtype=np.float64).reshape(m, 4, 2).transpose(2, 1, 0),
        origin_corners=np.asarray(data["origin_corners"], dtype=np.float64)
        .reshape(m, 4, 2)
        .transpose(2, 1, 0),
    )
    region = data["y_region_id"].astype(np.int64).ravel()
    role = data["y_role"].astype(np.int64).ravel()
    faces = np.flatnonzero(region >= 0)
    if faces.size % 3:
        raise MeshReadError(f"{path}: y-region data is inconsistent (not three faces each)")
    order = faces[np.lexsort((role[faces], region[faces]))]
    regions = find_regions(mesh.t, order.reshape(-1, 3)) if order.size else YRegions.empty()
    return history, regions
