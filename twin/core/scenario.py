"""Scenario files (TOML): strict loading into typed dataclasses, overrides, and writing back.

The format is docs/formats.md's. One reader, :func:`twin.core.reader.read_table`, builds every section from its
dataclass's own fields: each field's metadata (:func:`twin.core.params.param`) gives its kind of value,
bounds and choices, and a field without a default is required. A section with several kinds
(``[reference]``, ``[disturbance]``) has one class per kind. Loading is strict: an unknown
section or key, a wrong type, a non-finite number or a value out of its range raises
:class:`ScenarioError` naming the file, the key and why, before anything runs or is written.
What relates keys of different sections (dt_control a multiple of dt_physics, the initial
angle within the model's joint range, ...) is checked in :data:`RELATIONS`.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from twin.core.disturbances import DISTURBANCES, Disturbance, NoDisturbance
from twin.errors import ScenarioError
from twin.core.params import PlantParams, param
from twin.core.reader import read_table
from twin.core.references import REFERENCES, HoldReference, Reference

NAME_RE = re.compile(r"\A[A-Za-z0-9_-]+\Z")  # \Z, not $: "$" lets "a\n" through
MAX_STEPS = 10**8           # physics steps per run: beyond, the arrays alone would not fit


def theta_range() -> tuple[float, float]:
    """The A-axis range (rad): the MJCF's joint range. An initial angle outside it is bad input
    whether or not the plant enforces the limit."""
    from twin.core.plant import model_defaults
    return model_defaults()["joint_range"]


def __getattr__(name):
    if name == "THETA_RANGE":
        return theta_range()
    raise AttributeError(name)


# -- sections -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SimConfig:
    duration: float = param("s", "simulated time, a whole number of physics steps; inf: until "
                            "stopped (a live twin, with --realtime)", 10.0, gt=0.0, inf=True)
    dt_physics: float = param("s", "RK4 step (meets the 1e-6 rad open-loop fidelity)", 0.005,
                              gt=0.0, le=0.1)
    dt_control: float = param("s", "control period, an integer multiple of dt_physics (paper: "
                              "0.01 s); zero-order hold", 0.01, gt=0.0)
    x0: tuple[float, float] = param("[rad, rad/s]", "initial [θ, θ̇]; θ within the joint range",
                                    (0.0, 0.0), kind="pair", names=("theta", "theta_dot"))
    seed: int = param("-", "random disturbances and sweep draws", 0, kind="integer", ge=0)

    @property
    def n_sub(self) -> int:
        return round(self.dt_control / self.dt_physics)

    @property
    def n_steps(self) -> int:
        return round(self.duration / self.dt_physics)


@dataclass(frozen=True)
class ControllerConfig:
    kind: str = param("-", "a controller kind (controllers.make checks it)", "open_loop")
    params: dict = field(default_factory=dict, metadata={
        "kind": "rest", "unit": "-", "source": "every other key: the controller's parameters, "
        "any finite TOML value (controllers.make checks them)"})
    nominal: str = param("-", '"model": controllers know the nominal plant; "plant": the true one',
                         "model", choices=("model", "plant"), omit_default=True)


@dataclass(frozen=True)
class SensorConfig:
    encoder_step_deg: float = param("deg", "RCN228 measuring step; 0 = ideal angle", 1e-4,
                                    ge=0.0, le=1.0)
    velocity: str = param("-", '"estimate" (encoder difference) | "ideal"', "estimate",
                          choices=("estimate", "ideal"))


@dataclass(frozen=True)
class MetricsConfig:
    settle_time: float = param("s", "errors are measured on t >= settle_time", 0.0, ge=0.0)


def _section(cls, source: str, **kw):
    """A field holding a whole section (a dataclass read by its own fields)."""
    return field(default_factory=cls, metadata={"kind": "section", "cls": cls, "unit": "-",
                                                "source": source, **kw})


@dataclass(frozen=True)
class Scenario:
    name: str = param("-", "the default output folder", required=True, kind="string",
                      pattern=NAME_RE)
    description: str = param("-", "free text", "")
    sim: SimConfig = _section(SimConfig, "time steps, initial state, seed")
    reference: Reference = field(default_factory=HoldReference, metadata={
        "kind": "tagged", "kinds": REFERENCES, "unit": "-", "source": "what the axis follows"})
    controller: ControllerConfig = _section(ControllerConfig, "the control law and parameters")
    plant: PlantParams = _section(PlantParams, "overrides of the model's values (None: the "
                                  "model's)")
    sensors: SensorConfig = _section(SensorConfig, "the encoder and the velocity estimate")
    metrics: MetricsConfig = _section(MetricsConfig, "where errors are measured")
    disturbance: Disturbance = field(default_factory=NoDisturbance, metadata={
        "kind": "tagged", "kinds": DISTURBANCES, "unit": "-",
        "source": "external cutting torque on the gear, added to τ_l"})
    expect: dict = field(default_factory=dict, metadata={
        "kind": "expect", "unit": "-", "source": "checks on metrics.json", "omit_default": True})
    source: str | None = field(default=None, metadata={"file": False})  # for messages

    def to_dict(self, plant_values: dict | None = None, controller_params: dict | None = None
                ) -> dict:
        """The scenario as a TOML-ready dict; with the resolved values, every default filled."""
        sc = self
        if controller_params is not None:
            sc = replace(sc, controller=replace(sc.controller, params=dict(controller_params)))
        if plant_values is not None:
            sc = replace(sc, plant=replace(sc.plant, **{
                f.name: plant_values[f.name] for f in fields(PlantParams)
                if getattr(sc.plant, f.name) is None and plant_values.get(f.name) is not None}))
        return _write(sc)


SECTIONS = tuple(f.name for f in fields(Scenario) if f.metadata.get("file", True))


# -- what relates sections ----------------------------------------------------------------------
def _check_sim(v: dict) -> None:
    sim: SimConfig = v["sim"]
    duration, dtp, dtc = sim.duration, sim.dt_physics, sim.dt_control
    n = dtc / dtp
    if not math.isfinite(n) or round(n) < 1 or abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ScenarioError("sim.dt_control", f"must be an integer multiple of dt_physics "
                            f"({dtc:g} s / {dtp:g} s = {n:.6g})")
    if duration == math.inf:          # a live twin: runs until stopped
        return _check_x0(sim)
    nsteps = duration / dtp
    if not math.isfinite(nsteps) or nsteps > MAX_STEPS:
        raise ScenarioError("sim.duration", f"too many physics steps ({duration:g} s / "
                            f"{dtp:g} s = {nsteps:.6g}, at most {MAX_STEPS:g})")
    if round(nsteps) < 1 or abs(nsteps - round(nsteps)) > 1e-6 * max(1.0, nsteps):
        raise ScenarioError("sim.duration", f"must be a whole number (>= 1) of physics steps "
                            f"({duration:g} s / {dtp:g} s = {nsteps:.6g})")
    _check_x0(sim)


def _check_x0(sim) -> None:
    lo, hi = theta_range()
    th0 = sim.x0[0]
    if not lo <= th0 <= hi:
        raise ScenarioError("sim.x0", f"theta0 = {th0:g} rad is outside the A-axis range "
                            f"[{lo:.4f}, {hi:.4f}] rad ([{math.degrees(lo):.4g} deg, "
                            f"{math.degrees(hi):+.4g} deg], the model's joint range)")


def _start_at_x0(v: dict) -> None:
    """The reference starts from the initial angle (a step holds it before ``at``)."""
    v["reference"] = replace(v["reference"], theta0=v["sim"].x0[0])


def _check_settle(v: dict) -> None:
    settle, duration = v["metrics"].settle_time, v["sim"].duration
    if settle >= duration:
        raise ScenarioError("metrics.settle_time", f"must be < sim.duration ({duration:g} s), "
                            f"got {settle:g}: the error window would be empty")


def _check_draws(v: dict) -> None:
    hold, duration = getattr(v["disturbance"], "hold", None), v["sim"].duration
    if hold is not None and duration == math.inf:
        raise ScenarioError("disturbance.kind", "a random disturbance needs a finite "
                            "sim.duration (its draws are made for the whole run)")
    if hold is not None and duration / hold > MAX_STEPS:   # one normal draw per hold interval
        raise ScenarioError("disturbance.hold", f"too short: {duration:g} s / {hold:g} s would "
                            f"be more than {MAX_STEPS:g} draws")


RELATIONS = {"sim": _check_sim, "reference": _start_at_x0, "metrics": _check_settle,
             "disturbance": _check_draws}


def from_dict(raw: dict, source: str | None = None) -> Scenario:
    """Validate a parsed scenario; raises ScenarioError (with ``source`` as the file)."""
    try:
        return replace(read_table(Scenario, raw, "", relations=RELATIONS), source=source)
    except ScenarioError as e:
        raise e.in_file(source) if source else e


# -- the writer ---------------------------------------------------------------------------------
def _plain(v):
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _write(obj) -> dict:
    """A dataclass read by :func:`read_table` back as its TOML table (None: left out)."""
    out: dict[str, Any] = {}
    if isinstance(obj, (Reference, Disturbance)):
        out["kind"] = obj.kind
    for f in fields(obj):
        m = f.metadata
        if not m.get("file", True):
            continue
        v = getattr(obj, f.name)
        if m["kind"] == "rest":
            out.update(_plain(v))
        elif v is None or (m.get("omit_default") and v == (
                f.default if f.default_factory is MISSING else f.default_factory())):
            continue
        elif m["kind"] in ("section", "tagged"):
            out[f.name] = _write(v)
        else:
            out[f.name] = _plain(v)
    return out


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


# -- writing ------------------------------------------------------------------------------------
def to_toml(d: dict) -> str:
    """A scenario (or sweep) dict as TOML text, by tomli-w (imported here: reading a scenario,
    as the FMU does in its host's Python, needs only tomllib)."""
    import tomli_w
    return tomli_w.dumps(d)


def as_scenario(scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, dict):
        return from_dict(scenario)
    if isinstance(scenario, (str, Path)):
        return load_scenario(scenario)
    raise TypeError(f"expected a Scenario, a dict or a path, not {type(scenario).__name__}")
