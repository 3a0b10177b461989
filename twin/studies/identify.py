"""Calibration: fit plant parameters to a machine's log by output error, the twin in the loop.

The logged torque is replayed on :class:`twin.core.twin.Twin` (the same plant, mesh modes and end
stops as every run) built with the candidate ``[plant]``, and the simulated θ is compared
with the logged θ at the log's times. The log is cut into windows (multiple shooting): each
starts from the measured state, so that a long or closed-loop log does not drift. A window's
initial angle, and its initial speed when it starts moving, are fitted with the parameters
(they start from the log: θ, and θ̇ logged or from a local quadratic fit); a window that
starts inside a stuck phase starts at rest (θ̇₀ = 0, not fitted). ``scipy.optimize.
least_squares`` (trust-region reflective, bounds; plain least squares, then a soft-L1 loss
at 3 noise levels) does the fit, for a fast log after a first fit on a coarse copy; 95 %
intervals come from the Jacobian at the optimum scaled by the residual variance, and a
parameter whose interval is wider than :data:`IDENTIFIABLE_REL` of its size is reported as
not identifiable by this log rather than with a number.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import optimize, stats

from twin.core.disturbances import NoDisturbance
from twin.errors import ScenarioError
from twin.studies.identify_log import Grid, Log, control_grid
from twin.core.plant import Plant, model_defaults
from twin.core.references import HoldReference
from twin.core.scenario import Scenario, SensorConfig, SimConfig
from twin.core.loop import ClosedLoop
from twin.core.twin import Twin
from twin.core.wormgear import EnergyCreatingMeshWarning


@dataclass(frozen=True)
class Fittable:
    """A parameter the fit may move: its unit, typical size (for scaling and the identifiability
    rule), bounds, and its finite-difference step relative to the typical size."""

    unit: str
    typical: float
    lo: float
    hi: float


# Bounds keep eq. 1's inertias positive in both mesh modes (A + C·J_g > 0) everywhere in the
# box; the typical sizes are the model's values (viscous: the model has 0, 1 Nm·s/rad is a
# bearing's order). Other [plant] values are not fitted: only sums and products of them enter
# eq. 1 (J_g0 + J_s + J_c + J_f, m·d), so they would be confounded with these four.
FITTABLE = {
    "mu": Fittable("-", 0.15, 1e-4, 0.5),
    "J_s": Fittable("kg m²", 6.6, 0.01, 30.0),
    "load_mass": Fittable("kg", 20.0, 0.0, 500.0),
    "viscous": Fittable("Nm·s/rad", 1.0, 0.0, 1e3),
}
DEFAULT_FIT = tuple(FITTABLE)
WINDOW_S = 1.0            # s, default window length
IDENTIFIABLE_REL = 0.2    # a 95 % half-width above this fraction of max(|value|, typical): not identifiable
FD_REL = 1e-6             # finite-difference step of a parameter, relative to its typical size
FD_THETA = 1e-6           # rad, of the windows' initial angles
FD_OMEGA = 1e-5           # rad/s, of their initial speeds
SOFT_L1_SCALE = 3.0       # noise levels at which the soft-L1 loss starts to discount a residual
REST_SIGMAS = 3.0         # a window starts at rest if its speed estimate is within this many std errors
MAX_DT_PHYSICS = 0.005    # s: the twin's RK4 step (its default, 1e-6 rad open-loop fidelity)


@dataclass(frozen=True)
class Window:
    g0: int               # first control period
    g1: int               # one past the last
    rows: slice           # log rows compared in this window
    rest: bool            # starts at rest (inside a stuck phase)
    theta0: float         # rad, from the log
    omega0: float         # rad/s, from the log (0 when at rest)


@dataclass
class Identification:
    """What ``identify`` found: per parameter value, 95 % interval and identifiability."""

    names: tuple[str, ...]
    value: dict            # name -> fitted value (also for the not identifiable ones)
    ci95: dict             # name -> (lo, hi)
    identifiable: dict     # name -> bool
    base: dict             # name -> the value the fit started from (--base)
    rms_residual_rad: float
    n_samples: int
    noise_rad: float       # the log's noise level estimated before the fit
    windows: list
    grid: Grid
    log: Log
    theta_fit: np.ndarray  # rad, the twin's θ at the log's times, fitted
    base_plant: dict       # the --base [plant] overrides
    wall_s: float
    nfev: int
    njev: int
    status: str

    def plant_table(self) -> dict:
        """The calibrated [plant]: the base's overrides with the identifiable values."""
        out = dict(self.base_plant)
        for n in self.names:
            if self.identifiable[n]:
                out[n] = float(self.value[n])
        return out

    def as_json(self) -> dict:
        params = {}
        for n in self.names:
            ok = self.identifiable[n]
            params[n] = {"value": float(self.value[n]) if ok else None,
                         "ci95": [float(x) for x in self.ci95[n]] if ok else None,
                         "identifiable": bool(ok), "unit": FITTABLE[n].unit,
                         "base_value": float(self.base[n])}
        return {"params": params, "rms_residual_rad": float(self.rms_residual_rad),
                "n_samples": int(self.n_samples), "noise_rad": float(self.noise_rad),
                "n_windows": len(self.windows), "dt_control_s": float(self.grid.dt),
                "uniform_log": bool(self.grid.uniform), "wall_time_s": float(self.wall_s),
                "nfev": int(self.nfev), "njev": int(self.njev), "status": self.status}


