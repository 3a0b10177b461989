"""The twin as an OPC UA server (asyncua): an ``AAxis`` object whose variables show the axis and
take a setpoint or a torque command, clocked in lockstep by a ``Step(n)`` method or paced in
real time from a client's ``Start()``.

The server drives the scenario's closed loop (:class:`twin.core.loop.ClosedLoop`): each
control period either the scenario's own controller tracks ``Setpoint`` (``ControlSource =
"scenario"``) or the client's ``TorqueCommand`` (``"external"``) is applied, held for the
period (the loop's saturation, encoder and rows). A run longer than one window of the twin
(Twin.window_periods) hands each full window to ``sink`` and drops it, so the server's memory
does not grow with the run. The address space and the
checking of writes, item by item, are :mod:`twin.faces.opcua_space`'s; the identity,
certificate, security policies and login :mod:`twin.faces.opcua_security`'s.

asyncua is an optional dependency (the ``[opcua]`` extra): only these three modules import it.
"""

from __future__ import annotations

import asyncio
import math
import time
from urllib.parse import urlparse

from asyncua import Server, ua

from twin.core.loop import ClosedLoop, joined
from twin.core.runner import Prepared
from twin.core.wormgear import MODE_NAMES
from twin.faces.opcua_security import (Auth, Security, SecurityError, identity, is_loopback,
                                       policies, secure)
from twin.faces.opcua_space import INPUTS, NAMESPACE_URI, OUTPUTS, Limits, Space

__all__ = ["AxisServer", "Auth", "Security", "SecurityError", "serve_until", "run_server",
           "is_loopback", "policies", "NAMESPACE_URI", "DEFAULT_ENDPOINT", "INPUTS", "OUTPUTS"]

DEFAULT_ENDPOINT = "opc.tcp://127.0.0.1:4840/a-axis/"
MAX_STEPS_PER_CALL = 10_000_000
SLICE_S = 0.02       # s of computing in one go within Step(n): then the server answers others


def _arg(name: str, doc: str) -> ua.Argument:
    return ua.Argument(Name=name, DataType=ua.NodeId(ua.ObjectIds.UInt32), ValueRank=-1,
                       Description=ua.LocalizedText(doc))


def _bad(code: int, *inputs: int) -> ua.CallMethodResult:
    return ua.CallMethodResult(StatusCode=ua.StatusCode(code),
                               InputArgumentResults=[ua.StatusCode(c) for c in inputs])


