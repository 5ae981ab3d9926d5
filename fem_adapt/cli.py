"""The ``fem-adapt`` command line tool.

Usage::

    fem-adapt refine INPUT -o OUTPUT [--split-edges FILE] [--split-boundary TAG]
                                     [--split-where EXPR] [-c C] [--three]
                                     [--stable | --simple] [--rounds K]
                                     [--ignore-history]
                                     [--solver {auto,tjoin,milp} | --naive]
                                     [--y-max-aspect A] [--time-limit SECONDS]
                                     [--gap G]
                                     [--stats-json FILE]
                                     [--png FILE [--png-window XMIN XMAX YMIN YMAX]]
                                     [-v | --quiet]
    fem-adapt run CASE --out DIR [--element {Q1,Q2}] [--uniform] [--max-dofs N]
                                 [--max-elements N] [--rounds K] [--tol TOL]
                                 [--theta T] [--marking {doerfler,maximum}]
                                 [--estimator {residual,kelly,zz}] [--isotropic]
                                 [--ratio R] [-c C] [--y-faces {square,all}]
                                 [--stable | --simple] [--gap G] [--resume] [--no-meshes]
                                 [--mesh-format {vtu,xdmf}]
                                 [--linear-solver {direct,pardiso,cg}] [-v | --quiet]
    fem-adapt --version

``run`` runs the adaptive loop (:func:`fem_adapt.adapt.adapt`) on a case of the
``cases`` package (``cases/<CASE>`` with a ``make_case(element)`` function) and
writes DIR/history.csv, DIR/history.json, DIR/round_XXX.vtu, DIR/state/ and
DIR/convergence.png.

``refine`` reads INPUT (any meshio format), builds the mandatory set S as the union
of the edges named by the ``--split-*`` options, solves the refinement problem,
applies the templates, validates the result against the input and writes OUTPUT.

Exit status
-----------
0
    Success.
1
    Internal error (a bug in fem-adapt): one line ``fem-adapt: internal error: ...``
    on stderr (``-v`` adds the traceback).
2
    Bad usage or bad input (any :class:`~fem_adapt.errors.FemAdaptError`): one
    line ``fem-adapt: error: <message>`` on stderr.
130
    Interrupted (Ctrl-C).
143
    Terminated (SIGTERM); staged outputs are removed on the way out, as on any
    failure (SIGKILL cannot be caught: it may leave hidden ``.*.part`` stages).

On any failure no OUTPUT nor stats file is created (an existing file at that path
is left untouched): both are staged in temporary files next to their targets and
moved into place only after everything succeeded.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import re
import signal
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .errors import FemAdaptError, InvalidMeshError, InvalidProblemError, _check_gap
from .topology import QuadTopology, check_resolution, quad_topology

__all__ = ["main", "build_parser"]

logger = logging.getLogger("fem_adapt.cli")

PROG = "fem-adapt"
EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2

#: ``fem-adapt run`` stops before this many DOFs when given no other budget.
RUN_DEFAULT_DOFS = 1_000_000

# Keys every --stats-json file has; scripts rely on them.
STATS_KEYS = ("faces", "vertices", "splits", "y", "objective", "bound", "solver", "seconds")


class _UsageError(Exception):
    """An argparse error, reported like every other error (one line, exit 2)."""


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # Python 3.11's argparse takes "-1e300" for an option ("expected 4 arguments"
        # for --png-window); numbers with exponents are values too.
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")

    def error(self, message: str):  # type: ignore[override]
        # argparse would print the usage block and exit; we want one line.
        raise _UsageError(message)


def _version() -> str:
    try:
        from . import __version__

        return __version__
    except Exception:  # a half-installed package must still answer --version
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("fem-adapt")
        except PackageNotFoundError:
            return "unknown"


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def _positive(text: str) -> float:
    try:
        value = _non_negative(text)
    except argparse.ArgumentTypeError:
        value = -1.0
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def _relative_gap(text: str) -> float:
    # The library's own range test (_check_gap), with argparse's message.
    try:
        return _check_gap(float(text))
    except (ValueError, InvalidProblemError):
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (subcommands, so that more can be added)."""
    parser = _Parser(
        prog=PROG,
        description="Optimal conforming anisotropic refinement of all-quad meshes.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {_version()}")

    def noise_options(target: argparse.ArgumentParser) -> None:
        # Before or after the command (fem-adapt -v refine ..., fem-adapt refine -v ...).
        # No defaults here: a subparser's default would overwrite what was given
        # before the command; main() fills them in.
        noise = target.add_mutually_exclusive_group()
        noise.add_argument(
            "-v",
            "--verbose",
            action="count",
            default=argparse.SUPPRESS,
            help="log progress (-vv: debug)",
        )
        noise.add_argument(
            "--quiet",
            action="store_true",
            default=argparse.SUPPRESS,
            help="print nothing but errors (no statistics)",
        )

    noise_options(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    common = _Parser(add_help=False)
    noise_options(common)

    refine = sub.add_parser(
        "refine",
        parents=[common],
        help="refine a quad mesh so that the given edges are split",
        description=(
            "Refine INPUT so that every edge of S is split, with the fewest splits and "
            "y-configurations, and write the validated result to OUTPUT. S is the union "
            "of all --split-* options; at least one is required."
        ),
    )
    refine.add_argument("input", metavar="INPUT", help="input mesh (any meshio format)")
    refine.add_argument(
        "-o", "--output", required=True, metavar="OUTPUT", help="output mesh (written atomically)"
    )
    refine.add_argument(
        "--split-edges",
        action="append",
        default=[],
        metavar="FILE",
        help="file with one edge a line: two input vertex indices (whitespace or comma "
        "separated; '#' comments and blank lines ignored)",
    )
    refine.add_argument(
        "--split-boundary",
        action="append",
        default=[],
        metavar="TAG",
        help="split every edge of this boundary tag (name or integer marker); repeatable",
    )
    refine.add_argument(
        "--split-where",
        action="append",
        default=[],
        metavar="EXPR",
        help="split edges whose midpoint satisfies EXPR, a Python expression in x, y "
        "(numpy arrays) and np returning a bool array, e.g. 'np.hypot(x, y) < 0.5'",
    )
    refine.add_argument(
        "-c",
        type=_non_negative,
        default=1.0,
        metavar="C",
        help="penalty of one y-configuration relative to one split (default 1.0)",
    )
    refine.add_argument("--three", action="store_true", help="3-refinement (split edges in three)")
    form = refine.add_mutually_exclusive_group()
    form.add_argument(
        "--stable",
        dest="stable",
        action="store_const",
        const=True,
        default=None,
        help="stable formulation (paper Problem 13; the default, except with --three and "
        "--naive, which use the simple one): y-regions open into regular grids, no y in "
        "faces that are not parametric squares",
    )
    form.add_argument(
        "--simple",
        dest="stable",
        action="store_const",
        const=False,
        help="simple formulation (paper Problem 6)",
    )
    refine.add_argument(
        "--rounds",
        type=int,
        default=1,
        metavar="K",
        help="apply K rounds, re-evaluating --split-boundary / --split-where on each "
        "refined mesh; round k is also written as OUTPUT's stem + '_round{k}'",
    )
    refine.add_argument(
        "--ignore-history",
        action="store_true",
        help="start afresh from INPUT's mesh alone; by default a file written by refine "
        "(VTU, VTK, XDMF) gives its refinement history and y-regions, and the rounds go on "
        "from them",
    )
    how = refine.add_mutually_exclusive_group()
    how.add_argument(
        "--solver", choices=("auto", "tjoin", "milp"), default="auto", help="default: auto"
    )
    how.add_argument(
        "--naive",
        action="store_true",
        help="baseline: split every strip holding an edge of S instead of optimising",
    )
    refine.add_argument(
        "--y-max-aspect",
        type=_at_least_one,
        metavar="A",
        help="no y-configuration in quads whose aspect ratio exceeds A (thin quads: a y "
        "there leaves very sharp corners); re-evaluated each round",
    )
    refine.add_argument(
        "--time-limit",
        type=_positive,
        default=60.0,
        metavar="SECONDS",
        help="time limit of the milp solver and of the stable branch and bound, per round "
        "(default 60); on the limit the best refinement found is written, with its bound and "
        "gap in the statistics",
    )
    refine.add_argument(
        "--gap",
        type=_relative_gap,
        default=0.0,
        metavar="G",
        help="relative optimality tolerance of the stable branch and bound and of the milp "
        "solver, per round (default 0: prove the optimum); the refinement written is then "
        "proved within G of the optimum (its bound and gap in the statistics), which on "
        "hard fronts takes much less time",
    )
    refine.add_argument(
        "--stats-json", metavar="FILE", help="also write the statistics as JSON to FILE"
    )
    refine.add_argument(
        "--png",
        metavar="FILE",
        help="also draw the refined mesh (the last round's) as PNG, y-configurations shaded",
    )
    refine.add_argument(
        "--png-window",
        nargs=4,
        type=float,
        metavar=("XMIN", "XMAX", "YMIN", "YMAX"),
        help="the part of the plane the PNG shows (default: around the cells the last "
        "round refined)",
    )
    refine.set_defaults(func=_cmd_refine)
    _add_run(sub, common)
    return parser


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        # 2e5 is a count too (the Python API takes such budgets).
        try:
            number = float(text)
        except ValueError:
            number = math.nan
        if not (math.isfinite(number) and number == int(number)):
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        value = int(number)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _at_least_one(text: str) -> float:
    try:
        value = _positive(text)
    except argparse.ArgumentTypeError:
        value = 0.0  # one message for 0, negatives, nan and words alike
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 1, got {text!r}")
    return value


def _fraction(text: str) -> float:
    value = _positive(text)
    if value > 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}")
    return value


