"""Calibration, the log cut into windows (multiple shooting): the noise level of a log, each
window's start state from the log (θ, and θ̇ logged or from a local quadratic fit), and which
windows start at rest (inside a stuck phase)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twin.studies.identify_log import Grid, Log

REST_SIGMAS = 3.0         # a window starts at rest if its speed estimate is within this many std errors


@dataclass(frozen=True)
class Window:
    g0: int               # first control period
    g1: int               # one past the last
    rows: slice           # log rows compared in this window
    rest: bool            # starts at rest (inside a stuck phase)
    theta0: float         # rad, from the log
    omega0: float         # rad/s, from the log (0 when at rest)


def noise_level(theta: np.ndarray) -> float:
    """The measurement noise (rad, one standard deviation), from the 4th differences of θ
    (a smooth motion contributes θ''''·dt⁴, the noise √70·σ; the median absolute deviation
    ignores the few torque steps)."""
    if len(theta) < 6:
        return 1e-9
    d4 = np.diff(theta, 4)
    mad = float(np.median(np.abs(d4 - np.median(d4))))
    return max(mad / 0.6745 / math.sqrt(70.0), 1e-9)


def _local_speed(log: Log, t0: float, half: float, sigma: float):
    """(speed rad/s, its standard error) at t0 from a quadratic fit to θ over t0 ± half, not
    reaching past a change of the logged torque (the acceleration jumps there: a quadratic
    across it would be biased by about the jump times half/4)."""
    t, th, tau = log.t, log.theta, log.tau_m
    i = int(np.searchsorted(t, t0, side="right")) - 1          # the row in effect at t0
    lo = i
    while lo > 0 and tau[lo - 1] == tau[i] and t0 - t[lo - 1] <= half + 1e-12:
        lo -= 1
    hi = i
    while hi + 1 < len(t) and t[hi + 1] - t0 <= half + 1e-12:
        hi += 1
        if tau[hi] != tau[i]:      # θ at the change row is still this segment's
            break
    sel = np.arange(lo, hi + 1)
    if len(sel) < 4:               # a segment too short: the plain neighbourhood
        sel = np.flatnonzero(np.abs(t - t0) <= half + 1e-12)
        if len(sel) < 4:
            sel = np.argsort(np.abs(t - t0))[:4]
    x = t[sel] - t0
    X = np.column_stack([np.ones_like(x), x, x * x])
    coef, *_ = np.linalg.lstsq(X, th[sel], rcond=None)
    cov = np.linalg.pinv(X.T @ X)
    return float(coef[1]), float(sigma * math.sqrt(max(cov[1, 1], 0.0)))


def make_windows(log: Log, grid: Grid, window_s: float, sigma: float) -> list[Window]:
    """Cut the grid into windows of about ``window_s`` and give each its start state."""
    K = grid.n_periods
    L = max(1, round(window_s / grid.dt))
    starts = list(range(0, K, L))
    if len(starts) > 1 and K - starts[-1] < L / 2:   # a short tail joins the window before
        starts.pop()
    ends = starts[1:] + [K]
    t_row = log.t
    half = max(5.0 * float(np.median(np.diff(t_row))), 0.01)
    out = []
    for g0, g1 in zip(starts, ends):
        t0, t1 = g0 * grid.dt, g1 * grid.dt
        r0 = int(np.searchsorted(t_row, t0 - 1e-9 * grid.dt, side="left"))
        r1 = len(t_row) if g1 == K else int(np.searchsorted(t_row, t1 - 1e-9 * grid.dt,
                                                             side="left"))
        th0 = float(np.interp(t0, t_row, log.theta))
        w_fit, se = _local_speed(log, t0, half, sigma)
        rest = abs(w_fit) <= REST_SIGMAS * se
        w0 = float(np.interp(t0, t_row, log.theta_dot)) if log.theta_dot is not None else w_fit
        out.append(Window(g0, g1, slice(r0, r1), rest, th0, 0.0 if rest else w0))
    return out
