"""a-axis identify and a-axis excite: parameters recovered from logs made by the independent
oracle (tests/oracle.py, not the twin), quantised to the encoder step and noisy; honest
intervals; unexcited parameters flagged; a closed-loop log; bad logs are exit 2."""

from __future__ import annotations

import json
import math
import tomllib

import numpy as np
import pytest

from twin import cli
from twin.studies.excite import design
from twin.core.runner import simulate
from twin.core.scenario import from_dict, load_scenario

try:
    from tests import oracle
    from tests.conftest import D, G, I_B, JOINT_RANGE_DEG, TORQUE_LIMIT
except ImportError:                    # pragma: no cover
    import oracle
    from conftest import D, G, I_B, JOINT_RANGE_DEG, TORQUE_LIMIT

Q = math.radians(1e-4)         # rad, the encoder step (RCN228: 0.0001°)
NOISE = 1e-5                   # rad, measurement noise (one standard deviation)
# the oracle takes the gear-side inertia J_g = J_g0 + J_s + J_c + J_f (Table 4 values of the others)
J_G_REST = 0.07908 + 0.525368 + 0.189
TRUTH = {"mu": 0.13, "J_s": 7.5, "load_mass": 23.0, "viscous": 4.0}
TOL = {"mu": 0.02, "J_s": 0.05, "load_mass": 0.03, "viscous": 0.10}


def oracle_theta(schedule, t, truth, x0=(0.0, 0.0)):
    th, _, modes = oracle.exact_solution(schedule, t, x0, mu=truth["mu"],
                                         J_g=truth["J_s"] + J_G_REST,
                                         load_mass=truth["load_mass"], viscous=truth["viscous"])
    return th, modes


def measured(theta, seed=1):
    rng = np.random.default_rng(seed)
    return np.round((theta + rng.normal(0.0, NOISE, len(theta))) / Q) * Q


def write_log(path, t, tau, theta, theta_dot=None):
    cols = [t, tau, theta] + ([theta_dot] if theta_dot is not None else [])
    head = "t,tau_m,theta" + (",theta_dot" if theta_dot is not None else "")
    lines = [head] + [",".join(repr(float(v)) for v in row) for row in zip(*cols)]
    path.write_text("\n".join(lines) + "\n")
    return path


def run_identify(tmp_path, log, *extra):
    out = tmp_path / "out"
    code = cli.main(["identify", str(log), "--out", str(out), *extra])
    assert code == 0
    return json.loads((out / "identify.json").read_text()), out


@pytest.fixture(scope="module")
def experiment():
    """The excite experiment of 6 s (its schedule is the input of the oracle logs)."""
    return design(6.0)


def schedule_on(experiment, dt):
    """The experiment's torque schedule with its times on a log grid of period dt."""
    return [(round(t / dt) * dt, v) for t, v in experiment["controller"]["torque"]]


def check_recovered(got, truth=TRUTH):
    """Each value within its tolerance and its 95 % interval holding the truth. The intervals
    are statistical: over noise seeds the truth falls outside one now and then (measured on
    these logs: 1 in 24, 1 in 36, 5 in 56 values, docs/identify.md); the seeds are fixed."""
    for name, v in truth.items():
        p = got["params"][name]
        assert p["identifiable"], name
        assert abs(p["value"] - v) <= TOL[name] * v, (name, p["value"], v)
        lo, hi = p["ci95"]
        assert lo <= v <= hi, (name, lo, v, hi)


