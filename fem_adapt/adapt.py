"""The adaptive loop: solve, estimate, mark, refine, transfer, and again.

:func:`adapt` drives an FE problem (anything with ``solve(mesh)``, see
:class:`solvers.base.FEProblem`) through rounds of

1. **solve** on the current mesh,
2. **estimate** the error per element (and per reference direction),
3. stop on tolerance or the round limit, else **mark** the edge set S,
4. **refine** (a pluggable step: by default the stable formulation,
   :func:`stable_refiner`, paper Problem 13 with y-penalty ``c``, whose
   y-regions travel from round to round; :func:`simple_refiner` for Problem 6)
   and validate the new mesh,
5. **transfer** the solution to the new mesh through the parent map,
6. stop when the new mesh exceeds the element or DOF budget.

Every round appends one row to ``history.csv`` / ``history.json`` (columns in
:data:`COLUMNS` then :data:`EXTRA_COLUMNS`), writes its mesh and fields to
``round_XXX.vtu`` and its state to ``state/round_XXX.npz``, each atomically
(temporary file, then :func:`os.replace`). ``adapt(..., out=DIR, resume=True)``
continues from the last complete round with identical results.

``mesh_format="xdmf"`` writes ``round_XXX.xdmf`` instead, with the arrays
inline as XML (one self-contained file; h5py must be installed all the same,
since meshio's XDMF writer imports it).
"""

from __future__ import annotations

import csv
import inspect
import io
import json
import logging
import math
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from skfem import MeshQuad1

from .errors import (
    EstimatorWarning,
    FemAdaptError,
    InvalidMeshError,
    InvalidProblemError,
    _check_gap,
    _check_time_limit,
    _preview,
)
from .estimate import ESTIMATORS, Indicators
from .formulation import as_topology, formulate
from .mark import MARKINGS, Marking, mark
from .solve import solve as solve_refinement
from .templates import MeshHistory, RefinedMesh, apply_refinement
from .topology import quad_topology, share_facets
from .transfer import region_candidates, transfer_plan
from .validate import validate_refinement

__all__ = [
    "COLUMNS",
    "EXTRA_COLUMNS",
    "AdaptError",
    "AdaptOptions",
    "AdaptResult",
    "Case",
    "adapt",
    "convergence_rate",
    "plot_convergence",
    "simple_refiner",
    "square_faces",
    "stable_refiner",
]

log = logging.getLogger(__name__)

#: Formats of the per-round mesh files.
MESH_FORMATS: tuple[str, ...] = ("vtu", "xdmf")

COLUMNS: tuple[str, ...] = (
    "round",
    "dofs",
    "elements",
    "estimate",
    "error",
    "marked_edges",
    "splits",
    "y",
    "min_angle_deg",
    "t_solve",
    "t_estimate",
    "t_mark",
    "t_refine",
    "t_transfer",
)
"""History columns CI jobs read; keep names and order. Empty where not applicable
(``error`` without an exact solution; marking and refinement in a round that stops)."""

EXTRA_COLUMNS: tuple[str, ...] = (
    "vertices",
    "marked_elements",
    "refined_elements",
    "relative_error",
    "efficiency",
    "t_error",
    "t_validate",
    "t_write",
    "stop",
)
"""Further columns: ``refined_elements`` the size of the refined mesh (the next
round's ``elements``), ``relative_error = error / exact_norm``, ``efficiency =
estimate / error``, ``t_validate`` the validation of the refined mesh (not in
``t_refine``), ``stop`` names the reason in the last round."""

TIMING_COLUMNS = tuple(c for c in COLUMNS + EXTRA_COLUMNS if c.startswith("t_"))

STAGES = ("solve", "error", "estimate", "mark", "refine", "validate", "transfer", "write", "resume")


class AdaptError(FemAdaptError, RuntimeError):
    """A stage of the adaptive loop failed.

    Attributes
    ----------
    round : int
        The round (0 based) that failed; the rounds before it are complete and
        their outputs are kept.
    stage : str
        One of ``solve``, ``error``, ``estimate``, ``mark``, ``refine``,
        ``validate``, ``transfer``, ``write``, ``resume``.
    internal : bool
        Whether the failure is a bug rather than bad input: a stage raised an
        exception that is no :class:`~fem_adapt.errors.FemAdaptError`, or a
        refined mesh failed its validation (the CLI exits 1 for these, 2 else).
    """

    def __init__(self, message: str, *, round: int, stage: str, internal: bool = False):
        self.round = int(round)
        self.stage = stage
        self.internal = bool(internal)
        super().__init__(f"round {self.round}, stage {stage}: {message}")


# ---------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class AdaptOptions:
    """Everything besides the problem and the stopping rules that fixes the results.

    A resumed run must use the same options; they are stored with the state.
    The fields are :func:`adapt`'s parameters of the same names.

    Attributes
    ----------
    estimator : str
        ``"residual"``, ``"kelly"``, ``"zz"`` or the name of a callable.
    marking : str
        ``"doerfler"``, ``"maximum"`` or ``"all"``.
    theta : float
        Doerfler's bulk fraction, or the fraction of the largest indicator.
    anisotropic : bool
        Split only across the direction that needs it (:func:`~fem_adapt.mark.element_edges`).
    ratio : float
        The anisotropy threshold.
    uniform : bool
        Split every edge every round (the uniform reference).
    c : float
        Penalty per y-configuration.
    y_faces : str
        Where the simple refinement may put a y: ``"square"`` or ``"all"``.
    refine : str
        ``"stable"`` (Problem 13), ``"simple"`` (Problem 6) or a callable's name.
    validate : bool
        Check every refined mesh.
    gap : float
        The stable search's relative optimality tolerance (0: exact).
    """

    estimator: str = "residual"
    marking: str = "doerfler"
    theta: float = 0.5
    anisotropic: bool = True
    ratio: float = 2.0
    uniform: bool = False
    c: float = 1.0
    y_faces: str = "square"
    refine: str = "stable"
    validate: bool = True
    gap: float = 0.0


@dataclass(frozen=True, eq=False)
class Case:
    """A runnable study: a problem, its initial mesh and what is known about it.

    Attributes
    ----------
    name : str
    problem : FEProblem
    mesh : skfem.MeshQuad1
        The initial mesh.
    exact_norm : float, optional
        Energy norm of the exact solution (for relative errors).
    description : str
    """

    name: str
    problem: Any
    mesh: MeshQuad1
    exact_norm: float | None = None
    description: str = ""


