"""The adaptive loop: history, outputs, stopping, resume after a kill, typed errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import meshio
import numpy as np
import pytest

from cases.lshape import make_case
from fem_adapt import apply_refinement, formulate, solve
from fem_adapt.adapt import (
    COLUMNS,
    EXTRA_COLUMNS,
    TIMING_COLUMNS,
    AdaptError,
    adapt,
    simple_refiner,
    square_faces,
)
from fem_adapt.cli import main
from fem_adapt.errors import InvalidProblemError
from fem_adapt.estimate import Indicators, edge_flux
from fem_adapt.mark import edges_above
from fem_adapt.meshes import grid
from fem_adapt.templates import MeshHistory

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def case():
    return make_case("Q1")


def strip(rows):
    """Rows without timings (everything else must be reproducible)."""
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------
# History and outputs
# ---------------------------------------------------------------------------


def test_history_columns_and_files(case, tmp_path):
    result = adapt(case.problem, case.mesh, rounds=4, out=tmp_path, exact_norm=case.exact_norm)
    assert len(result.rows) == 4 and result.stop == "rounds"
    header = (tmp_path / "history.csv").read_text().splitlines()[0].split(",")
    assert tuple(header[: len(COLUMNS)]) == COLUMNS
    assert tuple(header) == COLUMNS + EXTRA_COLUMNS
    rows = read_csv(tmp_path / "history.csv")
    assert [int(r["round"]) for r in rows] == [0, 1, 2, 3]
    assert all(float(r["error"]) > 0 and float(r["estimate"]) > 0 for r in rows)
    assert all(int(r["dofs"]) > 0 for r in rows)
    # Refinement columns are filled in rounds that refined, empty in the last one.
    assert all(
        int(r["marked_edges"]) > 0 and int(r["splits"]) >= int(r["marked_edges"]) for r in rows[:-1]
    )
    assert rows[-1]["marked_edges"] == "" and rows[-1]["stop"] == "rounds"
    # Each round's elements are the previous round's refinement.
    dofs = [int(r["dofs"]) for r in rows]
    assert dofs == sorted(dofs) and len(set(dofs)) == 4
    doc = json.loads((tmp_path / "history.json").read_text())
    assert doc["columns"] == list(COLUMNS + EXTRA_COLUMNS)
    assert [r["dofs"] for r in doc["rows"]] == dofs
    assert doc["stop"] == "rounds"
    for k in range(4):
        mesh = meshio.read(tmp_path / f"round_{k:03d}.vtu")
        assert len(mesh.points) == int(rows[k]["dofs"])  # Q1: one DOF per vertex
        assert {"u", "u_exact"} <= set(mesh.point_data)
        assert "eta" in mesh.cell_data
        assert (tmp_path / "state" / f"round_{k:03d}.npz").exists()
    assert "u_transferred" in meshio.read(tmp_path / "round_001.vtu").point_data
    assert not list(tmp_path.glob("*.part")) and not list(tmp_path.glob(".*"))


def test_transferred_field_is_written_next_to_the_new_solution(case, tmp_path):
    adapt(case.problem, case.mesh, rounds=3, out=tmp_path)
    m = meshio.read(tmp_path / "round_002.vtu")
    # The previous solution on the new mesh is close to the new one (same problem).
    u, prev = m.point_data["u"], m.point_data["u_transferred"]
    assert np.abs(u - prev).max() < 0.1 * np.abs(u).max()
    assert np.abs(u - prev).max() > 0


def test_round_meshes_as_xdmf_match_the_vtu_ones(case, tmp_path):
    """XDMF (inline XML, no h5py) holds the same mesh and fields as VTU."""
    adapt(case.problem, case.mesh, rounds=2, out=tmp_path / "v")
    adapt(case.problem, case.mesh, rounds=2, out=tmp_path / "x", mesh_format="xdmf")
    assert not list((tmp_path / "x").glob("round_*.vtu"))
    for k in range(2):
        v = meshio.read(tmp_path / "v" / f"round_{k:03d}.vtu")
        x = meshio.read(tmp_path / "x" / f"round_{k:03d}.xdmf")
        np.testing.assert_array_equal(x.points, v.points)
        np.testing.assert_array_equal(x.cells_dict["quad"], v.cells_dict["quad"])
        for name in v.point_data:
            np.testing.assert_allclose(x.point_data[name], v.point_data[name])
        for name in v.cell_data:
            np.testing.assert_allclose(x.cell_data[name][0], v.cell_data[name][0])
    with pytest.raises(InvalidProblemError, match="mesh_format"):
        adapt(case.problem, case.mesh, rounds=1, mesh_format="h5")


def test_no_outputs_without_out(case):
    result = adapt(case.problem, case.mesh, rounds=2)
    assert result.out is None and len(result.rows) == 2


def test_stopping_rules(case):
    tol = adapt(case.problem, case.mesh, rounds=10, tol=10.0)
    assert tol.stop == "tolerance" and len(tol.rows) == 1
    budget = adapt(case.problem, case.mesh, rounds=30, max_dofs=400)
    assert budget.stop == "max_dofs"
    assert max(r["dofs"] for r in budget.rows) <= 400
    # The last round refined, and its mesh would have exceeded the budget.
    assert budget.rows[-1]["splits"] is not None
    cells = adapt(case.problem, case.mesh, rounds=30, max_elements=300)
    assert cells.stop == "max_elements"
    assert max(r["elements"] for r in cells.rows) <= 300


def test_uniform_refinement_quadruples(case):
    result = adapt(case.problem, case.mesh, rounds=3, uniform=True)
    elements = [r["elements"] for r in result.rows]
    assert elements == [12, 48, 192]
    assert all(r["y"] == 0 for r in result.rows[:-1])


def test_progress_bar(case, capsys):
    adapt(case.problem, case.mesh, rounds=2, progress=True)
    assert "adapt" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# Resume
# ---------------------------------------------------------------------------


def test_resume_gives_the_uninterrupted_history(case, tmp_path):
    full = adapt(case.problem, case.mesh, rounds=4, out=tmp_path / "full")
    adapt(case.problem, case.mesh, rounds=2, out=tmp_path / "cut")
    resumed = adapt(case.problem, case.mesh, rounds=4, out=tmp_path / "cut", resume=True)
    assert strip(resumed.rows) == strip(full.rows)
    a = read_csv(tmp_path / "full" / "history.csv")
    b = read_csv(tmp_path / "cut" / "history.csv")
    assert strip(a) == strip(b)
    np.testing.assert_array_equal(resumed.solution.u, full.solution.u)
    np.testing.assert_array_equal(resumed.mesh.p, full.mesh.p)


@dataclass(frozen=True, eq=False)
class Interrupting:
    """Wraps a problem; raises KeyboardInterrupt in the solve of round ``at``."""

    inner: object
    at: int
    calls: list

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def solve(self, mesh):
        self.calls.append(mesh.t.shape[1])
        if len(self.calls) == self.at + 1:
            raise KeyboardInterrupt
        return self.inner.solve(mesh)


def test_interrupted_run_resumes(case, tmp_path):
    full = adapt(case.problem, case.mesh, rounds=5, out=tmp_path / "full")
    problem = Interrupting(case.problem, at=3, calls=[])
    with pytest.raises(KeyboardInterrupt):
        adapt(problem, case.mesh, rounds=5, out=tmp_path / "cut")
    assert len(read_csv(tmp_path / "cut" / "history.csv")) == 3  # rounds 0-2 kept
    # A write killed half way leaves a temporary file behind; it must be ignored.
    (tmp_path / "cut" / "state" / ".round_003.npz.abc.part").write_bytes(b"garbage")
    resumed = adapt(case.problem, case.mesh, rounds=5, out=tmp_path / "cut", resume=True)
    assert strip(resumed.rows) == strip(full.rows)


def test_killed_process_resumes(tmp_path):
    # SIGKILL inside round 3 (no cleanup runs), then resume in this process.
    out = tmp_path / "run"
    script = textwrap.dedent(
        f"""
        import os, signal, sys
        sys.path.insert(0, {str(ROOT)!r})
        from cases.lshape import make_case
        from fem_adapt.adapt import adapt

        case = make_case("Q1")

        class Killing:
            def __init__(self, inner):
                self.inner, self.calls = inner, 0
            def __getattr__(self, name):
                return getattr(self.inner, name)
            def solve(self, mesh):
                self.calls += 1
                if self.calls == 4:
                    os.kill(os.getpid(), signal.SIGKILL)
                return self.inner.solve(mesh)

        adapt(Killing(case.problem), case.mesh, rounds=5, out={str(out)!r})
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert proc.returncode == -9, proc.stderr.decode()
    assert len(list((out / "state").glob("round_*.npz"))) == 3
    case = make_case("Q1")
    resumed = adapt(case.problem, case.mesh, rounds=5, out=out, resume=True)
    full = adapt(case.problem, case.mesh, rounds=5)
    assert strip(resumed.rows) == strip(full.rows)