def test_identify_recovers_the_parameters_of_an_independent_integration(tmp_path, experiment):
    dt = 0.005                                          # a 200 Hz log
    sched = schedule_on(experiment, dt)
    t = np.arange(round(6.0 / dt) + 1) * dt
    th, modes = oracle_theta(sched, t, TRUTH)
    assert {"fwd", "back", "stuck"} <= set(modes)
    log = write_log(tmp_path / "log.csv", t + 100.0, oracle.torque_at(sched, t + 1e-12),
                    measured(th, seed=2))               # time need not start at 0
    got, out = run_identify(tmp_path, log)
    check_recovered(got)
    assert got["n_samples"] == len(t)
    # the residual is the noise (plus the encoder step), not model error
    assert got["rms_residual_rad"] < 1.3 * math.hypot(NOISE, Q / math.sqrt(12))
    # plant.toml is a [plant] table a scenario accepts, holding the fitted values
    plant = tomllib.loads((out / "plant.toml").read_text())["plant"]
    sc = from_dict({"name": "calibrated", "plant": plant})
    assert sc.plant.mu == pytest.approx(got["params"]["mu"]["value"])
    assert (out / "fit.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "95 % interval" in (out / "report.md").read_text()


def test_a_1_khz_log_is_recovered_through_its_coarse_start(tmp_path, experiment):
    # at 1 kHz the fit first runs on a 5 ms copy of the log (mean torque per 5 ms), then at
    # the full rate from there: the result is that of the full-rate log
    dt = 0.001
    sched = schedule_on(experiment, dt)
    t = np.arange(round(4.0 / dt) + 1) * dt
    th, _ = oracle_theta(sched, t, TRUTH)
    log = write_log(tmp_path / "log.csv", t, oracle.torque_at(sched, t + 1e-12),
                    measured(th, seed=1))
    got, _ = run_identify(tmp_path, log)
    check_recovered(got)
    assert got["dt_control_s"] == pytest.approx(dt)


def test_a_log_with_dropped_samples_and_a_logged_speed_is_fitted_on_its_common_grid(
        tmp_path, experiment):
    dt = 0.005
    sched = schedule_on(experiment, dt)
    t_all = np.arange(round(6.0 / dt) + 1) * dt
    keep = np.ones(len(t_all), bool)
    keep[np.random.default_rng(3).choice(np.arange(1, len(t_all) - 1), 120, replace=False)] = False
    t = t_all[keep]
    # the torque of a row is held until the next row: a dropped row keeps the previous torque
    tau = oracle.torque_at(sched, t + 1e-12)
    th, w, _ = oracle.exact_solution(list(zip(t.tolist(), tau.tolist())), t, (0.0, 0.0),
                                     mu=TRUTH["mu"], J_g=TRUTH["J_s"] + J_G_REST,
                                     load_mass=TRUTH["load_mass"], viscous=TRUTH["viscous"])
    log = write_log(tmp_path / "log.csv", t, tau, measured(th, seed=4), w)
    got, _ = run_identify(tmp_path, log)
    check_recovered(got)
    assert got["uniform_log"] is False


def test_a_jittered_log_is_resampled_and_still_close(tmp_path, experiment):
    # time stamps 4–6 ms apart: no common grid; the torque is resampled onto a grid of a tenth
    # of the median period (a change inside a period is averaged over it: an O(dt) error)
    rng = np.random.default_rng(5)
    t = np.cumsum(np.r_[0.0, rng.uniform(0.004, 0.006, 599)])
    tau = oracle.torque_at(experiment["controller"]["torque"], t + 1e-12)
    th, _ = oracle_theta(list(zip(t.tolist(), tau.tolist())), t, TRUTH)
    log = write_log(tmp_path / "log.csv", t, tau, measured(th, seed=6))
    base = tmp_path / "base.toml"   # the parameters not fitted come from --base
    base.write_text('name = "b"\n[plant]\nJ_s = 7.5\nviscous = 4.0\n')
    got, out = run_identify(tmp_path, log, "--fit", "mu,load_mass", "--base", str(base))
    assert got["dt_control_s"] < 0.0006
    plant = tomllib.loads((out / "plant.toml").read_text())["plant"]
    assert plant["J_s"] == 7.5 and plant["viscous"] == 4.0     # kept from --base
    for name in ("mu", "load_mass"):
        assert got["params"][name]["value"] == pytest.approx(TRUTH[name], rel=0.05), name


def test_windows_start_at_rest_exactly_where_the_axis_is_at_rest(experiment):
    from twin.studies.identify import make_windows, noise_level
    from twin.studies.identify_log import Log, control_grid
    dt = 0.005
    sched = schedule_on(experiment, dt)
    t = np.arange(round(6.0 / dt) + 1) * dt
    th, w, _ = oracle.exact_solution(sched, t, (0.0, 0.0), mu=TRUTH["mu"],
                                     J_g=TRUTH["J_s"] + J_G_REST,
                                     load_mass=TRUTH["load_mass"], viscous=TRUTH["viscous"])
    log = Log(t, oracle.torque_at(sched, t + 1e-12), measured(th), None, 0.0, "log")
    grid = control_grid(log)
    wins = make_windows(log, grid, 0.25, noise_level(log.theta))   # 24 windows
    starts = [round(win.g0 * grid.dt / dt) for win in wins]
    truth_rest = [w[i] == 0.0 for i in starts]
    assert [win.rest for win in wins] == truth_rest
    assert 3 <= sum(truth_rest) <= len(wins) - 3                   # both kinds occur
    for win, i in zip(wins, starts):
        if not win.rest:    # the start speed estimate (refined by the fit later)
            assert win.omega0 == pytest.approx(w[i], abs=5e-3)   # rad/s


def test_a_log_without_acceleration_flags_j_s_not_identifiable(tmp_path):
    # self-locked holds only: torques inside the band, the axis never moves
    dt = 0.01
    sched = [(0.0, 0.0), (1.0, -1.0), (2.0, 0.5), (3.0, -0.5)]
    t = np.arange(401) * dt
    th, modes = oracle_theta(sched, t, TRUTH, x0=(0.3, 0.0))
    assert set(modes) == {"stuck"}
    log = write_log(tmp_path / "log.csv", t, oracle.torque_at(sched, t + 1e-12), measured(th))
    got, out = run_identify(tmp_path, log, "--fit", "J_s,mu")
    for name in ("J_s", "mu"):
        p = got["params"][name]
        assert p["identifiable"] is False and p["value"] is None and p["ci95"] is None
    # nothing is claimed in plant.toml for them
    assert tomllib.loads((out / "plant.toml").read_text()).get("plant", {}) == {}


def test_a_constant_speed_log_identifies_mu_but_flags_j_s(tmp_path):
    # the torque of each row balances the load at the row's mid-angle (oracle's own mesh
    # coefficients): the axis is lowered by the load at a constant 0.25 rad/s (back-driven),
    # so μ shows in the balance but nothing accelerates the inertia
    dt, w0, th0 = 0.01, 0.25, -0.6
    t = np.arange(401) * dt
    _, c2, _ = oracle.mesh_coefficients(mu=TRUTH["mu"])
    mgd = TRUTH["load_mass"] * G * D
    mid = th0 + w0 * (t + dt / 2)
    tau = -c2 * (mgd * np.cos(mid) - TRUTH["viscous"] * w0) / I_B       # τ_m = τ_b / i_b
    th, w, modes = oracle.exact_solution(list(zip(t.tolist(), tau.tolist())), t, (th0, w0),
                                         mu=TRUTH["mu"], J_g=TRUTH["J_s"] + J_G_REST,
                                         load_mass=TRUTH["load_mass"], viscous=TRUTH["viscous"])
    assert set(modes) == {"back"} and np.ptp(w) < 1e-3
    log = write_log(tmp_path / "log.csv", t, tau, measured(th, seed=8))
    base = tmp_path / "base.toml"
    base.write_text('name = "b"\n[plant]\nload_mass = 23.0\nviscous = 4.0\n')
    got, _ = run_identify(tmp_path, log, "--fit", "J_s,mu", "--base", str(base))
    assert got["params"]["J_s"]["identifiable"] is False
    mu = got["params"]["mu"]
    assert mu["identifiable"] and abs(mu["value"] - TRUTH["mu"]) <= TOL["mu"] * TRUTH["mu"]
    assert mu["ci95"][0] <= TRUTH["mu"] <= mu["ci95"][1]


def test_a_closed_loop_log_is_fitted_as_well_as_an_open_loop_one(tmp_path):
    # TSMC-sat tracking the paper's sine on a perturbed plant (this log comes from the twin)
    sc = load_scenario("scenarios/paper/sine_tsmc_sat.toml")
    raw = sc.to_dict()
    raw["sim"]["duration"] = 6.0
    raw["metrics"]["settle_time"] = 0.0
    raw.pop("expect", None)
    raw["plant"] = dict(TRUTH)
    r = simulate(from_dict(raw))
    assert r.status == "ok"
    n = r.scenario.sim.n_sub
    t, tau, th = r.t[::n], r.tau_m[::n], r.theta[::n]
    assert {1, 2} <= set(np.unique(r.mode).tolist())      # both mesh modes
    log = write_log(tmp_path / "log.csv", t, tau, measured(th, seed=3))
    got, out = run_identify(tmp_path, log)
    check_recovered(got)
    assert got["rms_residual_rad"] < 1.3 * math.hypot(NOISE, Q / math.sqrt(12))
    assert "note" not in (out / "report.md").read_text()


def test_a_log_the_model_cannot_explain_is_said_so(tmp_path, capsys):
    # a torque offset the twin does not know: 2 Nm more than logged, on a fast sweep
    dt = 0.005
    sched = [(0.0, 30.0), (0.3, -30.0), (0.9, 30.0), (1.2, 0.0)]
    t = np.arange(round(2.0 / dt) + 1) * dt
    th, _ = oracle_theta([(a, v + 2.0) for a, v in sched], t, TRUTH, x0=(-0.5, 0.0))
    log = write_log(tmp_path / "log.csv", t, oracle.torque_at(sched, t + 1e-12), measured(th))
    out = tmp_path / "out"
    base = tmp_path / "base.toml"
    base.write_text('name = "b"\n[plant]\nJ_s = 7.5\nviscous = 4.0\n')
    assert cli.main(["identify", str(log), "--fit", "mu", "--base", str(base),
                     "--out", str(out)]) == 0
    assert "note: the rms residual is" in capsys.readouterr().out
    assert "**note**" in (out / "report.md").read_text()


def test_excite_writes_an_experiment_inside_the_range_that_visits_every_regime(tmp_path):
    out = tmp_path / "excite.toml"
    assert cli.main(["excite", "--duration", "6", "--out", str(out)]) == 0
    sc = load_scenario(out)
    assert sc.controller.kind == "open_loop"
    sched = sc.controller.params["torque"]
    assert max(abs(v) for _, v in sched) <= TORQUE_LIMIT
    r = simulate(sc)
    lo, hi = (math.radians(x) for x in JOINT_RANGE_DEG)
    assert r.status == "ok" and lo < r.theta.min() and r.theta.max() < hi
    moving = r.theta_dot != 0.0
    assert set(np.sign(np.cos(r.theta[moving])).tolist()) == {-1.0, 1.0}   # both load signs
    assert set(np.unique(r.mode).tolist()) == {0, 1, 2}          # stuck, fwd, back
    speed = np.abs(r.theta_dot[moving])
    assert speed.max() > 2.0 and np.mean(speed < 0.5) > 0.1       # fast and slow motion
    stuck = r.mode == 0
    assert np.any(stuck & (r.tau_m == 0.0)) and np.any(stuck & (r.tau_m != 0.0))


BAD = {
    "missing column": ("t,theta\n0,0\n0.01,0\n", "tau_m"),
    "nan": ("t,tau_m,theta\n0,0,0\n0.01,nan,0\n0.02,0,0\n", "not finite"),
    "not a number": ("t,tau_m,theta\n0,0,0\n0.01,x,0\n", "not a number"),
    "time not increasing": ("t,tau_m,theta\n0,0,0\n0.02,0,0\n0.01,0,0\n", "time does not increase"),
    "too few rows": ("t,tau_m,theta\n0,0,0\n0.01,0,0\n0.02,0,0\n", "too few"),
    "empty": ("", "empty"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_log_is_exit_2_with_one_line_naming_the_problem(tmp_path, capsys, case):
    text, words = BAD[case]
    log = tmp_path / "log.csv"
    log.write_text(text)
    code = cli.main(["identify", str(log), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("error: ") and words in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("fit, words", [("mu,friction", "unknown parameter 'friction'"),
                                        ("mu,mu", "twice")])
def test_an_unknown_or_repeated_parameter_is_exit_2(tmp_path, capsys, fit, words):
    log = write_log(tmp_path / "log.csv", np.arange(50) * 0.01, np.zeros(50), np.zeros(50))
    assert cli.main(["identify", str(log), "--fit", fit, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err


@pytest.mark.parametrize("args, words", [(["--base", "nope.toml"], "not found"),
                                         (["--window", "0"], "--window")])
def test_a_bad_base_or_window_is_exit_2(tmp_path, capsys, args, words):
    log = write_log(tmp_path / "log.csv", np.arange(50) * 0.01, np.zeros(50), np.zeros(50))
    assert cli.main(["identify", str(log), *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err


def test_excite_rejects_a_duration_too_short(tmp_path, capsys):
    assert cli.main(["excite", "--duration", "0.5", "--out", str(tmp_path / "e.toml")]) == 2
    assert "--duration" in capsys.readouterr().err


def test_the_sandwich_covariance_matches_the_true_one_of_a_regression_with_ar1_noise():
    # y = X β + e with AR(1) errors (ρ = 0.8) in 8 independent blocks (the windows), each with
    # an offset of its own (the nuisance column): the true covariance of β̂ is
    # (X̃ᵀX̃)⁻¹ X̃ᵀ Σ X̃ (X̃ᵀX̃)⁻¹ (X̃ the regressors less their block means, Σ the AR(1) one),
    # about 9× the white-noise formula's; the sandwich's mean over draws is within 15 % (a
    # kernel estimate of a persistent series is biased low, and more so from residuals)
    from scipy.signal import lfilter
    from twin.studies.identify_cov import covariance, sandwich
    rng = np.random.default_rng(0)
    nb, T, rho, P = 6, 1000, 0.8, 2
    n = nb * T
    t = np.arange(n) / n
    X = np.column_stack([np.sin(7 * t), t ** 2])
    J = np.zeros((n, P + nb))
    J[:, :P] = X
    blocks = []
    for b in range(nb):
        rows = slice(b * T, (b + 1) * T)
        J[rows, P + b] = 1.0
        blocks.append((rows, [P + b]))
    lag = np.abs(np.subtract.outer(np.arange(T), np.arange(T)))
    sigma_block = rho ** lag / (1 - rho ** 2)
    Xt = X.copy()
    for rows, _ in blocks:
        Xt[rows] -= Xt[rows].mean(axis=0)
    Binv = np.linalg.inv(Xt.T @ Xt)
    meat = sum(Xt[rows].T @ sigma_block @ Xt[rows] for rows, _ in blocks)
    true = Binv @ meat @ Binv
    est, white = np.zeros((P, P)), np.zeros((P, P))
    draws = 40
    for _ in range(draws):
        e = np.concatenate([lfilter([1.0], [1.0, -rho], rng.normal(size=T + 100))[100:]
                            for _ in range(nb)])
        coef, *_ = np.linalg.lstsq(J, e, rcond=None)
        r = e - J @ coef
        est += sandwich(J, r, P, blocks) / draws
        white += (covariance(J) * (r @ r) / (n - J.shape[1]))[:P, :P] / draws
    ratio = np.diag(est) / np.diag(true)
    assert np.all((0.8 < ratio) & (ratio < 1.1)), ratio
    assert np.all(np.diag(true) / np.diag(white) > 5)       # what the Jacobian alone says


def test_the_quantisation_model_matches_rounding_over_the_encoders_zero():
    # Var over the encoder's zero u of Σ a_i e_i, e_i = Q round((θ_i + u)/Q) − u − θ_i, by
    # direct rounding against the model's Fourier series (rows at rest share θ, others not)
    from twin.studies.identify_cov import Quantiser
    rng = np.random.default_rng(1)
    Qs = 1e-3
    theta = np.r_[np.full(30, 0.01234), np.cumsum(rng.uniform(0, 3e-4, 200)), np.full(20, 0.2)]
    a = rng.normal(size=(len(theta), 2))
    u = (np.arange(4000) + 0.5) / 4000 * Qs
    e = np.round((theta[None, :] + u[:, None]) / Qs) * Qs - u[:, None] - theta[None, :]
    s = e @ a
    mc = s.T @ s / len(u)
    model = Quantiser(Qs, 0.0, theta, 1.0).meat(a)
    assert np.allclose(model, mc, rtol=0.03, atol=0.03 * np.abs(mc).max())
    # with white noise of a step before quantising, the errors are white: (σ_n² + Q²/12)·aᵀa
    dith = Quantiser(Qs, Qs, theta, 1.0).meat(a)
    assert np.allclose(dith, (Qs ** 2 + Qs ** 2 / 12) * a.T @ a, rtol=1e-9)


def test_a_run_of_one_reading_counts_as_one_observation():
    # the fit's weights on a quantised θ: rows of a run of L equal readings share one error
    # (no noise), so each weighs 1/L; with 1e-5 rad of noise the quantiser is dithered and
    # all weigh 1; in between by the correlation ρ of two errors at one angle, here checked
    # against rounding with noise over encoder zeros
    import itertools
    from twin.studies.identify_cov import Quantiser, reading_weights
    rng = np.random.default_rng(2)
    true = np.r_[np.full(30, 0.01), 0.01 + np.cumsum(rng.uniform(0, 3 * Q, 200)),
                 np.full(20, 0.02)]
    meas = np.round(true / Q) * Q
    w = reading_weights(meas, 0.0)
    runs = [len(list(g)) for _, g in itertools.groupby(meas.tolist())]
    assert w == pytest.approx(np.repeat([1.0 / L for L in runs], runs), rel=1e-9)
    assert runs[0] >= 30 and runs[-1] >= 20 and max(runs[1:-1]) < 20
    noisy = np.round((true + rng.normal(0.0, NOISE, len(true))) / Q) * Q
    assert reading_weights(noisy, NOISE) is None
    assert reading_weights(true, 0.0) is None               # not quantised
    sn = 0.15 * Q                                             # partly dithered
    u = rng.uniform(0, Q, 200_000)
    e1, e2 = (np.round((u + rng.normal(0, sn, len(u))) / Q) * Q - u for _ in range(2))
    rho = np.mean(e1 * e2) / np.mean(e1 * e1)
    assert Quantiser(Q, sn, np.zeros(0), 1.0).shared() == pytest.approx(rho, abs=0.01)
    w = reading_weights(meas, math.sqrt(sn ** 2 + Q ** 2 / 12))
    assert w[0] == pytest.approx(1 / (1 + (runs[0] - 1) * rho), rel=0.03)


def test_the_kernel_estimate_of_quantisation_errors_is_what_rounding_gives_on_average():
    # what the HAC reads on average over the encoder's zero (its bandwidth and runs fixed),
    # by direct rounding, against the model's closed form (Quantiser.expected_hac), also
    # with the fit's row factors; and it is not the variance (the HAC guard compares with it)
    from twin.studies.identify_cov import Quantiser, long_run_variance, rest_runs
    rng = np.random.default_rng(3)
    Qs = 1e-3
    theta = np.r_[np.full(30, 0.01234), 0.01234 + np.cumsum(rng.uniform(0, 3e-4, 200)),
                  np.full(20, 0.2), 0.2 + np.cumsum(rng.uniform(0, 1e-4, 60))]
    a = rng.normal(size=(len(theta), 2))
    scale = rng.uniform(0.2, 1.0, len(theta))
    labels = rest_runs(theta)
    u = (np.arange(4000) + 0.5) / 4000 * Qs
    e = np.round((theta[None, :] + u[:, None]) / Qs) * Qs - u[:, None] - theta[None, :]
    for S, sc in ((1.0, None), (4.5, None), (6.0, scale)):
        aa = a if sc is None else a * sc[:, None]
        mc = sum(long_run_variance(aa * ei[:, None], S, labels) for ei in e) / len(u)
        model = Quantiser(Qs, 0.0, theta, 1.0, sc).expected_hac(a, slice(None), labels, S)
        assert np.allclose(model, mc, rtol=0.03, atol=0.03 * np.abs(mc).max()), (S, model, mc)
    var = Quantiser(Qs, 0.0, theta, 1.0).meat(a)
    hac = Quantiser(Qs, 0.0, theta, 1.0).expected_hac(a, slice(None), labels, 4.5)
    assert not np.allclose(var, hac, rtol=0.1)


def test_a_1_khz_quantised_log_has_a_mu_interval_that_holds_the_truth(tmp_path, experiment):
    # 3.5 s of the excite experiment at 1 kHz, quantisation alone, μ and J_s fitted (the
    # rest from --base): with the encoder's zero at 0.97 of a step the fit that counted every
    # row of a hold had μ 1.2e-5 high, 1.3 half-widths outside its interval (zeros from 0.93
    # to 1 of a step: 1.1–1.3), its intervals taken at stop angles the fit had pulled a
    # fraction of a step towards their readings; counting a run of one reading once, μ is
    # within 1e-6 and well inside (docs/identify.md, "At 1 kHz")
    truth = {"mu": 0.12, "J_s": 7.5, "load_mass": 23.0, "viscous": 2.0}
    dt = 0.001
    sched = schedule_on(experiment, dt)
    t = np.arange(round(3.5 / dt) + 1) * dt
    th, _ = oracle_theta(sched, t, truth)
    u = 0.97 * Q
    log = write_log(tmp_path / "log.csv", t, oracle.torque_at(sched, t + 1e-12),
                    np.round((th + u) / Q) * Q - u)
    base = tmp_path / "base.toml"
    base.write_text('name = "b"\n[plant]\nload_mass = 23.0\nviscous = 2.0\n')
    got, _ = run_identify(tmp_path, log, "--fit", "mu,J_s", "--base", str(base))
    for name in ("mu", "J_s"):
        p = got["params"][name]
        lo, hi = p["ci95"]
        assert lo <= truth[name] <= hi, (name, lo, truth[name], hi)
        assert abs(p["value"] - truth[name]) <= 0.5 * (hi - lo) / 2, name
    assert abs(got["params"]["mu"]["value"] - truth["mu"]) < 3e-6 * truth["mu"]


def test_a_pure_quantisation_log_has_intervals_that_hold_the_truth(tmp_path, experiment):
    # no noise at all: the encoder's error is constant while the axis rests and a sawtooth of
    # its angle otherwise; the Jacobian-alone intervals miss (2 of 4 here), these hold
    dt = 0.005
    sched = schedule_on(experiment, dt)
    t = np.arange(round(6.0 / dt) + 1) * dt
    th, _ = oracle_theta(sched, t, TRUTH)
    log = write_log(tmp_path / "log.csv", t, oracle.torque_at(sched, t + 1e-12),
                    np.round(th / Q) * Q)
    got, _ = run_identify(tmp_path, log)
    check_recovered(got)
    assert got["encoder_step_rad"] == pytest.approx(Q, rel=1e-6)


def test_fitting_the_belt_on_a_rigid_base_is_exit_2(tmp_path, capsys):
    log = write_log(tmp_path / "log.csv", np.arange(50) * 0.01, np.zeros(50), np.zeros(50))
    assert cli.main(["identify", str(log), "--fit", "mu,belt_stiffness",
                     "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "belt_stiffness needs a compliant plant" in err
