"""Metrics of a run (docs/formats.md), measured on the true θ, θ̇ against the reference.

Errors are taken on the window t >= settle_time. ``max_abs_error`` is the largest |θ − x_d|
there: that is how this project reads the paper's undefined "tracking error" (the largest
error once the transient has passed). ``chattering`` is the total variation of τ_m on the
window per second of it (Nm/s): a constant torque gives 0, a ±1 Nm square wave at the 0.01 s
control rate 200 Nm/s.
"""

from __future__ import annotations

import math

import numpy as np

METRIC_NAMES = ("max_abs_error", "rms_error", "max_abs_speed_error", "rms_speed_error",
                "chattering", "max_abs_torque", "rms_torque", "final_error", "overshoot",
                "settling_time", "static_error", "wall_time_s", "real_time_factor")

UNITS = {"max_abs_error": "rad", "rms_error": "rad", "max_abs_speed_error": "rad/s",
         "rms_speed_error": "rad/s", "chattering": "Nm/s", "max_abs_torque": "Nm",
         "rms_torque": "Nm", "final_error": "rad", "overshoot": "rad", "settling_time": "s",
         "static_error": "rad", "wall_time_s": "s", "real_time_factor": "-"}


def compute(result) -> dict:
    """The metrics dict (JSON-ready) of a Result."""
    with np.errstate(over="ignore", invalid="ignore"):   # a diverged run's huge values
        return _compute(result)


def _compute(result) -> dict:
    sc = result.scenario
    t, e, ev, tau = result.t, result.error, result.speed_error, result.tau_m
    w = t >= sc.metrics.settle_time - 1e-12
    out: dict = {"status": result.status}
    if result.message:
        out["message"] = result.message
    if w.sum() >= 1 and np.all(np.isfinite(e[w])):
        ew, evw, tw = e[w], ev[w], tau[w]
        span = t[w][-1] - t[w][0]
        out.update(
            max_abs_error=float(np.max(np.abs(ew))),
            rms_error=float(np.sqrt(np.mean(ew ** 2))),
            max_abs_speed_error=float(np.max(np.abs(evw))),
            rms_speed_error=float(np.sqrt(np.mean(evw ** 2))),
            chattering=float(np.sum(np.abs(np.diff(tw))) / span) if span > 0 else 0.0,
            rms_torque=float(np.sqrt(np.mean(tw ** 2))),
        )
    else:
        for k in ("max_abs_error", "rms_error", "max_abs_speed_error", "rms_speed_error",
                  "chattering", "rms_torque"):
            out[k] = None
    out["max_abs_torque"] = float(np.max(np.abs(tau))) if len(tau) else 0.0
    out["final_error"] = float(e[-1]) if np.isfinite(e[-1]) else None
    if sc.reference.kind == "step":
        out.update(step_metrics(t, result.theta, sc.reference.value, sc.reference.theta0,
                                sc.reference.at))
    else:
        out.update(overshoot=None, settling_time=None, static_error=None)
    out["wall_time_s"] = float(result.wall_time_s)
    out["real_time_factor"] = (float(result.duration / result.wall_time_s)
                               if result.wall_time_s > 0 else None)
    return out


