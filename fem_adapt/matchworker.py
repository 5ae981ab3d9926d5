"""A second process for the matchings of one search (the machine's second core).

A stable round's branch and bound matches the large components of its strip
graph again and again, one after the other; their fusion-blossom solves hold
the GIL, so threads do not overlap them. :class:`MatchingWorker` is a child
process (``python -m fem_adapt.matchworker``, so nothing of the caller's
``__main__`` runs again, and no fork copies the caller's memory) that keeps
:class:`~fem_adapt.tjoin.TJoinSession` objects of its own: the caller sends a
component's graph once, then each solve's weights and T, and does its other
components' matchings meanwhile (:class:`RemoteSession`).

The protocol is length-prefixed pickles over the child's stdin and a copy of
its stdout (the child's own stdout goes to stderr, so that nothing it prints
can break the stream). Every request that expects a reply carries a sequence
number, so a caller interrupted between a request and its reply skips the
stale reply later. A worker that dies or stops answering is given up: its
sessions are rebuilt in the caller's process, which gives the same minima.
"""

from __future__ import annotations

import atexit
import logging
import os
import pickle
import signal
import struct
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = [
    "MatchingWorker",
    "RemoteSession",
    "shared_worker",
    "flush_shared_worker",
    "close_shared_worker",
    "cpu_count",
]

_HEADER = struct.Struct("<Q")


class WorkerLost(Exception):
    """The worker process died or broke the protocol."""


def cpu_count() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def _send(stream, message) -> None:
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    with _no_sigpipe():
        stream.write(_HEADER.pack(len(data)))
        stream.write(data)
        stream.flush()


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


def _receive(stream):
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        raise EOFError
    (size,) = _HEADER.unpack(head)
    data = stream.read(size)
    if len(data) < size:
        raise EOFError
    return pickle.loads(data)


