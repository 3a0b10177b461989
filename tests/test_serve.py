"""``a-axis serve`` as a user runs it (a subprocess, stopped by a signal): the run written when
it stops, also in the middle of a long Step(n) and promptly; the real-time clock started by a
client's Start(); the bound port in the banner; bad options refused in one line with exit 2
before anything is bound or written (by serve's main in this process; a port in use, by the
subprocess). Every wait has a timeout."""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

asyncua = pytest.importorskip("asyncua")
from asyncua import Client, ua                          # noqa: E402

from opcua_support import (ROOT, START_TIMEOUT, TIMEOUT, Axis, cli_env,  # noqa: E402
                           endpoint, run, serve, serve_args, serve_refused, stop, url_of,
                           wait_ready)
from twin.cli import main                                # noqa: E402
from twin.core.runner import simulate                    # noqa: E402

SINE_PID = ROOT / "scenarios" / "paper" / "sine_pid.toml"
STOP_BOUND_S = 15.0  # s from the signal to the exit, outputs written (a slice is 0.02 s;
                     # closing asyncua and writing take ~1 s, several under a load of 30)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_writes_the_run_when_stopped_by_a_signal(tmp_path, sig):
    url = endpoint()
    proc = serve(str(SINE_PID), "--endpoint", url, "--out", str(tmp_path / "out"),
                 "--set", "sim.duration=0.5", "--set", "metrics.settle_time=0.2",
                 "--rrd", str(tmp_path / "served.rrd"))
    try:
        line = wait_ready(proc)
        assert url in line

        async def drive():
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                return await ax.step(50)
        assert run(drive()) == 50
    finally:
        rc, out, err, _ = stop(proc, sig)
    assert rc == 0, err
    ts = np.genfromtxt(tmp_path / "out" / "timeseries.csv", delimiter=",", names=True,
                       dtype=None, encoding="utf-8")
    from twin.core.scenario import load_scenario
    ref = simulate(load_scenario(SINE_PID, ["sim.duration=0.5", "metrics.settle_time=0.2"]))
    assert np.array_equal(ts["theta"], ref.theta)       # repr-precise floats in the file
    met = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert met["status"] == "ok" and met["clock"] == "lockstep"
    assert (tmp_path / "out" / "scenario.toml").exists()
    assert (tmp_path / "served.rrd").stat().st_size > 1000      # the recording, too


def test_sigterm_stops_the_server_promptly_in_the_middle_of_a_long_step(tmp_path):
    """Step(10⁶) (27 s of computing at least) from one client; once another client sees the
    twin moving (the server answers between slices), SIGTERM: the server exits within a
    bound shorter than the Step, with the periods run so far written."""
    proc = serve(str(SINE_PID), "--endpoint", "opc.tcp://127.0.0.1:0/a-axis/", "--out",
                 str(tmp_path), "--set", "sim.duration=20000", "--set", "metrics.settle_time=0")
    took = None
    try:
        url = url_of(wait_ready(proc))
        assert ":0/" not in url                 # the banner names the port bound

        async def drive():
            import asyncio
            a = Client(url, timeout=TIMEOUT, watchdog_intervall=START_TIMEOUT)   # Step's caller
            b = Client(url, timeout=TIMEOUT)
            await a.connect()
            await b.connect()
            ax, bx = await Axis.of(a), await Axis.of(b)
            long_step = asyncio.ensure_future(ax.step(1_000_000))
            t = 0.0
            for _ in range(400):               # until the twin is seen moving (bounded)
                t = await bx.n["SimTime"].read_value()
                if t > 0.0:
                    break
                await asyncio.sleep(0.01)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            await asyncio.to_thread(proc.wait, TIMEOUT)     # the server's exit (bounded)
            took = time.monotonic() - t0
            await asyncio.wait([long_step], timeout=TIMEOUT)   # the server closed the line
            for c in (a, b):
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(c.disconnect(), 1.0)
            return t, took
        seen, took = run(drive())
        assert 0.0 < seen < 10_000.0
    finally:
        rc, out, err, _ = stop(proc, signal.SIGTERM)
    assert rc == 0, err
    assert took < STOP_BOUND_S, f"{took:.2f} s to stop"
    ts = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True,
                       dtype=None, encoding="utf-8")
    assert seen <= ts["t"][-1] < 10_000.0      # up to where it stood: the Step was cut
    assert json.loads((tmp_path / "metrics.json").read_text())["status"] == "ok"


def test_serve_realtime_starts_the_clock_on_start_and_reports_lateness(tmp_path):
    url = endpoint()
    scen = ROOT / "scenarios" / "examples" / "open_loop_sysid.toml"
    proc = serve(str(scen), "--endpoint", url, "--realtime", "--out", str(tmp_path),
                 "--set", "sim.duration=0.3")
    try:
        wait_ready(proc)

        async def drive():
            import asyncio
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                before = (await ax.n["Status"].read_value(), await ax.n["SimTime"].read_value())
                with pytest.raises(ua.uaerrors.BadInvalidState):    # the clock steps it
                    await ax.step(1)
                await ax.call("Start")
                t_start = time.perf_counter()
                for _ in range(int(TIMEOUT / 0.02)):
                    if await ax.n["Status"].read_value() == "done":
                        return before, await ax.n["SimTime"].read_value(), \
                            time.perf_counter() - t_start
                    await asyncio.sleep(0.02)
        before, t_end, took = run(drive())
    finally:
        rc, out, err, _ = stop(proc, signal.SIGINT)
    assert rc == 0, err
    assert before == ("waiting", 0.0)          # nothing moves before Start()
    assert t_end == pytest.approx(0.3) and took >= 0.29
    met = json.loads((tmp_path / "metrics.json").read_text())
    # the pacing figures of a-axis run --realtime
    assert met["clock"] == "realtime" and met["paced_periods"] == 30
    assert 0.0 <= met["lateness_p99_s"] <= met["lateness_max_s"]
    assert isinstance(met["overruns"], int) and 0 <= met["overruns"] <= 30
    assert met["real_time_factor_target"] == 1.0
    # paced from Start(): the 30th period is not due before 0.29 s after it
    assert 0.29 <= met["wall_time_s"] <= took + 0.05


