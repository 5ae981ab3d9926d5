"""The matching worker process: the same T-joins as matching in this process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_stable import _circle_front_problem, _two_fronts
from test_tjoin_session import _brute_force, _strip_graph, graphs

import fem_adapt.tjoin as tjoin
from fem_adapt.errors import InvalidProblemError
from fem_adapt.matchworker import MatchingWorker, RemoteSession, shared_worker
from fem_adapt.stable import evaluate_stable, solve_stable_tjoin
from fem_adapt.stripgraph import StripGraph
from fem_adapt.tjoin import TJoinCache, TJoinSession, _Unmatchable


def _solve_or_error(solver, weight, odd, near=None):
    try:
        return solver.solve(weight, odd, near=near)
    except _Unmatchable as exc:
        return f"unmatchable {sorted(exc.faces.tolist())}"


@settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck))
@given(graphs(), st.sampled_from([1.0, 1e9]), st.sampled_from([None, 1.0]))
def test_cache_with_a_worker_equals_the_cache_without(graph, share, near):
    """About half the nodes (share 1) or all but one component (1e9) in the
    worker: the same T-join at every solve, exact or near, and the same
    unmatchable ones (the same faces named)."""
    n_nodes, u, v, steps = graph
    g = _strip_graph(graph)
    here = TJoinCache(g, 4, large=1)
    worker = shared_worker()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tjoin, "_REMOTE_SHARE", share)
        there = TJoinCache(g, 4, large=1, worker=worker, remote=1)
        for weight, odd in steps + steps[::-1]:
            for step in (near, None):
                a = _solve_or_error(here, weight, odd, step)
                b = _solve_or_error(there, weight, odd, step)
                if isinstance(a, str) or isinstance(b, str):
                    assert a == b
                    continue
                assert np.array_equal(a, b)
                if step is None:
                    best = _brute_force(u, v, weight, odd, n_nodes)
                    assert float(weight[b].sum()) == pytest.approx(best)
    assert not worker.broken
    kept = [s for _, _, s in there.sessions.values()]
    assert all(s.rebuilt_here == 0 for s in kept if isinstance(s, RemoteSession))
    if kept:  # (the largest component goes to the worker)
        assert any(s.remote for s in kept)


def _two_component_graph(rng, n=40):
    """Two paths of ``n`` nodes each with boundary edges at both ends."""
    u, v = [], []
    b = 2 * n
    for start in (0, n):
        nodes = np.arange(start, start + n)
        u += nodes[:-1].tolist() + [nodes[0], nodes[-1]]
        v += nodes[1:].tolist() + [b, b]
    u, v = np.array(u), np.array(v)
    odd = np.zeros(b + 1, dtype=bool)
    odd[rng.choice(b, 10, replace=False)] = True
    weight = rng.integers(1, 5, u.size).astype(float)
    g = StripGraph(b + 1, u, v, weight, np.arange(u.size), np.zeros(u.size, np.int64), odd)
    return g


def test_a_lost_worker_gives_way_to_this_process():
    _lose_the_worker()


def test_a_lost_worker_with_sigpipe_at_its_default():
    """gmsh.initialize sets SIGPIPE to its default, where an unguarded write into
    the dead worker's pipe ends the process (in a child here, so that a failure
    is a failed test and not a dead test run)."""
    code = (
        "import signal, sys; signal.signal(signal.SIGPIPE, signal.SIG_DFL); "
        f"sys.path[:0] = {[str(Path(__file__).parent)]!r}; "
        "from test_matchworker import _lose_the_worker; _lose_the_worker(); print('done')"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip().endswith("done"), run.stderr[-2000:]


def _lose_the_worker():
    rng = np.random.default_rng(1)
    g = _two_component_graph(rng)
    worker = MatchingWorker()
    here = TJoinCache(g, 1, large=2)
    there = TJoinCache(g, 1, large=2, worker=worker, remote=2)
    weights = [g.weight, g.weight[::-1].copy(), np.roll(g.weight, 3)]
    assert np.array_equal(here.solve(weights[0], g.odd), there.solve(weights[0], g.odd))
    assert any(s.remote for _, _, s in there.sessions.values())
    worker._proc.kill()
    worker._proc.wait()
    for w in weights[1:]:
        assert np.array_equal(here.solve(w, g.odd), there.solve(w, g.odd))
    assert worker.broken
    lost = [s for _, _, s in there.sessions.values() if isinstance(s, RemoteSession)]
    assert lost and all(s.rebuilt_here == 1 and not s.remote for s in lost)


def test_replies_nobody_waited_for_still_count():
    """A caller interrupted between a request and its reply: the next reply is
    the right T-join all the same (the skipped one's changes are applied)."""
    rng = np.random.default_rng(2)
    g = _two_component_graph(rng)
    worker = MatchingWorker()
    try:
        remote = RemoteSession(worker, g, 1, localize=False)
        local = TJoinSession(g, 1, localize=False)
        w1, w2 = g.weight * 2, g.weight[::-1] * 2
        odd2 = g.odd.copy()
        odd2[np.flatnonzero(~g.odd[:-1])[:2]] = True
        remote.start(w1, g.odd)  # never collected
        second = remote.start(w2, odd2)
        local.solve(w1, g.odd)
        assert np.array_equal(second(), local.solve(w2, odd2))
        assert np.array_equal(remote.solve(w1, g.odd), local.solve(w1, g.odd))
    finally:
        worker.close()


def test_an_unmatchable_solve_in_the_worker_raises_here_and_the_next_one_works():
    u = np.array([0, 1])
    v = np.array([1, 3])
    odd = np.array([True, False, True, False])  # node 2 has no edge at all
    g = StripGraph(4, u, v, np.ones(2), np.arange(2), np.zeros(2, np.int64), odd)
    worker = MatchingWorker()
    try:
        remote = RemoteSession(worker, g, 1, localize=False)
        with pytest.raises(_Unmatchable):
            remote.solve(np.ones(2), odd)
        fine = np.array([True, False, False, False])
        assert remote.solve(np.ones(2), fine).tolist() == [True, True]
        assert not worker.broken
    finally:
        worker.close()


@pytest.mark.parametrize("case", ["two fronts", "circle front"])
def test_stable_search_in_two_processes_equals_one(monkeypatch, case):
    """Same refinement, bound and nodes (the worker runs the same sessions)."""
    if case == "two fronts":
        _, _, problem = _two_fronts(10, 0.3, 1.5)
    else:
        problem = _circle_front_problem(16, 1.0, 3)
    monkeypatch.setattr(tjoin, "_LARGE_COMPONENT", 20)
    monkeypatch.setattr(tjoin, "_REMOTE_COMPONENT", 20)
    one = solve_stable_tjoin(problem, parallel=False)
    two = solve_stable_tjoin(problem, parallel=True)
    assert two.info["remote"] >= 1 and one.info["remote"] == 0
    assert one.optimal and two.optimal
    assert np.array_equal(one.split, two.split)
    assert np.array_equal(one.opened, two.opened)
    assert (one.nodes, one.bound, one.objective) == (two.nodes, two.bound, two.objective)
    assert evaluate_stable(problem, two.split, two.opened, two.grid_x)[0] == pytest.approx(
        two.objective
    )


def test_parallel_is_checked():
    _, _, problem = _two_fronts(10, 0.3, 1.5)
    with pytest.raises(InvalidProblemError, match="parallel must be 'auto', True or False"):
        solve_stable_tjoin(problem, parallel="yes")


def test_a_worker_lost_between_request_and_reply_or_interrupted_gives_way():
    """The worker dies while a solve is out, or a reply is interrupted: the
    solve is done here, and so are the next ones."""
    import fem_adapt.matchworker as matchworker

    rng = np.random.default_rng(3)
    g = _two_component_graph(rng)
    local = TJoinSession(g, 1, localize=False)
    for how in ("killed", "interrupted"):
        worker = MatchingWorker()
        remote = RemoteSession(worker, g, 1, localize=False)
        assert np.array_equal(remote.solve(g.weight, g.odd), local.solve(g.weight, g.odd))
        w = g.weight[::-1].copy()
        finish = remote.start(w, g.odd)
        if how == "killed":
            # (Its reply may be in the pipe already: then the next request finds it dead.)
            worker._proc.kill()
            worker._proc.wait()
            assert np.array_equal(finish(), local.solve(w, g.odd))
        else:
            with pytest.MonkeyPatch.context() as mp:

                def interrupted(stream):
                    raise KeyboardInterrupt

                mp.setattr(matchworker, "_receive", interrupted)
                with pytest.raises(KeyboardInterrupt):
                    finish()
        assert np.array_equal(remote.solve(g.weight, g.odd), local.solve(g.weight, g.odd))
        assert worker.broken and not remote.remote
        assert remote.rebuilt_here == 1


def test_a_worker_of_another_process_is_not_used():
    """A forked child holds its parent's worker: it must solve on its own."""
    rng = np.random.default_rng(4)
    g = _two_component_graph(rng)
    worker = MatchingWorker()
    try:
        remote = RemoteSession(worker, g, 1, localize=False)
        worker._owner = -1  # as a forked child sees it
        assert np.array_equal(
            remote.solve(g.weight, g.odd), TJoinSession(g, 1, localize=False).solve(g.weight, g.odd)
        )
        assert remote.rebuilt_here == 1 and worker._proc is None
    finally:
        worker._owner = __import__("os").getpid()
        worker.close()


def test_jobs_all_run_and_the_first_failure_in_order_is_raised():
    ran = []

    def job(i, fail=False, remote=False):
        def start():
            ran.append(("start", i))

            def done():
                ran.append(("done", i))
                if fail:
                    raise ValueError(i)
                return i

            return done

        return remote, start

    jobs = [job(0), job(1, fail=True, remote=True), job(2, fail=True), job(3, remote=True)]
    with pytest.raises(ValueError, match="1"):
        tjoin._run_jobs(jobs)
    assert sorted(i for kind, i in ran if kind == "done") == [0, 1, 2, 3]
    # The remote ones start before any local one runs, and finish after.
    assert ran[:2] == [("start", 1), ("start", 3)] and ran[-2:] == [("done", 1), ("done", 3)]
    assert tjoin._run_jobs([job(0), job(1, remote=True)]) == [0, 1]


def test_parallel_auto_needs_a_large_graph_and_two_cores(monkeypatch):
    import fem_adapt.stable.search as stable

    _, _, problem = _two_fronts(10, 0.3, 1.5)
    monkeypatch.setattr(tjoin, "_LARGE_COMPONENT", 20)
    monkeypatch.setattr(tjoin, "_REMOTE_COMPONENT", 20)
    # Two cores, whatever this machine's count or CPU quota.
    monkeypatch.setattr(stable, "cpu_count", lambda: 2)
    assert solve_stable_tjoin(problem).info["remote"] == 0  # under _PARALLEL_NODES
    monkeypatch.setattr(stable, "_PARALLEL_NODES", 10)
    assert solve_stable_tjoin(problem).info["remote"] >= 1
    monkeypatch.setattr(stable, "cpu_count", lambda: 1)
    assert solve_stable_tjoin(problem).info["remote"] == 0


def test_the_loop_starts_the_worker_a_round_ahead(monkeypatch):
    """stable_refiner warms the worker once the refined mesh is large enough
    for the next round's search to use it (its import overlaps the FE solve)."""
    import fem_adapt.matchworker as matchworker
    import fem_adapt.stable.search as stable
    from fem_adapt.adapt import stable_refiner
    from fem_adapt.meshes import grid

    fresh = MatchingWorker()
    monkeypatch.setattr(matchworker, "_SHARED", fresh)
    monkeypatch.setattr(stable, "cpu_count", lambda: 2)  # whatever this machine's quota
    from fem_adapt import quad_topology

    mesh = grid(6, 6)
    split = np.zeros(quad_topology(mesh.p, mesh.t).n_edges, dtype=bool)
    split[0] = True
    try:
        stable_refiner(1.0)(mesh, split, None, 0)
        assert fresh._proc is None  # 2 x 37 faces are far under _PARALLEL_NODES
        monkeypatch.setattr(stable, "_PARALLEL_NODES", 50)
        stable_refiner(1.0)(mesh, split, None, 0)
        assert fresh._proc is not None and fresh._proc.poll() is None
        monkeypatch.setattr(stable, "cpu_count", lambda: 1)
        assert not stable.warm_worker_for(10**6)
    finally:
        fresh.close()


def test_the_worker_imports_this_fem_adapt_whatever_the_working_directory(tmp_path, monkeypatch):
    """A relative entry of sys.path ('' in a REPL) means another folder after a
    chdir: the worker still imports the caller's fem_adapt, not one found there."""
    fake = tmp_path / "fem_adapt"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise ImportError('not the caller\\'s fem_adapt')\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend("")
    g = _two_component_graph(np.random.default_rng(5))
    worker = MatchingWorker()
    try:
        remote = RemoteSession(worker, g, 1, localize=False)
        local = TJoinSession(g, 1, localize=False)
        assert np.array_equal(remote.solve(g.weight, g.odd), local.solve(g.weight, g.odd))
        assert remote.rebuilt_here == 0 and not worker.broken
    finally:
        worker.close()


def test_text_in_the_stream_is_refused_not_waited_for():
    import io
    import pickle

    from fem_adapt.matchworker import _receive

    with pytest.raises(pickle.UnpicklingError, match="not the worker's stream"):
        _receive(io.BytesIO(b"Hello from a sitecustomize print\n"))


def test_an_interrupt_after_the_send_gives_the_worker_up(monkeypatch):
    """Between a request and the caller's copy of what it sent: the two may
    differ, so the worker is not used again."""
    g = _two_component_graph(np.random.default_rng(6))
    worker = MatchingWorker()
    remote = RemoteSession(worker, g, 1, localize=False)
    local = TJoinSession(g, 1, localize=False)
    assert np.array_equal(remote.solve(g.weight, g.odd), local.solve(g.weight, g.odd))
    submit = worker.submit

    def interrupted(*args):
        submit(*args)
        raise KeyboardInterrupt

    monkeypatch.setattr(worker, "submit", interrupted)
    with pytest.raises(KeyboardInterrupt):
        remote.start(g.weight * 2, g.odd)
    assert worker.broken
    w = g.weight[::-1].copy()
    assert np.array_equal(remote.solve(w, g.odd), local.solve(w, g.odd))


@pytest.mark.parametrize(
    ("files", "expected"),
    [
        ({"cpu.max": "150000 100000"}, 1.5),  # cgroup v2 at the root (a container)
        ({"cpu.max": "max 100000"}, None),
        ({"job/cpu.max": "50000 100000", "cpu.max": "max 100000"}, 0.5),  # its own
        ({"job/cpu.max": "50000 100000", "cpu.max": "300000 100000"}, 0.5),  # the tighter
        ({"job/cpu.max": "300000 100000", "cpu.max": "50000 100000"}, 0.5),
        ({"cpu/cpu.cfs_quota_us": "200000", "cpu/cpu.cfs_period_us": "100000"}, 2.0),  # v1
        ({"cpu/cpu.cfs_quota_us": "-1", "cpu/cpu.cfs_period_us": "100000"}, None),
        ({"cpu.max": "garbage"}, None),
        ({}, None),
    ],
)
def test_cgroup_quota_is_read(tmp_path, files, expected):
    from fem_adapt.matchworker import _cgroup_cpus

    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text + "\n")
    membership = tmp_path / "membership"
    membership.write_text("4:memory:/x\n0::/job\n")
    assert _cgroup_cpus(str(tmp_path), str(membership)) == expected


def test_cpu_count_is_capped_by_the_quota(monkeypatch):
    import fem_adapt.matchworker as mw

    monkeypatch.setattr(mw.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(mw, "_cgroup_cpus", lambda: 1.5)
    assert mw.cpu_count() == 1
    monkeypatch.setattr(mw, "_cgroup_cpus", lambda: 0.2)
    assert mw.cpu_count() == 1
    monkeypatch.setattr(mw, "_cgroup_cpus", lambda: None)
    assert mw.cpu_count() == 4
    monkeypatch.setattr(mw, "_cgroup_cpus", lambda: 8.0)
    assert mw.cpu_count() == 4
