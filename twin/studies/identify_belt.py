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
