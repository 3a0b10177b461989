"""The task: what the axis is asked to follow (the reference x_d) and the cutting torque it
suffers (the disturbance), as profiles over time; the plant knows neither.

This is dm_control's Physics / Task split: the twin steps the plant, the task says what the
axis should do and what pushes on it. The profiles themselves are the reference's and the
disturbance's (twin.core.references, twin.core.disturbances), vectorised over t (numpy arrays).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.core.disturbances import Disturbance
from twin.core.references import Reference


@dataclass(frozen=True)
class Task:
    """A reference and a disturbance, seeded (sim.seed)."""

    reference: Reference
    disturbance: Disturbance
    seed: int = 0

    @classmethod
    def of(cls, scenario) -> "Task":
        return cls(scenario.reference, scenario.disturbance, scenario.sim.seed)

    def setpoint(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x_d rad, ẋ_d rad/s, ẍ_d rad/s²) at the times t (s)."""
        return self.reference(t)

    def cutting_torque(self, t) -> np.ndarray:
        """The external cutting torque on the gear (Nm) at the times t (s), held per step."""
        return self.disturbance.cutting_torque(t, self.seed)
