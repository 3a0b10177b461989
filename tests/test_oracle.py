"""Tests of the oracle (tests/oracle.py) against closed forms and laws from docs/model.md.

The oracle is the reference the twin is judged by, so it is checked here against things that
do not depend on its own integration: the derived numbers printed in docs/model.md, closed-form
trajectories, Taylor expansions, the band rule worked out by hand, and energy laws.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

try:                                   # tests/ as a package or as a plain directory
    from tests import oracle
    from tests.conftest import ALPHA_DEG, JOINT_RANGE_DEG, LAMBDA_DEG, MGD, MU_S, PRINTED
except ImportError:                    # pragma: no cover
    import oracle
    from conftest import ALPHA_DEG, JOINT_RANGE_DEG, LAMBDA_DEG, MGD, MU_S, PRINTED

D = oracle.derived()
A, J_G, C1, C2, C0, G1, G2 = (D[k] for k in ("A", "J_g", "C1", "C2", "C0", "g1", "g2"))
I_B, I_WG = D["i_b"], D["i_wg"]


def rel(x, y):
    return abs(x - y) / abs(y)


# --- (a) derived numbers of docs/model.md ------------------------------------------------------

def test_derived_numbers_match_model_md():
    assert rel(A, PRINTED["A"]) < 1e-6
    assert rel(C1, PRINTED["C1"]) < 2e-5
    assert rel(C2, PRINTED["C2"]) < 5e-5
    assert rel(C0, PRINTED["C0"]) < 3e-5
    assert rel(G1, PRINTED["g1"]) < 1e-5
    assert rel(G2, PRINTED["g2"]) < 1e-5
    assert round(C0 / C1, 3) == 0.349          # worm-driving efficiency
    assert round(C2 / C0, 3) == -0.813         # gear-driving efficiency
    assert MU_S > math.cos(math.radians(ALPHA_DEG)) * math.tan(math.radians(LAMBDA_DEG)) > 0.0819


def test_efficiencies_match_textbook_worm_formulas():
    # η_fwd = tan λ / tan(λ + φ'), η_back = tan(λ − φ') / tan λ, tan φ' = μ / cos α.
    lam, phi = math.radians(LAMBDA_DEG), math.atan(MU_S / math.cos(math.radians(ALPHA_DEG)))
    assert rel(C0 / C1, math.tan(lam) / math.tan(lam + phi)) < 1e-12
    assert rel(C2 / C0, math.tan(lam - phi) / math.tan(lam)) < 1e-12


def test_consistent_mesh_scales_by_one_over_c0_iwg():
    c1, c2, c0 = oracle.mesh_coefficients(mesh="consistent")
    assert rel(c0, 1 / 90) < 1e-14
    assert rel(c1, C1 / (C0 * 90)) < 1e-14 and rel(c2, C2 / (C0 * 90)) < 1e-14
    assert rel(c0 / c1, C0 / C1) < 1e-12 and rel(c2 / c0, C2 / C0) < 1e-12   # same efficiencies


def test_unknown_parameter_is_rejected():
    with pytest.raises(TypeError, match="mass"):
        oracle.derived(mass=3.0)
    with pytest.raises(ValueError):
        oracle.derived(mesh="ideal")
    assert oracle.derived(load_mass=0.0, mu_s=0.1) == oracle.derived(m=0.0, mu=0.1)


# --- (b) no load, constant torque: θ = ½ g1 τ_b t² ----------------------------------------

@pytest.mark.parametrize("tau_m", [7.5, -12.0])
@pytest.mark.parametrize("mesh", ["paper", "consistent"])
def test_no_load_constant_torque_is_a_parabola(tau_m, mesh):
    t = np.linspace(0.0, 3.0, 301)
    th, thd, modes = oracle.exact_solution([(0.0, tau_m)], t, m=0.0, mesh=mesh)
    g1 = oracle.derived(mesh=mesh)["g1"]
    tau_b = I_B * tau_m
    np.testing.assert_allclose(th, 0.5 * g1 * tau_b * t**2, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(thd, g1 * tau_b * t, rtol=1e-9, atol=1e-13)
    assert set(modes) == {"fwd"}               # the worm drives the unloaded gear


# --- (c) self-locking: no torque, load held ------------------------------------------------

@pytest.mark.parametrize("theta0", [0.0, 0.3, -1.0, math.radians(JOINT_RANGE_DEG[0])])
def test_self_locking_holds_the_load_with_no_torque(theta0):
    t = np.linspace(0.0, 2.0, 51)
    th, thd, modes = oracle.exact_solution([], t, x0=(theta0, 0.0))
    assert np.all(th == theta0) and np.all(thd == 0.0)
    assert set(modes) == {"stuck"}


# --- (d) no self-locking at μ = 0.01: the load back-drives ---------------------------------

def test_low_friction_load_back_drives_in_gear_driving_mode():
    mu = 0.01
    d = oracle.derived(mu=mu)
    c2 = d["C2"]
    assert c2 > 0                              # μ < cos α tan λ: not self-locking
    # Band at θ = 0: [-C1 τ_l, -C2 τ_l], both < 0, so τ_b = 0 lies above it: θ moves +;
    # T_g ∝ J_g·0 − A τ_l < 0 while θ̇ > 0, so T_g θ̇ < 0: the gear drives (C2, "back").
    assert oracle.rest_decision(0.0, MGD, mu=mu) == ("back", 1)
    a0 = c2 * MGD / (A + c2 * J_G)
    t = np.linspace(0.0, 0.6, 61)
    th, thd, modes = oracle.exact_solution([(0.0, 0.0)], t, mu=mu)
    assert set(modes) == {"back"}
    # θ̈ = a0 cos θ from rest at 0: θ = a0 t²/2 − a0³ t⁶/240 + O(t¹⁰)
    taylor = 0.5 * a0 * t**2 - a0**3 * t**6 / 240
    assert np.all(th[1:] > 0)
    np.testing.assert_allclose(th, taylor, rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(th[:11], 0.5 * a0 * t[:11] ** 2, rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(thd, a0 * t - a0**3 * t**5 / 40, rtol=1e-8, atol=1e-14)


def test_paper_mesh_at_low_friction_creates_energy_when_back_driven():
    # docs/model.md, erratum 2: in paper mode with a small μ the back-driven mesh creates energy.
    mu = 0.01
    t = np.linspace(0.05, 0.5, 10)
    th, thd, modes = oracle.exact_solution([], t, mu=mu)
    p = oracle.mesh_loss_power(th, thd, 0.0, modes, mu=mu)
    assert np.all(p < 0)
    p_cons = oracle.mesh_loss_power(th, thd, 0.0, modes, mu=mu, mesh="consistent")
    assert np.all(p_cons > 0)


# --- (e) the band at rest -------------------------------------------------------------------

@pytest.mark.parametrize("theta0", [0.0, math.radians(JOINT_RANGE_DEG[0])])  # τ_l > 0, < 0
def test_band_edges_at_rest(theta0):
    tau_l = MGD * math.cos(theta0)
    sgn = 1 if tau_l > 0 else -1
    lower_edge = -C2 * tau_l      # pushing with the load beyond this lowers it (|.| small)
    raise_edge = -C1 * tau_l      # pushing against the load beyond this raises it
    assert sgn * lower_edge > 0 > sgn * raise_edge
    t = np.linspace(0.0, 1.0, 101)
    for tau_b in (0.0, 0.999 * lower_edge, lower_edge, 0.999 * raise_edge, raise_edge):
        assert oracle.rest_decision(tau_b, tau_l) == ("stuck", 0)
        th, thd, modes = oracle.exact_solution([(0.0, tau_b / I_B)], t, x0=(theta0, 0.0))
        assert np.all(th == theta0) and set(modes) == {"stuck"}, tau_b
    # Slightly beyond the lowering edge: moves with the load, the gear drives the worm.
    tau_b = 1.001 * lower_edge
    assert oracle.rest_decision(tau_b, tau_l) == ("back", sgn)
    th, thd, modes = oracle.exact_solution([(0.0, tau_b / I_B)], t, x0=(theta0, 0.0))
    assert set(modes[:-1]) == {"back"} and np.all(sgn * (th[1:] - theta0) > 0)
    a = (tau_b + C2 * tau_l) / (A + C2 * J_G)
    a4 = -C2 * MGD * math.sin(theta0) * a / (A + C2 * J_G)   # 4th derivative at rest
    assert rel(th[10] - theta0, 0.5 * a * t[10] ** 2 + a4 * t[10] ** 4 / 24) < 1e-5
    # Slightly beyond the raising edge: moves against the load, the worm drives.
    tau_b = 1.001 * raise_edge
    assert oracle.rest_decision(tau_b, tau_l) == ("fwd", -sgn)
    th, thd, modes = oracle.exact_solution([(0.0, tau_b / I_B)], t, x0=(theta0, 0.0))
    assert set(modes[:-1]) == {"fwd"} and np.all(sgn * (th[1:] - theta0) < 0)
    a = (tau_b + C1 * tau_l) / (A + C1 * J_G)
    a4 = -C1 * MGD * math.sin(theta0) * a / (A + C1 * J_G)   # 4th derivative at rest
    assert rel(th[10] - theta0, 0.5 * a * t[10] ** 2 + a4 * t[10] ** 4 / 24) < 1e-5


def test_pushing_the_load_down_hard_makes_the_worm_drive():
    # Beyond τ_b = (A / J_g) τ_l the motor pushes the gear faster than the load would: fwd.
    tau_l = MGD
    assert oracle.rest_decision(1.01 * A / J_G * tau_l, tau_l) == ("fwd", 1)
    assert oracle.rest_decision(0.99 * A / J_G * tau_l, tau_l) == ("back", 1)


@given(tau_b=st.floats(-300, 300), tau_l=st.floats(-300, 300),
       mu=st.sampled_from([0.0, 0.01, 0.05, 0.15, 0.3]),
       mesh=st.sampled_from(["paper", "consistent"]))
@settings(max_examples=300, deadline=None)
def test_band_rule_gives_the_unique_consistent_start(tau_b, tau_l, mu, mesh):
    # rest_decision raises if the band's answer is not the only consistent (direction, mode).
    mode, direction = oracle.rest_decision(tau_b, tau_l, mu=mu, mesh=mesh)
    if mode != "stuck":
        d = oracle.derived(mu=mu, mesh=mesh)
        c = d["C1"] if mode == "fwd" else d["C2"]
        assert direction * (tau_b + c * tau_l) > 0


# --- (f) reversing the torque: stop, then move back ----------------------------------------

def test_torque_reversal_stops_at_the_analytic_time_then_moves_back():
    T, t1 = 6.0, 0.8
    tau_b = I_B * T
    sol = oracle.solve([(0.0, T), (t1, -T)], 4.0, m=0.0)
    v1 = G1 * tau_b * t1                       # speed at the reversal (fwd)
    t_stop = t1 + v1 / (G2 * tau_b)            # braked by the reversed worm: gear drives (back)
    th_stop = 0.5 * G1 * tau_b * t1**2 + v1**2 / (2 * G2 * tau_b)
    stops = sol.stop_times()
    assert len(stops) == 1 and abs(stops[0] - t_stop) < 1e-10
    assert [s.mode for s in sol.segments if s.t1 > s.t0] == ["fwd", "back", "fwd"]
    t = np.array([0.5 * t1, t1, 0.5 * (t1 + t_stop), stops[0], t_stop + 0.7, 4.0])
    th, thd, modes = oracle.exact_solution([(0.0, T), (t1, -T)], t, m=0.0)
    exp_th = [0.5 * G1 * tau_b * t[0] ** 2,
              0.5 * G1 * tau_b * t1**2,
              0.5 * G1 * tau_b * t1**2 + v1 * (t[2] - t1) - 0.5 * G2 * tau_b * (t[2] - t1) ** 2,
              th_stop,
              th_stop - 0.5 * G1 * tau_b * 0.7**2,
              th_stop - 0.5 * G1 * tau_b * (4.0 - t_stop) ** 2]
    np.testing.assert_allclose(th, exp_th, rtol=1e-9)
    assert modes == ["fwd", "back", "back", "fwd", "fwd", "fwd"]
    assert thd[3] == 0.0 and thd[4] < 0


def test_self_locking_brakes_a_lowering_axis_to_a_stop():
    # Lower with a push (back), then cut the torque: the self-locking mesh (C2 < 0) brakes it,
    # θ̈ = C2 τ_l / (A + C2 J_g) < 0, and at the stop τ_b = 0 is inside the band: stuck.
    sched = [(0.0, 5.0), (0.3, 0.0)]
    sol = oracle.solve(sched, 5.0)
    (t_stop,) = sol.stop_times()
    assert 0.3 < t_stop < 5.0
    t = np.array([0.2, 0.3, 0.5 * (0.3 + t_stop), t_stop, 0.5 * (t_stop + 5.0), 5.0])
    th, thd, modes = oracle.exact_solution(sched, t)
    assert modes == ["back", "back", "back", "stuck", "stuck", "stuck"]
    assert thd[3] == 0.0 and th[3] == th[4] == th[5] and th[3] > th[2] > th[1]


# --- switching fwd/back while moving ---------------------------------------------------------

def test_switch_while_moving_happens_where_the_mesh_torque_vanishes():
    # Lowering with a moderate push starts in "back" (S = J_g τ_b − A τ_l < 0); as θ grows,
    # τ_l = mgd cos θ falls and S reaches 0 at cos θ = J_g τ_b / (A mgd): then the worm drives.
    tau_m = 10.0
    tau_b = I_B * tau_m
    sol = oracle.solve([(0.0, tau_m)], 2.0)      # (past 90° it would switch back again)
    (t_sw,) = sol.switch_times()
    assert [s.mode for s in sol.segments if s.t1 > s.t0] == ["back", "fwd"]
    th_sw = float(sol([t_sw])[0][0])
    assert abs(math.cos(th_sw) - J_G * tau_b / (A * MGD)) < 1e-10
    # The acceleration is continuous there: τ_l / J_g in both modes.
    acc_back = (tau_b + C2 * MGD * math.cos(th_sw)) / (A + C2 * J_G)
    acc_fwd = (tau_b + C1 * MGD * math.cos(th_sw)) / (A + C1 * J_G)
    assert rel(acc_back, MGD * math.cos(th_sw) / J_G) < 1e-8
    assert rel(acc_fwd, acc_back) < 1e-8


def test_trajectory_is_continuous_across_segments():
    sched = [(0.0, 10.0), (0.5, -10.0), (1.0, 0.0), (1.5, 5.0), (2.0, -3.0), (2.5, 20.0),
             (3.0, -20.0), (3.5, 0.5), (4.0, -5.0), (4.5, 0.0)]
    for params in ({}, {"b": 3.0}, {"mesh": "consistent"}, {"mu": 0.01}):
        sol = oracle.solve(sched, 5.0, **params)
        for a, b in zip(sol.segments[:-1], sol.segments[1:]):
            assert a.t1 == b.t0
            assert abs(a.x1[0] - b.x0[0]) < 1e-14
            assert abs(a.x1[1] - b.x0[1]) < 1e-9       # θ̇ := 0 at a stop removes only round-off


def test_solution_is_converged_in_the_tolerances():
    # The default tolerances against much tighter ones, on a schedule with stops and switches.
    sched = [(0.0, 10.0), (0.5, -10.0), (1.0, 0.0), (1.5, 5.0), (2.0, -3.0), (2.5, 20.0),
             (3.0, -20.0), (3.5, 0.5), (4.0, -5.0), (4.5, 0.0)]
    t = np.linspace(0.0, 5.0, 1001)
    th, thd, modes = oracle.exact_solution(sched, t, x0=(0.2, 0.0))
    th2, thd2, modes2 = oracle.exact_solution(sched, t, x0=(0.2, 0.0), rtol=1e-13, atol=1e-15,
                                              max_step=0.005)
    assert np.abs(th - th2).max() < 1e-10 and np.abs(thd - thd2).max() < 1e-10
    assert modes == modes2


# --- (g) energy -------------------------------------------------------------------------------

SCHEDULES = [
    [(0.0, 10.0), (0.5, -10.0), (1.0, 0.0), (1.5, 5.0), (2.0, -3.0), (2.5, 20.0),
     (3.0, -20.0), (3.5, 0.5), (4.0, -5.0), (4.5, 0.0)],
    [(0.0, -30.0), (1.0, 30.0), (2.5, -1.0)],
    [(0.0, 2.0), (1.0, 0.8), (2.0, -2.9), (3.0, 0.0)],
    [(0.0, 50.0), (0.2, -50.0), (0.6, 38.0), (1.1, -38.0), (1.7, 0.0)],
]


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize("params", [{}, {"mesh": "consistent"}, {"b": 2.0}],
                         ids=["paper", "consistent", "viscous"])
def test_mesh_loss_power_is_never_negative(schedule, params):
    t = np.linspace(0.0, 5.0, 5001)
    th, thd, modes = oracle.exact_solution(schedule, t, x0=(0.2, 0.0), **params)
    tau_b = I_B * oracle.torque_at(schedule, t)
    p = oracle.mesh_loss_power(th, thd, tau_b, modes, **params)
    assert np.all(p >= -1e-9) and p.max() > 1.0


@given(st.lists(st.tuples(st.floats(0.0, 2.0), st.floats(-50.0, 50.0)), min_size=1, max_size=8),
       st.floats(-2.0, 0.5), st.sampled_from(["paper", "consistent"]))
@settings(max_examples=25, deadline=None)
def test_mesh_never_creates_energy_on_random_schedules(schedule, theta0, mesh):
    schedule = sorted(schedule)
    t = np.linspace(0.0, 2.5, 1001)
    th, thd, modes = oracle.exact_solution(schedule, t, x0=(theta0, 0.0), mesh=mesh)
    tau_b = I_B * oracle.torque_at(schedule, t)
    p = oracle.mesh_loss_power(th, thd, tau_b, modes, mesh=mesh)
    assert np.all(p >= -1e-9)


@pytest.mark.parametrize("params", [{}, {"mesh": "consistent"}, {"mu": 0.01, "b": 1.5}])
def test_energy_balance_closes(params):
    # Worm J_w ω̇_w = τ_b − C T_g and gear J_g θ̈ = T_g + τ_lt give eq. 1, hence
    # Δ½(J_w i_wg² + J_g)θ̇² = ∫ τ_b i_wg θ̇ + ∫ τ_lt θ̇ − ∫ P_loss: checks the integration and
    # mesh_loss_power together (P_loss from the mode in effect on each segment).
    from scipy.integrate import quad
    sched = SCHEDULES[0]
    b = params.get("b", 0.0)
    sol = oracle.solve(sched, 5.0, x0=(0.2, 0.0), **params)
    j_eq = D["J_w"] * I_WG**2 + J_G
    work, loss = 0.0, 0.0
    for s in sol.segments:
        if s.t1 == s.t0 or s.mode == "stuck":
            continue
        tau_b = I_B * s.tau_m
        work += tau_b * I_WG * (s.x1[0] - s.x0[0]) + MGD * (math.sin(s.x1[0]) - math.sin(s.x0[0]))
        y = lambda tt: s.sol(tt)                                         # noqa: E731
        work -= quad(lambda tt: b * y(tt)[1] ** 2, s.t0, s.t1, epsabs=1e-12, limit=200)[0]
        loss += quad(lambda tt: float(oracle.mesh_loss_power(
            y(tt)[0], y(tt)[1], tau_b, s.mode, **params)), s.t0, s.t1, epsabs=1e-12, limit=200)[0]
    th_end, thd_end, _ = sol([5.0])
    d_ke = 0.5 * j_eq * thd_end[0] ** 2
    assert abs(d_ke - (work - loss)) < 1e-7 * max(abs(work), abs(loss), 1.0)
    assert loss > 0 or params.get("mu") == 0.01


def test_lossless_consistent_mesh_conserves_energy():
    # μ = 0, consistent: a lossless 90:1 gearbox. ½ J_eq θ̇² − mgd sin θ − i_wg τ_b θ is constant.
    sched = [(0.0, 3.0)]
    t = np.linspace(0.0, 3.0, 301)
    th, thd, modes = oracle.exact_solution(sched, t, x0=(-0.5, 0.0), mu=0.0, mesh="consistent")
    j_eq = D["J_w"] * I_WG**2 + J_G
    e = 0.5 * j_eq * thd**2 - MGD * np.sin(th) - I_WG * I_B * 3.0 * th
    np.testing.assert_allclose(e, e[0], rtol=0, atol=1e-8 * abs(e).max())
    p = oracle.mesh_loss_power(th, thd, I_B * 3.0, modes, mu=0.0, mesh="consistent")
    np.testing.assert_allclose(p, 0.0, atol=1e-9)


# --- API details ------------------------------------------------------------------------------

def test_api_shapes_and_sample_ownership():
    sched = [(0.0, 10.0), (1.0, -10.0)]
    t = np.linspace(0.0, 2.0, 21).reshape(3, 7)
    th, thd, modes = oracle.exact_solution(sched, t)
    assert th.shape == thd.shape == (3, 7) and len(modes) == 21
    # A sample at a torque change carries the mode just after it.
    _, _, m = oracle.exact_solution(sched, [0.999, 1.0])
    assert m == ["back", "back"]           # lowering with a push, then braking: both back
    assert oracle.torque_at(sched, [-1.0, 0.0, 0.5, 1.0, 3.0]).tolist() == [0, 10, 10, -10, -10]
    th0, thd0, m0 = oracle.exact_solution(sched, [])
    assert th0.size == thd0.size == 0 and m0 == []
