"""Unit tests of the controllers against hand computation (numbers of docs/model.md)."""
from __future__ import annotations

import math
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import controllers
from controllers import (FSMC, KINDS, Controller, ControllerConfigError, Measurement, NominalPlant,
                         make)
from controllers.fsmc import Reading, project_ball, project_ball_floor
from controllers.fuzzy import FuzzyBasis

try:                                   # tests/ as a package or as a plain directory
    from tests.conftest import D, G, I_B, I_WG, M, MGD, PRINTED, TORQUE_LIMIT
except ImportError:                    # pragma: no cover
    from conftest import D, G, I_B, I_WG, M, MGD, PRINTED, TORQUE_LIMIT

# docs/model.md, "Derived values", as printed: the nominal plant of these hand computations
A, J_G, C1, C2, G1, G2 = (PRINTED[k] for k in ("A", "J_g", "C1", "C2", "g1", "g2"))
DT = 0.01
ROOT = pathlib.Path(__file__).resolve().parents[1]


def nominal(torque_limit: float | None = TORQUE_LIMIT) -> NominalPlant:
    return NominalPlant(A=A, J_g=J_G, C1=C1, C2=C2, g1=G1, g2=G2, i_b=I_B, load_mass=M,
                        load_arm=D, gravity=G, torque_limit=torque_limit, i_wg=I_WG)


NOM = nominal()
OPEN_LOOP = {"torque": [[0.0, 1.0], [1.0, -2.0]]}


def build(kind: str, params: dict | None = None, **kw):
    if params is None:
        params = OPEN_LOOP if kind == "open_loop" else {}
    return make(kind, params, nominal=kw.pop("nominal", NOM), dt=kw.pop("dt", DT))


def tau_hat(theta: float) -> float:
    return MGD * math.cos(theta)


# ---- nominal plant -----------------------------------------------------------------------

def test_nominal_load_torque_is_mgd_cos_theta():
    assert NOM.load_torque(0.0) == pytest.approx(MGD, rel=1e-12)
    assert NOM.load_torque(math.pi / 3) == pytest.approx(49.03325, rel=1e-12)


def test_nominal_from_derived_ignores_other_keys():
    derived = {"A": A, "J_g": J_G, "J_w": PRINTED["J_w"], "C1": C1, "C2": C2,
               "C0": PRINTED["C0"], "g1": G1, "g2": G2, "i_b": I_B, "i_wg": I_WG}
    nom = NominalPlant.from_derived(derived, load_mass=M, load_arm=D, gravity=G,
                                    torque_limit=TORQUE_LIMIT)
    assert nom == NOM


def test_nominal_rejects_nonpositive_inertia():
    with pytest.raises(ControllerConfigError) as err:
        NominalPlant(A=A, J_g=0.0, C1=C1, C2=C2, g1=G1, g2=G2, i_b=I_B, load_mass=M,
                     load_arm=D, gravity=G, torque_limit=50.0)
    assert err.value.key == "J_g"


# ---- make / protocol ---------------------------------------------------------------------

def test_kinds_are_the_documented_five_and_the_named_variants():
    assert KINDS == ("pid", "tsmc_sign", "tsmc_sat", "fsmc", "open_loop", "cascade",
                     "fsmc_worm_layer", "fsmc_robust")


def test_a_named_variant_is_its_base_kind_with_presets_that_parameters_override():
    v = make("fsmc_worm_layer", {}, nominal=NOM, dt=DT)
    assert isinstance(v, FSMC) and v.kind == "fsmc_worm_layer"
    assert v.reading == Reading(u_is_worm_torque=True, fuzzy_inside_layer_only=True,
                                integral_inside_layer_only=True)
    assert v.params["theta_p0"] == (4.0, 10.0)           # every printed number unchanged
    r = make("fsmc_robust", {}, nominal=NOM, dt=DT)
    assert r.reading == v.reading and r.params["theta_p0"] == (80.0, 0.0)
    assert (r.theta_p1, r.theta_p2) == (80.0, 0.0)
    w = make("fsmc_robust", {"theta_p0": [4.0, 10.0], "kind": "fsmc_robust"}, nominal=NOM, dt=DT)
    assert w.params["theta_p0"] == (4.0, 10.0) and w.reading == v.reading
    assert make("fsmc", {}, nominal=NOM, dt=DT).reading == Reading()
    # the structural readings are not scenario parameters
    with pytest.raises(ControllerConfigError) as err:
        make("fsmc_worm_layer", {"u_is_worm_torque": False}, nominal=NOM, dt=DT)
    assert err.value.key == "u_is_worm_torque"