@dataclass(frozen=True, eq=False)
class AdaptResult:
    """The outcome of :func:`adapt`.

    Attributes
    ----------
    rows : tuple of dict
        One row per round, keys :data:`COLUMNS` + :data:`EXTRA_COLUMNS`.
    solution : FESolution
        The last solution (on the last solved mesh).
    indicators : Indicators
        Its error indicators.
    history : MeshHistory or None
        Where the last solved mesh's cells lie in the initial mesh.
    stop : str
        ``tolerance``, ``rounds``, ``max_elements`` or ``max_dofs``.
    out : pathlib.Path or None
    """

    rows: tuple[dict, ...]
    solution: Any
    indicators: Indicators
    history: MeshHistory | None
    stop: str
    out: Path | None = None

    @property
    def mesh(self) -> MeshQuad1:
        return self.solution.basis.mesh

    def column(self, name: str) -> np.ndarray:
        """One column as a float array (NaN where empty)."""
        return np.array(
            [np.nan if r.get(name) is None else float(r[name]) for r in self.rows], dtype=float
        )


Refiner = Callable[..., Any]
"""``refine(mesh, split, history, round[, previous=...]) -> RefinedMesh``.

``split`` is the (E,) bool mask of S, ``history`` the :class:`MeshHistory` of
``mesh`` (None in round 0), ``previous`` what the step returned in the round
before (None in round 0; after a resume a RefinedMesh whose ``solution`` is
None). The result is a :class:`RefinedMesh` (``parent`` and ``local`` feed the
transfer) or an object holding one as ``.refined``, such as
:class:`fem_adapt.stable.StableRefinedMesh`; its ``regions`` (y-regions) are
then kept for the next round, saved with the state, and used by the transfer.
"""


def square_faces(history: MeshHistory | None, n_faces: int) -> np.ndarray:
    """Faces that are axis-parallel squares of their original cell's parametric square.

    Every face of an original mesh (``history`` None) is one; so are the
    children of 1-to-4 refinements of squares. Children of y-configurations and
    of 1-to-2 splits are not.

    Returns
    -------
    (M,) bool array
    """
    if history is None:
        return np.ones(n_faces, dtype=bool)
    u, v = history.param  # (4, M) each
    # Corners 0-1 and 2-3 on constant v, 1-2 and 3-0 on constant u, or turned by one.
    tol = 1e-12
    upright = (
        (np.abs(v[0] - v[1]) < tol)
        & (np.abs(v[2] - v[3]) < tol)
        & (np.abs(u[1] - u[2]) < tol)
        & (np.abs(u[3] - u[0]) < tol)
    )
    turned = (
        (np.abs(u[0] - u[1]) < tol)
        & (np.abs(u[2] - u[3]) < tol)
        & (np.abs(v[1] - v[2]) < tol)
        & (np.abs(v[3] - v[0]) < tol)
    )
    width, height = np.ptp(u, axis=0), np.ptp(v, axis=0)
    return (upright | turned) & (np.abs(width - height) <= tol * np.maximum(width, height))


def simple_refiner(
    c: float = 1.0, *, method: str = "auto", scheme: str = "simple", y_faces: str = "square"
) -> Refiner:
    """The simple refinement step: optimal refinement with y-penalty ``c``.

    ``formulate(mesh, split, c=c, scheme=scheme, no_y=...)``, ``solve(problem,
    method)`` and ``apply_refinement(mesh, solution, history=history)``.

    Parameters
    ----------
    c : float
        Penalty of one y-configuration relative to one split.
    method : str
        Refinement solver (:func:`fem_adapt.solve.solve`).
    scheme : {"simple", "three"}
    y_faces : {"square", "all"}
        Where y-configurations may go. ``"square"`` (default) allows them only in
        faces that are squares of their original cell's parametrisation
        (:func:`square_faces`): a y-configuration there has 45 degree corners in
        parameter space, and no face ever gets a y-configuration inside an
        earlier one or in a flat rectangle. ``"all"`` is the plain formulation;
        repeated over rounds it nests y-configurations and the minimum angle
        decays towards zero (on the L-shape, to 2.9e4 DOFs in 13 rounds: 1.25
        degrees, the estimator's efficiency creeping from 2.7 to 3.7, and a Q1
        rate of 0.46 over the later rounds). The stable formulation is meant to
        replace this rule.

    Returns
    -------
    Refiner
        ``refine(mesh, split, history, round, previous=None) -> RefinedMesh``,
        for :func:`adapt`'s ``refine``.

    Raises
    ------
    InvalidProblemError
        An unknown ``y_faces``.
    """
    if y_faces not in ("square", "all"):
        raise InvalidProblemError(f"y_faces must be 'square' or 'all', got {y_faces!r}")

    def refine(mesh, split, history, round, previous=None):  # noqa: A002 (the protocol's name)
        no_y = None if y_faces == "all" else ~square_faces(history, mesh.t.shape[1])
        # A mesh with a history came out of apply_refinement (and the loop's
        # validation): only the user's first mesh needs the full check.
        topo = quad_topology(mesh.p, mesh.t, check=history is None)
        problem = formulate(topo, split, c=c, scheme=scheme, no_y=no_y)
        return apply_refinement(mesh, solve_refinement(problem, method), history=history)

    # The name the loop records with a run's options (a resumed run must match it).
    refine.__name__ = refine.__qualname__ = f"simple_refiner(c={c:g}, y_faces={y_faces})"
    return refine


def stable_refiner(
    c: float = 1.0, *, method: str = "auto", time_limit: float = 60.0, gap: float = 0.0
) -> Refiner:
    """The stable refinement step (paper Problem 13, :func:`fem_adapt.stable.refine_stable`).

    Earlier y-regions are either kept frozen or opened into their parent's
    2 x 2 grid; y-configurations go only into parametric squares. The y-regions
    travel from round to round in the returned
    :class:`~fem_adapt.stable.StableRefinedMesh` (the loop's ``previous``).
    ``method``, ``time_limit`` and ``gap`` (relative optimality tolerance, 0:
    the optimum) are :func:`~fem_adapt.stable.solve_stable`'s, per round; pass
    the step as ``adapt(..., refine=stable_refiner(c, gap=1e-3))``. The step
    trusts the history it is given (the loop's own: the previous round's
    templates made it, or a resume checked it) and skips its geometry check;
    outside the loop, call :func:`~fem_adapt.stable.refine_stable`.

    Parameters
    ----------
    c : float
        Penalty of one y-configuration relative to one split.
    method : {"auto", "tjoin", "milp"}
        The stable solver.
    time_limit : float
        Seconds per round's solve.
    gap : float
        Relative optimality tolerance in [0, 1) (0: the optimum).

    Returns
    -------
    Refiner
        ``refine(mesh, split, history, round, previous=None) ->
        StableRefinedMesh``, for :func:`adapt`'s ``refine``.

    Raises
    ------
    InvalidProblemError
        A ``time_limit`` or ``gap`` out of range.
    """
    from .stable import refine_stable, warm_worker_for

    _check_time_limit(time_limit)
    _check_gap(gap)

    def refine(mesh, split, history, round, previous=None):  # noqa: A002 (the protocol's name)
        regions = getattr(previous, "regions", None)
        # As in simple_refiner: a mesh with a history passed the loop's validation.
        topo = quad_topology(mesh.p, mesh.t, check=history is None)
        out = refine_stable(
            mesh,
            split,
            c=c,
            history=history,
            regions=regions,
            method=method,
            time_limit=time_limit,
            topology=topo,
            gap=gap,
            # The loop's own history: the last round made it, or a resume checked it.
            check_history=history is None,
        )
        if method in ("auto", "tjoin"):
            # The next round refines this mesh: a worker it will use starts now.
            warm_worker_for(out.mesh.t.shape[1])
        return out

    name = f"stable_refiner(c={c:g}" + (f", gap={gap:g})" if gap else ")")
    refine.__name__ = refine.__qualname__ = name  # as simple_refiner's
    return refine


