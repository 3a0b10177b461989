"""Live runs: a run streamed to rerun's own server holds the same numbers as its file and its
timeseries.csv; --realtime paces a run to the wall clock and reports its lateness; SIGINT ends
a run cleanly (outputs complete up to the last control period, status "interrupted", exit 5).

These start processes (rerun's server, ``python -m twin.cli``) on the loopback interface
only. The pacing tests check a behaviour (a 2 s real-time run takes 2 s of wall time and never
less, late by no more than the lateness it reports); speed itself is measured by
``a-axis bench``. Every wait is on a condition (a port, a line, a file), with a deadline."""

from __future__ import annotations

import json
import os
import pty
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")
# rerun's server saves what it receives without a footer (a file it never closes cleanly)
pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")

try:
    from tests.test_recording import Recording, csv_column
except ImportError:  # run from inside tests/
    from test_recording import Recording, csv_column

from twin.outputs import recording  # noqa: E402

# entity -> the Result attributes of its columns (the layout docs/recording.md describes)
PLANT_SERIES_ATTRS = {path: [a for a, _, _ in series]
                      for path, _, series in recording.PLANT_SERIES}

ROOT = Path(__file__).resolve().parents[1]
SINE_FSMC = ROOT / "scenarios" / "paper" / "sine_fsmc.toml"
RERUN = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
SETTLE = ("--set", "metrics.settle_time=0.1")    # short runs: the error window in them
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg",
       "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH"))
                                     if p)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args):
    return [sys.executable, "-m", "twin.cli", *map(str, args)]