def test_resume_checks_the_options(case, tmp_path):
    adapt(case.problem, case.mesh, rounds=2, out=tmp_path)
    with pytest.raises(AdaptError, match="other options: theta: saved 0.5, this run 0.3$") as info:
        adapt(case.problem, case.mesh, rounds=4, out=tmp_path, resume=True, theta=0.3)
    assert info.value.stage == "resume"


def test_resume_checks_the_refiners_gap(case, tmp_path):
    """A refiner's settings are part of the options a resumed run must match."""
    from fem_adapt.adapt import stable_refiner

    adapt(case.problem, case.mesh, rounds=2, out=tmp_path, refine=stable_refiner(1.0))
    with pytest.raises(AdaptError, match="refine: saved 'stable_refiner.c=1.', this run"):
        adapt(
            case.problem,
            case.mesh,
            rounds=4,
            out=tmp_path,
            resume=True,
            refine=stable_refiner(1.0, gap=0.01),
        )
    resumed = adapt(
        case.problem, case.mesh, rounds=3, out=tmp_path, resume=True, refine=stable_refiner(1.0)
    )
    assert len(resumed.rows) == 3


def test_resume_refuses_another_element(case, tmp_path):
    """A Q1 run resumed with Q2 would mix two studies in one history."""
    adapt(case.problem, case.mesh, rounds=2, out=tmp_path)
    q2 = make_case("Q2")
    with pytest.raises(AdaptError, match="element: saved 'Q1', this run 'Q2'") as info:
        adapt(q2.problem, q2.mesh, rounds=4, out=tmp_path, resume=True)
    assert info.value.stage == "resume"
    assert len(read_csv(tmp_path / "history.csv")) == 2


def test_resume_does_not_solve_past_a_smaller_budget(case, tmp_path):
    """The saved next mesh is over the new max_dofs: an error at resume, before any
    solve, instead of a solve past the budget (a run that is not resumed stops
    before solving such a mesh)."""
    first = adapt(case.problem, case.mesh, rounds=3, out=tmp_path)
    # The last round stopped on its count, so a resume starts again from round 2's mesh.
    last = int(first.rows[-1]["dofs"])
    with pytest.raises(AdaptError, match=r"DOFs, over max_dofs=") as info:
        adapt(case.problem, case.mesh, rounds=6, out=tmp_path, resume=True, max_dofs=last - 1)
    assert info.value.stage == "resume"
    with pytest.raises(AdaptError, match=r"elements, over max_elements=") as info:
        adapt(
            case.problem,
            case.mesh,
            rounds=6,
            out=tmp_path,
            resume=True,
            max_elements=int(first.rows[-1]["elements"]) - 1,
        )
    assert len(read_csv(tmp_path / "history.csv")) == 3
    # Within the budget it goes on.
    more = adapt(case.problem, case.mesh, rounds=4, out=tmp_path, resume=True, max_dofs=10**6)
    assert len(more.rows) == 4