class Stream:
    """The metrics of a run handed on window by window (``add`` each full window, ``finish``
    with the last): those of :func:`compute` on the whole run, with memory that does not grow
    with its length (the sums are taken window by window, so the RMS values may differ from
    compute's in the last digits; a step reference keeps θ after the step, 16 bytes a row, for
    its settling figures). A window's final row is the next one's first: it counts once."""

    def __init__(self, scenario):
        self.sc = scenario
        self.settle = scenario.metrics.settle_time - 1e-12
        self.n = 0
        self.finite = True
        self.e_max = self.e_sq = self.ev_max = self.ev_sq = self.tau_sq = 0.0
        self.tv = 0.0                  # Σ|Δτ| on the settled window (Nm)
        self.tau_prev = None
        self.t_first = self.t_last = None
        self.tau_max = 0.0
        self.rows = 0
        self.step = scenario.reference.kind == "step"
        self.t_after, self.th_after = [], []

    def add(self, part, last: bool = False) -> None:
        """A window of the run (a partial Result); ``last``: its final row counts too."""
        k = None if last else -1
        t, e, ev, tau = part.t[:k], part.error[:k], part.speed_error[:k], part.tau_m[:k]
        self.rows += len(t)
        if len(tau):
            with np.errstate(over="ignore", invalid="ignore"):
                self.tau_max = max(self.tau_max, float(np.max(np.abs(tau))))
        w = t >= self.settle
        if w.any():
            ew, evw, tw = e[w], ev[w], tau[w]
            if not np.all(np.isfinite(ew)):
                self.finite = False
            elif self.finite:
                self.n += len(ew)
                self.e_max = max(self.e_max, float(np.max(np.abs(ew))))
                self.e_sq += float(np.sum(ew ** 2))
                self.ev_max = max(self.ev_max, float(np.max(np.abs(evw))))
                self.ev_sq += float(np.sum(evw ** 2))
                self.tau_sq += float(np.sum(tw ** 2))
                seq = tw if self.tau_prev is None else np.concatenate([[self.tau_prev], tw])
                self.tv += float(np.sum(np.abs(np.diff(seq))))
                self.tau_prev = float(tw[-1])
                tt = t[w]
                self.t_first = float(tt[0]) if self.t_first is None else self.t_first
                self.t_last = float(tt[-1])
        if self.step:
            after = t >= self.sc.reference.at
            self.t_after.append(t[after])
            self.th_after.append(part.theta[:k][after])

    def finish(self, last) -> dict:
        """The metrics dict of the whole run, ``last`` its last window (as compute's)."""
        self.add(last, last=True)
        out: dict = {"status": last.status}
        if last.message:
            out["message"] = last.message
        if self.n >= 1 and self.finite:
            span = self.t_last - self.t_first
            out.update(max_abs_error=self.e_max, rms_error=float(np.sqrt(self.e_sq / self.n)),
                       max_abs_speed_error=self.ev_max,
                       rms_speed_error=float(np.sqrt(self.ev_sq / self.n)),
                       chattering=self.tv / span if span > 0 else 0.0,
                       rms_torque=float(np.sqrt(self.tau_sq / self.n)))
        else:
            for k in ("max_abs_error", "rms_error", "max_abs_speed_error", "rms_speed_error",
                      "chattering", "rms_torque"):
                out[k] = None
        out["max_abs_torque"] = self.tau_max
        e_end = last.error[-1] if len(last.t) else math.nan
        out["final_error"] = float(e_end) if np.isfinite(e_end) else None
        if self.step:
            ref = self.sc.reference
            with np.errstate(over="ignore", invalid="ignore"):
                out.update(step_metrics(np.concatenate(self.t_after),
                                        np.concatenate(self.th_after), ref.value, ref.theta0,
                                        ref.at, t_end=float(last.t[-1])))
        else:
            out.update(overshoot=None, settling_time=None, static_error=None)
        out["wall_time_s"] = float(last.wall_time_s)
        duration = float(last.t[-1]) if len(last.t) else 0.0
        out["real_time_factor"] = (duration / last.wall_time_s if last.wall_time_s > 0
                                   else None)
        return out


def step_metrics(t, theta, target, start, at, band=0.02, t_end=None) -> dict:
    """Overshoot (rad, beyond the target in the step's direction), settling time (s after the
    step, into ±band of the step size, never leaving it), static error (rad, mean θ − target
    over the last 10 % of the run)."""
    after = t >= at
    if not after.any() or not np.all(np.isfinite(theta)):
        return {"overshoot": None, "settling_time": None, "static_error": None}
    size = target - start
    sgn = 1.0 if size >= 0 else -1.0
    th = theta[after]
    overshoot = float(max(0.0, np.max(sgn * (th - target))))
    tol = band * abs(size) if size != 0 else 1e-6
    outside = np.nonzero(np.abs(th - target) > tol)[0]
    ta = t[after]
    if len(outside) == 0:
        settling = 0.0
    elif outside[-1] == len(th) - 1:
        settling = None  # never settled
    else:
        settling = float(ta[outside[-1] + 1] - at)
    t_end = t[-1] if t_end is None else t_end
    tail = t >= t_end - 0.1 * (t_end - at)
    static = float(np.mean(theta[tail] - target))
    return {"overshoot": overshoot, "settling_time": settling, "static_error": static}


def check_expect(metrics: dict, expect: dict) -> list[str]:
    """Failed [expect] checks, one line each (empty list: all hold)."""
    failed = []
    ops = {"lt": (lambda a, b: a < b, "<"), "le": (lambda a, b: a <= b, "<="),
           "gt": (lambda a, b: a > b, ">"), "ge": (lambda a, b: a >= b, ">=")}
    for key, bound in expect.items():
        val = metrics.get(key)
        if key == "status":
            if val != bound:
                failed.append(f"expect.status: {val!r} != {bound!r}")
            continue
        for op, b in bound.items():
            fn, sym = ops[op]
            if val is None or not fn(val, b):
                unit = UNITS.get(key, "")
                failed.append(f"expect.{key}: {val!r} {unit} is not {sym} {b!r}")
    return failed
