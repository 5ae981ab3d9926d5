"""Linear-solver benchmark: SuperLU against MKL PARDISO on the adaptive loop's systems.

Run ``python bench/bench_linear.py`` (``--quick`` stops at 1e5 DOFs). The
adaptive L-shape loop (stable refinement, Doerfler 0.5, anisotropic marks) runs
with Q1 and with Q2 elements; on every round from 1e4 DOFs, the condensed
Poisson system is solved by ``linear_solve(..., "direct")`` (SuperLU, the
default) and by ``linear_solve(..., "pardiso")`` in turn, twice, and the minimum
of each is kept (single timings on this shared VM vary by up to 2x). Both
solutions are compared. Writes ``bench/RESULTS_linear.md``.

PARDISO needs pypardiso (``pip install 'fem-adapt[pardiso]'``); without it the
script says so and writes nothing.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # for cases/
sys.path.insert(0, str(Path(__file__).resolve().parent))  # for warm

from warm import warm_memory

from solvers.base import linear_solve

HERE = Path(__file__).parent
MIN_DOFS = 10_000


def collect_systems(element: str, max_dofs: int) -> list[tuple[int, int, tuple]]:
    """``(round, elements, (a, b, points))`` of the loop's condensed systems."""
    import solvers.base
    from cases.lshape import make_case
    from fem_adapt.adapt import adapt

    systems = []
    real = solvers.base.linear_solve
    calls = [0]  # the loop solves once a round, so a call's index is its round

    def recording(a, b, method="direct", *, points=None):
        if a.shape[0] >= MIN_DOFS:
            systems.append((calls[0], (a, b, points)))
        calls[0] += 1
        return real(a, b, method, points=points)

    case = make_case(element, n=8 if element == "Q1" else 4)
    solvers.base.linear_solve = recording
    try:
        result = adapt(case.problem, case.mesh, rounds=60, max_dofs=max_dofs, validate=False)
    finally:
        solvers.base.linear_solve = real
    if calls[0] != len(result.rows):  # pragma: no cover - the loop's protocol changed
        raise RuntimeError(f"{calls[0]} linear solves in {len(result.rows)} rounds")
    return [(k, int(result.rows[k]["elements"]), system) for k, system in systems]


def measure(systems, repeats: int = 2) -> list[dict]:
    rows = []
    for k, elements, (a, b, points) in systems:
        times = {"direct": [], "pardiso": []}
        solutions = {}
        for _ in range(repeats):
            for method in times:  # in turn, so that a slow moment hits both
                start = time.perf_counter()
                solutions[method] = linear_solve(a, b, method, points=points)
                times[method].append(time.perf_counter() - start)
        x, y = solutions["direct"], solutions["pardiso"]
        rows.append(
            {
                "round": k,
                "elements": elements,
                "dofs": a.shape[0],
                "nnz": a.nnz,
                "superlu": min(times["direct"]),
                "pardiso": min(times["pardiso"]),
                "difference": float(np.abs(x - y).max() / np.abs(x).max()),
            }
        )
        r = rows[-1]
        print(
            f"  round {k}: {r['dofs']} DOFs, SuperLU {r['superlu']:.3f} s, "
            f"PARDISO {r['pardiso']:.3f} s ({r['superlu'] / r['pardiso']:.2f}x)",
            flush=True,
        )
    return rows


def table(title: str, rows: list[dict]) -> list[str]:
    lines = [
        f"## {title}",
        "",
        "| round | elements | DOFs | nonzeros | SuperLU s | PARDISO s | SuperLU / PARDISO "
        "| max difference / max value |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['round']} | {r['elements']} | {r['dofs']} | {r['nnz']} | "
            f"{r['superlu']:.3f} | {r['pardiso']:.3f} | {r['superlu'] / r['pardiso']:.2f} | "
            f"{r['difference']:.1e} |"
        )
    return [*lines, ""]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="stop at 1e5 DOFs")
    ap.add_argument("--max-dofs", type=int, default=1_000_000)
    ap.add_argument("--out", type=Path, default=HERE / "RESULTS_linear.md")
    args = ap.parse_args(argv)
    try:
        import pypardiso  # noqa: F401
    except ImportError:
        print("bench_linear needs pypardiso: pip install 'fem-adapt[pardiso]'")
        return 1
    max_dofs = 100_000 if args.quick else args.max_dofs
    warm_memory()
    started = time.perf_counter()
    sections = []
    for element in ("Q1", "Q2"):
        print(f"{element}: collecting the loop's systems up to {max_dofs} DOFs", flush=True)
        rows = measure(collect_systems(element, max_dofs))
        sections += table(f"L-shape, {element}, stable adaptive rounds", rows)
    threads = os.environ.get("OMP_NUM_THREADS") or os.environ.get("MKL_NUM_THREADS") or "all"
    head = [
        "# Linear solvers on the adaptive loop's systems",
        "",
        f"`python bench/bench_linear.py` on {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}. SuperLU: scipy's, "
        "symmetric mode, minimum degree on A^T + A after a lexicographic renumbering "
        '(`linear_solver="direct"`, the default). PARDISO: Intel MKL\'s through pypardiso, '
        f"symmetric positive definite mode, its own ordering, threads: {threads} "
        '(`linear_solver="pardiso"`). Each time is the whole `linear_solve` call '
        "(renumbering, ordering, factorization, solve), the minimum of two runs in turn; "
        "assembly is not in it.",
        "",
    ]
    tail = [f"Total wall time {time.perf_counter() - started:.0f} s.", ""]
    text = "\n".join(head + sections + tail)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(text)
    os.replace(tmp, args.out)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
