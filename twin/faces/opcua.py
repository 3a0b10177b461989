"""The twin as an OPC UA server (asyncua): an ``AAxis`` object whose variables show the axis and
take a setpoint or a torque command, clocked in lockstep by a ``Step(n)`` method or paced in
real time.

The plant is a :class:`twin.core.twin.Twin`; what drives it each control period is either the
scenario's own controller tracking ``Setpoint`` (``ControlSource = "scenario"``) or the
client's ``TorqueCommand`` (``"external"``), held for the period. Written values are checked
by a value setter per variable (asyncua's hook for validation): a rejected write raises an OPC
UA status code back to the client and changes nothing. Authentication uses asyncua's user
manager and a permission ruleset: anonymous sessions may read and browse but not write or call.

asyncua is an optional dependency (the ``[opcua]`` extra): only this module imports it.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import math
import time
from dataclasses import dataclass
from urllib.parse import urlparse

from asyncua import Server, ua
from asyncua.crypto.permission_rules import SimpleRoleRuleset, User, UserRole
from asyncua.server.user_managers import UserManager

from twin.core.loop import ClosedLoop
from twin.core.runner import Prepared
from twin.core.wormgear import MODE_NAMES

DEFAULT_ENDPOINT = "opc.tcp://127.0.0.1:4840/a-axis/"
NAMESPACE_URI = "urn:a-axis-twin"
SOURCES = ("scenario", "external")
MAX_STEPS_PER_CALL = 10_000_000


# -- units (UNECE codes, as OPC UA Part 8 asks) ------------------------------------------------
UNECE_URI = "http://www.opcfoundation.org/UA/units/un/cefact"


def eu_information(code: str, symbol: str, name: str) -> ua.EUInformation:
    """EUInformation of a UNECE unit (UnitId: the code's characters, 8 bits each)."""
    unit_id = 0
    for ch in code:
        unit_id = (unit_id << 8) | ord(ch)
    return ua.EUInformation(NamespaceUri=UNECE_URI, UnitId=unit_id,
                            DisplayName=ua.LocalizedText(symbol),
                            Description=ua.LocalizedText(name))


UNITS = {
    "rad": eu_information("C81", "rad", "radian"),
    "rad/s": eu_information("2A", "rad/s", "radian per second"),
    "rad/s²": eu_information("2B", "rad/s²", "radian per second squared"),
    "Nm": eu_information("NU", "N·m", "newton metre"),
    "s": eu_information("SEC", "s", "second"),
}

# name: (unit or None, description); strings have no unit
OUTPUTS = {
    "ActualPosition": ("rad", "encoder angle of the A-axis (what a controller measures)"),
    "ActualVelocity": ("rad/s", "velocity estimate of the A-axis (what a controller measures)"),
    "SetpointVelocity": ("rad/s", "reference velocity: the scenario's, 0 once Setpoint is written"),
    "SetpointAcceleration": ("rad/s²", "reference acceleration: the scenario's, 0 once Setpoint "
                                       "is written"),
    "AppliedTorque": ("Nm", "motor torque applied in the last control period (saturated)"),
    "SimTime": ("s", "simulated time of the current control instant"),
    "Mode": (None, "power flow of the worm gear: stuck, fwd or back"),
    "Status": (None, "running, done (the scenario's duration reached) or diverged: <why>"),
}
INPUTS = {
    "Setpoint": ("rad", "reference angle x_d tracked by the scenario's controller; follows the "
                        "scenario's reference until written"),
    "TorqueCommand": ("Nm", "motor torque applied while ControlSource is external"),
    "ControlSource": (None, "scenario (the scenario's controller tracks Setpoint) or external "
                            "(TorqueCommand is applied)"),
}


def is_loopback(endpoint: str) -> bool:
    """True when the endpoint's host is a loopback address (names other than localhost: no)."""
    host = urlparse(endpoint).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# -- authentication ----------------------------------------------------------------------------
class PasswordUsers(UserManager):
    """One user name and password; anonymous sessions become read-only (UserRole.Anonymous)."""

    def __init__(self, name: str, password: str):
        self._name = name.encode()
        self._password = password.encode()

    def get_user(self, iserver, username=None, password=None, certificate=None):
        if username is None:       # an anonymous (or certificate) token: read-only
            return User(role=UserRole.Anonymous)
        ok_name = hmac.compare_digest(str(username or "").encode(), self._name)
        pw = password if isinstance(password, bytes) else str(password or "").encode()
        ok_pw = hmac.compare_digest(pw, self._password)
        return User(role=UserRole.User, name=username) if ok_name and ok_pw else None


class ReadOnlyAnonymous(SimpleRoleRuleset):
    """asyncua's role ruleset, with anonymous sessions allowed everything but Write and Call."""

    def __init__(self):
        super().__init__()
        denied = {ua.NodeId(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary),
                  ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)}
        self._permission_dict[UserRole.Anonymous] = self._permission_dict[UserRole.User] - denied


