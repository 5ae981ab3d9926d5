"""A second process for the matchings of one search (the machine's second core).

A stable round's branch and bound matches the large components of its strip
graph again and again, one after the other; their fusion-blossom solves hold
the GIL, so threads do not overlap them. :class:`MatchingWorker` is a child
process (a fresh interpreter given the caller's ``sys.path``, so that it
imports the same ``fem_adapt``; nothing of the caller's ``__main__`` runs
again, and no fork copies the caller's memory) that keeps
:class:`~fem_adapt.tjoin.TJoinSession` objects of its own: the caller sends a
component's graph once, then each solve's changed weights and parities, and
matches its other components meanwhile (:class:`RemoteSession`).

The protocol is length-prefixed pickles over the child's stdin and a copy of
its stdout, taken before anything is imported (the child's own stdout goes to
stderr, so that nothing it prints can break the stream). Requests carry a
ticket, and a reply to a ticket that nobody waited for still counts. A worker
that dies, breaks the protocol, or is interrupted within a message is given
up: its sessions are rebuilt in the caller's process, which gives the same
minima. One thread per process uses a worker; a forked child of the caller
gets a worker of its own.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import pickle
import signal
import struct
import subprocess
import sys
from collections.abc import Callable

import numpy as np

log = logging.getLogger(__name__)

__all__ = [
    "MatchingWorker",
    "RemoteSession",
    "WorkerLost",
    "shared_worker",
    "flush_shared_worker",
    "close_shared_worker",
    "cpu_count",
]

_HEADER = struct.Struct("<Q")
_MAX_MESSAGE = 1 << 40
_PATH_VARIABLE = "FEM_ADAPT_WORKER_PATH"
# The child's first statements: keep the real stdout for the stream, send
# fd 1 to stderr, take the caller's sys.path, and only then import.
_BOOTSTRAP = (
    "import os, sys, json; out = os.fdopen(os.dup(1), 'wb'); os.dup2(2, 1); "
    f"sys.path[:] = json.loads(os.environ['{_PATH_VARIABLE}']); "
    "from fem_adapt.matchworker import _main; _main(out)"
)


class WorkerLost(Exception):
    """The worker process died, broke the protocol, or was given up."""


_CGROUP = "/sys/fs/cgroup"


def _cgroup_cpus(root: str = _CGROUP, membership: str = "/proc/self/cgroup") -> float | None:
    """The CPU quota of this process's cgroup in cores (cgroup v2 ``cpu.max``,
    else v1 ``cpu.cfs_quota_us`` over ``cpu.cfs_period_us``), or None if
    there is none or it cannot be read.

    A container limited to one core may still see every core of its host in
    its affinity mask; a worker there would only take turns with the caller.
    """

    def read(path: str) -> str | None:
        try:
            with open(path) as f:
                return f.read().strip()
        except (OSError, UnicodeDecodeError):
            return None

    def ratio(quota: str, period: str) -> float | None:
        try:
            q, p = float(quota), float(period)
        except ValueError:
            return None
        return q / p if q > 0 and p > 0 else None

    own = ""
    for line in (read(membership) or "").splitlines():
        if line.startswith("0::"):
            own = line[3:].strip("/")
    # The process's own cgroup and the root (a container's view of its own): the
    # tighter limit holds, as a parent's quota caps its children's.
    quotas = []
    for folder in dict.fromkeys([os.path.join(root, own), root]):
        fields = (read(os.path.join(folder, "cpu.max")) or "").split()
        if len(fields) == 2 and fields[0] != "max":
            quotas.append(ratio(*fields))
    quotas = [q for q in quotas if q is not None]
    if quotas:
        return min(quotas)
    quota = read(os.path.join(root, "cpu", "cpu.cfs_quota_us"))
    period = read(os.path.join(root, "cpu", "cpu.cfs_period_us"))
    return None if quota is None or period is None else ratio(quota, period)


def cpu_count() -> int:
    """Cores this process may run on: its affinity mask, capped by its cgroup's
    CPU quota (rounded down, at least 1)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        cores = os.cpu_count() or 1
    quota = _cgroup_cpus()
    if quota is not None:
        cores = min(cores, max(1, int(quota + 1e-9)))
    return cores


