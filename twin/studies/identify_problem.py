"""Calibration, the least-squares problem: the fittable parameters, the log replayed window by
window on the twin for one parameter vector, the residuals and their Jacobian, and the coarse
copy of a fast log that gives the fit its starting point."""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass

import numpy as np

from twin.core import belt_step
from twin.core.disturbances import NoDisturbance
from twin.core.loop import ClosedLoop
from twin.core.plant import Plant
from twin.core.references import HoldReference
from twin.core.scenario import Scenario, SensorConfig, SimConfig
from twin.core.twin import Twin
from twin.core.wormgear import EnergyCreatingMeshWarning
from twin.errors import ScenarioError
from twin.studies.identify_cov import reading_weights
from twin.studies.identify_log import Grid, Log, control_grid
from twin.studies.identify_windows import Window, make_windows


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
    # a compliant base only ([plant] belt_stiffness set): the belt on the motor shaft
    "belt_stiffness": Fittable("Nm/rad", 1e4, 1e2, 1e6),
    "belt_damping": Fittable("Nm·s/rad", 1.0, 0.0, 100.0),
}
BELT_PARAMS = ("belt_stiffness", "belt_damping")
FD_REL = 1e-6             # finite-difference step of a parameter, relative to its typical size
FD_THETA = 1e-6           # rad, of the windows' initial angles
FD_OMEGA = 1e-5           # rad/s, of their initial speeds
FD_MOTOR = 1e-6           # rad, of their motor's initial angles (a belt)
FD_MOTOR_SPEED = 1e-5     # rad/s, of their motor's initial speeds (a belt)
SOFT_L1_SCALE = 3.0       # noise levels at which the soft-L1 loss starts to discount a residual
MAX_DT_PHYSICS = 0.005    # s: the twin's RK4 step (its default, 1e-6 rad open-loop fidelity)
BELT_STEP = 0.3           # behind a belt the step is at most this over its fastest rate (~1e-8 rad)


