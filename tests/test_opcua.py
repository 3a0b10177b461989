"""The OPC UA server (twin/faces/opcua.py, ``a-axis serve``), driven by asyncua's own Client over the
loopback: a PD controller in the test process clocks the twin in lockstep and gets exactly
simulate()'s run; bad writes and calls are refused with status codes and change nothing;
anonymous sessions cannot write to a server that requires a login. Every wait has a timeout."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

asyncua = pytest.importorskip("asyncua")
from asyncua import Client, ua                          # noqa: E402

from controllers import Measurement                      # noqa: E402
from twin.faces.opcua import Auth, AxisServer, serve_until      # noqa: E402
from twin.core.runner import prepare, simulate                 # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 20.0      # s, for any one wait on the server
LIMIT = 50.0        # Nm, the default plant's torque limit
SINE = {"name": "opcua-check", "sim": {"duration": 2.0, "x0": [0.5, 0.0]},
        "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi},
        "controller": {"kind": "pid"}}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint() -> str:
    return f"opc.tcp://127.0.0.1:{free_port()}/a-axis/"


class PD:
    """A saturated PD law that records what it was shown (a controller object for simulate)."""

    def __init__(self, kp=300.0, kd=30.0):
        self.kp, self.kd = kp, kd
        self.seen, self.out = [], []

    def reset(self):
        self.seen, self.out = [], []

    def __call__(self, t, m):
        self.seen.append((t, *m))
        u = self.kp * (m.x_d - m.theta) + self.kd * (m.xd_dot - m.theta_dot)
        u = max(-LIMIT, min(LIMIT, u))
        self.out.append(u)
        return u


@contextlib.asynccontextmanager
async def running(scenario, auth=None, url=None):
    """An AxisServer on a free loopback port, served in this event loop, closed after."""
    url = url or endpoint()
    server = AxisServer(prepare(scenario), url, auth=auth)
    stop = asyncio.Event()
    ready = asyncio.Event()
    task = asyncio.create_task(serve_until(server, stop, ready.set))
    waiter = asyncio.create_task(ready.wait())
    await asyncio.wait({task, waiter}, timeout=TIMEOUT, return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        task.result()                 # raises what went wrong
    assert ready.is_set(), "server did not start"
    try:
        yield server, url
    finally:
        stop.set()
        await asyncio.wait_for(task, TIMEOUT)


class Axis:
    """The AAxis nodes of a connected client, by name."""

    def __init__(self, client, idx, obj, children):
        self.client, self.idx, self.obj = client, idx, obj
        self.n = children

    @classmethod
    async def of(cls, client):
        idx = await client.get_namespace_index("urn:a-axis-twin")
        obj = await client.nodes.objects.get_child(f"{idx}:AAxis")
        children = {}
        for node in await obj.get_children():
            children[(await node.read_browse_name()).Name] = node
        return cls(client, idx, obj, children)

    async def step(self, n=1):
        return await self.obj.call_method(f"{self.idx}:Step", ua.Variant(n, ua.VariantType.UInt32))


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 120.0))


def test_a_pd_controller_over_opcua_in_lockstep_gives_simulate_bit_for_bit():
    ctrl = PD()

    async def drive():
        async with running(SINE) as (server, url):
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                n = ax.n
                await n["ControlSource"].write_value("external")
                view = [n[k] for k in ("ActualPosition", "ActualVelocity", "Setpoint",
                                       "SetpointVelocity", "SetpointAcceleration", "SimTime",
                                       "Status")]
                ctrl.reset()
                while True:
                    th, w, xd, xdd, xddd, t, status = await c.read_values(view)
                    if status != "running":
                        break
                    await n["TorqueCommand"].write_value(ctrl(t, Measurement(th, w, xd, xdd, xddd)))
                    assert await ax.step(1) == 1
                assert status == "done"
            return server.result(), list(ctrl.seen), list(ctrl.out)

    served, seen, out = run(drive())
    ref = simulate(SINE, controller=ctrl)       # the same object, reset by simulate
    assert len(seen) == len(ref.t_control) == 200
    assert np.array_equal(served.theta, ref.theta)           # every physics step, bit for bit
    assert np.array_equal(served.theta_dot, ref.theta_dot)
    assert np.array_equal(np.asarray(out), ref.tau_cmd)
    assert seen == ctrl.seen                   # the client saw exactly what simulate showed
    assert served.theta[-1] != served.theta[0]


def test_the_scenario_controller_tracks_the_setpoint_a_client_writes():
    step = {**SINE, "reference": {"kind": "step", "value": 0.1, "at": 0.0},
            "sim": {"duration": 1.5, "x0": [0.5, 0.0]}}

    async def drive():
        async with running(SINE) as (server, url):
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                sine_xd = await ax.n["Setpoint"].read_value()
                await ax.step(10)
                # untouched, Setpoint follows the scenario's sine
                moved = await ax.n["Setpoint"].read_value()
                await ax.obj.call_method(f"{ax.idx}:Reset")
                await ax.n["Setpoint"].write_value(0.1)
                assert await ax.step(150) == 150
                vel = await ax.n["SetpointVelocity"].read_value()
                return server.result(), sine_xd, moved, vel

    served, xd0, xd10, vel = run(drive())
    assert xd0 == 0.0 and xd10 == pytest.approx(0.5 * math.sin(math.pi * 0.1), abs=1e-15)
    assert vel == 0.0
    # a step to 0.1 rad at t = 0 shows the PID the same x_d, ẋ_d = ẍ_d = 0
    ref = simulate(step)
    assert np.array_equal(served.theta, ref.theta)
    assert served.theta[-1] < 0.2       # from 0.5 rad, on its way to 0.1 rad


def test_bad_writes_and_calls_are_refused_with_status_codes_and_change_nothing():
    async def drive():
        async with running(SINE) as (server, url):
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                n = ax.n
                await n["TorqueCommand"].write_value(12.5)
                await n["ControlSource"].write_value("external")
                bad = [("TorqueCommand", math.nan, ua.uaerrors.BadOutOfRange),
                       ("TorqueCommand", math.inf, ua.uaerrors.BadOutOfRange),
                       ("TorqueCommand", LIMIT + 1e-9, ua.uaerrors.BadOutOfRange),
                       ("TorqueCommand", ua.Variant(3, ua.VariantType.Int32),
                        ua.uaerrors.BadTypeMismatch),
                       ("TorqueCommand", ua.Variant(3.0, ua.VariantType.Float),
                        ua.uaerrors.BadTypeMismatch),
                       ("TorqueCommand", "10", ua.uaerrors.BadTypeMismatch),
                       ("Setpoint", -math.nan, ua.uaerrors.BadOutOfRange),
                       ("Setpoint", 3.0, ua.uaerrors.BadOutOfRange),     # beyond +30°
                       ("ControlSource", "plc", ua.uaerrors.BadOutOfRange),
                       ("ControlSource", ua.Variant(1.0, ua.VariantType.Double),
                        ua.uaerrors.BadTypeMismatch)]
                for name, value, err in bad:
                    with pytest.raises(err):
                        await n[name].write_value(value)
                # read-only variables refuse writes too
                with pytest.raises(ua.UaStatusCodeError):
                    await n["ActualPosition"].write_value(0.0)
                with pytest.raises(ua.uaerrors.BadInvalidArgument):
                    await ax.obj.call_method(f"{ax.idx}:Step", ua.Variant(1, ua.VariantType.Int32))
                with pytest.raises(ua.uaerrors.BadInvalidArgument):
                    await ax.step(0)
                values = [await n[k].read_value() for k in
                          ("TorqueCommand", "ControlSource", "Setpoint", "ActualPosition")]
                # still answering, and the last good command is the one applied
                assert await ax.step(3) == 3
                applied = await n["AppliedTorque"].read_value()
                t = await n["SimTime"].read_value()
                return values, applied, t, list(server.refused)

    values, applied, t, refused = run(drive())
    q = math.radians(prepare(SINE).scenario.sensors.encoder_step_deg)
    assert values[:3] == [12.5, "external", 0.0]
    assert values[3] == pytest.approx(round(0.5 / q) * q, abs=1e-15)   # the encoder's 0.5 rad
    assert applied == 12.5 and t == pytest.approx(0.03)
    # asyncua refuses the wrong variant types itself; the other six reached the server's check
    assert len(refused) == 6
    assert any("beyond the limit" in r and "Nm" in r for r in refused)


def test_step_after_the_end_is_refused_until_reset():
    short = {**SINE, "sim": {"duration": 0.05}}

    async def drive():
        async with running(short) as (_, url):
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                got = await ax.step(100)          # only 5 periods are left
                with pytest.raises(ua.uaerrors.BadInvalidState):
                    await ax.step(1)
                status = await ax.n["Status"].read_value()
                await ax.obj.call_method(f"{ax.idx}:Reset")
                return got, status, await ax.n["SimTime"].read_value(), await ax.step(1)

    assert run(drive()) == (5, "done", 0.0, 1)


def test_a_server_that_requires_a_login_refuses_anonymous_writes_and_accepts_the_user():
    auth = Auth("operator", "s3cret-ä")

    async def drive():
        async with running(SINE, auth=auth) as (server, url):
            async with Client(url, timeout=TIMEOUT) as anon:
                ax = await Axis.of(anon)
                assert await ax.n["SimTime"].read_value() == 0.0    # reading is allowed
                with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                    await ax.n["TorqueCommand"].write_value(5.0)
                with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                    await ax.step(1)
            wrong = Client(url, timeout=TIMEOUT)
            wrong.set_user("operator")
            wrong.set_password("guess")
            with pytest.raises(ua.UaStatusCodeError):
                await wrong.connect()
            with contextlib.suppress(Exception):
                await wrong.disconnect()
            user = Client(url, timeout=TIMEOUT)
            user.set_user(auth.user)
            user.set_password(auth.password)
            async with user:
                ax = await Axis.of(user)
                await ax.n["TorqueCommand"].write_value(5.0)
                got = await ax.n["TorqueCommand"].read_value()
                k = await ax.step(2)
            return got, k, server.k

    assert run(drive()) == (5.0, 2, 2)


def test_engineering_units_and_ranges_are_published():
    async def drive():
        async with running(SINE) as (_, url):
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                units = {}
                for name in ("ActualPosition", "ActualVelocity", "Setpoint", "TorqueCommand",
                             "SimTime", "AppliedTorque"):
                    eu = await (await ax.n[name].get_child("0:EngineeringUnits")).read_value()
                    units[name] = (eu.DisplayName.Text, eu.UnitId, eu.NamespaceUri)
                rng = await (await ax.n["TorqueCommand"].get_child("0:EURange")).read_value()
                return units, (rng.Low, rng.High)

    units, rng = run(drive())
    # UNECE codes packed 8 bits a character: C81 radian, 2A rad/s, NU N·m, SEC second
    code = lambda s: sum(ord(ch) << 8 * (len(s) - 1 - i) for i, ch in enumerate(s))  # noqa
    assert units["ActualPosition"][:2] == ("rad", code("C81")) == ("rad", 0x433831)
    assert units["ActualVelocity"][:2] == ("rad/s", code("2A"))
    assert units["TorqueCommand"][:2] == units["AppliedTorque"][:2] == ("N·m", code("NU"))
    assert units["SimTime"][:2] == ("s", code("SEC"))
    assert {u[2] for u in units.values()} == {"http://www.opcfoundation.org/UA/units/un/cefact"}
    assert rng == (-LIMIT, LIMIT)


# -- the command line (a subprocess, stopped by a signal) ----------------------------------------
def _cli(*args, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "twin.cli", *args], cwd=kw.get("cwd"),
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_ready(proc):
    """Wait for the 'serving' line (the server is up) or the process's end."""
    line = ""
    import selectors
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    if sel.select(timeout=TIMEOUT):
        line = proc.stdout.readline()
    if "serving" not in line:
        proc.kill()
        out, err = proc.communicate(timeout=TIMEOUT)
        pytest.fail(f"server did not start: {line}{out}{err}")
    return line