class _no_sigpipe:
    """Writes to a dead worker raise BrokenPipeError instead of ending this process.

    Python ignores SIGPIPE, but libraries may set it back to its default
    (gmsh.initialize does), which ends the process at the first write into a
    closed pipe. The signal is blocked in this thread around the write, and
    one it raised is taken out before the mask is restored.
    """

    def __enter__(self):
        self._mask = getattr(signal, "pthread_sigmask", None)
        if self._mask is not None:
            self._old = self._mask(signal.SIG_BLOCK, {signal.SIGPIPE})
        return self

    def __exit__(self, *exc):
        if self._mask is not None and signal.SIGPIPE not in self._old:
            if signal.SIGPIPE in signal.sigpending():
                signal.sigwait({signal.SIGPIPE})
            self._mask(signal.SIG_SETMASK, self._old)
        return False


def _send(stream, message) -> None:
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    with _no_sigpipe():
        stream.write(_HEADER.pack(len(data)))
        stream.write(data)
        stream.flush()


def _receive(stream):
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        raise EOFError
    (size,) = _HEADER.unpack(head)
    if size > _MAX_MESSAGE:  # text in the stream (a header of printable bytes is huge)
        raise pickle.UnpicklingError(f"a message of {size} bytes: not the worker's stream")
    data = stream.read(size)
    if len(data) < size:
        raise EOFError
    return pickle.loads(data)


class MatchingWorker:
    """A child process that keeps T-join sessions and solves them on request.

    Started by :meth:`warm` or at the first request. :meth:`open` registers a
    session's graph, :meth:`submit` sends a solve and returns its ticket,
    :meth:`receive` waits for that ticket's reply; :meth:`drop` lets the worker
    forget a session (sent with the next request or :meth:`flush`, since a
    finalizer must not write into a half-sent message). Not thread-safe: one
    thread of one process uses it (another process gets :class:`WorkerLost`).
    """

    def __init__(self):
        self._proc: subprocess.Popen | None = None
        self._owner = os.getpid()
        self._next_key = 0
        self._next_ticket = 0
        self._read = 0  # replies to tickets below this have been read
        self._drops: list[int] = []
        # key -> the session's last T-join, as the worker has it (replies are
        # the edges that changed, and a skipped reply must still count).
        self._used: dict[int, np.ndarray] = {}
        self.broken = False

    def _start(self) -> None:
        if not sys.executable:
            raise OSError("no Python executable to start a worker with")
        env = dict(os.environ)
        # This fem_adapt's own folder first: relative entries of sys.path may
        # mean another folder now than when it was imported.
        here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        path = [here] + [os.path.abspath(p) for p in sys.path if isinstance(p, str)]
        env[_PATH_VARIABLE] = json.dumps(path)
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _BOOTSTRAP],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            # Ctrl-C goes to the caller alone, who decides; the worker ends when
            # its input closes.
            start_new_session=os.name == "posix",
        )

    def _usable(self) -> None:
        if self.broken:
            raise WorkerLost("the matching worker was given up")
        if os.getpid() != self._owner:  # a forked child: the pipes are its parent's
            raise WorkerLost("the matching worker belongs to another process")

    def warm(self) -> None:
        """Start the process now (it imports for half a second), without waiting."""
        if self._proc is None and not self.broken and os.getpid() == self._owner:
            try:
                self._start()
            except Exception:  # noqa: BLE001 - no process to be had: solve here
                self.broken = True

    def _request(self, message) -> None:
        self._usable()
        try:
            if self._proc is None:
                self._start()
            if self._drops:
                drops, self._drops = self._drops, []
                for key in drops:
                    self._used.pop(key, None)
                _send(self._proc.stdin, ("drop", drops))
            if message is not None:
                _send(self._proc.stdin, message)
        except Exception as exc:  # broken pipe, closed file, a message that does not pickle
            self._give_up()
            raise WorkerLost(repr(exc)) from None
        except BaseException:
            self._give_up()  # interrupted within a message: the stream cannot be trusted
            raise

    def _give_up(self) -> None:
        self.broken = True
        proc, self._proc = self._proc, None
        if proc is not None and os.getpid() == self._owner:
            log.warning("matching worker lost (exit code %s); solving in this process", proc.poll())
            proc.kill()
            for stream in (proc.stdin, proc.stdout):
                try:
                    with _no_sigpipe():  # closing flushes what a failed write left
                        stream.close()
                except OSError:
                    pass
            proc.wait()

    def open(self, graph, scale: int, localize: bool) -> int:
        """Register a session on ``graph``.

        Parameters
        ----------
        graph : StripGraph
            The component's edges, first weights and T.
        scale, localize
            As for :class:`~fem_adapt.tjoin.TJoinSession`.

        Returns
        -------
        int
            The session's key.
        """
        key = self._next_key
        self._next_key += 1
        self._request(("open", key, graph, int(scale), bool(localize)))
        self._used[key] = np.zeros(graph.u.size, dtype=bool)
        return key

    def submit(self, key: int, moved: np.ndarray, weight: np.ndarray, nodes: np.ndarray, odd):
        """Send one solve of session ``key``.

        Parameters
        ----------
        key : int
        moved, weight : arrays
            The edges whose weight changed since the session's last solve, and
            their weights.
        nodes, odd : arrays
            The nodes whose parity changed, and their parities.

        Returns
        -------
        int
            The ticket for :meth:`receive`.
        """
        ticket = self._next_ticket
        self._next_ticket += 1  # before sending: an interrupted send gives the worker up
        self._request(("solve", ticket, key, moved, weight, nodes, odd))
        return ticket

    def receive(self, ticket: int) -> np.ndarray:
        """The T-join of ``ticket``: a (K,) bool mask over the session's edges.

        Replies to earlier tickets that nobody waited for (an interrupted
        caller) are read first and kept in their sessions' T-joins. Raises
        what the session raised in the worker, or :class:`WorkerLost`.
        """
        self._usable()
        if self._proc is None or not self._read <= ticket < self._next_ticket:
            self._give_up()
            raise WorkerLost(f"no reply to wait for: ticket {ticket}, read up to {self._read}")
        try:
            while True:
                answer, key, status, payload = _receive(self._proc.stdout)
                if answer != self._read:
                    raise pickle.UnpicklingError(f"reply {answer}, expected {self._read}")
                self._read = answer + 1
                used = self._used.get(key)
                if status == "ok" and used is not None:
                    used[payload] ^= True
                if answer == ticket:
                    break
        except Exception as exc:  # a dead worker, a damaged stream
            self._give_up()
            raise WorkerLost(repr(exc)) from None
        except BaseException:
            self._give_up()  # interrupted within a reply
            raise
        if status == "ok":
            return used.copy()
        raise payload

    def drop(self, key: int) -> None:
        """Let the worker forget session ``key`` (with the next request)."""
        self._drops.append(key)

    def flush(self) -> None:
        """Send the drops now (a search's solvers would otherwise stay in the
        worker's memory until the next search)."""
        if self._drops and self._proc is not None and not self.broken:
            try:
                self._request(None)
            except WorkerLost:
                pass

    def close(self) -> None:
        """End the worker; the object is not used again."""
        self.broken = True
        proc, self._proc = self._proc, None
        if proc is None or os.getpid() != self._owner:
            return
        if self._read < self._next_ticket:  # it may be busy with solves nobody waits for
            proc.kill()
        try:
            with _no_sigpipe():
                proc.stdin.close()
            proc.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):  # pragma: no cover
            proc.kill()
            proc.wait()
        finally:
            proc.stdout.close()


