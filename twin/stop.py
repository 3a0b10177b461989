"""The one stop policy of every command: SIGINT (Ctrl-C) and SIGTERM mean the same thing.

* Inside ``stopping(stop)`` (a cooperative scope: a run's control loop, a server's wait) a
  signal only sets ``stop``: the current unit of work (a control period, a wait) ends at its
  next check, the command writes its outputs up to there and returns its documented status
  (twin.outputs.report.EXIT_INTERRUPTED). A second signal raises KeyboardInterrupt (the
  user insists).
* Everywhere else (``a-axis`` main installs it for the whole command: the studies waiting in
  Dask, optuna or scipy) a signal raises KeyboardInterrupt in the main thread at the next
  bytecode, which the command turns into its outputs up to the stop and one line.
* ``deferred()``: while a set of outputs is renamed into place, a signal is held and raised
  when the block ends, so a set is never half replaced.

Every wait checks for a stop at least every ``POLL_S`` seconds (``Stop.wait``, ``sleep``).
Outside the main thread signals cannot be caught: the scopes change nothing there.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time

POLL_S = 0.1   # s: the longest a wait goes without checking for a stop
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stop:
    """A stop request: ``request`` (the signal handler) sets it, ``requested`` reads it,
    ``wait`` waits for it (or a timeout). As a run observer (``runner.run(observer=...)``)
    it asks the run to end after the current control period once requested."""

    def __init__(self):
        self._event = threading.Event()
        self.signum = None

    @property
    def requested(self) -> bool:
        return self._event.is_set()

    def request(self, signum=None, frame=None) -> None:
        if self._event.is_set() and signum is not None:
            raise KeyboardInterrupt          # a second signal: stop now
        self.signum = signum
        self._event.set()

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s (checking every POLL_S); True if a stop was requested."""
        end = time.monotonic() + max(0.0, timeout)
        while not self._event.is_set():
            left = end - time.monotonic()
            if left <= 0:
                return False
            self._event.wait(min(left, POLL_S))
        return True

    def __call__(self, twin=None, obs=None, tau=None, sig=None) -> bool:
        return self.requested


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def _handlers(handler):
    old = {}
    if _in_main_thread():
        for s in SIGNALS:
            old[s] = signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def stopping(request=None):
    """The cooperative scope: SIGINT/SIGTERM call ``request`` (default: a new ``Stop``'s
    ``request``; that Stop is yielded, else None) instead of interrupting."""
    stop = Stop() if request is None else None
    with _handlers(stop.request if stop is not None else request):
        yield stop


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


@contextlib.contextmanager
def interrupting():
    """The command-wide scope: SIGTERM raises KeyboardInterrupt as SIGINT does."""
    with _handlers(_raise_interrupt):
        yield


@contextlib.contextmanager
def deferred():
    """Hold SIGINT/SIGTERM while the block runs (a set of outputs being renamed into place);
    one that came is raised as KeyboardInterrupt when the block is over."""
    stop = Stop()
    # request() without a signal number: a second signal does not raise here either
    with _handlers(lambda signum, frame: stop.request()):
        yield
    if stop.requested:
        raise KeyboardInterrupt


def sleep(seconds: float, stop: Stop | None = None) -> bool:
    """Sleep ``seconds`` in slices of at most POLL_S; True (at once) if ``stop`` is requested."""
    if stop is not None:
        return stop.wait(seconds)
    end = time.monotonic() + max(0.0, seconds)
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return False
        time.sleep(min(left, POLL_S))
