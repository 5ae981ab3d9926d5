"""Read and write quad meshes through meshio, with boundary and subdomain tags.

:func:`read_mesh` turns any file meshio reads into a checked
``skfem.MeshQuad1``: line cells with integer tags become ``mesh.boundaries``
(name = the tag as a string, plus the physical name when the format has one),
integer data on quad cells becomes ``mesh.subdomains``. Every problem is a
:class:`~fem_adapt.errors.MeshReadError` or
:class:`~fem_adapt.errors.InvalidMeshError` of one line naming the file.

:func:`write_mesh` writes a mesh or a :class:`~fem_adapt.templates.RefinedMesh`
atomically: everything goes to a temporary directory next to the target and is
moved into place with :func:`os.replace` only once the writer has succeeded, so a
failure never leaves a half-written file. Formats with sidecar files (XDMF's
``.h5``) are handled the same way: all files the writer produced are moved.

Tag conventions on disk
-----------------------
========================  =============================  ==========================
format                    boundary tags (line cells)     subdomain tags (quads)
========================  =============================  ==========================
VTU, VTK, XDMF            ``boundary`` (-1 on quads)     ``subdomain`` (-1: none)
Gmsh (``.msh``, v2.2)     ``gmsh:physical``              ``gmsh:physical`` (0: none)
Medit (``.mesh``)         ``medit:ref``                  ``medit:ref`` (0: none)
SU2                       markers, named                 --
========================  =============================  ==========================

Reading accepts these and the other usual names (``su2:tag``, ``cell_tags``,
``material``, ...), and otherwise any integer cell-data array. Negative tags
mean "untagged", as does 0 for Gmsh physical groups, SU2 volume cells and Medit
quad references (Medit writes 0 as its default reference).
"""

from __future__ import annotations

import contextlib
import io as _stdio
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import meshio
import numpy as np
from skfem import MeshQuad1

from .errors import FemAdaptError, InvalidMeshError, InvalidProblemError, MeshReadError
from .topology import QuadTopology, check_quad_mesh, quad_topology
from .validate import _check_folds

__all__ = [
    "MeshWriteError",
    "StagedWrite",
    "read_mesh",
    "refinement_cell_data",
    "stage_mesh",
    "stage_text",
    "write_mesh",
]


if TYPE_CHECKING:
    from .templates import RefinedMesh

logger = logging.getLogger(__name__)


class MeshWriteError(FemAdaptError, OSError):
    """A mesh file could not be written (nothing was left at the target path)."""


# Cell types that carry boundary tags, and ones that are silently fine.
_LINE_TYPES = ("line",)
_IGNORED_TYPES = ("vertex", "line3", "line4")
_HIGH_ORDER_QUADS = ("quad8", "quad9")

# Preferred tag arrays, in order; after them any integer array is accepted.
_LINE_TAG_KEYS = (
    "su2:tag",
    "gmsh:physical",
    "medit:ref",
    "cell_tags",
    "boundary",
    "boundaries",
    "marker",
    "markers",
    "tag",
    "tags",
    "ref",
)
_QUAD_TAG_KEYS = (
    "gmsh:physical",
    "medit:ref",
    "cell_tags",
    "subdomain",
    "subdomains",
    "su2:tag",
    "material",
    "materials",
    "region",
    "tag",
    "tags",
    "ref",
)
# Integer arrays that are never tags: geometric entities and refinement data.
_NOT_TAGS = frozenset(
    {
        "gmsh:geometrical",
        "parent",
        "origin",
        "template",
        "y_region",
        "y_region_id",
        "y_role",
        "vtkOriginalCellIds",
        "vtkGhostType",
    }
)
# Arrays where meshio (or the format) writes 0 for "no tag".
_ZERO_UNTAGGED_LINES = frozenset({"gmsh:physical"})
_ZERO_UNTAGGED_QUADS = frozenset({"gmsh:physical", "su2:tag", "medit:ref"})

# Harmless meshio chatter; anything else meshio prints is logged as a warning.
_QUIET_MESHIO = (
    re.compile(r"does not support tags of string type"),
    re.compile(r"will be replaced by"),
    re.compile(r"doesn't support 64-bit integers"),
)


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


@contextlib.contextmanager
def _meshio_console() -> Iterator[_stdio.StringIO]:
    """Capture what meshio prints (rich console output on stderr, some on stdout).

    meshio reports problems by printing instead of through :mod:`warnings`, which
    would break the command line tool's one-line error contract. On success the
    text is logged (harmless chatter at DEBUG, the rest as a warning); on failure
    it is left in the yielded buffer for the caller's error message. The
    redirection is process wide: reading meshes from several threads at once is
    not supported.
    """
    buf = _stdio.StringIO()
    with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
        yield buf
    text = buf.getvalue().strip()
    if text:
        msg = _one_line(text)
        quiet = any(rx.search(msg) for rx in _QUIET_MESHIO)
        logger.log(logging.DEBUG if quiet else logging.WARNING, "meshio: %s", msg)


