"""Adaptive loop benchmark: the stages of each round side by side, 1e4 to 1e6 elements.

Run ``python bench/bench_loop.py`` (``--quick``: up to 1e5 elements). It prints
tables and writes ``bench/RESULTS_loop.md``:

1. **Rounds.** The adaptive Q1 loop on the L-shape (residual estimator, Doerfler
   0.5, anisotropic marking, direct solver), started from a uniform mesh, with
   the wall time of solve, estimate, mark, refinement (split into formulate /
   refinement solve / apply), validation and transfer of every round with at
   least 1e4 elements; the ratio (refinement + transfer) / solve that the issue
   targets at <= 25%; and the time per element of each stage (linear growth
   means a flat column). Once with the stable refinement (the loop's default,
   up to ``--stable-max`` elements) and once with the simple one (y-faces in
   parametric squares). Then the stable loop with Q2 elements (up to
   ``--q2-max``), whose solve costs 4 to 6 times Q1's on a mesh of the same size.
2. **DOFs for 1%.** DOFs that adaptive and uniform Q1 need on the L-shape to
   bring the energy error to 1% of the solution's energy norm: the first round
   at or below 1%, and the crossing interpolated in log-log between the two
   rounds around it.
"""

from __future__ import annotations

import argparse
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from warm import warm_memory  # noqa: E402

from cases.lshape import make_case  # noqa: E402
from fem_adapt import apply_refinement, formulate, quad_topology, solve  # noqa: E402
from fem_adapt.adapt import adapt, square_faces  # noqa: E402
from fem_adapt.topology import share_facets  # noqa: E402
from fem_adapt.transfer import region_candidates, transfer_plan  # noqa: E402

STAGES = ("t_solve", "t_estimate", "t_mark", "t_refine", "t_validate", "t_transfer")


def simple_step(mesh, split, history, previous=None, c: float = 1.0):
    """The simple refinement step as simple_refiner runs it, with its stage times.

    Returns the refined mesh, the transfer's candidate cells (None) and the
    times ``{"formulate", "tjoin", "apply"}``.
    """
    t0 = time.perf_counter()
    # As simple_refiner does: refined meshes skip the input check.
    topo = quad_topology(mesh.p, mesh.t, check=history is None)
    problem = formulate(topo, split, c=c, no_y=~square_faces(history, mesh.t.shape[1]))
    t1 = time.perf_counter()
    solution = solve(problem)
    t2 = time.perf_counter()
    refined = apply_refinement(mesh, solution, history=history)
    t3 = time.perf_counter()
    return refined, None, {"formulate": t1 - t0, "tjoin": t2 - t1, "apply": t3 - t2}


def stable_step(mesh, split, history, previous=None, c: float = 1.0):
    """The stable refinement step as stable_refiner runs it (regions in ``previous``).

    Returns the StableRefinedMesh, the transfer's candidate cells (the other faces
    of each face's y-region, as the loop passes them) and the stage times.
    """
    from fem_adapt.stable import apply_stable, formulate_stable, solve_stable, warm_worker_for

    t0 = time.perf_counter()
    topo = quad_topology(mesh.p, mesh.t, check=history is None)
    regions = getattr(previous, "regions", None)
    # As stable_refiner does: the loop's own histories skip the geometry check.
    problem = formulate_stable(
        topo, split, c=c, history=history, regions=regions, check_history=history is None
    )
    t1 = time.perf_counter()
    solution = solve_stable(problem)
    t2 = time.perf_counter()
    out = apply_stable(mesh, solution, history=history)
    t3 = time.perf_counter()
    warm_worker_for(out.mesh.t.shape[1])  # as stable_refiner does (outside the times)
    candidates = region_candidates(getattr(previous, "regions", None), mesh.t.shape[1])
    return out, candidates, {"formulate": t1 - t0, "tjoin": t2 - t1, "apply": t3 - t2}


class Timed:
    """A refinement step for the loop that records its stage times per round.

    Rounds with ``keep_min`` to ``keep_max`` elements keep their input (mesh,
    split, history, previous) for :func:`replay_table`.
    """

    def __init__(self, step, c: float = 1.0, keep_min: int = 10_000, keep_max: int = 0):
        self.step, self.c = step, c
        self.parts: dict[int, dict[str, float]] = {}
        self.inputs: dict[int, tuple] = {}
        self.keep = (keep_min, keep_max)

    def __call__(self, mesh, split, history, round, previous=None):  # noqa: A002
        if self.keep[0] <= mesh.t.shape[1] <= self.keep[1]:
            self.inputs[round] = (mesh, split, history, previous)
        out, _, self.parts[round] = self.step(mesh, split, history, previous, self.c)
        return out


