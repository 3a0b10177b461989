"""Metrics (docs/formats.md, "Run outputs"): against hand-built signals and against an independent
numpy computation from a run's timeseries.csv; the [expect] checks."""
from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest

from twin.outputs.files import timeseries_csv
from twin.core import metrics
from twin.core.metrics import METRIC_NAMES, check_expect, compute
from twin.core.result import Result
from twin.core.runner import simulate
from twin.core.scenario import from_dict

CONTRACT_KEYS = ("status", "max_abs_error", "rms_error", "max_abs_speed_error",
                 "rms_speed_error", "chattering", "max_abs_torque", "wall_time_s",
                 "real_time_factor")


def fake_result(t, theta, tau, *, theta_ref=None, theta_dot=None, ref_dot=None, settle=0.0,
                status="ok", reference=None, wall=0.5) -> Result:
    n = len(t)
    raw = {"name": "fake", "sim": {"duration": float(t[-1]), "dt_physics": float(t[1] - t[0]),
                                   "dt_control": float(t[1] - t[0])},
           "metrics": {"settle_time": settle}}
    if reference:
        raw["reference"] = reference
    z = np.zeros(n)
    return Result(scenario=from_dict(raw), t=np.asarray(t, float), theta=np.asarray(theta, float),
                  theta_dot=z if theta_dot is None else np.asarray(theta_dot, float),
                  theta_ref=z if theta_ref is None else np.asarray(theta_ref, float),
                  theta_ref_dot=z if ref_dot is None else np.asarray(ref_dot, float),
                  theta_meas=np.asarray(theta, float), tau_m=np.asarray(tau, float),
                  mode=np.ones(n, dtype=np.int8), tau_load=z, p_loss=z, t_control=t,
                  status=status, wall_time_s=wall)


def test_metrics_have_every_contract_key():
    t = np.arange(101) * 0.01
    met = compute(fake_result(t, np.zeros(101), np.zeros(101)))
    assert set(CONTRACT_KEYS) <= set(met)
    assert set(METRIC_NAMES) <= set(met)


def test_constant_torque_has_zero_chattering():
    t = np.arange(101) * 0.01
    assert compute(fake_result(t, np.zeros(101), np.full(101, 7.0)))["chattering"] == 0.0


def test_square_wave_at_control_rate_chatters_200_nm_per_s():
    # ±1 Nm switching every 0.01 s: each switch is a variation of 2 Nm, 100 per second
    t = np.arange(1001) * 0.001
    tau = np.where((np.floor(t / 0.01 + 1e-9).astype(int) % 2) == 0, 1.0, -1.0)
    assert compute(fake_result(t, np.zeros_like(t), tau))["chattering"] == pytest.approx(200.0,
                                                                                          rel=1e-2)


def test_errors_are_measured_only_after_settle_time():
    t = np.arange(201) * 0.01            # 0 … 2 s
    theta = np.where(t < 1.0, 5.0, 0.001 * np.sin(10 * t))
    met = compute(fake_result(t, theta, np.zeros_like(t), settle=1.0))
    w = t >= 1.0
    assert met["max_abs_error"] == pytest.approx(np.max(np.abs(theta[w])), rel=1e-12)
    assert met["rms_error"] == pytest.approx(np.sqrt(np.mean(theta[w] ** 2)), rel=1e-12)
    assert met["max_abs_error"] < 1e-3


def test_error_sign_is_theta_minus_reference():
    t = np.arange(11) * 0.1
    met = compute(fake_result(t, np.full(11, 0.2), np.zeros(11), theta_ref=np.full(11, 0.5)))
    assert met["final_error"] == pytest.approx(-0.3)


def test_max_abs_torque_is_over_the_whole_run():
    t = np.arange(101) * 0.01
    tau = np.zeros(101)
    tau[3] = -42.0                       # before the window, still the largest torque
    met = compute(fake_result(t, np.zeros(101), tau, settle=0.5))
    assert met["max_abs_torque"] == 42.0


def test_real_time_factor_is_simulated_over_wall_seconds():
    t = np.arange(101) * 0.01
    met = compute(fake_result(t, np.zeros(101), np.zeros(101), wall=0.25))
    assert met["wall_time_s"] == 0.25 and met["real_time_factor"] == pytest.approx(4.0)


def test_non_finite_diverged_run_reports_none_errors():
    t = np.arange(11) * 0.1
    theta = np.zeros(11)
    theta[-1] = math.nan
    met = compute(fake_result(t, theta, np.zeros(11), status="diverged"))
    assert met["status"] == "diverged" and met["max_abs_error"] is None
    assert met["final_error"] is None