def _meshio_reason(error: BaseException, buf: _stdio.StringIO) -> str:
    """One line explaining a meshio failure, from the exception or its printout."""
    if isinstance(error, SystemExit):  # meshio prints the ReadError, then exits
        lines = [ln.strip() for ln in buf.getvalue().splitlines() if ln.strip()]
        lines = [ln for ln in lines if not ln.startswith(("Error:", "Couldn't read"))]
        return _one_line(" ".join(lines)) or "not a valid file of this format"
    if isinstance(error, ValueError) and "need at least one array to concatenate" in str(error):
        return "it holds no cells"  # meshio's VTU reader concatenates the (empty) cell blocks
    reason = _one_line(error) or type(error).__name__
    if isinstance(error, (ValueError, IndexError)) and not isinstance(error, meshio.ReadError):
        # numpy's words from inside the reader (a reshape, an index): the counts the
        # file declares do not match the data it holds.
        return f"the file is malformed or truncated (its counts and data disagree: {reason})"
    return reason


def _format_of(path: Path, file_format: str | None, *, writing: bool) -> str:
    """The meshio format name for ``path``."""
    if file_format:
        return file_format
    name = path.name.lower()
    # Longest matching extension first, so ".vol.gz" beats ".gz".
    for ext in sorted(meshio.extension_to_filetypes, key=len, reverse=True):
        if name.endswith(ext):
            kinds = meshio.extension_to_filetypes[ext]
            if ext == ".msh":
                # meshio tries ANSYS first for .msh; Gmsh is what people mean.
                # Gmsh 4.1 output needs entity tags meshio cannot invent for mixed
                # quad/line meshes, so write 2.2, which every Gmsh reads.
                return "gmsh22" if writing else "gmsh"
            return kinds[0]
    kind = "write" if writing else "read"
    raise (MeshWriteError if writing else MeshReadError)(
        f"{path}: cannot {kind} this file type: unknown extension {path.suffix!r} "
        "(use e.g. .vtu, .vtk, .msh, .su2, .xdmf, .mesh)"
    )


def _int_arrays(mesh: meshio.Mesh, block: int, n: int) -> dict[str, np.ndarray]:
    """Integer (n,) or (n, 1) cell-data arrays of one cell block."""
    out: dict[str, np.ndarray] = {}
    for key, arrays in mesh.cell_data.items():
        if block >= len(arrays):
            continue
        a = np.asarray(arrays[block])
        if a.ndim == 2 and a.shape[1] == 1:
            a = a[:, 0]
        if a.shape == (n,) and np.issubdtype(a.dtype, np.integer):
            out[key] = a.astype(np.int64)
    return out


def _pick_tag_key(available: Mapping[str, np.ndarray], preferred: tuple[str, ...]) -> str | None:
    for key in preferred:
        if key in available:
            return key
    rest = sorted(
        k
        for k in available
        if k not in _NOT_TAGS and not k.startswith(tuple(_NAME_PREFIX.values()))
    )
    return rest[0] if rest else None


def _sets_from_tags(tags: np.ndarray, ids: np.ndarray) -> dict[str, np.ndarray]:
    """``{str(tag): sorted unique ids}`` for every tag value present."""
    order = np.argsort(tags, kind="stable")
    tags, ids = tags[order], ids[order]
    values, first = np.unique(tags, return_index=True)
    chunks = np.split(ids, first[1:])
    return {str(int(v)): np.unique(c).astype(np.int32) for v, c in zip(values, chunks, strict=True)}


def _su2_marker_names(path: Path) -> dict[int, str]:
    """Marker names of an SU2 file, keyed by the integer tag meshio gives them.

    meshio replaces a string ``MARKER_TAG`` by a counter (the previous tag + 1);
    this replays that rule so the names ("airfoil", "farfield") can be kept as
    aliases of the integer tags.
    """
    names: dict[int, str] = {}
    tag = 0
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            key, sep, rest = line.strip().partition("=")
            if not sep or key.strip() != "MARKER_TAG":
                continue
            name = rest.strip()
            try:
                tag = int(name)
            except ValueError:
                tag += 1
                names[tag] = name
    return names


_NAME_PREFIX = {"boundary": "boundary:", "subdomain": "subdomain:"}


def _flag_names(mesh: meshio.Mesh) -> tuple[dict[int, str], dict[int, str]]:
    """Tag names written as 0/1 cell data (``boundary:NAME``, ``subdomain:NAME``
    beside the integer ``boundary`` / ``subdomain`` arrays): (boundary tag -> name,
    subdomain tag -> name)."""
    out: tuple[dict[int, str], dict[int, str]] = ({}, {})
    for names, what in zip(out, ("boundary", "subdomain"), strict=True):
        tags = mesh.cell_data.get(what)
        if tags is None:
            continue
        for key, arrays in mesh.cell_data.items():
            if not key.startswith(_NAME_PREFIX[what]) or len(key) == len(_NAME_PREFIX[what]):
                continue
            marked = [
                np.asarray(t).ravel()[np.asarray(a).ravel() == 1]
                for t, a in zip(tags, arrays, strict=False)
                if np.asarray(t).size == np.asarray(a).size
            ]
            values = np.unique(np.concatenate(marked)) if marked else np.zeros(0)
            if values.size == 1:
                names[int(values[0])] = key[len(_NAME_PREFIX[what]) :]
    return out


