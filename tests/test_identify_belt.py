"""identify behind a compliant belt: the windows' start values on a log of tests/oracle_belt.py
(docs/identify.md, "A compliant axis")."""

from __future__ import annotations

import numpy as np
import pytest

from tests import oracle, oracle_belt
from twin.core.params import PlantParams
from twin.core.plant import Plant
from twin.core.scenario import from_dict
from twin.studies.excite import design
from twin.studies.identify import default_window
from twin.studies.identify_log import Log
from twin.studies.identify_problem import Problem
from twin.studies.identify_windows import noise_level

RIGID = {"mu": 0.13, "J_s": 7.5, "load_mass": 23.0, "viscous": 4.0}
J_G_REST = 0.07908 + 0.525368 + 0.189     # J_g0 + J_c + J_f of the model (J_g = J_s + this)
K, C, NOISE = 1.2e4, 0.8, 1e-5


@pytest.fixture(scope="module")
def trial():
    """The 1.5 s excite experiment designed on a base of k = 1e4, c = 1 and the oracle's
    solution of it on the true belt: (base plant, torque schedule, log period, solution)."""
    base_plant = dict(RIGID, belt_stiffness=1e4, belt_damping=1.0)
    exp = design(1.5, plant=Plant(PlantParams(**base_plant)))
    sched, dt = exp["controller"]["torque"], exp["sim"]["dt_control"]
    sol = oracle_belt.solve(sched, 1.5, mu=RIGID["mu"], J_g=RIGID["J_s"] + J_G_REST,
                            m=RIGID["load_mass"], b=RIGID["viscous"], k=K, c=C)
    return base_plant, sched, dt, sol


def test_window_starts_from_the_motor_encoder_reach_the_noise_at_the_true_belt(trial):
    """At the true k and c, fitting only the windows' start values from Problem.x0 reaches the
    noise's cost within 4 evaluations. With θ₀ taken from the log's θ (N·σ_θ ≈ 1.8 mrad of
    start twist) it ended, converged, in local minima of the start values at 1.47× the
    noise's cost (8459 for 6002 rows), which then moved k (docs/identify.md)."""
    base_plant, sched, dt, sol = trial
    t = np.arange(round(1.5 / dt) + 1) * dt
    o = sol(t)
    th = o["theta"] + np.random.default_rng(1).normal(0, NOISE, len(t))
    ph = o["motor_angle"] + np.random.default_rng(11).normal(0, NOISE, len(t))
    log = Log(t, oracle.torque_at(sched, t + 1e-12), th, None, 0.0, "log", ph,
              o["motor_velocity"])
    truth = from_dict({"name": "b", "plant": dict(RIGID, belt_stiffness=K, belt_damping=C)})
    window = default_window(from_dict({"name": "b", "plant": base_plant}))
    prob = Problem(log, (), truth, window, noise_level(th), sigma_motor=noise_level(ph))
    res = prob.solve(prob.x0([]), "linear", 1e-8, 4)   # there within 4 (0.993 after 3)
    cost = float(res.fun @ res.fun)
    rows = 2 * log.n - prob.n_free
    assert cost < 1.1 * rows, (cost, rows)


def test_the_motor_start_speeds_are_fitted_so_a_noisy_logged_velocity_does_not_ring_the_belt(trial):
    """The logged motor velocity with 0.03 rad/s of noise (its encoder differenced), over the
    two windows where the chirp crosses the resonance (0.85-1.05 s of the trial's log): at the
    true belt the start-value fit reaches the noise's cost; with the start speeds held at the
    logged ones (the fit before session 7) their noise rings the belt through each window: its
    cost is higher by far more than two more unknowns fitted to noise could explain (a
    χ²(2) difference: above 20 with probability 5e-5; measured 70, and 180 on another draw)."""
    base_plant, sched, dt, sol = trial
    t = np.arange(round(1.5 / dt) + 1) * dt
    sel = (t >= 0.85 - 1e-12) & (t <= 1.05 + 1e-12)
    o = sol(t[sel])
    n = int(sel.sum())
    th = o["theta"] + np.random.default_rng(1).normal(0, NOISE, n)
    ph = o["motor_angle"] + np.random.default_rng(11).normal(0, NOISE, n)
    wm = o["motor_velocity"] + np.random.default_rng(21).normal(0, 0.03, n)
    log = Log(t[sel] - t[sel][0], oracle.torque_at(sched, t[sel] + 1e-12), th, None, 0.0, "log",
              ph, wm)
    truth = from_dict({"name": "b", "plant": dict(RIGID, belt_stiffness=K, belt_damping=C)})
    window = default_window(from_dict({"name": "b", "plant": base_plant}))
    costs, rows = {}, None
    for held in (False, True):
        prob = Problem(log, (), truth, window, noise_level(th), sigma_motor=noise_level(ph))
        x0 = prob.x0([])
        starts = [w.g0 * prob.grid.dt for w in prob.windows]
        assert np.array_equal(x0[-prob.nW:], np.interp(starts, log.t, wm))   # logged speeds
        if held:    # the speeds pinned to their start values
            speeds = slice(len(x0) - prob.nW, len(x0))
            prob.lo, prob.hi = prob.lo.copy(), prob.hi.copy()
            prob.lo[speeds], prob.hi[speeds] = x0[speeds] - 1e-12, x0[speeds] + 1e-12
        res = prob.solve(x0, "linear", 1e-8, 30)
        costs[held] = float(res.fun @ res.fun)
        rows = 2 * log.n - prob.n_free          # the same for both: the speeds still count
    assert costs[False] < 1.05 * rows, (costs, rows)
    assert costs[True] - costs[False] > 20.0, (costs, rows)