_SHARED: MatchingWorker | None = None


def shared_worker() -> MatchingWorker:
    """The process-wide worker (one per process: the machine has two cores)."""
    global _SHARED
    if _SHARED is None or _SHARED.broken or _SHARED._owner != os.getpid():
        _SHARED = MatchingWorker()
    return _SHARED


def flush_shared_worker() -> None:
    """Let the shared worker free the sessions nobody holds any more."""
    if _SHARED is not None and _SHARED._owner == os.getpid():
        _SHARED.flush()


@atexit.register
def close_shared_worker() -> None:
    """End the shared worker, if one was started."""
    global _SHARED
    if _SHARED is not None:
        _SHARED.close()
        _SHARED = None


class RemoteSession:
    """A :class:`~fem_adapt.tjoin.TJoinSession` kept in a :class:`MatchingWorker`.

    Parameters
    ----------
    worker : MatchingWorker
    g : StripGraph
        The component's edges, first weights and T (kept here too, for
        :meth:`~fem_adapt.tjoin.TJoinCache._near` and for a rebuild here).
    scale, localize
        As for :class:`~fem_adapt.tjoin.TJoinSession`.

    ``start(weight, odd)`` sends the solve and returns the function that waits
    for its T-join, so that the caller can match other components meanwhile.
    If the worker is lost, the session is rebuilt here (``rebuilt_here``) and
    solves go on in this process.
    """

    _key: int | None = None

    def __init__(self, worker: MatchingWorker, g, scale: int, localize: bool = True):
        self.g, self.q, self.localize = g, int(scale), localize
        self._worker = worker
        self._local = None
        self.rebuilt_here = 0
        # What the worker's session holds (a solve sends only what changed: a
        # Lagrangian step moves a few weights of a large component, and whole
        # arrays through the pipes cost as much as the matching).
        self._weight = g.weight.copy()
        self._odd = g.odd.copy()

    @property
    def remote(self) -> bool:
        """Whether the solves still go to the worker."""
        return self._local is None and not self._worker.broken

    def __del__(self):
        worker = getattr(self, "_worker", None)
        if self._key is not None and worker is not None and not worker.broken:
            worker.drop(self._key)

    def _here(self):
        from .tjoin import TJoinSession

        if self._local is None:
            self.rebuilt_here += 1
            self._local = TJoinSession(self.g, self.q, localize=self.localize)
        return self._local

    def start(self, weight: np.ndarray, odd: np.ndarray) -> Callable[[], np.ndarray]:
        """Send a solve; returns the function that gives its T-join."""
        if self._local is None:
            try:
                if self._key is None:
                    self._key = self._worker.open(self.g, self.q, self.localize)
                moved = np.flatnonzero(weight != self._weight)
                flipped = np.flatnonzero(odd != self._odd)
                ticket = self._worker.submit(self._key, moved, weight[moved], flipped, odd[flipped])
                self._weight[moved] = weight[moved]
                self._odd[flipped] = odd[flipped]
            except WorkerLost:
                pass
            except BaseException:
                # Interrupted between the send and the mirror: they may differ.
                self._worker._give_up()
                raise
            else:

                def finish() -> np.ndarray:
                    try:
                        return self._worker.receive(ticket)
                    except WorkerLost:
                        return self._here().solve(weight, odd)

                return finish
        here = self._here()
        return lambda: here.solve(weight, odd)

    def solve(self, weight: np.ndarray, odd: np.ndarray) -> np.ndarray:
        """A minimum T-join, as :meth:`TJoinSession.solve <fem_adapt.tjoin.TJoinSession.solve>`."""
        return self.start(weight, odd)()


