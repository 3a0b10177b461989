"""Calibration: the Jacobian's replays in helper processes.

A forward-difference Jacobian of :class:`twin.studies.identify_problem.Problem` is one replay
of the log per parameter plus one for all windows' θ₀ (and one for all moving windows' θ̇₀,
one for the motor starts): independent of one another. :class:`ReplayPool` runs them on
helper processes, this one handing them out as each helper is free (and replaying itself only
while none is ready yet), each replay computed by the same code on the same candidate, so the
Jacobian is bit for bit the serial one (the caller assembles it in the same order from the
same floats).

* Start method ``spawn``: a helper is a fresh interpreter, whatever threads this process holds
  (a Dask client, a Rerun or OPC UA thread, OpenBLAS' pool); ``fork`` could copy a lock held by
  one of them and deadlock (Python 3.12 warns of it). Its cost, importing the twin (~0.4 s,
  mostly MuJoCo and numpy: not scipy.optimize, which only the fit's process needs), is paid
  on the helper's core while this process goes on alone: a helper gets work only once it has
  said it is ready.
* A Problem is pickled once, without its caches, and sent to a helper the first time it
  replays for it; then each task is one candidate x and one residual vector back.
* Helpers start with SIGINT ignored (Ctrl-C reaches the whole process group: only this process
  handles it, twin.stop) and SIGTERM at its default; :meth:`ReplayPool.close` (always called,
  the pool is a context manager) terminates them, so a signal, an error or a dead helper
  leaves no process behind. A helper that dies is a :class:`PoolFailure` (one line); an error
  a replay raises in a helper (an invalid candidate plant: ScenarioError) is raised here as it
  is.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import signal
import threading
import warnings
from collections import deque
from multiprocessing.connection import wait

import numpy as np

from twin.errors import TwinError
from twin.stop import POLL_S

START_METHOD = "spawn"
# Replay periods (control periods of the grid, summed over the windows, times the replays of
# one Jacobian) below which a fit stays serial: there the helpers' start-up (~0.4 s of CPU each,
# competing with this process for the cores) is not repaid (docs/identify.md, "Parallel
# Jacobian": measured). 6 replays of a 5 s log at 1 kHz; every test log is below it.
POOL_MIN_PERIODS = 30_000
JOIN_S = 2.0    # s a terminated helper may take to go before it is killed


class PoolFailure(TwinError, RuntimeError):
    """A helper process died (killed, out of memory): the fit stopped, nothing is written."""


def default_workers() -> int:
    """Processes replaying at once when none are asked for: one per core."""
    return os.cpu_count() or 1


def _serve(conn, errstate: dict) -> None:
    """A helper: import the replay, say it is ready, then replay candidates until it is
    terminated or the fit's end of the pipe closes."""
    import twin.studies.identify_problem  # noqa: F401  (before "ready": unpickling needs it)
    np.seterr(**errstate)
    problems = {}
    try:
        conn.send(("ready",))
        while True:
            msg = conn.recv()
            if msg[0] == "problem":
                problems[msg[1]] = pickle.loads(msg[2])
                continue
            _, seq, key, x = msg
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    out = ("done", seq, problems[key].replays([x])[0])
                except Exception as e:   # the replay's own error, raised again in the fit
                    out = ("error", seq, _portable(e))
            out += ([(w.category, str(w.message), w.filename, w.lineno) for w in caught],)
            conn.send(out)
    except (EOFError, OSError):    # the fit's process is gone: so is this one
        return


def _portable(e: Exception) -> Exception:
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:
        return PoolFailure(f"a replay failed in a helper process ({type(e).__name__}: {e})")


class _Helper:
    def __init__(self, ctx, errstate):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_serve, args=(child, errstate), daemon=True,
                                name="a-axis identify replay")
        try:
            self.proc.start()
        except BaseException:
            self.conn.close()
            raise
        finally:
            child.close()
        self.ready = False
        self.task = None        # (seq, index) of the candidate it is replaying
        self.sent = set()       # the problems it holds