def test_fresh_run_replaces_old_outputs(case, tmp_path):
    adapt(case.problem, case.mesh, rounds=4, out=tmp_path)
    adapt(case.problem, case.mesh, rounds=2, out=tmp_path)
    assert sorted(p.name for p in tmp_path.glob("round_*.vtu")) == [
        "round_000.vtu",
        "round_001.vtu",
    ]
    assert len(read_csv(tmp_path / "history.csv")) == 2


# ---------------------------------------------------------------------------
# Errors: named round and stage, completed rounds kept
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Failing:
    """Wraps a problem; from round ``at`` on its solution is NaN."""

    inner: object
    at: int

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def solve(self, mesh):
        s = self.inner.solve(mesh)
        if mesh.t.shape[1] >= self.at:
            s.u[:] = np.nan
        return s


def test_nan_solution_names_round_and_stage(case, tmp_path):
    reference = adapt(case.problem, case.mesh, rounds=3)
    threshold = reference.rows[2]["elements"]
    with pytest.raises(AdaptError, match=r"round 2, stage solve: .*non-finite") as info:
        adapt(Failing(case.problem, threshold), case.mesh, rounds=5, out=tmp_path)
    assert (info.value.round, info.value.stage) == (2, "solve")
    rows = read_csv(tmp_path / "history.csv")
    assert len(rows) == 2 and (tmp_path / "round_001.vtu").exists()


def test_estimator_of_the_wrong_length(case):
    def short(solution):
        m = solution.basis.mesh.t.shape[1]
        return Indicators(eta=np.ones(m - 1), directional=np.ones((2, m - 1)))

    with pytest.raises(AdaptError, match=r"round 0, stage estimate: .*expected \(12,\)"):
        adapt(case.problem, case.mesh, rounds=3, estimator=short)


def test_estimator_returning_no_indicators_says_what_it_returned(case):
    # It had said "the estimator returned () indicators for 12 elements".
    for wrong, name in ((lambda solution: None, "NoneType"), (lambda solution: [1.0], "list")):
        with pytest.raises(AdaptError, match=rf"stage estimate: .*returned {name}, expected "):
            adapt(case.problem, case.mesh, rounds=2, estimator=wrong)


@pytest.mark.parametrize("what", ["eta", "directional"])
def test_estimator_with_nan_or_negative_values_names_the_elements(case, what):
    def broken(solution):
        m = solution.basis.mesh.t.shape[1]
        eta, directional = np.ones(m), np.ones((2, m))
        if what == "eta":
            eta[[3, 7]] = [np.nan, -1.0]
        else:
            directional[1, 5] = np.nan
        return Indicators(eta=eta, directional=directional)

    expected = (
        r"2 negative or non-finite indicators, at elements \[3, 7\] \(element 3: \[nan\]\)"
        if what == "eta"
        else r"1 negative or non-finite directional indicators, at elements \[5\] "
        r"\(element 5: \[1.0, nan\]\)"
    )
    with pytest.raises(AdaptError, match=r"stage estimate: the estimator returned " + expected):
        adapt(case.problem, case.mesh, rounds=3, estimator=broken)


def test_empty_mark(case):
    def zero(solution):
        m = solution.basis.mesh.t.shape[1]
        return Indicators(eta=np.zeros(m), directional=np.zeros((2, m)))

    with pytest.raises(AdaptError, match=r"round 0, stage mark: .*no edge") as info:
        adapt(case.problem, case.mesh, rounds=3, estimator=zero)
    assert info.value.stage == "mark"


def test_invalid_refined_mesh(case):
    plain = simple_refiner()

    def broken(mesh, split, history, round):
        refined = plain(mesh, split, history, round)
        if round == 1:
            refined.mesh.p[:, -1] += 0.3  # move a new vertex: overlapping cells
        return refined

    with pytest.raises(AdaptError, match=r"round 1, stage validate") as info:
        adapt(case.problem, case.mesh, rounds=4, refine=broken)
    assert info.value.stage == "validate"
    assert info.value.internal  # the refinement's own output: a bug, not bad input


def test_refine_failure(case):
    def failing(mesh, split, history, round):
        raise ValueError("no luck")

    with pytest.raises(AdaptError, match=r"round 0, stage refine: ValueError: no luck") as info:
        adapt(case.problem, case.mesh, rounds=2, refine=failing)
    assert info.value.internal


def test_directional_indicators_are_checked(case):
    """NaN or negative directional parts had been taken, and marked isotropically."""
    for bad in (np.nan, -1.0):

        def estimator(solution, bad=bad):
            m = solution.basis.mesh.t.shape[1]
            directional = np.ones((2, m))
            directional[1, 3] = bad
            return Indicators(eta=np.ones(m), directional=directional)

        with pytest.raises(AdaptError, match=r"round 0, stage estimate: .*1 negative or non-f"):
            adapt(case.problem, case.mesh, rounds=2, estimator=estimator)