def _stop(proc, sig=signal.SIGTERM):
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=TIMEOUT)
        pytest.fail("server did not stop on a signal")
    return proc.returncode, out, err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_writes_the_run_when_stopped_by_a_signal(tmp_path, sig):
    url = endpoint()
    scen = ROOT / "scenarios" / "paper" / "sine_pid.toml"
    proc = _cli("serve", str(scen), "--endpoint", url, "--out", str(tmp_path / "out"),
                "--set", "sim.duration=0.5", "--set", "metrics.settle_time=0.2",
                "--rrd", str(tmp_path / "served.rrd"))
    try:
        line = _wait_ready(proc)
        assert url in line

        async def drive():
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                return await ax.step(50)
        assert run(drive()) == 50
    finally:
        rc, out, err = _stop(proc, sig)
    assert rc == 0, err
    ts = np.genfromtxt(tmp_path / "out" / "timeseries.csv", delimiter=",", names=True,
                       dtype=None, encoding="utf-8")
    from twin.core.scenario import load_scenario
    ref = simulate(load_scenario(scen, ["sim.duration=0.5", "metrics.settle_time=0.2"]))
    assert np.array_equal(ts["theta"], ref.theta)       # repr-precise floats in the file
    met = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert met["status"] == "ok" and met["clock"] == "lockstep"
    assert (tmp_path / "out" / "scenario.toml").exists()
    assert (tmp_path / "served.rrd").stat().st_size > 1000      # the recording, too


