"""Reference trajectories x_d(t) with analytic ẋ_d and ẍ_d (vectorised over t)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Reference:
    """``kind`` "sine": amplitude·sin(omega·t + phase); "step": value from ``at`` on (before
    it, the initial angle); "hold": the initial angle throughout. Angles rad, omega rad/s."""

    kind: str
    amplitude: float = 0.0
    omega: float = 0.0
    phase: float = 0.0
    value: float = 0.0
    at: float = 0.0
    theta0: float = 0.0

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        if self.kind == "sine":
            arg = self.omega * t + self.phase
            a, w = self.amplitude, self.omega
            return a * np.sin(arg), a * w * np.cos(arg), -a * w * w * np.sin(arg)
        zero = np.zeros_like(t)
        if self.kind == "step":
            return np.where(t >= self.at, self.value, self.theta0), zero, zero
        if self.kind == "hold":
            return zero + self.theta0, zero, zero
        raise ValueError(f"unknown reference kind {self.kind!r}")
