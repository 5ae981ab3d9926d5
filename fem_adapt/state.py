"""Refinement history on disk: a study can stop, and go on later.

The history (origin face, parametric corners, origin quad corners) and the
y-regions (region id and role A/B/C of each face) travel as per-cell data of the
mesh file, so any meshio format with cell data (VTU, VTK, XDMF) keeps them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import meshio
import numpy as np

from .errors import InvalidProblemError, MeshReadError, _preview
from .stable import HISTORY_RTOL, YRegions, regions_from_labels
from .stable.formulation import _history_mismatch
from .templates import MeshHistory

if TYPE_CHECKING:
    from skfem import MeshQuad1

__all__ = ["state_cell_data", "save_state", "load_state", "saved_state"]

_KEYS = ("origin", "param", "origin_corners", "y_region_id", "y_role")
# Parametric corners may stray this far outside the unit square (round-off).
_PARAM_TOL = 1e-9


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


def save_state(
    path: str | os.PathLike, mesh: MeshQuad1, history: MeshHistory, regions: YRegions | None
) -> None:
    """Write ``mesh`` with its refinement state, so that a study can stop and go on.

    The history (each face's origin quad and parametric corners) and the
    y-regions go into the file as cell data; :func:`load_state` reads them back,
    and refining the loaded mesh gives what refining the saved one would.

    Parameters
    ----------
    path : str or path-like
        A format with named cell data (``.vtu``, ``.xdmf``, ``.vtk``); written
        atomically (see :func:`fem_adapt.io.write_mesh`).
    mesh : skfem.MeshQuad1
        The refined mesh itself (``out.mesh`` of a refinement).
    history : MeshHistory
        Its history (``out.history``).
    regions : YRegions or None
        Its y-regions (``out.regions`` of a stable refinement).

    Raises
    ------
    InvalidProblemError
        ``mesh`` not a mesh (a refinement result passed whole), a history or
        regions of the wrong type, or a history of another mesh (face counts).
    MeshWriteError
        The file cannot be written (nothing is left behind).
    """
    from .io import write_mesh

    if not hasattr(mesh, "t") or not hasattr(mesh, "p"):
        hint = " (out.mesh)" if hasattr(mesh, "refined") or hasattr(mesh, "parent") else ""
        raise InvalidProblemError(
            f"save_state takes the refined mesh itself{hint}, a MeshQuad1, "
            f"got {type(mesh).__name__}"
        )
    if not isinstance(history, MeshHistory):
        raise InvalidProblemError(f"history must be a MeshHistory, got {type(history).__name__}")
    if regions is not None and not isinstance(regions, YRegions):
        raise InvalidProblemError(f"regions must be YRegions or None, got {type(regions).__name__}")
    t = mesh.t
    m = np.asarray(t).shape[1]
    if history.n_faces != m:
        raise InvalidProblemError(
            f"the history describes {history.n_faces} faces, the mesh has {m}: it is the "
            "history of another mesh (pass the one refine returned with this mesh)"
        )

    write_mesh(path, mesh, cell_data=state_cell_data(history, regions))


def load_state(path: str | os.PathLike) -> tuple[MeshQuad1, MeshHistory, YRegions]:
    """Read a mesh written by :func:`save_state`.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    mesh : MeshQuad1
    history : MeshHistory
    regions : YRegions

    Raises
    ------
    MeshReadError
        If the file lacks the state arrays, or they are damaged (naming the
        array and the cells).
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
    data = _checked_state(path, data, m)
    history = MeshHistory(
        origin=data["origin"].astype(np.int64).ravel(),
        param=np.asarray(data["param"], dtype=np.float64).reshape(m, 4, 2).transpose(2, 1, 0),
        origin_corners=np.asarray(data["origin_corners"], dtype=np.float64)
        .reshape(m, 4, 2)
        .transpose(2, 1, 0),
    )
    # A saved history maps onto its mesh to round-off (4e-13 of a face's radius
    # over five mixed rounds); a looser test let edited corners through, and the
    # output check, which trusts the history, then agreed with them.
    far, worst = _history_mismatch(mesh.p, mesh.t, history, rtol=HISTORY_RTOL)
    if far.size:
        raise MeshReadError(
            f"{path}: the refinement history does not describe this mesh: cell data 'param' "
            f"and 'origin_corners' of cells {_preview(far)} map to points up to {worst:.3g} "
            "away from the cells' corners"
        )
    region = data["y_region_id"].astype(np.int64).ravel()
    role = data["y_role"].astype(np.int64).ravel()
    faces = np.flatnonzero(region >= 0)
    if faces.size % 3:
        raise MeshReadError(f"{path}: y-region data is inconsistent (not three faces each)")
    try:
        # The corner square A is found from the parametric corners, as for a fresh
        # round; the stored roles must agree.
        regions = regions_from_labels(mesh.t, history.param, region)
    except InvalidProblemError as e:
        raise MeshReadError(f"{path}: cell data 'y_region_id': {e}") from None
    _, got = regions.face_role(m)
    wrong = np.flatnonzero((region >= 0) & (got != role))
    if wrong.size:
        c = int(wrong[0])
        raise MeshReadError(
            f"{path}: cell data 'y_role' of cells {_preview(wrong)} disagrees with the "
            f"y-regions' geometry (cell {c}: stored {int(role[c])}, the region gives "
            f"{int(got[c])})"
        )
    return history, regions


def _checked_state(path: Path, data: dict, m: int) -> dict:
    """The state arrays, shapes and values checked: finite, integer ids, parametric
    corners in the unit square, one origin quad per origin id."""
    shapes = {
        "origin": (m,),
        "param": (m, 8),
        "origin_corners": (m, 8),
        "y_region_id": (m,),
        "y_role": (m,),
    }
    out = {}
    for key, shape in shapes.items():
        a = np.asarray(data[key])
        if a.size != int(np.prod(shape)) or not np.issubdtype(a.dtype, np.number):
            raise MeshReadError(
                f"{path}: cell data {key!r} must hold {shape[1] if len(shape) > 1 else 1} "
                f"number(s) per cell, got {a.dtype} of shape {a.shape}"
            )
        a = a.reshape(shape).astype(np.float64)
        bad = ~np.isfinite(a).reshape(m, -1).all(axis=1)
        if key in ("origin", "y_region_id", "y_role"):
            # Ids beyond 2^53 are not exact in float64, nor castable to int64 beyond 2^63.
            bad |= (a != np.round(a)) | (np.abs(a) > 2.0**53)
        if bad.any():
            c = int(np.flatnonzero(bad)[0])
            raise MeshReadError(
                f"{path}: cell data {key!r} of cells {_preview(np.flatnonzero(bad))} is not "
                f"{'a finite integer below 2^53' if a.ndim == 1 else 'finite'} (cell {c}: "
                f"{a[c].tolist() if a.ndim > 1 else a[c]})"
            )
        out[key] = a
    checks = (
        ("origin", out["origin"] < 0, "a negative origin quad"),
        ("y_region_id", out["y_region_id"] < -1, "below -1"),
        ("y_role", (out["y_region_id"] >= 0) & ~np.isin(out["y_role"], (0, 1, 2)), "not 0, 1, 2"),
        ("param", ((out["param"] < -_PARAM_TOL) | (out["param"] > 1 + _PARAM_TOL)).any(axis=1),
         "outside the unit square"),
    )  # fmt: skip
    for key, bad, what in checks:
        if bad.any():
            c = int(np.flatnonzero(bad)[0])
            raise MeshReadError(
                f"{path}: cell data {key!r} of cells {_preview(np.flatnonzero(bad))} is {what} "
                f"(cell {c}: {out[key][c].tolist()})"
            )
    # Faces of one origin quad carry its corners: the same eight numbers.
    origin = out["origin"].astype(np.int64)
    order = np.argsort(origin, kind="stable")
    first = np.r_[True, origin[order][1:] != origin[order][:-1]]
    lead = order[np.maximum.accumulate(np.where(first, np.arange(m), 0))]
    differ = (out["origin_corners"][order] != out["origin_corners"][lead]).any(axis=1)
    if differ.any():
        c = int(order[np.flatnonzero(differ)[0]])
        raise MeshReadError(
            f"{path}: cell data 'origin_corners' of cell {c} differs from that of cell "
            f"{int(lead[np.flatnonzero(differ)[0]])}, though both name origin quad "
            f"{int(origin[c])}"
        )
    # ... and different origin ids, different quads (one row per id: few of them).
    heads = order[first]
    _, once, seen = np.unique(
        out["origin_corners"][heads], axis=0, return_index=True, return_counts=True
    )
    if np.any(seen > 1):
        twin = out["origin_corners"][heads[once[np.flatnonzero(seen > 1)[0]]]]
        cells = heads[(out["origin_corners"][heads] == twin).all(axis=1)]
        raise MeshReadError(
            f"{path}: cell data 'origin' names one origin quad by {cells.size} ids "
            f"({_preview(origin[cells])}; cells {_preview(cells)} share its 'origin_corners')"
        )
    return out
