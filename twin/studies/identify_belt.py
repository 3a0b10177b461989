"""Calibration behind a compliant belt: the windows' start states from the motor encoder.

With the motor columns logged, a window's start twist δ₀ = φ_m0 − N θ₀ sets the ringing of
the belt through the window, and N = 180: the axis angle from the log (noise σ_θ) would put
the start twist N·σ_θ off (1.8e-3 rad at σ_θ = 1e-5 rad, a torque k·δ of ~20 Nm, 5× the
excitation's chirp) and so start every window with a spurious ringing; the fit then has to
remove it by moving θ₀ to σ_m/N (5e-8 rad), through the mesh's stuck/moving switches, and
ends in local minima of the start values (measured: docs/identify.md). So the start angle
is taken from the motor encoder and a quasi-static twist instead, θ₀ = (φ_m0 − δ̂₀)/N with
δ̂₀ = (τ_m − J_1 φ̈_m)/k (the motor's equation of motion, the belt's damping torque
neglected), and a moving window's start speed from the motor's, θ̇₀ = φ̇_m0/N (the twist
rate is a small fraction of it; the quadratic fit to θ uses only a few rows during a chirp,
whose torque changes every period).
"""

from __future__ import annotations

import numpy as np


def motor_starts(prob, params) -> tuple[np.ndarray, np.ndarray]:
    """(θ₀ per window, θ̇₀ per moving window) from the log's motor columns for the
    candidate ``params`` of ``prob`` (a :class:`twin.studies.identify_problem.Problem` with
    the motor channel)."""
    log, grid, windows = prob.log, prob.grid, prob.windows
    v = prob.rp.plant(params).belt.values
    t0 = np.array([w.g0 * grid.dt for w in windows])
    tau0 = np.array([prob.rp.tau[w.g0] for w in windows])   # the torque of the first period
    acc = np.gradient(log.motor_velocity, log.t)
    delta = (tau0 - v.J_1 * np.interp(t0, log.t, acc)) / v.k
    theta0 = (np.interp(t0, log.t, log.motor_angle) - delta) / v.ratio
    omega0 = np.interp(t0[prob.moving], log.t, log.motor_velocity) / v.ratio
    return theta0, omega0


MOTOR_RMS_MAX = 1.1    # a belt fit whose motor residual is above this × σ_m has not converged
                       # (0.94…1.00 measured at converged fits; 1.17 on one that stopped 0.3 % off)
MIN_SIGNAL = 100.0     # the fitted twist's variation inside the windows, Σ(δ − δ̄_w)²/σ_m², at
                       # least this × the number of windows (noise fitted as ringing gives ~3)


def belt_check(prob, x, theta_fit: np.ndarray) -> tuple[float, float]:
    """(rms of the motor channel's residual (rad), the belt's signal: the fitted twist's
    variation about each window's mean, in σ_m² per window) at the fitted unknowns x."""
    P = prob.P
    phm = prob.motor_angle(x)
    ratio = prob.rp.plant(x[:P]).belt.values.ratio
    delta = phm - ratio * theta_fit
    s = 0.0
    for w in prob.windows:
        d = delta[w.rows]
        if len(d):
            s += float(np.sum((d - d.mean()) ** 2))
    rms = float(np.sqrt(np.mean((phm - prob.log.motor_angle) ** 2)))
    return rms, s / prob.sigma_motor ** 2 / max(len(prob.windows), 1)
