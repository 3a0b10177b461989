"""The steppable plant (twin.Twin) and the closed loop over it (twin.ClosedLoop): stepped by
hand they are the plant of simulate(), and of the independent oracle; reset, saturation,
divergence, the per-step rows, holds of any length."""

from __future__ import annotations

import math

import numpy as np
import pytest

import twin
from twin.core.runner import prepare, simulate
from twin.core.loop import ClosedLoop
from twin.core.twin import Twin

try:
    from tests import oracle
    from tests.test_closed_loop import DT, LIMIT, reference_loop, tsmc_sat_torque
except ImportError:                    # pragma: no cover
    import oracle
    from test_closed_loop import DT, LIMIT, reference_loop, tsmc_sat_torque

SINE = {"name": "twin-check", "sim": {"duration": 2.0, "x0": [0.5, 0.0]},
        "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi},
        "controller": {"kind": "tsmc_sat"}}
IDEAL = {"encoder_step_deg": 0.0, "velocity": "ideal"}


def Loop(scenario) -> ClosedLoop:
    """A loop without a controller: the tests give it the torques."""
    return ClosedLoop(Twin(scenario))


class Recorder:
    """A PD law that remembers what it was shown (a controller object for simulate)."""

    def __init__(self, kp=400.0, kd=40.0):
        self.kp, self.kd = kp, kd
        self.seen = []

    def reset(self):
        self.seen = []

    def __call__(self, t, m):
        self.seen.append((t, m.theta, m.theta_dot, m.x_d))
        return self.kp * (m.x_d - m.theta) + self.kd * (m.xd_dot - m.theta_dot)


def test_a_hand_loop_over_step_gives_exactly_the_trajectory_of_simulate():
    r = simulate(SINE, controller=Recorder())
    tw = Loop(SINE)
    ctrl = Recorder()
    obs = tw.reset()
    ctrl.reset()
    theta = [obs.theta]
    while not tw.done:
        obs = tw.step(ctrl(obs.t, obs.measurement))
        theta.append(obs.theta)
    nsub = tw.twin.n_sub
    assert np.array_equal(np.asarray(theta), r.theta[::nsub])
    assert len(ctrl.seen) == len(r.t_control) == 200


def test_twin_stepped_by_hand_matches_the_oracle_closed_loop():
    # the law and the plant of tests/test_closed_loop.py, both written without the twin
    x0, duration = (0.5, 0.0), 2.0
    ref = reference_loop(x0, duration)
    tw = Loop({**SINE, "sim": {"duration": duration, "dt_control": DT, "x0": list(x0)},
               "sensors": IDEAL})
    obs = tw.reset()
    got = [(obs.theta, obs.theta_dot)]
    while not tw.done:
        obs = tw.step(tsmc_sat_torque(obs.measurement.theta, obs.measurement.theta_dot, obs.t))
        got.append((obs.theta, obs.theta_dot))
    got = np.asarray(got)
    assert got.shape == ref.shape
    assert np.max(np.abs(got[:, 0] - ref[:, 0])) < 1e-9
    assert np.max(np.abs(got[:, 1] - ref[:, 1])) < 1e-8


def test_open_loop_steps_follow_the_oracle_through_fwd_back_and_stuck():
    sched = [(0.0, 30.0), (0.4, -30.0), (0.8, 0.0), (1.2, 12.0)]
    tw = Twin({"name": "ol", "sim": {"duration": 1.6, "x0": [0.2, 0.0]}, "sensors": IDEAL})
    obs = tw.reset()
    th = [obs.theta]
    while not tw.done:
        tau = [v for t0, v in sched if obs.t >= t0 - 1e-12][-1]
        obs = tw.step(tau)
        th.append(obs.theta)
    t = np.arange(len(th)) * tw.dt_control
    a, _, _ = oracle.exact_solution(sched, t, x0=(0.2, 0.0))
    assert np.max(np.abs(np.asarray(th) - a)) < 1e-9
    assert set(tw.history()["mode"].tolist()) == {0, 1, 2}   # stuck, fwd and back


