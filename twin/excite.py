"""The identification experiment: an open-loop torque schedule that excites every parameter.

``design(duration)`` returns a scenario (controller ``open_loop``) whose schedule moves the
axis from rest to rest between targets inside the A-axis range: fast moves (45 Nm: strong
acceleration for the inertia, high speed for the viscous term), slow moves (a torque just
outside the self-locking band: the mesh friction and the load), on both sides of θ = −90°
(both signs of the load torque m g d cos θ), each accelerated in the worm-driven mode (fwd)
and braked in the back-driven one (back), with self-locked holds between them, at zero torque
and under a torque inside the band. Each move is aimed with the model's plant (bisection on
the acceleration time, simulated on the twin); the result is checked by simulating it on the
model and on perturbed plants (:func:`check`).
"""

from __future__ import annotations

import math

import numpy as np

from twin.plant import Plant
from twin.params import PlantParams
from twin.twin import Twin

DT = 0.001          # s, the schedule's time resolution (and the design simulation's step)
FAST_NM = 45.0      # Nm, motor torque of a fast move (the limit is 50 Nm)
SLOW_OVER_NM = 3.0  # Nm beyond the self-locking band edge: a slow move
SLOW_BRAKE_NM = 15.0
CATCH_FRACTION = 0.4  # the hold after a brake: a torque this fraction of the way from 0 to the
# band edge on the braking side. At rest it is self-locked; if the axis (on a plant unlike the
# model) still moves, it keeps braking instead of letting it coast.
MIN_HOLD_S = 0.25
# (target deg, "fast" | "slow", hold kind after it): visits both sides of −90°
# (targets avoid θ ≈ −90°, where the load and the self-locking band vanish: there nothing
# brakes an axis that still moves)
MOVES = (
    (-105.0, "fast", "zero"), (-60.0, "slow", "band"), (15.0, "fast", "zero"),
    (-30.0, "slow", "band"), (-110.0, "fast", "zero"), (-70.0, "slow", "zero"),
    (10.0, "fast", "band"), (-45.0, "fast", "zero"), (-10.0, "slow", "band"),
    (-105.0, "fast", "zero"), (-65.0, "slow", "zero"), (0.0, "fast", "band"),
    (-40.0, "fast", "zero"),
)
RANGE_MARGIN_DEG = 5.0     # the check: the axis stays this far inside [−120°, +30°]
PERTURB = ({}, {"mu": 0.8}, {"mu": 1.2}, {"J_s": 0.8}, {"J_s": 1.2}, {"load_mass": 0.8},
           {"load_mass": 1.2}, {"viscous": 5.0})


def _band(plant: Plant, theta: float) -> tuple[float, float]:
    """The motor torques (Nm) between which the axis at rest at θ stays self-locked."""
    d = plant.derived
    tl = d.mgd * math.cos(theta)
    lo, hi = sorted((-d.C1 * tl, -d.C2 * tl))
    return lo / d.i_b, hi / d.i_b


class _Designer:
    def __init__(self, plant: Plant):
        self.plant = plant
        self.sc = {"name": "excite-design", "sim": {"duration": 6.0, "dt_physics": DT,
                                                    "dt_control": DT},
                   "sensors": {"encoder_step_deg": 0.0, "velocity": "ideal"}}
        self.tw = Twin(self.sc, plant)

    def move(self, th0: float, n_acc: int, tau_a: float, tau_r: float):
        """From rest at th0: tau_a for n_acc periods, then tau_r until the axis stops.
        Returns (θ at the stop, braking periods) or None if it never stops in 6 s."""
        tw = self.tw
        obs = tw.reset((th0, 0.0))
        for _ in range(n_acc):
            obs = tw.step(tau_a)
        if obs.theta_dot == 0.0:
            return obs.theta, 0
        sgn = 1.0 if obs.theta_dot > 0 else -1.0
        n = 0
        while not tw.done:
            obs = tw.step(tau_r)
            n += 1
            if obs.theta_dot * sgn <= 0.0:
                return obs.theta, n
        return None

    def aim(self, th0: float, target: float, speed: str):
        """(tau_a, n_acc, tau_r, n_brake, θ reached) of a move from th0 towards target."""
        d = 1.0 if target > th0 else -1.0
        if speed == "fast":
            tau_a, tau_r = d * FAST_NM, -d * FAST_NM
        else:
            lo, hi = _band(self.plant, th0)
            tau_a = (hi if d > 0 else lo) + d * SLOW_OVER_NM
            tau_r = -d * SLOW_BRAKE_NM
        a, b = 1, 1
        while True:       # grow until the move reaches the target
            r = self.move(th0, b, tau_a, tau_r)
            if r is None or (r[0] - target) * d >= 0.0 or b > 5000:
                break
            a, b = b, 2 * b
        best = None
        while b - a > 1:
            m = (a + b) // 2
            r = self.move(th0, m, tau_a, tau_r)
            if r is not None and (r[0] - target) * d < 0.0:
                a, best = m, (m, r)
            else:
                b = m
        if best is None:
            best = (a, self.move(th0, a, tau_a, tau_r))
        n_acc, (th, n_br) = best
        return tau_a, n_acc, tau_r, n_br, th