def _field_names(mesh: meshio.Mesh) -> tuple[dict[int, str], dict[int, str]]:
    """Physical names from ``field_data``: (boundary tag -> name, subdomain tag -> name)."""
    lines: dict[int, str] = {}
    faces: dict[int, str] = {}
    for name, value in (mesh.field_data or {}).items():
        arr = np.asarray(value).ravel()
        if arr.size == 0 or not np.issubdtype(arr.dtype, np.number):
            continue
        tag = int(arr[0])
        if arr.size >= 2:
            dim = int(arr[1])
            if dim == 1:
                lines[tag] = str(name)
            elif dim == 2:
                faces[tag] = str(name)
        else:
            lines[tag] = faces[tag] = str(name)
    return lines, faces


def _add_aliases(
    sets: dict[str, np.ndarray], names: Mapping[int, str], what: str, path: Path
) -> dict[str, np.ndarray]:
    out = dict(sets)
    for tag, name in names.items():
        if str(tag) not in sets:
            continue
        if name in out and name != str(tag):
            logger.debug("%s: %s name %r clashes with a tag; not used as alias", path, what, name)
            continue
        out[name] = sets[str(tag)]
    return out


# ---------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------


def _check_cell_types(path: Path, mesh: meshio.Mesh) -> None:
    counts: dict[str, int] = {}
    for block in mesh.cells:
        counts[block.type] = counts.get(block.type, 0) + len(block.data)
    surface = {k: v for k, v in counts.items() if k not in _LINE_TYPES + _IGNORED_TYPES}
    high = {k: v for k, v in surface.items() if k in _HIGH_ORDER_QUADS}
    if high:
        found = ", ".join(f"{v} {k}" for k, v in high.items())
        raise MeshReadError(
            f"{path}: only linear quads are supported, found {found} cells "
            "(export the mesh with first-order elements)"
        )
    other = {k: v for k, v in surface.items() if k != "quad"}
    if not counts.get("quad"):
        found = ", ".join(f"{v} {k}" for k, v in counts.items()) or "no cells at all"
        raise MeshReadError(f"{path}: no quad cells (found {found}); fem-adapt refines quad meshes")
    if other:
        found = ", ".join(f"{v} {k}" for k, v in other.items())
        raise MeshReadError(
            f"{path}: mixed cell types: {counts['quad']} quad and {found} cells; "
            "fem-adapt refines all-quad meshes only"
        )