def _core(step):
    """The RefinedMesh of what a refinement step returned."""
    inner = getattr(step, "refined", None)
    return inner if inner is not None else step


# ---------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------


def adapt(
    problem,
    mesh: MeshQuad1,
    *,
    estimator: str | Callable = "residual",
    marking: str = "doerfler",
    theta: float = 0.5,
    anisotropic: bool = True,
    ratio: float = 2.0,
    uniform: bool = False,
    c: float = 1.0,
    y_faces: str = "square",
    refine: Refiner | str | None = None,
    mark_edges: Callable | None = None,
    tol: float | None = None,
    rounds: int = 20,
    max_elements: int | None = None,
    max_dofs: int | None = None,
    exact_norm: float | None = None,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    write_meshes: bool = True,
    mesh_format: str = "vtu",
    validate: bool = True,
    progress: bool | None = None,
    gap: float = 0.0,
) -> AdaptResult:
    """Run the adaptive loop (module docstring) and return its history.

    Parameters
    ----------
    problem : FEProblem
        ``problem.solve(mesh)`` returns a solution with ``basis`` and ``u``;
        ``problem.error(solution)`` (optional) the exact energy error or None.
    mesh : skfem.MeshQuad1
        Initial mesh (ignored when resuming from a saved round).
    estimator : {"residual", "kelly", "zz"} or callable
        ``estimator(solution) -> Indicators``.
    marking : {"doerfler", "maximum", "all"}
    theta : float
        Doerfler fraction or fraction of the maximum.
    anisotropic : bool
        Split only the edges across the direction that needs resolution.
    ratio : float
        Directional indicators within this factor refine both directions.
    uniform : bool
        Split every edge every round (1-to-4 everywhere), for comparison.
    c : float
        y-configuration penalty of the refinement step.
    y_faces : {"square", "all"}
        Where the simple refinement step may put y-configurations
        (see :func:`simple_refiner`); ``"all"`` needs ``refine="simple"`` (or
        None, which then means simple).
    refine : {"stable", "simple"} or callable, optional
        The refinement step: ``"stable"`` (:func:`stable_refiner`, paper Problem
        13: earlier y-regions frozen or opened into regular grids), ``"simple"``
        (:func:`simple_refiner`, Problem 6 with y-configurations in parametric
        squares only), or any :data:`Refiner`. None (default): stable, or simple
        for uniform rounds (which insert no y-configuration) and ``y_faces="all"``.
        On the L-shape the stable step needs 2034 DOFs for 1% energy error
        against 2717; on the elasticity bracket (``cases.bracket``) its estimate
        converges at rate 0.47 against 0.41 (to 2e4 DOFs).
    mark_edges : callable, optional
        ``mark_edges(solution, indicators) -> (E,) bool`` replaces marking (for
        edge thresholds such as :func:`fem_adapt.mark.edges_above`).
    tol : float, optional
        Stop when the estimate is at most ``tol``.
    rounds : int
        Maximum number of rounds (solves).
    max_elements, max_dofs : int, optional
        Never solve a mesh with more elements / DOFs: the round whose refinement
        exceeds them is the last.
    exact_norm : float, optional
        Energy norm of the exact solution, for the ``relative_error`` column.
    out : path, optional
        Output directory (created): ``history.csv``, ``history.json``,
        ``round_XXX.vtu``, ``state/round_XXX.npz``.
    resume : bool
        Continue from the last complete round saved in ``out`` (same problem and
        options; stopping rules may change). Without it, old outputs are replaced.
    write_meshes : bool
        Write ``round_XXX.vtu`` (or ``.xdmf``) files.
    mesh_format : {"vtu", "xdmf"}
        Format of the round meshes; XDMF keeps its arrays inline (XML).
    validate : bool
        Validate every refined mesh (:func:`fem_adapt.validate.validate_refinement`).
    progress : bool, optional
        tqdm progress bar; default: when stderr is a terminal.
    gap : float
        Relative optimality tolerance of the stable refinement step's search
        (:func:`stable_refiner`; 0, the default: the optimum each round).
        With ``refine="stable"`` (or its default) only.

    Returns
    -------
    AdaptResult

    Raises
    ------
    AdaptError
        Naming the round and stage that failed; completed rounds stay on disk.
    """
    _check_loop_arguments(
        rounds=rounds,
        ratio=ratio,
        theta=theta,
        c=c,
        tol=tol,
        max_dofs=max_dofs,
        max_elements=max_elements,
    )
    if mesh_format not in MESH_FORMATS:
        raise InvalidProblemError(f"mesh_format must be one of {MESH_FORMATS}, got {mesh_format!r}")
    if mesh_format == "xdmf" and write_meshes and out is not None:
        try:
            import h5py  # noqa: F401  (meshio's XDMF writer needs it)
        except ImportError:  # pragma: no cover - depends on the environment
            raise InvalidProblemError(
                "mesh_format='xdmf' needs h5py: pip install 'fem-adapt[xdmf]'"
            ) from None
    gap = _check_gap(gap)
    if refine is None:
        refine = _default_refinement(uniform, y_faces)
    if gap and refine != "stable":
        raise InvalidProblemError(
            f"gap={gap:g} is the stable refinement step's tolerance; with refine={refine!r} "
            "pass it to that step (stable_refiner(c, gap=...))"
        )
    refine_fn = _refiner(refine, c, y_faces, uniform, gap)
    options = AdaptOptions(
        estimator=estimator if isinstance(estimator, str) else _name(estimator),
        marking="all" if uniform else marking,
        theta=float(theta),
        anisotropic=bool(anisotropic) and not uniform,
        ratio=float(ratio),
        uniform=bool(uniform),
        c=float(c),
        y_faces=y_faces,
        refine=refine if isinstance(refine, str) else _name(refine),
        validate=bool(validate),
        gap=gap,
    )
    estimate_fn = _estimator(estimator)
    if marking not in MARKINGS:
        raise InvalidProblemError(f"marking must be one of {MARKINGS}, got {marking!r}")
    if tol is not None and estimator in ("kelly", "zz") and getattr(problem, "element", "") == "Q2":
        warnings.warn(
            f"tol={tol:g} is compared against the {estimator!r} estimate, which underestimates "
            "Q2 errors more the finer the mesh (effectivity 0.3 to 0.04 for ZZ on 4 x 4 to "
            "32 x 32 grids): the run may stop early; estimator='residual' is reliable for Q2",
            EstimatorWarning,
            stacklevel=2,
        )
    if not resume:
        _check_input_mesh(mesh, "the first mesh")
        _check_initial_budget(mesh, problem, max_elements, max_dofs)
    outdir = _prepare_out(out, resume)
    if resume and write_meshes and outdir is not None:
        _check_resumed_format(outdir, mesh_format)
    state = _initial_state(mesh, outdir, resume, options, problem)
    if state.round > 0:
        _check_resumed_budget(state, problem, max_elements, max_dofs)
    elif resume:  # nothing was saved: the run starts on the first mesh after all
        _check_input_mesh(mesh, "the first mesh")
        _check_initial_budget(mesh, problem, max_elements, max_dofs)
    rows: list[dict] = list(state.rows)
    if state.round >= rounds:
        raise AdaptError(
            f"the saved run in {outdir} resumes at round {state.round} (rounds 0 to "
            f"{state.round - 1} are complete): ask for more than {state.round} rounds, "
            f"got {rounds}",
            round=state.round,
            stage="resume",
        )
    bar = _progress(progress, rounds, state.round)

    solution = indicators = None
    stop = "rounds"
    # The first mesh's facets from its topology (the input check keeps it), as each
    # round's transfer does for the refined mesh: scikit-fem's own build of them
    # for the first solve would cost 4 to 5 times as much.
    share_facets(state.mesh)
    try:
        for k in range(state.round, rounds):
            row: dict[str, Any] = {"round": k}
            solution = _solve(problem, state.mesh, k, row)
            _exact_error(problem, solution, exact_norm, k, row)
            indicators = _estimate(estimate_fn, solution, k, row)
            stop = _stop_before_refinement(indicators.estimate, k, tol, rounds)
            refined = transferred = marked = None
            if stop is None:
                marked = _mark(solution, indicators, options, mark_edges, k, row)
                refined = _refine(refine_fn, state, marked.edges, k, options, row)
                transferred = _transfer(_core(refined), solution, state.previous, k, row)
                stop = _stop_after_refinement(solution, _core(refined), max_elements, max_dofs)
            row["stop"] = stop
            rows.append(_complete(row))
            _record(
                outdir,
                k,
                state,
                solution,
                indicators,
                marked,
                refined,
                transferred,
                rows,
                options,
                stop,
                mesh_format if write_meshes else None,
                exact=getattr(problem, "exact", None),
            )
            _report(bar, row)
            if stop is not None:
                break
            state = _State(
                round=k + 1,
                mesh=_core(refined).mesh,
                history=_core(refined).history,
                previous=refined,
                transferred=transferred,
                rows=tuple(rows),
            )
        else:
            stop = "rounds"
    finally:
        if bar is not None:
            bar.close()
    return AdaptResult(
        rows=tuple(rows),
        solution=solution,
        indicators=indicators,
        history=state.history,
        stop=stop or "rounds",
        out=outdir,
    )