@pytest.mark.parametrize("kind", ["pid", "tsmc_sign", "tsmc_sat", "fsmc", "open_loop", "cascade"])
def test_every_controller_exposes_its_parameters_with_defaults_filled(kind):
    ctl = build(kind)
    assert isinstance(ctl.params, dict) and ctl.params


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_follows_the_protocol(kind):
    ctl = build(kind)
    assert isinstance(ctl, Controller)
    assert len(ctl.signals) == len(ctl.units)
    assert len(ctl.internals()) == len(ctl.signals)
    tau = ctl(0.0, Measurement(0.1, 0.2, 0.0, 0.0, 0.0))
    assert isinstance(tau, float) and math.isfinite(tau)
    vals = ctl.internals()
    assert len(vals) == len(ctl.signals)
    assert all(isinstance(v, float) and math.isfinite(v) for v in vals)


def test_unknown_kind_names_kind():
    with pytest.raises(ControllerConfigError) as err:
        make("lqr", {}, nominal=NOM, dt=DT)
    assert err.value.key == "kind"
    assert "lqr" in str(err.value)


@pytest.mark.parametrize("dt", [0.0, -0.01, math.nan, math.inf, "0.01"])
def test_bad_control_period_names_dt(dt):
    with pytest.raises(ControllerConfigError) as err:
        make("pid", {}, nominal=NOM, dt=dt)
    assert err.value.key == "dt"


def test_config_error_is_a_value_error():
    assert issubclass(ControllerConfigError, ValueError)


def test_own_kind_entry_is_tolerated_other_kind_is_not():
    build("pid", {"kind": "pid", "kp": 1})
    with pytest.raises(ControllerConfigError) as err:
        build("pid", {"kind": "fsmc"})
    assert err.value.key == "kind"


def test_int_parameters_from_toml_are_accepted():
    ctl = build("pid", {"kp": 20, "ki": 0, "kd": 5})
    assert ctl.kp == 20.0 and isinstance(ctl.kp, float)


BAD = [
    ("pid", {"kp": -1.0}, "kp"),
    ("pid", {"ki": math.nan}, "ki"),
    ("pid", {"kd": math.inf}, "kd"),
    ("pid", {"kp": "60"}, "kp"),
    ("pid", {"kp": True}, "kp"),
    ("pid", {"kp": [60]}, "kp"),
    ("pid", {"Kp": 60}, "Kp"),
    ("tsmc_sign", {"c": 0.0}, "c"),
    ("tsmc_sign", {"k": -5.0}, "k"),
    ("tsmc_sign", {"delta": 0.05}, "delta"),   # the sign version has no boundary layer
    ("tsmc_sat", {"delta": 0.0}, "delta"),
    ("tsmc_sat", {"delta": -0.05}, "delta"),
    ("tsmc_sat", {"delta": math.nan}, "delta"),
    ("tsmc_sat", {"gain": 5.0}, "gain"),
    ("fsmc", {"delta": 0.0}, "delta"),
    ("fsmc", {"r1": -5.0}, "r1"),
    ("fsmc", {"M_g": 0.0}, "M_g"),
    ("fsmc", {"eps": -0.01}, "eps"),
    ("fsmc", {"eps": 3.0}, "eps"),             # 7·eps > M_g: no θ_g meets both bounds
    ("fsmc", {"eps": 0.2}, "theta_g0"),        # θ_g(0) = 0.1 below the floor
    ("fsmc", {"theta_f0": 3.0}, "theta_f0"),   # |θ_f(0)| = 21 > M_f
    ("fsmc", {"theta_p0": [4.0]}, "theta_p0"),
    ("fsmc", {"theta_p0": [4.0, "10"]}, "theta_p0"),
    ("fsmc", {"theta_p0": [80.0, 10.0]}, "theta_p0"),
    ("fsmc", {"compensate_load": True}, "compensate_load"),   # a reading, not a parameter
    ("fsmc", {"D": -1.0}, "D"),
    ("fsmc", {"k": math.nan}, "k"),
    ("fsmc", {"thetaf": 0.1}, "thetaf"),
    ("open_loop", {}, "torque"),
    ("open_loop", {"torque": []}, "torque"),
    ("open_loop", {"torque": [[0.0, 1.0], [0.0, 2.0]]}, "torque"),
    ("open_loop", {"torque": [[1.0, 1.0], [0.5, 2.0]]}, "torque"),
    ("open_loop", {"torque": [[-0.1, 1.0]]}, "torque"),
    ("open_loop", {"torque": [[0.0, math.nan]]}, "torque"),
    ("open_loop", {"torque": [[0.0, 1.0, 2.0]]}, "torque"),
    ("open_loop", {"torque": [0.0, 1.0]}, "torque"),
    ("open_loop", {"torque": 5.0}, "torque"),
    ("open_loop", {"torque": [[0.0, 1.0]], "tau": 1.0}, "tau"),
]