def _planar_points(path: Path, points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise MeshReadError(f"{path}: points have shape {pts.shape}, expected (N, 2) or (N, 3)")
    if pts.shape[1] == 3 and pts.shape[0]:
        z = pts[:, 2]
        scale = max(float(np.ptp(pts[:, :2], axis=0).max()), 1.0)
        if np.ptp(z) > 1e-12 * scale:
            i = int(np.argmax(np.abs(z - z[0])))
            raise MeshReadError(
                f"{path}: the mesh does not lie in a plane z = constant: z ranges over "
                f"[{z.min():.6g}, {z.max():.6g}] (point {i} has z = {z[i]:.6g}); fem-adapt "
                "refines 2D meshes in (x, y)"
            )
        if z[0] != 0:
            # The mesh is read as 2D: whatever is written from it lies at z = 0.
            logger.warning(
                "%s lies in the plane z = %.6g: fem-adapt works in (x, y), and the meshes "
                "it writes from it lie at z = 0",
                path,
                z[0],
            )
    return np.ascontiguousarray(pts[:, :2].T)


def read_mesh(path: str | os.PathLike) -> MeshQuad1:
    """Read a linear quad mesh with its boundary and subdomain tags.

    Parameters
    ----------
    path : str or path-like
        Any format meshio reads (.vtk, .vtu, .msh, .su2, .xdmf, .med, .mesh, ...).

    Returns
    -------
    skfem.MeshQuad1
        Cells in file order and orientation (clockwise meshes stay clockwise).
        ``boundaries`` maps each line-cell tag (as a string, e.g. ``"1"``) and its
        physical or marker name (``"airfoil"``) to facet indices; ``subdomains``
        maps quad-cell tags to element indices. Either is ``None`` when the file
        has no tags.

    Raises
    ------
    MeshReadError
        Missing or unreadable file, a file meshio cannot parse, no quad cells,
        other 2D or 3D cells besides quads, quadratic quads, non-planar points, or
        tagged line cells that are not edges of the quad mesh.
    InvalidMeshError
        Duplicate or unused points, inverted cells, inconsistent orientation,
        non-manifold edges (from :func:`~fem_adapt.topology.check_quad_mesh` and
        :func:`~fem_adapt.topology.quad_topology`, prefixed with the file name).
    """
    path = Path(path)
    if not path.exists():
        raise MeshReadError(f"{path}: no such file")
    if path.is_dir():
        raise MeshReadError(f"{path}: is a directory, expected a mesh file")
    try:
        with open(path, "rb") as f:
            f.read(1)
    except OSError as e:
        raise MeshReadError(f"{path}: cannot read: {e.strerror or e}") from e
    fmt = _format_of(path, None, writing=False)
    # Gmsh first for .msh, then ANSYS (which shares the extension).
    candidates = [fmt, "ansys"] if fmt == "gmsh" else [fmt]
    mesh = None
    reasons: list[str] = []
    for kind in candidates:
        buf = _stdio.StringIO()
        try:
            with _meshio_console() as buf:
                mesh = meshio.read(path, file_format=kind)
            fmt = kind
            break
        except ModuleNotFoundError as e:
            reasons.append(f"reading {kind} files needs the Python package {e.name}")
        except (Exception, SystemExit) as e:  # anything from KeyError to sys.exit(1)
            reasons.append(f"meshio could not read it as {kind}: {_meshio_reason(e, buf)}")
    if mesh is None:
        raise MeshReadError(f"{path}: {reasons[0]}")
    _check_cell_types(path, mesh)
    p = _planar_points(path, mesh.points)
    quad_blocks = [i for i, b in enumerate(mesh.cells) if b.type == "quad"]
    t = np.ascontiguousarray(
        np.concatenate([mesh.cells[i].data for i in quad_blocks], axis=0).T, dtype=np.int64
    )
    try:
        check_quad_mesh(p, t)
        topo = quad_topology(p, t, check=False)
        # A hanging vertex is no error of the cells themselves: it shows as
        # boundary edges folding back onto each other (an input refined with
        # hanging nodes would fail only the output's check, naming output vertices).
        _check_folds(topo)
    except InvalidMeshError as e:
        raise InvalidMeshError(f"{path}: {e}") from e

    line_names, face_names = _field_names(mesh)
    if fmt in _DATA_FORMATS:
        flag_lines, flag_faces = _flag_names(mesh)
        line_names, face_names = {**line_names, **flag_lines}, {**face_names, **flag_faces}
    if fmt == "su2":
        line_names = {**line_names, **_su2_marker_names(path)}
    boundaries = _read_boundaries(path, mesh, topo, line_names)
    subdomains = _read_subdomains(path, mesh, quad_blocks, face_names)
    logger.info(
        "read %s: %d quads, %d points, boundaries %s, subdomains %s",
        path,
        t.shape[1],
        p.shape[1],
        sorted(boundaries) if boundaries else "none",
        sorted(subdomains) if subdomains else "none",
    )
    return MeshQuad1(p, t, _boundaries=boundaries or None, _subdomains=subdomains or None)


def _read_boundaries(
    path: Path, mesh: meshio.Mesh, topo: QuadTopology, names: Mapping[int, str]
) -> dict[str, np.ndarray]:
    pairs_all, tags_all, cell_ids = [], [], []
    line_offset = 0  # line-cell numbering over all line blocks, for messages
    for i, block in enumerate(mesh.cells):
        if block.type not in _LINE_TYPES:
            continue
        n = len(block.data)
        arrays = _int_arrays(mesh, i, n)
        key = _pick_tag_key(arrays, _LINE_TAG_KEYS)
        if key is not None:
            tags = arrays[key]
            keep = tags >= (1 if key in _ZERO_UNTAGGED_LINES else 0)
            pairs_all.append(np.asarray(block.data, dtype=np.int64)[keep])
            tags_all.append(tags[keep])
            cell_ids.append(np.flatnonzero(keep) + line_offset)
        line_offset += n
    if not pairs_all:
        return {}
    pairs = np.concatenate(pairs_all)
    tags = np.concatenate(tags_all)
    cells = np.concatenate(cell_ids)
    if pairs.size == 0:
        return {}
    n = topo.n_vertices
    out = (pairs < 0) | (pairs >= n)
    if out.any():
        r = int(np.flatnonzero(out.any(axis=1))[0])
        raise MeshReadError(
            f"{path}: line cell {cells[r]} references points {pairs[r].tolist()} outside 0..{n - 1}"
        )
    edge = topo.find_edges(pairs)
    missing = edge < 0
    if missing.any():
        rows = np.flatnonzero(missing)
        r = int(rows[0])
        raise MeshReadError(
            f"{path}: line cell {cells[r]} (points {pairs[r].tolist()}, tag {tags[r]}) is not "
            f"an edge of the quad mesh ({rows.size} such line cells)"
        )
    return _add_aliases(_sets_from_tags(tags, edge), names, "boundary", path)


def _read_subdomains(
    path: Path, mesh: meshio.Mesh, quad_blocks: list[int], names: Mapping[int, str]
) -> dict[str, np.ndarray]:
    tags_all, ids_all = [], []
    offset = 0
    for i in quad_blocks:
        n = len(mesh.cells[i].data)
        arrays = _int_arrays(mesh, i, n)
        key = _pick_tag_key(arrays, _QUAD_TAG_KEYS)
        if key is not None:
            tags = arrays[key]
            keep = tags >= (1 if key in _ZERO_UNTAGGED_QUADS else 0)
            tags_all.append(tags[keep])
            ids_all.append(np.flatnonzero(keep) + offset)
        offset += n
    if not tags_all or not sum(len(a) for a in tags_all):
        return {}
    sets = _sets_from_tags(np.concatenate(tags_all), np.concatenate(ids_all))
    return _add_aliases(sets, names, "subdomain", path)


# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------


class StagedWrite:
    """Files written to a temporary directory, waiting to be moved into place.

    Use :meth:`commit` to move them next to the target with :func:`os.replace`
    (sidecar files first, the main file last) or :meth:`discard` to delete them.
    As a context manager, leaving the block without :meth:`commit` discards.

    Attributes
    ----------
    path : pathlib.Path
        The final path of the main file.
    """

    def __init__(self, path: Path, tmpdir: Path):
        self.path = path
        self._tmpdir = tmpdir
        self._done = False

    @property
    def staged_path(self) -> Path:
        """Where the main file is written before :meth:`commit`."""
        return self._tmpdir / self.path.name

    def commit(self) -> Path:
        """Move the staged files into place; return the main file's path."""
        if self._done:
            raise RuntimeError("StagedWrite already committed or discarded")
        try:
            names = sorted(os.listdir(self._tmpdir), key=lambda n: (n == self.path.name, n))
            if self.path.name not in names:
                raise MeshWriteError(f"{self.path}: the writer produced no file")
            for name in names:
                os.replace(self._tmpdir / name, self.path.parent / name)
        except OSError as e:
            self.discard()
            if isinstance(e, MeshWriteError):
                raise
            raise MeshWriteError(f"{self.path}: cannot write: {e.strerror or e}") from e
        self._done = True
        shutil.rmtree(self._tmpdir, ignore_errors=True)
        return self.path

    def discard(self) -> None:
        """Delete the staged files (idempotent)."""
        self._done = True
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self) -> StagedWrite:
        return self

    def __exit__(self, *exc) -> None:
        if not self._done:
            self.discard()


