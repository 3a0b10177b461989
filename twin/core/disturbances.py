"""The external cutting torque on the gear (Nm) as a profile over time, one class per kind of
the scenario's ``[disturbance]`` section; the twin adds it to τ_l, held per physics step.

Each field's metadata (:func:`twin.core.params.param`) says how a scenario file gives it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from twin.core.params import param

RANDOM_SALT = 0xC0FFEE   # second seed word of the random disturbance (sim.seed is the first)
AT_TOL = 1e-12           # s: a profile change at t0 applies from the physics step starting at t0


@dataclass(frozen=True, kw_only=True)
class Disturbance:
    """A cutting torque profile: :meth:`cutting_torque` at times t (s), in Nm."""

    kind: ClassVar[str] = ""

    def cutting_torque(self, t, seed: int = 0) -> np.ndarray:
        """The torque (Nm) at the times t (s); ``seed`` (sim.seed) for the random kind."""
        raise NotImplementedError


@dataclass(frozen=True, kw_only=True)
class NoDisturbance(Disturbance):
    """No cutting torque."""

    kind: ClassVar[str] = "none"

    def cutting_torque(self, t, seed=0):
        return np.zeros_like(np.asarray(t, dtype=float))


@dataclass(frozen=True, kw_only=True)
class StepsDisturbance(Disturbance):
    """``torque = [[t s, Nm], ...]``: each value held from its time on (0 before the first)."""

    kind: ClassVar[str] = "steps"
    torque: tuple[tuple[float, float], ...] = param(
        "[s, Nm]", "piecewise-constant torque, times strictly increasing from >= 0", (),
        kind="schedule")

    def cutting_torque(self, t, seed=0):
        t = np.asarray(t, dtype=float)
        out = np.zeros_like(t)
        for t0, v in self.torque:
            out[t >= t0 - AT_TOL] = v
        return out


@dataclass(frozen=True, kw_only=True)
class SineDisturbance(Disturbance):
    """offset + amplitude·sin(omega·(t − start)) from ``start`` on (0 before it)."""

    kind: ClassVar[str] = "sine"
    amplitude: float = param("Nm", "amplitude of the sine", 0.0)
    omega: float = param("rad/s", "angular frequency", 0.0)
    offset: float = param("Nm", "constant part", 0.0)
    start: float = param("s", "when it begins", 0.0, ge=0.0)

    def cutting_torque(self, t, seed=0):
        t = np.asarray(t, dtype=float)
        on = t >= self.start - AT_TOL
        return np.where(on, self.offset + self.amplitude * np.sin(self.omega * (t - self.start)),
                        0.0)


@dataclass(frozen=True, kw_only=True)
class RandomDisturbance(Disturbance):
    """A normal torque (mean ``offset``, standard deviation ``std``) redrawn every ``hold`` s
    from ``start`` on; draw j depends only on (seed, j)."""

    kind: ClassVar[str] = "random"
    std: float = param("Nm", "standard deviation", 0.0, ge=0.0)
    offset: float = param("Nm", "mean", 0.0)
    hold: float = param("s", "how long each draw is held", 0.01, gt=0.0)
    start: float = param("s", "when it begins", 0.0, ge=0.0)

    def cutting_torque(self, t, seed=0):
        t = np.asarray(t, dtype=float)
        on = t >= self.start - AT_TOL
        rng = np.random.default_rng([seed, RANDOM_SALT])
        idx = np.floor((t - self.start) / self.hold + 1e-9).astype(int)
        n = max(int(idx.max()) + 1, 1) if len(idx) else 1
        draws = (rng.normal(self.offset, self.std, size=n) if self.std > 0
                 else np.full(n, self.offset))
        return np.where(on, draws[np.clip(idx, 0, None)], 0.0)


# kind -> class, in the order the docs list them; the default kind is "none"
DISTURBANCES: dict[str, type[Disturbance]] = {
    c.kind: c for c in (NoDisturbance, StepsDisturbance, SineDisturbance, RandomDisturbance)}