# ---------------------------------------------------------------------------
# Stages
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _State:
    """What a round starts from: the mesh, how it was made, and the rows so far."""

    round: int
    mesh: MeshQuad1
    history: MeshHistory | None = None
    previous: Any = None  # what the refinement step returned (RefinedMesh or a wrapper)
    transferred: np.ndarray | None = None
    rows: tuple[dict, ...] = ()


def _timed(row: dict, column: str, k: int, stage: str, fn, *args, **kwargs):
    """Run a stage, store its wall time in ``row[column]``, wrap its failures."""
    start = time.perf_counter()
    try:
        result = fn(*args, **kwargs)
    except AdaptError:
        raise
    except FemAdaptError as e:
        # The refinement's own output failing its check is a bug, not bad input.
        raise AdaptError(str(e), round=k, stage=stage, internal=stage == "validate") from e
    except (KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except Exception as e:
        raise AdaptError(f"{type(e).__name__}: {e}", round=k, stage=stage, internal=True) from e
    row[column] = row.get(column, 0.0) + time.perf_counter() - start
    return result


def _solve(problem, mesh: MeshQuad1, k: int, row: dict):
    solution = _timed(row, "t_solve", k, "solve", problem.solve, mesh)
    u = np.asarray(getattr(solution, "u", None))
    basis = getattr(solution, "basis", None)
    if basis is None or u.ndim != 1 or u.shape[0] != basis.N:
        raise AdaptError(
            f"the solver returned no (basis, u) pair of matching size "
            f"(u {u.shape}, basis {getattr(basis, 'N', None)} DOFs)",
            round=k,
            stage="solve",
        )
    bad = ~np.isfinite(u)
    if bad.any():
        raise AdaptError(
            f"the solver returned {int(bad.sum())} non-finite values out of {u.shape[0]} "
            "(diverged or singular system)",
            round=k,
            stage="solve",
        )
    row.update(
        dofs=int(basis.N),
        elements=int(mesh.t.shape[1]),
        vertices=int(mesh.p.shape[1]),
        min_angle_deg=_min_angle_deg(mesh),
    )
    return solution


def _exact_error(problem, solution, exact_norm, k: int, row: dict) -> None:
    error_fn = getattr(problem, "error", None)
    error = None if error_fn is None else _timed(row, "t_error", k, "error", error_fn, solution)
    if error is not None and not math.isfinite(error):
        raise AdaptError(f"the exact error is {error}", round=k, stage="error")
    row["error"] = None if error is None else float(error)
    row["relative_error"] = (
        None if error is None or not exact_norm else float(error) / float(exact_norm)
    )


def _estimate(estimate_fn, solution, k: int, row: dict) -> Indicators:
    indicators = _timed(row, "t_estimate", k, "estimate", estimate_fn, solution)
    m = solution.basis.mesh.t.shape[1]
    if not (hasattr(indicators, "eta") and hasattr(indicators, "directional")):
        raise AdaptError(
            f"the estimator returned {type(indicators).__name__}, expected Indicators "
            f"(eta of shape ({m},) and directional of shape (2, {m}))",
            round=k,
            stage="estimate",
        )
    eta = np.asarray(indicators.eta)
    directional = np.asarray(indicators.directional)
    if eta.shape != (m,):
        raise AdaptError(
            f"the estimator returned {eta.shape} indicators for {m} elements, expected ({m},)",
            round=k,
            stage="estimate",
        )
    if directional.shape != (2, m):
        raise AdaptError(
            f"the estimator returned directional indicators of shape {directional.shape}, "
            f"expected (2, {m})",
            round=k,
            stage="estimate",
        )
    for what, values in (("indicators", eta), ("directional indicators", directional)):
        bad = ~(np.isfinite(values) & (values >= 0))
        if bad.any():
            # The culprits by element (a directional pair is one element's).
            cells = np.flatnonzero(bad.reshape(-1, m).any(axis=0))
            first = values.reshape(-1, m)[:, cells[0]]
            raise AdaptError(
                f"the estimator returned {int(bad.sum())} negative or non-finite {what}, "
                f"at elements {_preview(cells)} (element {cells[0]}: {first.tolist()})",
                round=k,
                stage="estimate",
            )
    row["estimate"] = float(np.sqrt(np.sum(eta**2)))
    error = row.get("error")
    row["efficiency"] = row["estimate"] / error if error else None
    return indicators


def _stop_before_refinement(estimate: float, k: int, tol, rounds: int) -> str | None:
    if tol is not None and estimate <= tol:
        return "tolerance"
    if k + 1 >= rounds:
        return "rounds"
    return None


def _mark(solution, indicators, options: AdaptOptions, mark_edges, k: int, row: dict) -> Marking:
    mesh = solution.basis.mesh

    def run() -> Marking:
        if mark_edges is None:
            return mark(
                mesh,
                indicators,
                strategy=options.marking,
                theta=options.theta,
                anisotropic=options.anisotropic,
                ratio=options.ratio,
            )
        edges = np.asarray(mark_edges(solution, indicators))
        if edges.dtype != bool or edges.shape != (mesh.facets.shape[1],):
            raise AdaptError(
                f"mark_edges must return an ({mesh.facets.shape[1]},) bool mask, got "
                f"{edges.dtype} {edges.shape}",
                round=k,
                stage="mark",
            )
        elements = np.zeros(mesh.t.shape[1], dtype=bool)
        elements[mesh.f2t[0, edges]] = True
        return Marking(elements=elements, edges=edges, direction=np.where(elements, 2, -1))

    marked = _timed(row, "t_mark", k, "mark", run)
    if marked.n_edges == 0:
        raise AdaptError(
            "the marking selected no edge (all indicators zero, or a threshold above every "
            "edge value): nothing to refine; use tol= to stop on a small estimate",
            round=k,
            stage="mark",
        )
    row.update(marked_edges=marked.n_edges, marked_elements=marked.n_elements)
    return marked


def _accepts_previous(fn) -> bool:
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == "previous" or p.kind is p.VAR_KEYWORD for p in params)


