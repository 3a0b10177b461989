"""The FSMC variant options of docs/fsmc.md: each off by default (literal law unchanged), each
checked against hand computation, and the kept variant's scenario against the paper's ranking."""
from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from controllers import Measurement, NominalPlant, make
from controllers.fuzzy import FuzzyBasis

A, J_G, C1, C2, G1, G2 = 9.76167, 7.393448, 0.055692, -0.015810, 0.098295, 0.103683
NOM = NominalPlant(A=A, J_g=J_G, C1=C1, C2=C2, g1=G1, g2=G2, i_b=2.0, load_mass=20.0,
                   load_arm=0.5, gravity=9.80665, torque_limit=50.0)
DT = 0.01
ROOT = pathlib.Path(__file__).resolve().parents[1]
NEW = ("u_is_worm_torque", "integral_inside_layer_only", "fuzzy_inside_layer_only")


def build(params=None):
    return make("fsmc", params or {}, nominal=NOM, dt=DT)


def tau_hat(theta):
    return 20.0 * 9.80665 * 0.5 * math.cos(theta)


def xi(x1, x2):
    return FuzzyBasis.paper()(x1, x2)


INSIDE = Measurement(theta=0.1, theta_dot=0.52, x_d=0.1, xd_dot=0.5, xd_ddot=-0.3)  # s = 0.02
OUTSIDE = Measurement(theta=0.0, theta_dot=0.0, x_d=0.1, xd_dot=0.0, xd_ddot=0.0)   # s = −1.5


def test_new_options_default_off_and_literal_unchanged():
    ctl = build()
    for k in NEW:
        assert ctl.params[k] is False
    explicit = build({k: False for k in NEW})
    rng = np.random.default_rng(1)
    for k in range(200):
        th, thd = rng.normal(0, 0.5, 2)
        m = Measurement(th, thd, th + rng.normal(0, 0.1), thd + rng.normal(0, 0.1),
                        rng.normal(0, 5))
        assert ctl(0.01 * k, m) == explicit(0.01 * k, m)
    np.testing.assert_array_equal(ctl.theta_g, explicit.theta_g)


@pytest.mark.parametrize("key", NEW)
def test_new_options_are_strict_bools(key):
    from controllers import ControllerConfigError
    with pytest.raises(ControllerConfigError):
        build({key: 1})


def test_u_is_worm_torque_by_hand():
    ctl = build({"u_is_worm_torque": True})
    # θ_f = θ_g = 0.1: f̂ = ĝ = 0.1, p̂ = 4·0.02 inside the layer, τ_m = u/i_b (no feed-forward)
    u = (-15 * 0.02 - 0.1 + (-0.3) - 4 * 0.02) / 0.1
    assert ctl(0.0, INSIDE) == pytest.approx(u / 2, rel=1e-12)
    # with compensate_load the known part is g1·C1·τ̂_l, not τ̂_l/J_g
    ctl = build({"u_is_worm_torque": True, "compensate_load": True})
    f_hat = 0.1 + G1 * C1 * tau_hat(0.1)
    u = (-15 * 0.02 - f_hat + (-0.3) - 4 * 0.02) / 0.1
    assert ctl(0.0, INSIDE) == pytest.approx(u / 2, rel=1e-12)
    assert ctl.internals()[1] == pytest.approx(f_hat, rel=1e-12)
    assert G1 * C1 * tau_hat(0.0) == pytest.approx(0.537, abs=1e-3)   # ≪ τ̂_l/J_g ≈ 13.26


def test_integral_inside_layer_only():
    ctl = build({"integral_inside_layer_only": True})
    ctl(0.0, OUTSIDE)                       # outside: ∫s frozen, θ_p still adapts (printed law)
    assert ctl.integral_s == 0.0
    assert ctl.theta_p1 == pytest.approx(4 + 0.01 * 10 * 1.5 ** 2)
    assert ctl.theta_p2 == 10.0             # a_p·∫s with ∫s = 0
    # fuzzy weights adapt outside as printed
    np.testing.assert_allclose(ctl.theta_f, 0.1 + 0.01 * 5 * (-1.5) * xi(0.0, 0.0), rtol=1e-12)
    ctl(0.01, INSIDE)                       # inside: ∫s integrates
    assert ctl.integral_s == pytest.approx(0.01 * 0.02, rel=1e-12)


def test_fuzzy_inside_layer_only():
    ctl = build({"fuzzy_inside_layer_only": True})
    ctl(0.0, OUTSIDE)                       # outside: θ_f, θ_g held; PI state as literal
    assert np.all(ctl.theta_f == 0.1) and np.all(ctl.theta_g == 0.1)
    assert ctl.integral_s == pytest.approx(-0.015)
    ctl.reset()
    ctl(0.0, INSIDE)                        # inside: the printed Euler step
    u1 = (-15 * 0.02 - 0.1 + (-0.3) - 4 * 0.02) / 0.1
    x1 = xi(0.1, 0.52)
    np.testing.assert_allclose(ctl.theta_f, 0.1 + 0.01 * 5 * 0.02 * x1, rtol=1e-12)
    np.testing.assert_allclose(ctl.theta_g, 0.1 + 0.01 * 1 * 0.02 * u1 * x1, rtol=1e-12)


def test_variant_bounds_still_hold():
    ctl = build({k: True for k in NEW} | {"r1": 500.0, "r2": 50.0, "r3": 100.0})
    rng = np.random.default_rng(7)
    for k in range(400):
        th, thd = rng.normal(0, 0.5, 2)
        ctl(0.01 * k, Measurement(th, thd, th + rng.normal(0, 0.003), thd, rng.normal(0, 5)))
        assert np.linalg.norm(ctl.theta_f) <= ctl.M_f * (1 + 1e-12)
        assert np.linalg.norm(ctl.theta_g) <= ctl.M_g * (1 + 1e-12)
        assert ctl.theta_g.min() >= ctl.eps
        assert math.hypot(ctl.theta_p1, ctl.theta_p2) <= ctl.M_p * (1 + 1e-12)


def test_worm_layer_scenario_gives_the_papers_ranking():
    """docs/fsmc.md: with machine sensors the variant beats both TSMCs in max |e| (t >= 2 s)
    and chatters less than the sign TSMC; the literal reading fails."""
    from twin.metrics import compute
    from twin.runner import simulate
    paper = ROOT / "scenarios" / "paper"
    m = {n: compute(simulate(paper / f"sine_{n}.toml"))
         for n in ("fsmc_worm_layer", "tsmc_sign", "tsmc_sat", "fsmc")}
    e = {n: v["max_abs_error"] for n, v in m.items()}
    assert e["fsmc_worm_layer"] < min(e["tsmc_sign"], e["tsmc_sat"])
    assert m["fsmc_worm_layer"]["chattering"] < m["tsmc_sign"]["chattering"]
    assert e["fsmc"] > 0.1                  # the literal reading does not track