def run_rounds(refiner, n0: int, max_elements: int, element: str = "Q1"):
    case = make_case(element, n=n0)
    result = adapt(
        case.problem,
        case.mesh,
        rounds=60,
        max_elements=max_elements,
        refine=refiner,
        exact_norm=case.exact_norm,
    )
    return result, case


def rounds_table(result, parts, min_elements: int) -> list[str]:
    head = (
        "| round | elements | DOFs | refined to | solve s | estimate s | mark s | refine s"
        " (formulate + refinement solve + apply) | validate s | transfer s |"
        " (refine + transfer) / solve | (formulate + apply + transfer) / solve |"
        " formulate + apply us/refined elem | transfer us/refined elem | solve us/elem |"
    )
    lines = [head, "|" + "---|" * 15]
    for r in result.rows:
        if r["elements"] < min_elements or r["t_refine"] is None:
            continue
        p = parts.get(r["round"], {})
        m, new = r["elements"], r["refined_elements"]
        ratio = (r["t_refine"] + r["t_transfer"]) / r["t_solve"]
        local = p.get("formulate", 0) + p.get("apply", 0)
        ratio_local = (local + r["t_transfer"]) / r["t_solve"]
        lines.append(
            f"| {r['round']} | {m} | {r['dofs']} | {new} | {r['t_solve']:.2f} | "
            f"{r['t_estimate']:.2f} | {r['t_mark']:.3f} | {r['t_refine']:.2f} "
            f"({p.get('formulate', 0):.2f} + {p.get('tjoin', 0):.2f} + {p.get('apply', 0):.2f})"
            f" | {r['t_validate']:.2f} | {r['t_transfer']:.2f} | {100 * ratio:.0f}% | "
            f"{100 * ratio_local:.0f}% | {1e6 * local / new:.2f} | "
            f"{1e6 * r['t_transfer'] / new:.2f} | {1e6 * r['t_solve'] / m:.1f} |"
        )
    return lines


def _fresh_copy(saved):
    """A copy of ``saved`` as the loop's meshes come: topology built, facets shared."""
    # A fresh mesh each run, as the loop's rounds have: scikit-fem keeps what it
    # computes on a mesh (facets, mappings), and a solve on a mesh solved before
    # had taken 35-40% less time (a review of this bench).
    mesh = type(saved)(
        saved.p.copy(),
        saved.t.copy(),
        _boundaries=saved._boundaries,
        _subdomains=saved._subdomains,
    )
    # The previous round's transfer shared them (timed there).
    share_facets(mesh)
    return mesh


def _refine_and_transfer(step, mesh, split, history, previous, c, fe):
    """One refinement step and the transfer of ``fe`` onto its mesh, as the loop runs
    them; the refined mesh's topology is built outside the times (the loop's
    validation builds it). Returns the refined mesh, the total time and the parts
    (formulate, refinement solve, apply, transfer)."""
    t0 = time.perf_counter()
    out, candidates, times = step(mesh, split, history, previous, c)
    refined = getattr(out, "refined", out)
    t1 = time.perf_counter()
    quad_topology(refined.mesh.p, refined.mesh.t, check=False)
    t2 = time.perf_counter()
    share_facets(refined.mesh)  # as the loop's transfer stage does
    transfer_plan(refined, fe.basis, candidates=candidates).apply(fe.u)
    t3 = time.perf_counter()
    parts = (times["formulate"], times["tjoin"], times["apply"], t3 - t2)
    return refined, t1 - t0 + t3 - t2, parts


