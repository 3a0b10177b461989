"""The Gymnasium environment (twin.faces.gym, AAxis-v0): the API checks, determinism, domain
randomisation of the true plant only, episode ends, the reward, vector envs, the sampler."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings
import zlib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

gym = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402

import twin.faces.gym as tg  # noqa: E402
from twin.resources import scenario_dir  # noqa: E402
from twin.core.runner import simulate  # noqa: E402
from twin.core.scenario import load_scenario  # noqa: E402

SHORT = {"name": "gym-check", "sim": {"duration": 0.5, "x0": [0.5, 0.0]},
         "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi}}
LIMIT = 50.0          # Nm, the motor's torque limit (MJCF ctrlrange): the torque of action 1
ROBUSTNESS = str(scenario_dir("sweeps") / "robustness.toml")
# check_env's note that make() wraps the env, and that without make() it cannot try the "ansi"
# render mode: the only warnings allowed
EXPECTED_WARNINGS = ("different from the unwrapped", "not having a spec")
RANGE = (math.radians(-120.0), math.radians(30.0))     # rad, the MJCF joint range


def pd(obs, kp=400.0, kd=40.0):
    """A PD law on the observation (Nm), as a normalised float32 action."""
    return np.array([(kp * (obs[2] - obs[0]) + kd * (obs[3] - obs[1])) / LIMIT],
                    dtype=np.float32)


def act(tau):
    """The action of a torque in Nm (the default scale: 1 = 50 Nm)."""
    return np.array([tau / LIMIT], dtype=np.float32)


def x_d(t):
    return 0.5 * math.sin(math.pi * t)


def run_episode(env, policy, **reset_kw):
    obs, info = env.reset(**reset_kw)
    out = {"obs": [obs], "info": [info], "reward": [], "action": [], "end": []}
    while True:
        a = policy(obs)
        obs, r, term, trunc, info = env.step(a)
        for k, v in (("obs", obs), ("info", info), ("reward", r), ("action", a),
                     ("end", (term, trunc))):
            out[k].append(v)
        if term or trunc:
            return out


class Replay:
    """An open-loop controller object replaying a recorded action sequence (for simulate)."""

    def __init__(self, actions, scale=LIMIT):
        self.actions = [float(a[0]) * scale for a in actions]
        self.k = 0

    def reset(self):
        self.k = 0

    def __call__(self, t, m):
        tau = self.actions[self.k]
        self.k += 1
        return tau


_ENV = tg.AAxisEnv(SHORT)   # one env for the property test (a reset per example)


def checked(fn):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn()
    other = [str(w.message) for w in caught
             if not any(s in str(w.message) for s in EXPECTED_WARNINGS)]
    assert other == []


# -- the Gymnasium API --------------------------------------------------------------------------
def test_check_env_passes_on_the_env_and_through_make():
    checked(lambda: check_env(tg.AAxisEnv(SHORT)))
    checked(lambda: check_env(gym.make("AAxis-v0", scenario=SHORT).unwrapped))
    checked(lambda: check_env(gym.make("AAxis-v0", scenario=SHORT)))
    checked(lambda: check_env(gym.make("AAxis-v0", scenario=SHORT, render_mode="ansi",
                                       chattering_weight=0.01).unwrapped))
    checked(lambda: check_env(gym.make("AAxis-v0", scenario=SHORT,
                                       plant_sampler=ROBUSTNESS).unwrapped))


TORQUES = st.lists(st.floats(-1.0, 1.0, width=32), min_size=1, max_size=40)


@settings(max_examples=30, deadline=None)
@given(TORQUES)
def test_any_torque_sequence_within_the_box_keeps_the_observation_in_its_space(taus):
    env = _ENV
    obs, _ = env.reset()
    assert obs in env.observation_space
    for tau in taus:
        obs, r, term, trunc, info = env.step(np.array([tau], dtype=np.float32))
        assert obs in env.observation_space and r <= 0.0
        assert info["mode"] in ("stuck", "fwd", "back") and abs(info["tau_m"]) <= LIMIT
        assert info["tau_m"] == np.float32(tau).item() * LIMIT
        if term:     # only by leaving the range
            assert info["status"] == "left_range" and not RANGE[0] < info["theta"] < RANGE[1]
            break


def test_the_default_is_the_papers_sine_with_a_torque_box_of_the_motor_limit():
    env = gym.make("AAxis-v0")
    sc = env.unwrapped.scenario
    assert (sc.reference.kind, sc.reference.amplitude, sc.reference.omega) == ("sine", 0.5, math.pi)
    assert (sc.sim.duration, sc.sim.dt_control, sc.sim.x0) == (10.0, 0.01, (0.5, 0.0))
    a = env.action_space
    assert a.shape == (1,) and a.dtype == np.float32
    assert a.low[0] == -1.0 and a.high[0] == 1.0 and env.unwrapped.torque_scale == LIMIT
    assert env.spec.max_episode_steps == 1000
    obs, info = env.reset(seed=0)
    q = math.radians(1e-4)                                   # the encoder step
    expect = [round(0.5 / q) * q, 0.0, 0.0, 0.5 * math.pi, 0.0]
    assert np.array_equal(obs, np.array(expect, dtype=np.float32))
    assert info["theta"] == 0.5 and info["t"] == 0.0 and info["mode"] == "stuck"


def test_an_unlimited_plant_gets_the_documented_action_bound():
    env = tg.AAxisEnv({**SHORT, "plant": {"torque_limit": 0.0}})
    assert env.torque_scale == tg.UNLIMITED_TORQUE_BOUND == 500.0
    assert env.action_space.high[0] == 1.0
    scaled = tg.AAxisEnv(SHORT, torque_bound=20.0)
    assert scaled.torque_scale == 20.0
    scaled.reset()
    assert scaled.step(np.array([0.75], dtype=np.float32))[4]["tau_m"] == 15.0
    assert scaled.step(np.array([-3.0], dtype=np.float32))[4]["tau_m"] == -LIMIT  # saturated


def test_the_observation_is_a_fresh_float32_array_of_the_encoder_and_the_reference():
    env = tg.AAxisEnv({**SHORT, "sensors": {"encoder_step_deg": 0.01}})
    q = math.radians(0.01)
    obs, _ = env.reset()
    prev_enc = float(obs[0])
    seen = [obs]
    for k in range(1, 20):
        obs, _, _, _, info = env.step(np.array([0.6 * math.cos(k)], dtype=np.float32))
        t = info["t"]
        assert obs.dtype == np.float32 and obs.shape == (5,) and obs in env.observation_space
        enc = math.floor(info["theta"] / q + 0.5) * q
        w = 0.5 * math.pi
        expect = [enc, (enc - prev_enc) / 0.01, 0.5 * math.sin(math.pi * t),
                  w * math.cos(math.pi * t), -w * math.pi * math.sin(math.pi * t)]
        # float32 of the values (the velocity from float32-rounded angles: to 1e-4 rad/s)
        assert np.allclose(obs, np.array(expect, dtype=np.float32), rtol=1e-6, atol=1e-4)
        assert obs[0] == np.float32(enc)
        prev_enc = enc
        assert not any(np.shares_memory(obs, o) for o in seen)
        seen.append(obs)


# -- episodes -----------------------------------------------------------------------------------
@pytest.mark.parametrize("scenario, n", [(None, 1000),
                                         ({**SHORT, "sim": {"duration": 0.5, "dt_control": 0.02,
                                                            "x0": [0.5, 0.0]}}, 25)])
def test_an_episode_is_duration_over_dt_control_steps_truncated_at_the_end(scenario, n):
    env = gym.make("AAxis-v0", **({} if scenario is None else {"scenario": scenario}))
    # no torque: the self-locking gear holds the axis at x0 = 0.5 rad, inside the range
    ep = run_episode(env, lambda obs: np.zeros(1, dtype=np.float32), seed=1)
    assert all(i["theta"] == 0.5 for i in ep["info"])
    assert len(ep["reward"]) == n
    assert ep["end"][-1] == (False, True)
    assert all(e == (False, False) for e in ep["end"][:-1])
    assert ep["info"][-1]["t"] == pytest.approx(n * env.unwrapped.twin.dt_control)


def test_a_nan_action_terminates_the_episode_as_diverged():
    env = tg.AAxisEnv(SHORT)
    env.reset(seed=0)
    env.step(np.array([1.0], dtype=np.float32))
    obs, r, term, trunc, info = env.step(np.array([np.nan], dtype=np.float32))
    assert (term, trunc) == (True, False)
    assert info["status"] == "diverged" and "nan" in info["message"]
    assert r == pytest.approx(-env.error_bound * 49, rel=1e-12) and np.all(np.isfinite(obs))


@pytest.mark.parametrize("push, end", [(1.0, 1), (-1.0, 0)])
def test_leaving_the_joint_range_terminates_the_episode_at_the_bounds_cost(push, end):
    env = tg.AAxisEnv({**SHORT, "sim": {"duration": 5.0, "x0": [0.5, 0.0]}})
    assert env.range == pytest.approx(RANGE, abs=1e-15)
    # the largest |θ − x_d| inside the range: the sine's extremes against the far end
    assert env.error_bound == pytest.approx(0.5 - RANGE[0], abs=1e-12)
    ep = run_episode(env, lambda obs: np.array([push], dtype=np.float32))
    k = len(ep["reward"])
    last = ep["info"][-1]
    assert ep["end"][-1] == (True, False) and last["status"] == "left_range"
    assert not RANGE[0] < last["theta"] < RANGE[1] and "left the range" in last["message"]
    assert all(RANGE[0] < i["theta"] < RANGE[1] for i in ep["info"][:-1])
    # the bound for the last period and each of the 500 - k it did not run
    assert ep["reward"][-1] == pytest.approx(-env.error_bound * (500 - k + 1), rel=1e-12)
    for r, info in zip(ep["reward"][:-1], ep["info"][1:-1]):
        assert r == pytest.approx(-abs(info["theta"] - x_d(info["t"])), abs=1e-12)
    # staying the whole episode at the bound costs as much: leaving never pays
    assert sum(ep["reward"]) <= -env.error_bound * (500 - k + 1)
    assert k < 500
    with pytest.raises(RuntimeError, match="call reset"):         # the episode is over
        env.step(np.zeros(1, dtype=np.float32))
    env.reset()
    assert env.step(np.zeros(1, dtype=np.float32))[4]["status"] == "ok"


def test_an_end_stop_at_the_range_also_ends_the_episode():
    env = tg.AAxisEnv({**SHORT, "plant": {"joint_limit": True}})
    ep = run_episode(env, lambda obs: np.array([1.0], dtype=np.float32))
    assert ep["end"][-1] == (True, False) and ep["info"][-1]["status"] == "left_range"
    assert ep["info"][-1]["theta"] == pytest.approx(RANGE[1], abs=1e-12)   # on the stop


# -- the reward -----------------------------------------------------------------------------------
def test_the_reward_is_minus_the_true_tracking_error():
    ep = run_episode(tg.AAxisEnv(SHORT), pd)
    for r, info in zip(ep["reward"], ep["info"][1:]):
        assert r == pytest.approx(-abs(info["theta"] - x_d(info["t"])), abs=1e-12)


def test_the_chattering_weight_subtracts_the_applied_torque_change():
    actions = [act(v) for v in (10.0, -20.0, 80.0, 60.0, -5.0, -5.0)]
    plain, weighted = tg.AAxisEnv(SHORT), tg.AAxisEnv(SHORT, chattering_weight=0.1)
    plain.reset()
    weighted.reset()
    applied = [min(max(float(a[0]) * LIMIT, -LIMIT), LIMIT) for a in actions]   # 80, 60 -> 50
    for k, a in enumerate(actions):
        r0 = plain.step(a)[1]
        r1, info = weighted.step(a)[1::3]
        dtau = abs(applied[k] - applied[k - 1]) if k else 0.0   # none on the first period
        assert r1 == pytest.approx(r0 - 0.1 * dtau, abs=1e-12)
        assert info["tau_m"] == applied[k]


def test_the_chattering_penalty_sums_to_the_chattering_metric_times_the_duration():
    from twin.core.metrics import compute
    ep0 = run_episode(tg.AAxisEnv(SHORT), pd)
    env = tg.AAxisEnv(SHORT, chattering_weight=1.0)
    env.reset()
    r1 = [env.step(a)[1] for a in ep0["action"]]
    # SHORT has metrics.settle_time = 0: the metric is the total variation of τ_m per second
    metric = compute(simulate(SHORT, controller=Replay(ep0["action"])))["chattering"]
    assert sum(ep0["reward"]) - sum(r1) == pytest.approx(metric * 0.5, rel=1e-9)
    assert metric > 100.0      # Nm/s: the PD's start from rest is not smooth


# -- determinism and domain randomisation -----------------------------------------------------
def test_a_seeded_reset_is_deterministic():
    def episode(seed):
        env = gym.make("AAxis-v0", scenario=SHORT, plant_sampler=ROBUSTNESS)
        return run_episode(env, pd, seed=seed)

    a, b, c = episode(7), episode(7), episode(8)
    assert a["info"][0]["plant"] == b["info"][0]["plant"] != c["info"][0]["plant"]
    assert all(np.array_equal(x, y) for x, y in zip(a["obs"], b["obs"], strict=True))
    assert a["reward"] == b["reward"]
    assert not all(np.array_equal(x, y) for x, y in zip(a["obs"], c["obs"]))


def test_plant_options_change_the_true_plant_only_and_equal_simulate_with_those_overrides():
    over = {"mu": 0.11, "load_mass": 27.0, "J_s": 7.5}
    env = tg.AAxisEnv(SHORT)
    base = env.twin
    space = env.observation_space
    ep = run_episode(env, pd, options={"plant": over})
    tw = env.twin
    d0, d1 = base.plant.derived, tw.plant.derived
    assert (d1.mu, d1.load_mass) == (0.11, 27.0) and (d0.mu, d0.load_mass) == (0.15, 20.0)
    assert d1.J_g - d0.J_g == pytest.approx(7.5 - 6.60, abs=1e-9)    # J_g = J_g0 + J_s + J_c + J_f
    sc0, sc1 = base.scenario, tw.scenario
    assert (sc1.sim, sc1.reference, sc1.sensors, sc1.disturbance) == \
        (sc0.sim, sc0.reference, sc0.sensors, sc0.disturbance)
    assert env.observation_space == space
    assert ep["info"][0]["plant"] == over
    # the same actions (in Nm) through simulate() of the scenario file with those overrides
    r = simulate({**SHORT, "plant": over}, controller=Replay(ep["action"]))
    nsub = tw.n_sub
    assert np.array_equal([i["theta"] for i in ep["info"]], r.theta[::nsub])
    assert np.array_equal(np.array([o[0] for o in ep["obs"]]),
                          r.theta_meas[::nsub].astype(np.float32))
    r0 = simulate(SHORT, controller=Replay(ep["action"]))
    assert np.max(np.abs(r0.theta[::nsub] - r.theta[::nsub])) > 1e-4   # the plant mattered
    # a reset without options is the scenario's plant again; the same options, the same twin
    env.reset()
    assert env.twin is base
    env.reset(options={"plant": dict(over)})
    assert env.twin is tw


def test_bad_reset_options_are_value_errors_naming_the_key():
    env = tg.AAxisEnv(SHORT)
    with pytest.raises(ValueError, match=r"plant\.muu"):
        env.reset(options={"plant": {"muu": 0.1}})
    with pytest.raises(ValueError, match=r"plant\.mu: must be >= 0"):
        env.reset(options={"plant": {"mu": -0.1}})
    with pytest.raises(ValueError, match="'x0'"):
        env.reset(options={"x0": [0.0, 0.0]})


# -- the sampler ----------------------------------------------------------------------------------
def test_plant_sampler_draws_the_sweeps_random_plant_keys():
    s = tg.plant_sampler(ROBUSTNESS)
    assert set(s.dists) == {"mu", "load_mass", "J_s"} and s.ignored == ("controller.kind",)
    for i in (0, 1, 99, 12345):
        got = s.draw(i)["plant"]
        # docs/sweeps.md: draw i of a key is default_rng([seed, i, crc32(key)]), seed = 1
        for key, lo, hi in (("mu", 0.10, 0.20), ("load_mass", 10.0, 30.0), ("J_s", 5.28, 7.92)):
            rng = np.random.default_rng([1, i, zlib.crc32(f"plant.{key}".encode())])
            assert got[key] == rng.uniform(lo, hi)
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    assert s(rng_a) == s(rng_b) == tg.sample_plant_options(ROBUSTNESS, np.random.default_rng(3))
    assert s(rng_a) != s(np.random.default_rng(4))


def test_a_sampler_from_a_dict_draws_as_the_file():
    d = {"seed": 1, "vary": {"plant.mu": {"dist": "uniform", "low": 0.10, "high": 0.20},
                             "plant.J_s": {"dist": "uniform", "low": 5.28, "high": 7.92},
                             "sim.duration": [1.0]}}
    s = tg.plant_sampler(d)
    f = tg.plant_sampler(ROBUSTNESS)
    assert s.ignored == ("sim.duration",)
    for i in range(5):
        assert s.draw(i)["plant"] == {k: f.draw(i)["plant"][k] for k in ("mu", "J_s")}
    with pytest.raises(ValueError, match=r'vary\."plant\.muu"'):
        tg.plant_sampler({"vary": {"plant.muu": {"dist": "uniform", "low": 0, "high": 1}}})
    with pytest.raises(ValueError, match="low > high"):
        tg.plant_sampler({"vary": {"plant.mu": {"dist": "uniform", "low": 1, "high": 0}}})
    with pytest.raises(ValueError, match="no random plant"):
        tg.plant_sampler({"vary": {"sim.duration": [1.0]}})


def test_an_env_with_a_sampler_draws_its_plant_from_the_seeded_np_random():
    env = tg.AAxisEnv(SHORT, plant_sampler=ROBUSTNESS)
    _, info = env.reset(seed=11)
    expect = tg.plant_sampler(ROBUSTNESS)(np.random.default_rng(11))["plant"]
    assert info["plant"] == expect
    assert env.twin.plant.derived.mu == expect["mu"]
    assert env.twin.plant.derived.load_mass == expect["load_mass"]
    _, info = env.reset(options={"plant": {"mu": 0.2}})      # explicit options win
    assert info["plant"] == {"mu": 0.2} and env.twin.plant.derived.load_mass == 20.0


# -- vector envs and the package ------------------------------------------------------------------
@pytest.mark.parametrize("mode, kw", [("sync", {}), ("async", {"context": "spawn"})])
def test_make_vec_runs_the_envs_side_by_side(mode, kw):
    single = run_episode(tg.AAxisEnv(SHORT), lambda o: np.array([-0.4], dtype=np.float32))
    v = gym.make_vec("AAxis-v0", num_envs=2, vectorization_mode=mode, vector_kwargs=kw,
                     scenario=SHORT)
    try:
        obs, _ = v.reset(seed=[1, 2])
        assert obs.shape == (2, 5) and obs.dtype == np.float32
        for k in range(50):
            obs, r, term, trunc, info = v.step(np.full((2, 1), -0.4, dtype=np.float32))
            assert np.array_equal(obs[0], single["obs"][k + 1]) and np.array_equal(obs[1], obs[0])
            assert r.tolist() == [single["reward"][k]] * 2
        assert trunc.tolist() == [True, True] and term.tolist() == [False, False]
    finally:
        v.close()


def test_import_twin_does_not_import_gymnasium():
    code = ("import sys, twin; twin.Twin; twin.simulate; "
            "assert 'gymnasium' not in sys.modules, 'gymnasium imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_env_and_its_sampler_import_no_study():
    code = ("import sys, twin.faces.gym as g; g.plant_sampler(%r); "
            "print(sorted(m for m in sys.modules if m.startswith('twin.studies')))" % ROBUSTNESS)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_default_scenario_names_the_papers_sine_file():
    p = tg.default_scenario()
    assert p.is_file() and load_scenario(p).name == "sine_tsmc_sat"


# -- actions the environment refuses ----------------------------------------------------------------
@pytest.mark.parametrize("action, what", [
    (np.zeros((1, 1), dtype=np.float32), r"shape \(1,\).*got shape \(1, 1\)"),
    (np.zeros(2, dtype=np.float32), r"got shape \(2,\)"),
    (True, "dtype bool"), (np.array([True]), "dtype bool"),
    (0.5 + 1j, "dtype complex"), (np.array([0.5 + 0j]), "dtype complex"),
    ("0.5", "dtype <U3"), ([[0.5]], r"got shape \(1, 1\)")])
def test_an_action_of_another_shape_or_a_non_real_dtype_is_a_value_error(action, what):
    env = tg.AAxisEnv(SHORT)
    env.reset()
    with pytest.raises(ValueError, match=what):
        env.step(action)
    assert env.twin.time == 0.0                     # nothing was stepped
    # what is accepted: the Box's own, a plain number, an integer array, a list
    for a in (np.array([0.5], dtype=np.float32), 0.5, np.array([0]), [0.25],
              np.float64(0.5)):
        assert env.step(a)[4]["tau_m"] == float(np.asarray(a).reshape(-1)[0]) * LIMIT


# -- errors across processes ----------------------------------------------------------------------
def test_a_scenario_error_pickles_whole():
    import pickle
    from twin.errors import PlantError, ScenarioError
    e = ScenarioError("plant.mu", "must be >= 0, got -1", "sweep.toml")
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is ScenarioError and str(back) == str(e) == "sweep.toml: plant.mu: must be >= 0, got -1"
    assert (back.where, back.why, back.file) == ("plant.mu", "must be >= 0, got -1", "sweep.toml")
    # re-raised from an instance, as gymnasium's AsyncVectorEnv does: type(e)(e)
    again = ScenarioError(back)
    assert (again.where, again.why, again.file, str(again)) == (e.where, e.why, e.file, str(e))
    p = pickle.loads(pickle.dumps(PlantError("plant.mu, plant.J_m", "not usable")))
    assert (p.key, p.why, str(p)) == ("plant.mu, plant.J_m", "not usable", "not usable")


BAD_SAMPLER = {"seed": 0, "vary": {"plant.mu": {"dist": "uniform", "low": -2.0, "high": -1.0}}}


@pytest.mark.parametrize("mode, kw", [("sync", {}), ("async", {}), ("async", {"context": "spawn"})])
def test_a_samplers_bad_value_in_a_vector_env_surfaces_its_message(mode, kw):
    from twin.errors import ScenarioError
    v = gym.make_vec("AAxis-v0", num_envs=2, vectorization_mode=mode, vector_kwargs=kw,
                     scenario=SHORT, plant_sampler=BAD_SAMPLER)
    try:
        with pytest.raises(ScenarioError, match=r"reset\(options\): plant\.mu: must be >= 0") as e:
            v.reset(seed=1)
        assert e.value.where == "plant.mu" and e.value.file == "reset(options)"
    finally:
        v.close()