def _refine(refine_fn, state: _State, split, k: int, options: AdaptOptions, row: dict):
    mesh = state.mesh
    extra = {"previous": state.previous} if _accepts_previous(refine_fn) else {}
    step = _timed(row, "t_refine", k, "refine", refine_fn, mesh, split, state.history, k, **extra)
    refined = _core(step)
    if not hasattr(refined, "mesh") or not hasattr(refined, "parent"):
        raise AdaptError(
            f"the refinement step returned {type(step).__name__}, expected a RefinedMesh",
            round=k,
            stage="refine",
        )
    if options.validate:
        _timed(
            row,
            "t_validate",
            k,
            "validate",
            validate_refinement,
            refined,
            reference=mesh,
            mandatory_pairs=mesh.facets[:, split].T,
        )
    row["refined_elements"] = int(refined.mesh.t.shape[1])
    sol = getattr(refined, "solution", None)
    row["splits"] = int(sol.n_splits) if sol is not None else None
    row["y"] = int(sol.n_y) if sol is not None else int(getattr(refined, "n_y_regions", 0))
    return step


def _transfer(refined: RefinedMesh, solution, previous, k: int, row: dict) -> np.ndarray:
    def run():
        # The refined mesh's facets from its topology (kept from the validation, or
        # built here): scikit-fem would build them with np.unique, at 4 to 5 times
        # the cost, for this Q2 transfer's DOFs or for the next solve.
        share_facets(refined.mesh)
        # Children of opened y-regions may lie in any face of their region.
        candidates = region_candidates(
            getattr(previous, "regions", None), solution.basis.mesh.t.shape[1]
        )
        plan = transfer_plan(refined, solution.basis, candidates=candidates)
        return plan.apply(solution.u)

    return _timed(row, "t_transfer", k, "transfer", run)


def _stop_after_refinement(solution, refined, max_elements, max_dofs) -> str | None:
    new = refined.mesh
    if max_elements is not None and new.t.shape[1] > max_elements:
        return "max_elements"
    if max_dofs is not None and _n_dofs(solution.basis.elem, new) > max_dofs:
        return "max_dofs"
    return None