def replay_table(
    inputs: dict[int, tuple], c: float = 1.0, repeats: int = 3, stable: bool = False
) -> list[str]:
    """Each kept round again: FE solve, then refinement + transfer, ``repeats`` times.

    The two are interleaved and the minimum of each is kept, so that the noise of
    a shared machine (which moves single timings by a factor of up to two) hits
    both sides alike. ``stable``: the inputs are the stable run's (with the
    previous round's regions) and the refinement is the stable one; the simple
    refinement (Problem 6) of the same mesh and S runs in turn too, for the least
    an exact refinement of that S costs: one minimum T-join, its templates and
    the transfer.
    """
    case = make_case("Q1")
    head = (
        "| round | elements | refined to | solve s (min of runs) | refine + transfer s"
        " (min) | formulate / refinement solve / apply / transfer s | ratio |"
        " refine + transfer us/refined elem |"
    )
    if stable:
        head += (
            " simple, same S: refine + transfer s (min) | simple: ratio |"
            " simple: T-join alone / solve |"
        )
    lines = [head, "|" + "---|" * (11 if stable else 8)]
    step = stable_step if stable else simple_step
    for k, (saved, split, history, previous) in sorted(inputs.items()):
        solves, totals, parts, simple_totals, tjoins = [], [], [], [], []
        for _ in range(repeats):
            mesh = _fresh_copy(saved)
            t0 = time.perf_counter()
            fe = case.problem.solve(mesh)
            solves.append(time.perf_counter() - t0)
            refined, total, part = _refine_and_transfer(step, mesh, split, history, previous, c, fe)
            totals.append(total)
            parts.append(part)
            if stable:
                _, total, part = _refine_and_transfer(
                    simple_step, _fresh_copy(saved), split, history, None, c, fe
                )
                simple_totals.append(total)
                tjoins.append(part[1])
        best = parts[int(np.argmin(totals))]
        new = refined.mesh.t.shape[1]
        solve_s = min(solves)
        line = (
            f"| {k} | {mesh.t.shape[1]} | {new} | {solve_s:.3f} | {min(totals):.3f} | "
            + " / ".join(f"{x:.3f}" for x in best)
            + f" | {100 * min(totals) / solve_s:.0f}% | {1e6 * min(totals) / new:.2f} |"
        )
        if stable:
            line += (
                f" {min(simple_totals):.3f} | {100 * min(simple_totals) / solve_s:.0f}% |"
                f" {100 * min(tjoins) / solve_s:.0f}% |"
            )
        lines.append(line)
        print(lines[-1], flush=True)
    return lines


def dofs_for(result, norm: float, target: float = 0.01) -> tuple[int | None, float | None]:
    dofs = result.column("dofs")
    rel = result.column("error") / norm
    below = np.flatnonzero(rel <= target)
    if below.size == 0:
        return None, None
    i = int(below[0])
    if i == 0:
        return int(dofs[0]), float(dofs[0])
    # Interpolate log(error) linearly in log(DOFs) between rounds i - 1 and i.
    x0, x1 = np.log(dofs[i - 1]), np.log(dofs[i])
    y0, y1 = np.log(rel[i - 1]), np.log(rel[i])
    x = x0 + (np.log(target) - y0) * (x1 - x0) / (y1 - y0)
    return int(dofs[i]), float(np.exp(x))


