"""Encoder and velocity estimate, as the drive sees the axis at the control instants."""

from __future__ import annotations

import math


class Encoder:
    """Angle quantized to ``step_deg`` (0 = ideal); velocity by backward difference at the
    control rate (``velocity = "estimate"``) or the true θ̇ (``"ideal"``).

    The RCN228's measuring step is 0.0001° (1.745e-6 rad); a difference over 0.01 s resolves
    1.7e-4 rad/s. At the first instant there is no previous sample: the estimate is 0.
    """

    def __init__(self, step_deg: float = 1e-4, velocity: str = "estimate", dt: float = 0.01):
        if velocity not in ("estimate", "ideal"):
            raise ValueError(f"velocity must be 'estimate' or 'ideal', not {velocity!r}")
        self.q = math.radians(step_deg)
        self.estimate = velocity == "estimate"
        self.dt = dt
        self.prev = None

    def reset(self) -> None:
        self.prev = None

    def quantize(self, theta: float) -> float:
        q = self.q
        return math.floor(theta / q + 0.5) * q if q > 0.0 else theta

    def __call__(self, theta: float, theta_dot: float) -> tuple[float, float]:
        q = self.q   # quantize(), inlined: this runs every control period
        th = math.floor(theta / q + 0.5) * q if q > 0.0 else theta
        if self.estimate:
            w = 0.0 if self.prev is None else (th - self.prev) / self.dt
        else:
            w = theta_dot
        self.prev = th
        return th, w