def _check_target(path: Path) -> None:
    """A file name in an existing directory (checked before the format, whose
    complaint about a directory's missing extension would be beside the point)."""
    if path.is_dir():
        raise MeshWriteError(f"{path}: cannot write: it is a directory, expected a file name")
    parent = path.parent
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise MeshWriteError(f"{path}: cannot write: {parent} {what}")


def _check_mesh_target(path: Path, file_format: str | None = None) -> str:
    """A path :func:`stage_mesh` can write (directory, a known format that stores
    quads), checked before the work that produces the mesh; returns the format."""
    _check_target(path)
    fmt = _format_of(path, file_format, writing=True)
    if fmt in _NO_QUAD_FORMATS:
        raise MeshWriteError(f"{path}: the {fmt} format cannot store quad cells")
    if fmt in _UNREADABLE_QUAD_FORMATS:
        raise MeshWriteError(f"{path}: {_UNREADABLE_QUAD_FORMATS[fmt]}; use vtu, xdmf or msh")
    return fmt


def _staging_dir(path: Path) -> Path:
    _check_target(path)
    parent = path.parent
    try:
        # Same directory as the target, so that os.replace is a rename.
        return Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=parent))
    except OSError as e:
        raise MeshWriteError(f"{path}: cannot write: {e.strerror or e}") from e


def stage_text(path: str | os.PathLike, text: str) -> StagedWrite:
    """Write ``text`` to a staged file for ``path``; see :class:`StagedWrite`."""
    return stage_bytes(path, text.encode("utf-8"))


def stage_bytes(path: str | os.PathLike, data: bytes) -> StagedWrite:
    """Write ``data`` to a staged file for ``path``; see :class:`StagedWrite`."""
    path = Path(path)
    staged = StagedWrite(path, _staging_dir(path))
    try:
        staged.staged_path.write_bytes(data)
    except OSError as e:
        staged.discard()
        raise MeshWriteError(f"{path}: cannot write: {e.strerror or e}") from e
    except BaseException:  # Ctrl-C, SIGTERM: no stage left behind
        staged.discard()
        raise
    return staged


def refinement_cell_data(refined) -> dict[str, np.ndarray]:
    """Per-cell arrays of a RefinedMesh worth saving, each with first axis M'.

    ``parent``, ``origin``, ``template``, ``y_region`` (ints) and ``param`` (M', 8):
    the reference coordinates of the four corners in the original input cell,
    columns ``x0, y0, x1, y1, x2, y2, x3, y3``. Missing fields are skipped.
    """
    out: dict[str, np.ndarray] = {}
    for name in ("parent", "template", "y_region"):
        value = getattr(refined, name, None)
        if value is not None:
            out[name] = np.asarray(value)
    history = getattr(refined, "history", None)
    if history is not None:
        origin = getattr(history, "origin", None)
        if origin is not None:
            out["origin"] = np.asarray(origin)
        param = getattr(history, "param", None)
        if param is not None:
            param = np.asarray(param, dtype=np.float64)  # (2, 4, M')
            out["param"] = param.transpose(2, 1, 0).reshape(param.shape[2], 8)
    return out