@pytest.mark.parametrize(
    ("stage", "patched", "fail"),
    [
        ("transfer", "transfer_plan", IndexError("list index out of range")),
        ("validate", "validate_refinement", None),
    ],
)
def test_cli_run_reports_bugs_as_internal_errors(
    tmp_path, capsys, monkeypatch, stage, patched, fail
):
    """A bug inside a stage, or a refined mesh failing its check, exits 1, not 2."""
    import fem_adapt.adapt as adapt_module
    from fem_adapt.errors import InvalidMeshError

    def broken(*args, **kwargs):
        raise fail if fail is not None else InvalidMeshError("cell 7 is inverted")

    monkeypatch.setattr(adapt_module, patched, broken)
    out = tmp_path / "o"
    assert main(["run", "lshape", "--out", str(out), "--rounds", "3", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"fem-adapt: internal error: round 0, stage {stage}: ")


# ---------------------------------------------------------------------------
# The refinement step
# ---------------------------------------------------------------------------


def test_refine_callable_receives_history_and_previous(case):
    seen = []
    plain = simple_refiner()

    def refine(mesh, split, history, round, previous=None):
        seen.append((round, history, previous))
        return plain(mesh, split, history, round)

    adapt(case.problem, case.mesh, rounds=3, refine=refine)
    assert [s[0] for s in seen] == [0, 1]
    assert seen[0][1] is None and seen[0][2] is None
    assert isinstance(seen[1][1], MeshHistory)
    assert seen[1][2] is not None and seen[1][2].history is seen[1][1]


def test_square_faces():
    mesh = grid(2, 2)
    assert square_faces(None, 4).all()
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    split = np.flatnonzero((mid[0] < 0.5) & (mid[1] < 0.5))  # one cell, 1-to-4 + closure
    r = apply_refinement(mesh, solve(formulate(mesh, split, c=1.0)))
    sq = square_faces(r.history, r.mesh.t.shape[1])
    assert sq[r.template == 3].all() and sq[r.template == 0].all()
    # Of the three children of a y-configuration one is a quarter square, two are kites.
    y = r.template == 2
    assert y.any() and sq[y].sum() * 3 == y.sum()
    # Expensive y-configurations: strips of 1-to-2 splits, whose halves are not squares.
    strips = apply_refinement(mesh, solve(formulate(mesh, split, c=100.0)))
    halves = strips.template == 1
    assert halves.any() and not square_faces(strips.history, strips.mesh.t.shape[1])[halves].any()


def test_default_refiner_keeps_y_configurations_out_of_earlier_ones(case):
    plain = simple_refiner()
    y_in = []

    def refine(mesh, split, history, round):
        refined = plain(mesh, split, history, round)
        faces = refined.solution.y[:, 0]
        y_in.append(square_faces(history, mesh.t.shape[1])[faces].all())
        return refined

    result = adapt(case.problem, case.mesh, rounds=7, refine=refine)
    assert all(y_in) and len(y_in) == 6
    assert min(r["min_angle_deg"] for r in result.rows) >= 44.99


def test_edge_threshold_marking(case):
    # The roof example's rule through mark_edges: split edges carrying much flux.
    def strong_edges(solution, indicators):
        values = edge_flux(solution)
        return edges_above(values, 0.5 * values.max())

    result = adapt(case.problem, case.mesh, rounds=3, mark_edges=strong_edges)
    assert all(r["marked_edges"] > 0 for r in result.rows[:-1])


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------


def test_cli_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "lshape", "--out", str(out), "--rounds", "3"]) == 0
    printed = capsys.readouterr().out
    assert "energy error" in printed and "rate" in printed
    for name in ("history.csv", "history.json", "convergence.png", "round_002.vtu"):
        assert (out / name).exists(), name
    assert main(["run", "lshape", "--out", str(out), "--rounds", "4", "--resume", "--quiet"]) == 0
    assert len(read_csv(out / "history.csv")) == 4
    assert capsys.readouterr().out == ""


def test_cli_run_linear_solver_reaches_the_problem_and_the_resume_check(
    tmp_path, capsys, monkeypatch
):
    """--linear-solver replaces the case problem's solver (every solve uses it), and
    a resume with another one is refused, naming both; the default is left out
    of the saved options, so states written before the option resume as before."""
    import solvers.base
    import solvers.poisson

    used = []
    real = solvers.base.linear_solve

    def spy(a, b, method="direct", **kw):
        used.append(method)
        return real(a, b, "direct" if method == "pardiso" else method, **kw)

    monkeypatch.setattr(solvers.base, "linear_solve", spy)
    # Whether pypardiso is installed does not matter to this test.
    monkeypatch.setattr(solvers.poisson, "check_linear_solver", lambda name: None)
    out = tmp_path / "o"

    def run(rounds, *more):
        return main(["run", "lshape", "--out", str(out), "--rounds", str(rounds), *more])

    assert run(2, "--quiet", "--linear-solver", "pardiso") == 0
    assert used == ["pardiso", "pardiso"]
    assert run(3, "--resume", "--quiet") == 2
    assert "linear_solver: saved 'pardiso', this run 'direct'" in capsys.readouterr().err
    assert run(3, "--resume", "--quiet", "--linear-solver", "pardiso") == 0
    assert len(used) > 2 and set(used) == {"pardiso"}
    plain = tmp_path / "plain"
    assert main(["run", "lshape", "--out", str(plain), "--rounds", "2", "--quiet"]) == 0
    saved = np.load(plain / "state" / "round_001.npz")
    assert "linear_solver" not in str(saved["options"])