def _identify_scenario(base: Scenario, grid: Grid, periods: int,
                       plant: Plant | None = None) -> Scenario:
    """The base scenario reduced to what replaying a log needs: its plant, the log's control
    period, no sensors (the twin's true θ is compared), no task. Behind a belt (``plant``
    compliant) the physics step also resolves the belt: at most BELT_STEP / its fastest rate."""
    top = MAX_DT_PHYSICS
    if plant is not None and plant.belt is not None:
        top = min(top, BELT_STEP / belt_step.fastest_rate(plant))
    n_sub = max(1, math.ceil(grid.dt / top - 1e-9))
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
        self.periods = max(w.g1 - w.g0 for w in windows)
        self.sc = _identify_scenario(base, grid, self.periods)
        self.tau = grid.tau.tolist()
        self.moving = [i for i, w in enumerate(windows) if not w.rest]
        self._last_plant = None

    def __getstate__(self):     # pickled for a helper process: without the plant cache
        return dict(self.__dict__, _last_plant=None)

    def plant(self, values) -> Plant:
        """The candidate's plant; the last one again for the same values (the replays of a
        Jacobian's start-value columns share the residual's parameters)."""
        key = tuple(float(v) for v in values)
        if self._last_plant is not None and self._last_plant[0] == key:
            return self._last_plant[1]
        plant = self._make_plant(key)
        self._last_plant = (key, plant)
        return plant

    def _make_plant(self, values) -> Plant:
        p = dataclasses.replace(self.base.plant, **{n: float(v) for n, v in zip(self.names, values)})
        try:
            with warnings.catch_warnings():   # a candidate on the way may have a low μ
                warnings.simplefilter("ignore", EnergyCreatingMeshWarning)
                return Plant(p)
        except ValueError as e:
            raise ScenarioError("plant", f"the candidate plant is invalid ({e})",
                                self.log.source) from None

    def start(self, plant: Plant, win: Window, theta0: float, omega0: float,
              motor0: tuple | None = None) -> tuple:
        """A window's start state: (θ₀, θ̇₀); behind a belt also the motor's (φ_m, φ̇_m): the
        log's motor_angle and motor_velocity if it has them, else the belt wound
        quasi-statically to the torque held over the period before the window (φ_m =
        N θ₀ + τ/k, φ̇_m = N θ̇₀; relaxed before the first)."""
        if plant.belt is None:
            return theta0, omega0
        log, t0 = self.log, win.g0 * self.grid.dt
        if motor0 is not None:       # fitted with the motor channel: (φ_m0, φ̇_m0)
            return theta0, omega0, float(motor0[0]), float(motor0[1])
        if log.motor_angle is not None and log.motor_velocity is not None:
            return (theta0, omega0, float(np.interp(t0, log.t, log.motor_angle)),
                    float(np.interp(t0, log.t, log.motor_velocity)))
        v = plant.belt.values
        tau = self.tau[win.g0 - 1] if win.g0 > 0 else 0.0
        return theta0, omega0, v.ratio * theta0 + tau / v.k, v.ratio * omega0

    def theta(self, values, theta0, omega0, motor0=None, motor: bool = False, only=None):
        """The twin's θ (rad) at every log row, each window from (theta0[w], omega0[w]) (and
        the motor from motor0[w] = (φ_m0, φ̇_m0) if given); with ``motor`` (a compliant
        plant) (θ, φ_m): the motor angle at every row too. ``only``: the windows to replay
        (a set; the other rows are left unset): each window starts from its own state, so a
        window replayed alone gives the same floats."""
        plant = self.plant(values)
        sc = self.sc if plant.belt is None else _identify_scenario(self.base, self.grid,
                                                                    self.periods, plant)
        twin = Twin(sc, plant)
        loop = ClosedLoop(twin)
        step, tau, n_sub = loop.step, self.tau, sc.sim.n_sub
        blank = np.empty if only is None else np.zeros    # rows not replayed: 0, not garbage
        out = blank(self.log.n)
        out_m = blank(self.log.n) if motor else None
        for w, win in enumerate(self.windows):
            if only is not None and w not in only:
                continue
            m0 = None if motor0 is None else motor0[w]
            obs = loop.reset(self.start(plant, win, theta0[w], omega0[w], m0))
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
            out[win.rows] = self._at_rows(win, np.asarray(TH), np.asarray(W))
            if motor:
                h = twin.history()
                PH = _padded(h["motor_angle"][::n_sub], len(TH))
                WM = _padded(h["motor_velocity"][::n_sub], len(TH), hold=False)
                out_m[win.rows] = self._at_rows(win, PH, WM)
        return (out, out_m) if motor else out

    def _at_rows(self, win: Window, TH: np.ndarray, W: np.ndarray) -> np.ndarray:
        """A window's grid states (angle, speed) at its log rows."""
        grid = self.grid
        k = grid.k[win.rows] - win.g0
        if grid.on_grid:
            return TH[k]
        s, dt = grid.s[win.rows], grid.dt
        k1 = np.minimum(k + 1, len(TH) - 1)
        # cubic Hermite between grid states (θ, θ̇·dt at both ends)
        h00 = (1 + 2 * s) * (1 - s) ** 2
        h10 = s * (1 - s) ** 2
        h01 = s * s * (3 - 2 * s)
        h11 = s * s * (s - 1)
        return h00 * TH[k] + h10 * dt * W[k] + h01 * TH[k1] + h11 * dt * W[k1]


def _padded(a: np.ndarray, n: int, hold: bool = True) -> np.ndarray:
    """The first n values of a, a run that stopped early held at its last (or 0)."""
    if len(a) >= n:
        return a[:n]
    return np.r_[a, np.full(n - len(a), a[-1] if hold else 0.0)]