@dataclass
class Auth:
    user: str
    password: str


# -- the server --------------------------------------------------------------------------------
def refusal(code: int, why: str) -> ua.UaStatusCodeError:
    """The error a value setter raises to refuse a write: asyncua sends ``code`` back to the
    client as the service result; ``why`` is kept on the exception for the server's log."""
    err = ua.UaStatusCodeError(code)
    err.why = why
    return err


class AxisServer:
    """One twin behind an OPC UA endpoint.

    ``await start()`` binds the endpoint; ``await run_realtime(stop)`` paces the twin (else the
    client clocks it with ``Step(n)``); ``await stop()`` closes the endpoint; ``result()`` is
    the Result of the run since the last reset.
    """

    def __init__(self, prep: Prepared, endpoint: str = DEFAULT_ENDPOINT,
                 realtime: float | None = None, auth: Auth | None = None):
        self.prep = prep
        self.endpoint = endpoint
        self.realtime = realtime is not None        # else lockstep
        self.factor = float(realtime) if realtime is not None else 1.0
        self.pacer = None                           # twin.faces.realtime.Pacer of the current run
        self.auth = auth
        self.loop = ClosedLoop.of(prep)
        self.twin = self.loop.twin
        self.torque_limit = self.loop.torque_limit     # Nm (inf: unlimited)
        self.setpoint_range = tuple(self.twin.plant.joint_range)
        self.source = "scenario"
        self.torque_command = 0.0
        self.k = 0                             # control periods since the last reset
        self.epoch = 0                         # resets so far
        self.refused: list[str] = []           # why writes were refused (the server's log)
        self._wall = 0.0
        self._server: Server | None = None
        self._nodes: dict[str, object] = {}
        self._reset()

    # -- the twin ------------------------------------------------------------------------------
    @property
    def setpoint(self) -> float | None:
        """rad, written by a client (else None: the scenario's reference)."""
        return self.loop.setpoint

    @setpoint.setter
    def setpoint(self, x: float | None) -> None:
        self.loop.setpoint = x

    @property
    def applied(self) -> float:
        """Nm, the torque of the last period (saturated)."""
        return self.loop.applied_torque

    def _reset(self) -> None:
        self.obs = self.loop.reset()
        self.setpoint = None
        self.k = 0
        self.epoch += 1
        self._wall = 0.0
        self.pacer = None

    def advance(self, n: int) -> int:
        """Run up to ``n`` control periods (fewer once the run is done); the number run.

        The inputs cannot change during the call (the server's event loop runs it whole), so
        the source and the command are read once."""
        loop = self.loop
        command = self.torque_command if self.source == "external" else None
        done = 0
        t0 = time.perf_counter()
        while done < n and not loop.done:
            loop.step(command)
            done += 1
        self.k += done
        self.obs = loop.obs
        self._wall += time.perf_counter() - t0
        return done

    def status_text(self) -> str:
        loop = self.loop
        if loop.status != "ok":
            return f"{loop.status}: {loop.message}"
        return "done" if loop.done else "running"

    def result(self):
        """The Result of the run since the last Reset (up to where it stands). Its wall time
        is the twin's own computing time in lockstep, the paced time in real time."""
        wall = self.pacer.t_wall if self.pacer is not None else self._wall
        return self.loop.result(wall)

    def timing(self) -> dict:
        """How the run was clocked, for metrics.json: in real time, the pacing figures of
        ``a-axis run --realtime`` (lateness_max_s, lateness_p99_s, overruns, ...)."""
        if not self.realtime:
            return {"clock": "lockstep"}
        if self.pacer is None:
            from twin.faces.realtime import Pacer
            return {"clock": "realtime", **Pacer(self.factor).metrics()}
        return {"clock": "realtime", **self.pacer.metrics()}

    # -- OPC UA --------------------------------------------------------------------------------
    async def start(self) -> None:
        server = Server(user_manager=PasswordUsers(self.auth.user, self.auth.password)
                        if self.auth else None)
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name("A-axis digital twin")
        server.allow_remote_admin(False)
        if self.auth:
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity],
                                       permission_ruleset=ReadOnlyAnonymous())
            server.set_identity_tokens([ua.AnonymousIdentityToken, ua.UserNameIdentityToken])
        else:
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace(NAMESPACE_URI)
        axis = await server.nodes.objects.add_object(ua.NodeId("AAxis", idx), f"{idx}:AAxis")
        nodes = self._nodes
        for name, (unit, doc) in OUTPUTS.items():
            nodes[name] = await self._variable(server, axis, idx, name, unit, doc, False)
        for name, (unit, doc) in INPUTS.items():
            nodes[name] = await self._variable(server, axis, idx, name, unit, doc, True)
            server.set_attribute_value_setter(nodes[name].nodeid, self._setter(name))
        n_arg = ua.Argument(Name="n", DataType=ua.NodeId(ua.ObjectIds.UInt32), ValueRank=-1,
                            Description=ua.LocalizedText("control periods to advance"))
        done_arg = ua.Argument(Name="advanced", DataType=ua.NodeId(ua.ObjectIds.UInt32),
                               ValueRank=-1, Description=ua.LocalizedText(
                                   "control periods advanced (fewer once the run is done)"))
        await axis.add_method(ua.NodeId("Reset", idx), f"{idx}:Reset", self._m_reset, [], [])
        await axis.add_method(ua.NodeId("Step", idx), f"{idx}:Step", self._m_step,
                              [n_arg], [done_arg])
        self._server = server
        await self._publish()
        await server.start()

    async def _variable(self, server, axis, idx, name, unit, doc, writable):
        initial = {"Mode": "stuck", "Status": "running", "ControlSource": "scenario"}
        if name in initial:
            var = await axis.add_variable(ua.NodeId(name, idx), f"{idx}:{name}",
                                          ua.Variant(initial[name], ua.VariantType.String))
        else:
            var = await axis.add_variable(ua.NodeId(name, idx), f"{idx}:{name}",
                                          ua.Variant(0.0, ua.VariantType.Double))
        await var.write_attribute(ua.AttributeIds.Description,
                                  ua.DataValue(ua.Variant(ua.LocalizedText(doc))))
        if unit is not None:
            await var.add_property(ua.NodeId(f"{name}.EngineeringUnits", idx),
                                   ua.QualifiedName("EngineeringUnits", 0), UNITS[unit],
                                   datatype=ua.NodeId(ua.ObjectIds.EUInformation))
            rng = {"Setpoint": self.setpoint_range,
                   "TorqueCommand": (-self.torque_limit, self.torque_limit)}.get(name)
            if rng is not None and all(math.isfinite(x) for x in rng):
                await var.add_property(ua.NodeId(f"{name}.EURange", idx),
                                       ua.QualifiedName("EURange", 0),
                                       ua.Range(Low=rng[0], High=rng[1]),
                                       datatype=ua.NodeId(ua.ObjectIds.Range))
        if writable:
            await var.set_writable(True)
        return var

    def _setter(self, name: str):
        """The value setter of an input: check, then store (else raise a status code)."""
        check = getattr(self, f"_check_{name}")

        def setter(node, attr, value: ua.DataValue):
            v = value.Value
            if not self._internal:
                try:
                    if v is None or v.Value is None:
                        raise refusal(ua.StatusCodes.BadTypeMismatch, f"{name}: no value")
                    check(v)
                except ua.UaStatusCodeError as e:
                    self.refused.append(getattr(e, "why", str(e)))
                    raise
            node.attributes[attr].value = value
        return setter

    _internal = False

    def _check_Setpoint(self, v: ua.Variant) -> None:
        x = self._double(v, "Setpoint")
        lo, hi = self.setpoint_range
        if not lo <= x <= hi:
            raise refusal(ua.StatusCodes.BadOutOfRange,
                          f"Setpoint {x} rad outside [{lo:.6g}, {hi:.6g}] rad")
        self.setpoint = x

    def _check_TorqueCommand(self, v: ua.Variant) -> None:
        x = self._double(v, "TorqueCommand")
        if not abs(x) <= self.torque_limit:
            raise refusal(ua.StatusCodes.BadOutOfRange,
                          f"TorqueCommand {x} Nm beyond the limit ±{self.torque_limit:g} Nm")
        self.torque_command = x

    def _check_ControlSource(self, v: ua.Variant) -> None:
        if v.VariantType != ua.VariantType.String or not isinstance(v.Value, str):
            raise refusal(ua.StatusCodes.BadTypeMismatch, "ControlSource must be a String")
        if v.Value not in SOURCES:
            raise refusal(ua.StatusCodes.BadOutOfRange,
                          f"ControlSource {v.Value!r} is not one of {', '.join(SOURCES)}")
        self.source = v.Value

    @staticmethod
    def _double(v: ua.Variant, name: str) -> float:
        if v.VariantType != ua.VariantType.Double or isinstance(v.Value, bool) \
                or not isinstance(v.Value, float):
            raise refusal(ua.StatusCodes.BadTypeMismatch, f"{name} must be a Double")
        if not math.isfinite(v.Value):
            raise refusal(ua.StatusCodes.BadOutOfRange, f"{name} must be finite, got {v.Value}")
        return v.Value

    async def _publish(self) -> None:
        """Show the current control instant on the variables."""
        obs, nodes, server = self.obs, self._nodes, self._server
        m = obs.measurement
        tau = self.applied
        overridden = self.setpoint is not None
        values = (("ActualPosition", m.theta), ("ActualVelocity", m.theta_dot),
                  ("SetpointVelocity", 0.0 if overridden else m.xd_dot),
                  ("SetpointAcceleration", 0.0 if overridden else m.xd_ddot),
                  ("AppliedTorque", tau), ("SimTime", obs.t))
        for name, x in values:
            await server.write_attribute_value(
                nodes[name].nodeid, ua.DataValue(ua.Variant(float(x), ua.VariantType.Double)))
        for name, s in (("Mode", MODE_NAMES[obs.mode]), ("Status", self.status_text())):
            await server.write_attribute_value(
                nodes[name].nodeid, ua.DataValue(ua.Variant(s, ua.VariantType.String)))
        if not overridden:
            self._internal = True
            try:
                await server.write_attribute_value(
                    nodes["Setpoint"].nodeid,
                    ua.DataValue(ua.Variant(float(m.x_d), ua.VariantType.Double)))
            finally:
                self._internal = False

    async def _m_reset(self, parent):
        self._reset()
        await self._publish()
        return []

    async def _m_step(self, parent, *args):
        if self.realtime:
            return ua.StatusCode(ua.StatusCodes.BadInvalidState)  # the clock paces the twin
        if len(args) != 1:
            return ua.StatusCode(ua.StatusCodes.BadArgumentsMissing if not args
                                 else ua.StatusCodes.BadTooManyArguments)
        v = args[0]
        if v.VariantType != ua.VariantType.UInt32:
            return ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadInvalidArgument),
                                       InputArgumentResults=[
                                           ua.StatusCode(ua.StatusCodes.BadTypeMismatch)])
        n = int(v.Value)
        if not 1 <= n <= MAX_STEPS_PER_CALL:
            return ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadInvalidArgument),
                                       InputArgumentResults=[
                                           ua.StatusCode(ua.StatusCodes.BadOutOfRange)])
        if self.loop.done:
            return ua.StatusCode(ua.StatusCodes.BadInvalidState)  # call Reset()
        k = self.advance(n)
        await self._publish()
        return [ua.Variant(k, ua.VariantType.UInt32)]

    async def run_realtime(self, stop: asyncio.Event) -> None:
        """Pace the twin: one control period per dt_control / factor of wall time, sampling
        the inputs at each control instant; a late instant is run at once (none is skipped).
        A Reset restarts the clock at t = 0. The waiting is asyncio's (the server answers
        meanwhile) up to the last ``SPIN_S`` before a deadline; the rest, and the lateness
        figures, are those of ``a-axis run --realtime`` (twin.faces.realtime.Pacer)."""
        from twin.faces.realtime import SPIN_S, Pacer
        dt = self.twin.dt_control
        epoch = None
        while not stop.is_set():
            if self.loop.done:
                await _wait(stop, 0.05)
                continue
            if self.epoch != epoch:
                epoch = self.epoch
                self.pacer = Pacer(self.factor)
                self.pacer.start(0.0)
            t = self.k * dt
            ahead = self.pacer.start_wall + t / self.factor - time.perf_counter() - SPIN_S
            if ahead > 0:
                await _wait(stop, ahead)
                if stop.is_set() or self.epoch != epoch:
                    continue
            self.pacer.wait(t)
            self.advance(1)
            await self._publish()

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.stop()
            self._server = None


async def _wait(event: asyncio.Event, seconds: float) -> None:
    try:
        await asyncio.wait_for(event.wait(), timeout=max(seconds, 0.0))
    except asyncio.TimeoutError:
        pass


async def serve_until(server: AxisServer, stop: asyncio.Event, on_ready=None) -> None:
    """Start the server, run it (paced, in real time) until ``stop`` is set, then close it."""
    await server.start()
    try:
        if on_ready is not None:
            on_ready()
        if server.realtime:
            await server.run_realtime(stop)
        else:
            await stop.wait()
    finally:
        await server.stop()


def run_server(server: AxisServer, on_ready=None) -> None:
    """Serve until SIGINT or SIGTERM (then return normally, the endpoint closed)."""
    import signal

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            await serve_until(server, stop, on_ready)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    asyncio.run(main())