class AxisServer:
    """One twin behind an OPC UA endpoint.

    ``await start()`` binds the endpoint (``url`` is then the endpoint with its real port);
    ``await run_realtime(stop)`` paces the twin (else the client clocks it with ``Step(n)``);
    ``await stop()`` closes the endpoint; ``result()`` is the Result of the run since the last
    reset. ``security``: where the certificate is (:class:`Security`); a SecurityError if it
    cannot be made or read. ``sink(partial Result)`` takes each full window of a long run
    (else the windows are kept and joined by ``result()``); ``on_reset()`` is told when a
    Reset() drops the run so far. A sink that cannot take a window (an OSError) ends the
    serving (``write_error``).
    """

    def __init__(self, prep: Prepared, endpoint: str = DEFAULT_ENDPOINT,
                 realtime: float | None = None, auth: Auth | None = None,
                 security: Security | None = None, sink=None, on_reset=None):
        self.prep = prep
        self.endpoint = self.url = endpoint
        self.realtime = realtime is not None        # else lockstep
        self.factor = float(realtime) if realtime is not None else 1.0
        self.pacer = None                           # twin.faces.realtime.Pacer of the current run
        self.auth = auth
        self.security = security or Security()
        self.identity = identity(self.security, endpoint)
        self.loop = ClosedLoop.of(prep)
        self.twin = self.loop.twin
        self.torque_limit = self.loop.torque_limit     # Nm (inf: unlimited)
        self.sink, self.on_reset = sink, on_reset
        self.write_error: OSError | None = None    # the sink could not take a window
        self._stop: asyncio.Event | None = None    # start()'s stop (serve_until's)
        self._window = self.twin.window_periods if self.twin.windowed else 0
        self.setpoint_range = tuple(self.twin.plant.joint_range)
        self.space = Space(Limits(self.setpoint_range, self.torque_limit), self._apply,
                           guarded=auth is not None)
        self.refused = self.space.refused      # why writes were refused (the server's log)
        self.source = "scenario"
        self.torque_command = 0.0
        self.setpoint: float | None = None     # written by a client, else the scenario's
        self.k = 0                             # control periods since the last reset
        self.epoch = 0                         # resets so far
        self.started = not self.realtime       # real time: the clock runs from Start/Reset
        self._go: asyncio.Event | None = None  # set by Start/Reset (real time)
        self._halt: asyncio.Event | None = None
        self._stepping: asyncio.Lock | None = None
        self._wall = 0.0
        self._server: Server | None = None
        self._reset()

    # -- the twin ------------------------------------------------------------------------------
    def _reset(self) -> None:
        self.obs = self.loop.reset()
        self.setpoint = None
        self.k = 0
        self._parts: list = []                 # full windows nobody took (no sink)
        self.epoch += 1
        self._wall = 0.0
        self.pacer = None

    @property
    def applied(self) -> float:
        """Nm, the torque held over the last period (saturated)."""
        return self.loop.applied_torque

    def _apply(self, name: str, value) -> None:
        """An accepted write of an input (from the write gate)."""
        if name == "Setpoint":
            self.setpoint = value
        elif name == "TorqueCommand":
            self.torque_command = value
        else:
            self.source = value

    def inputs(self) -> tuple:
        """(source, torque command Nm, setpoint rad or None) as they stand."""
        return self.source, self.torque_command, self.setpoint

    def advance(self, n: int, inputs: tuple | None = None, budget_s: float = math.inf) -> int:
        """Run up to ``n`` control periods of the loop with ``inputs`` (default: as they
        stand), fewer once the run is done or ``budget_s`` of wall time is spent; the number
        run. A full window is handed to the sink (or kept) and dropped."""
        loop, window = self.loop, self._window
        source, tau, sp = inputs or self.inputs()
        command = tau if source == "external" else None
        loop.setpoint = sp
        done = 0
        clock = time.perf_counter
        t0 = clock()
        until = t0 + budget_s
        while done < n and not loop.done:
            loop.step(command)
            done += 1
            self.k += 1
            if window and self.k % window == 0 and not loop.done:
                self._hand_on()
            if clock() > until:
                break
        self.obs = loop.obs
        self._wall += clock() - t0
        return done

    def _hand_on(self) -> None:
        part = self.loop.result(self._wall)
        if self.sink is None:
            self._parts.append(part)
        elif self.write_error is None:
            try:
                self.sink(part)
            except OSError as e:      # a full disk, say: the run cannot be kept, so it ends
                self.write_error = e
                if self._stop is not None:
                    self._stop.set()
        self.loop.flush()

    def status_text(self) -> str:
        loop = self.loop
        if loop.status != "ok":
            return f"{loop.status}: {loop.message}"
        if not self.started:
            return "waiting"
        return "done" if loop.done else "running"

    def result(self):
        """The Result of the run since the last Reset (up to where it stands). Its wall time
        is the twin's own computing time in lockstep, the paced time in real time."""
        wall = self.pacer.t_wall if self.pacer is not None else self._wall
        last = self.loop.result(wall)
        return joined(self._parts + [last]) if self._parts else last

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
    async def start(self, stop: asyncio.Event | None = None) -> None:
        """Bind the endpoint (an OSError if it cannot be). ``stop``, if given, is set by the
        server when the run cannot go on (its sink could not take a window): the event
        whoever serves it waits on (serve_until's)."""
        self._stop = stop
        from twin.faces.opcua_security import PasswordUsers
        self._go, self._halt, self._stepping = asyncio.Event(), asyncio.Event(), asyncio.Lock()
        server = Server(user_manager=PasswordUsers(self.auth.user, self.auth.password)
                        if self.auth else None)
        await server.init()
        server.set_endpoint(self.endpoint)
        server.allow_remote_admin(False)
        await secure(server, self.endpoint, self.identity, self.security, self.auth)
        n_arg = _arg("n", "control periods to advance")
        done_arg = _arg("advanced", "control periods advanced (fewer once the run is done)")
        await self.space.build(server, {"Reset": (self._m_reset, [], []),
                                        "Step": (self._m_step, [n_arg], [done_arg]),
                                        "Start": (self._m_start, [], [])})
        self._server = server
        await self._publish()
        await server.start()
        port = server.bserver.port if server.bserver is not None else None
        url = urlparse(self.endpoint)
        if port and url.port != port:
            host = f"[{url.hostname}]" if ":" in (url.hostname or "") else url.hostname
            self.url = url._replace(netloc=f"{host}:{port}").geturl()

    async def _publish(self) -> None:
        """Show the current control instant on the variables."""
        obs = self.obs
        m = obs.measurement
        overridden = self.setpoint is not None
        values = {"ActualPosition": m.theta, "ActualVelocity": m.theta_dot,
                  "SetpointVelocity": 0.0 if overridden else m.xd_dot,
                  "SetpointAcceleration": 0.0 if overridden else m.xd_ddot,
                  "AppliedTorque": self.applied, "SimTime": obs.t,
                  "Mode": MODE_NAMES[obs.mode], "Status": self.status_text()}
        values = {k: (v if isinstance(v, str) else float(v)) for k, v in values.items()}
        if not overridden:
            values["Setpoint"] = float(m.x_d)
        await self.space.publish(values)

    async def _m_reset(self, parent, *args):
        if args:
            return _bad(ua.StatusCodes.BadTooManyArguments)
        self._reset()
        if self.on_reset is not None:
            self.on_reset()
        self.started = True
        self._go.set()
        await self._publish()
        return []

    async def _m_start(self, parent, *args):
        """Real time: start the clock (from where the twin stands; again: no effect)."""
        if args:
            return _bad(ua.StatusCodes.BadTooManyArguments)
        if not self.realtime:
            return ua.StatusCode(ua.StatusCodes.BadInvalidState)   # Step(n) clocks it
        if not self.started:
            self.started = True
            self._go.set()
            await self._publish()
        return []

    async def _m_step(self, parent, *args):
        if self.realtime:
            return ua.StatusCode(ua.StatusCodes.BadInvalidState)  # the clock paces the twin
        if len(args) != 1:
            return _bad(ua.StatusCodes.BadArgumentsMissing if not args
                        else ua.StatusCodes.BadTooManyArguments)
        v = args[0]
        if v.VariantType != ua.VariantType.UInt32 or not isinstance(v.Value, int) \
                or isinstance(v.Value, bool):
            return _bad(ua.StatusCodes.BadInvalidArgument, ua.StatusCodes.BadTypeMismatch)
        n = v.Value
        if not 1 <= n <= MAX_STEPS_PER_CALL:
            return _bad(ua.StatusCodes.BadInvalidArgument, ua.StatusCodes.BadOutOfRange)
        if self.loop.done:
            return ua.StatusCode(ua.StatusCodes.BadInvalidState)  # call Reset()
        k = await self._run_periods(n)
        return [ua.Variant(k, ua.VariantType.UInt32)]

    async def _run_periods(self, n: int) -> int:
        """Up to ``n`` periods with the inputs as they stand now, in slices of SLICE_S between
        which the server answers (a Reset or a stop ends the call: the periods run so far)."""
        async with self._stepping:
            inputs, epoch, done = self.inputs(), self.epoch, 0
            while done < n and not self.loop.done and not self._halt.is_set() \
                    and self.epoch == epoch:
                done += self.advance(n - done, inputs, SLICE_S)
                await self._publish()
                if done < n:
                    await asyncio.sleep(0)
            return done

    async def run_realtime(self, stop: asyncio.Event) -> None:
        """Pace the twin from a client's Start() or Reset(): one control period per
        dt_control / factor of wall time, sampling the inputs at each control instant; a late
        instant is run at once (none is skipped). A Reset restarts the clock at t = 0. The
        waiting is asyncio's (the server answers meanwhile) up to the last ``SPIN_S`` before a
        deadline; the rest, and the lateness figures, are those of ``a-axis run --realtime``
        (twin.faces.realtime.Pacer)."""
        from twin.faces.realtime import SPIN_S, Pacer
        dt = self.twin.dt_control
        epoch = None
        while not stop.is_set():
            if not self.started or self.loop.done:
                self._go.clear()
                await _wait_any((stop, self._go), 0.5)
                continue
            if self.epoch != epoch or self.pacer is None:
                epoch = self.epoch
                self.pacer = Pacer(self.factor)
                self.pacer.start(self.k * dt)
            t = self.k * dt
            ahead = self.pacer.start_wall + t / self.factor - time.perf_counter() - SPIN_S
            if ahead > 0:
                await _wait_any((stop,), ahead)
                if stop.is_set() or self.epoch != epoch:
                    continue
            self.pacer.wait(t)
            self.advance(1)
            await self._publish()

    async def stop(self) -> None:
        if self._halt is not None:
            self._halt.set()
        if self._server is not None:
            await self._server.stop()
            self._server = None

    async def endpoints(self) -> list:
        """The endpoints the server offers (its GetEndpoints answer)."""
        return await self._server.get_endpoints()


async def _wait_any(events, seconds: float) -> None:
    """Until one of ``events`` is set or ``seconds`` have passed."""
    waits = [asyncio.ensure_future(e.wait()) for e in events]
    try:
        await asyncio.wait(waits, timeout=max(seconds, 0.0), return_when=asyncio.FIRST_COMPLETED)
    finally:
        for w in waits:
            w.cancel()


async def serve_until(server: AxisServer, stop: asyncio.Event, on_ready=None) -> None:
    """Start the server, run it (paced, in real time) until ``stop`` is set, then close it.
    A Step(n) running when ``stop`` is set ends within one slice (SLICE_S)."""
    await server.start(stop)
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