def _wait_listening(port: int, proc, timeout: float = 30.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"rerun exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"rerun's server did not listen on port {port}")


@pytest.fixture
def rerun_server(tmp_path):
    """rerun's own headless server, saving what it receives; stopped with SIGINT (it
    ignores SIGTERM)."""
    port = _free_port()
    saved = tmp_path / "live.rrd"
    proc = subprocess.Popen([RERUN, "--bind", "127.0.0.1", "--port", str(port), "--save",
                             str(saved)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env=ENV)
    try:
        _wait_listening(port, proc)
        yield f"rerun+http://127.0.0.1:{port}/proxy", saved, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _stop(proc) -> None:
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)


def _same_series(a: Recording, b: Recording) -> None:
    """Every time-varying column of every entity of ``a`` equals ``b``'s (times and values)."""
    ents = sorted(e for e in a.chunks if e.startswith(("signals/", "controller/", "world/")))
    assert ents == sorted(e for e in b.chunks if e.startswith(("signals/", "controller/",
                                                               "world/")))
    n = 0
    for e in ents:
        comps = ["Scalars:scalars"] if not e.startswith("world/") else [
            "Transform3D:translation", "Transform3D:quaternion"]
        for c in comps:
            if not [ch for ch in a.chunks[e] if not ch.is_static]:
                continue          # world/frame: no transform
            ta, va = a.temporal(e, c)
            tb, vb = b.temporal(e, c)
            np.testing.assert_array_equal(ta, tb)
            np.testing.assert_array_equal(va, vb)
            n += 1
    assert n >= 5 + 3 + 3 * 2      # plant, FSMC's controller plots, the moving groups


def test_a_streamed_run_reaches_rerun_with_the_numbers_of_its_file_and_csv(
        rerun_server, tmp_path, monkeypatch):
    from twin import cli
    url, saved, server = rerun_server
    out, rrd = tmp_path / "out", tmp_path / "file.rrd"
    monkeypatch.chdir(tmp_path)
    # exit 0: the 3 s run meets the scenario's [expect] (its max error is the first seconds')
    assert cli.main(["run", str(SINE_FSMC), "--set", "sim.duration=3", "--out", str(out),
                     "--connect", url, "--rrd", str(rrd)]) == 0
    _stop(server)
    live, file = Recording(saved), Recording(rrd)
    _same_series(live, file)
    # and both hold the run's own numbers, as timeseries.csv has them
    csv = out / "timeseries.csv"
    t_csv = csv_column(csv, "t")
    for path, attrs in PLANT_SERIES_ATTRS.items():
        t, v = live.temporal(path, "Scalars:scalars")
        np.testing.assert_array_equal(t, np.rint(t_csv * 1e9).astype(np.int64))
        for k, attr in enumerate(attrs):
            if attr == "error":
                want = csv_column(csv, "theta") - csv_column(csv, "theta_ref")
                np.testing.assert_allclose(v[:, k], want, rtol=0, atol=1e-12)
            elif attr == "mode":
                modes = {"stuck": 0, "fwd": 1, "back": 2}
                import csv as csv_mod
                with open(csv, newline="") as f:
                    want = [modes[r["mode"]] for r in csv_mod.DictReader(f)]
                np.testing.assert_array_equal(v[:, k], want)
            else:
                np.testing.assert_array_equal(v[:, k], csv_column(csv, attr))
    assert len(t_csv) == 601
    # controller signals at the control instants: the csv holds them held over each period
    t, v = live.temporal("controller/estimates", "Scalars:scalars")
    rows = np.searchsorted(np.rint(t_csv * 1e9).astype(np.int64), t)
    np.testing.assert_array_equal(v[:, 0], csv_column(csv, "ctrl_s")[rows])
    # the live stream came with the default layout (a blueprint) and the scene
    assert live.static("world/a_axis")
    assert len(live.reader.blueprints()) >= 1


def test_a_streamed_run_without_a_file_and_the_python_api(rerun_server, monkeypatch):
    """``twin.faces.live.live_run`` from Python, paced at 4 × real time (so that the rows go in
    many batches): the stream holds the Result's rows exactly, batch boundaries included."""
    from twin.faces.live import live_run
    url, saved, server = rerun_server
    batches = []
    plant = recording.Recorder.plant
    monkeypatch.setattr(recording.Recorder, "plant",
                        lambda self, rows: batches.append(len(rows["t"])) or plant(self, rows))
    result, lateness = live_run(_scenario(1.0), connect=url, realtime=4.0)
    assert result.status == "ok" and lateness["real_time_factor_target"] == 4.0
    assert len(batches) >= 4 and sum(batches) == len(result.t)   # the last row: alone
    _stop(server)
    live = Recording(saved)
    t, v = live.temporal("signals/position", "Scalars:scalars")
    np.testing.assert_array_equal(t, np.rint(result.t * 1e9).astype(np.int64))
    np.testing.assert_array_equal(v, np.column_stack([result.theta, result.theta_ref,
                                                      result.theta_meas]))
    t, v = live.temporal("signals/mesh", "Scalars:scalars")
    np.testing.assert_array_equal(v, np.column_stack([result.p_loss, result.mode]))
    t, v = live.temporal("signals/torque", "Scalars:scalars")
    np.testing.assert_array_equal(v, np.column_stack([result.tau_m, result.tau_load]))
    t, v = live.temporal("controller/output", "Scalars:scalars")
    np.testing.assert_array_equal(v[:, 0], result.tau_cmd)
    np.testing.assert_array_equal(v[:, 1], result.signals["u"])
    np.testing.assert_array_equal(t, np.rint(result.t_control * 1e9).astype(np.int64))


def _scenario(duration):
    from twin.core.scenario import load_scenario
    return load_scenario(SINE_FSMC, {"sim.duration": duration,
                                     "metrics.settle_time": duration / 4})


# s: the loop's own start and end (the first period, the Result), outside the paced periods
UNPACED_S = 0.3


def _paced_run(tmp_path, duration: float, factor: float) -> tuple[dict, float]:
    """``a-axis run --realtime factor`` in process: (metrics.json, wall time of the call)."""
    from twin import cli
    out = tmp_path / "out"
    t0 = time.perf_counter()
    code = cli.main(["run", str(SINE_FSMC), "--set", f"sim.duration={duration}", *SETTLE,
                     "--out", str(out), "--realtime", str(factor)])
    wall = time.perf_counter() - t0
    assert code == 0
    return json.loads((out / "metrics.json").read_text()), wall


def _assert_paced(met: dict, wall: float, duration: float, factor: float) -> None:
    """Never ahead of the wall clock; behind it by no more than the lateness it reports."""
    dt_control = _scenario(duration).sim.dt_control
    paced = duration / factor                       # s of wall time the run must take
    assert met["real_time_factor_target"] == factor
    assert met["paced_periods"] == round(duration / dt_control)
    late = met["lateness_max_s"]
    assert 0 <= met["lateness_p99_s"] <= late
    assert isinstance(met["overruns"], int) and 0 <= met["overruns"] <= met["paced_periods"]
    # achieved = simulated / paced wall time, the latter = paced + the last period's lateness
    assert duration / (paced + late) <= met["real_time_factor"] <= factor * (1 + 1e-12)
    # the loop: from its first period's deadline on, paced (the first period is not waited)
    assert paced - dt_control / factor <= met["wall_time_s"] <= paced + late + UNPACED_S, met
    assert wall >= paced


def test_a_real_time_run_takes_its_simulated_time_and_reports_lateness(tmp_path):
    met, wall = _paced_run(tmp_path, 2.0, 1.0)
    _assert_paced(met, wall, 2.0, 1.0)


def test_half_speed_takes_twice_as_long(tmp_path):
    met, wall = _paced_run(tmp_path, 0.5, 0.5)
    _assert_paced(met, wall, 0.5, 0.5)


class _Terminal:
    """A process's stderr on a pseudo-terminal (so that ``a-axis run`` shows its progress
    line), drained by a thread; ``wait_until(seen)`` until ``seen(text so far)``."""

    def __init__(self):
        self.master, self.slave = pty.openpty()
        self.text, self.closed = "", False
        self.changed = threading.Condition()
        self.thread = threading.Thread(target=self._drain, daemon=True)

    def start(self):
        os.close(self.slave)                       # the process holds it now
        self.thread.start()

    def _drain(self):
        while True:
            select.select([self.master], [], [], 1.0)
            try:
                chunk = os.read(self.master, 4096)
            except OSError:                        # EIO: the process closed its end
                chunk = b""
            with self.changed:
                self.text += chunk.decode(errors="replace")
                self.closed = not chunk
                self.changed.notify_all()
            if not chunk:
                os.close(self.master)
                return

    def wait_until(self, seen, what: str, timeout: float = 60.0) -> None:
        with self.changed:
            self.changed.wait_for(lambda: seen(self.text) or self.closed, timeout)
            assert seen(self.text), f"{what} not seen within {timeout} s: {self.text[-500:]!r}"

    def rest(self, timeout: float = 60.0) -> str:
        self.thread.join(timeout)
        assert not self.thread.is_alive()
        return self.text


def _simulated(text: str) -> float:
    """The last simulated time (s) the progress line shows (0 before it shows)."""
    return max(map(float, re.findall(r"([\d.]+) / \S+ s simulated", text)), default=0.0)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_ends_a_run_cleanly_with_complete_outputs(tmp_path, sig):
    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    term = _Terminal()
    proc = subprocess.Popen(_cli("run", SINE_FSMC, "--out", out, "--realtime", "1", "--rrd",
                                 rrd), stdout=subprocess.PIPE, stderr=term.slave,
                            text=True, env=ENV)
    term.start()
    try:
        term.wait_until(lambda text: "Ctrl-C stops it" in text, "the start line")
        # the run is going, inside its loop (the progress line, from 0.5 s of wall time on)
        term.wait_until(lambda text: _simulated(text) >= 0.5, "0.5 s simulated")
        proc.send_signal(sig)
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stderr = term.rest()
    assert proc.returncode == 5, stderr
    assert "interrupted" in stderr
    met = json.loads((out / "metrics.json").read_text())
    assert met["status"] == "interrupted"
    t = csv_column(out / "timeseries.csv", "t")
    assert 0.5 <= t[-1] <= 5.0           # stopped after the 0.5 s seen, long before the end
    dt = _scenario(1.0).sim
    n_sub = dt.n_sub
    assert (len(t) - 1) % n_sub == 0     # whole control periods
    np.testing.assert_allclose(np.diff(t), dt.dt_physics, rtol=1e-9)
    theta = csv_column(out / "timeseries.csv", "theta")
    assert np.isfinite(theta).all()
    got = Recording(rrd)
    tr, v = got.temporal("signals/position", "Scalars:scalars")
    np.testing.assert_array_equal(tr, np.rint(t * 1e9).astype(np.int64))
    np.testing.assert_array_equal(v[:, 0], theta)
    assert 0 < met["paced_periods"] == (len(t) - 1) // n_sub


def test_bad_live_options_exit_2_before_running(tmp_path, capsys):
    from twin import cli
    for opts, what in ((["--realtime", "0"], "--realtime"),
                       (["--realtime", "-1"], "--realtime"),
                       (["--realtime", "nan"], "--realtime"),
                       (["--connect", "http://127.0.0.1:1/"], "--connect"),
                       (["--serve", "70000"], "--serve")):
        out = tmp_path / "out"
        assert cli.main(["run", str(SINE_FSMC), "--out", str(out), *opts]) == 2, opts
        err = capsys.readouterr().err
        assert err.startswith("error: ") and what in err and len(err.strip().splitlines()) == 1
        assert not out.exists()
    with socket.socket() as busy:          # a port taken: said before running
        busy.bind(("0.0.0.0", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = tmp_path / "out"
        assert cli.main(["run", str(SINE_FSMC), "--out", str(out), "--serve", str(port)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and "--serve" in err and str(port) in err
        assert not out.exists()


def test_a_plain_run_has_no_logging_observer(monkeypatch, tmp_path):
    """Without live sinks or pacing the run gets only the stop check: no rows are kept,
    nothing is sent (LiveRun is never built)."""
    from twin import cli
    from twin.faces import live
    built = []
    monkeypatch.setattr(live.LiveRun, "__init__",
                        lambda self, *a, **k: built.append(1) or None)
    code = cli.main(["run", str(SINE_FSMC), "--set", "sim.duration=0.5", *SETTLE, "--out",
                     str(tmp_path / "o")])
    assert code == 0 and not built


def test_serve_keeps_serving_after_the_run_for_a_late_viewer(tmp_path):
    """--serve: the run hosts its own server; once the run is over it keeps serving until
    SIGINT, so a viewer connecting late (rerun's client, saving what it gets) receives the
    whole run; the .rrd given too holds the same numbers, written with the other outputs as
    one set when the serving ends; exit 0."""
    port, client_port = _free_port(), _free_port()
    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    run = subprocess.Popen(_cli("run", SINE_FSMC, "--set", "sim.duration=2", *SETTLE,
                                "--out", out, "--serve", port, "--rrd", rrd),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=ENV)
    try:
        lines = []
        for line in run.stderr:
            lines.append(line)
            if "still serving" in line:
                break
        assert any(f"rerun+http://127.0.0.1:{port}/proxy" in ln for ln in lines), lines
        # the outputs and the recording are one set: written once the serving ends
        assert not (out / "timeseries.csv").exists() and not rrd.exists()
        client = subprocess.Popen([RERUN, "--bind", "127.0.0.1", "--port", str(client_port),
                                   f"rerun+http://127.0.0.1:{port}/proxy", "--save",
                                   str(tmp_path / "late.rrd")], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, env=ENV)
        t_end = time.monotonic() + 60
        want = 2 / _scenario(2.0).sim.dt_physics + 1
        while time.monotonic() < t_end:          # until the late viewer has every row
            time.sleep(0.1)                      # polling another process's file
            try:
                got = Recording(tmp_path / "late.rrd")
                if len(got.temporal("signals/position", "Scalars:scalars")[0]) == want:
                    break
            except Exception:   # not written yet
                pass
        _stop(client)
    finally:
        if run.poll() is None:
            run.send_signal(signal.SIGINT)
        _, err = run.communicate(timeout=60)
    assert run.returncode == 0, err
    late = Recording(tmp_path / "late.rrd")
    _same_series(late, Recording(rrd))
    t = csv_column(out / "timeseries.csv", "theta")
    np.testing.assert_array_equal(late.temporal("signals/position", "Scalars:scalars")[1][:, 0],
                                  t)


def test_a_stop_request_ends_the_run_after_whole_control_periods():
    """In process: SIGINT inside ``stopping()`` only sets the flag; the run ends after the
    period in which the flag is seen, its Result holding exactly the periods done, the same
    numbers as the same run left to go on (up to there), status interrupted."""
    from twin.faces.live import Stop, stopping
    from twin.core.runner import prepare, run
    sc = _scenario(1.0)
    full = run(prepare(sc))
    prep = prepare(sc)
    stop = Stop()
    periods = []

    def observer(twin, obs, tau, sig):
        periods.append(obs.t)
        if len(periods) == 37:
            os.kill(os.getpid(), signal.SIGINT)      # delivered to the handler, at once
            assert stop.requested
        return stop(twin, obs, tau, sig)

    with stopping(stop.request):
        result = run(prep, observer=observer)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # restored
    assert result.status == "interrupted" and "stopped at t = " in result.message
    n = 37 * sc.sim.n_sub
    assert len(result.t) == n + 1 and len(result.t_control) == 37
    np.testing.assert_array_equal(result.theta[:n], full.theta[:n])
    np.testing.assert_array_equal(result.tau_cmd, full.tau_cmd[:37])
    for name, v in result.signals.items():
        np.testing.assert_array_equal(v, full.signals[name][:37])
