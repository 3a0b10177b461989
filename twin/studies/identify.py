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
intervals come from a sandwich covariance that holds for correlated residuals (quantisation)
and the robust loss (:mod:`twin.studies.identify_cov`), and a parameter whose interval is
wider than :data:`IDENTIFIABLE_REL` of its size is reported as not identifiable by this log
rather than with a number.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import stats

from twin.core.plant import Plant, model_defaults
from twin.core.scenario import Scenario
from twin.errors import ScenarioError
from twin.studies.identify_cov import (Quantiser, covariance, encoder_step, rest_runs,
                                       sandwich)
from twin.studies.identify_log import Grid, Log
from twin.studies.identify_problem import (BELT_PARAMS, FITTABLE, SOFT_L1_SCALE,  # noqa: F401
                                           Fittable,
                                           Problem, coarse_log, carry_starts)
from twin.studies.identify_pool import replay_pool
from twin.studies.identify_windows import Window, make_windows, noise_level  # noqa: F401

DEFAULT_FIT = tuple(n for n in FITTABLE if n not in BELT_PARAMS)   # + the belt's on a belt base
WINDOW_S = 1.0            # s, default window length
COARSE_TOL = 1e-3         # the coarse start's xtol and ftol (its fit is only a starting point)
BELT_WINDOW_PERIODS = 20  # behind a belt the default window: this many periods of its resonance
IDENTIFIABLE_REL = 0.2    # a 95 % half-width above this fraction of max(|value|, typical): not identifiable


@dataclass
class Identification:
    """What ``identify`` found: per parameter value, 95 % interval and identifiability."""

    names: tuple[str, ...]
    value: dict            # name -> fitted value (also for the not identifiable ones)
    ci95: dict             # name -> (lo, hi)
    half_jacobian: dict    # name -> the 95 % half-width s²(JᵀJ)⁻¹ alone would give (white noise)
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
    encoder_step: float | None   # rad, the log's quantisation step (None: not on a grid)
    wall_s: float
    nfev: int
    njev: int
    status: str
    rms_motor_rad: float | None = None   # behind a belt with the motor channel: its rms residual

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
                "uniform_log": bool(self.grid.uniform),
                "encoder_step_rad": None if self.encoder_step is None else float(self.encoder_step),
                "wall_time_s": float(self.wall_s),
                "nfev": int(self.nfev), "njev": int(self.njev), "status": self.status,
                "rms_motor_residual_rad": (None if self.rms_motor_rad is None
                                           else float(self.rms_motor_rad))}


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


def default_window(base: Scenario) -> float:
    """The default window (s): WINDOW_S; behind a belt BELT_WINDOW_PERIODS periods of its
    fastest resonance (0.09 s at 1e4 Nm/rad): over a longer window a few % of error in the
    resonance drifts its ringing's phase by whole cycles and the cost in k has local minima
    (docs/identify.md)."""
    if base.plant.belt_stiffness is None:
        return WINDOW_S
    from twin.core.belt_step import fastest_rate
    return min(WINDOW_S, BELT_WINDOW_PERIODS * 2 * math.pi / fastest_rate(Plant(base.plant)))


def _stages(prob: Problem, log: Log, base: Scenario, window_s: float, sigma: float,
            start: list, pool):
    """The fit's stages from the start values: (the last stage's result, residuals, Jacobians)."""
    names, grid, P = prob.rp.names, prob.grid, prob.P
    params, nfev, njev = start, 0, 0
    # A fast log is first fitted on a coarse copy of itself (m times cheaper per replay) to
    # get near the optimum, where the full-rate fit then needs only a few iterations. The
    # coarse fit is itself off by the averaging of its torques (a few per cent): converged to
    # COARSE_TOL, not further (1e-6 took 14 Jacobians where 1e-3 takes 8, the full-rate fit
    # after it the same 4 either way, the result the same to 1e-9).
    # (not behind a belt: a coarse period's mean torque would average its excitation away)
    clog = coarse_log(log, grid) if base.plant.belt_stiffness is None else None
    if clog is not None:
        cp = Problem(clog, names, base, window_s, sigma)
        cp.pool = pool
        if clog.n > cp.n_free:
            pre = cp.solve(cp.x0(start), "linear", COARSE_TOL, 60)
            params, nfev, njev = list(pre.x[:P]), nfev + pre.nfev, njev + (pre.njev or 0)
    # Gauss-Newton first (from far away nearly every residual would look like an outlier to
    # the robust loss, which then crawls), then the robust loss from there, so that a few bad
    # samples (glitches, a missed torque change) do not pull the fit.
    x0 = prob.x0(params)
    if clog is not None and clog.n > cp.n_free:
        carry_starts(cp, pre.x, prob, x0)
    first = prob.solve(x0, "linear", 1e-7, 60)
    res = prob.solve(first.x, "soft_l1", 1e-9, 40)
    nfev += first.nfev + res.nfev
    njev += (first.njev or 0) + (res.njev or 0)
    return res, nfev, njev


