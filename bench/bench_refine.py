"""Refinement benchmark: formulate / solve / apply on 1e3 to 1e6 quads.

Run ``python bench/bench_refine.py`` (``--quick`` for the small sizes only). It
prints a table and writes ``bench/RESULTS.md``. Every row runs the T-join, the
naive baseline and, where it finishes within the time limit, the HiGHS MIP on
the same problem, so ratios are measured side by side on one machine.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

from fem_adapt import formulate, naive_solution, quad_topology, solve
from fem_adapt.io import read_mesh
from fem_adapt.meshes import annulus, grid
from fem_adapt.templates import apply_refinement

HERE = Path(__file__).parent
AIRFOIL = HERE.parent / "tests" / "data" / "n0012_113-33.su2"


def circle_crossing(topo, centre=(0.5, 0.5), radius=0.2) -> np.ndarray:
    """Edges whose endpoints lie on both sides of a circle (the design note's S)."""
    p = topo.p
    inside = np.hypot(p[0] - centre[0], p[1] - centre[1]) < radius
    return np.flatnonzero(inside[topo.edges[0]] != inside[topo.edges[1]])


def airfoil_band(topo, width: float) -> np.ndarray:
    """Edges with a midpoint within ``width`` of the chord line, near the airfoil."""
    mid = topo.p[:, topo.edges].mean(axis=1)
    return np.flatnonzero((mid[0] > -0.05) & (mid[0] < 1.05) & (np.abs(mid[1]) < width))


def refine_uniform(mesh, times: int):
    for _ in range(times):
        mesh = mesh.refined()
    return mesh


def run_case(name, mesh, split_fn, c, milp_limit):
    """Time one refinement; the MIP runs on the same problem up to 2e4 quads."""
    t0 = time.perf_counter()
    topo = quad_topology(mesh.p, mesh.t)
    split = split_fn(topo)
    problem = formulate(topo, split, c=c)
    t_form = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = solve(problem, "tjoin")
    t_solve = time.perf_counter() - t0
    t0 = time.perf_counter()
    refined = apply_refinement(mesh, sol)
    t_apply = time.perf_counter() - t0
    naive = naive_solution(problem)
    naive_faces = int(naive_faces_out(problem, naive))
    row = {
        "case": name,
        "quads": topo.n_faces,
        "S": int(problem.mandatory.sum()),
        "c": c,
        "optimal": sol.optimal,
        "formulate_s": t_form,
        "solve_s": t_solve,
        "apply_s": t_apply,
        "total_s": t_form + t_solve + t_apply,
        "us_per_quad": 1e6 * (t_form + t_solve + t_apply) / topo.n_faces,
        "objective": sol.objective,
        "faces_out": refined.mesh.t.shape[1],
        "y": sol.n_y,
        "naive_faces": naive_faces,
        "milp_s": None,
        "milp_objective": None,
        "ratio": None,
    }
    if milp_limit and topo.n_faces <= 20000:
        ref = solve(problem, "milp", time_limit=milp_limit)
        if ref.optimal:
            row["milp_s"] = ref.seconds
            row["milp_objective"] = ref.objective
            row["ratio"] = ref.seconds / max(sol.seconds, 1e-9)
        else:
            row["milp_s"] = float("inf")
            row["milp_objective"] = ref.objective
            # A lower bound on the speed-up: the MIP had not proved optimality yet.
            row["ratio"] = -milp_limit / max(sol.seconds, 1e-9)
    return row


def naive_faces_out(problem, naive) -> int:
    s = naive.split[problem.topology.face_edges].sum(axis=0)
    return int(problem.topology.n_faces + (s == 2).sum() + 3 * (s == 4).sum())


def optimality_note(rows) -> str:
    """What the table may claim about the T-join results: each row's own flag."""
    unproved = [f"{r['case']} ({r['quads']} quads)" for r in rows if not r["optimal"]]
    if not unproved:
        return "Every T-join result is certified optimal."
    return "T-join results not certified optimal: " + ", ".join(unproved) + "."


def fmt(v, spec=".3f"):
    if v is None:
        return "-"
    if isinstance(v, float) and v < 0:
        return "> " + format(-v, spec)
    if isinstance(v, float) and not np.isfinite(v):
        return "> limit"
    return format(v, spec) if isinstance(v, float) else str(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="sizes up to 1e5 only")
    ap.add_argument("--milp-limit", type=float, default=60.0)
    ap.add_argument("--c", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=HERE / "RESULTS.md")
    args = ap.parse_args(argv)

    sizes = [32, 100, 316] + ([] if args.quick else [1000])
    cases = []
    for n in sizes:
        cases.append((f"grid {n}x{n}", grid(n, n), circle_crossing))
    airfoil = read_mesh(AIRFOIL)
    levels = [0, 1, 2] + ([] if args.quick else [3, 4])
    for k in levels:
        mesh = refine_uniform(airfoil, k)
        cases.append((f"airfoil x{4**k}", mesh, lambda topo: airfoil_band(topo, 0.02)))

    # The paper's hard instance, scaled to 1e4 quads: one odd boundary loop, c = 1.
    cyl, inner = annulus(101, 99)
    inner_edges = quad_topology(cyl.p, cyl.t).edge_ids(inner)
    cases.append(("cylinder 101x99", cyl, lambda topo: inner_edges, 1.0))

    # Import and warm up the matching library outside the timings.
    warm = grid(4, 4)
    solve(formulate(warm, [0], c=1.0), "tjoin")

    rows = []
    for name, mesh, split_fn, *c in cases:
        row = run_case(name, mesh, split_fn, c[0] if c else args.c, args.milp_limit)
        rows.append(row)
        print(
            f"{name:16s} {row['quads']:>8d} quads  total {row['total_s']:.3f} s  "
            f"(milp {fmt(row['milp_s'])})",
            file=sys.stderr,
        )

    header = (
        "| case | quads | \\|S\\| | c | formulate s | solve s | apply s | total s | us/quad | "
        "milp s | milp/tjoin | objective (tjoin / milp) | faces out | y | naive faces |"
    )
    lines = [header, "|" + "---|" * 15]
    for r in rows:
        obj = f"{r['objective']:.0f} / {fmt(r['milp_objective'], '.0f')}"
        lines.append(
            f"| {r['case']} | {r['quads']} | {r['S']} | {r['c']:g} | {r['formulate_s']:.3f} | "
            f"{r['solve_s']:.3f} | {r['apply_s']:.3f} | {r['total_s']:.3f} | "
            f"{r['us_per_quad']:.2f} | {fmt(r['milp_s'], '.2f')} | {fmt(r['ratio'], '.0f')} | "
            f"{obj} | {r['faces_out']} | {r['y']} | {r['naive_faces']} |"
        )
    table = "\n".join(lines)
    print(table)
    args.out.write_text(
        "# Refinement benchmark\n\n"
        f"`python bench/bench_refine.py` on {platform.machine()}, {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}. Grids: S = edges crossing the circle "
        "of radius 0.2 around the centre; airfoil: the NACA 0012 C-grid of `../shared/data` "
        "refined uniformly k times, S = edges with midpoint within 0.02 of the chord line; "
        "cylinder: the paper's hard case (an odd boundary loop mandatory, c = 1) as a 101 x 99 "
        f"annulus. {optimality_note(rows)} "
        "The MIP (HiGHS, gap 0) runs up to 2e4 quads with a "
        f"{args.milp_limit:.0f} s limit; `> limit` means it did not prove optimality.\n\n"
        + table
        + "\n"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
