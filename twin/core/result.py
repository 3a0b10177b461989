"""The result of one run: what metrics, files, plots and recordings read (nothing re-simulates).

Physics-rate arrays have N+1 rows, t = 0 … duration; ``tau_m`` and ``mode`` in row i are the
motor torque and mesh mode applied on [t_i, t_i+1) (the last row repeats the last step's).
Control-rate arrays (the controller's internal signals) have one row per control instant.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from twin.core.wormgear import MODE_NAMES

COLUMNS = ("t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "theta_meas", "tau_m", "mode")
EXTRA_COLUMNS = ("tau_load", "p_loss")
MOTOR_COLUMNS = ("motor_angle", "motor_velocity")   # a compliant plant's ([plant] belt_stiffness)


@dataclass
class Result:
    scenario: object              # twin.core.scenario.Scenario
    t: np.ndarray                 # s
    theta: np.ndarray             # rad, true A-axis angle
    theta_dot: np.ndarray         # rad/s, true
    theta_ref: np.ndarray         # rad
    theta_ref_dot: np.ndarray     # rad/s
    theta_meas: np.ndarray        # rad, the encoder value the controller last saw
    tau_m: np.ndarray             # Nm, motor torque applied (after saturation)
    mode: np.ndarray              # int8, index into MODE_NAMES
    tau_load: np.ndarray          # Nm, τ_lt on the gear (load + cutting − viscous)
    p_loss: np.ndarray            # W, power lost in the mesh
    t_control: np.ndarray         # s, control instants
    signals: dict = field(default_factory=dict)        # name -> (K,) controller internals
    signal_units: dict = field(default_factory=dict)   # name -> unit
    tau_cmd: np.ndarray | None = None   # Nm, controller output before saturation (K,)
    status: str = "ok"            # "ok" | "diverged"
    message: str = ""
    wall_time_s: float = 0.0
    derived: dict = field(default_factory=dict)
    plant: object = None          # twin.core.plant.Plant
    controller_params: dict = field(default_factory=dict)
    motor_angle: np.ndarray | None = None      # rad, motor shaft (compliant plant only)
    motor_velocity: np.ndarray | None = None   # rad/s, motor shaft (compliant plant only)

    @property
    def error(self) -> np.ndarray:
        """e = θ − x_d (rad), the paper's convention."""
        return self.theta - self.theta_ref

    @property
    def speed_error(self) -> np.ndarray:
        return self.theta_dot - self.theta_ref_dot

    @property
    def mode_names(self) -> list[str]:
        return [MODE_NAMES[m] for m in self.mode]

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0


def per_row(values: list, starts: list, rows: int, before: float) -> np.ndarray:
    """A value per row from values held from each start row on (``before`` if none)."""
    if not values:
        return np.full(rows, before)
    counts = np.diff(np.append(np.asarray(starts, dtype=np.int64), rows))
    counts[-1] = max(counts[-1], 0)
    out = np.repeat(np.asarray(values, dtype=float), counts)
    return out[:rows]