def _error_reply(ticket: int, key: int, exc: BaseException) -> tuple:
    """The reply carrying ``exc``, if it survives pickling both ways (a custom
    exception may not); a RuntimeError naming it otherwise."""
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:  # noqa: BLE001 - replaced by a plain error
        exc = RuntimeError(f"matching worker: {exc!r}")
    return (ticket, key, "error", exc)


def _serve(inp, out) -> None:
    import queue
    import threading

    from .tjoin import TJoinSession

    # Requests are read as they come, whatever the main loop is doing: the
    # caller may be writing its next request while this process writes a reply,
    # and with both pipes full each would wait for the other.
    requests: queue.SimpleQueue = queue.SimpleQueue()

    def read() -> None:
        try:
            while True:
                requests.put(_receive(inp))
        except BaseException:  # noqa: BLE001 - EOF, or a stream this process cannot read
            requests.put(None)

    threading.Thread(target=read, daemon=True).start()
    # key -> [session, weights, T, last T-join], as the caller's RemoteSession has them
    sessions: dict[int, list] = {}
    while True:
        message = requests.get()
        if message is None:
            return
        op = message[0]
        if op == "open":
            _, key, graph, scale, localize = message
            session = TJoinSession(graph, scale, localize=localize)
            sessions[key] = [
                session,
                graph.weight.copy(),
                graph.odd.copy(),
                np.zeros(graph.u.size, dtype=bool),
            ]
        elif op == "drop":
            for key in message[1]:
                sessions.pop(key, None)
        elif op == "solve":
            _, ticket, key, moved, values, nodes, parity = message
            entry = sessions[key]
            session, weight, odd, last = entry
            weight[moved] = values
            odd[nodes] = parity
            used = None
            try:
                # (The session reads these arrays and keeps copies, never them.)
                used = session.solve(weight, odd)
                reply = (ticket, key, "ok", np.flatnonzero(used ^ last))
            except Exception as exc:  # noqa: BLE001 - sent back to the caller, who raises it
                reply = _error_reply(ticket, key, exc)
            try:
                _send(out, reply)
            except OSError:  # the caller is gone
                return
            if used is not None:
                entry[3] = used
        else:  # pragma: no cover - protocol error
            raise RuntimeError(f"matching worker: unknown request {op!r}")


def _main(out) -> None:  # pragma: no cover - runs in the child process
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.stdout = sys.stderr
    _serve(sys.stdin.buffer, out)