@pytest.mark.parametrize("kind, params, key", BAD)
def test_bad_parameter_raises_naming_the_key(kind, params, key):
    with pytest.raises(ControllerConfigError) as err:
        make(kind, params, nominal=NOM, dt=DT)
    assert err.value.key == key
    assert str(err.value).startswith(f"{key}: ")


# ---- PID ---------------------------------------------------------------------------------

def test_pid_by_hand():
    ctl = build("pid", {"kp": 60, "ki": 1, "kd": 3})
    m = Measurement(theta=0.1, theta_dot=0.2, x_d=0.5, xd_dot=0.0, xd_ddot=0.0)
    # e = 0.4, ė_d = −0.2, ∫e = 0 at the first instant (forward Euler)
    assert ctl(0.0, m) == pytest.approx(60 * 0.4 + 3 * (-0.2), abs=1e-12)
    assert ctl.internals() == pytest.approx((24.0, 0.0, -0.6, 0.004), abs=1e-12)
    # ∫e = 0.4·0.01 at the second
    assert ctl(0.01, m) == pytest.approx(24.0 + 1 * 0.004 - 0.6, abs=1e-12)
    assert ctl.integral == pytest.approx(0.008, abs=1e-15)


def test_pid_integral_freezes_while_saturated():
    ctl = build("pid", {"kp": 60, "ki": 10, "kd": 0})
    ctl(0.0, Measurement(0.0, 0.0, 0.5, 0.0, 0.0))       # 30 Nm: not saturated, integrates
    i0 = ctl.integral
    assert i0 == pytest.approx(0.005)
    for k in range(200):                                  # 60 Nm > 50 Nm, error keeps sign
        tau = ctl(0.01 * k, Measurement(0.0, 0.0, 1.0, 0.0, 0.0))
        assert tau >= 50.0
    assert ctl.integral == i0
    ctl(2.0, Measurement(0.0, 0.0, -1.0, 0.0, 0.0))       # saturated the other way: frozen
    assert ctl.integral == i0


def test_pid_integrates_when_saturated_but_error_unwinds():
    # saturated positive by the derivative term while the error is negative
    ctl = build("pid", {"kp": 1, "ki": 1, "kd": 100})
    ctl(0.0, Measurement(0.1, 0.0, 0.0, 1.0, 0.0))        # τ = −0.1 + 100 > 50, e = −0.1
    assert ctl.integral == pytest.approx(-0.001)


def test_pid_recovers_from_saturation_quickly():
    aw = build("pid", {"kp": 60, "ki": 10, "kd": 0})
    windup = build("pid", {"kp": 60, "ki": 10, "kd": 0}, nominal=nominal(None))
    for k in range(100):                                  # 1 s saturated with e = 1 rad
        m = Measurement(0.0, 0.0, 1.0, 0.0, 0.0)
        aw(0.01 * k, m)
        windup(0.01 * k, m)
    back = Measurement(0.1, 0.0, 0.0, 0.0, 0.0)           # overshoot: e = −0.1
    assert aw(1.0, back) < 0.0                            # pushes back at once
    assert windup(1.0, back) > 0.0                        # still pushing on: wound up (ki·1 = 10)


