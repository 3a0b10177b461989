"""The frequency-response experiments' excitation and operating point (a-axis frf): shared by
the plant's experiment (twin/studies/frf.py) and the controller's open loop
(twin/studies/frf_loop.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Experiment:
    """The settings of one frequency-response experiment (the command's options)."""

    speed: float          # rad/s, |θ̇| of the operating point
    amplitude: float      # Nm, RMS of the multisine
    period: float         # s, one multisine period (the line spacing is 1/period)
    periods: int          # periods run (the first is dropped)
    f_max: float | None   # Hz, highest line (default: from the belt's resonance and dt)


def multisine(lines: np.ndarray, period: float, dt: float, rms: float) -> np.ndarray:
    """One period of Σ cos(2π f_k t + φ_k) over ``lines`` (Hz, multiples of 1/period) with
    Schroeder phases φ_k = −π k(k−1)/K (a low crest factor), scaled to ``rms`` (Nm)."""
    n = int(round(period / dt))
    t = np.arange(n) * dt
    K = len(lines)
    k = np.arange(1, K + 1)
    phases = -math.pi * k * (k - 1) / K
    x = np.cos(2 * math.pi * lines[:, None] * t[None, :] + phases[:, None]).sum(axis=0)
    return x * (rms / np.sqrt(np.mean(x ** 2)))


def operating_speed(der, th0: float, speed: float) -> float:
    """θ̇ of the operating point (rad/s): |θ̇| = ``speed`` in fwd at θ0, the motor lifting the
    load (θ̇ against the load torque's sign)."""
    tau_l = der.mgd * math.cos(th0)
    return -math.copysign(speed, tau_l if tau_l != 0.0 else 1.0)
