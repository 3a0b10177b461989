"""Running a sweep's scenarios on Dask: a local cluster or one at a scheduler, a bounded number
of runs in flight, each run's metrics handed back as it finishes, and a cluster failure (not a
run's) stopping the sweep as a whole."""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping

from twin.errors import ScenarioError, TwinError

IN_FLIGHT_PER_THREAD = 4   # tasks queued per worker thread: keeps workers busy, memory bounded
MIN_IN_FLIGHT = 16
TASK_TARGET_S = 0.25       # s of running a task aims at: Dask's ~ms per task a small part of it
MAX_BATCH = 256            # runs per task at most
# s: how long Dask may take to connect to --scheduler (the TCP connection and its handshake);
# an address where nothing listens refuses the connection at once and is an error at once
CONNECT_TIMEOUT_S = 10.0
DEFAULT_SCHEDULER_PORT = 8786   # Dask's, for an address without a port


class ClusterFailure(TwinError, RuntimeError):
    """The cluster, not a run, failed (scheduler lost, futures cancelled, a worker killed more
    often than Dask retries): the runs it took are not results, a resume reruns them."""


def run_one(raw: dict, spare: list | None = None) -> dict:
    """Validate, prepare, run and measure one scenario (on a worker); never raises: whatever
    goes wrong with this run's values is this run's status and message. ``spare``: a list of
    at most one finished run's plant, whose model and data this run's plant takes over when it
    can (twin.core.plant.Plant), and where this run leaves its own for the next."""
    from twin.core import metrics
    from twin.core.runner import prepare, run
    from twin.core.scenario import from_dict
    try:
        prep = prepare(from_dict(raw), reuse=spare.pop() if spare else None)
        result = run(prep)
        met = metrics.compute(result)
        if spare is not None:
            spare.append(prep.plant)
        if met.get("status") != "ok":
            met["error"] = met.get("message") or result.message or "diverged"
        return met
    except ScenarioError as e:
        return {"status": "error", "error": f"{e.where}: {e.why}"}
    except Exception as e:  # a bug or a numerical failure in one run must not stop the sweep
        return error_metrics(e)


def run_batch(raws: list) -> tuple[list[dict], float]:
    """``run_one`` of each scenario in turn (on a worker), and the wall time (s) they took."""
    t = time.perf_counter()
    spare: list = []
    mets = [run_one(raw, spare) for raw in raws]
    return mets, time.perf_counter() - t


def error_metrics(e: BaseException) -> dict:
    return {"status": "error", "error": f"{type(e).__name__}: {e}"}


@contextlib.contextmanager
def _quiet_distributed():
    """distributed logs (to stderr) what the sweep itself reports in one line, e.g. a lost
    scheduler, with tracebacks: silence it while the sweep's client lives."""
    # its loggers carry their own levels (distributed.client, ...): switch logging off as a
    # whole (the twin logs nothing itself) rather than one logger
    old = logging.root.manager.disable
    logging.disable(logging.CRITICAL)
    try:
        yield
    finally:
        logging.disable(old)


def _check_address(scheduler: str, source) -> tuple[str, int]:
    """A scheduler address Dask can reach from other processes (tcp:// or tls://, host and
    port), checked before any Client is made: (host, port)."""
    from distributed.comm import parse_address, parse_host_port
    try:
        proto, loc = parse_address(scheduler, strict=True)
        if proto not in ("tcp", "tls"):
            raise ValueError(f"protocol {proto!r} (expected tcp:// or tls://)")
        host, port = parse_host_port(loc, DEFAULT_SCHEDULER_PORT)
        if not host:
            raise ValueError("no host")
    except (ValueError, TypeError) as e:
        raise ScenarioError("--scheduler", f"not a Dask scheduler's address {scheduler!r} "
                            f"(e.g. tcp://host:8786): {e}", source) from None
    return host, int(port)


def _connectable(host: str, port: int) -> None:
    """Open and close a TCP connection to (host, port) within CONNECT_TIMEOUT_S (OSError if
    none can be had): distributed's Client retries a refused connection until its timeout,
    so an address where nothing listens would cost the whole timeout to find out."""
    import socket
    with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
        pass


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None,
                source: str | None = None):
    """A distributed.Client: on a LocalCluster of worker processes, or at ``scheduler``
    (ScenarioError if that is not an address Dask can connect to)."""
    from distributed import Client, LocalCluster
    with _quiet_distributed():
        if scheduler is not None:
            host, port = _check_address(scheduler, source)
            try:
                _connectable(host, port)
                client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError, ValueError, TypeError) as e:
                # the half-made Client is finalised now, here: collected later inside another
                # thread's start, its close() waits on the loop this thread holds (a hang)
                gc.collect()
                raise ScenarioError("--scheduler", f"cannot connect to {scheduler!r} (a Dask "
                                    f"scheduler's address, e.g. tcp://host:8786): {e}",
                                    source) from None
            try:
                yield client
            finally:
                client.close()
            return
        n = workers or os.cpu_count() or 1
        # Ctrl-C reaches the whole process group: the workers start with SIGINT ignored (an
        # ignored signal stays ignored across exec, and Python then installs no
        # KeyboardInterrupt handler), so only this process handles it, keeps the finished rows
        # and closes the cluster.
        old = _ignore_sigint()
        try:
            # no dashboard; the scheduler's HTTP server (always started) on a free loopback
            # port, not 8787: another cluster there would cost a warning on stderr
            cluster = LocalCluster(n_workers=n, processes=True, threads_per_worker=1,
                                   dashboard_address=None, silence_logs=logging.CRITICAL,
                                   scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
        finally:
            _restore_sigint(old)
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
            cluster.close()


def _ignore_sigint():
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, signal.SIG_IGN)