class Problem:
    """The least-squares problem of one log: unknowns x = (parameters, each window's θ₀, each
    moving window's θ̇₀), residuals (twin θ − measured θ)/σ at every row; with
    ``sigma_motor`` (a compliant plant, a log with the motor columns) then also
    (twin φ_m − logged φ_m)/σ_m at every row: the drive's motor encoder as a second channel,
    and x ends with each window's motor start angle φ_m0, then each one's speed φ̇_m0.
    On a quantised log (without the motor channel, whose covariance has no quantisation model)
    each θ residual carries the square root of its row's weight: a run of one reading counts
    as one observation (its rows share one error; twin.studies.identify_cov.reading_weights)."""

    def __init__(self, log: Log, names: tuple[str, ...], base: Scenario, window_s: float,
                 sigma: float, grid: Grid | None = None, sigma_motor: float | None = None):
        self.log, self.sigma, self.sigma_motor = log, sigma, sigma_motor
        self.motor = sigma_motor is not None
        w = None if self.motor else reading_weights(log.theta, sigma)
        self.row_scale = None if w is None else np.sqrt(w)      # the θ residuals' factors
        self.grid = grid if grid is not None else control_grid(log)
        self.windows = make_windows(log, self.grid, window_s, sigma)
        self.rp = Replay(log, self.grid, self.windows, base, names)
        self.specs = [FITTABLE[n] for n in names]
        self.P, self.nW, self.moving = len(names), len(self.windows), self.rp.moving
        # with the motor channel each window's motor start (φ_m0, then φ̇_m0) is fitted too,
        # after the rest (the logged start's noise would otherwise persist through the window:
        # a drive's velocity is its encoder differenced, 0.03 rad/s of noise at 2 kHz)
        extra = self.nW + len(self.moving) + (2 * self.nW if self.motor else 0)
        self.n_free = self.P + extra
        self.lo = np.array([f.lo for f in self.specs] + [-np.inf] * extra)
        self.hi = np.array([f.hi for f in self.specs] + [np.inf] * extra)
        self.row_window = np.empty(log.n, dtype=int)
        for w, win in enumerate(self.windows):
            self.row_window[win.rows] = w
        if self.motor:            # the motor channel's rows follow θ's, window by window alike
            self.row_window = np.r_[self.row_window, self.row_window]
        self._cache: dict = {}   # least_squares asks for r, then J, at the same x
        self._jac_at = None      # (x's bytes, J) of the last Jacobian
        self._halves = None      # the windows cut in two for the pool (_shared)
        self.pool = None         # a ReplayPool (twin.studies.identify_pool): the Jacobian's
                                 # replays shared with its processes

    def x0(self, params) -> np.ndarray:
        w = self.windows
        x = list(params) + [v.theta0 for v in w] + [w[i].omega0 for i in self.moving]
        if self.motor:       # θ₀, θ̇₀ from the motor encoder (twin.studies.identify_belt)
            from twin.studies.identify_belt import motor_starts
            th0, om0 = motor_starts(self, params)
            P, nW = len(params), self.nW
            x[P:P + nW], x[P + nW:P + nW + len(self.moving)] = list(th0), list(om0)
            t0 = [v.g0 * self.grid.dt for v in w]
            log = self.log
            x += list(np.interp(t0, log.t, log.motor_angle))
            x += list(np.interp(t0, log.t, log.motor_velocity))
        return np.clip(np.array(x), self.lo, self.hi)

    def blocks(self) -> list[tuple[slice, list[int]]]:
        """Per window: its rows and the columns of its start values in x (the covariance's
        independent blocks, twin.studies.identify_cov.sandwich)."""
        mov = {k: j for j, k in enumerate(self.moving)}
        P, nW, n = self.P, self.nW, self.log.n
        def rows(w):
            if not self.motor:
                return w.rows
            r = np.arange(w.rows.start, w.rows.stop)
            return np.r_[r, n + r]
        m0 = P + nW + len(self.moving)
        def motor(k):
            return [m0 + k, m0 + nW + k] if self.motor else []
        return [(rows(w), [P + k] + ([P + nW + mov[k]] if k in mov else []) + motor(k))
                for k, w in enumerate(self.windows)]

    def _unpack(self, x):
        P, nW = self.P, self.nW
        om0 = np.zeros(nW)
        m0 = P + nW + len(self.moving)
        om0[self.moving] = x[P + nW:m0]
        if not self.motor:
            return x[:P], x[P:P + nW], om0
        return x[:P], x[P:P + nW], om0, np.stack((x[m0:m0 + nW], x[m0 + nW:m0 + 2 * nW]), 1)

    def theta(self, x) -> np.ndarray:
        """The twin's θ (rad) at every row for the unknowns x."""
        return self.rp.theta(*self._unpack(x))

    def motor_angle(self, x) -> np.ndarray:
        """The twin's φ_m (rad) at every row for the unknowns x (a compliant plant)."""
        return self.rp.theta(*self._unpack(x), motor=True)[1]

    def _r(self, x, only=None) -> np.ndarray:
        if not self.motor:
            return self._weighted((self.rp.theta(*self._unpack(x), only=only) - self.log.theta)
                                  / self.sigma)
        th, ph = self.rp.theta(*self._unpack(x), motor=True, only=only)
        return np.r_[self._weighted((th - self.log.theta) / self.sigma),
                     (ph - self.log.motor_angle) / self.sigma_motor]

    def _weighted(self, r: np.ndarray) -> np.ndarray:
        return r if self.row_scale is None else r * self.row_scale

    def resid(self, x) -> np.ndarray:
        key = x.tobytes()
        if key not in self._cache:
            self._cache.clear()
            self._cache[key] = self._r(x) if self.pool is None else self._shared(x)
        return self._cache[key]

    def _shared(self, x) -> np.ndarray:
        """The residual at x with its windows cut into halves of about equal length, replayed
        at once by the pool's processes: the same floats as ``_r(x)``."""
        if self._halves is None:
            n = np.array([w.g1 - w.g0 for w in self.windows])
            cut = int(np.searchsorted(np.cumsum(n), n.sum() / 2))
            first = frozenset(range(cut + 1))
            self._halves = (first, frozenset(range(len(n))) - first,
                            np.isin(self.row_window, list(first), invert=True))
        a, b, rows_b = self._halves
        if not b:
            return self._r(x)
        ra, rb = self.replays([(x, a), (x, b)])
        ra[rows_b] = rb[rows_b]
        return ra

    def jac(self, x) -> np.ndarray:
        """Forward differences; the windows' start values act on their own rows only, so all
        θ₀ are perturbed in one replay and all θ̇₀ in another: parameters + 2 replays. The
        last one is kept: least_squares ends on an x whose Jacobian it has asked for, which
        the covariance then needs again."""
        key = x.tobytes()
        if self._jac_at is None or self._jac_at[0] != key:
            self._jac_at = (key, self._jac(x))
        return self._jac_at[1].copy()   # least_squares scales it in place for a robust loss

    def _jac(self, x) -> np.ndarray:
        r = self.resid(x)
        n, P, nW, moving = len(r), self.P, self.nW, self.moving
        m0 = P + nW + len(moving)
        J = np.zeros((n, len(x)))
        steps, xs = [], []       # the candidates, each replayed once (replays): in order
        for j, f in enumerate(self.specs):
            h = FD_REL * f.typical
            if x[j] + h > self.hi[j]:
                h = -h
            xp = x.copy()
            xp[j] += h
            steps.append(h)
            xs.append(xp)
        xp = x.copy()
        xp[P:P + nW] += FD_THETA
        xs.append(xp)
        if self.motor:       # each window's motor start acts on its own rows of both channels
            xp = x.copy()
            xp[m0:m0 + nW] += FD_MOTOR
            xs.append(xp)
            xp = x.copy()
            xp[m0 + nW:m0 + 2 * nW] += FD_MOTOR_SPEED
            xs.append(xp)
        if moving:
            xp = x.copy()
            xp[P + nW:m0] += FD_OMEGA
            xs.append(xp)
        rs = iter(self.replays(xs))
        for j, h in enumerate(steps):
            J[:, j] = (next(rs) - r) / h
        J[np.arange(n), P + self.row_window] = (next(rs) - r) / FD_THETA
        if self.motor:
            J[np.arange(n), m0 + self.row_window] = (next(rs) - r) / FD_MOTOR
            J[np.arange(n), m0 + nW + self.row_window] = (next(rs) - r) / FD_MOTOR_SPEED
        if moving:
            d = (next(rs) - r) / FD_OMEGA
            col = np.full(nW, -1)
            col[moving] = P + nW + np.arange(len(moving))
            c = col[self.row_window]
            m = c >= 0
            J[np.flatnonzero(m), c[m]] = d[m]
        return J

    def replays(self, xs) -> list[np.ndarray]:
        """The residuals at each of the candidates xs (not cached): shared with the helper
        processes of ``self.pool`` if one is set (twin.studies.identify_pool), else one
        after another here; the same floats either way."""
        if self.pool is not None:
            return self.pool.map(self, xs, self._task)
        return [self._task(t) for t in xs]

    def _task(self, t) -> np.ndarray:
        """A replay: a candidate x (every window), or (x, the windows to replay)."""
        return self._r(*t) if isinstance(t, tuple) else self._r(t)

    def __getstate__(self):
        # what a helper process gets: the problem without its caches and pool
        return dict(self.__dict__, _cache={}, _jac_at=None, pool=None)

    def solve(self, x0, loss: str, tol: float, max_nfev: int):
        # imported here: a replay helper (twin.studies.identify_pool) never solves, and
        # scipy.optimize is ~0.3 s of its start, on a core the fit is waiting for
        from scipy import optimize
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
    def sub(a):
        return None if a is None else a[idx]
    return Log(log.t[idx], tau, log.theta[idx], sub(log.theta_dot), log.t_offset, log.source,
               sub(log.motor_angle), sub(log.motor_velocity))


def carry_starts(src: Problem, xs: np.ndarray, dst: Problem, x0: np.ndarray) -> None:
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