def _add_run(sub, common) -> None:
    run = sub.add_parser(
        "run",
        parents=[common],
        help="run an adaptive convergence study on a case",
        description=(
            "Solve, estimate, mark, refine and transfer, round after round, on the case "
            "CASE (a module of the cases package, e.g. lshape), and write the history, "
            "the meshes and a convergence plot to DIR."
        ),
    )
    run.add_argument("case", metavar="CASE", help="case name, e.g. lshape")
    run.add_argument("--out", required=True, metavar="DIR", help="output directory")
    run.add_argument("--element", choices=("Q1", "Q2"), default="Q1", help="default: Q1")
    from solvers.base import LINEAR_SOLVERS

    run.add_argument(
        "--linear-solver",
        choices=LINEAR_SOLVERS,
        default="direct",
        help="direct: SuperLU (default); pardiso: Intel MKL PARDISO on every core, 2 to 4 "
        "times faster from 5e5 DOFs on two cores (pip install 'fem-adapt[pardiso]'); cg: "
        "Jacobi-preconditioned conjugate gradients. Part of the options a --resume must match",
    )
    run.add_argument(
        "--uniform", action="store_true", help="refine every element 1-to-4 every round"
    )
    run.add_argument(
        "--max-dofs",
        type=_count,
        metavar="N",
        help=f"never solve more DOFs (default: {RUN_DEFAULT_DOFS} when neither "
        "--max-elements nor --tol is given)",
    )
    run.add_argument("--max-elements", type=_count, metavar="N", help="never solve more elements")
    run.add_argument("--rounds", type=_count, metavar="K", help="default: 20")
    run.add_argument("--tol", type=_positive, metavar="TOL", help="stop at estimate <= TOL")
    run.add_argument("--theta", type=_fraction, metavar="T", help="marking fraction (0.5)")
    run.add_argument("--marking", choices=("doerfler", "maximum"), help="default: doerfler")
    run.add_argument(
        "--estimator",
        choices=("residual", "kelly", "zz"),
        default="residual",
        help="default: residual",
    )
    run.add_argument("--isotropic", action="store_true", help="split all edges of marked elements")
    run.add_argument(
        "--ratio",
        type=_at_least_one,
        metavar="R",
        help="directional indicators within this factor refine both directions (2)",
    )
    run.add_argument(
        "-c",
        "--c",
        dest="c",
        type=_non_negative,
        metavar="C",
        help="penalty of one y-configuration relative to one split (default 1.0)",
    )
    run.add_argument(
        "--y-faces",
        choices=("square", "all"),
        help="where y-configurations may go (default: square faces of the original "
        "parametrisation)",
    )
    refinement = run.add_mutually_exclusive_group()
    refinement.add_argument(
        "--stable",
        dest="refine",
        action="store_const",
        const="stable",
        help="stable refinement (paper Problem 13; the default): earlier y-regions stay "
        "frozen or open into regular grids",
    )
    refinement.add_argument(
        "--simple",
        dest="refine",
        action="store_const",
        const="simple",
        help="simple refinement (paper Problem 6, y-configurations in parametric squares)",
    )
    run.add_argument(
        "--gap",
        type=_relative_gap,
        default=0.0,
        metavar="G",
        help="relative optimality tolerance of the stable refinement's search, per round "
        "(default 0: the optimum); part of the options a --resume must match",
    )
    run.add_argument(
        "--resume", action="store_true", help="continue from the last complete round in DIR"
    )
    run.add_argument("--no-meshes", action="store_true", help="do not write the round_XXX meshes")
    run.add_argument(
        "--mesh-format",
        choices=("vtu", "xdmf"),
        default="vtu",
        help="format of the round meshes (xdmf: arrays inline as XML); default vtu",
    )
    run.set_defaults(func=_cmd_run)


