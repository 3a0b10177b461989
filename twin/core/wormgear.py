"""The lossy, self-locking worm-gear mesh (docs/model.md), with no MuJoCo in it.

Eq. 1 of the paper, with θ the gear (A-axis) angle, τ_b = i_b·τ_m the torque at the worm and
τ_lt the load torque on the gear (positive when it pushes θ positive):

    (A + C·J_g)·θ̈ = τ_b + C·τ_lt                                   (eq. 1)

C is C1 or C2 by the direction of power flow through the mesh. The mesh torque on the gear is
T_g = J_g θ̈ − τ_lt = (J_g τ_b − A τ_lt)/(A + C J_g); its sign is that of
φ = J_g τ_b − A τ_lt because A + C J_g > 0.

* moving: T_g·θ̇ > 0 means the worm drives the gear (C1, ``FWD``); otherwise the gear drives
  the worm (C2, ``BACK``). The paper's case list after eq. 1 has C1 and C2 the other way round
  (docs/model.md, erratum 1): taken literally the mesh would create energy, so the power-flow
  rule is used here.
* at rest: stuck while τ_b lies between −C1·τ_l and −C2·τ_l (inclusive); outside the band the
  axis starts in the one direction and mode that are consistent.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

STUCK, FWD, BACK = 0, 1, 2
MODE_NAMES = ("stuck", "fwd", "back")

MESH_KINDS = ("paper", "consistent")


class EnergyCreatingMeshWarning(UserWarning):
    """The parameters let the back-driven (paper) mesh create energy."""


def mesh_coefficients(alpha_deg: float, lambda_deg: float, r_w: float, r_g: float, mu: float,
                      mesh: str = "paper", i_wg: float = 90.0) -> tuple[float, float, float]:
    """(C1, C2, C0) of eq. 1.

    C1 (worm drives) and C2 (gear drives) as printed after eq. 1, C0 = r_w tan λ / r_g their
    frictionless value. ``mesh="consistent"`` scales all three by 1/(C0·i_wg) so that the
    lossless mesh conserves power (1/C0 = 51.4 is not i_wg = 90 with Table 4's radii).
    """
    if mesh not in MESH_KINDS:
        raise ValueError(f"mesh must be one of {MESH_KINDS}, not {mesh!r}")
    a, lam = math.radians(alpha_deg), math.radians(lambda_deg)
    ca, sl, cl = math.cos(a), math.sin(lam), math.cos(lam)
    if not ca * cl - mu * sl > 0.0:
        raise ValueError(f"mu = {mu:g} reaches cos α cos λ / sin λ = {ca * cl / sl:.6g}: the "
                         "worm could not drive the gear at all (C1 infinite)")
    c1 = r_w * (ca * sl + mu * cl) / (r_g * (ca * cl - mu * sl))
    c2 = r_w * (ca * sl - mu * cl) / (r_g * (ca * cl + mu * sl))
    c0 = r_w * math.tan(lam) / r_g
    if mesh == "consistent":
        scale = 1.0 / (c0 * i_wg)
        c1, c2, c0 = c1 * scale, c2 * scale, c0 * scale
    return c1, c2, c0


@dataclass(frozen=True)
class WormGear:
    """Eq. 1 for given inertias and mesh coefficients; all methods are pure.

    A = J_w·i_wg (kg m²), J_g the gear-side inertia (kg m²), C1, C2, C0 dimensionless.
    """

    A: float
    J_g: float
    C1: float
    C2: float
    C0: float
    i_wg: float

    def __post_init__(self):
        for c in (self.C1, self.C2):
            if not self.A + c * self.J_g > 0:
                raise ValueError(f"A + C·J_g = {self.A + c * self.J_g:.6g} kg m² must be > 0 "
                                 f"(C = {c:.6g}): eq. 1 would have no positive inertia")
        if self.C1 < self.C2:
            raise ValueError("C1 < C2: the mesh friction coefficient must be >= 0")

    # -- eq. 1 -----------------------------------------------------------------------------
    def coefficient(self, mode: int) -> float:
        return self.C1 if mode == FWD else self.C2

    def acceleration(self, mode: int, tau_b, tau_lt):
        """θ̈ (rad/s²) by eq. 1 in ``mode`` (0 when stuck)."""
        if mode == STUCK:
            return 0.0 * tau_b
        c = self.coefficient(mode)
        return (tau_b + c * tau_lt) / (self.A + c * self.J_g)

    def mesh_torque(self, C, tau_b, tau_lt):
        """T_g = J_g θ̈ − τ_lt, the torque the mesh puts on the gear (Nm)."""
        return self.power_flow(tau_b, tau_lt) / (self.A + C * self.J_g)

    def power_flow(self, tau_b, tau_lt):
        """φ = J_g τ_b − A τ_lt (Nm·kg m²): its sign is the sign of the mesh torque T_g."""
        return self.J_g * tau_b - self.A * tau_lt

    def mode(self, theta_dot: float, tau_b: float, tau_lt: float) -> tuple[int, int]:
        """The power-flow rule: (mode, direction ±1) for the next instant, or (STUCK, 0).

        Moving, the worm drives the gear (FWD, C1) when T_g·θ̇ > 0, i.e. φ·θ̇ > 0, else the
        gear drives the worm (BACK, C2). At rest, the band rule (``start_mode``). Every mode
        decision of the twin (a physics step, the check after it, an event, the final row)
        is this function.
        """
        if theta_dot == 0.0:
            return self.start_mode(tau_b, tau_lt)
        return ((FWD if self.power_flow(tau_b, tau_lt) * theta_dot > 0.0 else BACK),
                (1 if theta_dot > 0.0 else -1))

    def start_mode(self, tau_b: float, tau_lt: float) -> tuple[int, int]:
        """At rest: (mode, direction ±1) the axis starts in, or (STUCK, 0) (the band rule).

        For each direction σ the power-flow rule gives the mode (FWD if σ·φ > 0); the axis
        starts in σ if eq. 1 in that mode accelerates it in σ. At most one σ qualifies
        (C2 <= C1); none means τ_b lies in the stuck band [−C1 τ_l, −C2 τ_l] (inclusive).
        """
        phi = self.power_flow(tau_b, tau_lt)
        for sigma in (1, -1):
            worm_drives = sigma * phi > 0.0
            c = self.C1 if worm_drives else self.C2
            if sigma * (tau_b + c * tau_lt) > 0.0:
                return (FWD if worm_drives else BACK), sigma
        return STUCK, 0

    def stuck_band(self, tau_l: float) -> tuple[float, float]:
        """(low, high) of the motor-side torque τ_b that keeps the axis at rest (Nm)."""
        a, b = -self.C1 * tau_l, -self.C2 * tau_l
        return (min(a, b), max(a, b))

    def loss_power(self, mode, theta_dot, tau_b, tau_lt):
        """Power lost in the mesh (W): P = T_w ω_w − T_g θ̇ = T_g θ̇ (C i_wg − 1), vectorised."""
        mode = np.asarray(mode)
        c = np.where(mode == FWD, self.C1, self.C2)
        tg = self.mesh_torque(c, np.asarray(tau_b, float), np.asarray(tau_lt, float))
        return np.where(mode == STUCK, 0.0, tg * np.asarray(theta_dot, float) * (c * self.i_wg - 1.0))

    # -- checks ----------------------------------------------------------------------------
    def can_create_energy(self) -> bool:
        """True if some motion would make the mesh a source of power.

        Loss is T_g θ̇ (C i_wg − 1): with T_g θ̇ > 0 in FWD it needs C1 i_wg >= 1, with
        T_g θ̇ <= 0 in BACK it needs C2 i_wg <= 1. The consistent mesh always satisfies both
        (C/C0 = the efficiencies); the paper's mesh fails the second for small μ.
        """
        tol = 1e-12
        return self.C1 * self.i_wg < 1.0 - tol or self.C2 * self.i_wg > 1.0 + tol

    def warn_if_energy_creating(self, mesh: str, mu: float) -> None:
        if self.can_create_energy():
            warnings.warn(
                f"mesh = {mesh!r} with mu = {mu:g}: C1·i_wg = {self.C1 * self.i_wg:.3f}, "
                f"C2·i_wg = {self.C2 * self.i_wg:.3f}; the back-driven mesh can create energy "
                "(eq. 1's radii give 1/C0 = 51.4, not i_wg). Use mesh = \"consistent\" for a "
                "power-conserving mesh.", EnergyCreatingMeshWarning, stacklevel=3)

    @property
    def self_locking(self) -> bool:
        """C2 < 0: the gear cannot drive the worm, the load is held with no motor torque."""
        return self.C2 < 0.0

    @property
    def g1(self) -> float:
        return 1.0 / (self.A + self.C1 * self.J_g)

    @property
    def g2(self) -> float:
        return 1.0 / (self.A + self.C2 * self.J_g)
