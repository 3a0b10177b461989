"""What every controller shares: the measurement, the nominal plant, strict parameters.

Nothing here knows about MuJoCo: a controller sees a `Measurement` and returns a motor torque,
so the same object could drive the real machine.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Protocol, runtime_checkable


class ControllerConfigError(ValueError):
    """A controller parameter is unknown, of the wrong type, non-finite or out of range.

    `key` is the parameter's name (``"kind"`` for an unknown controller kind), `why` says what
    is wrong with it; ``str(err)`` is ``"<key>: <why>"``.
    """

    def __init__(self, key: str, why: str):
        super().__init__(f"{key}: {why}")
        self.key = key
        self.why = why


class Measurement(NamedTuple):
    """What a controller sees at a control instant."""

    theta: float      # rad, measured angle (encoder)
    theta_dot: float  # rad/s, estimated velocity
    x_d: float        # rad, reference
    xd_dot: float     # rad/s, reference velocity
    xd_ddot: float    # rad/s², reference acceleration


@dataclass(frozen=True)
class NominalPlant:
    """What a model-based controller may know: the nominal plant (symbols of docs/model.md).

    The runner builds it from the nominal (unperturbed) plant parameters, e.g.
    ``NominalPlant.from_derived(result.derived, load_mass=m, load_arm=d, gravity=g,
    torque_limit=50.0)``, or field by field. A controller never sees the true (perturbed) plant.
    """

    A: float             # kg m², J_w·i_wg (docs/model.md)
    J_g: float           # kg m², gear-side inertia
    C1: float            # -, mesh coefficient, worm drives
    C2: float            # -, mesh coefficient, gear drives (< 0: self-locking)
    g1: float            # 1/(kg m²), 1/(A + C1·J_g)
    g2: float            # 1/(kg m²), 1/(A + C2·J_g)
    i_b: float           # -, belt ratio (τ_b = i_b·τ_m)
    load_mass: float     # kg, m
    load_arm: float      # m, d
    gravity: float       # m/s², g
    torque_limit: float = math.inf  # Nm, motor torque limit (math.inf: unlimited)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "torque_limit" and (v is None or v == math.inf):
                object.__setattr__(self, f.name, math.inf)   # None: the older spelling
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ControllerConfigError(f.name, f"must be a number, got {type(v).__name__}")
            if not math.isfinite(v):
                raise ControllerConfigError(f.name, f"must be finite, got {v!r}")
        for name in ("A", "J_g", "g1", "g2", "i_b"):
            if getattr(self, name) <= 0:
                raise ControllerConfigError(name, f"must be > 0, got {getattr(self, name)!r}")
        if self.torque_limit <= 0:
            raise ControllerConfigError("torque_limit", f"must be > 0 (math.inf: unlimited), "
                                        f"got {self.torque_limit!r}")

    @property
    def mgd(self) -> float:
        """Amplitude m·g·d of the load torque, Nm."""
        return self.load_mass * self.gravity * self.load_arm

    def load_torque(self, theta: float) -> float:
        """τ̂_l = m g d cos θ, Nm (docs/model.md, "The load")."""
        return self.load_mass * self.gravity * self.load_arm * math.cos(theta)

    @classmethod
    def from_derived(cls, derived: Mapping[str, float] | Any, *, load_mass: float, load_arm: float,
                     gravity: float, torque_limit: float = math.inf) -> "NominalPlant":
        """Build from the derived values (a mapping or an object with attributes A, J_g, C1, C2,
        g1, g2, i_b, such as `Result.derived`); other keys are ignored."""
        def get(name: str) -> float:
            if isinstance(derived, Mapping):
                if name not in derived:
                    raise ControllerConfigError(name, "missing from the derived plant values")
                return float(derived[name])
            if not hasattr(derived, name):
                raise ControllerConfigError(name, "missing from the derived plant values")
            return float(getattr(derived, name))

        return cls(A=get("A"), J_g=get("J_g"), C1=get("C1"), C2=get("C2"), g1=get("g1"),
                   g2=get("g2"), i_b=get("i_b"), load_mass=float(load_mass),
                   load_arm=float(load_arm), gravity=float(gravity),
                   torque_limit=math.inf if torque_limit is None else float(torque_limit))


@runtime_checkable
class Controller(Protocol):
    """The controller protocol of docs/architecture.md."""

    signals: tuple[str, ...]  # names of internal signals
    units: tuple[str, ...]    # their units, same order

    def reset(self) -> None: ...

    def __call__(self, t: float, m: Measurement) -> float: ...  # motor torque τ_m, Nm

    def internals(self) -> tuple[float, ...]: ...  # values of `signals` now


# ---- strict parameters -------------------------------------------------------------------

def _number(key: str, v: Any) -> float:
    # bool is an int subclass: `kp = true` in a TOML file is a mistake, not 1.0
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ControllerConfigError(key, f"must be a number, got {type(v).__name__} {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ControllerConfigError(key, f"must be finite, got {v!r}")
    return x


def positive(x: float) -> str | None:
    return None if x > 0 else "must be > 0"


def nonnegative(x: float) -> str | None:
    return None if x >= 0 else "must be >= 0"


@dataclass(frozen=True)
class Param:
    """One declared parameter: name, default (the paper's value), type and constraint.

    `kind` is "float" (int or float accepted, finite), "bool", "vector" (a list of `length`
    finite numbers, returned as a tuple of floats) or "any" (passed to `check` unchanged:
    the controller validates it). `check` returns None when the value is fine, else the reason.
    `search` is the range ``(low, high)`` that ``a-axis tune`` searches by default (log-scaled
    when low > 0); None derives one from the declaration (see `search_range`).
    """

    name: str
    default: Any
    kind: str = "float"
    check: Callable[[Any], str | None] | None = None
    length: int | None = None
    doc: str = ""
    search: tuple[float, float] | None = None


SEARCH_DECADES = 2.0  # a derived search range spans this many decades each side of the default


def search_range(p: Param) -> tuple[float, float, bool] | None:
    """The default tuning range of `p`: ``(low, high, log)``, or None when it has none.

    The declared `search` if any; else, for a number that must be positive (or >= 0) with a
    default > 0, log-scaled SEARCH_DECADES decades each side of the default. Parameters that
    may take either sign, default to 0 or are not numbers have no default range.
    """
    if p.kind != "float":
        return None
    if p.search is not None:
        lo, hi = (float(x) for x in p.search)
        return lo, hi, lo > 0
    if p.check in (positive, nonnegative) and isinstance(p.default, (int, float)) \
            and not isinstance(p.default, bool) and p.default > 0:
        f = 10.0 ** SEARCH_DECADES
        return float(p.default) / f, float(p.default) * f, True
    return None


def parse_params(params: Mapping[str, Any] | None, spec: Iterable[Param], *,
                 kind: str | None = None) -> dict[str, Any]:
    """Check `params` against `spec` and return every parameter, defaults filled in.

    An unknown key, a wrong type, a non-finite number or a violated constraint raises
    ControllerConfigError naming the key. A ``kind`` entry equal to the controller's own kind
    is tolerated (a whole ``[controller]`` table may be passed).
    """
    spec = tuple(spec)
    known = {p.name: p for p in spec}
    given = dict(params or {})
    if kind is not None and given.get("kind", kind) == kind:
        given.pop("kind", None)
    for key in given:
        if key not in known:
            names = ", ".join(sorted(known)) or "none"
            raise ControllerConfigError(str(key), f"unknown parameter (known: {names})")
    out: dict[str, Any] = {}
    for p in spec:
        raw = given.get(p.name, p.default)
        if p.kind == "float":
            val: Any = _number(p.name, raw)
        elif p.kind == "bool":
            if not isinstance(raw, bool):
                raise ControllerConfigError(p.name, f"must be true or false, got {raw!r}")
            val = raw
        elif p.kind == "vector":
            if not isinstance(raw, (list, tuple)):
                raise ControllerConfigError(p.name, f"must be a list of numbers, got {raw!r}")
            if p.length is not None and len(raw) != p.length:
                raise ControllerConfigError(p.name, f"must have {p.length} elements, got {len(raw)}")
            val = tuple(_number(p.name, x) for x in raw)
        elif p.kind == "any":
            val = raw
        else:  # a programming error in a controller's declaration
            raise TypeError(f"unknown parameter kind {p.kind!r} for {p.name!r}")
        if p.check is not None:
            why = p.check(val)
            if why:
                raise ControllerConfigError(p.name, f"{why}, got {raw!r}")
        out[p.name] = val
    return out


def check_dt(dt: Any) -> float:
    """The control period: a finite number > 0 (s)."""
    x = _number("dt", dt)
    if x <= 0:
        raise ControllerConfigError("dt", f"the control period must be > 0, got {dt!r}")
    return x
