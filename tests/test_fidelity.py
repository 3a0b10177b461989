"""Open-loop fidelity of the MuJoCo twin against the independent exact integration of eq. 1
(tests/oracle.py), self-locking, the mesh energy law and determinism.

All runs are open loop (motor torque schedules), ideal encoder (sensors do not matter for open
loop), default physics step unless a test says otherwise.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from twin.core.runner import prepare, simulate
from twin.core.wormgear import EnergyCreatingMeshWarning

try:                                   # tests/ as a package or as a plain directory
    from tests import oracle
    from tests.conftest import MGD
except ImportError:                    # pragma: no cover
    import oracle
    from conftest import MGD

MODE_NAMES = ("stuck", "fwd", "back")
DT = 0.005                              # the twin's default dt_physics (docs/model.md)
# rad: the open-loop fidelity bound. The twin reaches at most 2.4e-11 rad on the cases below
# (and 1.3e-10 rad per rad of travel on 300 random schedules): 1e-9 keeps a margin of 40 (8)
# and fails a 100-fold regression.
TOL = 1e-9
# Halving dt_physics divides the error by 16 (the integration's 4th order, measured 16.0 to
# 16.6 on every case): it must divide it by at least 8.
HALVING_GAIN = 8.0
OD = oracle.derived()
C1, C2, I_B = OD["C1"], OD["C2"], OD["i_b"]

# scenario [plant] key -> oracle parameter
_ORACLE_KEY = {"mu": "mu", "mesh": "mesh", "viscous": "b", "load_mass": "m", "load_arm": "d",
               "gravity": "g"}


def oracle_params(plant: dict) -> dict:
    return {_ORACLE_KEY[k]: v for k, v in plant.items()}


def scenario(schedule, plant=None, duration=5.0, dt=None, x0=(0.0, 0.0), **extra) -> dict:
    sim = {"duration": duration, "x0": list(x0)}
    if dt is not None:
        sim["dt_physics"] = dt
    sc = {"name": "fidelity", "sim": sim,
          "controller": {"kind": "open_loop", "torque": [list(map(float, r)) for r in schedule]},
          "sensors": {"encoder_step_deg": 0},
          "plant": dict(plant or {})}
    sc.update(extra)
    return sc


def run(schedule, plant=None, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EnergyCreatingMeshWarning)
        r = simulate(scenario(schedule, plant, **kw))
    assert r.status == "ok", r.message
    return r


# --- open-loop fidelity ------------------------------------------------------------------------
# Motor-torque schedules [(t_i, τ_m), ...] (Nm, held from t_i). Each visits fwd, back and stuck
# and has stops (asserted below against the oracle). Band at θ = 0: τ_m in [−2.73, 0.78] Nm.
RAISE_LOWER_HOLD = [(0.0, 5.0), (1.0, -8.0), (2.0, -1.0), (3.0, 3.0), (3.6, -0.5)]
LOWER_RAISE_STOP = [(0.0, -6.0), (0.8, 0.0), (2.0, 4.0), (3.0, -3.5), (4.2, 0.5)]
LARGE_TORQUES = [(0.0, 12.0), (0.5, -10.0), (1.2, 0.0), (2.0, -20.0), (2.4, 1.0), (3.5, 8.0),
                 (4.0, -2.0)]
CASES = {
    "paper-raise-lower-hold": (RAISE_LOWER_HOLD, {}),
    "paper-lower-raise-stop": (LOWER_RAISE_STOP, {}),
    "paper-large-torques": (LARGE_TORQUES, {}),
    "consistent-mesh": (RAISE_LOWER_HOLD, {"mesh": "consistent"}),
    "viscous": (LOWER_RAISE_STOP, {"viscous": 30.0}),
    "viscous-large-torques": (LARGE_TORQUES, {"viscous": 30.0}),
}


@functools.lru_cache(maxsize=None)
def case_result(name: str):
    """(oracle solution, twin at dt, twin at dt/2, errors) for one case, computed once."""
    schedule, plant = CASES[name]
    sol = oracle.solve(schedule, 5.0, **oracle_params(plant))
    r = run(schedule, plant)                       # default dt_physics
    r2 = run(schedule, plant, dt=DT / 2)
    th, _, _ = sol(r.t)
    th2, _, _ = sol(r2.t)
    return sol, r, r2, float(np.max(np.abs(r.theta - th))), float(np.max(np.abs(r2.theta - th2)))


@pytest.mark.parametrize("name", CASES)
def test_schedule_visits_fwd_back_stuck_and_stops_per_oracle(name):
    sol, r, *_ = case_result(name)
    modes = {s.mode for s in sol.segments if s.t1 > s.t0}
    assert modes == {"fwd", "back", "stuck"}
    assert len(sol.stop_times()) >= 1


def test_default_dt_physics_is_0005():
    r = run([(0.0, 0.0)], duration=0.05)
    assert r.t[1] - r.t[0] == pytest.approx(DT, rel=1e-12)


@pytest.mark.parametrize("name", CASES)
def test_open_loop_theta_within_1e9_of_exact_at_default_dt(name):
    _, r, _, err, _ = case_result(name)
    assert r.t[-1] == pytest.approx(5.0) and r.t[1] - r.t[0] == pytest.approx(DT)
    assert err <= TOL, f"{name}: max |θ_twin − θ_exact| = {err:.3e} rad"


@pytest.mark.parametrize("name", CASES)
def test_halving_dt_physics_divides_the_error_as_its_order_says(name):
    _, _, r2, err, err2 = case_result(name)
    assert r2.t[1] - r2.t[0] == pytest.approx(DT / 2)
    assert err2 <= err / HALVING_GAIN, f"{name}: error {err2:.3e} at dt/2, {err:.3e} at dt"


@pytest.mark.parametrize("name", CASES)
def test_mode_sequence_matches_exact_except_next_to_events(name):
    sol, r, *_ = case_result(name)
    _, _, modes = sol(r.t)
    ref = np.array([MODE_NAMES.index(m) for m in modes])
    ev = np.array([t for t, kind in sol.events if kind in ("stop", "switch", "start")])
    near = np.zeros(r.t.shape, bool)
    for t_ev in ev:
        near |= np.abs(r.t - t_ev) <= DT * (1 + 1e-9)
    bad = (ref != r.mode) & ~near
    assert not bad.any(), (f"{name}: modes differ at t = {r.t[bad][:5]} "
                           f"(twin {r.mode[bad][:5]}, oracle {ref[bad][:5]})")
    # and the twin really visits what the oracle visits
    assert set(np.unique(r.mode)) == {0, 1, 2}


def test_fwd_back_switch_while_moving_matches_exact():
    """Consistent mesh, large torques: T_g crosses zero while moving (no stop in between)."""
    plant = {"mesh": "consistent"}
    sol = oracle.solve(LARGE_TORQUES, 5.0, mesh="consistent")
    assert len(sol.switch_times()) >= 2
    r = run(LARGE_TORQUES, plant)
    th, _, _ = sol(r.t)
    assert np.max(np.abs(r.theta - th)) <= TOL
    r2 = run(LARGE_TORQUES, plant, dt=DT / 2)
    th2, _, _ = sol(r2.t)
    assert np.max(np.abs(r2.theta - th2)) <= np.max(np.abs(r.theta - th)) / HALVING_GAIN


@pytest.mark.parametrize("x0,schedule", [
    ((0.2, 0.5), [(0.0, 0.0)]),                     # moving down, back-driven from the start
    ((0.0, -0.3), [(0.0, 0.0)]),                    # moving up, stops, then held
    ((0.5, 0.0), [(0.0, 0.0), (1.0, -3.0), (1.5, 0.7)]),
])
def test_nonzero_initial_state_matches_exact(x0, schedule):
    r = run(schedule, duration=3.0, x0=x0)
    th, _, _ = oracle.exact_solution(schedule, r.t, x0=x0)
    assert np.max(np.abs(r.theta - th)) <= TOL


# --- self-locking --------------------------------------------------------------------------

@pytest.mark.parametrize("plant", [{}, {"mesh": "consistent"}], ids=["paper", "consistent"])
def test_zero_motor_torque_holds_load_at_theta0_for_5s(plant):
    r = run([(0.0, 0.0)], plant, duration=5.0)
    drift = float(np.max(np.abs(r.theta - 0.0)))
    assert drift <= 1e-9
    assert np.all(r.theta_dot == 0.0)
    assert np.all(r.mode == 0), "mode must be 'stuck' throughout"
    assert np.all(r.p_loss == 0.0)
    assert np.allclose(r.tau_load, MGD * np.cos(r.theta), rtol=1e-12)


def test_low_mu_load_back_drives_as_exact_integration():
    """μ = 0.01 < cos α tan λ: no self-locking, the load alone drives the axis."""
    sched = [(0.0, 0.0)]
    with pytest.warns(EnergyCreatingMeshWarning):
        r = simulate(scenario(sched, {"mu": 0.01}))
    assert r.status == "ok"
    th, _, modes = oracle.exact_solution(sched, r.t, mu=0.01)
    assert np.max(np.abs(r.theta - th)) <= TOL
    assert r.mode[0] == 2 and modes[0] == "back"     # the gear drives the worm
    assert r.theta[20] > 0.0                         # τ_l > 0 pushes θ positive
    assert np.max(r.theta) > 1.0                     # it really moves (not held)


def _band_case(tau_b, duration=2.0):
    sched = [(0.0, tau_b / I_B)]
    r = run(sched, duration=duration)
    th, _, modes = oracle.exact_solution(sched, r.t)
    return r, th, modes


@pytest.mark.parametrize("edge", ["lower (-C2 tau_l)", "raise (-C1 tau_l)"])
def test_tau_b_just_inside_band_stays_stuck(edge):
    c = C2 if edge.startswith("lower") else C1
    r, th, modes = _band_case(-c * MGD * (1 - 1e-6))
    assert np.all(r.theta == 0.0) and np.all(r.theta_dot == 0.0)
    assert np.all(r.mode == 0) and set(modes) == {"stuck"}


def test_lowering_load_takes_push_beyond_minus_C2_tau_l():
    """τ_b just beyond −C2 τ_l (> 0): the axis moves down (θ grows) back-driven, as exact."""
    r, th, modes = _band_case(-C2 * MGD * (1 + 1e-3))
    assert -C2 * MGD > 0.0
    assert np.all(np.diff(r.theta) > 0.0) and r.theta[-1] > 1e-4
    assert np.all(r.mode == 2) and set(modes) == {"back"}
    assert np.max(np.abs(r.theta - th)) <= TOL


def test_raising_load_takes_push_beyond_minus_C1_tau_l():
    """τ_b just below −C1 τ_l (< 0): the axis moves up (θ falls), the worm drives."""
    r, th, modes = _band_case(-C1 * MGD * (1 + 1e-3))
    assert np.all(np.diff(r.theta) < 0.0) and r.theta[-1] < -1e-4
    assert np.all(r.mode == 1) and set(modes) == {"fwd"}
    assert np.max(np.abs(r.theta - th)) <= TOL


def test_small_positive_push_inside_band_does_not_lower_load():
    """τ_b = 0.9·(−C2 τ_l) > 0 pushes down but the self-locking mesh still holds."""
    r, _, modes = _band_case(-C2 * MGD * 0.9)
    assert np.all(r.theta == 0.0) and set(modes) == {"stuck"}


# --- energy: the mesh never creates power ------------------------------------------------------

@st.composite
def schedules(draw):
    duration = draw(st.sampled_from((2.0, 2.5, 3.0)))
    n = draw(st.integers(1, 4))
    ticks = draw(st.lists(st.integers(1, int(round(duration * 100)) - 1), min_size=n - 1,
                          max_size=n - 1, unique=True))
    times = [0.0] + sorted(k / 100.0 for k in ticks)
    torque = st.one_of(st.floats(-50.0, 50.0, allow_nan=False),
                       st.floats(-4.0, 2.0, allow_nan=False))       # near the stuck band
    taus = draw(st.lists(torque, min_size=n, max_size=n))
    return duration, list(zip(times, taus))


# No shrinking for the tests that run the twin: a failure is reported as drawn, and the run
# time stays bounded (shrinking a failing 3 s simulation takes minutes on a slow machine).
NO_SHRINK = (Phase.explicit, Phase.reuse, Phase.generate)
ENERGY_SETTINGS = settings(max_examples=150, deadline=None, phases=NO_SHRINK,
                           suppress_health_check=[HealthCheck.too_slow])


@ENERGY_SETTINGS
@given(case=schedules())
def test_paper_mesh_mu015_loss_power_never_negative(case):
    duration, sched = case
    r = run(sched, {}, duration=duration)
    assert np.min(r.p_loss) >= -1e-9, f"min p_loss {np.min(r.p_loss)} W"


@ENERGY_SETTINGS
@given(case=schedules(), mu=st.floats(0.0, 0.3), visc=st.sampled_from((0.0, 20.0)))
def test_consistent_mesh_loss_power_never_negative_any_mu(case, mu, visc):
    duration, sched = case
    r = run(sched, {"mesh": "consistent", "mu": mu, "viscous": visc}, duration=duration)
    assert np.min(r.p_loss) >= -1e-9, f"min p_loss {np.min(r.p_loss)} W"


@settings(max_examples=60, deadline=None, phases=NO_SHRINK,
          suppress_health_check=[HealthCheck.too_slow])
@given(case=schedules(), mu=st.floats(0.0, 0.3), mesh=st.sampled_from(("paper", "consistent")),
       visc=st.sampled_from((0.0, 20.0)))
def test_p_loss_agrees_with_oracle_formula_on_twin_states(case, mu, mesh, visc):
    duration, sched = case
    plant = {"mesh": mesh, "mu": mu, "viscous": visc}
    r = run(sched, plant, duration=duration)
    names = [MODE_NAMES[m] for m in r.mode]
    ref = oracle.mesh_loss_power(r.theta, r.theta_dot, I_B * r.tau_m, names,
                                 **oracle_params(plant))
    np.testing.assert_allclose(r.p_loss, ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("schedule,plant,duration", [
    (LARGE_TORQUES, {"mesh": "consistent"}, 3.83),       # switch at t = 3.8271 s
    ([(0.0, 0.0), (0.03, -49.0), (1.83, 0.0)], {}, 2.5),  # paper mesh, μ = 0.15: t = 2.4988 s
], ids=["consistent", "paper-mu015"])
def test_loss_power_not_negative_at_final_row_after_switch_in_last_step(schedule, plant,
                                                                        duration):
    """T_g crosses zero (fwd -> back while moving) inside the last physics step of the run.
    The final row must carry the mode valid at its own state (back, as the oracle says), not
    the last step's (fwd): with fwd the recorded mesh loss there is negative (−0.12 W and
    −129 W). The second case is what the hypothesis energy test found."""
    sol = oracle.solve(schedule, duration, **oracle_params(plant))
    assert any(duration - DT < t < duration for t in sol.switch_times())
    r = run(schedule, plant, duration=duration)
    _, _, modes = sol(r.t[-1:])
    assert MODE_NAMES[r.mode[-1]] == modes[0] == "back"
    assert np.min(r.p_loss) >= -1e-9, f"p_loss[-1] = {r.p_loss[-1]:.4g} W"


@settings(max_examples=50, deadline=None, phases=NO_SHRINK,
          suppress_health_check=[HealthCheck.too_slow])
@given(case=schedules(), mesh=st.sampled_from(("paper", "consistent")),
       visc=st.sampled_from((0.0, 20.0)))
def test_random_open_loop_schedules_match_exact(case, mesh, visc):
    duration, sched = case
    plant = {"mesh": mesh, "viscous": visc}
    r = run(sched, plant, duration=duration)
    th, _, _ = oracle.exact_solution(sched, r.t, **oracle_params(plant))
    scale = max(1.0, float(np.max(np.abs(th))))
    assert np.max(np.abs(r.theta - th)) <= TOL * scale


# --- determinism -------------------------------------------------------------------------

ARRAYS = ("t", "theta", "theta_dot", "theta_ref", "theta_meas", "tau_m", "mode", "tau_load",
          "p_loss", "t_control", "tau_cmd")


def _assert_identical(a, b):
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name


def test_same_scenario_twice_gives_identical_arrays():
    sc = scenario(LARGE_TORQUES, {"viscous": 5.0}, duration=5.0,
                  disturbance={"kind": "random", "std": 5.0, "hold": 0.05})
    sc["sensors"] = {"encoder_step_deg": 1e-4}
    a, b = simulate(sc), simulate(sc)
    _assert_identical(a, b)


def test_rerunning_a_prepared_scenario_gives_identical_arrays():
    """The plant keeps state between runs (model gains, data): a second run must not see it."""
    prep = prepare(scenario(RAISE_LOWER_HOLD))
    a = simulate(prep)
    b = simulate(prep)
    _assert_identical(a, b)
    c = simulate(scenario(RAISE_LOWER_HOLD))
    _assert_identical(a, c)