def test_step_metrics_overshoot_settling_and_static_error():
    t = np.arange(301) * 0.01            # step to 1 rad at t = 0, from 0
    theta = 1.0 - np.exp(-5 * t) * np.cos(10 * t)
    met = compute(fake_result(t, theta, np.zeros_like(t),
                              reference={"kind": "step", "value": 1.0, "at": 0.0}))
    assert met["overshoot"] == pytest.approx(np.max(theta - 1.0), rel=1e-12)
    outside = np.nonzero(np.abs(theta - 1.0) > 0.02)[0]
    assert met["settling_time"] == pytest.approx(t[outside[-1] + 1])
    tail = t >= 3.0 - 0.3
    assert met["static_error"] == pytest.approx(np.mean(theta[tail] - 1.0))


# ---- against a real run, from its timeseries.csv -----------------------------------------------

def read_csv(text: str) -> dict[str, np.ndarray]:
    rows = list(csv.reader(io.StringIO(text)))
    head, body = rows[0], rows[1:]
    cols = {}
    for j, name in enumerate(head):
        vals = [r[j] for r in body]
        cols[name] = np.array(vals) if name == "mode" else np.array(vals, dtype=float)
    return cols


def test_metrics_agree_with_numpy_on_timeseries_csv():
    sc = from_dict({
        "name": "cut", "sim": {"duration": 0.8, "x0": [0.5, 0.0]},
        "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi},
        "controller": {"kind": "tsmc_sat"},
        "disturbance": {"kind": "sine", "amplitude": 20.0, "omega": 60.0, "start": 0.2},
        "metrics": {"settle_time": 0.3}})
    r = simulate(sc)
    met = compute(r)
    c = read_csv(timeseries_csv(r))
    w = c["t"] >= 0.3 - 1e-12
    e = c["theta"][w] - c["theta_ref"][w]
    ev = c["theta_dot"][w] - c["theta_ref_dot"][w]
    tau = c["tau_m"][w]
    tw = c["t"][w]
    assert met["max_abs_error"] == pytest.approx(np.abs(e).max(), rel=1e-12)
    assert met["rms_error"] == pytest.approx(np.sqrt((e ** 2).mean()), rel=1e-12)
    assert met["max_abs_speed_error"] == pytest.approx(np.abs(ev).max(), rel=1e-12)
    assert met["rms_speed_error"] == pytest.approx(np.sqrt((ev ** 2).mean()), rel=1e-12)
    assert met["chattering"] == pytest.approx(np.abs(np.diff(tau)).sum() / (tw[-1] - tw[0]),
                                              rel=1e-12)
    assert met["chattering"] > 0
    assert met["max_abs_torque"] == pytest.approx(np.abs(c["tau_m"]).max(), rel=1e-12)


# ---- [expect] --------------------------------------------------------------------------------

MET = {"status": "ok", "max_abs_error": 1e-3, "chattering": 5.0, "settling_time": None}


@pytest.mark.parametrize("expect", [
    {"status": "ok"}, {"max_abs_error": {"lt": 2e-3}}, {"max_abs_error": {"le": 1e-3}},
    {"chattering": {"gt": 4.0, "lt": 6.0}}, {"chattering": {"ge": 5.0}}, {},
])
def test_expect_checks_that_hold_report_nothing(expect):
    assert check_expect(MET, expect) == []


def test_expect_reports_one_line_per_failed_check():
    failed = check_expect(MET, {"status": "diverged", "max_abs_error": {"lt": 1e-3},
                                "chattering": {"gt": 6.0, "lt": 10.0}})
    assert len(failed) == 3
    assert failed[0].startswith("expect.status:")
    assert failed[1].startswith("expect.max_abs_error:") and "<" in failed[1]
    assert failed[2].startswith("expect.chattering:") and ">" in failed[2]
    assert all("\n" not in line for line in failed)


def test_expect_on_a_missing_metric_fails():
    assert len(check_expect(MET, {"settling_time": {"lt": 1.0}})) == 1


@pytest.mark.parametrize("name", ["sine_tsmc_sat", "step_pid", "step_tsmc_sign", "sine_fsmc"])
def test_metrics_streamed_window_by_window_are_those_of_the_whole_run(monkeypatch, name):
    import twin.core.twin
    from twin.core.loop import joined
    from twin.core.runner import prepare, run
    from twin.core.scenario import load_scenario
    from twin.resources import scenario_dir
    sc = load_scenario(scenario_dir("paper") / f"{name}.toml")
    monkeypatch.setattr(twin.core.twin, "WINDOW_PERIODS", 37)
    parts = []
    last = run(prepare(sc), sink=parts.append)
    assert len(parts) >= 20
    stream = metrics.Stream(sc)
    for p in parts:
        stream.add(p)
    got = stream.finish(last)
    want = metrics.compute(joined(parts + [last]))
    assert got.keys() == want.keys()
    for k, v in want.items():
        if k in ("wall_time_s", "real_time_factor"):
            continue
        if isinstance(v, float):
            assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
        else:
            assert got[k] == v, k