@pytest.mark.parametrize("args, what", [
    (["--endpoint", "opc.tcp://192.0.2.1:4840/a-axis/"], "not a loopback address"),
    (["--require-auth"], "--require-auth"),
    (["--endpoint", "http://127.0.0.1:4840/"], "--endpoint"),
    (["--endpoint", "opc.tcp://127.0.0.1/a-axis/"], "--endpoint"),
    (["--endpoint", "opc.tcp://[::1:48412/"], "--endpoint"),
    (["--endpoint", "opc.tcp://127.0.0.1:99999/"], "--endpoint"),
    (["--user", "op"], "no password"),
    (["--user", "op", "--password-file", "/nonexistent/pw"], "--password-file"),
    (["--user", "op", "--password-file", "BINARY"], "not UTF-8 text"),
    (["--realtime", "0"], "--realtime"),
    (["--set", "sim.duration=inf", "--realtime"], "finite duration"),
    (["--out", ""], "--out"),
    (["--cert-dir", ""], "--cert-dir"),
    (["--cert", str(SINE_PID)], "--cert and --key go together"),
    (["--cert", str(SINE_PID), "--key", str(SINE_PID)], "not a DER or PEM"),
])
def test_serve_refuses_bad_options_before_binding_anything(args, what, tmp_path, capsys,
                                                          monkeypatch):
    """In this process (``a-axis serve``'s own main, the code the console script runs): the
    options are refused before anything is bound; a refusal that did not come would serve
    on, and the alarm ends the test. The refusal of a subprocess, exit status and stderr:
    test_serve_on_a_port_in_use_is_one_error_line."""
    args = [str(tmp_path / "pw.bin") if a == "BINARY" else a for a in args]
    (tmp_path / "pw.bin").write_bytes(bytes(range(256)))
    monkeypatch.delenv("A_AXIS_OPCUA_PASSWORD", raising=False)    # as cli_env() for a process
    out = tmp_path / "out"
    if "--out" not in args:
        args += ["--out", str(out)]
    argv = serve_args(str(SINE_PID), *args)[3:]         # after `python -m twin.cli`
    with refused_within(START_TIMEOUT):
        rc = main(argv)
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(lines) == 1 and lines[0].startswith("error:") and what in lines[0], lines
    assert not out.exists()


@contextlib.contextmanager
def refused_within(seconds: float):
    """TimeoutError in this (the main) thread if the block runs longer than ``seconds``."""
    def late(signum, frame):
        raise TimeoutError(f"not refused within {seconds:g} s: serving?")
    old = signal.signal(signal.SIGALRM, late)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def test_importing_twin_does_not_import_asyncua():
    code = ("import sys, twin, twin.cli, twin.core.runner, twin.core.twin; "
            "print('asyncua' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env=cli_env())
    assert r.stdout.strip() == "False", r.stderr


def test_serve_on_a_port_in_use_is_one_error_line(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        rc, lines = serve_refused(str(SINE_PID), "--endpoint",
                                  f"opc.tcp://127.0.0.1:{port}/a-axis/", "--out",
                                  str(tmp_path / "out"))
    assert rc == 2, lines
    assert len(lines) == 1 and lines[0].startswith("error: --endpoint: cannot serve"), lines
    assert not (tmp_path / "out").exists()


def test_a_run_longer_than_a_window_is_written_whole_and_a_reset_drops_the_run_before(tmp_path):
    """Twin windows hold 2000 periods: 2100 periods, Reset, 2500 periods (two windows handed
    on and streamed to disk, one dropped by the Reset): the outputs are simulate()'s 25 s."""
    proc = serve(str(SINE_PID), "--endpoint", "opc.tcp://127.0.0.1:0/a-axis/", "--out",
                 str(tmp_path), "--set", "sim.duration=25", "--set", "metrics.settle_time=0")
    try:
        url = url_of(wait_ready(proc))

        async def drive():     # a Step of 2000 periods may take long on a loaded machine: the
            # client's watchdog (a read every second, answered only after the Step) waits too
            async with Client(url, timeout=START_TIMEOUT, watchdog_intervall=START_TIMEOUT) as c:
                ax = await Axis.of(c)
                first = await ax.step(2100)
                await ax.call("Reset")
                return first, await ax.step(2500), await ax.n["Status"].read_value()
        assert run(drive()) == (2100, 2500, "done")
    finally:
        rc, out, err, _ = stop(proc, signal.SIGTERM)
    assert rc == 0, err
    ts = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True,
                       dtype=None, encoding="utf-8")
    from twin.core.scenario import load_scenario
    ref = simulate(load_scenario(SINE_PID, ["sim.duration=25", "metrics.settle_time=0"]))
    assert len(ts["t"]) == len(ref.t) == 5001
    assert np.array_equal(ts["theta"], ref.theta) and np.array_equal(ts["t"], ref.t)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]   # no staging
    # the metrics are the whole run's (taken window by window), not the last window's
    from twin.core.metrics import compute
    met, want = json.loads((tmp_path / "metrics.json").read_text()), compute(ref)
    assert met["max_abs_error"] == want["max_abs_error"]
    assert met["rms_error"] == pytest.approx(want["rms_error"], rel=1e-12)
    assert "metrics_window_s" not in met
