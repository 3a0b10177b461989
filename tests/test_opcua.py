"""The OPC UA server (twin/faces/opcua*.py), driven by asyncua's own Client over the loopback:
a PD controller in the test process clocks the twin in lockstep and gets exactly simulate()'s
run; bad writes are refused item by item with status codes and change nothing while the
other items of the request are applied; anonymous sessions cannot write to a server that
requires a login and are shown so; the endpoints offer Basic256Sha256 with a certificate kept
across starts; the server names itself. Every wait has a timeout. The command line:
tests/test_serve.py; node-opcua: tests/test_opcua_interop.py."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest

asyncua = pytest.importorskip("asyncua")
from asyncua import Client, ua                          # noqa: E402

from controllers import Measurement                      # noqa: E402
from opcua_support import LIMIT, SINE, TIMEOUT, Axis, run, running   # noqa: E402
from twin.core.runner import prepare, simulate           # noqa: E402
from twin.faces.opcua import Auth                        # noqa: E402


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
    # every refusal reached the server's check (and its log)
    assert len(refused) == 10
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
                anon_access = await access(ax)
                with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                    await ax.n["TorqueCommand"].write_value(5.0)
                # each item of a write is refused, none applied (a standard node included)
                flag = anon.get_node(ua.NodeId(2294))     # a standard node (EnabledFlag)
                codes = await anon.write_values(
                    [ax.n["TorqueCommand"], ax.n["ControlSource"], flag],
                    [5.0, "external", True],
                    raise_on_partial_error=False)
                assert [c.name for c in codes] == ["BadUserAccessDenied"] * 3
                assert await ax.n["ControlSource"].read_value() == "scenario"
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
                user_access = await access(ax)
                await ax.n["TorqueCommand"].write_value(5.0)
                got = await ax.n["TorqueCommand"].read_value()
                k = await ax.step(2)
            return got, k, server.k, anon_access, user_access, server.torque_command

    got, k, k_server, anon, user, applied = run(drive())
    assert (got, k, k_server, applied) == (5.0, 2, 2, 5.0)
    # UserAccessLevel: bit 0 CurrentRead, bit 1 CurrentWrite (OPC UA Part 3, 8.57)
    assert anon == {"TorqueCommand": 1, "Setpoint": 1, "ControlSource": 1, "Step": False,
                    "Reset": False}
    assert user == {"TorqueCommand": 3, "Setpoint": 3, "ControlSource": 3, "Step": True,
                    "Reset": True}


async def access(ax) -> dict:
    """The session's UserAccessLevel of the inputs and UserExecutable of two methods."""
    got = {}
    for name in ("TorqueCommand", "Setpoint", "ControlSource"):
        got[name] = (await ax.n[name].read_attribute(ua.AttributeIds.UserAccessLevel)).Value.Value
    for name in ("Step", "Reset"):
        got[name] = (await ax.n[name].read_attribute(ua.AttributeIds.UserExecutable)).Value.Value
    return got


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


def test_a_write_of_several_items_applies_the_good_ones_and_reports_each_refusal():
    long_text = "x" * 100_000

    async def drive():
        async with running(SINE) as (server, url):
            async with Client(url, timeout=TIMEOUT) as c:
                ax = await Axis.of(c)
                n = ax.n
                codes = await c.write_values(
                    [n["TorqueCommand"], n["Setpoint"], n["ControlSource"], n["ActualPosition"],
                     n["Setpoint"]],
                    [7.5, 3.0, "external", 0.0, -0.25], raise_on_partial_error=False)
                got = [await n[k].read_value() for k in ("TorqueCommand", "ControlSource",
                                                          "Setpoint")]
                refused = await c.write_values([n["ControlSource"]], [long_text],
                                               raise_on_partial_error=False)
                # method arguments: a wrong shape or count is the caller's error, not the server's
                calls = []
                for name, args in (("Step", [ua.Variant([1, 2], ua.VariantType.UInt32)]),
                                   ("Step", []), ("Reset", [ua.Variant(1, ua.VariantType.UInt32)]),
                                   ("Start", [])):
                    try:
                        await ax.call(name, *args)
                        calls.append("Good")
                    except ua.UaStatusCodeError as e:
                        calls.append(type(e).__name__)
                k = await ax.step(2)
                return codes, got, refused, calls, k, server.torque_command, list(server.refused)

    codes, got, refused, calls, k, applied, log = run(drive())
    assert [s.name for s in codes] == ["Good", "BadOutOfRange", "Good", "BadUserAccessDenied",
                                       "Good"]
    assert got == [7.5, "external", -0.25] and applied == 7.5 and k == 2
    assert [s.name for s in refused] == ["BadOutOfRange"]
    assert calls == ["BadInvalidArgument", "BadArgumentsMissing", "BadTooManyArguments",
                     "BadInvalidState"]           # Start: lockstep is clocked by Step(n)
    assert len(log) == 2 and "Setpoint 3.0 rad outside" in log[0]
    assert "ControlSource 'xxx" in log[1] and "100002 characters" in log[1] and len(log[1]) < 200