class MatchingWorker:
    """A child process that keeps T-join sessions and solves them on request.

    Started at the first request. ``open`` registers a session's graph,
    ``submit`` sends a solve and returns its ticket, ``receive`` waits for
    that ticket's reply. Sessions are dropped with ``drop`` (sent with the
    next request: a finalizer must not write into a half-sent message).
    """

    def __init__(self):
        self._proc: subprocess.Popen | None = None
        self._next_key = 0
        self._next_ticket = 0
        self._read = 0  # replies to tickets below this have been read
        self._drops: list[int] = []
        # key -> the session's last T-join, as the worker has it (replies are
        # the edges that changed, and a skipped reply must still count).
        self._used: dict[int, np.ndarray] = {}
        self.broken = False

    def _start(self) -> None:
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "fem_adapt.matchworker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )

    def warm(self) -> None:
        """Start the process now (it imports for half a second), without waiting."""
        if self._proc is None and not self.broken:
            try:
                self._start()
            except OSError:  # pragma: no cover - no process to be had
                self.broken = True

    def _request(self, message) -> None:
        if self.broken:
            raise WorkerLost("the matching worker was given up")
        try:
            if self._proc is None:
                self._start()
            if self._drops:
                drops, self._drops = self._drops, []
                for key in drops:
                    self._used.pop(key, None)
                _send(self._proc.stdin, ("drop", drops))
            _send(self._proc.stdin, message)
        except (OSError, ValueError) as exc:  # broken pipe, closed file
            self._give_up()
            raise WorkerLost(str(exc)) from None
        except BaseException:
            # Interrupted within a message: the stream cannot be trusted.
            self._give_up()
            raise

    def _give_up(self) -> None:
        self.broken = True
        proc, self._proc = self._proc, None
        if proc is not None:
            log.warning("matching worker lost (exit code %s); solving in this process", proc.poll())
            for stream in (proc.stdin, proc.stdout):
                try:
                    with _no_sigpipe():  # closing flushes what a failed write left
                        stream.close()
                except OSError:
                    pass
            proc.kill()
            proc.wait()

    def open(self, graph, scale: int, localize: bool) -> int:
        """Register a session on ``graph``; returns its key."""
        key = self._next_key
        self._next_key += 1
        self._request(("open", key, graph, int(scale), bool(localize)))
        self._used[key] = np.zeros(graph.u.size, dtype=bool)
        return key

    def submit(self, key: int, moved: np.ndarray, weight: np.ndarray, flipped: np.ndarray) -> int:
        """Send one solve of session ``key``: the weights at edges ``moved`` and the
        nodes whose parity ``flipped`` since its last solve. Returns the ticket
        for :meth:`receive`."""
        ticket = self._next_ticket
        self._request(("solve", ticket, key, moved, weight, flipped))
        self._next_ticket += 1
        return ticket

    def receive(self, ticket: int) -> np.ndarray:
        """The T-join of ticket ``ticket`` (a (K,) bool mask). Replies of earlier
        tickets that nobody waited for (an interrupted caller) are read first.

        Raises what the session raised in the worker, or :class:`WorkerLost`.
        """
        if self.broken or self._proc is None:
            raise WorkerLost("the matching worker was given up")
        if ticket < self._read:  # pragma: no cover - invariant
            from .errors import SolverError

            raise SolverError(f"internal error: the worker's reply {ticket} was read before")
        while True:
            try:
                answer, key, status, payload = _receive(self._proc.stdout)
            except (EOFError, OSError, pickle.UnpicklingError) as exc:
                self._give_up()
                raise WorkerLost(repr(exc)) from None
            except BaseException:
                self._give_up()  # interrupted within a reply
                raise
            self._read = answer + 1
            used = self._used.get(key)
            if status == "ok" and used is not None:
                used[payload] ^= True
            if answer == ticket:
                break
        if status == "ok":
            return used.copy()
        raise payload

    def drop(self, key: int) -> None:
        self._drops.append(key)

    def flush(self) -> None:
        """Send the drops now (a search's solvers would otherwise stay in the
        worker's memory until the next search)."""
        if self._drops and self._proc is not None and not self.broken:
            try:
                self._request(("drop", []))
            except WorkerLost:
                pass

    def close(self) -> None:
        """End the worker (it exits when its input closes)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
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
    if _SHARED is None or _SHARED.broken:
        _SHARED = MatchingWorker()
    return _SHARED


def flush_shared_worker() -> None:
    """Let the shared worker free the sessions nobody holds any more."""
    if _SHARED is not None:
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

    ``start(weight, odd)`` sends the solve and returns the function that waits
    for its T-join, so that the caller can match other components meanwhile.
    If the worker is lost, the session is rebuilt here and solves go on in
    this process.
    """

    remote = True

    def __init__(self, worker: MatchingWorker, g, scale: int, localize: bool = True):
        self.g, self.q, self.localize = g, int(scale), localize
        self._worker = worker
        self._key: int | None = None
        self._local = None
        self.fallbacks = 0
        # What the worker's session holds (a solve sends only what changed: a
        # Lagrangian step moves a few weights of a large component, and whole
        # arrays through the pipes cost as much as the matching).
        self._weight = g.weight.copy()
        self._odd = g.odd.copy()

    def __del__(self):
        if self._key is not None and not self._worker.broken:
            self._worker.drop(self._key)

    def _here(self):
        from .tjoin import TJoinSession

        if self._local is None:
            self.fallbacks += 1
            self._local = TJoinSession(self.g, self.q, localize=self.localize)
        return self._local

    def start(self, weight: np.ndarray, odd: np.ndarray) -> Callable[[], np.ndarray]:
        if self._local is None:
            try:
                if self._key is None:
                    self._key = self._worker.open(self.g, self.q, self.localize)
                moved = np.flatnonzero(weight != self._weight)
                flipped = np.flatnonzero(odd != self._odd)
                ticket = self._worker.submit(self._key, moved, weight[moved], flipped)
                self._weight[moved] = weight[moved]
                self._odd[flipped] = odd[flipped]
            except WorkerLost:
                pass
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
        return self.start(weight, odd)()


def _serve(inp, out) -> None:
    import queue
    import threading

    from .tjoin import TJoinSession

    # Requests are read as they come, whatever the main loop is doing: the
    # caller may be writing its next request while this process writes a reply,
    # and with both pipes full each would wait for the other.
    requests: queue.SimpleQueue = queue.SimpleQueue()

    def read() -> None:
        while True:
            try:
                requests.put(_receive(inp))
            except (EOFError, OSError):
                requests.put(None)
                return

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
            _, ticket, key, moved, values, flipped = message
            entry = sessions[key]
            session, weight, odd, last = entry
            weight[moved] = values
            odd[flipped] ^= True
            try:
                used = session.solve(weight, odd)
                reply = (ticket, key, "ok", np.flatnonzero(used ^ last))
                entry[3] = used
            except Exception as exc:  # noqa: BLE001 - sent back to the caller, who raises it
                reply = (ticket, key, "error", exc)
            try:
                _send(out, reply)
            except (pickle.PicklingError, TypeError, AttributeError) as exc:
                _send(out, (ticket, key, "error", RuntimeError(f"matching worker: {exc!r}")))
            except OSError:  # the caller is gone
                return
        else:  # pragma: no cover - protocol error
            raise RuntimeError(f"matching worker: unknown request {op!r}")


def _main() -> None:  # pragma: no cover - runs in the child process
    # Ctrl-C reaches the whole process group: the caller decides, the worker
    # ends when its input closes.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # whatever the child prints goes to stderr, not into the stream
    sys.stdout = sys.stderr
    _serve(sys.stdin.buffer, out)


if __name__ == "__main__":  # pragma: no cover
    _main()