def _split_input(obj) -> tuple[MeshQuad1, dict[str, np.ndarray]]:
    inner = getattr(obj, "mesh", None)
    if inner is not None and hasattr(inner, "t"):
        return inner, refinement_cell_data(obj)
    if hasattr(obj, "p") and hasattr(obj, "t"):
        return obj, {}
    raise TypeError(f"expected a MeshQuad1 or a RefinedMesh, got {type(obj).__name__}")


def _numbered(
    named: Mapping[str, np.ndarray] | None,
) -> tuple[list[tuple[int, np.ndarray]], dict[int, str]]:
    """Integer tags for named sets: int-like names keep their value, other names
    alias an int-named set with the same members or get the next free tag."""
    if not named:
        return [], {}
    numbered: dict[int, np.ndarray] = {}
    others: list[tuple[str, np.ndarray]] = []
    for name, ids in named.items():
        ids = np.unique(np.asarray(ids, dtype=np.int64))
        try:
            numbered[int(str(name).strip())] = ids
        except ValueError:
            others.append((str(name), ids))
    labels: dict[int, str] = {}
    nxt = max([0, *numbered]) + 1
    for name, ids in others:
        same = [k for k, v in numbered.items() if np.array_equal(v, ids) and k not in labels]
        if same:
            labels[same[0]] = name
        else:
            numbered[nxt] = ids
            labels[nxt] = name
            nxt += 1
    return sorted(numbered.items()), labels


def _boundary_lines(mesh: MeshQuad1, facets: np.ndarray) -> np.ndarray:
    """(K, 2) vertex pairs of facets, boundary ones oriented like their cell."""
    pairs = mesh.facets[:, facets].T.astype(np.int64)
    f2t, t2f, t = mesh.f2t, mesh.t2f, mesh.t
    bnd = f2t[1, facets] == -1
    if bnd.any():
        e = facets[bnd]
        f = f2t[0, e]
        k = np.argmax(t2f[:, f] == e, axis=0)
        pairs[bnd] = np.stack([t[k, f], t[(k + 1) % 4, f]], axis=1)
    return pairs


def _write_su2(
    path: Path, mesh: MeshQuad1, markers: list[tuple[int, np.ndarray]], labels: Mapping[int, str]
) -> None:
    """SU2 writer (meshio 5.3's fails on any mesh with markers)."""
    m, n = mesh.t.shape[1], mesh.p.shape[1]
    with open(path, "w", encoding="utf-8") as f:
        f.write("NDIME= 2\n")
        f.write(f"NELEM= {m}\n")
        cells = np.column_stack([np.full(m, 9), mesh.t.T, np.arange(m)])
        np.savetxt(f, cells, fmt="%d", delimiter="\t")
        f.write(f"NPOIN= {n}\n")
        points = np.column_stack([mesh.p.T, np.arange(n)])
        np.savetxt(f, points, fmt=["%.17g", "%.17g", "%d"], delimiter="\t")
        f.write(f"NMARK= {len(markers)}\n")
        for tag, facets in markers:
            lines = _boundary_lines(mesh, facets)
            f.write(f"MARKER_TAG= {labels.get(tag, tag)}\n")
            f.write(f"MARKER_ELEMS= {len(lines)}\n")
            np.savetxt(
                f, np.column_stack([np.full(len(lines), 3), lines]), fmt="%d", delimiter="\t"
            )


# Formats that store line cells next to quads (so boundary tags survive).
_LINE_FORMATS = frozenset({"vtu", "vtk", "xdmf", "gmsh", "gmsh22", "medit", "su2"})
# Formats that store arbitrary named cell data.
_DATA_FORMATS = frozenset({"vtu", "vtk", "xdmf"})
# Formats meshio writes quads to without an error, but not readably.
_UNREADABLE_QUAD_FORMATS = {
    "h5m": "meshio writes only the points of a quad mesh to h5m",
    "cgns": "meshio cannot read back the cgns files it writes",
}
# Formats meshio "writes" by silently dropping quads, or cannot write quads at all.
_NO_QUAD_FORMATS = frozenset(
    {"stl", "off", "wkt", "svg", "dolfin-xml", "flac3d", "tetgen", "ugrid", "neuroglancer"}
)


def _fill(a: np.ndarray, n: int) -> np.ndarray:
    """A placeholder block of ``n`` rows for ``a``'s array on line cells."""
    shape = (n, *a.shape[1:])
    if np.issubdtype(a.dtype, np.signedinteger):
        return np.full(shape, -1, dtype=a.dtype)
    if np.issubdtype(a.dtype, np.unsignedinteger):
        return np.full(shape, np.iinfo(a.dtype).max, dtype=a.dtype)  # no -1 there
    return np.full(shape, np.nan)


