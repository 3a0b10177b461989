"""The worm-gear mesh on its own (twin/core/wormgear.py, no MuJoCo): the derived numbers of
docs/model.md, the erratum (the paper's literal case list would make the mesh a power
source), the rest rule against the independent oracle, and the parameter checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from twin.core.wormgear import (BACK, FWD, MODE_NAMES, STUCK, EnergyCreatingMeshWarning, WormGear,
                           mesh_coefficients)

try:                                   # tests/ as a package or as a plain directory
    from tests import oracle
    from tests.conftest import (A, ALPHA_DEG, I_WG, J_G, J_W, LAMBDA_DEG, MGD, MU_S, PRINTED, R_G,
                                R_W)
except ImportError:                    # pragma: no cover
    import oracle
    from conftest import A, ALPHA_DEG, I_WG, J_G, J_W, LAMBDA_DEG, MGD, MU_S, PRINTED, R_G, R_W

# Table 4 and m g d (the load torque at θ = 0, Nm) are typed in tests/conftest.py: the twin's
# numbers are checked against these.


def rel(x, y):
    return abs(x - y) / abs(y)


def gear(mu=MU_S, mesh="paper") -> WormGear:
    c1, c2, c0 = mesh_coefficients(ALPHA_DEG, LAMBDA_DEG, R_W, R_G, mu, mesh, I_WG)
    return WormGear(A=A, J_g=J_G, C1=c1, C2=c2, C0=c0, i_wg=I_WG)


def literal_paper_mode(theta_dot, tau_b, tau_lt):
    """The paper's case list (1)-(4) after eq. 1 taken literally (the erratum): for θ̇ > 0 it
    selects C1 when τ_b <= τ_l A/J_g, i.e. when the gear drives (φ <= 0), and C2 otherwise;
    mirrored for θ̇ < 0. The opposite of the power-flow rule."""
    phi = J_G * tau_b - A * tau_lt
    return BACK if phi * theta_dot > 0.0 else FWD


finite = dict(allow_nan=False, allow_infinity=False)
torques = st.floats(-500.0, 500.0, **finite)
speeds = st.floats(-50.0, 50.0, **finite).filter(lambda w: w != 0.0)


# --- the derived numbers of docs/model.md --------------------------------------------------------

def test_table4_inertias_give_model_md_A_and_J_g():
    assert rel(J_W, PRINTED["J_w"]) < 1e-6
    assert rel(J_G, PRINTED["J_g"]) < 1e-9
    assert rel(A, PRINTED["A"]) < 1e-6


def test_mesh_coefficients_match_model_md():
    c1, c2, c0 = mesh_coefficients(ALPHA_DEG, LAMBDA_DEG, R_W, R_G, MU_S)
    assert rel(c1, PRINTED["C1"]) < 1e-5
    assert rel(c2, PRINTED["C2"]) < 3e-5
    assert rel(c0, PRINTED["C0"]) < 2e-5
    assert c0 == pytest.approx(R_W * math.tan(math.radians(LAMBDA_DEG)) / R_G, rel=1e-15)


def test_frictionless_mesh_coefficients_equal_C0():
    c1, c2, c0 = mesh_coefficients(ALPHA_DEG, LAMBDA_DEG, R_W, R_G, 0.0)
    assert c1 == pytest.approx(c0, rel=1e-14) and c2 == pytest.approx(c0, rel=1e-14)


def test_wormgear_g1_g2_and_efficiencies_match_model_md():
    g = gear()
    assert rel(g.g1, PRINTED["g1"]) < 1e-5
    assert rel(g.g2, PRINTED["g2"]) < 1e-5
    assert round(g.C0 / g.C1, 3) == 0.349           # worm-driving efficiency
    assert round(g.C2 / g.C0, 3) == -0.813          # gear-driving efficiency
    assert g.self_locking and g.C2 < 0.0
    # the textbook worm efficiencies, tan λ / tan(λ + ρ') and tan(λ − ρ') / tan λ
    rho = math.atan(MU_S / math.cos(math.radians(ALPHA_DEG)))
    lam = math.radians(LAMBDA_DEG)
    assert g.C0 / g.C1 == pytest.approx(math.tan(lam) / math.tan(lam + rho), rel=1e-12)
    assert g.C2 / g.C0 == pytest.approx(math.tan(lam - rho) / math.tan(lam), rel=1e-12)


def test_consistent_mesh_scales_by_1_over_C0_iwg_and_keeps_efficiencies():
    p1, p2, p0 = mesh_coefficients(ALPHA_DEG, LAMBDA_DEG, R_W, R_G, MU_S, "paper", I_WG)
    c1, c2, c0 = mesh_coefficients(ALPHA_DEG, LAMBDA_DEG, R_W, R_G, MU_S, "consistent", I_WG)
    assert c0 == pytest.approx(1.0 / I_WG, rel=1e-14)
    assert c1 / c0 == pytest.approx(p1 / p0, rel=1e-14)
    assert c2 / c0 == pytest.approx(p2 / p0, rel=1e-14)
    assert round(c0 / c1, 3) == 0.349 and round(c2 / c0, 3) == -0.813


def eta_wg(mu, alpha, lam):
    """Worm drives gear: the standard worm-gear efficiency (e.g. Simscape's Worm and Gear)."""
    return (math.cos(alpha) - mu * math.tan(lam)) / (math.cos(alpha) + mu / math.tan(lam))


def eta_gw(mu, alpha, lam):
    """Gear drives worm; negative: self-locking."""
    return (math.cos(alpha) - mu / math.tan(lam)) / (math.cos(alpha) + mu * math.tan(lam))


@settings(max_examples=300, deadline=None)
@given(mu=st.floats(0.0, 0.5), alpha_deg=st.floats(5.0, 30.0), lambda_deg=st.floats(1.0, 45.0),
       r_w=st.floats(0.005, 0.2), r_g=st.floats(0.05, 1.0),
       mesh=st.sampled_from(["paper", "consistent"]), i_wg=st.floats(5.0, 200.0))
def test_mesh_efficiencies_are_the_standard_worm_gear_formulas(mu, alpha_deg, lambda_deg, r_w,
                                                               r_g, mesh, i_wg):
    # C0/C1 is η_WG and C2/C0 is η_GW for any geometry, either mesh reading and any radii; the
    # mesh self-locks (C2 < 0, WormGear.self_locking) exactly when η_GW < 0
    al, lam = math.radians(alpha_deg), math.radians(lambda_deg)
    c1, c2, c0 = mesh_coefficients(alpha_deg, lambda_deg, r_w, r_g, mu, mesh, i_wg)
    assert c0 / c1 == pytest.approx(eta_wg(mu, al, lam), rel=1e-12, abs=1e-14)
    assert c2 / c0 == pytest.approx(eta_gw(mu, al, lam), rel=1e-12, abs=1e-14)
    locked = WormGear(A=A, J_g=A / 1e3, C1=c1, C2=c2, C0=c0, i_wg=i_wg).self_locking
    if abs(eta_gw(mu, al, lam)) > 1e-12:
        assert locked == (eta_gw(mu, al, lam) < 0.0)
        assert locked == (mu > math.cos(al) * math.tan(lam))   # the textbook self-locking rule


def test_table4_efficiencies_are_the_standard_formulas():
    al, lam = math.radians(ALPHA_DEG), math.radians(LAMBDA_DEG)
    assert round(eta_wg(MU_S, al, lam), 4) == 0.3491 and round(eta_gw(MU_S, al, lam), 4) == -0.8132
    assert round(math.cos(al) * math.tan(lam), 4) == 0.0822   # μ = 0.15 above it: self-locking


def test_mesh_coefficients_agree_with_oracle():
    for mu in (0.0, 0.01, 0.15, 0.3):
        for mesh in ("paper", "consistent"):
            ours = mesh_coefficients(ALPHA_DEG, LAMBDA_DEG, R_W, R_G, mu, mesh, I_WG)
            ref = oracle.mesh_coefficients(mu=mu, mesh=mesh)
            assert ours == pytest.approx(ref, rel=1e-14, abs=1e-16)


def test_unknown_mesh_kind_is_rejected():
    with pytest.raises(ValueError, match="mesh"):
        mesh_coefficients(ALPHA_DEG, LAMBDA_DEG, R_W, R_G, MU_S, "lossless")


def test_stuck_band_at_theta0_is_minus_C1_to_minus_C2_times_tau_l():
    g = gear()
    lo, hi = g.stuck_band(MGD)
    assert lo == pytest.approx(-g.C1 * MGD) and hi == pytest.approx(-g.C2 * MGD)
    assert lo < 0.0 < hi          # self-locking: τ_b = 0 holds the load
    assert hi == pytest.approx(1.5504, abs=1e-3) and lo == pytest.approx(-5.4615, abs=1e-3)


# --- the erratum: the paper's literal case list creates energy -------------------------------

def test_literal_paper_case_list_makes_mesh_create_energy_worked_example():
    """θ̇ = 1 rad/s, τ_l = m g d, τ_b = 200 Nm: τ_b > τ_l A/J_g (= 129.5 Nm), so the worm
    drives the gear (T_g θ̇ > 0). The literal case list picks C2 < 0 here and the mesh
    would deliver ~131 W; the power-flow rule picks C1 and the mesh dissipates."""
    g = gear()
    w, tb, tl = 1.0, 200.0, MGD
    assert tb > tl * A / J_G
    literal = literal_paper_mode(w, tb, tl)
    assert literal == BACK
    p_literal = float(g.loss_power(literal, w, tb, tl))
    # by hand: T_g = (J_g τ_b − A τ_l)/(A + C2 J_g), P = T_g θ̇ (C2 i_wg − 1)
    tg = (J_G * tb - A * tl) / (A + g.C2 * J_G)
    assert p_literal == pytest.approx(tg * w * (g.C2 * I_WG - 1.0), rel=1e-12)
    assert p_literal < -100.0                       # the mesh would be a ~131 W source
    ours = g.mode(w, tb, tl)[0]
    assert ours == FWD
    assert float(g.loss_power(ours, w, tb, tl)) > 0.0


@settings(max_examples=300, deadline=None)
@given(tau_b=torques, tau_lt=torques, theta_dot=speeds)
def test_literal_case_list_creates_energy_whenever_worm_drives(tau_b, tau_lt, theta_dot):
    """With C2 < 0 the swapped selection gives negative loss at every state where the worm
    drives the gear (T_g θ̇ > 0)."""
    g = gear()
    phi = J_G * tau_b - A * tau_lt
    tg_w = phi * theta_dot
    if abs(tg_w) < 1e-6:
        return
    p = float(g.loss_power(literal_paper_mode(theta_dot, tau_b, tau_lt), theta_dot,
                           tau_b, tau_lt))
    if tg_w > 0.0:
        assert p < 0.0


@settings(max_examples=300, deadline=None)
@given(tau_b=torques, tau_lt=torques, theta_dot=speeds)
def test_power_flow_rule_never_creates_energy_paper_mesh_mu015(tau_b, tau_lt, theta_dot):
    g = gear()
    mode = g.mode(theta_dot, tau_b, tau_lt)[0]
    assert float(g.loss_power(mode, theta_dot, tau_b, tau_lt)) >= 0.0


@settings(max_examples=300, deadline=None)
@given(tau_b=torques, tau_lt=torques, theta_dot=speeds, mu=st.floats(0.0, 0.3))
def test_power_flow_rule_never_creates_energy_consistent_mesh_any_mu(tau_b, tau_lt,
                                                                     theta_dot, mu):
    g = gear(mu, "consistent")
    mode = g.mode(theta_dot, tau_b, tau_lt)[0]
    p = float(g.loss_power(mode, theta_dot, tau_b, tau_lt))
    scale = abs(J_G * tau_b - A * tau_lt) * abs(theta_dot)
    assert p >= -1e-12 * scale               # exactly 0 (to rounding) at μ = 0


@settings(max_examples=200, deadline=None)
@given(tau_b=torques, tau_lt=torques, theta_dot=speeds, mu=st.floats(0.0, 0.3),
       mesh=st.sampled_from(("paper", "consistent")), mode=st.sampled_from((FWD, BACK)))
def test_loss_power_agrees_with_oracle_formula(tau_b, tau_lt, theta_dot, mu, mesh, mode):
    """WormGear.loss_power against oracle.mesh_loss_power (written independently); the
    oracle's τ_lt is m g d cos θ + τ_cut, so m = 0 and τ_cut = τ_lt gives the same input."""
    g = gear(mu, mesh)
    ours = float(g.loss_power(mode, theta_dot, tau_b, tau_lt))
    ref = float(oracle.mesh_loss_power(0.0, theta_dot, tau_b, MODE_NAMES[mode], m=0.0,
                                       tau_cut=tau_lt, mu=mu, mesh=mesh, J_w=J_W, J_g=J_G))
    assert ours == pytest.approx(ref, rel=1e-9, abs=1e-9)


def test_loss_power_is_zero_when_stuck():
    g = gear()
    assert float(g.loss_power(STUCK, 0.0, 10.0, MGD)) == 0.0
    assert np.all(g.loss_power(np.array([STUCK, STUCK]), [1.0, -2.0], [5.0, 50.0],
                               [1.0, 2.0]) == 0.0)


# --- the rest rule against the oracle --------------------------------------------------------

@settings(max_examples=400, deadline=None)
@given(tau_b=st.floats(-120.0, 120.0, **finite), tau_l=st.floats(-150.0, 150.0, **finite),
       mu=st.sampled_from((0.15, 0.0, 0.01, 0.3)), mesh=st.sampled_from(("paper", "consistent")))
def test_start_mode_agrees_with_oracle_rest_decision(tau_b, tau_l, mu, mesh):
    g = gear(mu, mesh)
    mode, direction = g.start_mode(tau_b, tau_l)
    ref_mode, ref_dir = oracle.rest_decision(tau_b, tau_l, mu=mu, mesh=mesh, J_w=J_W, J_g=J_G)
    assert (MODE_NAMES[mode], direction) == (ref_mode, ref_dir)


@settings(max_examples=200, deadline=None)
@given(tau_l=st.floats(-150.0, 150.0, **finite), frac=st.floats(0.0, 1.0))
def test_start_mode_is_stuck_everywhere_in_the_band_including_its_edges(tau_l, frac):
    g = gear()
    lo, hi = sorted((-g.C1 * tau_l, -g.C2 * tau_l))
    inside = min(max(lo + frac * (hi - lo), lo), hi)     # clipped: no rounding past an edge
    for tb in (lo, hi, inside):
        assert g.start_mode(tb, tau_l) == (STUCK, 0)


def test_start_mode_directions_at_theta0():
    """At θ = 0, τ_l > 0 pushes θ positive. Beyond −C2 τ_l the motor lowers the load (θ
    grows, the gear side drives: back); below −C1 τ_l it raises it (θ falls, worm drives: fwd)."""
    g = gear()
    lo, hi = g.stuck_band(MGD)
    assert g.start_mode(0.0, MGD) == (STUCK, 0)
    assert g.start_mode(hi * (1 + 1e-9), MGD) == (BACK, 1)
    assert g.start_mode(lo * (1 + 1e-9), MGD) == (FWD, -1)
    assert g.start_mode(hi * (1 - 1e-9), MGD) == (STUCK, 0)
    assert g.start_mode(lo * (1 - 1e-9), MGD) == (STUCK, 0)
    assert g.start_mode(200.0, MGD) == (FWD, 1)         # the motor overpowers the load


def test_acceleration_is_eq1_and_zero_when_stuck():
    g = gear()
    assert g.acceleration(STUCK, 30.0, MGD) == 0.0
    assert g.acceleration(FWD, 30.0, MGD) == pytest.approx(
        (30.0 + g.C1 * MGD) * g.g1, rel=1e-14)
    assert g.acceleration(BACK, 30.0, MGD) == pytest.approx(
        (30.0 + g.C2 * MGD) * g.g2, rel=1e-14)


# --- energy creation check and parameter checks ------------------------------------------------

def test_can_create_energy_true_for_paper_mesh_at_mu_001():
    assert gear(0.01, "paper").can_create_energy()


def test_can_create_energy_false_for_paper_mesh_at_mu_015():
    assert not gear(0.15, "paper").can_create_energy()


@settings(max_examples=100, deadline=None)
@given(mu=st.floats(0.0, 0.3))
def test_can_create_energy_false_for_consistent_mesh_at_any_mu(mu):
    assert not gear(mu, "consistent").can_create_energy()


def test_paper_mesh_at_mu_001_really_creates_energy_when_back_driven():
    """The check is not a false alarm: back-driven by the load alone (τ_b = 0, θ̇ > 0)."""
    g = gear(0.01, "paper")
    mode = g.mode(1.0, 0.0, MGD)[0]
    assert mode == BACK
    assert float(g.loss_power(mode, 1.0, 0.0, MGD)) < 0.0


def test_warn_if_energy_creating_emits_warning_only_when_it_can():
    with pytest.warns(EnergyCreatingMeshWarning):
        gear(0.01, "paper").warn_if_energy_creating("paper", 0.01)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gear(0.15, "paper").warn_if_energy_creating("paper", 0.15)
        gear(0.01, "consistent").warn_if_energy_creating("consistent", 0.01)


def test_wormgear_rejects_C1_below_C2():
    c1, c2, c0 = mesh_coefficients(ALPHA_DEG, LAMBDA_DEG, R_W, R_G, MU_S)
    with pytest.raises(ValueError, match="C1 < C2"):
        WormGear(A=A, J_g=J_G, C1=c2, C2=c1, C0=c0, i_wg=I_WG)


def test_wormgear_rejects_non_positive_eq1_inertia():
    with pytest.raises(ValueError, match="A \\+ C"):
        WormGear(A=A, J_g=J_G, C1=0.06, C2=-2.0 * A / J_G, C0=0.02, i_wg=I_WG)
