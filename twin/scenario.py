"""Scenario files (TOML): strict loading into typed dataclasses, overrides, and writing back.

The format is docs/formats.md's. Loading is strict: an unknown section or key, a wrong type,
a non-finite number or a value out of its range raises :class:`ScenarioError` naming the file,
the key and why, before anything runs or is written.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from twin.errors import ScenarioError
from twin.params import PlantParams
from twin.references import Reference

NAME_RE = re.compile(r"\A[A-Za-z0-9_-]+\Z")  # \Z, not $: "$" lets "a\n" through
EXPECT_OPS = ("lt", "le", "gt", "ge")
# The A-axis range (docs/formats.md, the MJCF joint range): an initial angle outside it is bad input
# whether or not the plant enforces the limit.


def theta_range() -> tuple[float, float]:
    """The A-axis range (rad), from the MJCF's joint range ([-120°, +30°])."""
    from twin.plant import model_defaults
    return model_defaults()["joint_range"]


def __getattr__(name):
    if name == "THETA_RANGE":
        return theta_range()
    raise AttributeError(name)
MAX_STEPS = 10**8           # physics steps per run: beyond, the arrays alone would not fit
INT64 = (-2**63, 2**63 - 1)  # TOML integers are 64-bit; larger ones do not convert to float


# -- small typed readers ------------------------------------------------------------------------
def _number(v, where, *, integer=False, gt=None, ge=None, lt=None, le=None):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(where, f"expected a number, got {type(v).__name__} {v!r}")
    if integer and not isinstance(v, int):
        raise ScenarioError(where, f"expected an integer, got {v!r}")
    if isinstance(v, int) and not INT64[0] <= v <= INT64[1]:
        raise ScenarioError(where, f"out of range (a 64-bit integer), got {v!r}")
    if not math.isfinite(v):
        raise ScenarioError(where, f"must be finite, got {v!r}")
    for bound, ok, text in ((gt, lambda: v > gt, ">"), (ge, lambda: v >= ge, ">="),
                            (lt, lambda: v < lt, "<"), (le, lambda: v <= le, "<=")):
        if bound is not None and not ok():
            raise ScenarioError(where, f"must be {text} {bound:g}, got {v!r}")
    return int(v) if integer else float(v)


