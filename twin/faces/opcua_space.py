"""The address space of the OPC UA server: the ``AAxis`` object, its variables (with units and
ranges) and methods, and the write gate that checks what clients write, item by item.

The write gate: every writable variable has a value setter and a value callback (asyncua's
hooks), so its value lives here, not in asyncua's node storage. Before a Write request is
applied (asyncua's PreWrite callback) each of its items addressed to an input is checked (type,
range, the session's right to write); a refused item changes nothing and, once asyncua has
answered the request (PostWrite), its status code in the Write response is the refusal's
(BadOutOfRange, BadTypeMismatch, BadUserAccessDenied) while the other items are applied and
reported Good, as the Write service of OPC UA Part 4 has it. Under a login an anonymous
session writes nothing (each item BadUserAccessDenied) and its reads show UserAccessLevel
without write and UserExecutable false.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from asyncua import ua
from asyncua.common.callback import CallbackType
from asyncua.crypto.permission_rules import UserRole

NAMESPACE_URI = "urn:a-axis-twin"
SOURCES = ("scenario", "external")
SHOWN_CHARS = 60            # characters of a refused value kept in the server's log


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
    "Status": (None, "waiting (real time, until Start or Reset), running, done (the "
                     "scenario's duration reached) or diverged: <why>"),
}
INPUTS = {
    "Setpoint": ("rad", "reference angle x_d tracked by the scenario's controller; follows the "
                        "scenario's reference until written"),
    "TorqueCommand": ("Nm", "motor torque applied while ControlSource is external"),
    "ControlSource": (None, "scenario (the scenario's controller tracks Setpoint) or external "
                            "(TorqueCommand is applied)"),
}
STRINGS = {"Mode": "stuck", "Status": "running", "ControlSource": "scenario"}


def shown(value, n: int = SHOWN_CHARS) -> str:
    """``repr(value)``, cut to ``n`` characters (a refused value may be 100 000 long)."""
    r = repr(value)
    return r if len(r) <= n else f"{r[:n]}… ({len(r)} characters)"


class Refused(Exception):
    """An item of a Write refused: its status code and why (for the server's log)."""

    def __init__(self, code: int, why: str):
        super().__init__(why)
        self.code, self.why = code, why


@dataclass(frozen=True)
class Limits:
    setpoint: tuple[float, float]       # rad
    torque: float                       # Nm (inf: none)


def checked(name: str, dv: ua.DataValue, lim: Limits):
    """The value of a write of ``dv`` to input ``name`` (a float or a str), else Refused."""
    if dv is None or (dv.StatusCode is not None and dv.StatusCode.is_bad()):
        raise Refused(ua.StatusCodes.BadTypeMismatch, f"{name}: a value with a bad status")
    v = dv.Value
    if v is None or v.Value is None:
        raise Refused(ua.StatusCodes.BadTypeMismatch, f"{name}: no value")
    if name == "ControlSource":
        if v.VariantType != ua.VariantType.String or not isinstance(v.Value, str):
            raise Refused(ua.StatusCodes.BadTypeMismatch,
                          f"ControlSource must be a String, got {shown(v.Value)}")
        if v.Value not in SOURCES:
            raise Refused(ua.StatusCodes.BadOutOfRange, f"ControlSource {shown(v.Value)} is "
                          f"not one of {', '.join(SOURCES)}")
        return v.Value
    if v.VariantType != ua.VariantType.Double or not isinstance(v.Value, float):
        raise Refused(ua.StatusCodes.BadTypeMismatch,
                      f"{name} must be a Double, got {shown(v.Value)} ({v.VariantType.name})")
    x = v.Value
    if not math.isfinite(x):
        raise Refused(ua.StatusCodes.BadOutOfRange, f"{name} must be finite, got {x}")
    if name == "Setpoint":
        lo, hi = lim.setpoint
        if not lo <= x <= hi:
            raise Refused(ua.StatusCodes.BadOutOfRange,
                          f"Setpoint {x!r} rad outside [{lo:.6g}, {hi:.6g}] rad")
    elif not abs(x) <= lim.torque:
        raise Refused(ua.StatusCodes.BadOutOfRange,
                      f"TorqueCommand {x!r} Nm beyond the limit ±{lim.torque:g} Nm")
    return x


def _dv(x) -> ua.DataValue:
    vt = ua.VariantType.String if isinstance(x, str) else ua.VariantType.Double
    return ua.DataValue(ua.Variant(x, vt))


class Space:
    """The AAxis object of one server: ``await build(server, methods)``, then ``publish`` the
    outputs; ``apply(name, value)`` is called with each accepted write of an input."""

    def __init__(self, limits: Limits, apply, guarded: bool):
        self.limits = limits
        self.apply = apply              # (name, value) -> None
        self.guarded = guarded          # a login is configured: anonymous sessions read only
        self.refused: list[str] = []    # why items were refused (the server's log)
        self.values = {name: _dv(STRINGS.get(name, 0.0)) for name in INPUTS}
        self.nodes: dict[str, object] = {}
        self.idx = 0
        self._by_id: dict = {}          # input NodeId -> name
        self._pending: dict[int, dict] = {}     # id(request) -> {item index: status code}
        self._skip: dict[int, ua.Variant] = {}  # id(variant) of refused items -> the variant
        self._internal = False
        self._server = None
        self._shown: dict = {}          # name -> the value publish() last wrote (its bits)
        self._written: set = set()      # inputs a client wrote since (publish writes them anew)

    async def build(self, server, methods: dict) -> None:
        """The namespace, AAxis and its variables; ``methods``: name -> (handler, input
        arguments, output arguments)."""
        self._server = server
        idx = self.idx = await server.register_namespace(NAMESPACE_URI)
        axis = await server.nodes.objects.add_object(ua.NodeId("AAxis", idx), f"{idx}:AAxis")
        self.axis = axis
        for name, (unit, doc) in {**OUTPUTS, **INPUTS}.items():
            self.nodes[name] = await self._variable(axis, name, unit, doc)
        for name in INPUTS:
            nid = self.nodes[name].nodeid
            self._by_id[nid] = name
            await self.nodes[name].set_writable(True)
            server.set_attribute_value_setter(nid, self._setter(name))
            server.set_attribute_value_callback(nid, self._reader(name))
        for name, (handler, args_in, args_out) in methods.items():
            await axis.add_method(ua.NodeId(name, idx), f"{idx}:{name}", handler, args_in,
                                  args_out)
        server.subscribe_server_callback(CallbackType.PreWrite, self._pre_write)
        server.subscribe_server_callback(CallbackType.PostWrite, self._post_write)
        if self.guarded:
            server.subscribe_server_callback(CallbackType.PostRead, self._post_read)

    async def _variable(self, axis, name, unit, doc):
        idx = self.idx
        var = await axis.add_variable(ua.NodeId(name, idx), f"{idx}:{name}",
                                      _dv(STRINGS.get(name, 0.0)).Value)
        await var.write_attribute(ua.AttributeIds.Description,
                                  ua.DataValue(ua.Variant(ua.LocalizedText(doc))))
        if unit is None:
            return var
        await var.add_property(ua.NodeId(f"{name}.EngineeringUnits", idx),
                               ua.QualifiedName("EngineeringUnits", 0), UNITS[unit],
                               datatype=ua.NodeId(ua.ObjectIds.EUInformation))
        lim = self.limits
        rng = {"Setpoint": lim.setpoint, "TorqueCommand": (-lim.torque, lim.torque)}.get(name)
        if rng is not None and all(math.isfinite(x) for x in rng):
            await var.add_property(ua.NodeId(f"{name}.EURange", idx),
                                   ua.QualifiedName("EURange", 0),
                                   ua.Range(Low=rng[0], High=rng[1]),
                                   datatype=ua.NodeId(ua.ObjectIds.Range))
        return var

    async def publish(self, values: dict) -> None:
        """Show ``values`` (name -> float or str) on the variables (subscribers told); a value
        equal to the one shown is not written again (a real-time period's work is mostly this).
        An input among them is the server's own value (no check)."""
        server, shown_now = self._server, self._shown
        self._internal = True
        try:
            for name, x in values.items():
                key = x if isinstance(x, str) else x.hex()      # bits: -0.0 is not 0.0
                if shown_now.get(name) == key and name not in self._written:
                    continue
                await server.write_attribute_value(self.nodes[name].nodeid, _dv(x))
                shown_now[name] = key
                self._written.discard(name)
        finally:
            self._internal = False

    # -- the write gate ------------------------------------------------------------------------
    def _reader(self, name: str):
        def read(nodeid, attr):
            return self.values[name]
        return read

    def _setter(self, name: str):
        def setter(node, attr, dv: ua.DataValue):
            if self._internal:
                self.values[name] = dv
                return
            if dv is not None and id(dv.Value) in self._skip:     # refused before the write
                return
            try:
                x = checked(name, dv, self.limits)
            except Refused:         # a value asyncua replaced (a bad status): refused already
                return
            self.values[name] = dv
            self._written.add(name)
            self.apply(name, x)
        return setter

    def _pre_write(self, event, dispatcher=None) -> None:
        params, user = event.request_params, event.user
        denied = self.guarded and user is not None and user.role == UserRole.Anonymous
        verdicts = {}
        for i, wv in enumerate(params.NodesToWrite):
            name = self._by_id.get(wv.NodeId)
            if denied:
                why = f"{name or wv.NodeId.to_string()}: an anonymous session may not write"
                verdicts[i] = ua.StatusCodes.BadUserAccessDenied
                # asyncua refuses a non-Value attribute to any session but its own, item by
                # item, and applies nothing: so no node is written, whatever its access level
                wv.AttributeId = ua.AttributeIds.UserAccessLevel
            elif name is None or wv.AttributeId != ua.AttributeIds.Value:
                continue
            else:
                try:
                    checked(name, wv.Value, self.limits)
                    continue
                except Refused as e:
                    why, verdicts[i] = e.why, e.code
            self.refused.append(why)
            if wv.Value is not None and wv.Value.Value is not None:
                self._skip[id(wv.Value.Value)] = wv.Value.Value
        if verdicts:
            self._pending[id(params)] = verdicts

    def _post_write(self, event, dispatcher=None) -> None:
        params, results = event.request_params, event.response_params
        verdicts = self._pending.pop(id(params), None)
        if not verdicts:
            return
        for i, code in verdicts.items():
            wv = params.NodesToWrite[i]
            if wv.Value is not None and wv.Value.Value is not None:
                self._skip.pop(id(wv.Value.Value), None)
            if results[i].is_good() or code == ua.StatusCodes.BadUserAccessDenied:
                results[i] = ua.StatusCode(code)

    def _post_read(self, event, dispatcher=None) -> None:
        """Anonymous sessions under a login: their real access (no write, no call)."""
        user = event.user
        if user is None or user.role != UserRole.Anonymous:
            return
        no_write = ~(ua.AccessLevel.CurrentWrite.mask | ua.AccessLevel.HistoryWrite.mask) & 0xFF
        for i, rv in enumerate(event.request_params.NodesToRead):
            dv = event.response_params[i]
            if dv.Value is None or dv.Value.Value is None:
                continue
            if rv.AttributeId == ua.AttributeIds.UserAccessLevel:
                event.response_params[i] = ua.DataValue(
                    ua.Variant(dv.Value.Value & no_write, ua.VariantType.Byte))
            elif rv.AttributeId == ua.AttributeIds.UserExecutable:
                event.response_params[i] = ua.DataValue(ua.Variant(False,
                                                                    ua.VariantType.Boolean))
