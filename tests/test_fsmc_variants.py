"""The FSMC readings and named variants of docs/fsmc.md against hand computation, and the
variants' scenarios against the ranking they are kept for."""
from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from controllers import ControllerConfigError, Measurement, NominalPlant, make
from controllers.fsmc import FSMC, Reading
from controllers.fuzzy import FuzzyBasis

try:                                   # tests/ as a package or as a plain directory
    from tests.conftest import D, G, I_B, M, MGD, PRINTED, TORQUE_LIMIT
except ImportError:                    # pragma: no cover
    from conftest import D, G, I_B, M, MGD, PRINTED, TORQUE_LIMIT

# docs/model.md, "Derived values", as printed: the nominal plant of these hand computations
A, J_G, C1, C2, G1, G2 = (PRINTED[k] for k in ("A", "J_g", "C1", "C2", "g1", "g2"))
NOM = NominalPlant(A=A, J_g=J_G, C1=C1, C2=C2, g1=G1, g2=G2, i_b=I_B, load_mass=M,
                   load_arm=D, gravity=G, torque_limit=TORQUE_LIMIT)
DT = 0.01
ROOT = pathlib.Path(__file__).resolve().parents[1]


def build(reading: Reading, params=None):
    return FSMC(params or {}, nominal=NOM, dt=DT, reading=reading)


def tau_hat(theta):
    return MGD * math.cos(theta)


def xi(x1, x2):
    """ξ by the textbook formula, rule by rule (the paper's eqs. 12–14)."""
    c = [-math.pi / 4, -math.pi / 6, -math.pi / 12, 0.0, math.pi / 12, math.pi / 6, math.pi / 4]
    sig = math.pi / 24
    w = np.array([math.exp(-((x1 - a) / sig) ** 2) * math.exp(-((x2 - b) / sig) ** 2)
                  for a in c for b in c])
    return w / w.sum()


INSIDE = Measurement(theta=0.1, theta_dot=0.52, x_d=0.1, xd_dot=0.5, xd_ddot=-0.3)  # s = 0.02
OUTSIDE = Measurement(theta=0.0, theta_dot=0.0, x_d=0.1, xd_dot=0.0, xd_ddot=0.0)   # s = −1.5


def test_a_reading_takes_only_bools():
    with pytest.raises(TypeError):
        Reading(u_is_worm_torque=1)
    with pytest.raises(TypeError):
        FSMC({}, nominal=NOM, dt=DT, reading={"u_is_worm_torque": True})


def test_readings_are_not_scenario_parameters():
    for key in ("u_is_worm_torque", "fuzzy_inside_layer_only", "integral_inside_layer_only",
                "compensate_load", "pi_inside_layer_only"):
        with pytest.raises(ControllerConfigError) as err:
            make("fsmc", {key: True}, nominal=NOM, dt=DT)
        assert err.value.key == key


# ---- each reading by hand ----------------------------------------------------------------

def test_u_is_worm_torque_by_hand():
    ctl = build(Reading(u_is_worm_torque=True))
    # θ_f = θ_g = 0.1: f̂ = ĝ = 0.1, p̂ = 4·0.02 inside the layer, τ_m = u/i_b (no feed-forward)
    u = (-15 * 0.02 - 0.1 + (-0.3) - 4 * 0.02) / 0.1
    assert ctl(0.0, INSIDE) == pytest.approx(u / 2, rel=1e-12)
    # with compensate_load the known part is g1·C1·τ̂_l, not τ̂_l/J_g
    ctl = build(Reading(u_is_worm_torque=True, compensate_load=True))
    f_hat = 0.1 + G1 * C1 * tau_hat(0.1)
    u = (-15 * 0.02 - f_hat + (-0.3) - 4 * 0.02) / 0.1
    assert ctl(0.0, INSIDE) == pytest.approx(u / 2, rel=1e-12)
    assert ctl.internals()[1] == pytest.approx(f_hat, rel=1e-12)
    assert G1 * C1 * tau_hat(0.0) == pytest.approx(0.537, abs=1e-3)   # ≪ τ̂_l/J_g ≈ 13.26


def test_compensate_load_adds_the_known_part():
    ctl = build(Reading(compensate_load=True))
    m = Measurement(theta=0.3, theta_dot=0.0, x_d=0.3, xd_dot=0.0, xd_ddot=0.0)  # s = 0
    f_hat = 0.1 + tau_hat(0.3) / J_G
    u = (0.0 - f_hat + 0.0 - 0.0) / 0.1
    assert ctl(0.0, m) == pytest.approx((u + A / J_G * tau_hat(0.3)) / 2, rel=1e-12)
    assert ctl.internals()[1] == pytest.approx(f_hat, rel=1e-12)


def test_pi_inside_layer_only_freezes_the_pi_state_outside():
    ctl = build(Reading(pi_inside_layer_only=True))
    ctl(0.0, OUTSIDE)                       # s = −1.5: outside
    assert ctl.integral_s == 0.0 and (ctl.theta_p1, ctl.theta_p2) == (4.0, 10.0)
    lit = build(Reading())
    lit(0.0, OUTSIDE)
    assert lit.integral_s == pytest.approx(-0.015)
    assert lit.theta_p1 == pytest.approx(4 + 0.01 * 10 * 1.5 ** 2)