def parse_fit(text: str | None, source: str | None = None) -> tuple[str, ...]:
    """``"mu,J_s"`` -> ("mu", "J_s"); ScenarioError on an unknown or repeated name."""
    if text is None:
        return DEFAULT_FIT
    names = tuple(s.strip() for s in text.split(","))
    for n in names:
        if n not in FITTABLE:
            raise ScenarioError("--fit", f"unknown parameter {n!r} (fittable: "
                                f"{', '.join(FITTABLE)})", source)
    if len(set(names)) != len(names):
        raise ScenarioError("--fit", f"a parameter is named twice in {text!r}", source)
    return names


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


def _identify_scenario(base: Scenario, grid: Grid, periods: int) -> Scenario:
    """The base scenario reduced to what replaying a log needs: its plant, the log's control
    period, no sensors (the twin's true θ is compared), no task."""
    n_sub = max(1, math.ceil(grid.dt / MAX_DT_PHYSICS - 1e-9))
    dtp = grid.dt / n_sub
    sim = SimConfig(duration=periods * grid.dt, dt_physics=dtp, dt_control=grid.dt,
                    x0=(0.0, 0.0), seed=0)
    return dataclasses.replace(base, sim=sim, reference=HoldReference(),
                               sensors=SensorConfig(0.0, "ideal"),
                               disturbance=NoDisturbance(), expect={})


class Replay:
    """The log replayed window by window on the twin, for one parameter vector at a time."""

    def __init__(self, log: Log, grid: Grid, windows: list[Window], base: Scenario,
                 names: tuple[str, ...]):
        self.log, self.grid, self.windows, self.names = log, grid, windows, names
        self.base = base
        self.sc = _identify_scenario(base, grid, max(w.g1 - w.g0 for w in windows))
        self.tau = grid.tau.tolist()
        self.moving = [i for i, w in enumerate(windows) if not w.rest]

    def plant(self, values) -> Plant:
        p = dataclasses.replace(self.base.plant, **{n: float(v) for n, v in zip(self.names, values)})
        try:
            with warnings.catch_warnings():   # a candidate on the way may have a low μ
                warnings.simplefilter("ignore", EnergyCreatingMeshWarning)
                return Plant(p)
        except ValueError as e:
            raise ScenarioError("plant", f"the candidate plant is invalid ({e})",
                                self.log.source) from None

    def theta(self, values, theta0, omega0) -> np.ndarray:
        """The twin's θ (rad) at every log row, each window from (theta0[w], omega0[w])."""
        loop = ClosedLoop(Twin(self.sc, self.plant(values)))
        step, tau = loop.step, self.tau
        grid, out = self.grid, np.empty(self.log.n)
        dt, on_grid = grid.dt, grid.on_grid
        for w, win in enumerate(self.windows):
            obs = loop.reset((theta0[w], omega0[w]))
            TH, W = [obs.theta], [obs.theta_dot]
            push_th, push_w = TH.append, W.append
            try:
                for u in tau[win.g0:win.g1]:
                    _, _, th, om, _ = step(u)
                    push_th(th)
                    push_w(om)
            except RuntimeError:    # diverged, the twin stopped: hold its last state
                pad = win.g1 - win.g0 + 1 - len(TH)
                TH += [TH[-1]] * pad
                W += [0.0] * pad
            TH, W = np.asarray(TH), np.asarray(W)
            k = grid.k[win.rows] - win.g0
            s = grid.s[win.rows]
            if on_grid:
                out[win.rows] = TH[k]
                continue
            k1 = np.minimum(k + 1, len(TH) - 1)
            # cubic Hermite between grid states (θ, θ̇·dt at both ends)
            h00 = (1 + 2 * s) * (1 - s) ** 2
            h10 = s * (1 - s) ** 2
            h01 = s * s * (3 - 2 * s)
            h11 = s * s * (s - 1)
            out[win.rows] = h00 * TH[k] + h10 * dt * W[k] + h01 * TH[k1] + h11 * dt * W[k1]
        return out


