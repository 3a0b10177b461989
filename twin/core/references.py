"""Reference trajectories x_d(t) with analytic ẋ_d and ẍ_d (vectorised over t), one class per
kind of the scenario's ``[reference]`` section.

Each field's metadata (:func:`twin.core.params.param`) says how a scenario file gives it; the
initial angle ``theta0`` is not a key of the section but the scenario's ``sim.x0[0]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from twin.core.params import param


@dataclass(frozen=True, kw_only=True)
class Reference:
    """What the axis is asked to follow; called with times t (s), it returns
    (x_d rad, ẋ_d rad/s, ẍ_d rad/s²) as arrays shaped like t."""

    kind: ClassVar[str] = ""
    theta0: float = field(default=0.0, metadata={"unit": "rad", "file": False,
                                                  "source": "the initial angle, sim.x0[0]"})

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError


@dataclass(frozen=True, kw_only=True)
class SineReference(Reference):
    """amplitude·sin(omega·t + phase)."""

    kind: ClassVar[str] = "sine"
    amplitude: float = param("rad", "amplitude of the sine", required=True)
    omega: float = param("rad/s", "angular frequency", required=True)
    phase: float = param("rad", "phase at t = 0", 0.0)

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        arg = self.omega * t + self.phase
        a, w = self.amplitude, self.omega
        return a * np.sin(arg), a * w * np.cos(arg), -a * w * w * np.sin(arg)


@dataclass(frozen=True, kw_only=True)
class StepReference(Reference):
    """``value`` from ``at`` on; before it, the initial angle."""

    kind: ClassVar[str] = "step"
    value: float = param("rad", "the angle stepped to", required=True)
    at: float = param("s", "the time of the step", 0.0, ge=0.0)

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        zero = np.zeros_like(t)
        return np.where(t >= self.at, self.value, self.theta0), zero, zero


@dataclass(frozen=True, kw_only=True)
class HoldReference(Reference):
    """The initial angle throughout."""

    kind: ClassVar[str] = "hold"

    def __call__(self, t):
        zero = np.zeros_like(np.asarray(t, dtype=float))
        return zero + self.theta0, zero, zero


# kind -> class, in the order the docs list them; the default kind is "hold"
REFERENCES: dict[str, type[Reference]] = {
    c.kind: c for c in (SineReference, StepReference, HoldReference)}