def test_integral_inside_layer_only():
    ctl = build(Reading(integral_inside_layer_only=True))
    ctl(0.0, OUTSIDE)                       # outside: ∫s frozen, θ_p still adapts (printed law)
    assert ctl.integral_s == 0.0
    assert ctl.theta_p1 == pytest.approx(4 + 0.01 * 10 * 1.5 ** 2)
    assert ctl.theta_p2 == 10.0             # a_p·∫s with ∫s = 0
    # fuzzy weights adapt outside as printed
    np.testing.assert_allclose(ctl.theta_f, 0.1 + 0.01 * 5 * (-1.5) * xi(0.0, 0.0), rtol=1e-12)
    ctl(0.01, INSIDE)                       # inside: ∫s integrates
    assert ctl.integral_s == pytest.approx(0.01 * 0.02, rel=1e-12)


def test_fuzzy_inside_layer_only():
    ctl = build(Reading(fuzzy_inside_layer_only=True))
    ctl(0.0, OUTSIDE)                       # outside: θ_f, θ_g held; PI state as literal
    assert np.all(ctl.theta_f == 0.1) and np.all(ctl.theta_g == 0.1)
    assert ctl.integral_s == pytest.approx(-0.015)
    ctl.reset()
    ctl(0.0, INSIDE)                        # inside: the printed Euler step
    u1 = (-15 * 0.02 - 0.1 + (-0.3) - 4 * 0.02) / 0.1
    x1 = xi(0.1, 0.52)
    np.testing.assert_allclose(ctl.theta_f, 0.1 + 0.01 * 5 * 0.02 * x1, rtol=1e-12)
    np.testing.assert_allclose(ctl.theta_g, 0.1 + 0.01 * 1 * 0.02 * u1 * x1, rtol=1e-12)


# ---- the named variants by hand ----------------------------------------------------------

def test_worm_layer_two_steps_by_hand():
    ctl = make("fsmc_worm_layer", {}, nominal=NOM, dt=DT)
    # step 1, outside (s = −1.5): p̂ = −(D + k) = −5, f̂ = ĝ = 0.1, τ_m = u/i_b
    u1 = (-15 * 0.0 - 0.1 + 0.0 + 5.0) / 0.1                    # 49
    assert ctl(0.0, OUTSIDE) == pytest.approx(u1 / 2, rel=1e-12)
    assert np.all(ctl.theta_f == 0.1) and np.all(ctl.theta_g == 0.1)   # held outside
    assert ctl.integral_s == 0.0                                        # held outside
    th1 = 4 + 0.01 * 10 * (-1.5) * (-1.5)                               # θ_p adapts: 4.225
    assert (ctl.theta_p1, ctl.theta_p2) == (pytest.approx(th1, rel=1e-14), 10.0)
    # step 2, inside (s = 0.02): p̂ = θ_p1·s + θ_p2·0
    u2 = (-15 * 0.02 - 0.1 + (-0.3) - th1 * 0.02) / 0.1
    assert ctl(0.01, INSIDE) == pytest.approx(u2 / 2, rel=1e-12)
    x2 = xi(0.1, 0.52)
    np.testing.assert_allclose(ctl.theta_f, 0.1 + 0.01 * 5 * 0.02 * x2, rtol=1e-12)
    np.testing.assert_allclose(ctl.theta_g, 0.1 + 0.01 * 1 * 0.02 * u2 * x2, rtol=1e-12)
    assert ctl.integral_s == pytest.approx(0.01 * 0.02, rel=1e-12)


def test_robust_starts_on_the_bound_and_stays_there():
    ctl = make("fsmc_robust", {}, nominal=NOM, dt=DT)
    u = (-15 * 0.02 - 0.1 + (-0.3) - 80.0 * 0.02) / 0.1          # p̂ = 80·s = 1.6: u = −23
    assert ctl(0.0, INSIDE) == pytest.approx(u / 2, rel=1e-12)
    assert u == pytest.approx(-23.0)
    # θ_p + dt·r3·s·[s, 0] = [80.00004, 0] lies outside |θ_p| <= 80: projected back onto it
    assert ctl.theta_p1 == pytest.approx(80.0, rel=1e-15) and ctl.theta_p2 == 0.0
    ctl.reset()
    ctl(0.0, OUTSIDE)                   # 80 + 0.225 -> 80 again
    assert ctl.theta_p1 == pytest.approx(80.0, rel=1e-15) and ctl.theta_p2 == 0.0


@pytest.mark.parametrize("kind, jump", [("fsmc_worm_layer", (5.0 - 4.0 * 0.05) / 0.1),
                                        ("fsmc_robust", (5.0 - 80.0 * 0.05) / 0.1)])