class Problem:
    """The least-squares problem of one log: unknowns x = (parameters, each window's θ₀, each
    moving window's θ̇₀), residuals (twin θ − measured θ)/σ at every row."""

    def __init__(self, log: Log, names: tuple[str, ...], base: Scenario, window_s: float,
                 sigma: float, grid: Grid | None = None):
        self.log, self.sigma = log, sigma
        self.grid = grid if grid is not None else control_grid(log)
        self.windows = make_windows(log, self.grid, window_s, sigma)
        self.rp = Replay(log, self.grid, self.windows, base, names)
        self.specs = [FITTABLE[n] for n in names]
        self.P, self.nW, self.moving = len(names), len(self.windows), self.rp.moving
        self.n_free = self.P + self.nW + len(self.moving)
        extra = self.nW + len(self.moving)
        self.lo = np.array([f.lo for f in self.specs] + [-np.inf] * extra)
        self.hi = np.array([f.hi for f in self.specs] + [np.inf] * extra)
        self.row_window = np.empty(log.n, dtype=int)
        for w, win in enumerate(self.windows):
            self.row_window[win.rows] = w
        self._cache: dict = {}   # least_squares asks for r, then J, at the same x

    def x0(self, params) -> np.ndarray:
        w = self.windows
        x = np.array(list(params) + [v.theta0 for v in w] + [w[i].omega0 for i in self.moving])
        return np.clip(x, self.lo, self.hi)

    def _unpack(self, x):
        P, nW = self.P, self.nW
        om0 = np.zeros(nW)
        om0[self.moving] = x[P + nW:]
        return x[:P], x[P:P + nW], om0

    def _r(self, x) -> np.ndarray:
        return (self.rp.theta(*self._unpack(x)) - self.log.theta) / self.sigma

    def resid(self, x) -> np.ndarray:
        key = x.tobytes()
        if key not in self._cache:
            self._cache.clear()
            self._cache[key] = self._r(x)
        return self._cache[key]

    def jac(self, x) -> np.ndarray:
        """Forward differences; the windows' start values act on their own rows only, so all
        θ₀ are perturbed in one replay and all θ̇₀ in another: parameters + 2 replays."""
        r = self.resid(x)
        n, P, nW, moving = self.log.n, self.P, self.nW, self.moving
        J = np.zeros((n, len(x)))
        for j, f in enumerate(self.specs):
            h = FD_REL * f.typical
            if x[j] + h > self.hi[j]:
                h = -h
            xp = x.copy()
            xp[j] += h
            J[:, j] = (self._r(xp) - r) / h
        xp = x.copy()
        xp[P:P + nW] += FD_THETA
        J[np.arange(n), P + self.row_window] = (self._r(xp) - r) / FD_THETA
        if moving:
            xp = x.copy()
            xp[P + nW:] += FD_OMEGA
            d = (self._r(xp) - r) / FD_OMEGA
            col = np.full(nW, -1)
            col[moving] = P + nW + np.arange(len(moving))
            c = col[self.row_window]
            m = c >= 0
            J[np.flatnonzero(m), c[m]] = d[m]
        return J

    def solve(self, x0, loss: str, tol: float, max_nfev: int):
        return optimize.least_squares(self.resid, x0, jac=self.jac, bounds=(self.lo, self.hi),
                                      method="trf", x_scale="jac", loss=loss,
                                      f_scale=SOFT_L1_SCALE, xtol=tol, ftol=tol, gtol=1e-9,
                                      max_nfev=max_nfev)


def coarse_log(log: Log, grid: Grid) -> Log | None:
    """For a uniform log faster than the twin's physics step: every m-th row, m periods
    merged into one holding their mean torque (a torque change inside is averaged: only a
    starting point); None when that would not be m >= 2 times cheaper."""
    m = int(MAX_DT_PHYSICS / grid.dt + 1e-9)
    if not grid.uniform or m < 2 or log.n < 40 * m:
        return None
    n = (log.n - 1) // m
    idx = np.arange(n + 1) * m
    tau = np.append(log.tau_m[:n * m].reshape(n, m).mean(axis=1), log.tau_m[n * m])
    return Log(log.t[idx], tau, log.theta[idx],
               None if log.theta_dot is None else log.theta_dot[idx], log.t_offset, log.source)


def _carry_starts(src: Problem, xs: np.ndarray, dst: Problem, x0: np.ndarray) -> None:
    """Copy the fitted start values of src's windows into x0 for dst's windows that start at
    the same time in the same state (at rest or moving)."""
    P = dst.P
    starts = {round(w.g0 * src.grid.dt, 9): k for k, w in enumerate(src.windows)}
    smov = {k: j for j, k in enumerate(src.moving)}
    dmov = {k: j for j, k in enumerate(dst.moving)}
    for k, w in enumerate(dst.windows):
        ks = starts.get(round(w.g0 * dst.grid.dt, 9))
        if ks is None or src.windows[ks].rest != w.rest:
            continue
        x0[P + k] = xs[P + ks]
        if not w.rest:
            x0[P + dst.nW + dmov[k]] = xs[P + src.nW + smov[ks]]