def _check_loop_arguments(*, rounds, ratio, theta, c, tol, max_dofs, max_elements) -> None:
    """All of adapt's numbers checked before anything is solved or written (the
    stages would otherwise fail only in round 0, or never: a budget of 0)."""

    def number(name, value, ok, expected):
        try:
            good = ok(float(value))
        except (TypeError, ValueError):
            good = False
        if not good:
            raise InvalidProblemError(f"{name} must be {expected}, got {value!r}")

    if isinstance(rounds, bool) or not isinstance(rounds, (int, np.integer)) or rounds < 1:
        raise InvalidProblemError(f"rounds must be an integer >= 1, got {rounds!r}")
    number("ratio", ratio, lambda v: v >= 1, "a number >= 1")
    number("theta", theta, lambda v: 0 < v <= 1, "in (0, 1]")
    if np.ndim(c) == 0:
        number("c", c, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")
    if tol is not None:
        number("tol", tol, lambda v: math.isfinite(v) and v > 0, "a finite number > 0")
    for name, value in (("max_dofs", max_dofs), ("max_elements", max_elements)):
        # A whole float such as 1e6 is a count too (budgets are often written so).
        whole = isinstance(value, (int, np.integer)) or (
            isinstance(value, (float, np.floating)) and math.isfinite(value) and value == int(value)
        )
        if value is not None and (isinstance(value, bool) or not whole or value < 1):
            raise InvalidProblemError(f"{name} must be an integer >= 1, got {value!r}")


def _over_budget(mesh, problem, max_elements, max_dofs) -> tuple[int, str, str, Any] | None:
    """``(n, "elements" or "DOFs", budget name, budget)`` of the first budget ``mesh``
    exceeds, or None (DOFs only for problems that name their element)."""
    if max_elements is not None and mesh.t.shape[1] > max_elements:
        return mesh.t.shape[1], "elements", "max_elements", max_elements
    element = getattr(problem, "skfem_element", None)
    if max_dofs is not None and callable(element):
        n = _n_dofs(element(), mesh)
        if n > max_dofs:
            return n, "DOFs", "max_dofs", max_dofs
    return None


def _check_input_mesh(mesh, what: str) -> None:
    """Refuse a mesh the refinement cannot take (as :func:`fem_adapt.io.read_mesh`
    does): later, its faults would surface as a refined mesh failing its check,
    which the loop reports as a bug (``AdaptError.internal``)."""
    try:
        as_topology(mesh)  # the cells' checks, and no hanging vertex
    except (InvalidMeshError, InvalidProblemError) as e:
        raise InvalidMeshError(f"{what}: {e}") from None


def _check_saved_history(mesh, history) -> None:
    """Refuse a saved history that does not map onto its mesh's corners."""
    from .stable.formulation import HISTORY_RTOL, _history_mismatch

    if history.n_faces != mesh.t.shape[1]:
        raise InvalidMeshError(
            f"the saved history describes {history.n_faces} cells, its mesh has {mesh.t.shape[1]}"
        )
    far, worst = _history_mismatch(mesh.p, mesh.t, history, rtol=HISTORY_RTOL)
    if far.size:
        raise InvalidMeshError(
            f"the saved history does not describe its mesh: cells {_preview(far)} map to "
            f"points up to {worst:.3g} away from their corners"
        )


def _check_initial_budget(mesh, problem, max_elements, max_dofs) -> None:
    """The first mesh over the budget: refused, since solving it would break the
    budget's promise (a run never solves more than it allows)."""
    over = _over_budget(mesh, problem, max_elements, max_dofs)
    if over is not None:
        n, what, name, limit = over
        raise InvalidProblemError(
            f"the initial mesh has {n} {what}, over {name}={limit:g}: nothing can be "
            "solved within the budget"
        )


def _check_resumed_budget(state: _State, problem, max_elements, max_dofs) -> None:
    """A saved next mesh over this run's budget: an error, not a solve past it (a
    run that is not resumed stops before solving such a mesh)."""
    over = _over_budget(state.mesh, problem, max_elements, max_dofs)
    if over is not None:
        n, what, name, limit = over
        raise AdaptError(
            f"the saved run continues with {n} {what}, over {name}={limit}: "
            "nothing to resume within this budget",
            round=state.round,
            stage="resume",
        )


def _n_dofs(element, mesh: MeshQuad1) -> int:
    """DOFs of ``element`` on ``mesh`` without building a basis."""
    scalar = getattr(element, "elem", element)
    dim = 2 if scalar is not element else 1
    n = (
        scalar.nodal_dofs * mesh.p.shape[1]
        + scalar.facet_dofs * mesh.facets.shape[1]
        + scalar.interior_dofs * mesh.t.shape[1]
    )
    return int(dim * n)


def _complete(row: dict) -> dict:
    """Row with every column present (None where not applicable), timings rounded."""
    out = {c: row.get(c) for c in COLUMNS + EXTRA_COLUMNS}
    for c in TIMING_COLUMNS:
        if out[c] is None and c in ("t_solve", "t_estimate"):
            out[c] = 0.0
    return out


def _report(bar, row: dict) -> None:
    err = row.get("error")
    log.info(
        "round %d: %d dofs, %d elements, estimate %.4g, error %s, |S| %s, splits %s, y %s, "
        "min angle %.3g deg, solve %.3g s, estimate %.3g s, refine %s s",
        row["round"],
        row["dofs"],
        row["elements"],
        row["estimate"],
        "-" if err is None else f"{err:.4g}",
        row.get("marked_edges"),
        row.get("splits"),
        row.get("y"),
        row["min_angle_deg"],
        row["t_solve"],
        row["t_estimate"],
        "-" if row.get("t_refine") is None else f"{row['t_refine']:.3g}",
    )
    if bar is not None:
        post = {"dofs": row["dofs"], "est": f"{row['estimate']:.3g}"}
        if err is not None:
            post["err"] = f"{err:.3g}"
        bar.set_postfix(post, refresh=False)
        bar.update(1)


def _progress(progress: bool | None, rounds: int, start: int):
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=rounds, initial=start, desc="adapt", unit="round", file=sys.stderr)


def _default_refinement(uniform: bool, y_faces: str) -> str:
    # Uniform rounds split every edge: no y-configuration, nothing to keep stable;
    # y-configurations outside parametric squares are the simple formulation's.
    return "simple" if uniform or y_faces != "square" else "stable"


def _refiner(refine, c: float, y_faces: str, uniform: bool = False, gap: float = 0.0) -> Refiner:
    """The step for ``refine`` ("simple", "stable" or a callable; None resolved by
    the caller through :func:`_default_refinement`)."""
    if uniform and refine == "stable":
        raise InvalidProblemError(
            "uniform=True splits every edge every round: there is nothing for the stable "
            "refinement to choose (leave refine unset)"
        )
    if refine == "simple":
        return simple_refiner(c, y_faces=y_faces)
    if refine == "stable":
        if y_faces != "square":
            raise InvalidProblemError(
                f"y_faces={y_faces!r} applies to refine='simple'; the stable refinement puts "
                "y-configurations into parametric squares only"
            )
        return stable_refiner(c, gap=gap)
    if callable(refine):
        return refine
    raise InvalidProblemError(f"refine must be 'simple', 'stable' or a callable, got {refine!r}")


def _estimator(estimator) -> Callable:
    if callable(estimator):
        return estimator
    if estimator not in ESTIMATORS:  # before any round: an input error, not a round's
        raise InvalidProblemError(
            f"estimator must be one of {sorted(ESTIMATORS)} or a callable, got {estimator!r}"
        )
    return ESTIMATORS[estimator]


def _name(fn) -> str:
    return getattr(fn, "__qualname__", None) or getattr(fn, "__name__", type(fn).__name__)


def _min_angle_deg(mesh: MeshQuad1) -> float:
    from .validate import _corner_angles

    return float(np.degrees(_corner_angles(mesh.p, mesh.t).min()))


# ---------------------------------------------------------------------------
# Output and state
# ---------------------------------------------------------------------------


def _prepare_out(out, resume: bool) -> Path | None:
    if out is None:
        if resume:
            raise AdaptError("resume=True needs out=", round=0, stage="resume")
        return None
    outdir = Path(out)
    if outdir.exists() and not outdir.is_dir():
        raise InvalidProblemError(f"out={outdir} is a file: expected a directory for the rounds")
    try:
        (outdir / "state").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise AdaptError(f"cannot create {outdir}: {e}", round=0, stage="write") from e
    if not resume:
        # A fresh run must not leave rounds of an older, longer run behind.
        older = [
            *outdir.glob("round_[0-9][0-9][0-9]*.vtu"),
            *outdir.glob("round_[0-9][0-9][0-9]*.xdmf"),
            *(outdir / "state").glob("round_*.npz"),
        ]
        if older:
            log.warning(
                "%s holds an earlier run (%d round files): starting afresh replaces it "
                "(resume=True, or --resume, continues it)",
                outdir,
                len(older),
            )
        for old in older:
            old.unlink(missing_ok=True)
    return outdir


def _check_resumed_format(outdir: Path, mesh_format: str) -> None:
    """A resumed run writes its rounds in the saved run's format: another one
    would leave some rounds in each (round_007.vtu beside round_007.xdmf)."""
    saved = sorted((outdir / "state").glob("round_[0-9][0-9][0-9].npz"))
    for other in MESH_FORMATS:
        if other != mesh_format and any(outdir.glob(f"round_[0-9][0-9][0-9]*.{other}")):
            raise AdaptError(
                f"{outdir} holds the saved run's meshes as .{other}: resume with "
                f"mesh_format={other!r} (--mesh-format {other}), not {mesh_format!r}",
                round=_round_of(saved[-1]) if saved else 0,
                stage="resume",
            )


