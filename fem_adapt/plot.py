"""Pictures of quad meshes (matplotlib, imported on first use).

``plot_mesh`` draws every edge once (a ``LineCollection``, so a million-cell mesh
is one draw call) and shades chosen cells, for example the y-configurations a
refinement inserted::

    from fem_adapt.plot import plot_mesh, y_faces
    plot_mesh(refined.mesh, "refined.png", shade=y_faces(refined), window=(-0.1, 1.1, -0.3, 0.3))
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from .errors import InvalidProblemError, _require_mesh

__all__ = ["mesh_png", "plot_mesh", "refined_window", "y_faces"]


def y_faces(refined) -> np.ndarray:
    """(M',) bool: the cells of a refinement that belong to a y-configuration.

    ``refined`` is a :class:`~fem_adapt.templates.RefinedMesh` or a
    :class:`~fem_adapt.stable.StableRefinedMesh` (its ``refined``).
    """
    core = getattr(refined, "refined", refined)
    label = getattr(core, "y_region", None)
    if label is None:
        raise InvalidProblemError(
            f"y_faces expects a RefinedMesh (with y_region), got {type(refined).__name__}"
        )
    return np.asarray(label) >= 0


def refined_window(refined, margin: float = 0.25) -> tuple[float, float, float, float]:
    """A window around the cells a refinement changed, ``margin`` of its size each side.

    The changed cells are those not copied from their parent (template codes 0
    and 10); without any, the whole mesh. Clipped to the mesh's bounding box, so
    a refinement along a small airfoil inside a large far field is shown at a
    useful scale.
    """
    core = getattr(refined, "refined", refined)
    template = getattr(core, "template", None)
    if template is None:
        raise InvalidProblemError(
            f"refined_window expects a RefinedMesh, got {type(refined).__name__}"
        )
    p, t = core.mesh.p, core.mesh.t
    code = np.asarray(template, dtype=np.int64) & 0xFF
    changed = ~np.isin(code, (0, 10))
    lo_all, hi_all = p.min(axis=1), p.max(axis=1)
    if not changed.any():
        return (lo_all[0], hi_all[0], lo_all[1], hi_all[1])
    pts = p[:, t[:, changed].ravel()]
    lo, hi = pts.min(axis=1), pts.max(axis=1)
    pad = margin * np.maximum(hi - lo, 1e-12 * max(float((hi_all - lo_all).max()), 1.0))
    lo, hi = np.maximum(lo - pad, lo_all), np.minimum(hi + pad, hi_all)
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


def _window(window) -> tuple[float, float, float, float] | None:
    if window is None:
        return None
    try:
        x0, x1, y0, y1 = (float(v) for v in window)
    except (TypeError, ValueError):
        raise InvalidProblemError(
            f"window must be (xmin, xmax, ymin, ymax), got {window!r}"
        ) from None
    if not np.isfinite([x0, x1, y0, y1]).all():
        raise InvalidProblemError(f"window must be finite, got {(x0, x1, y0, y1)}")
    if not (x0 < x1 and y0 < y1):
        raise InvalidProblemError(
            f"window must have xmin < xmax and ymin < ymax, got {(x0, x1, y0, y1)}"
        )
    return x0, x1, y0, y1


def plot_mesh(
    mesh,
    path: str | os.PathLike | None = None,
    *,
    shade: np.ndarray | None = None,
    window=None,
    title: str = "",
    ax=None,
    dpi: int = 150,
):
    """Draw a quad mesh; write it as PNG when ``path`` is given.

    Parameters
    ----------
    mesh : skfem.MeshQuad1
        ``p`` (2, N) and ``t`` (4, M).
    path : str or path-like, optional
        PNG file, written atomically (a temporary file renamed into place).
    shade : (M,) bool array, optional
        Cells to fill (e.g. :func:`y_faces`).
    window : (xmin, xmax, ymin, ymax), optional
        The part of the plane to show; default the whole mesh. Only the edges
        that reach into it are drawn.
    title : str
    ax : matplotlib Axes, optional
        Draw into these axes instead of a new figure (then nothing is written
        unless ``path`` is given too). Without ``ax`` and ``path`` the drawing goes
        into a new pyplot figure, left open to be shown; with ``path`` only, into
        a figure outside pyplot (the backend is never changed).
    dpi : int

    Returns
    -------
    matplotlib.axes.Axes
    """
    _require_mesh(mesh, "plot_mesh")
    p = np.asarray(mesh.p, dtype=np.float64)
    t = np.asarray(mesh.t, dtype=np.int64)
    m = t.shape[1]
    if shade is not None:
        shade = np.asarray(shade)
        if shade.dtype != bool or shade.shape != (m,):
            raise InvalidProblemError(
                f"shade must be a ({m},) bool array (one entry per cell), got "
                f"{shade.dtype} {shade.shape}"
            )
    box = _window(window)
    view = box or (p[0].min(), p[0].max(), p[1].min(), p[1].max())
    if isinstance(dpi, bool) or not isinstance(dpi, (int, np.integer)) or dpi < 1:
        raise InvalidProblemError(f"dpi must be an integer >= 1, got {dpi!r}")
    from matplotlib.collections import LineCollection, PolyCollection

    if ax is not None:
        fig = ax.figure
    elif path is None:
        import matplotlib.pyplot as plt

        # The caller's backend and a figure left open, to be shown.
        fig, ax = plt.subplots(figsize=(7, 6))
    else:
        fig, ax = _figure(view)
    a = t.ravel()
    b = np.roll(t, -1, axis=0).ravel()
    edges = np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1), axis=0)
    segments = p[:, edges].transpose(1, 2, 0)  # (E, 2 ends, 2 coords)
    cells = p[:, t].transpose(2, 1, 0)  # (M, 4, 2)
    if box is not None:
        x0, x1, y0, y1 = box
        lo, hi = segments.min(axis=1), segments.max(axis=1)
        seen = (hi[:, 0] >= x0) & (lo[:, 0] <= x1) & (hi[:, 1] >= y0) & (lo[:, 1] <= y1)
        segments = segments[seen]
        clo, chi = cells.min(axis=1), cells.max(axis=1)
        in_box = (chi[:, 0] >= x0) & (clo[:, 0] <= x1) & (chi[:, 1] >= y0) & (clo[:, 1] <= y1)
    else:
        in_box = np.ones(m, dtype=bool)
    width = 0.6 if len(segments) < 2e4 else 0.25
    if shade is not None and (shade & in_box).any():
        ax.add_collection(
            PolyCollection(
                cells[shade & in_box], facecolor="tab:orange", edgecolor="none", alpha=0.6
            )
        )
    ax.add_collection(LineCollection(segments, colors="k", linewidths=width))
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    if path is not None:
        from .io import stage_bytes

        stage_bytes(Path(path), _png(fig, dpi)).commit()
    return ax


def _figure(view):
    """A figure outside pyplot (no backend switch, nothing left open), shaped for
    the window ``view`` (xmin, xmax, ymin, ymax) so that little of it is margin."""
    from matplotlib.figure import Figure

    aspect = (view[1] - view[0]) / max(view[3] - view[2], 1e-300)
    width = 8.0
    height = float(np.clip(width / aspect, 2.5, 8.0)) + 0.6  # room for title and ticks
    fig = Figure(figsize=(width, height))
    return fig, fig.subplots()


def _png(fig, dpi: int) -> bytes:
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def mesh_png(mesh, *, dpi: int = 150, **kwargs) -> bytes:
    """The PNG bytes of :func:`plot_mesh` ``(mesh, **kwargs)`` (for a caller that
    writes them with other files, all or nothing)."""
    _require_mesh(mesh, "mesh_png")
    p = np.asarray(mesh.p)
    view = _window(kwargs.get("window")) or (p[0].min(), p[0].max(), p[1].min(), p[1].max())
    fig, ax = _figure(view)
    plot_mesh(mesh, ax=ax, dpi=dpi, **kwargs)
    return _png(fig, dpi)
