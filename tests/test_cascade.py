"""The drive's cascade (controllers/cascade.py) against the law of docs/controllers.md computed
here independently, step by step."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import ControllerConfigError, Measurement, NominalPlant, make

try:                                   # tests/ as a package or as a plain directory
    from tests.conftest import D, G, I_B, I_WG, M, MGD, PRINTED
except ImportError:                    # pragma: no cover
    from conftest import D, G, I_B, I_WG, M, MGD, PRINTED

A, J_G, C1, C2, G1, G2 = (PRINTED[k] for k in ("A", "J_g", "C1", "C2", "g1", "g2"))
DT = 0.01
N = I_B * I_WG                          # 180 motor rad per A-axis rad


def nominal(limit=50.0, i_wg=I_WG):
    return NominalPlant(A=A, J_g=J_G, C1=C1, C2=C2, g1=G1, g2=G2, i_b=I_B, load_mass=M,
                        load_arm=D, gravity=G, torque_limit=limit, i_wg=i_wg)


def ff_by_hand(x, v, a):
    """eq. 1 solved for τ_m along the reference, the mode by the mesh torque's power."""
    tau_l = MGD * math.cos(x)
    sigma = np.sign(v) if v != 0 else np.sign(a)
    if sigma == 0:
        return 0.0
    t_g = J_G * a - tau_l                        # the torque the mesh must put on the gear
    c, g = (C1, G1) if t_g * sigma > 0 else (C2, G2)
    return (a / g - c * tau_l) / I_B                # 1/g = A + C J_g


def law_by_hand(ms, kv, kp, ti, kvff, ktff, limit):
    out, integ = [], 0.0
    for m in ms:
        w_ref = N * (kvff * m.xd_dot + kv * (m.x_d - m.theta))
        w_m = N * m.theta_dot if m.motor_velocity is None else m.motor_velocity
        e = w_ref - w_m
        u = kp * (e + (integ / ti if ti else 0.0)) + ktff * ff_by_hand(m.x_d, m.xd_dot, m.xd_ddot)
        sat = abs(u) >= limit
        pushes = sat and e * u > 0
        if ti and not pushes:
            integ += e * DT
        out.append(max(-limit, min(limit, u)))
    return out


def test_feedforward_by_hand_values():
    from controllers.cascade import torque_feedforward
    nom = nominal()
    # raising (θ decreasing) from θ = 0 at constant speed: the worm lifts the load (fwd)
    assert torque_feedforward(nom, 0.0, -0.1, 0.0) == pytest.approx(-C1 * MGD / I_B, rel=1e-12)
    # lowering at constant speed: the load pushes, the gear drives the worm (back); C2 < 0
    assert torque_feedforward(nom, 0.0, 0.1, 0.0) == pytest.approx(-C2 * MGD / I_B, rel=1e-12)
    assert torque_feedforward(nom, 0.3, 0.0, 0.0) == 0.0              # held by the mesh
    # starting from rest downwards with a large acceleration: the worm drives (fwd)
    a = 2 * MGD / J_G
    assert torque_feedforward(nom, 0.0, 0.0, a) == pytest.approx(
        (a / G1 - C1 * MGD) / I_B, rel=1e-12)


@pytest.mark.parametrize("params,limit,motor", [
    ({}, 50.0, False),
    ({"kv": 20.0, "kp": 2.0, "ti": 0.02}, 50.0, True),      # saturates: anti-windup
    ({"kv": 8.0, "kp": 1.0, "ti": 0.0, "kvff": 0.5, "ktff": 0.0}, 5.0, True),
    ({"kv": 8.0, "kp": 1.0, "ti": 0.1}, math.inf, False),
])
def test_cascade_equals_the_law_computed_by_hand(params, limit, motor):
    rng = np.random.default_rng(3)
    ms = []
    for k in range(300):
        t = k * DT
        x, v, a = 0.3 * math.sin(t), 0.3 * math.cos(t), -0.3 * math.sin(t)
        th = x + rng.normal(0, 0.02)
        w = v + rng.normal(0, 0.05)
        ms.append(Measurement(th, w, x, v, a, N * w + rng.normal(0, 3) if motor else None))
    ctl = make("cascade", params, nominal=nominal(limit), dt=DT)
    got = [ctl(k * DT, m) for k, m in enumerate(ms)]
    p = {"kv": 5.0, "kp": 0.5, "ti": 0.05, "kvff": 1.0, "ktff": 1.0, **params}
    want = law_by_hand(ms, limit=limit, **p)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert max(abs(x) for x in got) <= limit
    if params.get("kp") == 2.0:
        assert sum(abs(x) == limit for x in got) > 10       # the case does saturate


def test_integral_frozen_while_saturated_and_pushing():
    ctl = make("cascade", {"kv": 100.0, "kp": 10.0, "ti": 0.05, "ktff": 0.0}, nominal=nominal(),
               dt=DT)
    for k in range(20):                     # far behind: saturated, error pushing further
        assert ctl(k * DT, Measurement(0.0, 0.0, 1.0, 0.0, 0.0)) == 50.0
    assert ctl.integral == 0.0
    ctl(0.2, Measurement(1.0001, 0.0, 1.0, 0.0, 0.0))   # past it, off the limit: it runs
    assert ctl.integral == pytest.approx(-N * 100.0 * 1e-4 * DT, rel=1e-9)


def test_cascade_needs_the_worm_gear_ratio_and_checks_its_weights():
    with pytest.raises(ControllerConfigError) as err:
        make("cascade", {}, nominal=nominal(i_wg=None), dt=DT)
    assert err.value.key == "i_wg"
    for key, bad in (("kv", 0.0), ("kp", -1.0), ("ti", -0.1), ("ktff", 2.0), ("kvff", -0.1)):
        with pytest.raises(ControllerConfigError) as err:
            make("cascade", {key: bad}, nominal=nominal(), dt=DT)
        assert err.value.key == key


def test_measurement_without_motor_velocity_is_the_old_five_fields():
    m = Measurement(0.1, 0.2, 0.3, 0.4, 0.5)
    assert m.motor_velocity is None and tuple(m)[:5] == (0.1, 0.2, 0.3, 0.4, 0.5)


def test_shipped_cascade_scenario_meets_its_bounds():
    from pathlib import Path

    from twin.core import metrics
    from twin.core.runner import simulate
    from twin.core.scenario import load_scenario
    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "examples" /
                       "sine_cascade.toml")
    r = simulate(sc)
    m = metrics.compute(r)
    assert metrics.check_expect(m, sc.expect) == []
    assert 5e-4 < m["max_abs_error"] < 1.05e-3


def test_on_a_compliant_plant_the_speed_loop_reads_the_motor_encoder():
    from twin.core.runner import simulate
    sc = {"name": "c", "sim": {"duration": 0.2, "dt_physics": 1e-4},
          "reference": {"kind": "sine", "amplitude": 0.1, "omega": 3.0},
          "controller": {"kind": "cascade"},
          "plant": {"belt_stiffness": 1e4, "belt_damping": 1.0}}
    r = simulate(sc)
    rows = np.searchsorted(r.t, r.t_control)              # the row of each control instant
    np.testing.assert_array_equal(r.signals["w_m"], r.motor_velocity[rows])
    assert np.any(r.signals["w_m"] != N * r.theta_dot[rows])
