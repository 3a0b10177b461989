"""A twin that runs until stopped (sim.duration = inf): one window of rows held at a time,
handed on and dropped, with the same trajectory as a bounded run; `a-axis run --duration inf
--realtime` streams timeseries.csv to disk and ends cleanly on SIGINT."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import twin.core.twin
from twin.outputs.files import RunWriter, timeseries_csv
from twin.core.loop import ClosedLoop
from twin.core.runner import prepare, run
from twin.core.scenario import to_toml
from twin.core.twin import Twin

BASE = {"name": "live", "sim": {"duration": 1.0, "x0": [0.5, 0.0]},
        "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi},
        "controller": {"kind": "tsmc_sat"},
        "disturbance": {"kind": "sine", "amplitude": 5.0, "omega": 6.0, "start": 0.3}}
WINDOW = 37          # control periods a window holds in these tests (not a divisor of the run)


def unbounded(d=BASE):
    return {**d, "sim": {**d["sim"], "duration": math.inf}}


@pytest.fixture
def small_window(monkeypatch):
    monkeypatch.setattr(twin.core.twin, "WINDOW_PERIODS", WINDOW)


def test_an_unbounded_twin_follows_the_bounded_trajectory_across_its_windows(small_window):
    periods = 4 * WINDOW + 11
    bounded = ClosedLoop(Twin({**BASE, "sim": {**BASE["sim"], "duration": periods * 0.01}}))
    live = ClosedLoop(Twin(unbounded()))
    tw = live.twin
    assert tw.unbounded and tw.window_periods == WINDOW and tw.n_steps is None
    a, b = bounded.reset(), live.reset()
    for k in range(periods):
        tau = 30.0 * math.sin(0.05 * k) - 40.0 * (a.theta - a.measurement.x_d)
        a, b = bounded.step(tau), live.step(tau)
        assert (b.t, b.theta, b.theta_dot, b.measurement) == (a.t, a.theta, a.theta_dot,
                                                              a.measurement), k
        # the twin holds no more than one window of rows (the plant drops a full one)
        assert len(tw.history()["t"]) <= WINDOW * tw.n_sub + 1
    assert bounded.done and not live.done and tw.time == pytest.approx(periods * 0.01)


def test_the_windows_handed_on_make_up_the_bounded_run_row_for_row(small_window, tmp_path):
    periods = 3 * WINDOW + 5
    ref = run(prepare({**BASE, "sim": {**BASE["sim"], "duration": periods * 0.01}}))
    prep = prepare(unbounded())
    writer = RunWriter(tmp_path)
    n = [0]

    def stop_at_the_same_time(twin, obs, tau, sig):
        n[0] += 1
        return n[0] == periods
    got = run(prep, observer=stop_at_the_same_time, sink=writer.add)
    assert got.status == "interrupted" and got.t[0] == pytest.approx(3 * WINDOW * 0.01)
    writer.finish(got, {"status": got.status})
    assert (tmp_path / "timeseries.csv").read_text() == timeseries_csv(ref)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json", "scenario.toml",
                                                         "timeseries.csv"]


def test_a_stop_right_after_a_window_writes_its_last_row_once(small_window, tmp_path):
    periods = 2 * WINDOW
    ref = run(prepare({**BASE, "sim": {**BASE["sim"], "duration": periods * 0.01}}))
    writer = RunWriter(tmp_path)
    n = [0]

    def stop(twin, obs, tau, sig):
        n[0] += 1
        return n[0] == periods
    got = run(prepare(unbounded()), observer=stop, sink=writer.add)
    writer.finish(got, {})
    assert (tmp_path / "timeseries.csv").read_text() == timeseries_csv(ref)


def test_flush_is_only_for_unbounded_twins():
    tw = Twin(BASE)
    tw.reset()
    with pytest.raises(RuntimeError, match="unbounded"):
        tw.flush()


@pytest.mark.parametrize("extra, where", [
    ([], "sim.duration: inf (a twin that runs until stopped) needs --realtime"),
    (["--realtime", "--rrd", "x.rrd"], "--rrd: a recording of an unbounded run would grow"),
    (["--realtime", "--set", 'disturbance.kind="random"', "--set", "disturbance.std=1.0"],
     "disturbance.kind: a random disturbance needs a finite sim.duration"),
])
def test_unbounded_runs_refuse_what_they_cannot_do(tmp_path, capsys, extra, where):
    from twin.cli import main
    p = tmp_path / "s.toml"
    p.write_text(to_toml({k: v for k, v in BASE.items() if k != "disturbance"}))
    rc = main(["run", str(p), "--duration", "inf", "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and where in err[0], err
    assert not (tmp_path / "o").exists()


def test_a_live_twin_streams_its_rows_to_disk_and_stops_on_sigint(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(to_toml(BASE))
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "twin.cli", "run", str(p), "--duration",
                             "inf", "--realtime", "40", "--out", str(out)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:       # until a first window is on disk
            tmp = list(out.glob(".a-axis-staging.*/timeseries.csv")) if out.exists() else []
            if tmp and tmp[0].stat().st_size > 200_000:
                break
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 5, err
    assert err.strip().splitlines()[-1].startswith("interrupted: stopped at t = ")
    m = json.loads((out / "metrics.json").read_text())
    t_end = m["metrics_window_s"][1]
    assert m["status"] == "interrupted" and t_end > 20.0     # more than one window went by
    assert m["real_time_factor_target"] == 40.0
    t = np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1, usecols=0)
    assert t[0] == 0.0 and t[-1] == pytest.approx(t_end)
    np.testing.assert_allclose(np.diff(t), 0.005, rtol=1e-6)   # every row once, in order
    assert sorted(f.name for f in out.iterdir()) == ["metrics.json", "scenario.toml",
                                                    "timeseries.csv"]


def test_a_run_that_nothing_can_stop_is_refused():
    from twin.errors import ScenarioError
    from twin.core.runner import simulate
    with pytest.raises(ScenarioError, match="inf runs until stopped"):
        simulate(unbounded())


@pytest.mark.parametrize("name", ["sine_tsmc_sat", "step_pid", "sine_fsmc", "cut_partial"])
def test_a_long_bounded_run_held_window_by_window_is_the_run_held_whole(monkeypatch, name):
    # the twin holds at most WINDOW_PERIODS periods of rows; a Result without a sink joins
    # the windows: the same arrays as one window holding the whole run
    from twin.core.scenario import load_scenario
    from twin.resources import scenario_dir
    if name == "cut_partial":    # a cutting torque, and a last period cut short
        sc = {**BASE, "sim": {**BASE["sim"], "duration": 4.005, "dt_physics": 0.001}}
    else:
        sc = load_scenario(scenario_dir("paper") / f"{name}.toml")
    whole = run(prepare(sc))
    monkeypatch.setattr(twin.core.twin, "WINDOW_PERIODS", WINDOW)
    prep = prepare(sc)
    windowed = Twin(prep.scenario, prep.plant)
    assert windowed.windowed and windowed.window_periods == WINDOW
    got = run(prep)
    for f in ("t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "theta_meas", "tau_m",
              "mode", "tau_load", "p_loss", "t_control", "tau_cmd"):
        assert np.array_equal(getattr(got, f), getattr(whole, f)), f
    assert got.signals.keys() == whole.signals.keys()
    for k in whole.signals:
        assert np.array_equal(got.signals[k], whole.signals[k]), k
    assert (got.status, got.message) == (whole.status, whole.message)


def test_a_twin_driven_by_hand_holds_one_window_of_a_long_run(monkeypatch):
    monkeypatch.setattr(twin.core.twin, "WINDOW_PERIODS", WINDOW)
    loop = ClosedLoop(Twin({**BASE, "sim": {**BASE["sim"], "duration": 5 * WINDOW * 0.01}}))
    loop.reset()
    k = 0
    while not loop.done:
        loop.step(1.0)
        k += 1
        assert len(loop.twin.history()["t"]) <= WINDOW * loop.twin.n_sub + 1
        assert len(loop.result().tau_cmd) <= WINDOW
    assert k == 5 * WINDOW and loop.twin.time == pytest.approx(5 * WINDOW * 0.01)


def test_a_long_run_from_the_command_line_streams_its_windows_to_the_same_files(monkeypatch,
                                                                              tmp_path):
    # a-axis run of a run longer than a window: timeseries.csv written a window at a time,
    # the metrics taken window by window: the files of the run held whole
    from twin.cli import main
    sc = {**BASE, "sim": {**BASE["sim"], "duration": 3.005}}
    path = tmp_path / "long.toml"
    path.write_text(to_toml(sc))
    assert main(["run", str(path), "--out", str(tmp_path / "whole")]) == 0
    monkeypatch.setattr(twin.core.twin, "WINDOW_PERIODS", WINDOW)
    assert main(["run", str(path), "--out", str(tmp_path / "streamed")]) == 0
    whole, streamed = tmp_path / "whole", tmp_path / "streamed"
    assert sorted(p.name for p in streamed.iterdir()) == sorted(p.name for p in whole.iterdir())
    assert (streamed / "timeseries.csv").read_text() == (whole / "timeseries.csv").read_text()
    a = json.loads((whole / "metrics.json").read_text())
    b = json.loads((streamed / "metrics.json").read_text())
    assert a.keys() == b.keys()
    for k in a:
        if k not in ("wall_time_s", "real_time_factor") and isinstance(a[k], float):
            assert b[k] == pytest.approx(a[k], rel=1e-12, abs=1e-15), k