def design(duration: float = 20.0, theta0: float = 0.0, plant: Plant | None = None) -> dict:
    """The excitation scenario (a TOML-ready dict) for ``duration`` s from rest at theta0."""
    plant = plant if plant is not None else Plant(PlantParams())
    des = _Designer(plant)
    moves, th, used = [], theta0, 0.0
    for target_deg, speed, hold in MOVES:
        tau_a, n_acc, tau_r, n_br, th1 = des.aim(th, math.radians(target_deg), speed)
        t_move = (n_acc + n_br) * DT
        if used + t_move + MIN_HOLD_S * (len(moves) + 2) > duration:
            break
        lo, hi = _band(plant, th1)
        tau_h = CATCH_FRACTION * (lo if tau_r < 0 else hi)
        moves.append((tau_a, n_acc, tau_r, n_br, tau_h, hold == "zero"))
        used += t_move
        th = th1
    hold = (duration - used) / (len(moves) + 1)
    sched = [[0.0, 0.0]]
    t = _grid(hold)
    for tau_a, n_acc, tau_r, n_br, tau_h, zero in moves:
        sched.append([t, tau_a])
        t = _grid(t + n_acc * DT)
        sched.append([t, tau_r])
        t = _grid(t + n_br * DT)
        sched.append([t, tau_h])   # self-locked under a torque inside the band
        if zero:                   # then self-locked with no torque
            sched.append([_grid(t + hold / 2), 0.0])
        t = _grid(t + hold)
    return {
        "name": "excite",
        "description": f"Identification experiment ({duration:g} s, a-axis excite): "
                       f"{len(moves)} open-loop moves from rest to rest (fast at "
                       f"{FAST_NM:g} Nm, slow just outside the self-locking band) on both sides "
                       "of -90 deg, with self-locked holds between them; log t, tau_m, theta "
                       "and fit with a-axis identify",
        "sim": {"duration": float(duration), "dt_physics": DT, "dt_control": DT,
                "x0": [float(theta0), 0.0]},
        "reference": {"kind": "hold"},
        "controller": {"kind": "open_loop", "torque": sched},
        "sensors": {"velocity": "ideal"},
        "expect": {"status": "ok"},
    }


def _grid(t: float) -> float:
    return round(t / DT) * DT


def check(scenario: dict, perturb=PERTURB) -> list[dict]:
    """Simulate the experiment on the model's plant and on perturbed ones (factors on the
    model's values; viscous in Nm·s/rad): θ range (deg), modes visited, load signs, in range."""
    from twin.plant import model_defaults
    from twin.runner import simulate
    from twin.wormgear import MODE_NAMES
    base = model_defaults()
    lo, hi = (math.degrees(x) for x in base["joint_range"])
    out = []
    for p in perturb:
        plant = {k: (v if k == "viscous" else v * base[k]) for k, v in p.items()}
        r = simulate({**scenario, "plant": plant})
        deg = np.degrees(r.theta)
        moving = r.theta_dot != 0.0
        out.append({
            "perturbation": p, "status": r.status,
            "theta_min_deg": float(deg.min()), "theta_max_deg": float(deg.max()),
            "modes": sorted({MODE_NAMES[m] for m in np.unique(r.mode)}),
            "load_signs_moving": sorted({int(s) for s in np.sign(np.cos(r.theta[moving]))}),
            "max_abs_speed_rad_s": float(np.max(np.abs(r.theta_dot))),
            "in_range": bool(deg.min() >= lo + RANGE_MARGIN_DEG
                             and deg.max() <= hi - RANGE_MARGIN_DEG),
        })
    return out
