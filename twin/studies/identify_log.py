"""A machine's log for identification: read a CSV, check it, put it on the twin's control grid.

The log has a header and at least ``t`` (s, strictly increasing, any rate, not necessarily
uniform), ``tau_m`` (motor torque applied, Nm, held until the next row) and ``theta``
(measured A-axis angle, rad); ``theta_dot`` (rad/s) is optional. Every problem is a
:class:`twin.errors.ScenarioError` naming the file, the column or row, and why.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.errors import ScenarioError

REQUIRED = ("t", "tau_m", "theta")
OPTIONAL = ("theta_dot", "motor_angle", "motor_velocity")
UNIFORM_TOL = 1e-6      # relative spread of the sample periods below which a log is uniform
MAX_SUBDIVIDE = 20      # a non-uniform log's grid: at most this many steps per median period
JITTER_SUBDIVIDE = 10   # a jittered log's grid: at least this many steps per median period
# what a log of this axis can hold: beyond the twin's own bounds (|θ| < 1e3 rad diverges) a
# row is a unit mistake or garbage, and the fit would only overflow
LIMITS = {"t": (math.inf, "s"), "tau_m": (1e6, "Nm"), "theta": (1e3, "rad"),
          "theta_dot": (1e3, "rad/s"), "motor_angle": (1e6, "rad"),
          "motor_velocity": (1e6, "rad/s")}
MAX_SPAN_S = 1e6        # s: the longest log (t from its first row; 11.6 days)
# a plain decimal number (Python's float() also takes "1_0" for 10, which no CSV means)
NUMBER = re.compile(r"^\s*[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\s*$")
NOT_FINITE = re.compile(r"^\s*[+-]?(?:inf|infinity|nan)\s*$", re.IGNORECASE)


@dataclass(frozen=True)
class Log:
    """A checked log; ``t`` starts at 0 (``t_offset`` s was subtracted)."""

    t: np.ndarray            # s
    tau_m: np.ndarray        # Nm, held from each row to the next
    theta: np.ndarray        # rad, measured
    theta_dot: np.ndarray | None   # rad/s, if logged
    t_offset: float          # s
    source: str
    motor_angle: np.ndarray | None = None     # rad, motor shaft φ_m (a compliant drive's encoder)
    motor_velocity: np.ndarray | None = None  # rad/s, φ̇_m

    @property
    def n(self) -> int:
        return len(self.t)


def read_log(path: str | Path) -> Log:
    """Read and check a log CSV; ScenarioError (bad input) names the problem."""
    from twin import checks
    src = str(path)
    checks.input_file(path, "file", src)    # a FIFO or a device would block or never end
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise ScenarioError("file", "not found", src) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError("file", f"cannot be read ({e})", src) from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise ScenarioError("header", "the file is empty (expected a header with t, tau_m, theta)",
                            src)
    header = [c.strip() for c in rows[0]]
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise ScenarioError("header", f"missing column{'s' if len(missing) > 1 else ''} "
                            f"{', '.join(missing)} (have: {', '.join(header) or 'none'})", src)
    dup = sorted({c for c in header if header.count(c) > 1 and c in REQUIRED + OPTIONAL})
    if dup:
        raise ScenarioError("header", f"column {dup[0]} appears twice", src)
    want = [c for c in REQUIRED + OPTIONAL if c in header]
    idx = {c: header.index(c) for c in want}
    cols = {c: np.empty(len(rows) - 1) for c in want}
    for i, row in enumerate(rows[1:]):
        line = i + 2
        if len(row) > len(header):
            raise ScenarioError(f"line {line}", f"has {len(row)} fields, the header "
                                f"{len(header)}", src)
        for c in want:
            j = idx[c]
            if j >= len(row):
                raise ScenarioError(f"line {line}", f"has no value for {c}", src)
            cols[c][i] = _number(row[j], c, f"line {line}", src)
    t = cols["t"]
    if len(t) < 2:
        raise ScenarioError("rows", f"{len(t)} data row{'s' if len(t) != 1 else ''}: at least 2 "
                            "are needed", src)
    if not t[-1] - t[0] <= MAX_SPAN_S:
        raise ScenarioError("rows", f"the log spans {t[-1] - t[0]:.6g} s: more than "
                            f"{MAX_SPAN_S:g} s (is t in s?)", src)
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0.0)
    if len(bad):
        k = int(bad[0])
        raise ScenarioError(f"line {k + 3}", f"time does not increase (t = {t[k + 1]:.9g} s "
                            f"after {t[k]:.9g} s)", src)
    def opt(c):
        return cols[c].copy() if c in cols else None
    return Log(t - t[0], cols["tau_m"].copy(), cols["theta"].copy(), opt("theta_dot"),
               float(t[0]), src, opt("motor_angle"), opt("motor_velocity"))


def _number(text: str, c: str, where: str, src: str) -> float:
    if NOT_FINITE.match(text):
        raise ScenarioError(where, f"{c} = {text.strip()} is not finite", src)
    if not NUMBER.match(text):
        raise ScenarioError(where, f"{c} = {text.strip()!r} is not a number", src)
    v = float(text)
    limit, unit = LIMITS[c]
    if not abs(v) <= limit:
        raise ScenarioError(where, f"{c} = {text.strip()} {unit} is beyond what a log of this "
                            f"axis can hold (|{c}| <= {limit:g} {unit})", src)
    return v


@dataclass(frozen=True)
class Grid:
    """The twin's control grid for a log: period ``dt`` (s), torque held per period, and where
    the log's samples fall on it (``k``: the period index, ``s``: the fraction into it)."""

    dt: float
    tau: np.ndarray          # Nm per control period (len K)
    k: np.ndarray            # per log row: index of the grid instant at or before it
    s: np.ndarray            # per log row: (t − k·dt)/dt in [0, 1] (0: the row is on the grid)
    uniform: bool

    @property
    def on_grid(self) -> bool:
        """Every log row is a grid instant (no interpolation needed)."""
        return not np.any(self.s)

    @property
    def n_periods(self) -> int:
        return len(self.tau)