def test_load_case_refuses_a_linear_solver_the_problem_cannot_take(monkeypatch):
    from fem_adapt.adapt import Case
    from fem_adapt.cli import load_case

    @dataclass(frozen=True)
    class Plain:
        element: str = "Q1"

    import cases.lshape

    monkeypatch.setattr(
        cases.lshape, "make_case", lambda element: Case("lshape", Plain(), grid(2, 2))
    )
    assert isinstance(load_case("lshape", "Q1").problem, Plain)
    with pytest.raises(InvalidProblemError, match=r"\(Plain\) has no linear_solver field"):
        load_case("lshape", "Q1", "cg")

    class NotADataclass:  # an attribute, but no way to make a copy with another value
        linear_solver = "direct"

    monkeypatch.setattr(
        cases.lshape, "make_case", lambda element: Case("lshape", NotADataclass(), grid(2, 2))
    )
    with pytest.raises(InvalidProblemError, match="NotADataclass"):
        load_case("lshape", "Q1", "cg")
    assert load_case("lshape", "Q1", "direct").problem.linear_solver == "direct"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["run", "nosuchcase", "--out", "X"],
            "unknown case 'nosuchcase'; available cases: bracket, lshape",
        ),
        (["run", "lshape", "--out", "X", "--element", "Q3"], "invalid choice"),
        (["run", "lshape", "--out", "X", "--theta", "2"], "(0, 1]"),
        (["run", "lshape"], "--out"),
        (["run", "lshape", "--out", ""], "--out needs a directory name"),
        (["run", "lshape", "--out", "X", "--ratio", "0.5"], "expected a finite number >= 1"),
        (["run", "lshape", "--out", "X", "--uniform", "--stable"], "nothing for --stable"),
        (["run", "lshape", "--out", "X", "--uniform", "--simple"], "nothing for --simple"),
        (
            ["run", "lshape", "--out", "X", "--uniform", "-c", "3", "--theta", "0.3"],
            "--uniform marks and splits every edge, so --theta, -c would do nothing",
        ),
        (
            ["run", "lshape", "--out", "X", "--uniform", "--y-faces", "all", "--isotropic"],
            "so --y-faces, --isotropic would do nothing",
        ),
        (["run", "lshape", "--out", "X", "--y-faces", "all"], "applies to --simple"),
        (["run", "lshape", "--out", "X", "--stable", "--simple"], "not allowed with"),
        (["run", "lshape", "--out", "X", "--linear-solver", "lu"], "invalid choice: 'lu'"),
    ],
)
def test_cli_run_errors(tmp_path, capsys, args, message):
    args = [a.replace("X", str(tmp_path / "o")) for a in args]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fem-adapt: error: ")
    assert message in err[0]