def test_the_jump_of_u_at_the_layer_boundary(kind, jump):
    """u just inside and just outside |s| = Δ from the same state: the jump is
    (D + k − θ_p1·Δ)/ĝ = 48 Nm with the printed θ_p(0), 10 Nm with θ_p(0) = [80, 0]."""
    d = 1e-9
    us = []
    for s in (0.05 - d, 0.05 + d):      # e = 0, ė = s
        ctl = make(kind, {}, nominal=NOM, dt=DT)
        ctl(0.0, Measurement(theta=0.0, theta_dot=s, x_d=0.0, xd_dot=0.0, xd_ddot=0.0))
        us.append(ctl.internals()[5])
    assert us[0] - us[1] == pytest.approx(jump, rel=1e-6)


def test_variant_bounds_still_hold():
    for kind in ("fsmc_worm_layer", "fsmc_robust"):
        ctl = make(kind, {"r1": 500.0, "r2": 50.0, "r3": 100.0}, nominal=NOM, dt=DT)
        rng = np.random.default_rng(7)
        for k in range(400):
            th, thd = rng.normal(0, 0.5, 2)
            ctl(0.01 * k, Measurement(th, thd, th + rng.normal(0, 0.003), thd, rng.normal(0, 5)))
            assert np.linalg.norm(ctl.theta_f) <= ctl.M_f * (1 + 1e-12)
            assert np.linalg.norm(ctl.theta_g) <= ctl.M_g * (1 + 1e-12)
            assert ctl.theta_g.min() >= ctl.eps
            assert math.hypot(ctl.theta_p1, ctl.theta_p2) <= ctl.M_p * (1 + 1e-12)


def test_fast_basis_matches_the_textbook_formula_and_the_generic_loop():
    basis = FuzzyBasis.paper()
    rng = np.random.default_rng(3)
    for x1, x2 in rng.normal(0, 1.0, (200, 2)):
        mu, scale = basis.memberships(x1, x2)
        np.testing.assert_allclose(scale * np.outer(mu[:7], mu[7:]).ravel(), xi(x1, x2),
                                   rtol=1e-12, atol=1e-100)  # textbook underflows far out
    # the unrolled 7 × 7 path gives the bits of the generic loop (FuzzyBasis.memberships),
    # also far outside the sets, where the textbook formula gives 0/0
    for x1, x2 in np.vstack([rng.normal(0, 2.0, (200, 2)), [[0.0, 0.0], [1e3, -1e3]]]):
        mu, scale = basis.memberships(x1, x2)
        mu_g, scale_g = FuzzyBasis.memberships(basis, x1, x2)
        assert list(mu) == list(mu_g) and scale == scale_g


# ---- the scenarios: the ranking each variant is kept for ---------------------------------

def _metrics(name, x0=None, ideal=False):
    from twin.core.metrics import compute
    from twin.core.runner import simulate
    from twin.core.scenario import from_dict, read_toml
    raw = read_toml(ROOT / "scenarios" / "paper" / f"sine_{name}.toml")
    raw.pop("expect", None)
    if x0 is not None:
        raw["sim"]["x0"] = list(x0)
    if ideal:
        raw["sensors"] = {"velocity": "ideal", "encoder_step_deg": 0.0}
        raw.setdefault("plant", {})["torque_limit"] = 0.0
    return compute(simulate(from_dict(raw)))


def test_worm_layer_scenario_gives_the_papers_ranking_from_the_papers_start():
    m = {n: _metrics(n) for n in ("fsmc_worm_layer", "tsmc_sign", "tsmc_sat", "fsmc")}
    e = {n: v["max_abs_error"] for n, v in m.items()}
    assert e["fsmc_worm_layer"] < min(e["tsmc_sign"], e["tsmc_sat"])
    assert m["fsmc_worm_layer"]["chattering"] < m["tsmc_sign"]["chattering"]
    assert e["fsmc"] > 0.1                  # the literal reading does not track


@pytest.mark.parametrize("ideal", [False, True], ids=["machine", "idealised"])
@pytest.mark.parametrize("x0", [(0.5, 0.0), (0.2, 0.0), (0.0, 0.0), (-0.3, 0.0), (0.0, 1.0)])
def test_robust_scenario_beats_both_tsmcs_from_every_start(x0, ideal):
    m = {n: _metrics(n, x0, ideal) for n in ("fsmc_robust", "tsmc_sign", "tsmc_sat")}
    assert m["fsmc_robust"]["max_abs_error"] < min(m["tsmc_sign"]["max_abs_error"],
                                                   m["tsmc_sat"]["max_abs_error"])
    assert m["fsmc_robust"]["chattering"] < m["tsmc_sign"]["chattering"]


def test_worm_layer_loses_from_rest_where_robust_wins():
    """docs/fsmc.md: from x(0) = [0, 0] θ_p stays near the printed [4, 10] and worm_layer
    loses to the sat TSMC; starting θ_p1 on its bound removes that."""
    sat = _metrics("tsmc_sat", (0.0, 0.0))["max_abs_error"]
    assert _metrics("fsmc_worm_layer", (0.0, 0.0))["max_abs_error"] > sat
    assert _metrics("fsmc_robust", (0.0, 0.0))["max_abs_error"] < sat