def test_the_observation_is_what_the_encoder_shows_and_the_true_state():
    tw = Loop({**SINE, "sensors": {"encoder_step_deg": 0.01, "velocity": "estimate"}})
    obs = tw.reset(x0=(0.123456, 0.0))
    q = math.radians(0.01)
    assert obs.theta == 0.123456 and obs.t == 0.0
    assert obs.measurement.theta == pytest.approx(round(0.123456 / q) * q, abs=1e-15)
    assert obs.measurement.theta_dot == 0.0      # no previous sample yet
    prev = obs.measurement.theta
    obs = tw.step(20.0)
    assert obs.t == pytest.approx(tw.twin.dt_control)
    assert obs.measurement.theta_dot == pytest.approx((obs.measurement.theta - prev) / 0.01)
    assert obs.measurement.x_d == pytest.approx(0.5 * math.sin(math.pi * 0.01))
    assert (obs.theta, obs.theta_dot, obs.mode) == tw.twin.state


def test_reset_starts_again_identically_and_x0_overrides_the_scenario():
    tw = Twin(SINE)
    runs = []
    for _ in range(2):
        obs = tw.reset()
        traj = []
        while not tw.done:
            obs = tw.step(10.0 * math.sin(obs.t * 7.0))
            traj.append(obs.theta)
        runs.append(traj)
    assert runs[0] == runs[1]
    assert tw.reset(x0=(-0.3, 0.1)).theta == -0.3
    assert tw.time == 0.0 and not tw.done


def test_the_torque_is_saturated_and_held_for_the_period():
    tw = Loop({**SINE, "sim": {"duration": 0.1}})
    tw.reset()
    tw.step(1e6)
    rows = tw.twin.rows()
    assert np.all(rows["tau_m"] == LIMIT) and len(rows["t"]) == tw.twin.n_sub
    assert tw.applied_torque == LIMIT and tw.command == 1e6
    tw.step(-1e6)
    assert np.all(tw.twin.rows()["tau_m"] == -LIMIT)
    assert tw.result().tau_cmd.tolist() == [1e6, -1e6]


def test_a_hold_of_any_length_is_the_same_trajectory_as_whole_periods():
    # the FMU's stepping: n physics steps at a time, the controller at each control instant
    sc = {**SINE, "sim": {"duration": 0.5}}
    whole, parts = ClosedLoop.of(prepare(sc)), ClosedLoop.of(prepare(sc))
    whole.reset()
    while not whole.done:
        whole.step()
    parts.reset()
    for n in [1, 3, 2, 5, 1, 1, 7] * 100:
        if parts.done:
            break
        parts.advance(n)
    a, b = whole.result(), parts.result()
    assert np.array_equal(a.theta, b.theta) and np.array_equal(a.tau_m, b.tau_m)
    assert np.array_equal(a.theta_meas, b.theta_meas) and a.tau_cmd.tolist() == b.tau_cmd.tolist()


def test_the_rows_of_each_step_make_up_the_run():
    tw = Loop({**SINE, "sim": {"duration": 0.505}})   # a partial last control period
    obs = tw.reset()
    parts = []
    while not tw.done:
        obs = tw.step(25.0 - 100.0 * obs.theta)
        parts.append(tw.twin.rows())
    h = tw.twin.history()
    for key in ("t", "theta", "theta_dot", "tau_m", "mode"):
        assert np.array_equal(np.concatenate([p[key] for p in parts]), h[key][:-1]), key
    assert len(parts[-1]["t"]) == 1 and len(h["t"]) == 102
    # the last observation is at the end of the run (0.505 s), not at the next instant (0.51 s)
    assert obs.t == pytest.approx(0.505) and tw.twin.time == pytest.approx(0.505)
    assert obs.measurement.x_d == pytest.approx(0.5 * math.sin(math.pi * 0.505))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_command_ends_the_run_as_diverged(bad):
    tw = Loop(SINE)
    tw.reset()
    tw.step(1.0)
    tw.step(bad)
    assert tw.done and tw.status == "diverged" and "t = 0.0100 s" in tw.message
    with pytest.raises(RuntimeError, match="over"):
        tw.step(0.0)
    with pytest.raises(ValueError, match="finite"):     # the bare plant refuses it
        plant = Twin(SINE)
        plant.reset()
        plant.step(bad)


def test_step_before_reset_is_an_error():
    with pytest.raises(RuntimeError, match="reset"):
        Twin(SINE).step(0.0)


def test_twin_is_exported_from_the_package():
    assert twin.Twin is Twin and twin.ClosedLoop is ClosedLoop