def test_cli_run_reports_adapt_errors(tmp_path, capsys):
    # Resuming with other options fails with the round and stage in one line.
    out = tmp_path / "o"
    assert main(["run", "lshape", "--out", str(out), "--rounds", "2", "--quiet"]) == 0
    code = main(["run", "lshape", "--out", str(out), "--rounds", "3", "--resume", "--theta", "0.2"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fem-adapt: error: round 0, stage resume:") or "stage resume" in err


def test_stable_refinement_step_resumes(case, tmp_path):
    full = adapt(case.problem, case.mesh, rounds=7, refine="stable", out=tmp_path / "a")
    adapt(case.problem, case.mesh, rounds=4, refine="stable", out=tmp_path / "b")
    resumed = adapt(
        case.problem, case.mesh, rounds=7, refine="stable", out=tmp_path / "b", resume=True
    )
    assert strip(resumed.rows) == strip(full.rows)
    assert min(r["min_angle_deg"] for r in full.rows) >= 44.99
    with np.load(tmp_path / "b" / "state" / "round_005.npz") as data:
        assert "regions_faces" in data
    with pytest.raises(AdaptError, match="other options"):
        adapt(case.problem, case.mesh, rounds=8, out=tmp_path / "b", resume=True, refine="simple")
    # The default is the stable step: it resumes the stable run.
    assert len(adapt(case.problem, case.mesh, rounds=8, out=tmp_path / "b", resume=True).rows) == 8


def test_cli_run_stable(tmp_path, capsys):
    assert main(["run", "lshape", "--out", str(tmp_path), "--rounds", "3", "--stable"]) == 0
    assert "stable" in capsys.readouterr().out
    assert json.loads((tmp_path / "history.json").read_text())["options"]["refine"] == "stable"


@pytest.mark.parametrize(
    ("flags", "refine"), [([], "stable"), (["--simple"], "simple"), (["--uniform"], "simple")]
)
def test_cli_run_refines_stably_by_default(tmp_path, capsys, flags, refine):
    """Issue 4's loop uses the stable formulation; --simple (and uniform rounds,
    which insert no y-configuration) the simple one."""
    assert main(["run", "lshape", "--out", str(tmp_path), "--rounds", "3", *flags]) == 0
    options = json.loads((tmp_path / "history.json").read_text())["options"]
    assert options["refine"] == refine


def test_adapt_default_refinement_and_y_faces(case):
    stable = adapt(case.problem, case.mesh, rounds=4)
    simple = adapt(case.problem, case.mesh, rounds=4, refine="simple")
    assert stable.rows[-1]["elements"] != simple.rows[-1]["elements"]
    assert strip(adapt(case.problem, case.mesh, rounds=4, refine="stable").rows) == strip(
        stable.rows
    )
    # y anywhere is the simple formulation's rule: None follows it, stable refuses it.
    loose = adapt(case.problem, case.mesh, rounds=3, y_faces="all")
    assert strip(loose.rows) == strip(
        adapt(case.problem, case.mesh, rounds=3, y_faces="all", refine="simple").rows
    )
    with pytest.raises(InvalidProblemError, match="applies to refine='simple'"):
        adapt(case.problem, case.mesh, rounds=3, y_faces="all", refine="stable")


def test_cli_run_xdmf(tmp_path, capsys):
    args = ["run", "lshape", "--out", str(tmp_path), "--rounds", "2", "--quiet"]
    assert main([*args, "--mesh-format", "xdmf"]) == 0
    rows = list(csv.DictReader((tmp_path / "history.csv").open()))
    for k in range(2):
        mesh = meshio.read(tmp_path / f"round_{k:03d}.xdmf")
        assert len(mesh.points) == int(rows[k]["dofs"])
    assert not list(tmp_path.glob("round_*.vtu"))


def test_resume_with_fewer_rounds_is_an_error(case, tmp_path):
    adapt(case.problem, case.mesh, rounds=4, out=tmp_path)
    with pytest.raises(
        AdaptError, match=r"resumes at round 3 \(rounds 0 to 2 are complete\)"
    ) as info:
        adapt(case.problem, case.mesh, rounds=2, out=tmp_path, resume=True)
    assert info.value.stage == "resume"
    # The same number of rounds recomputes the last (stopped) round only.
    again = adapt(case.problem, case.mesh, rounds=4, out=tmp_path, resume=True)
    assert len(again.rows) == 4


def test_run_outputs_follow_the_umask(case, tmp_path):
    """Round files are written through temporary files (owner-only by default);
    the finished files get the mode the umask gives, as refine's do."""
    import os
    import stat

    old = os.umask(0o022)
    try:
        adapt(case.problem, case.mesh, rounds=2, out=tmp_path)
    finally:
        os.umask(old)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert files
    modes = {p.relative_to(tmp_path).as_posix(): stat.S_IMODE(p.stat().st_mode) for p in files}
    assert set(modes.values()) == {0o644}, modes


def test_cli_run_without_a_budget_stops_at_the_default_one(tmp_path, capsys, monkeypatch):
    import fem_adapt.cli as cli

    monkeypatch.setattr(cli, "RUN_DEFAULT_DOFS", 300)
    out = tmp_path / "o"
    assert main(["run", "lshape", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "no --max-dofs, --max-elements, --tol or --rounds: stopping before 300 DOFs" in err
    rows = read_csv(out / "history.csv")
    assert rows[-1]["stop"] == "max_dofs"
    assert all(int(r["dofs"]) <= 300 for r in rows)
    # Any budget of one's own replaces it, --rounds too (the warning had been noise).
    assert main(["run", "lshape", "--out", str(out), "--rounds", "2", "--quiet"]) == 0
    assert "stopping before" not in capsys.readouterr().err
    assert main(["run", "lshape", "--out", str(out), "--rounds", "2"]) == 0
    captured = capsys.readouterr()
    assert "stopping before" not in captured.err and "2 rounds" in captured.out


def test_adapt_refuses_a_first_mesh_over_the_budget(case, tmp_path):
    """It had solved the first mesh anyway (42 DOFs under max_dofs=10)."""
    n_cells = case.mesh.t.shape[1]
    for kwargs, message in (
        ({"max_dofs": 10}, "the initial mesh has .* DOFs, over max_dofs=10"),
        ({"max_elements": n_cells - 1}, f"the initial mesh has {n_cells} elements"),
    ):
        with pytest.raises(InvalidProblemError, match=message):
            adapt(case.problem, case.mesh, rounds=3, out=tmp_path / "o", **kwargs)
        assert not (tmp_path / "o").exists()
    assert len(adapt(case.problem, case.mesh, rounds=3, max_elements=n_cells).rows) == 1


def test_cli_run_refused_before_its_first_round_leaves_no_directory(tmp_path, capsys):
    """The API left nothing; the CLI had created --out before adapt refused the budget."""
    out = tmp_path / "new" / "run"
    for budget in (["--max-dofs", "1"], ["--max-elements", "1"]):
        assert main(["run", "lshape", "--out", str(out), *budget]) == 2
        assert "nothing can be solved within the budget" in capsys.readouterr().err
        assert not (tmp_path / "new").exists()
    # A directory that was there before stays, with what it holds.
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    assert main(["run", "lshape", "--out", str(kept), "--max-dofs", "1"]) == 2
    assert (kept / "notes.txt").read_text() == "mine"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["run", "lshape", "--out", str(empty), "--max-dofs", "1"]) == 2
    assert empty.is_dir()


def test_resume_with_nothing_saved_says_so(case, tmp_path, caplog):
    with caplog.at_level("WARNING", logger="fem_adapt.adapt"):
        result = adapt(case.problem, case.mesh, rounds=2, out=tmp_path / "new", resume=True)
    assert result.rows[0]["round"] == 0
    assert "nothing to resume" in caplog.text


def test_uniform_refuses_the_stable_step(case):
    with pytest.raises(InvalidProblemError, match="nothing for the stable refinement"):
        adapt(case.problem, case.mesh, rounds=2, uniform=True, refine="stable")


def test_adapt_takes_whole_float_budgets(case):
    """``max_elements=1e6`` had been refused (the benchmarks pass such budgets)."""
    as_float = adapt(case.problem, case.mesh, rounds=20, max_elements=5e2)
    as_int = adapt(case.problem, case.mesh, rounds=20, max_elements=500)
    assert as_float.stop == as_int.stop == "max_elements"
    assert strip(as_float.rows) == strip(as_int.rows)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"ratio": 0.5}, "ratio must be a number >= 1, got 0.5"),
        ({"max_dofs": 0}, "max_dofs must be an integer >= 1, got 0"),
        ({"max_dofs": -5}, "max_dofs must be an integer >= 1"),
        ({"max_elements": 0}, "max_elements must be an integer >= 1"),
        ({"max_elements": 2.5e3 + 0.5}, "max_elements must be an integer >= 1"),
        ({"max_dofs": float("inf")}, "max_dofs must be an integer >= 1"),
        ({"tol": -1.0}, "tol must be a finite number > 0"),
        ({"tol": float("nan")}, "tol must be a finite number > 0"),
        ({"theta": 0.0}, r"theta must be in \(0, 1\]"),
        ({"theta": 1.5}, r"theta must be in \(0, 1\]"),
        ({"c": -1.0}, "c must be a finite number >= 0"),
        ({"rounds": 1.5}, "rounds must be an integer >= 1"),
    ],
)
def test_adapt_checks_its_numbers_before_solving_or_writing(case, tmp_path, kwargs, message):
    """A budget of 0 had solved round 0 anyway; theta and c failed only after it."""
    kwargs = {"rounds": 2, **kwargs}
    with pytest.raises(InvalidProblemError, match=message):
        adapt(case.problem, case.mesh, out=tmp_path / "o", **kwargs)
    assert not (tmp_path / "o").exists()