def identify(log: Log, names=DEFAULT_FIT, base: Scenario | None = None,
             window_s: float = WINDOW_S) -> Identification:
    """Fit ``names`` (see :data:`FITTABLE`) to the log, the rest of the plant from ``base``."""
    t_wall = time.perf_counter()
    names = tuple(names)
    base = base if base is not None else Scenario("identify")
    src = log.source
    sigma = noise_level(log.theta)
    prob = Problem(log, names, base, window_s, sigma)
    grid, windows = prob.grid, prob.windows
    if log.n <= prob.n_free:
        raise ScenarioError("rows", f"{log.n} samples for {prob.n_free} unknowns ({len(names)} "
                            f"parameters and {prob.n_free - len(names)} window start values): "
                            "too few", src)
    defaults = model_defaults()
    start = []
    for n in names:
        v = getattr(base.plant, n)
        start.append(float(v if v is not None else defaults.get(n, 0.0)))
    P, specs, nfev, njev = len(names), prob.specs, 0, 0
    params = start
    # A fast log is first fitted on a coarse copy of itself (m times cheaper per replay) to
    # get near the optimum, where the full-rate fit then needs only a few iterations.
    clog = coarse_log(log, grid)
    if clog is not None:
        cp = Problem(clog, names, base, window_s, sigma)
        if clog.n > cp.n_free:
            pre = cp.solve(cp.x0(start), "linear", 1e-6, 60)
            params, nfev, njev = list(pre.x[:P]), nfev + pre.nfev, njev + (pre.njev or 0)
    # Gauss-Newton first (from far away nearly every residual would look like an outlier to
    # the robust loss, which then crawls), then the robust loss from there, so that a few bad
    # samples (glitches, a missed torque change) do not pull the fit.
    x0 = prob.x0(params)
    if clog is not None and clog.n > cp.n_free:
        _carry_starts(cp, pre.x, prob, x0)
    first = prob.solve(x0, "linear", 1e-7, 60)
    res = prob.solve(first.x, "soft_l1", 1e-9, 40)
    nfev += first.nfev + res.nfev
    njev += (first.njev or 0) + (res.njev or 0)
    resid, jac, meas = prob.resid, prob.jac, log.theta
    x = res.x
    r = resid(x)
    J = jac(x)
    dof = max(log.n - len(x), 1)
    s2 = float(r @ r) / dof              # residual variance (in units of the noise estimate²)
    cov = _covariance(J) * s2
    tq = float(stats.t.ppf(0.975, dof))
    value, ci, ident, basev = {}, {}, {}, {}
    for j, n in enumerate(names):
        v = float(x[j])
        half = tq * math.sqrt(cov[j, j]) if math.isfinite(cov[j, j]) else math.inf
        value[n], ci[n] = v, (v - half, v + half)
        ident[n] = half < IDENTIFIABLE_REL * max(abs(v), specs[j].typical)
        basev[n] = start[j]
    fit = r * sigma + meas
    return Identification(
        names=names, value=value, ci95=ci, identifiable=ident, base=basev,
        rms_residual_rad=float(np.sqrt(np.mean((fit - meas) ** 2))), n_samples=log.n,
        noise_rad=sigma, windows=windows, grid=grid, log=log, theta_fit=fit,
        base_plant=base.plant.overrides(), wall_s=time.perf_counter() - t_wall,
        nfev=int(nfev), njev=int(njev), status=res.message)


def _covariance(J: np.ndarray) -> np.ndarray:
    """(JᵀJ)⁻¹ by the SVD of the column-normalised Jacobian; a direction the data do not see
    (a singular value below 1e-10 of the largest) gives an infinite variance to every
    parameter it involves, instead of a huge finite number."""
    norms = np.linalg.norm(J, axis=0)
    n = J.shape[1]
    cov = np.full((n, n), np.inf)
    ok = norms > 0
    if not np.any(ok):
        return cov
    Jn = J[:, ok] / norms[ok]
    _, S, Vt = np.linalg.svd(Jn, full_matrices=False)
    small = S < 1e-10 * S[0]
    inv = np.where(small, 0.0, 1.0 / np.where(small, 1.0, S) ** 2)
    c = (Vt.T * inv) @ Vt / np.outer(norms[ok], norms[ok])
    blind = np.any(np.abs(Vt[small]) > 1e-6, axis=0) if np.any(small) else np.zeros(ok.sum(), bool)
    d = np.diag(c).copy()
    d[blind] = np.inf
    idx = np.flatnonzero(ok)
    cov[np.ix_(idx, idx)] = c
    cov[idx, idx] = d
    return cov
