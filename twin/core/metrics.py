"""Metrics of a run (docs/formats.md), measured on the true θ, θ̇ against the reference.

Errors are taken on the window t >= settle_time. ``max_abs_error`` is the largest |θ − x_d|
there: that is how this project reads the paper's undefined "tracking error" (the largest
error once the transient has passed). ``chattering`` is the total variation of τ_m on the
window per second of it (Nm/s): a constant torque gives 0, a ±1 Nm square wave at the 0.01 s
control rate 200 Nm/s.
"""

from __future__ import annotations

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


def step_metrics(t, theta, target, start, at, band=0.02) -> dict:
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
    tail = t >= t[-1] - 0.1 * (t[-1] - at)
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