def _umask_mode() -> int:
    """The mode ``open`` gives new files (mkstemp's are owner-only)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _atomic_write(path: Path, write: Callable[[Any], None], mode: str = "wb") -> None:
    """Write through ``write(file)`` into a temporary file, then rename it over ``path``."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        os.fchmod(fd, _umask_mode())
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _atomic_write_path(path: Path, write: Callable[[str], None]) -> None:
    """Like :func:`_atomic_write` for writers that want a file name (meshio)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, _umask_mode())
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, np.generic):
        return v.item()
    return v


#: The problems' own default (``solvers.base.linear_solve``), which states omit.
_DEFAULT_LINEAR_SOLVER = "direct"


def _options_json(options: AdaptOptions, problem) -> str:
    fields = asdict(options)
    if fields["gap"] == 0:
        del fields["gap"]  # as the states written before the option was there say it
    doc = {
        "options": fields,
        "problem": type(problem).__name__,
        "element": getattr(problem, "element", None),
    }
    # Another linear solver gives other round-off, so other marks where
    # indicators tie; the default is left out, as in the states written before.
    linear_solver = getattr(problem, "linear_solver", _DEFAULT_LINEAR_SOLVER)
    if linear_solver != _DEFAULT_LINEAR_SOLVER:
        doc["linear_solver"] = linear_solver
    return json.dumps(doc, sort_keys=True)


def _option_differences(saved: str, wanted: str) -> str:
    """``key: saved X, this run Y`` for every option that differs."""
    try:
        a, b = json.loads(saved), json.loads(wanted)
    except ValueError:
        return f"saved {saved}, this run {wanted}"

    def flat(doc: dict) -> dict:
        # An option a state does not name has its default (it was written without it).
        options = {**asdict(AdaptOptions()), **doc.get("options", {})}
        rest = {"linear_solver": _DEFAULT_LINEAR_SOLVER, **doc}
        return {**options, **{k: v for k, v in rest.items() if k != "options"}}

    flat_a, flat_b = flat(a), flat(b)
    keys = sorted(set(flat_a) | set(flat_b))
    return "; ".join(
        f"{k}: saved {flat_a.get(k)!r}, this run {flat_b.get(k)!r}"
        for k in keys
        if flat_a.get(k) != flat_b.get(k)
    )


def _record(
    outdir: Path | None,
    k: int,
    state: _State,
    solution,
    indicators: Indicators,
    marked: Marking | None,
    refined: RefinedMesh | None,
    transferred: np.ndarray | None,
    rows: list[dict],
    options: AdaptOptions,
    stop: str | None,
    mesh_format: str | None,
    exact=None,
) -> None:
    """Write the round's mesh, state and history; the state file marks the round complete."""
    if outdir is None:
        return
    row = rows[-1]
    start = time.perf_counter()
    try:
        if mesh_format is not None:
            _write_round_mesh(
                outdir / f"round_{k:03d}.{mesh_format}", state, solution, indicators, marked, exact
            )
        row["t_write"] = time.perf_counter() - start
        _write_state(
            outdir / "state" / f"round_{k:03d}.npz",
            k,
            refined,
            transferred,
            rows,
            options,
            stop,
            solution.problem,
        )
        _write_history(outdir, rows, options, stop)
    except OSError as e:
        raise AdaptError(f"cannot write outputs to {outdir}: {e}", round=k, stage="write") from e


def _vertex_values(basis, u: np.ndarray) -> np.ndarray:
    """Values at mesh vertices, ``(N,)`` or ``(N, 3)`` (vectors padded for VTU)."""
    nodal = np.asarray(basis.nodal_dofs)  # (dim, N)
    if nodal.shape[0] == 1:
        return np.asarray(u)[nodal[0]]
    vals = np.asarray(u)[nodal].T
    return np.column_stack([vals, np.zeros(vals.shape[0])])


def _xdmf_safe(a: np.ndarray) -> np.ndarray:
    # meshio's XDMF writer knows no 8- or 16-bit integers.
    if a.dtype.kind in "iub" and a.dtype.itemsize < 4:
        return a.astype(np.int32)
    return a


def _write_round_mesh(path: Path, state: _State, solution, indicators, marked, exact) -> None:
    import meshio

    mesh = solution.basis.mesh
    basis = solution.basis
    point_data = {"u": _vertex_values(basis, solution.u)}
    if state.transferred is not None:
        point_data["u_transferred"] = _vertex_values(basis, state.transferred)
    if exact is not None:
        try:
            value = np.asarray(exact(mesh.p[0], mesh.p[1]), dtype=float)
            point_data["u_exact"] = (
                value if value.ndim == 1 else np.column_stack([value.T, np.zeros(value.shape[1])])
            )
        except Exception:  # a display aid only: never fail a round on it
            log.debug("exact solution not written", exc_info=True)
    cell_data = {
        "eta": indicators.eta,
        "eta_dir0": indicators.directional[0],
        "eta_dir1": indicators.directional[1],
    }
    if marked is not None:
        cell_data["marked"] = marked.elements.astype(np.int8)
        cell_data["direction"] = np.asarray(marked.direction, dtype=np.int8)
    prev = _core(state.previous) if state.previous is not None else None
    if prev is not None:
        for name in ("parent", "template", "y_region"):
            cell_data[name] = np.asarray(getattr(prev, name))
    points = np.column_stack([mesh.p.T, np.zeros(mesh.p.shape[1])])
    mio = meshio.Mesh(
        points,
        [("quad", mesh.t.T.astype(np.int64))],
        point_data=point_data,
        cell_data={k: [_xdmf_safe(np.asarray(v))] for k, v in cell_data.items()},
    )
    # meshio picks the format from the file name; the temporary name hides it.
    if path.suffix == ".xdmf":
        # Inline XML data: one self-contained file (meshio's writer imports h5py
        # all the same, hence the check in adapt).
        _atomic_write_path(
            path, lambda name: meshio.write(name, mio, file_format="xdmf", data_format="XML")
        )
    else:
        _atomic_write_path(path, lambda name: meshio.write(name, mio, file_format="vtu"))


def _named_sets(prefix: str, named: Mapping | None) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    names = list((named or {}).keys())
    out[f"{prefix}_names"] = np.array(json.dumps([str(n) for n in names]))
    for i, name in enumerate(names):
        out[f"{prefix}_{i}"] = np.asarray(named[name], dtype=np.int64)
    return out


def _read_sets(data, prefix: str) -> dict[str, np.ndarray] | None:
    names = json.loads(str(data[f"{prefix}_names"]))
    if not names:
        return None
    return {name: data[f"{prefix}_{i}"] for i, name in enumerate(names)}