def _restore_sigint(old) -> None:
    import signal
    if old is not None:
        signal.signal(signal.SIGINT, old)


def execute(client, tasks: Mapping[int, dict] | Iterable[tuple[int, dict]],
            on_result: Callable[[int, dict], None], on_start: Callable[[], None] | None = None,
            in_flight: int | None = None) -> None:
    """Run ``tasks`` ((run, scenario dict) pairs, or a mapping run -> scenario dict) on
    ``client``, calling ``on_result(run, metrics)`` as they finish (a task's runs in their
    order). The runs go in batches, one Dask task each (:func:`run_batch`), sized from the
    time the finished ones took so that a task runs ~TASK_TARGET_S (short runs many to a
    task, long ones one each): the per-task cost of Dask is then a small part of the work.
    At most ``in_flight`` runs are submitted at a time (default: a few tasks per worker
    thread), and the tasks are taken from the iterable only as they are submitted, so a lazy
    iterable is never held whole. A run that cannot be had from the cluster raises
    ClusterFailure, after cancelling the runs still in flight."""
    from distributed import as_completed
    pairs = iter(tasks.items() if isinstance(tasks, Mapping) else tasks)
    threads = sum(client.nthreads().values())
    n_tasks = max(IN_FLIGHT_PER_THREAD * threads, MIN_IN_FLIGHT)
    max_runs = in_flight if in_flight is not None else n_tasks * MAX_BATCH
    token = os.urandom(4).hex()   # keys unique to this call: a rerun never reuses old results
    running: dict = {}            # future -> its runs
    size = Batching()

    def submit_next():
        room = min(size.batch, max_runs - sum(len(v) for v in running.values()))
        batch = [pair for _, pair in zip(range(max(room, 0)), pairs)]
        if not batch:
            return None
        runs = [r for r, _ in batch]
        fut = client.submit(run_batch, [raw for _, raw in batch],
                            key=f"a-axis-runs-{runs[0]}-{len(runs)}-{token}")
        running[fut] = runs
        return fut

    if on_start is not None:
        on_start()
    done = as_completed()
    try:
        for _ in range(min(n_tasks, max_runs)):
            fut = submit_next()
            if fut is None:
                break
            done.add(fut)
        for fut in done:
            runs = running.pop(fut)
            try:
                mets, wall = fut.result()
            except BaseException as e:   # cancelled, lost, killed worker: not these runs' results
                if isinstance(e, (KeyboardInterrupt, SystemExit)):
                    raise
                reason = getattr(e, "reason", None)   # distributed's FutureCancelledError
                which = f"run {runs[0]}" if len(runs) == 1 else \
                    f"runs {', '.join(map(str, runs[:3]))}{', ...' if len(runs) > 3 else ''}"
                raise ClusterFailure(f"{which} cancelled: {reason}" if reason else
                                     f"{which}: {type(e).__name__}: {e}") from None
            fut.release()
            size.finished(len(runs), wall)
            for r, met in zip(runs, mets):
                on_result(r, met)
            for _ in range(2 if len(running) < n_tasks else 1):
                nxt = submit_next()
                if nxt is not None:
                    done.add(nxt)
    finally:
        if running:
            with contextlib.suppress(Exception):
                client.cancel(list(running))


class Batching:
    """Runs per task: one at first, then as many as ~TASK_TARGET_S of running takes at the
    mean time a run has taken so far (at most MAX_BATCH)."""

    def __init__(self):
        self.batch, self.runs, self.wall = 1, 0, 0.0

    def finished(self, runs: int, wall: float) -> None:
        self.runs += runs
        self.wall += wall
        per_run = self.wall / self.runs
        self.batch = max(1, min(MAX_BATCH, int(TASK_TARGET_S / per_run) if per_run > 0
                                else MAX_BATCH))


class Progress:
    """Runs done, failures, ETA on stderr: in place (\\r) on a TTY, a line every ~10 % else."""

    def __init__(self, total: int, done: int = 0, stream=None):
        self.total, self.done0, self.done, self.failed = total, done, done, 0
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._next_decile = (10 * done // max(total, 1) + 1)
        self._last = 0.0
        self._closed = False

    def start(self) -> None:
        """The clock of the ETA starts when the runs are submitted (after the cluster is up)."""
        self.t0 = time.perf_counter()

    def text(self) -> str:
        el = time.perf_counter() - self.t0
        new = self.done - self.done0
        left = self.total - self.done
        eta = f"{left * el / new:.0f} s" if new else "?"
        pct = 100.0 * self.done / max(self.total, 1)
        return (f"sweep: {self.done}/{self.total} runs ({pct:.0f} %), {self.failed} failed, "
                f"{el:.1f} s elapsed, ETA {eta}")

    def update(self, failed: bool) -> None:
        self.done += 1
        self.failed += int(failed)
        now = time.perf_counter()
        if self.tty:
            if now - self._last > 0.1 or self.done == self.total:
                self._last = now
                self.stream.write("\r" + self.text() + "\x1b[K")
                self.stream.flush()
        elif 10 * self.done >= self._next_decile * self.total:
            self._next_decile = 10 * self.done // self.total + 1
            self.stream.write(self.text() + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.tty and self.done > self.done0 and not self._closed:
            self.stream.write("\n")
            self.stream.flush()
        self._closed = True