def _sandwich(prob: Problem, log: Log, r, J, x, fit, step, sigma: float) -> np.ndarray:
    """The parameters' covariance at the optimum (twin.studies.identify_cov.sandwich), with
    the encoder's quantisation model on a quantised log (not with the motor channel)."""
    # the noise before the quantiser: the residual variance less its Q²/12 (weighted as the
    # fit weights the rows: a run of one reading counts once, not by its length)
    w_sum = log.n if prob.row_scale is None else float(np.sum(prob.row_scale ** 2))
    v_row = float(r[:log.n] @ r[:log.n]) * sigma ** 2 / max(w_sum - len(x), 1.0)
    quant = None if step is None or prob.motor else Quantiser(
        step, math.sqrt(max(v_row - step ** 2 / 12, 0.0)), fit, sigma, prob.row_scale)
    labels = rest_runs(fit)
    if prob.motor:     # the motor channel's rows: each its own (its noise is white)
        labels = np.r_[labels, labels[-1] + 1 + np.arange(log.n)]
    return sandwich(J, r, prob.P, prob.blocks(), SOFT_L1_SCALE, labels=labels, quantiser=quant)


def identify(log: Log, names=DEFAULT_FIT, base: Scenario | None = None,
             window_s: float | None = None, workers: int | None = None) -> Identification:
    """Fit ``names`` (see :data:`FITTABLE`) to the log, the rest of the plant from ``base``;
    windows of ``window_s`` (None: :func:`default_window`). The Jacobians' replays run on
    ``workers`` processes (None: one per core; 1: all here) when the log is long enough for
    that to pay (:func:`twin.studies.identify_pool.replay_pool`): the result is the same bit
    for bit. A script calling this needs the ``if __name__ == "__main__":`` guard of
    multiprocessing's spawn start method."""
    t_wall = time.perf_counter()
    names = tuple(names)
    base = base if base is not None else Scenario("identify")
    src = log.source
    belt = [n for n in names if n in BELT_PARAMS]
    if belt and base.plant.belt_stiffness is None:
        raise ScenarioError("--fit", f"{belt[0]} needs a compliant plant: the base is rigid "
                            "(give --base a scenario with [plant] belt_stiffness)", src)
    window_s = default_window(base) if window_s is None else window_s
    sigma = noise_level(log.theta)
    # behind a belt with the motor encoder logged, its angle is a second residual channel
    sigma_m = (noise_level(log.motor_angle) if base.plant.belt_stiffness is not None
               and log.motor_angle is not None and log.motor_velocity is not None else None)
    prob = Problem(log, names, base, window_s, sigma, sigma_motor=sigma_m)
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
    P, specs = len(names), prob.specs
    with replay_pool(workers, prob) as pool:
        prob.pool = pool
        res, nfev, njev = _stages(prob, log, base, window_s, sigma, start, pool)
        x = res.x
        r = prob.resid(x)
        J = prob.jac(x)
        prob.pool = None
    meas = log.theta
    dof = max(len(r) - len(x), 1)
    naive = covariance(J) * float(r @ r) / dof     # white noise: the Jacobian alone
    fit = prob.theta(x)
    step = encoder_step(meas)
    cov = _sandwich(prob, log, r, J, x, fit, step, sigma)
    tq = float(stats.t.ppf(0.975, dof))
    belt_ok, rms_m = True, None
    if prob.motor and any(n in BELT_PARAMS for n in names):
        # behind a belt: not identifiable when the fit stopped on its evaluation budget or
        # left the motor channel above its noise (not converged), or the log barely moves the
        # belt (twin.studies.identify_belt)
        from twin.studies.identify_belt import MIN_SIGNAL, MOTOR_RMS_MAX, belt_check
        rms_m, signal = belt_check(prob, x, fit)
        belt_ok = (res.status != 0 and rms_m <= MOTOR_RMS_MAX * sigma_m
                   and signal >= MIN_SIGNAL)
    value, ci, ident, basev, half_j = {}, {}, {}, {}, {}
    for j, n in enumerate(names):
        v = float(x[j])
        ok = math.isfinite(cov[j, j]) and math.isfinite(naive[j, j])
        half = tq * math.sqrt(cov[j, j]) if ok else math.inf
        half_j[n] = tq * math.sqrt(naive[j, j]) if ok else math.inf
        value[n], ci[n] = v, (v - half, v + half)
        ident[n] = (half < IDENTIFIABLE_REL * max(abs(v), specs[j].typical)
                    and (belt_ok or n not in BELT_PARAMS))
        basev[n] = start[j]
    return Identification(
        names=names, value=value, ci95=ci, half_jacobian=half_j, identifiable=ident, base=basev,
        rms_residual_rad=float(np.sqrt(np.mean((fit - meas) ** 2))), n_samples=log.n,
        noise_rad=sigma, windows=windows, grid=grid, log=log, theta_fit=fit,
        base_plant=base.plant.overrides(), encoder_step=step, wall_s=time.perf_counter() - t_wall,
        nfev=int(nfev), njev=int(njev), status=res.message, rms_motor_rad=rms_m)