def test_serve_realtime_paces_the_twin_and_reports_lateness(tmp_path):
    url = endpoint()
    scen = ROOT / "scenarios" / "examples" / "open_loop_sysid.toml"
    proc = _cli("serve", str(scen), "--endpoint", url, "--realtime", "--out", str(tmp_path),
                "--set", "sim.duration=0.3")
    try:
        _wait_ready(proc)

        async def drive():
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                with pytest.raises(ua.uaerrors.BadInvalidState):    # the clock steps it
                    await ax.step(1)
                for _ in range(int(TIMEOUT / 0.05)):
                    if await ax.n["Status"].read_value() == "done":
                        return await ax.n["SimTime"].read_value()
                    await asyncio.sleep(0.05)
        t_end = run(drive())
    finally:
        rc, out, err = _stop(proc, signal.SIGINT)
    assert rc == 0, err
    assert t_end == pytest.approx(0.3)
    met = json.loads((tmp_path / "metrics.json").read_text())
    # the pacing figures of a-axis run --realtime
    assert met["clock"] == "realtime" and met["paced_periods"] == 30
    assert 0.0 <= met["lateness_p99_s"] <= met["lateness_max_s"]
    assert isinstance(met["overruns"], int) and 0 <= met["overruns"] <= 30
    assert met["real_time_factor_target"] == 1.0
    # paced: the 30th period is not due before 0.29 s of wall time after the start
    assert met["wall_time_s"] >= 0.29


