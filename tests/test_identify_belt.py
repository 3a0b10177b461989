"""identify behind a compliant belt: the windows' start values on a log of tests/oracle_belt.py
(docs/identify.md, "A compliant axis")."""

from __future__ import annotations

import numpy as np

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


def test_window_starts_from_the_motor_encoder_reach_the_noise_at_the_true_belt():
    """At the true k and c, fitting only the windows' start values from Problem.x0 ends at the
    noise's cost. With θ₀ taken from the log's θ (N·σ_θ ≈ 1.8 mrad of start twist) it ended
    in local minima of the start values at 1.47× the noise's cost (8459 for 6002 rows), which
    then moved k (docs/identify.md)."""
    base_plant = dict(RIGID, belt_stiffness=1e4, belt_damping=1.0)
    exp = design(1.5, plant=Plant(PlantParams(**base_plant)))
    sched, dt = exp["controller"]["torque"], exp["sim"]["dt_control"]
    sol = oracle_belt.solve(sched, 1.5, mu=RIGID["mu"], J_g=RIGID["J_s"] + J_G_REST,
                            m=RIGID["load_mass"], b=RIGID["viscous"], k=K, c=C)
    t = np.arange(round(1.5 / dt) + 1) * dt
    o = sol(t)
    th = o["theta"] + np.random.default_rng(1).normal(0, NOISE, len(t))
    ph = o["motor_angle"] + np.random.default_rng(11).normal(0, NOISE, len(t))
    log = Log(t, oracle.torque_at(sched, t + 1e-12), th, None, 0.0, "log", ph,
              o["motor_velocity"])
    truth = from_dict({"name": "b", "plant": dict(RIGID, belt_stiffness=K, belt_damping=C)})
    window = default_window(from_dict({"name": "b", "plant": base_plant}))
    prob = Problem(log, (), truth, window, noise_level(th), sigma_motor=noise_level(ph))
    res = prob.solve(prob.x0([]), "linear", 1e-8, 30)
    cost = float(res.fun @ res.fun)
    rows = 2 * log.n - prob.n_free
    assert cost < 1.1 * rows, (cost, rows)