def test_pid_without_limit_always_integrates():
    ctl = build("pid", {"kp": 60, "ki": 1, "kd": 0}, nominal=nominal(None))
    for k in range(10):
        ctl(0.01 * k, Measurement(0.0, 0.0, 10.0, 0.0, 0.0))
    assert ctl.integral == pytest.approx(1.0)


# ---- TSMC --------------------------------------------------------------------------------

STATE = Measurement(theta=0.2, theta_dot=0.5, x_d=0.25, xd_dot=0.4, xd_ddot=-1.0)


def test_tsmc_sign_by_hand():
    ctl = build("tsmc_sign")
    # e = −0.05, ė = 0.1, s = 15·(−0.05) + 0.1 = −0.65, sgn(s) = −1
    tl = MGD * math.cos(0.2)                          # 96.111699 Nm
    u = (-15 * 0.1 - tl / J_G + (-1.0) - 5 * (-1.0)) / G1
    tau = (u + A / J_G * tl) / 2
    assert ctl(0.0, STATE) == pytest.approx(tau, rel=1e-12)
    assert u == pytest.approx(-106.817003, abs=1e-6)     # worked on paper: (2.5 − 12.99958)/g1
    assert tau == pytest.approx(10.040290, abs=1e-6)
    assert ctl.internals() == pytest.approx((-0.65, u), rel=1e-12)


def test_tsmc_sign_of_zero_is_zero():
    ctl = build("tsmc_sign")
    m = Measurement(0.0, 0.0, 0.0, 0.0, 0.0)
    u = -(MGD / J_G) / G1
    assert ctl(0.0, m) == pytest.approx((u + A / J_G * MGD) / 2, rel=1e-12)


def test_tsmc_sat_inside_and_outside_the_layer():
    ctl = build("tsmc_sat")
    tl = MGD * math.cos(0.2)
    # outside: s = −0.65, sat(−13) = −1: same as the sign version
    assert ctl(0.0, STATE) == pytest.approx(build("tsmc_sign")(0.0, STATE), rel=1e-12)
    # inside: θ̇ = 1.17 gives ė = 0.77, s = −0.75 + 0.77 = 0.02, sat(0.02/0.05) = 0.4
    m = STATE._replace(theta_dot=1.17)
    u = (-15 * 0.77 - tl / J_G + (-1.0) - 5 * 0.4) / G1
    assert ctl(0.0, m) == pytest.approx((u + A / J_G * tl) / 2, rel=1e-12)
    assert ctl.internals()[0] == pytest.approx(0.02, abs=1e-12)


def test_tsmc_params_change_the_law():
    ctl = build("tsmc_sat", {"c": 10, "k": 2, "delta": 1.0})
    tl = MGD * math.cos(0.2)
    s = 10 * (-0.05) + 0.1                                # −0.4, sat(−0.4) = −0.4
    u = (-10 * 0.1 - tl / J_G - 1.0 - 2 * (-0.4)) / G1
    assert ctl(0.0, STATE) == pytest.approx((u + A / J_G * tl) / 2, rel=1e-12)
    assert ctl.internals()[0] == pytest.approx(s)


# ---- fuzzy basis -------------------------------------------------------------------------

BASIS = FuzzyBasis.paper()
CENTRES = [-math.pi / 4, -math.pi / 6, -math.pi / 12, 0.0, math.pi / 12, math.pi / 6, math.pi / 4]


def naive_xi(x1: float, x2: float) -> np.ndarray:
    """The 49 rules one by one, typed from the paper (l = 7·i + j)."""
    sig = math.pi / 24
    prod = [math.exp(-((x1 - ci) / sig) ** 2) * math.exp(-((x2 - cj) / sig) ** 2)
            for ci in CENTRES for cj in CENTRES]
    total = sum(prod)
    return np.array([p / total for p in prod])


def test_paper_basis_has_the_printed_sets():
    assert BASIS.centres == (tuple(CENTRES), tuple(CENTRES))
    assert BASIS.sigma == math.pi / 24
    assert BASIS.size == 49