def _write_state(path, k, refined, transferred, rows, options, stop, problem) -> None:
    arrays: dict[str, np.ndarray] = {
        "round": np.array(k),
        "final": np.array(stop is not None),
        "rows": np.array(json.dumps([{c: _json_value(v) for c, v in r.items()} for r in rows])),
        "options": np.array(_options_json(options, problem)),
    }
    if stop is None:
        regions = getattr(refined, "regions", None)
        refined = _core(refined)
        new = refined.mesh
        arrays.update(p=new.p, t=new.t)
        arrays.update(_named_sets("boundary", new.boundaries))
        arrays.update(_named_sets("subdomain", new.subdomains))
        h = refined.history
        arrays.update(origin=h.origin, param=h.param, origin_corners=h.origin_corners)
        for name in ("parent", "template", "y_region", "local"):
            arrays[f"refined_{name}"] = np.asarray(getattr(refined, name))
        arrays["transferred"] = np.asarray(transferred)
        if regions is not None:
            arrays["regions_faces"] = np.asarray(regions.faces)
            arrays["regions_vertices"] = np.asarray(regions.vertices)
    _atomic_write(path, lambda f: np.savez(f, **arrays))


def _write_history(outdir: Path, rows: list[dict], options: AdaptOptions, stop) -> None:
    columns = COLUMNS + EXTRA_COLUMNS
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in rows:
        writer.writerow(["" if r.get(c) is None else _csv_value(r[c]) for c in columns])
    text = buf.getvalue()
    _atomic_write(outdir / "history.csv", lambda f: f.write(text), mode="w")
    doc = {
        "columns": list(columns),
        "rows": [{c: _json_value(r.get(c)) for c in columns} for r in rows],
        "options": asdict(options),
        "stop": stop,
    }
    text_json = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    _atomic_write(outdir / "history.json", lambda f: f.write(text_json), mode="w")


def _csv_value(v) -> str:
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _initial_state(mesh, outdir, resume: bool, options: AdaptOptions, problem) -> _State:
    if not resume:
        return _State(round=0, mesh=mesh)
    files = sorted((outdir / "state").glob("round_[0-9][0-9][0-9].npz"))
    wanted = _options_json(options, problem)
    # The last round that refined: a round that stopped is recomputed, since the
    # new stopping rules may let it continue.
    unreadable = []
    for path in reversed(files):
        try:
            with np.load(path, allow_pickle=False) as data:
                if bool(data["final"]):
                    continue
                if str(data["options"]) != wanted:
                    raise AdaptError(
                        f"{path} was written with other options: "
                        f"{_option_differences(str(data['options']), wanted)}",
                        round=int(data["round"]),
                        stage="resume",
                    )
                return _load_state(data)
        except AdaptError:
            raise
        except Exception as e:  # noqa: BLE001 - any damage: the round before may do
            # Rounds are written atomically, so only outside damage gets here; the
            # round before is as good a start (this one is computed again).
            reason = str(e)
            if "allow_pickle" in reason:  # np.load took it for a pickle: no npz archive
                with open(path, "rb") as f:
                    is_zip = f.read(4) == b"PK\x03\x04"
                reason = "it holds Python objects" if is_zip else "it is no npz archive"
            log.warning("resume: cannot read %s (%s): trying the round before", path, reason)
            unreadable.append(path)
    if unreadable and len(unreadable) == len(files):
        raise AdaptError(
            f"cannot read any saved round in {outdir / 'state'} (the last, {unreadable[0]}, and "
            f"{len(unreadable) - 1} before it): resume without them or start afresh",
            round=_round_of(unreadable[0]),
            stage="resume",
        )
    log.warning(
        "resume: nothing to resume in %s (no complete refined round): starting from round 0", outdir
    )
    return _State(round=0, mesh=mesh)


def _round_of(path: Path) -> int:
    """The round of a state file ``round_007.npz``."""
    return int(path.stem.split("_")[-1])


def _load_state(data) -> _State:
    k = int(data["round"])
    mesh = MeshQuad1(
        np.array(data["p"]),
        np.array(data["t"]),
        _boundaries=_read_sets(data, "boundary"),
        _subdomains=_read_sets(data, "subdomain"),
    )
    history = MeshHistory(
        origin=np.array(data["origin"]),
        param=np.array(data["param"]),
        origin_corners=np.array(data["origin_corners"]),
    )
    # A damaged file (the rounds are written atomically) is refused here, so that
    # the round before is taken instead; the refiners skip these checks for meshes
    # with a history.
    _check_input_mesh(mesh, "the saved mesh")
    _check_saved_history(mesh, history)
    previous = RefinedMesh(
        mesh=mesh,
        parent=np.array(data["refined_parent"]),
        history=history,
        template=np.array(data["refined_template"]),
        y_region=np.array(data["refined_y_region"]),
        solution=None,  # not stored: the refinement problem is not needed to go on
        local=np.array(data["refined_local"]),
    )
    if "regions_faces" in data:
        from .stable import StableRefinedMesh, YRegions

        regions = YRegions(
            faces=np.array(data["regions_faces"]), vertices=np.array(data["regions_vertices"])
        )
        previous = StableRefinedMesh(refined=previous, regions=regions)
    rows = tuple(json.loads(str(data["rows"])))
    log.info("resume: continuing after round %d", k)
    return _State(
        round=k + 1,
        mesh=mesh,
        history=history,
        previous=previous,
        transferred=np.array(data["transferred"]),
        rows=rows,
    )


# ---------------------------------------------------------------------------
# Convergence
# ---------------------------------------------------------------------------


def convergence_rate(dofs, values, *, skip: int = 1) -> float:
    """Fitted rate ``r`` of ``values ~ C dofs^(-r)`` (least squares in log-log).

    The first ``skip`` rounds (pre-asymptotic on a coarse initial mesh) and empty
    values are left out.
    """
    d = np.asarray(dofs, dtype=float)[skip:]
    v = np.asarray([np.nan if x is None else x for x in values], dtype=float)[skip:]
    ok = np.isfinite(v) & (v > 0) & np.isfinite(d) & (d > 0)
    if ok.sum() < 2:
        return float("nan")
    slope = np.polyfit(np.log(d[ok]), np.log(v[ok]), 1)[0]
    return float(-slope)


def plot_convergence(rows, path, *, title: str = "", skip: int = 1, extra=None) -> Path:
    """Energy error (and estimate) against DOFs, log-log, with fitted rates, as PNG.

    ``extra`` is an optional list of ``(label, rows)`` runs drawn in the same axes.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for label, runs in [("", rows), *(extra or [])]:
        dofs = [r["dofs"] for r in runs]
        for column, style in (("error", "o-"), ("estimate", "s--")):
            values = [r.get(column) for r in runs]
            if all(v is None for v in values):
                continue
            rate = convergence_rate(dofs, values, skip=skip)
            name = f"{label} {column}".strip()
            ax.loglog(
                dofs,
                [np.nan if v is None else v for v in values],
                style,
                label=f"{name} (rate {rate:.3f})" if math.isfinite(rate) else name,
                markersize=4,
            )
    ax.set_xlabel("DOFs")
    ax.set_ylabel("energy error / estimate")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    _atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)
    return path
