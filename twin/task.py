"""The task: what the axis is asked to follow (the reference x_d) and the cutting torque it
suffers (the disturbance), as profiles over time; the plant knows neither.

This is dm_control's Physics / Task split: the twin steps the plant, the task says what the
axis should do and what pushes on it. Both profiles are vectorised over t (numpy arrays).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.references import Reference

RANDOM_SALT = 0xC0FFEE   # second seed word of the random disturbance (sim.seed is the first)
AT_TOL = 1e-12           # s: a profile change at t0 applies from the physics step starting at t0


@dataclass(frozen=True)
class Task:
    """A reference and a disturbance (``twin.scenario.DisturbanceConfig``), seeded."""

    reference: Reference
    disturbance: object
    seed: int = 0

    @classmethod
    def of(cls, scenario) -> "Task":
        return cls(scenario.reference, scenario.disturbance, scenario.sim.seed)

    def setpoint(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x_d rad, ẋ_d rad/s, ẍ_d rad/s²) at the times t (s)."""
        return self.reference(t)

    def cutting_torque(self, t) -> np.ndarray:
        """The external cutting torque on the gear (Nm) at the times t (s), held per step.

        "steps": held from each listed time on; "sine": offset + amplitude·sin(ω(t − start))
        from ``start`` on; "random": normal draws (mean offset, std) redrawn every ``hold`` s
        from ``start`` on, draw j depending only on (seed, j).
        """
        d = self.disturbance
        t = np.asarray(t, dtype=float)
        if d.kind == "none":
            return np.zeros_like(t)
        if d.kind == "steps":
            out = np.zeros_like(t)
            for t0, v in d.torque:
                out[t >= t0 - AT_TOL] = v
            return out
        on = t >= d.start - AT_TOL
        if d.kind == "sine":
            return np.where(on, d.offset + d.amplitude * np.sin(d.omega * (t - d.start)), 0.0)
        if d.kind != "random":
            raise ValueError(f"unknown disturbance kind {d.kind!r}")
        rng = np.random.default_rng([self.seed, RANDOM_SALT])
        idx = np.floor((t - d.start) / d.hold + 1e-9).astype(int)
        n = max(int(idx.max()) + 1, 1) if len(idx) else 1
        draws = rng.normal(d.offset, d.std, size=n) if d.std > 0 else np.full(n, d.offset)
        return np.where(on, draws[np.clip(idx, 0, None)], 0.0)