class ReplayPool:
    """``helpers`` processes replaying a Problem's candidates, this one handing them out."""

    def __init__(self, helpers: int):
        ctx = multiprocessing.get_context(START_METHOD)
        self._helpers: list[_Helper] = []
        self._blobs: dict[int, tuple] = {}     # id(problem) -> (key, problem, pickled)
        self._seq = 0
        self._registry: dict = {}              # the helpers' warnings, each shown once
        errstate = np.geterr()
        old = _ignore_sigint()
        try:
            for _ in range(helpers):
                self._helpers.append(_Helper(ctx, errstate))
        except BaseException:      # e.g. no more processes allowed: none left behind
            self.close()
            raise
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)

    def map(self, prob, xs: list, local) -> list[np.ndarray]:
        """``[local(x) for x in xs]``, replayed by the helpers as each is free; ``local`` here
        only while no helper is ready yet (they are starting; None: wait for them)."""
        key, _, blob = self._blobs.setdefault(
            id(prob), (len(self._blobs), prob, pickle.dumps(prob, pickle.HIGHEST_PROTOCOL)))
        self._seq += 1
        seq, out, todo = self._seq, [None] * len(xs), deque(range(len(xs)))
        self._collect(0, seq, out)
        while True:
            self._hand_out(seq, key, blob, xs, todo)
            if todo and local is not None and not any(h.ready for h in self._helpers):
                i = todo.pop()
                out[i] = local(xs[i])
                self._collect(0, seq, out)
            elif todo or any(h.task is not None for h in self._helpers):
                self._collect(POLL_S, seq, out)
            else:
                return out

    def _hand_out(self, seq, key, blob, xs, todo) -> None:
        for h in self._helpers:
            if h.ready and h.task is None and todo:
                i = todo.popleft()
                try:
                    if key not in h.sent:
                        h.conn.send(("problem", key, blob))
                        h.sent.add(key)
                    h.conn.send(("replay", seq, key, xs[i]))
                except OSError:
                    raise self._died(h) from None
                h.task = (seq, i)

    def _collect(self, timeout, seq, out) -> None:
        """Take what the helpers have sent within ``timeout`` s (0: what is there)."""
        by = {}
        for h in self._helpers:
            by[h.conn] = by[h.proc.sentinel] = h
        for obj in wait(list(by), timeout):
            h = by[obj]
            if obj is h.proc.sentinel:
                if not h.conn.poll():
                    raise self._died(h)
                continue                  # what it sent before it went is read first
            try:
                msg = h.conn.recv()
            except (EOFError, OSError):
                raise self._died(h) from None
            if msg[0] == "ready":
                h.ready = True
                continue
            (_, i), h.task = h.task, None
            if msg[1] != seq:             # left over from a map an error ended
                continue
            for category, text, filename, lineno in msg[3]:
                warnings.warn_explicit(text, category, filename, lineno,
                                       registry=self._registry)
            if msg[0] == "error":
                raise msg[2]
            out[i] = msg[2]

    def _died(self, h: _Helper) -> PoolFailure:
        h.proc.join(JOIN_S)
        code = h.proc.exitcode
        if code is None:
            how = "its pipe closed"
        elif code < 0:
            try:
                how = f"killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"killed by signal {-code}"
        else:
            how = f"exit status {code}"
        if not h.ready:        # before it could say so: its start failed (see its stderr)
            return PoolFailure(f"a replay helper process could not start ({how}); a script "
                               "calling identify() needs the if __name__ == \"__main__\": "
                               "guard (multiprocessing's spawn), or run with --workers 1 "
                               "(workers=1)")
        return PoolFailure(f"a replay helper process died ({how}); the fit stopped: run it "
                           "again, or with --workers 1 (no helpers)")

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """End every helper (at once: a replay it is in the middle of is not needed)."""
        for h in self._helpers:
            with contextlib.suppress(OSError):
                h.proc.terminate()
        for h in self._helpers:
            h.proc.join(JOIN_S)
            if h.proc.is_alive():
                h.proc.kill()
                h.proc.join()
            h.conn.close()
        self._helpers = []


def _ignore_sigint():
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, signal.SIG_IGN)


def replays_per_jacobian(prob) -> int:
    """The replays of one Jacobian of ``prob``: one per parameter, one for the windows' θ₀,
    one for the moving windows' θ̇₀, two for the motor starts (angles, speeds; Problem._jac)."""
    return prob.P + 1 + (1 if prob.moving else 0) + (2 if prob.motor else 0)


def periods_per_jacobian(prob) -> int:
    """The control periods one Jacobian of ``prob`` replays (its replays x their periods)."""
    return replays_per_jacobian(prob) * sum(w.g1 - w.g0 for w in prob.windows)


@contextlib.contextmanager
def replay_pool(workers: int | None, prob):
    """A ReplayPool of ``workers`` helpers (None: one per core), at most one per core and per
    replay of a Jacobian, for a fit whose Jacobians replay at least :data:`POOL_MIN_PERIODS`
    periods, in a process that may start processes; else None (the serial fit). Closed when
    the block ends, however it ends."""
    n = default_workers() if workers is None else workers
    n = min(n, default_workers(), replays_per_jacobian(prob))
    # a daemonic process (a multiprocessing pool's or Dask's worker) may not start processes
    if n < 2 or periods_per_jacobian(prob) < POOL_MIN_PERIODS or \
            multiprocessing.current_process().daemon:
        yield None
        return
    with ReplayPool(n) as pool:
        yield pool