def test_cli_counts_take_whole_floats():
    """--max-dofs 1e4 had been refused while adapt(max_dofs=1e4) is accepted."""
    import argparse

    from fem_adapt.cli import _count

    assert _count("1e4") == 10_000 and _count("250") == 250
    for text in ("2.5", "inf", "nan", "0", "-3", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            _count(text)


def test_cli_run_prints_no_rate_it_cannot_fit(tmp_path, capsys):
    """One round fits no slope: the summary had printed 'rate nan'."""
    assert main(["run", "lshape", "--out", str(tmp_path), "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "nan" not in out and "estimate" in out
    assert main(["run", "lshape", "--out", str(tmp_path), "--rounds", "4"]) == 0
    assert "(rate 0." in capsys.readouterr().out


def test_resume_keeps_the_saved_mesh_format(case, tmp_path):
    """Another format had left round_007.vtu beside round_007.xdmf."""
    adapt(case.problem, case.mesh, rounds=3, out=tmp_path)
    with pytest.raises(AdaptError, match=r"as \.vtu: resume with mesh_format='vtu'") as info:
        adapt(case.problem, case.mesh, rounds=5, out=tmp_path, resume=True, mesh_format="xdmf")
    assert info.value.stage == "resume" and not list(tmp_path.glob("*.xdmf"))
    assert len(adapt(case.problem, case.mesh, rounds=5, out=tmp_path, resume=True).rows) == 5


def test_a_tolerance_on_q2_kelly_or_zz_warns():
    import warnings

    from fem_adapt import EstimatorWarning

    case = make_case("Q2")
    for estimator in ("zz", "kelly"):
        with pytest.warns(EstimatorWarning, match=f"'{estimator}' estimate.*residual"):
            adapt(case.problem, case.mesh, rounds=1, estimator=estimator, tol=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", EstimatorWarning)
        adapt(case.problem, case.mesh, rounds=1, estimator="residual", tol=1e-3)
        adapt(case.problem, case.mesh, rounds=1, estimator="zz")  # no tolerance to mislead
        adapt(make_case("Q1").problem, case.mesh, rounds=1, estimator="zz", tol=1e-3)


def test_bad_options_are_refused_before_the_first_solve(tmp_path, monkeypatch):
    """estimator, marking and out had failed as 'round 0, stage ...' (marking after
    the first FE solve and estimate)."""
    case = make_case("Q1")
    solves = []
    problem = case.problem
    monkeypatch.setattr(type(problem), "solve", lambda self, mesh: solves.append(1))
    (tmp_path / "f.vtu").write_text("")
    for kw, message in [
        ({"estimator": "foo"}, "estimator must be one of"),
        ({"marking": "foo"}, "marking must be one of"),
        ({"out": tmp_path / "f.vtu"}, "is a file: expected a directory"),
    ]:
        with pytest.raises(InvalidProblemError, match=message):
            adapt(problem, case.mesh, rounds=2, **kw)
    assert solves == []


def test_a_fresh_run_says_it_replaces_an_earlier_one(case, tmp_path, caplog):
    """Reusing a folder without resume had deleted the earlier rounds unsaid."""
    adapt(case.problem, case.mesh, rounds=3, out=tmp_path)
    with caplog.at_level("WARNING", logger="fem_adapt"):
        adapt(case.problem, case.mesh, rounds=2, out=tmp_path)
    assert "holds an earlier run" in caplog.text and "replaces it" in caplog.text
    assert not (tmp_path / "round_002.vtu").exists()
    caplog.clear()
    with caplog.at_level("WARNING", logger="fem_adapt"):
        adapt(case.problem, case.mesh, rounds=2, out=tmp_path / "new")
    assert "earlier run" not in caplog.text


def test_the_first_mesh_is_checked_as_read_mesh_checks_it(case):
    """A hanging vertex had surfaced as a refined mesh failing its check: a bug
    ('internal'), where the input was at fault."""
    from skfem import MeshQuad1

    from fem_adapt.errors import InvalidMeshError

    # Two unit squares under one 2 x 1 cell: vertex 4, (1, 1), hangs on edge (5, 3).
    p = np.array(
        [[0.0, 1.0, 2.0, 2.0, 1.0, 0.0, 2.0, 0.0], [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0]]
    )
    t = np.array([[0, 1, 4, 5], [1, 2, 3, 4], [5, 3, 6, 7]]).T
    with pytest.raises(InvalidMeshError, match=r"the first mesh: .*vertex 4 at \(1, 1\) hangs"):
        adapt(case.problem, MeshQuad1(p, t), rounds=2)


@pytest.mark.parametrize("damage", ["truncated", "garbage", "objects", "crack", "history"])
def test_resume_steps_back_over_a_damaged_last_round(case, tmp_path, caplog, damage):
    """A damaged last state file had stopped the resume ('round 0, stage resume', or
    numpy's allow_pickle message); the round before is as good a start."""
    adapt(case.problem, case.mesh, rounds=3, out=tmp_path)
    last = sorted((tmp_path / "state").glob("round_*.npz"))[-1]
    if damage == "truncated":
        last.write_bytes(last.read_bytes()[:200])
    elif damage == "garbage":
        last.write_bytes(b"not a numpy file at all")
    elif damage == "objects":
        np.savez(last, rows=np.array([{"a": 1}], dtype=object))
    elif damage == "history":  # one cell's parametric corners moved: checked on resume
        last = next(
            path
            for path in sorted((tmp_path / "state").glob("round_*.npz"))[::-1]
            if not bool(np.load(path)["final"])
        )
        data = dict(np.load(last, allow_pickle=False))
        data["param"] = data["param"].copy()
        data["param"][:, :, 3] = data["param"][:, ::-1, 3]  # corners reversed
        np.savez(last, **data)
    else:  # a cell's shared corner gets a copy of its own: the saved mesh cracks
        last = next(
            path
            for path in sorted((tmp_path / "state").glob("round_*.npz"))[::-1]
            if not bool(np.load(path)["final"])
        )
        data = dict(np.load(last, allow_pickle=False))
        p, t = data["p"], data["t"].copy()
        j = int(np.argmax(np.bincount(t.ravel())[t[:, 0]] > 1))
        data["p"] = np.concatenate([p, p[:, [t[j, 0]]]], axis=1)
        t[j, 0] = p.shape[1]
        data["t"] = t
        np.savez(last, **data)
    with caplog.at_level("WARNING", logger="fem_adapt"):
        resumed = adapt(case.problem, case.mesh, rounds=5, out=tmp_path, resume=True)
    assert f"cannot read {last}" in caplog.text and "trying the round before" in caplog.text
    full = adapt(case.problem, case.mesh, rounds=5)
    assert strip(resumed.rows) == strip(full.rows)
    # Every saved round damaged: one error naming the files, at the last round.
    for path in (tmp_path / "state").glob("round_*.npz"):
        path.write_bytes(b"junk")
    caplog.clear()
    with (
        caplog.at_level("WARNING", logger="fem_adapt"),
        pytest.raises(AdaptError, match="cannot read any saved round") as info,
    ):
        adapt(case.problem, case.mesh, rounds=7, out=tmp_path, resume=True)
    assert info.value.stage == "resume" and info.value.round > 0
    # Junk is no npz archive (numpy's own words had said it holds Python objects).
    assert "(it is no npz archive)" in caplog.text and "Python objects" not in caplog.text


def test_the_loop_takes_the_stable_steps_gap(case, tmp_path):
    from fem_adapt.adapt import AdaptOptions, _options_json

    result = adapt(case.problem, case.mesh, rounds=3, out=tmp_path, gap=0.05)
    options = json.loads((tmp_path / "history.json").read_text())["options"]
    assert options["gap"] == 0.05 and options["refine"] == "stable"
    assert all(r["splits"] is None or r["splits"] > 0 for r in result.rows)
    with pytest.raises(AdaptError, match="gap: saved 0.05, this run 0.0$"):
        adapt(case.problem, case.mesh, rounds=4, out=tmp_path, resume=True)
    assert len(adapt(case.problem, case.mesh, rounds=4, out=tmp_path, resume=True, gap=0.05).rows)
    # Without a gap the saved options read as before the option existed: old runs resume.
    assert "gap" not in json.loads(_options_json(AdaptOptions(), case.problem))["options"]
    with pytest.raises(InvalidProblemError, match="stable refinement step's tolerance"):
        adapt(case.problem, case.mesh, rounds=2, refine="simple", gap=0.01)
    with pytest.raises(InvalidProblemError, match="gap must be a relative tolerance"):
        adapt(case.problem, case.mesh, rounds=2, gap=1.5)


def test_cli_run_gap(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "lshape", "--out", str(out), "--rounds", "3", "--gap", "0.02"]) == 0
    assert json.loads((out / "history.json").read_text())["options"]["gap"] == 0.02
    assert main(["run", "lshape", "--out", str(out), "--simple", "--gap", "0.02"]) == 2
    assert "--gap is the stable refinement's tolerance" in capsys.readouterr().err
    assert main(["run", "lshape", "--out", str(out), "--uniform", "--gap", "0.02"]) == 2
    assert "--gap would do nothing" in capsys.readouterr().err


def test_the_first_mesh_gets_its_facets_from_its_topology_and_nothing_else_changes(monkeypatch):
    from skfem import MeshQuad1

    import fem_adapt.adapt as adapt_module

    shared_ones = []
    plain = adapt_module.share_facets

    def spy(mesh, *args, **kwargs):
        done = plain(mesh, *args, **kwargs)
        if done:
            shared_ones.append(mesh)
        return done

    monkeypatch.setattr(adapt_module, "share_facets", spy)
    fresh = make_case("Q1")
    shared = adapt(fresh.problem, fresh.mesh, rounds=3)
    # The loop set them from the topology (scikit-fem had built its own, np.unique) ...
    assert any(m is fresh.mesh for m in shared_ones)
    own = MeshQuad1(fresh.mesh.p.copy(), fresh.mesh.t.copy())
    for name in ("facets", "t2f", "f2t"):
        np.testing.assert_array_equal(getattr(fresh.mesh, name), getattr(own, name))
    # ... and a run on a mesh whose facets scikit-fem built itself is the same run.
    built = make_case("Q1")
    assert built.mesh.facets.shape[0] == 2  # scikit-fem builds them here
    assert strip(adapt(built.problem, built.mesh, rounds=3).rows) == strip(shared.rows)