@pytest.mark.parametrize("args, what", [
    (["--endpoint", "opc.tcp://192.0.2.1:4840/a-axis/"], "not a loopback address"),
    (["--require-auth"], "--require-auth"),
    (["--endpoint", "http://127.0.0.1:4840/"], "--endpoint"),
    (["--endpoint", "opc.tcp://127.0.0.1/a-axis/"], "--endpoint"),
    (["--user", "op"], "no password"),
    (["--user", "op", "--password-file", "/nonexistent/pw"], "--password-file"),
    (["--realtime", "0"], "--realtime"),
    (["--set", "sim.duration=inf", "--realtime"], "finite duration"),
])
def test_serve_refuses_bad_options_before_binding_anything(args, what, tmp_path):
    scen = ROOT / "scenarios" / "paper" / "sine_pid.toml"
    env = {k: v for k, v in os.environ.items() if k != "A_AXIS_OPCUA_PASSWORD"}
    env["PYTHONPATH"] = str(ROOT)
    r = subprocess.run([sys.executable, "-m", "twin.cli", "serve", str(scen), *args,
                        "--out", str(tmp_path)], capture_output=True, text=True, env=env,
                       timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and what in lines[0], r.stderr
    assert not any(tmp_path.iterdir())


def test_importing_twin_does_not_import_asyncua():
    code = ("import sys, twin, twin.cli, twin.core.runner, twin.core.twin; "
            "print('asyncua' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.stdout.strip() == "False", r.stderr


def test_serve_on_a_port_in_use_is_one_error_line(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "twin.cli", "serve",
                            str(ROOT / "scenarios" / "paper" / "sine_pid.toml"), "--endpoint",
                            f"opc.tcp://127.0.0.1:{port}/a-axis/", "--out", str(tmp_path)],
                           capture_output=True, text=True, timeout=60,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --endpoint: cannot serve"), r.stderr
    assert not any(tmp_path.iterdir())