@settings(max_examples=300, deadline=None)
@given(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2))
def test_basis_equals_naive_rules_where_finite(x1, x2):
    ref = naive_xi(x1, x2)
    if not np.all(np.isfinite(ref)):
        return
    np.testing.assert_allclose(BASIS(x1, x2), ref, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(BASIS.naive(x1, x2), ref, rtol=1e-12, atol=1e-300)


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6))
def test_basis_sums_to_one_and_is_finite_everywhere(x1, x2):
    xi = BASIS(x1, x2)
    assert xi.shape == (49,)
    assert np.all(np.isfinite(xi)) and np.all(xi >= 0) and np.all(xi <= 1)
    assert xi.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("speed", [10.0, -10.0, 1e3, -1e3])
def test_basis_far_outside_the_sets(speed):
    naive = BASIS.naive(0.3, speed)
    assert np.all(np.isnan(naive))                        # 0/0: why the stable form is needed
    xi = BASIS(0.3, speed).reshape(7, 7)
    assert np.all(np.isfinite(xi))
    assert xi.sum() == pytest.approx(1.0, abs=1e-12)
    edge = 6 if speed > 0 else 0                          # all weight on PB (NB) of θ̇
    w1 = np.array([math.exp(-((0.3 - c) / (math.pi / 24)) ** 2) for c in CENTRES])
    np.testing.assert_allclose(xi[:, edge], w1 / w1.sum(), rtol=1e-12)
    assert np.all(np.delete(xi, edge, axis=1) < 1e-100)   # the other sets of θ̇: negligible


def test_basis_memberships_and_factors_agree():
    x1, x2 = 0.37, -0.9
    mu, scale = BASIS.memberships(x1, x2)
    assert max(mu[:7]) == 1.0 and max(mu[7:]) == 1.0
    w1, w2 = BASIS.factors(x1, x2)
    assert sum(w1) == pytest.approx(1.0) and sum(w2) == pytest.approx(1.0)
    np.testing.assert_allclose(scale * np.outer(mu[:7], mu[7:]).ravel(), BASIS(x1, x2),
                               rtol=1e-12)
    np.testing.assert_allclose(np.outer(w1, w2).ravel(), naive_xi(x1, x2), rtol=1e-9)


# ---- FSMC --------------------------------------------------------------------------------

def test_fsmc_first_steps_by_hand_inside_the_layer():
    ctl = build("fsmc")
    # e = 0, ė = 0.02, s = 0.02 < Δ. θ_f = θ_g = 0.1 everywhere and Σξ = 1: f̂ = ĝ = 0.1.
    m1 = Measurement(theta=0.1, theta_dot=0.52, x_d=0.1, xd_dot=0.5, xd_ddot=-0.3)
    p_hat = 4 * 0.02 + 10 * 0.0
    u1 = (-15 * 0.02 - 0.1 + (-0.3) - p_hat) / 0.1        # = −7.8
    tau1 = (u1 + A / J_G * tau_hat(0.1)) / 2
    assert ctl(0.0, m1) == pytest.approx(tau1, rel=1e-12)
    assert u1 == pytest.approx(-7.8)
    assert ctl.internals() == pytest.approx((0.02, 0.1, 0.1, 4.0, 10.0, u1), rel=1e-12)
    # forward Euler: θ_f += dt·r1·s·ξ, θ_g += dt·r2·s·u·ξ, θ_p += dt·r3·s·[s, ∫s], ∫s += dt·s
    xi1 = naive_xi(0.1, 0.52)
    np.testing.assert_allclose(ctl.theta_f, 0.1 + 0.01 * 5 * 0.02 * xi1, rtol=1e-12)
    np.testing.assert_allclose(ctl.theta_g, 0.1 + 0.01 * 1 * 0.02 * u1 * xi1, rtol=1e-12)
    assert ctl.theta_p1 == pytest.approx(4 + 0.01 * 10 * 0.02 * 0.02, rel=1e-14)
    assert ctl.theta_p2 == 10.0
    assert ctl.integral_s == pytest.approx(0.0002, rel=1e-14)
    # second instant: the new weights and ∫s enter the law
    m2 = Measurement(theta=0.11, theta_dot=0.5, x_d=0.105, xd_dot=0.5, xd_ddot=-0.3)
    s2 = 15 * 0.005 + 0.0                                 # 0.075 > Δ: switching part
    xi2 = naive_xi(0.11, 0.5)
    f2 = float((0.1 + 0.001 * xi1) @ xi2)
    g2 = float((0.1 - 0.00156 * xi1) @ xi2)
    u2 = (-15 * 0.0 - f2 + (-0.3) - 5 * 1.0) / g2
    tau2 = (u2 + A / J_G * tau_hat(0.11)) / 2
    assert ctl(0.01, m2) == pytest.approx(tau2, rel=1e-10)
    assert ctl.internals() == pytest.approx((s2, f2, g2, 4.00004, 10.0, u2), rel=1e-10)
    assert ctl.integral_s == pytest.approx(0.0002 + 0.01 * 0.075, rel=1e-12)
    assert ctl.theta_p2 == pytest.approx(10 + 0.01 * 10 * 0.075 * 0.0002, rel=1e-14)


