"""Real-time pacing: each control period of a run waits for its wall-clock deadline, and how
late the run was is measured (lateness, overruns, the factor achieved).

``Pacer(factor)``: simulated time runs at ``factor`` simulated s per wall s (1 real time, 0.5
half speed, 2 twice as fast). The deadline of simulated instant t is ``start + t / factor``
(``time.perf_counter``); ``wait(t, stopped)`` sleeps until it: sleeps of at most
``twin.stop.POLL_S`` (each followed by a look at ``stopped()``: a deadline far away, at
``--realtime 1e-9``, never holds up Ctrl-C) while the deadline is more than ``SPIN_S`` away,
then sleeps of at most ``SHORT_SLEEP_S`` (the OS wakes a sleeper up to ~0.1 ms late; a long
sleep would overshoot by more). A wait cut short by a stop counts as on time.

Lateness of a period: the wall time between its deadline and the moment the loop goes on
(the wake-up delay when the period finished early; the whole excess when it finished after
its deadline, an overrun: then it does not wait). The figures are kept in a histogram of
1 µs bins up to 0.1 s (and the maximum), so memory stays bounded however long the run.
"""

from __future__ import annotations

import math
import time

from twin.stop import POLL_S

SPIN_S = 2e-3          # s: below this, only short sleeps
SHORT_SLEEP_S = 2e-4   # s
BIN_S = 1e-6           # s, histogram resolution of the lateness
N_BINS = 100_000       # 0.1 s of 1 µs bins; later is counted in the last one


class Pacer:
    """Paces a loop over simulated time to the wall clock (see the module docstring)."""

    def __init__(self, factor: float = 1.0):
        if not (factor > 0 and math.isfinite(factor)):
            raise ValueError(f"real-time factor must be a positive number, got {factor!r}")
        self.factor = float(factor)
        self.start_wall = None
        self.hist = [0] * (N_BINS + 1)
        self.n = 0
        self.overruns = 0
        self.max_late = 0.0
        self.t_sim = 0.0
        self.t_wall = 0.0

    def start(self, t_sim: float = 0.0) -> None:
        """Simulated time ``t_sim`` is now."""
        self.start_wall = time.perf_counter() - t_sim / self.factor

    def wait(self, t_sim: float, stopped=None) -> float:
        """Wait until the deadline of simulated time ``t_sim`` or until ``stopped()`` is
        true (looked at every POLL_S at least); the lateness (s)."""
        deadline = self.start_wall + t_sim / self.factor
        now = time.perf_counter()
        if now > deadline:
            self.overruns += 1
        else:
            while deadline - time.perf_counter() > SPIN_S:
                if stopped is not None and stopped():
                    deadline = time.perf_counter()
                    break
                time.sleep(min(deadline - time.perf_counter() - SPIN_S, POLL_S))
            while True:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                time.sleep(min(remaining, SHORT_SLEEP_S))
            now = time.perf_counter()
        late = now - deadline
        self.n += 1
        self.hist[min(int(late / BIN_S), N_BINS)] += 1
        if late > self.max_late:
            self.max_late = late
        self.t_sim, self.t_wall = t_sim, now - self.start_wall
        return late

    def quantile(self, q: float) -> float:
        """The q-quantile of the lateness (s, to the bin: 1 µs; 0.1 s at most)."""
        if not self.n:
            return float("nan")
        need = q * self.n
        acc = 0
        for i, c in enumerate(self.hist):
            acc += c
            if acc >= need:
                return min((i + 1) * BIN_S, self.max_late)
        return self.max_late

    def metrics(self) -> dict:
        """What metrics.json reports of a paced run (seconds, counts, factors)."""
        wall = self.t_wall
        return {"real_time_factor_target": self.factor,
                "real_time_factor": (self.t_sim / wall) if wall > 0 else None,
                "lateness_max_s": self.max_late if self.n else None,
                "lateness_p99_s": self.quantile(0.99) if self.n else None,
                "overruns": self.overruns,
                "paced_periods": self.n}