def one_percent() -> list[str]:
    case = make_case("Q1")
    runs = [
        ("adaptive Q1 (simple)", dict(refine="simple")),
        ("adaptive Q1 (stable)", dict(refine="stable")),
        ("uniform Q1", dict(uniform=True)),
    ]
    lines = [
        "| run | rounds | first round <= 1%: DOFs | interpolated DOFs at 1% | rate |",
        "|---|---|---|---|---|",
    ]
    found = {}
    for name, kw in runs:
        # Uniform Q1 passes 1% between 5e4 and 2e5 DOFs.
        cap = 250_000 if kw.get("uniform") else 60_000
        result = adapt(case.problem, case.mesh, rounds=40, max_dofs=cap, tol=None, **kw)
        first, interp = dofs_for(result, case.exact_norm)
        from fem_adapt.adapt import convergence_rate

        rate = convergence_rate(result.column("dofs"), result.column("error"))
        found[name] = interp
        lines.append(
            f"| {name} | {len(result.rows)} | {first if first else '-'} | "
            f"{f'{interp:.0f}' if interp else 'not reached'} | {rate:.3f} |"
        )
        print(lines[-1], flush=True)
    a, u = found["adaptive Q1 (simple)"], found["uniform Q1"]
    if a and u:
        lines.append("")
        lines.append(f"Uniform Q1 needs {u / a:.0f}x the DOFs of adaptive Q1 (simple) for 1%.")
    s = found["adaptive Q1 (stable)"]
    if s and u:
        lines.append(f"Uniform Q1 needs {u / s:.0f}x the DOFs of adaptive Q1 (stable) for 1%.")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="up to 1e5 elements")
    parser.add_argument("--max-elements", type=float, default=2e6)
    parser.add_argument("--stable-max", type=float, default=1e6, help="stable runs up to this")
    parser.add_argument(
        "--replay-max", type=float, default=1.1e6, help="replay rounds up to this many elements"
    )
    parser.add_argument(
        "--q2-max", type=float, default=5e5, help="the stable Q2 run up to this many elements"
    )
    parser.add_argument("--out", default=str(HERE / "RESULTS_loop.md"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    print(f"warmed the memory in {warm_memory():.1f} s", flush=True)
    max_el = int(1e5 if args.quick else args.max_elements)
    stable_max = int(min(args.stable_max, max_el))

    out = [
        "# Adaptive loop benchmark",
        "",
        f"Machine: {platform.processor() or platform.machine()}, Python "
        f"{platform.python_version()}, numpy {np.__version__}; direct solver: SuperLU "
        "(scipy), symmetric mode, minimum degree on A^T + A after a lexicographic renumbering.",
        "",
        "L-shape, Q1, residual estimator, Doerfler theta = 0.5, anisotropic marking, c = 1,"
        " from a uniform 3 x 8 x 8 mesh; rounds with at least 1e4 elements. `refine` is the"
        " refinement step (formulate + refinement solve + apply templates); validation"
        " (`validate_refinement`) is reported apart.",
        "",
    ]
    simple = Timed(simple_step, keep_max=int(args.replay_max))
    stable = Timed(stable_step, keep_max=stable_max)
    # Q2: the same loop with the case's other element. Its solve costs 4 to 6 times
    # Q1's on the same mesh (4 times the DOFs), while refinement and transfer act
    # on elements, so the share of the solve is what a Q2 study sees.
    q2_intro = [
        "The same loop with Q2 elements (the L-shape case's `--element Q2`): its own"
        " rounds (the Q2 estimator marks other edges), so its meshes differ from the"
        " Q1 run's.",
        "",
    ]
    for name, refiner, cap, element, intro in (
        ("simple refinement (y-configurations in parametric squares)", simple, max_el, "Q1", []),
        ("stable refinement (paper Problem 13)", stable, stable_max, "Q1", []),
        (
            "stable refinement, Q2",
            Timed(stable_step),
            int(min(args.q2_max, max_el)),
            "Q2",
            q2_intro,
        ),
    ):
        print(f"== {name}, up to {cap} elements", flush=True)
        start = time.perf_counter()
        result, _ = run_rounds(refiner, 8, cap, element=element)
        total = time.perf_counter() - start
        table = rounds_table(result, refiner.parts, 10_000)
        print("\n".join(table), flush=True)
        out += [f"## Rounds: {name}", "", *intro, *table, "", f"Total wall time {total:.0f} s.", ""]
    print("== replay: solve vs refinement + transfer, min of 3 interleaved runs", flush=True)
    out += [
        "## Side by side: solve vs refinement + transfer (simple), min of 3 interleaved runs",
        "",
        "Each kept round of the simple run again, on the same mesh and S: the FE solve"
        " (assembly + SuperLU), then formulate + refinement solve + apply + transfer,"
        " three times in turn, each time on a fresh copy of the mesh (as the loop's"
        " rounds are: scikit-fem caches what it computes on a mesh); the minimum of each"
        " side is kept (single timings on this shared machine vary by up to 2x)."
        " Each copy comes as the loop's meshes do: with its topology built and its"
        " facets shared from it (`share_facets`, which the loop runs in the transfer"
        " stage of the round before); the refined mesh's topology is built outside the"
        " times, as the loop's validation builds it, and sharing its facets is part of"
        " the transfer."
        " Validation (`validate_refinement`, on by default in the loop) is not counted;"
        " the loop table above reports it.",
        "",
        *replay_table(simple.inputs),
        "",
    ]
    print("== replay (stable): solve vs stable refinement + transfer", flush=True)
    out += [
        "## Side by side: solve vs refinement + transfer (stable), min of 3 interleaved runs",
        "",
        "The same for the kept rounds of the stable run: formulate_stable (with the"
        " previous round's y-regions), solve_stable, apply_stable, and the transfer with"
        " the opened regions' faces as candidate cells, as the loop runs them."
        " In turn with them, the simple refinement (Problem 6, y-faces in parametric"
        " squares) of the same mesh and S, with its transfer: the least an exact"
        " refinement of that S costs (one minimum T-join, its templates, the"
        " transfer); its T-join alone is the matching library's share.",
        "",
        *replay_table(stable.inputs, stable=True),
        "",
    ]
    print("== DOFs for 1% energy error", flush=True)
    out += ["## DOFs to reach 1% energy error (L-shape, Q1)", "", *one_percent(), ""]
    Path(args.out).write_text("\n".join(out) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