def test_fsmc_outside_the_layer_uses_D_plus_k():
    ctl = build("fsmc", {"D": 2.0})
    m = Measurement(theta=0.0, theta_dot=0.0, x_d=0.1, xd_dot=0.0, xd_ddot=0.0)  # s = −1.5
    u = (0.0 - 0.1 + 0.0 - (2.0 + 5.0) * (-1.0)) / 0.1
    assert ctl(0.0, m) == pytest.approx((u + A / J_G * MGD) / 2, rel=1e-12)


def bounds_hold(ctl, tol=1e-12):
    return (np.linalg.norm(ctl.theta_f) <= ctl.M_f * (1 + tol)
            and np.linalg.norm(ctl.theta_g) <= ctl.M_g * (1 + tol)
            and ctl.theta_g.min() >= ctl.eps
            and math.hypot(ctl.theta_p1, ctl.theta_p2) <= ctl.M_p * (1 + tol))


big = st.floats(-1e6, 1e6, allow_nan=False)
measurements = st.builds(Measurement, big, big, big, big, big)


@settings(max_examples=60, deadline=None)
@given(st.lists(measurements, min_size=1, max_size=60),
       st.sampled_from([({}, Reading()), ({}, Reading(compensate_load=True)),
                        ({"r1": 1e4, "r2": 1e4, "r3": 1e4}, Reading()),
                        ({"r1": 1e4, "r2": 1e4, "r3": 1e4}, Reading(u_is_worm_torque=True)),
                        ({"M_f": 1.0, "M_g": 0.5, "M_p": 5.0, "eps": 0.05, "theta_g0": 0.06,
                          "theta_p0": [2.0, 4.0]}, Reading())]))
def test_fsmc_projection_keeps_every_bound(ms, case):
    params, reading = case
    ctl = FSMC(params, nominal=NOM, dt=DT, reading=reading)
    for k, m in enumerate(ms):
        ctl(0.01 * k, m)
        assert bounds_hold(ctl), (k, m)
        assert ctl.internals()[2] >= ctl.eps * (1 - 1e-12)  # ĝ >= ε: u stays finite


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_fsmc_projection_keeps_bounds_over_many_small_steps(seed):
    # a long run of moderate states: the cheap certificates must never let a bound slip
    rng = np.random.default_rng(seed)
    ctl = build("fsmc", {"r1": 500.0, "r2": 50.0, "r3": 100.0})
    for k in range(400):
        th, thd = rng.normal(0, 0.5, 2)
        ctl(0.01 * k, Measurement(th, thd, th + rng.normal(0, 0.05), thd, rng.normal(0, 5)))
        assert bounds_hold(ctl)


def test_project_ball_floor_by_hand():
    # free entries 3 and 4 scaled by α, −1 on the floor: 25·α² + 0.1² = 2²
    alpha = math.sqrt((4 - 0.01) / 25)
    p = project_ball_floor(np.array([3.0, 4.0, -1.0]), 2.0, 0.1)
    np.testing.assert_allclose(p, [3 * alpha, 4 * alpha, 0.1], rtol=1e-12)
    # inside the ball, only the floor acts
    np.testing.assert_array_equal(project_ball_floor(np.array([0.5, 0.0]), 2.0, 0.1), [0.5, 0.1])


vectors = st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=49, max_size=49)