# ---------------------------------------------------------------------------
# The mandatory set S
# ---------------------------------------------------------------------------


_SEPARATORS = re.compile(r"[\s,]+")


def _edges_from_file(path: str, topo: QuadTopology) -> np.ndarray:
    """Edge ids listed in a --split-edges file."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InvalidProblemError(f"--split-edges {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InvalidProblemError(f"--split-edges {path}: cannot read: {e}") from None
    rows, numbers = [], []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = [tok for tok in _SEPARATORS.split(line) if tok]
        if len(tokens) != 2 or not all(tok.isascii() and tok.isdigit() for tok in tokens):
            raise InvalidProblemError(
                f"{path}:{lineno}: expected two vertex indices (non-negative integers), "
                f"got {raw.strip()!r}"
            )
        # Beyond int64 (and beyond Python's 4300-digit int() limit): out of range.
        a, b = (int(tok) if len(tok) <= 18 else topo.n_vertices for tok in tokens)
        if max(a, b) >= topo.n_vertices:
            shown = " ".join(
                tok if len(tok) <= 24 else f"{tok[:12]}...({len(tok)} digits)" for tok in tokens
            )
            raise InvalidProblemError(
                f"{path}:{lineno}: vertex index out of range in '{shown}': the input mesh "
                f"has vertices 0..{topo.n_vertices - 1}"
            )
        rows.append(lineno)
        numbers.append((a, b))
    if not numbers:
        return np.zeros(0, dtype=np.int64)
    pairs = np.array(numbers, dtype=np.int64)
    lines = np.array(rows)
    same = pairs[:, 0] == pairs[:, 1]
    idx = topo.find_edges(pairs)
    missing = idx < 0
    bad = missing | same
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InvalidProblemError(
            f"{path}:{lines[i]}: vertices {pairs[i].tolist()} are not an edge of the input "
            f"mesh ({int(bad.sum())} such lines)"
        )
    return idx


def _edges_from_boundary(tag: str, mesh, topo: QuadTopology) -> np.ndarray:
    named = mesh.boundaries or {}
    key = tag if tag in named else None
    if key is None:
        try:  # "01" or " 1" name the integer marker 1
            candidate = str(int(tag))
        except ValueError:
            candidate = None
        if candidate in named:
            key = candidate
    if key is None:
        available = ", ".join(sorted(named, key=lambda s: (not s.isdigit(), len(s), s)))
        raise InvalidProblemError(
            f"--split-boundary {tag!r}: unknown boundary tag; "
            + (
                f"the input has tags {available}"
                if available
                else "the input has no tagged boundaries"
            )
        )
    return np.asarray(named[key], dtype=np.int64)


def _edges_from_expression(expr: str, topo: QuadTopology) -> np.ndarray:
    """Edges whose midpoint satisfies ``expr``.

    The expression runs with no builtins and only ``np``, ``x``, ``y`` in scope:
    that keeps typos from reaching unrelated names. It is not a sandbox; run the
    tool only on expressions you would run as Python.
    """
    mid = 0.5 * (topo.p[:, topo.edges[0]] + topo.p[:, topo.edges[1]])
    try:
        code = compile(expr, "<--split-where>", "eval")
    except SyntaxError as e:
        raise InvalidProblemError(f"--split-where {expr!r}: invalid syntax: {e.msg}") from None
    try:
        with np.errstate(all="ignore"):
            value = eval(code, {"__builtins__": {}, "np": np}, {"x": mid[0], "y": mid[1]})
    except Exception as e:
        hint = ""
        if isinstance(e, NameError):
            # No builtins: int, abs, len... are not there, numpy's are.
            hint = " (the expression sees x, y and np only, no Python builtins: np.abs, np.int64)"
        raise InvalidProblemError(
            f"--split-where {expr!r} failed: {type(e).__name__}: {' '.join(str(e).split())}" + hint
        ) from None
    try:
        mask = np.broadcast_to(np.asarray(value), (topo.n_edges,))
    except ValueError:
        mask = None
    if mask is None or mask.dtype != bool:
        got = np.asarray(value)
        raise InvalidProblemError(
            f"--split-where {expr!r} must give a bool array with one value per edge "
            f"({topo.n_edges}), got {got.dtype} of shape {got.shape}"
        )
    return np.flatnonzero(mask)


def _mandatory(args: argparse.Namespace, mesh, topo: QuadTopology) -> np.ndarray:
    """The union of all --split-* options as an edge mask."""
    sources: list[tuple[str, np.ndarray]] = []
    for path in args.split_edges:
        sources.append((f"--split-edges {path}", _edges_from_file(path, topo)))
    for tag in args.split_boundary:
        sources.append((f"--split-boundary {tag}", _edges_from_boundary(tag, mesh, topo)))
    for expr in args.split_where:
        sources.append((f"--split-where {expr!r}", _edges_from_expression(expr, topo)))
    mask = np.zeros(topo.n_edges, dtype=bool)
    for name, ids in sources:
        logger.info("%s selects %d edges", name, len(ids))
        mask[ids] = True
    if not mask.any():
        what = "; ".join(f"{name} selects no edge" for name, _ in sources)
        raise InvalidProblemError(f"the mandatory set S is empty ({what}): nothing to refine")
    return mask


# ---------------------------------------------------------------------------
# refine
# ---------------------------------------------------------------------------


def _json_number(value):
    """JSON has no infinities: write them (and NaN) as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _print_stats(stats: dict, output: str) -> None:
    rows = [
        ("input", f"{stats['input_faces']} faces, {stats['input_vertices']} vertices"),
        ("output", f"{stats['faces']} faces, {stats['vertices']} vertices"),
        (
            "S",
            f"{stats['mandatory']} mandatory edges "
            f"({'3' if stats['scheme'] == 'three' else '2'}-refinement, "
            f"{stats['formulation']} formulation)",
        ),
        ("splits", str(stats["splits"])),
        ("y", f"{stats['y']} (c = {stats['c']:g})"),
        (
            "objective",
            f"{stats['objective']:g} (bound "
            + ("-" if stats["bound"] is None else f"{stats['bound']:g}")
            + (
                ", optimal)"
                if stats["optimal"]
                else ")"
                if stats.get("gap") is None
                else f", within {100 * stats['gap']:.3g}%)"
            ),
        ),
        ("solver", f"{stats['solver']}, {stats['seconds']:.3f} s"),
        ("min angle", f"{stats['min_angle_deg']:.3g} deg"),
        ("written", output),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")


#: ``refine`` warns when output corners are this sharp and much sharper than the input's.
THIN_ANGLE_DEG = 5.0


def _warn_thin(before, after, worst_out: float, k: int) -> None:
    """Warn when the refinement made corners far sharper than the input had
    (y-configurations put into thin quads); ``worst_out`` is ``after``'s
    smallest angle, which the validation report has measured already."""
    if not worst_out < THIN_ANGLE_DEG:
        return
    from .validate import _corner_angles

    worst_in = float(np.degrees(_corner_angles(before.p, before.t).min()))
    if worst_out < 0.5 * worst_in:
        angles_out = np.degrees(_corner_angles(after.p, after.t).min(axis=0))
        logger.warning(
            "round %d: the refined mesh has corner angles down to %.3g deg (%d cells under "
            "%g deg; the input's smallest is %.3g deg): y-configurations in thin quads; "
            "--y-max-aspect keeps them out of thin quads, a larger -c makes them dearer",
            k,
            worst_out,
            int((angles_out < THIN_ANGLE_DEG).sum()),
            THIN_ANGLE_DEG,
            worst_in,
        )


def _round_path(out_path: Path, k: int) -> Path:
    return out_path.with_name(f"{out_path.stem}_round{k}{out_path.suffix}")


def _check_distinct_paths(
    input_path: str, out_path: Path, rounds: int, stats_json, png=None
) -> list[tuple[str, Path]]:
    """No output may overwrite the input mesh or another output; returns the
    outputs as ``(option, path)``."""
    named = [("-o", out_path)]
    if rounds > 1:
        named += [(f"round {k}", _round_path(out_path, k)) for k in range(1, rounds + 1)]
    if stats_json:
        named.append(("--stats-json", Path(stats_json)))
    if png:
        named.append(("--png", Path(png)))
    seen: dict[Path, str] = {}
    for key in _with_companions(Path(input_path), read=True):
        seen[key] = "the input mesh" if key == Path(input_path).resolve() else f"the input's {key}"
    for what, path in named:
        for key in _with_companions(path):
            if key in seen:
                raise _UsageError(f"{what} {path} would overwrite {seen[key]}: choose another name")
            seen[key] = f"{what} {path}" if key == path.resolve() else f"{what}'s {key.name}"
    return named


def _with_companions(path: Path, read: bool = False) -> list[Path]:
    """``path`` resolved, and the files a format keeps beside it: XDMF's heavy data
    goes to ``<stem>.h5`` (meshio's name for it); with ``read``, also every HDF5
    file the XDMF text refers to (another writer may have named it otherwise)."""
    key = path.resolve()
    if key.suffix.lower() not in (".xdmf", ".xmf"):
        return [key]
    out = [key, key.with_suffix(".h5")]
    if read and key.is_file() and key.stat().st_size < 2**24:
        text = key.read_text(encoding="utf-8", errors="replace")
        for name in set(re.findall(r"([^\s<>\"':]+\.h5):", text)):
            out.append((key.parent / name).resolve())
    return out


def _cmd_refine(args: argparse.Namespace) -> int:
    # Imported here so that --version and --help work even if a solver backend is broken.
    from .formulation import formulate
    from .io import _check_mesh_target, _check_target, read_mesh, stage_mesh, stage_text
    from .naive import naive_solution
    from .solve import solve
    from .stable import refine_stable
    from .state import saved_state, state_cell_data
    from .templates import apply_refinement
    from .validate import aspect_ratios, validate_refinement

    if not (args.split_edges or args.split_boundary or args.split_where):
        raise _UsageError(
            "refine needs at least one of --split-edges, --split-boundary, --split-where"
        )
    if args.rounds < 1:
        raise _UsageError(f"--rounds must be at least 1, got {args.rounds}")
    if args.rounds > 1 and args.split_edges:
        raise _UsageError(
            "--split-edges names vertices of the input mesh, so it cannot be re-evaluated "
            "each round: with --rounds use --split-boundary or --split-where"
        )
    for flag, name in (("-o", args.output), ("--stats-json", args.stats_json), ("--png", args.png)):
        # Path() drops a trailing separator: "out.vtu/" would become a file out.vtu.
        if name and name.endswith(("/", os.sep)):
            raise _UsageError(
                f"{flag} {name}: ends with a path separator (a directory), expected a file name"
            )
    out_path = Path(args.output)
    outputs = _check_distinct_paths(args.input, out_path, args.rounds, args.stats_json, args.png)
    if args.png_window and not args.png:
        raise _UsageError("--png-window needs --png FILE")
    if args.png:
        from .plot import _window

        if Path(args.png).suffix.lower() != ".png":
            raise _UsageError(f"--png writes a PNG image: name it *.png, got {args.png}")
        try:
            _window(args.png_window)
        except InvalidProblemError as err:
            raise _UsageError(f"--png-window: {err}") from None
    # Where the outputs go, and in which formats, before a solve that may take minutes.
    for what, path in outputs:
        if what == "-o" or what.startswith("round "):
            _check_mesh_target(path)
        else:
            _check_target(path)
    started = time.perf_counter()
    mesh = read_mesh(args.input)
    scheme = "three" if args.three else "simple"
    if args.stable and (args.three or args.naive):
        raise _UsageError(
            f"--stable does not combine with --{'three' if args.three else 'naive'}, which "
            "uses the simple formulation"
        )
    stable = args.stable is not False and not args.three and not args.naive
    history, regions = (None, None) if args.ignore_history else saved_state(args.input, mesh)
    if history is not None:
        # A file an earlier refine wrote: go on from its rounds, as one run with
        # --rounds would (the stable rules need the y-regions and the history).
        logger.info(
            "%s carries a refinement history (%d y-regions): refining on from it "
            "(--ignore-history starts afresh)",
            args.input,
            regions.n_regions,
        )
    all_stats, staged = [], []
    try:
        for k in range(1, args.rounds + 1):
            topo = quad_topology(mesh.p, mesh.t, check=False)  # read_mesh / refine checked it
            # Cells too thin for their coordinates would split into degenerate children
            # (a round's output is thinner than its input: checked again each round).
            try:
                check_resolution(topo)
            except InvalidMeshError as err:
                where = args.input if k == 1 else f"round {k} (the output of round {k - 1})"
                raise InvalidMeshError(f"{where}: {err}") from None
            split = _mandatory(args, mesh, topo)
            no_y = None
            if args.y_max_aspect is not None:
                no_y = aspect_ratios(mesh.p, mesh.t) > args.y_max_aspect
                if regions is not None and regions.n_regions:
                    # A y-region's three quads are the pieces of a y, thin or not, and
                    # a bar on them would also bar y from their 2 x 2 grid once opened
                    # (formulate_stable), which may leave no refinement at all. Their
                    # y went into a quad that passed the bar, and so do its grid cells.
                    no_y[regions.faces.ravel()] = False
            if stable:
                out = refine_stable(
                    mesh,
                    split,
                    c=args.c,
                    no_y=no_y,
                    history=history,
                    regions=regions,
                    method=args.solver,
                    time_limit=args.time_limit,
                    topology=topo,
                    gap=args.gap,
                )
                refined, solution = out.refined, out.refined.solution
                next_regions = out.regions
            else:
                problem = formulate(topo, split, c=args.c, scheme=scheme, no_y=no_y)
                if args.naive:
                    solution = naive_solution(problem)
                else:
                    solution = solve(problem, args.solver, time_limit=args.time_limit, gap=args.gap)
                refined = apply_refinement(mesh, solution, history=history)
                next_regions = None
            logger.info("round %d solved: %s", k, solution.summary())
            must_split = split
            if stable:
                # A mandatory diagonal of a y-region opens the region instead: the
                # diagonal becomes the diagonal of a grid cell, and is no edge to split.
                must_split = solution.problem.base.mandatory
                if (split & ~must_split).any():
                    logger.info(
                        "round %d: %d edges of S are diagonals of y-regions, which opened instead",
                        k,
                        int((split & ~must_split).sum()),
                    )
            try:
                report = validate_refinement(
                    refined,
                    reference=mesh,
                    mandatory_pairs=topo.edges[:, must_split].T,
                    y=solution.n_y,
                    subdivision=3 if args.three else 2,
                    history=history,
                )
            except InvalidMeshError as e:
                # The input passed its checks: a refinement failing its own is a bug here.
                raise OutputCheckFailed(
                    f"the refined mesh of round {k} fails its check: {e}"
                ) from e
            _warn_thin(mesh, refined.mesh, report.min_angle_deg, k)
            stats = {
                "faces": report.faces,
                "vertices": report.vertices,
                "splits": solution.n_splits,
                "y": solution.n_y,
                "objective": _json_number(float(solution.objective)),
                "bound": _json_number(float(solution.bound)),
                "solver": solution.solver,
                "seconds": float(solution.seconds),
                # extras
                "round": k,
                "optimal": bool(solution.optimal),
                "gap": _json_number(float(solution.gap)),
                "scheme": scheme,
                "formulation": "stable" if stable else ("naive" if args.naive else "simple"),
                "c": float(args.c),
                "y_max_aspect": args.y_max_aspect,
                "mandatory": int(split.sum()),
                "input_faces": topo.n_faces,
                "input_vertices": topo.n_vertices,
                "min_angle_deg": report.min_angle_deg,
                "max_angle_deg": report.max_angle_deg,
                "valence_histogram": {str(v): n for v, n in report.valence_histogram.items()},
                "input": str(args.input),
                "output": str(_round_path(out_path, k) if args.rounds > 1 else out_path),
            }
            if stable:
                stats["branch_nodes"] = int(solution.nodes)
                stats["y_regions"] = int(solution.problem.n_regions)
                stats["opened"] = int(solution.opened.sum())
            all_stats.append(stats)
            mesh, history, regions = refined.mesh, refined.history, next_regions
            data = state_cell_data(history, regions)
            if args.rounds > 1:
                path_k = _round_path(out_path, k)
                staged.append(stage_mesh(path_k, refined, cell_data=data))
        staged.append(stage_mesh(args.output, refined, cell_data=data))
        if args.stats_json:
            payload = all_stats if args.rounds > 1 else all_stats[0]
            staged.append(stage_text(args.stats_json, json.dumps(payload, indent=2) + "\n"))
        if args.png:
            from .io import stage_bytes
            from .plot import mesh_png, refined_window, y_faces

            picture = mesh_png(
                refined.mesh,
                shade=y_faces(refined),
                # By default the part that changed: a far field would shrink it to a dot.
                window=args.png_window or refined_window(refined),
                title=f"{Path(args.input).name} refined: {solution.n_y} y, "
                f"{solution.n_splits} splits",
            )
            staged.append(stage_bytes(args.png, picture))
        done: list[Path] = []
        try:
            for s in staged:
                done.append(s.commit())
        except BaseException:
            for path in done:  # all or nothing: do not leave the mesh without its stats
                path.unlink(missing_ok=True)
            raise
    finally:
        for s in staged:  # no-op for committed files; removes leftovers otherwise
            s.discard()
    total = time.perf_counter() - started
    logger.info("done in %.3f s", total)
    if not args.quiet:  # only once everything is written: no statistics for a failed run
        for stats in all_stats:
            if args.rounds > 1:
                print(f"round {stats['round']}")
            _print_stats(stats, stats["output"])
        also = [str(out_path)] if args.rounds > 1 else []
        if Path(out_path).suffix.lower() == ".xdmf":  # meshio puts its data beside it
            also.append(str(Path(out_path).with_suffix(".h5")))
        also += [p for p in (args.stats_json, args.png) if p]
        if also:
            print(f"{'also':<9}  {', '.join(also)}")
    return EXIT_OK


# ---------------------------------------------------------------------------
# run
# ---------------------------------------------------------------------------

_CASE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _available_cases() -> list[str]:
    import pkgutil

    try:
        import cases
    except ImportError:
        return []
    return sorted(
        m.name for m in pkgutil.iter_modules(cases.__path__) if not m.name.startswith("_")
    )


def load_case(name: str, element: str = "Q1", linear_solver: str | None = None):
    """The :class:`~fem_adapt.adapt.Case` ``cases.<name>.make_case(element)``,
    its problem's ``linear_solver`` replaced when one is given."""
    import importlib

    available = _available_cases()
    if not _CASE_NAME.fullmatch(name) or name not in available:
        raise InvalidProblemError(
            f"unknown case {name!r}; available cases: {', '.join(available) or 'none'}"
        )
    module = importlib.import_module(f"cases.{name}")
    make_case = getattr(module, "make_case", None)
    if make_case is None:
        raise InvalidProblemError(f"cases.{name} has no make_case(element) function")
    case = make_case(element)
    if linear_solver is None or getattr(case.problem, "linear_solver", None) == linear_solver:
        return case
    if not hasattr(case.problem, "linear_solver") or not dataclasses.is_dataclass(case.problem):
        raise InvalidProblemError(
            f"cases.{name}'s problem ({type(case.problem).__name__}) has no linear_solver "
            f"field to replace (a dataclass field), so --linear-solver {linear_solver} "
            "cannot apply to it"
        )
    # The problems are frozen dataclasses: replace() runs their own checks again.
    problem = dataclasses.replace(case.problem, linear_solver=linear_solver)
    return dataclasses.replace(case, problem=problem)


def _rate_text(rate: float, form: str) -> str:
    """The fitted rate, or nothing where too few rounds fit one (nan)."""
    return form.format(rate) if math.isfinite(rate) else ""


#: ``run`` options whose default is set after checking what --uniform ignores.
RUN_DEFAULTS = {"theta": 0.5, "marking": "doerfler", "ratio": 2.0, "c": 1.0, "y_faces": "square"}


def _cmd_run(args: argparse.Namespace) -> int:
    if args.uniform and args.refine:
        raise _UsageError(
            f"--uniform splits every edge every round: there is nothing for --{args.refine} "
            "to choose"
        )
    if args.uniform:
        given = [
            flag
            for flag, value in (
                ("--theta", args.theta),
                ("--marking", args.marking),
                ("--ratio", args.ratio),
                ("-c", args.c),
                ("--y-faces", args.y_faces),
                ("--isotropic", args.isotropic or None),
                ("--gap", args.gap or None),
            )
            if value is not None
        ]
        if given:
            raise _UsageError(
                f"--uniform marks and splits every edge, so {', '.join(given)} would do nothing"
            )
    if args.gap and args.refine == "simple":
        raise _UsageError(
            "--gap is the stable refinement's tolerance; --simple solves each round exactly "
            "in one T-join"
        )
    for name, default in RUN_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    if args.y_faces != "square" and args.refine != "simple" and not args.uniform:
        raise _UsageError(
            f"--y-faces {args.y_faces} applies to --simple; the stable refinement (the "
            "default) puts y-configurations into parametric squares only"
        )
    if not args.out.strip():
        raise _UsageError("--out needs a directory name, got an empty one")
    case = load_case(args.case, args.element, args.linear_solver)
    out = Path(args.out)
    # The outermost directory this run creates (out, or a missing parent of it).
    created = None if out.exists() else out
    while created is not None and not created.parent.exists():
        created = created.parent
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InvalidProblemError(f"--out {out}: cannot create the directory: {e}") from None
    try:
        return _run_case(args, case, out)
    except BaseException:
        if created is not None:
            _remove_if_empty(created)  # a run refused before its first round leaves nothing
        raise


def _remove_if_empty(directory: Path) -> None:
    """Remove ``directory`` if it holds no file (empty subdirectories only)."""
    try:
        entries = sorted(directory.rglob("*"), key=lambda q: len(q.parts), reverse=True)
        if any(not q.is_dir() for q in entries):
            return
        for q in entries:
            q.rmdir()
        directory.rmdir()
    except OSError:  # pragma: no cover - best effort, the error being raised matters more
        pass


def _run_case(args: argparse.Namespace, case, out: Path) -> int:
    from .adapt import adapt, convergence_rate, plot_convergence

    max_dofs = args.max_dofs
    if max_dofs is None and args.max_elements is None and args.tol is None:
        # The mesh grows 1.5 to 3 times a round: 20 rounds unbounded outgrow any memory.
        max_dofs = RUN_DEFAULT_DOFS
        if args.rounds is None:  # with --rounds K the user bounded the run already
            logger.warning(
                "no --max-dofs, --max-elements, --tol or --rounds: stopping before %d DOFs",
                max_dofs,
            )
    rounds = 20 if args.rounds is None else args.rounds
    result = adapt(
        case.problem,
        case.mesh,
        estimator=args.estimator,
        marking=args.marking,
        theta=args.theta,
        anisotropic=not args.isotropic,
        ratio=args.ratio,
        uniform=args.uniform,
        c=args.c,
        y_faces=args.y_faces,
        refine=args.refine,
        tol=args.tol,
        rounds=rounds,
        max_elements=args.max_elements,
        max_dofs=max_dofs,
        exact_norm=case.exact_norm,
        out=out,
        resume=args.resume,
        write_meshes=not args.no_meshes,
        mesh_format=args.mesh_format,
        progress=None if not args.quiet else False,
        gap=args.gap,
    )
    mode = "uniform" if args.uniform else f"adaptive, {args.refine or 'stable'}"
    title = f"{case.name}, {args.element}, {mode}"
    plot = plot_convergence(result.rows, out / "convergence.png", title=title)
    if not args.quiet:
        dofs = [r["dofs"] for r in result.rows]
        rate = convergence_rate(dofs, [r["error"] for r in result.rows])
        est_rate = convergence_rate(dofs, [r["estimate"] for r in result.rows])
        last = result.rows[-1]
        rows = [
            ("case", f"{case.name} ({case.description})" if case.description else case.name),
            ("run", f"{args.element}, {mode}, {len(result.rows)} rounds, stop: {result.stop}"),
            ("last round", f"{last['dofs']} DOFs, {last['elements']} elements"),
            ("estimate", f"{last['estimate']:.4g}" + _rate_text(est_rate, " (rate {:.3f})")),
        ]
        if last["error"] is not None:
            rel = last.get("relative_error")
            rows.append(
                (
                    "energy error",
                    f"{last['error']:.4g}"
                    + (f" ({100 * rel:.3g}% relative)" if rel is not None else "")
                    + _rate_text(rate, ", rate {:.3f}"),
                )
            )
        rows += [("history", str(out / "history.csv")), ("plot", str(plot))]
        width = max(len(k) for k, _ in rows)
        for key, value in rows:
            print(f"{key:<{width}}  {value}")
    return EXIT_OK


# ---------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _log_warning(message, category, filename, lineno, file=None, line=None) -> None:
    from .errors import MissingRegionsWarning

    if issubclass(category, MissingRegionsWarning):
        # The library's advice names Python calls; say what it means here.
        n = str(message).split(" ", 1)[0]
        message = (
            f"{n} faces of the input are children of earlier y-configurations, but its "
            "history has no y-regions (it was refined with --simple or --three?): the stable "
            "rules cannot guard them, so they may be split again and their angles shrink"
        )
    logger.warning("%s", _one_line(message))


class OutputCheckFailed(RuntimeError):
    """A refined mesh failed validation: an internal error (exit 1), not bad input."""


class _Terminated(BaseException):  # noqa: N818 - a signal, like KeyboardInterrupt
    """SIGTERM (what ``kill``, ``timeout`` and batch schedulers send)."""


def _on_sigterm(signum, frame) -> None:
    # As an exception, so that staged outputs are discarded on the way out
    # (the default action would leave their hidden .part directories behind).
    raise _Terminated


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line tool.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name; ``sys.argv[1:]`` by default.

    Returns
    -------
    int
        The exit status (see the module docstring): 0, 1 (internal error),
        2 (bad usage or input), 130 (interrupted) or 143 (terminated by SIGTERM).
    """
    parser = build_parser()
    handler: logging.Handler | None = None
    package = logging.getLogger("fem_adapt")
    old_level = package.level
    args = None
    try:
        old_sigterm = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread: leave signals alone
        old_sigterm = None
    try:
        try:
            args = parser.parse_args(argv)
        except SystemExit as e:  # --help, --version
            return int(e.code or 0) if not isinstance(e.code, str) else EXIT_USAGE
        args.verbose = getattr(args, "verbose", 0)
        args.quiet = getattr(args, "quiet", False)
        if args.verbose and args.quiet:  # one before the command, one after it
            raise _UsageError("-v/--verbose and --quiet exclude each other")
        if args.quiet:
            level = logging.ERROR
        else:
            level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(f"{PROG}: %(levelname)s: %(message)s"))
        package.addHandler(handler)
        package.setLevel(level)
        with warnings.catch_warnings():
            # Library warnings as one line each through the log, not Python's
            # "file:line: Category" form with a source line.
            warnings.showwarning = _log_warning
            return args.func(args)
    except _UsageError as e:
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except FemAdaptError as e:
        if getattr(e, "internal", False):  # a stage of `run` failed by a bug
            if args is not None and getattr(args, "verbose", 0):
                logger.exception("internal error")
            print(f"{PROG}: internal error: {_one_line(e)}", file=sys.stderr)
            return EXIT_INTERNAL
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{PROG}: error: interrupted", file=sys.stderr)
        return 130
    except _Terminated:
        print(f"{PROG}: error: terminated", file=sys.stderr)
        return 143
    except Exception as e:
        if args is not None and getattr(args, "verbose", 0):
            logger.exception("internal error")
        print(f"{PROG}: internal error: {type(e).__name__}: {_one_line(e)}", file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        if old_sigterm is not None:
            signal.signal(signal.SIGTERM, old_sigterm)
        if handler is not None:
            package.removeHandler(handler)
        package.setLevel(old_level)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