def control_grid(log: Log) -> Grid:
    """The grid the twin runs the log on.

    * A uniform log (sample periods equal to 1e-6 relative) runs at its own period: the rows
      are the control instants and each row's torque is held for one period.
    * A log whose times all lie on a common grid (dropped samples, mixed rates: every time a
      whole multiple of the shortest period divided by n <= 20, to 1e-6 of it) runs on that
      grid: the rows are still control instants, the torque is held until the next row.
    * Otherwise (jittered time stamps) it runs at the median period divided by
      n = ceil(median / shortest) (at least 10, at most 20): each period holds the mean of the row-held
      torque over it (a torque change inside a period is spread over that period), and θ is
      compared at the log's own times by cubic Hermite interpolation between the
      twin's states (θ, θ̇) at the grid instants.
    """
    t = log.t
    d = np.diff(t)
    med = float(np.median(d))
    dmin = float(np.min(d))
    if float(np.max(np.abs(d - med))) <= UNIFORM_TOL * med:
        return _on_grid(log, float(t[-1] / (len(t) - 1)), True)
    for n in range(1, MAX_SUBDIVIDE + 1):
        dt = dmin / n
        k = np.round(t / dt)
        if float(np.max(np.abs(t - k * dt))) <= UNIFORM_TOL * dt:
            return _on_grid(log, dt, False)
    n = min(MAX_SUBDIVIDE, max(JITTER_SUBDIVIDE, math.ceil(med / dmin - 1e-9)))
    dt = med / n
    K = math.ceil(t[-1] / dt - 1e-9)
    # the torque held over each grid period: the mean of the row-held torque over it (its
    # impulse, so that a change inside the period moves the speed by the right amount)
    impulse = np.concatenate([[0.0], np.cumsum(log.tau_m[:-1] * d)])    # ∫τ dt at the rows
    tg = np.minimum(np.arange(K + 1) * dt, t[-1])
    row = np.clip(np.searchsorted(t, tg, side="right") - 1, 0, len(t) - 1)
    at = impulse[row] + log.tau_m[row] * (tg - t[row])
    tau = np.diff(at) / np.maximum(np.diff(tg), 1e-300)
    k = np.minimum(np.floor(t / dt + 1e-9).astype(int), K)
    s = np.clip(t / dt - k, 0.0, 1.0)
    return Grid(dt, tau, k, s, False)


def _on_grid(log: Log, dt: float, uniform: bool) -> Grid:
    """Every row is a grid instant: row i at k_i·dt holds its torque until row i + 1."""
    k = np.round(log.t / dt).astype(int)
    tau = np.repeat(log.tau_m[:-1], np.diff(k))
    return Grid(dt, tau, k, np.zeros(len(k)), uniform)