def test_the_endpoints_offer_basic256sha256_and_the_server_names_itself(tmp_path):
    from asyncua.crypto import cert_gen
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
    from cryptography.x509.oid import ExtendedKeyUsageOID

    import twin
    from twin.faces.opcua import Security
    sec = Security(tmp_path / "pki")
    auth = Auth("operator", "pw")
    client_key, client_cert = tmp_path / "client-key.pem", tmp_path / "client-cert.der"

    async def drive():
        await cert_gen.setup_self_signed_certificate(
            client_key, client_cert, "urn:a-axis-test:client", "localhost",
            [ExtendedKeyUsageOID.CLIENT_AUTH], {})
        async with running(SINE, auth=auth, security=sec) as (server, url):
            probe = Client(url, timeout=TIMEOUT)
            eps = await probe.connect_and_get_server_endpoints()
            first = server.identity
            c = Client(url, timeout=TIMEOUT)
            await c.set_security(SecurityPolicyBasic256Sha256, str(client_cert), str(client_key),
                                 server_certificate=str(first.cert),
                                 mode=ua.MessageSecurityMode.SignAndEncrypt)
            c.set_user(auth.user)
            c.set_password(auth.password)
            async with c:
                ax = await Axis.of(c)
                await ax.n["TorqueCommand"].write_value(1.5)
                build = await c.nodes.server.get_child(["0:ServerStatus", "0:BuildInfo"])
                info = await build.read_value()
                uri = await c.get_node(ua.ObjectIds.Server_ServerArray).read_value()
                return eps, first, info, uri, server.torque_command

    eps, first, info, uri, applied = run(drive())
    offered = {(e.SecurityPolicyUri.rsplit("#", 1)[1], e.SecurityMode.name) for e in eps}
    assert offered == {("None", "None_"), ("Basic256Sha256", "Sign"),
                       ("Basic256Sha256", "SignAndEncrypt")}
    assert {e.EndpointUrl for e in eps} == {eps[0].EndpointUrl} and ":0/" not in eps[0].EndpointUrl
    app = eps[0].Server
    assert (app.ApplicationUri, app.ProductUri, app.ApplicationName.Text) == \
        ("urn:a-axis-twin:server", "urn:a-axis-twin", "A-axis digital twin")
    assert uri == ["urn:a-axis-twin:server"]
    assert (info.ProductName, info.SoftwareVersion, info.ProductUri) == \
        ("A-axis digital twin", twin.__version__, "urn:a-axis-twin")
    assert "FreeOpcUa" not in info.ManufacturerName
    assert applied == 1.5                  # an encrypted session's write went through
    # the endpoints carry the certificate the server made and kept in its folder
    assert first.made and first.cert == tmp_path / "pki" / "server-cert.der"
    assert all(e.ServerCertificate == first.cert.read_bytes() for e in eps)
    assert (first.key.stat().st_mode & 0o777) == 0o600
    from twin.faces.opcua_security import identity
    again = identity(sec, "opc.tcp://127.0.0.1:0/")      # the next start: the same one
    assert not again.made and again.thumbprint == first.thumbprint
    given = identity(Security(tmp_path / "elsewhere", first.cert, first.key), "")
    assert (given.cert, given.application_uri) == (first.cert, "urn:a-axis-twin:server")
    assert not (tmp_path / "elsewhere").exists()


def test_policy_none_is_offered_only_on_loopback_or_when_allowed():
    from twin.faces.opcua import policies
    names = lambda url, allow=False: [p.name for p in policies(url, allow)]   # noqa: E731
    secure = ["Basic256Sha256_Sign", "Basic256Sha256_SignAndEncrypt"]
    assert names("opc.tcp://192.0.2.1:4840/") == secure
    assert names("opc.tcp://0.0.0.0:4840/") == secure
    assert names("opc.tcp://192.0.2.1:4840/", allow=True) == ["NoSecurity", *secure]
    for url in ("opc.tcp://127.0.0.1:4840/", "opc.tcp://[::1]:4840/", "opc.tcp://localhost:1/"):
        assert names(url) == ["NoSecurity", *secure]