@settings(max_examples=300, deadline=None)
@given(vectors, st.floats(0.5, 50.0), st.floats(1e-3, 0.07))
def test_project_ball_floor_is_the_nearest_feasible_point(v, radius, floor):
    v = np.array(v)
    p = project_ball_floor(v.copy(), radius, floor)
    assert p.min() >= floor
    assert np.linalg.norm(p) <= radius * (1 + 1e-12)
    # a feasible point is left alone (up to the last ulp on the sphere)
    np.testing.assert_allclose(project_ball_floor(p.copy(), radius, floor), p, rtol=1e-14)
    # optimality (variational inequality): (v − p)·(z − p) <= 0 for every feasible z
    rng = np.random.default_rng(0)
    for _ in range(20):
        z = np.maximum(rng.uniform(floor, radius / 7, 49), floor)
        assert np.dot(v - p, z - p) <= 1e-9 * (1 + np.linalg.norm(v) * radius)


@settings(max_examples=200, deadline=None)
@given(vectors, st.floats(0.1, 100.0))
def test_project_ball_scales_onto_the_ball(v, radius):
    v = np.array(v)
    p = project_ball(v.copy(), radius)
    assert np.linalg.norm(p) <= radius * (1 + 1e-12)
    if np.linalg.norm(v) <= radius:
        np.testing.assert_array_equal(p, v)
    else:
        np.testing.assert_allclose(p, v * (radius / np.linalg.norm(v)), rtol=1e-12,
                                   atol=1e-12 * radius)


# ---- open loop ---------------------------------------------------------------------------

def test_open_loop_schedule_lookup():
    ctl = build("open_loop", {"torque": [[0.5, 10], [1.0, -5.0], [2.0, 0.0]]})
    m = Measurement(0.0, 0.0, 0.0, 0.0, 0.0)
    expected = [(0.0, 0.0), (0.49, 0.0), (0.5, 10.0), (0.5 - 1e-12, 10.0), (0.99, 10.0),
                (1.0, -5.0), (1.5, -5.0), (2.0, 0.0), (1e6, 0.0), (0.1 * 3, 0.0),
                (0.01 * 50, 10.0), (0.01 * 100, -5.0)]
    for t, tau in expected:
        assert ctl(t, m) == tau, t


def test_open_loop_single_entry_from_zero():
    ctl = build("open_loop", {"torque": [[0, 12.5]]})
    assert ctl(0.0, Measurement(1, 2, 3, 4, 5)) == 12.5
    assert ctl.signals == () and ctl.internals() == ()


# ---- reset -------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", KINDS)
def test_reset_restores_the_initial_state(kind):
    rng = np.random.default_rng(1)
    ms = [Measurement(*rng.normal(0, 0.5, 5)) for _ in range(50)]
    ctl = build(kind)
    first = [(ctl(0.01 * k, m), ctl.internals()) for k, m in enumerate(ms)]
    ctl.reset()
    again = [(ctl(0.01 * k, m), ctl.internals()) for k, m in enumerate(ms)]
    assert first == again
    fresh = build(kind)
    assert [(fresh(0.01 * k, m), fresh.internals()) for k, m in enumerate(ms)] == first


def test_fsmc_reset_restores_weights():
    ctl = build("fsmc")
    for k in range(20):
        ctl(0.01 * k, Measurement(0.0, 0.0, 0.3, 0.0, 0.0))
    ctl.reset()
    assert np.all(ctl.theta_f == 0.1) and np.all(ctl.theta_g == 0.1)
    assert (ctl.theta_p1, ctl.theta_p2, ctl.integral_s) == (4.0, 10.0, 0.0)


# ---- no MuJoCo ---------------------------------------------------------------------------

def test_controllers_do_not_import_mujoco():
    imports = re.compile(r"^\s*(import|from)\s+mujoco", re.MULTILINE)
    for path in (ROOT / "controllers").glob("*.py"):
        assert not imports.search(path.read_text()), path
    code = "import sys, controllers; sys.exit('mujoco' in sys.modules)"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)


def test_package_exports():
    for name in ("Measurement", "NominalPlant", "ControllerConfigError", "make", "KINDS",
                 "Controller"):
        assert hasattr(controllers, name)