def _string(v, where, choices=None):
    if not isinstance(v, str):
        raise ScenarioError(where, f"expected a string, got {type(v).__name__} {v!r}")
    if choices is not None and v not in choices:
        raise ScenarioError(where, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
    return v


def _bool(v, where):
    if not isinstance(v, bool):
        raise ScenarioError(where, f"expected true or false, got {v!r}")
    return v


def _table(v, where) -> dict:
    if not isinstance(v, dict):
        raise ScenarioError(where, f"expected a table, got {type(v).__name__}")
    return v


def _check_keys(table: dict, allowed, where: str) -> None:
    for k in table:
        if k not in allowed:
            what = "key" if where else "section or key"
            raise ScenarioError(f"{where}.{k}" if where else str(k),
                                f"unknown {what} (allowed: {', '.join(sorted(allowed))})")


def schedule(v, where) -> tuple[tuple[float, float], ...]:
    """[[t0, v0], [t1, v1], ...] with 0 <= t0 < t1 < ...: a piecewise-constant profile."""
    if not isinstance(v, list):
        raise ScenarioError(where, "expected a list of [time s, value] pairs")
    out, last = [], -math.inf
    for i, row in enumerate(v):
        w = f"{where}[{i}]"
        if not isinstance(row, list) or len(row) != 2:
            raise ScenarioError(w, f"expected [time, value], got {row!r}")
        t = _number(row[0], w + "[0]", ge=0.0)
        val = _number(row[1], w + "[1]")
        if t <= last:
            raise ScenarioError(w, f"times must increase strictly ({t:g} after {last:g})")
        out.append((t, val))
        last = t
    return tuple(out)


# -- sections -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SimConfig:
    duration: float = 10.0       # s
    dt_physics: float = 0.005    # s, RK4 step (meets the 1e-6 rad open-loop fidelity)
    dt_control: float = 0.01     # s, an integer multiple of dt_physics (paper: 0.01 s)
    x0: tuple[float, float] = (0.0, 0.0)  # [θ rad, θ̇ rad/s]
    seed: int = 0                # random disturbances and sweep draws

    @property
    def n_sub(self) -> int:
        return round(self.dt_control / self.dt_physics)

    @property
    def n_steps(self) -> int:
        return round(self.duration / self.dt_physics)


@dataclass(frozen=True)
class ControllerConfig:
    kind: str = "open_loop"
    params: dict = field(default_factory=dict)   # checked by controllers.make
    nominal: str = "model"  # "model": controllers know the nominal plant; "plant": the true one


@dataclass(frozen=True)
class SensorConfig:
    encoder_step_deg: float = 1e-4   # deg, RCN228 measuring step; 0 = ideal angle
    velocity: str = "estimate"       # "estimate" (encoder difference) | "ideal"


@dataclass(frozen=True)
class MetricsConfig:
    settle_time: float = 0.0   # s: errors are measured on t >= settle_time


@dataclass(frozen=True)
class DisturbanceConfig:
    """External cutting torque on the gear (Nm), added to τ_l; held per physics step.

    kind "none"; "steps": torque = [[t, Nm], ...] held from each t on; "sine":
    offset + amplitude·sin(omega·(t − start)) from ``start`` on; "random": a normal torque of
    standard deviation ``std`` around ``offset``, redrawn every ``hold`` s from ``start`` on
    (seeded by sim.seed)."""

    kind: str = "none"
    torque: tuple = ()
    amplitude: float = 0.0   # Nm
    omega: float = 0.0       # rad/s
    offset: float = 0.0      # Nm
    start: float = 0.0       # s
    std: float = 0.0         # Nm
    hold: float = 0.01       # s


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    sim: SimConfig = field(default_factory=SimConfig)
    reference: Reference = field(default_factory=lambda: Reference("hold"))
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    plant: PlantParams = field(default_factory=PlantParams)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    expect: dict = field(default_factory=dict)
    source: str | None = None   # the file it came from, for messages

    def to_dict(self, plant_values: dict | None = None, controller_params: dict | None = None
                ) -> dict:
        """The scenario as a TOML-ready dict; with the resolved values, every default filled."""
        out: dict[str, Any] = {"name": self.name, "description": self.description}
        out["sim"] = {f.name: _plain(getattr(self.sim, f.name)) for f in fields(SimConfig)}
        r = self.reference
        ref = {"kind": r.kind}
        if r.kind == "sine":
            ref.update(amplitude=r.amplitude, omega=r.omega, phase=r.phase)
        elif r.kind == "step":
            ref.update(value=r.value, at=r.at)
        out["reference"] = ref
        ctrl = {"kind": self.controller.kind}
        ctrl.update(controller_params if controller_params is not None else self.controller.params)
        if self.controller.nominal != "model":
            ctrl["nominal"] = self.controller.nominal
        out["controller"] = _plain(ctrl)
        plant = {}
        for f in fields(PlantParams):
            v = getattr(self.plant, f.name)
            if v is None and plant_values is not None:
                v = plant_values.get(f.name)
            if v is not None:
                plant[f.name] = v
        out["plant"] = plant
        out["sensors"] = {f.name: getattr(self.sensors, f.name) for f in fields(SensorConfig)}
        out["metrics"] = {f.name: getattr(self.metrics, f.name) for f in fields(MetricsConfig)}
        d = self.disturbance
        dist = {"kind": d.kind}
        keys = {"none": (), "steps": ("torque",), "sine": ("amplitude", "omega", "offset", "start"),
                "random": ("std", "offset", "hold", "start")}[d.kind]
        dist.update({k: _plain(getattr(d, k)) for k in keys})
        out["disturbance"] = dist
        if self.expect:
            out["expect"] = dict(self.expect)
        return out


def _plain(v):
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


SECTIONS = ("name", "description", "sim", "reference", "controller", "plant", "sensors",
            "metrics", "disturbance", "expect")


def from_dict(raw: dict, source: str | None = None) -> Scenario:
    """Validate a parsed scenario; raises ScenarioError (with ``source`` as the file)."""
    try:
        return _from_dict(raw, source)
    except ScenarioError as e:
        raise e.in_file(source) if source else e


def _from_dict(raw: dict, source) -> Scenario:
    _check_keys(raw, SECTIONS, "")
    if "name" not in raw:
        raise ScenarioError("name", "required key missing")
    name = _string(raw["name"], "name")
    if not NAME_RE.fullmatch(name):
        raise ScenarioError("name", f"must match [A-Za-z0-9_-]+, got {name!r}")
    desc = _string(raw.get("description", ""), "description")

    s = _table(raw.get("sim", {}), "sim")
    _check_keys(s, [f.name for f in fields(SimConfig)], "sim")
    dflt = SimConfig()
    duration = _number(s.get("duration", dflt.duration), "sim.duration", gt=0.0)
    dtp = _number(s.get("dt_physics", dflt.dt_physics), "sim.dt_physics", gt=0.0, le=0.1)
    dtc = _number(s.get("dt_control", dflt.dt_control), "sim.dt_control", gt=0.0)
    n = dtc / dtp
    if not math.isfinite(n) or round(n) < 1 or abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ScenarioError("sim.dt_control", f"must be an integer multiple of dt_physics "
                            f"({dtc:g} s / {dtp:g} s = {n:.6g})")
    nsteps = duration / dtp
    if not math.isfinite(nsteps) or nsteps > MAX_STEPS:
        raise ScenarioError("sim.duration", f"too many physics steps ({duration:g} s / "
                            f"{dtp:g} s = {nsteps:.6g}, at most {MAX_STEPS:g})")
    if round(nsteps) < 1 or abs(nsteps - round(nsteps)) > 1e-6 * max(1.0, nsteps):
        raise ScenarioError("sim.duration", f"must be a whole number (>= 1) of physics steps "
                            f"({duration:g} s / {dtp:g} s = {nsteps:.6g})")
    x0 = s.get("x0", list(dflt.x0))
    if not isinstance(x0, list) or len(x0) != 2:
        raise ScenarioError("sim.x0", f"expected [theta rad, theta_dot rad/s], got {x0!r}")
    x0 = (_number(x0[0], "sim.x0[0]"), _number(x0[1], "sim.x0[1]"))
    lo, hi = theta_range()
    if not lo <= x0[0] <= hi:
        raise ScenarioError("sim.x0", f"theta0 = {x0[0]:g} rad is outside the A-axis range "
                            f"[{lo:.4f}, {hi:.4f}] rad ([-120 deg, +30 deg])")
    seed = _number(s.get("seed", dflt.seed), "sim.seed", integer=True, ge=0)
    sim = SimConfig(duration, dtp, dtc, x0, seed)

    r = _table(raw.get("reference", {}), "reference")
    kind = _string(r.get("kind", "hold"), "reference.kind", ("sine", "step", "hold"))
    allowed = {"sine": ("kind", "amplitude", "omega", "phase"), "step": ("kind", "value", "at"),
               "hold": ("kind",)}[kind]
    _check_keys(r, allowed, "reference")
    if kind == "sine":
        for k in ("amplitude", "omega"):
            if k not in r:
                raise ScenarioError(f"reference.{k}", "required for kind = \"sine\"")
        ref = Reference("sine", amplitude=_number(r["amplitude"], "reference.amplitude"),
                        omega=_number(r["omega"], "reference.omega"),
                        phase=_number(r.get("phase", 0.0), "reference.phase"), theta0=x0[0])
    elif kind == "step":
        if "value" not in r:
            raise ScenarioError("reference.value", "required for kind = \"step\"")
        ref = Reference("step", value=_number(r["value"], "reference.value"),
                        at=_number(r.get("at", 0.0), "reference.at", ge=0.0), theta0=x0[0])
    else:
        ref = Reference("hold", theta0=x0[0])

    c = dict(_table(raw.get("controller", {}), "controller"))
    ckind = _string(c.pop("kind", "open_loop"), "controller.kind")
    nominal = _string(c.pop("nominal", "model"), "controller.nominal", ("model", "plant"))
    for k, v in c.items():
        _check_value_finite(v, f"controller.{k}")
    controller = ControllerConfig(ckind, c, nominal)

    p = _table(raw.get("plant", {}), "plant")
    pf = {f.name: f for f in fields(PlantParams)}
    _check_keys(p, pf, "plant")
    pv = {}
    for k, v in p.items():
        meta = pf[k].metadata
        w = f"plant.{k}"
        if k == "mesh":
            pv[k] = _string(v, w, meta["choices"])
        elif k in ("load_inertia", "joint_limit"):
            pv[k] = _bool(v, w)
        else:
            pv[k] = _number(v, w, gt=meta.get("gt"), ge=meta.get("min"), lt=meta.get("lt"))
    plant = PlantParams(**pv)

    se = _table(raw.get("sensors", {}), "sensors")
    _check_keys(se, [f.name for f in fields(SensorConfig)], "sensors")
    sensors = SensorConfig(
        _number(se.get("encoder_step_deg", SensorConfig.encoder_step_deg),
                "sensors.encoder_step_deg", ge=0.0, le=1.0),
        _string(se.get("velocity", SensorConfig.velocity), "sensors.velocity",
                ("estimate", "ideal")))

    me = _table(raw.get("metrics", {}), "metrics")
    _check_keys(me, ["settle_time"], "metrics")
    settle = _number(me.get("settle_time", 0.0), "metrics.settle_time", ge=0.0)
    if settle >= duration:
        raise ScenarioError("metrics.settle_time", f"must be < sim.duration ({duration:g} s), "
                            f"got {settle:g}: the error window would be empty")
    metrics = MetricsConfig(settle)

    di = _table(raw.get("disturbance", {}), "disturbance")
    dkind = _string(di.get("kind", "none"), "disturbance.kind", ("none", "steps", "sine", "random"))
    dallowed = {"none": (), "steps": ("torque",), "sine": ("amplitude", "omega", "offset", "start"),
                "random": ("std", "offset", "hold", "start")}[dkind]
    _check_keys(di, ("kind",) + dallowed, "disturbance")
    dv: dict[str, Any] = {"kind": dkind}
    for k in dallowed:
        if k not in di:
            continue
        w = f"disturbance.{k}"
        if k == "torque":
            dv[k] = schedule(di[k], w)
        elif k in ("std", "start"):
            dv[k] = _number(di[k], w, ge=0.0)
        elif k == "hold":
            dv[k] = _number(di[k], w, gt=0.0)
            if duration / dv[k] > MAX_STEPS:   # one normal draw per hold interval
                raise ScenarioError(w, f"too short: {duration:g} s / {dv[k]:g} s would be "
                                    f"more than {MAX_STEPS:g} draws")
        else:
            dv[k] = _number(di[k], w)
    disturbance = DisturbanceConfig(**dv)

    ex = _table(raw.get("expect", {}), "expect")
    expect = {}
    for k, v in ex.items():
        w = f"expect.{k}"
        if k == "status":
            expect[k] = _string(v, w, ("ok", "diverged", "controller_failed"))
            continue
        from twin.metrics import METRIC_NAMES  # late: metrics imports numpy only
        if k not in METRIC_NAMES:
            raise ScenarioError(w, f"unknown metric (known: {', '.join(METRIC_NAMES)})")
        v = _table(v, w)
        if not v:
            raise ScenarioError(w, "expected a bound like {lt = 1e-3}")
        for op, bound in v.items():
            if op not in EXPECT_OPS:
                raise ScenarioError(f"{w}.{op}", f"unknown comparison (use {', '.join(EXPECT_OPS)})")
            _number(bound, f"{w}.{op}")
        expect[k] = dict(v)

    return Scenario(name, desc, sim, ref, controller, plant, sensors, metrics, disturbance,
                    expect, source)


def _check_value_finite(v, where):
    """A controller parameter: any TOML value (the controller checks its meaning), finite."""
    if not isinstance(v, (bool, int, float, str, list, dict)):
        raise ScenarioError(where, f"expected a TOML value, got {type(v).__name__} {v!r}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ScenarioError(where, f"must be finite, got {v!r}")
    if isinstance(v, int) and not isinstance(v, bool) and not INT64[0] <= v <= INT64[1]:
        raise ScenarioError(where, f"out of range (a 64-bit integer), got {v!r}")
    if isinstance(v, list):
        for i, x in enumerate(v):
            _check_value_finite(x, f"{where}[{i}]")
    if isinstance(v, dict):
        for k, x in v.items():
            _check_value_finite(x, f"{where}.{k}")


# -- files and overrides ------------------------------------------------------------------------
def read_toml(path: str | Path) -> dict:
    path = Path(path)
    try:
        if path.exists() and not path.is_file():   # a FIFO or a device would block or stream
            raise ScenarioError("file", "not a regular file", str(path))
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError("file", "not found", str(path)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError("file", f"cannot be read ({e})", str(path)) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("TOML", str(e), str(path)) from None


def parse_value(text: str):
    """A --set value: a TOML value (number, bool, string, list, inline table), else a string."""
    try:
        parsed = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    # "1\nx = 2" parses too, into two keys: then it is not one value
    return parsed["v"] if len(parsed) == 1 else text


def apply_override(raw: dict, dotted: str, value) -> None:
    """Set ``section.key`` (or a top-level key) in a raw scenario dict."""
    parts = dotted.split(".")
    if not all(parts) or len(parts) > 2:
        raise ScenarioError(dotted, "expected SECTION.KEY (or a top-level key)")
    if len(parts) == 1:
        raw[parts[0]] = value
        return
    sec = raw.setdefault(parts[0], {})
    if not isinstance(sec, dict):
        raise ScenarioError(parts[0], "is not a table")
    sec[parts[1]] = value


def load_scenario(path: str | Path, overrides: list[str] | dict | None = None) -> Scenario:
    """Read, override (``["plant.mu=0.1", ...]`` or a dict) and validate a scenario file."""
    raw = read_toml(path)
    items = overrides.items() if isinstance(overrides, dict) else \
        [_split_set(s, str(path)) for s in (overrides or [])]
    for k, v in items:
        try:
            apply_override(raw, k, v)
        except ScenarioError as e:
            raise e.in_file(str(path)) from None
    return from_dict(raw, str(path))


def _split_set(text: str, source: str):
    k, eq, v = text.partition("=")
    if not eq or not k.strip():
        raise ScenarioError("--set", f"expected SECTION.KEY=VALUE, got {text!r}", source)
    return k.strip(), parse_value(v.strip())


# -- TOML writer (tomllib only reads) ---------------------------------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + _ESCAPE_RE.sub(_escape, v) + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


# TOML basic strings: escape the quote, the backslash and every control character but tab.
_ESCAPE_RE = re.compile(r'["\\\x00-\x08\x0a-\x1f\x7f]')
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\r": "\\r", "\b": "\\b", "\f": "\\f"}


def _escape(m: re.Match) -> str:
    c = m.group(0)
    return _ESCAPES.get(c, f"\\u{ord(c):04x}")


def _key(k: str) -> str:
    return k if NAME_RE.fullmatch(k) else _toml_value(k)


def to_toml(d: dict) -> str:
    lines = []
    for k, v in d.items():
        if not isinstance(v, dict):
            lines.append(f"{_key(k)} = {_toml_value(v)}")
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"\n[{_key(k)}]")
            lines.extend(f"{_key(kk)} = {_toml_value(vv)}" for kk, vv in v.items())
    return "\n".join(lines) + "\n"


def as_scenario(scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, dict):
        return from_dict(scenario)
    if isinstance(scenario, (str, Path)):
        return load_scenario(scenario)
    raise TypeError(f"expected a Scenario, a dict or a path, not {type(scenario).__name__}")