def _xdmf_attribute(a: np.ndarray) -> np.ndarray:
    """``a`` (M, k) in a shape XDMF has an attribute type for.

    XDMF knows scalars and 2-, 3-, 6- and 9-vectors per cell, and matrices (3-D
    arrays); other widths, such as the 8 columns of ``param`` (four corners
    times two coordinates), are written as (M, k / 2, 2) or (M, k, 1)
    matrices. Readers that want the columns back reshape to (M, k).
    """
    if a.ndim == 2 and a.shape[1] not in (1, 2, 3, 6, 9):
        k = a.shape[1]
        return a.reshape(a.shape[0], k // 2, 2) if k % 2 == 0 else a[:, :, None]
    return a


def _meshio_mesh(
    mesh: MeshQuad1, data: Mapping[str, np.ndarray], fmt: str
) -> tuple[meshio.Mesh, list[str]]:
    """Build the meshio object for ``fmt``; also return what could not be stored."""
    m = mesh.t.shape[1]
    dropped: list[str] = []
    b_sets, b_labels = _numbered(mesh.boundaries)
    s_sets, s_labels = _numbered(mesh.subdomains)
    lines_fmt = fmt in _LINE_FORMATS
    if b_sets and not lines_fmt:
        dropped.append("boundary tags")
    if s_sets and fmt not in _LINE_FORMATS:
        dropped.append("subdomain tags")
    if data and fmt not in _DATA_FORMATS:
        dropped.append("cell data " + ", ".join(data))

    lines = np.zeros((0, 2), dtype=np.int64)
    line_tags = np.zeros(0, dtype=np.int32)
    if lines_fmt and b_sets:
        lines = np.concatenate([_boundary_lines(mesh, ids) for _, ids in b_sets])
        line_tags = np.concatenate([np.full(len(ids), tag, np.int32) for tag, ids in b_sets])
    untagged = 0 if fmt in ("gmsh", "gmsh22", "medit") else -1
    quad_tags = np.full(m, untagged, dtype=np.int32)
    tagged = np.zeros(m, dtype=bool)
    for tag, ids in s_sets:  # an element in several subdomains keeps the last tag
        both = ids[tagged[ids]]
        if both.size and lines_fmt:
            earlier = int(quad_tags[both[0]])
            dropped.append(
                f"overlapping subdomains (one tag per cell: cell {both[0]} is in "
                f"{s_labels.get(earlier, earlier)!r} and {s_labels.get(tag, tag)!r}, and keeps "
                f"the second; {both.size} such cells)"
            )
        tagged[ids] = True
        quad_tags[ids] = tag

    cells = [("quad", mesh.t.T.astype(np.int64))]
    if len(lines):
        cells.append(("line", lines))
    nl = len(lines)

    def blocks(q: np.ndarray, ln: np.ndarray) -> list[np.ndarray]:
        return [q, ln] if nl else [q]

    cell_data: dict[str, list[np.ndarray]] = {}
    field_data: dict[str, np.ndarray] = {}
    if fmt in ("gmsh", "gmsh22"):
        cell_data["gmsh:physical"] = blocks(quad_tags, line_tags)
        cell_data["gmsh:geometrical"] = blocks(quad_tags.copy(), line_tags.copy())
        field_data = {name: np.array([tag, 1]) for tag, name in b_labels.items()}
        field_data.update({name: np.array([tag, 2]) for tag, name in s_labels.items()})
    elif fmt == "medit":
        cell_data["medit:ref"] = blocks(quad_tags, line_tags)
    elif fmt in _DATA_FORMATS:
        if nl:
            cell_data["boundary"] = blocks(np.full(m, -1, np.int32), line_tags)
        if s_sets:
            cell_data["subdomain"] = blocks(quad_tags, np.full(nl, -1, np.int32))
        # meshio keeps no field data in these formats: the names of tags travel as
        # one 0/1 array each ("boundary:airfoil"), which read_mesh turns back into names.
        for tag, name in b_labels.items():
            if nl:
                flags = (line_tags == tag).astype(np.int32)
                cell_data[f"{_NAME_PREFIX['boundary']}{name}"] = blocks(
                    np.zeros(m, np.int32), flags
                )
        for tag, name in s_labels.items():
            flags = (quad_tags == tag).astype(np.int32)
            cell_data[f"{_NAME_PREFIX['subdomain']}{name}"] = blocks(flags, np.zeros(nl, np.int32))
        for name, a in data.items():
            if fmt == "xdmf":
                a = _xdmf_attribute(a)
            cell_data[name] = blocks(a, _fill(a, nl))
    points = mesh.p.T
    if fmt != "medit":  # medit stores 2D points natively; the rest expect 3D
        points = np.column_stack([points, np.zeros(points.shape[0])])
    return meshio.Mesh(points, cells, cell_data=cell_data, field_data=field_data), dropped


def _checked_data(cell_data: Mapping[str, np.ndarray] | None, m: int) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, value in (cell_data or {}).items():
        a = np.asarray(value)
        if a.dtype == bool:
            a = a.astype(np.int8)
        if a.ndim not in (1, 2) or a.shape[0] != m:
            raise InvalidProblemError(
                f"cell_data[{name!r}] must have shape ({m},) or ({m}, k) for the mesh's {m} "
                f"cells, got {a.shape}"
            )
        if not isinstance(name, str):
            raise InvalidProblemError(
                f"cell_data names must be strings, got {type(name).__name__} {name!r}"
            )
        if name in ("boundary", "subdomain") or name.startswith(
            ("gmsh:", "medit:", *_NAME_PREFIX.values())
        ):
            raise InvalidProblemError(f"cell_data name {name!r} is reserved for tags")
        out[str(name)] = a
    return out


def _state_hint(data: Mapping[str, np.ndarray]) -> str:
    """What dropping ``data`` costs, when it holds a refinement history."""
    if "origin" in data or "param" in data:
        return (
            " (the refinement history: fem_adapt.state.load_state cannot continue from "
            "this file; write .vtu, .vtk or .xdmf for that)"
        )
    return ""


def stage_mesh(
    path: str | os.PathLike,
    mesh: MeshQuad1 | RefinedMesh,
    *,
    cell_data: Mapping[str, np.ndarray] | None = None,
    file_format: str | None = None,
) -> StagedWrite:
    """Write ``mesh`` to a staging directory next to ``path``; see :func:`write_mesh`.

    For writes that must land together (a mesh, its statistics and its
    picture): stage each, then commit them all, or discard them all.

    Parameters
    ----------
    path, mesh, cell_data, file_format
        As for :func:`write_mesh`.

    Returns
    -------
    StagedWrite
        Call :meth:`StagedWrite.commit` to move the file(s) into place.

    Raises
    ------
    MeshWriteError
        As :func:`write_mesh` (nothing is left behind).
    """
    path = Path(path)
    skmesh, data = _split_input(mesh)
    data.update(_checked_data(cell_data, skmesh.t.shape[1]))
    fmt = _check_mesh_target(path, file_format)
    staged = StagedWrite(path, _staging_dir(path))
    target = staged.staged_path
    buf = _stdio.StringIO()
    try:
        if fmt == "su2":
            markers, labels = _numbered(skmesh.boundaries)
            if data or skmesh.subdomains:
                logger.warning(
                    "%s: SU2 stores no cell data or subdomains; not written%s",
                    path,
                    _state_hint(data),
                )
            _write_su2(target, skmesh, markers, labels)
        else:
            mio, dropped = _meshio_mesh(skmesh, data, fmt)
            if dropped:
                logger.warning(
                    "%s: the %s format cannot store %s%s",
                    path,
                    fmt,
                    "; ".join(dropped),
                    _state_hint(data) if fmt not in _DATA_FORMATS else "",
                )
            with _meshio_console() as buf:
                meshio.write(target, mio, file_format=fmt)
    except ModuleNotFoundError as e:
        staged.discard()
        raise MeshWriteError(
            f"{path}: writing {fmt} files needs the Python package {e.name}"
            + (" (pip install 'fem-adapt[xdmf]')" if fmt == "xdmf" else "")
        ) from e
    except (Exception, SystemExit) as e:
        staged.discard()
        raise MeshWriteError(f"{path}: could not write {fmt}: {_meshio_reason(e, buf)}") from e
    except BaseException:  # Ctrl-C, SIGTERM: no stage left behind
        staged.discard()
        raise
    return staged


def write_mesh(
    path: str | os.PathLike,
    mesh: MeshQuad1 | RefinedMesh,
    *,
    cell_data: Mapping[str, np.ndarray] | None = None,
    file_format: str | None = None,
) -> Path:
    """Write a mesh or a refined mesh atomically.

    Parameters
    ----------
    path : str or path-like
        Target; the format follows the extension (``.msh`` is written as Gmsh 2.2).
    mesh : RefinedMesh or skfem.MeshQuad1
        A RefinedMesh also writes ``parent``, ``origin``, ``template``,
        ``y_region`` and ``param`` (8 columns) as cell data where the format can
        store named cell data (VTU, VTK, XDMF); see :func:`refinement_cell_data`.
    cell_data : mapping of str to array, optional
        Extra per-quad arrays, shape (M,) or (M, k).
    file_format : str, optional
        A meshio format name overriding the extension.

    Returns
    -------
    pathlib.Path
        The written file.

    Raises
    ------
    MeshWriteError
        Unknown extension, a format that cannot hold quads, a missing directory,
        a missing optional dependency (h5py for XDMF), or any writer failure. The
        target is then untouched: any previous file there is kept.
    ValueError
        ``cell_data`` arrays of the wrong length.
    """
    return stage_mesh(path, mesh, cell_data=cell_data, file_format=file_format).commit()
