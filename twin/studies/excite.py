"""The identification experiment: an open-loop torque schedule that excites every parameter.

``design(duration)`` returns a scenario (controller ``open_loop``) whose schedule moves the
axis from rest to rest between targets inside the A-axis range: fast moves (45 Nm: strong
acceleration for the inertia, high speed for the viscous term), slow moves (a torque just
outside the self-locking band: the mesh friction and the load), bounces past θ = −90° (the
other sign of the load torque m g d cos θ), each accelerated in the worm-driven mode (fwd)
and braked in the back-driven one (back), with self-locked holds between them, under a torque
inside the band and at zero torque. Each move is aimed with the model's plant (bisection on
the acceleration time, simulated on the twin); the result is checked by simulating it on the
model and on perturbed plants (:func:`check`).
"""

from __future__ import annotations

import math

import numpy as np

from twin.core.plant import Plant
from twin.core.params import PlantParams
from twin.core.loop import ClosedLoop
from twin.core.twin import Twin

DT = 0.001          # s, the schedule's time resolution (and the design simulation's step)
FAST_NM = 45.0      # Nm, motor torque of a fast move (the limit is 50 Nm)
SLOW_OVER_NM = 6.0  # Nm beyond the self-locking band edge: a slow move
SLOW_BRAKE_NM = 15.0
CATCH_FRACTION = 0.4  # the hold after a brake: a torque this fraction of the way from 0 to the
# band edge on the braking side. At rest it is self-locked; if the axis (on a plant unlike the
# model) still moves, it keeps braking instead of letting it coast.
MIN_HOLD_S = 0.25
MIN_DURATION_S = 3.0       # s: room for the first move and its holds
# (target deg, "fast" | "slow", hold kind after it): visits both sides of −90°
# (stop target deg, "fast" | "slow" | "bounce", hold kind after it, bounce turning point deg).
# The axis stops only where |cos θ| >= 0.5: the self-locking band is then wide and catches an
# axis that a plant unlike the model leaves still moving. Near −90° the load, and with it the
# band, vanishes: the far side (both load signs) is visited by "bounce" moves that turn there
# without stopping and come back.
MOVES = (
    (-45.0, "fast", "zero", None), (-20.0, "slow", "band", None),
    (-55.0, "bounce", "zero", -100.0), (10.0, "fast", "band", None),
    (-30.0, "slow", "zero", None), (-60.0, "bounce", "band", -97.0),
    (-25.0, "slow", "zero", None), (8.0, "fast", "band", None),
    (-50.0, "bounce", "zero", -100.0), (0.0, "slow", "zero", None),
    (-40.0, "fast", "band", None), (-55.0, "bounce", "zero", -100.0),
    (-10.0, "fast", "zero", None),
)
RANGE_MARGIN_DEG = 5.0     # the check: the axis stays this far inside [−120°, +30°]
BELT_CHIRP_NM = 4.0       # Nm, amplitude of the chirp on a fast move behind a belt (45 + 4 < 50)
BELT_CHIRP_LO_HZ = 20.0   # its band: from here to BELT_CHIRP_OVER × the belt's resonance
BELT_CHIRP_OVER = 1.5
BELT_SAMPLES = 8          # log (and schedule) samples per period of the resonance, at least
BELT_STEP = 0.3           # the simulation's step: at most this over the belt's fastest rate
PERTURB = ({}, {"mu": 0.8}, {"mu": 1.2}, {"J_s": 0.8}, {"J_s": 1.2}, {"load_mass": 0.8},
           {"load_mass": 1.2}, {"viscous": 5.0})


def _band(plant: Plant, theta: float) -> tuple[float, float]:
    """The motor torques (Nm) between which the axis at rest at θ stays self-locked."""
    d = plant.derived
    tl = d.mgd * math.cos(theta)
    lo, hi = sorted((-d.C1 * tl, -d.C2 * tl))
    return lo / d.i_b, hi / d.i_b


class CannotMove(ArithmeticError):
    """This plant cannot be driven through the experiment's moves (a load the motor cannot
    move, a friction it cannot overcome)."""


class _Designer:
    def __init__(self, plant: Plant):
        self.plant = plant
        self.sc = {"name": "excite-design", "sim": {"duration": 6.0, "dt_physics": DT,
                                                    "dt_control": DT},
                   "sensors": {"encoder_step_deg": 0.0, "velocity": "ideal"}}
        self.tw = ClosedLoop(Twin(self.sc, plant))

    def move(self, th0: float, phases, tau_end: float):
        """From rest at th0: each (torque Nm, periods) of ``phases``, then tau_end until θ̇
        passes zero. Returns (θ there, periods of tau_end), or None if it never does in 6 s."""
        tw = self.tw
        obs = tw.reset((th0, 0.0))
        for tau, n in phases:
            for _ in range(n):
                if tw.done:          # the phases alone take longer than a design run
                    return None
                obs = tw.step(tau)
        if obs.theta_dot == 0.0:
            return obs.theta, 0
        sgn = 1.0 if obs.theta_dot > 0 else -1.0
        n = 0
        while not tw.done:
            obs = tw.step(tau_end)
            n += 1
            if obs.theta_dot * sgn <= 0.0:
                return obs.theta, n
        return None

    def _search(self, reach, target: float, d: float):
        """The largest n whose ``reach(n)`` = (θ, m) stays short of target (direction d)."""
        def short(r):
            return r is not None and (r[0] - target) * d < 0.0
        a, b = 0, 1
        while short(reach(b)) and b < 8000:    # grow until the target is passed
            a, b = b, 2 * b
        while b - a > 1:
            m = (a + b) // 2
            if short(reach(m)):
                a = m
            else:
                b = m
        n = max(a, 1)
        r = reach(n)
        if r is None:
            raise CannotMove(f"no torque schedule of at most {FAST_NM:g} Nm brings the axis "
                             f"to {math.degrees(target):.1f} deg and to rest within "
                             f"{self.sc['sim']['duration']:g} s")
        return n, r

    def aim(self, th0: float, target: float, speed: str, turn: float | None = None):
        """The phases [(torque Nm, periods), ...] of a move from rest at th0 to rest near
        target, and the θ (rad) reached."""
        d = 1.0 if target > th0 else -1.0
        lo, hi = _band(self.plant, th0)
        if not -FAST_NM < lo <= hi < FAST_NM:      # found at once, not after the search
            raise CannotMove(f"at {math.degrees(th0):.1f} deg the axis moves only beyond "
                             f"[{lo:.3g}, {hi:.3g}] Nm of motor torque, more than the "
                             f"{FAST_NM:g} Nm of a move")
        if speed == "bounce":   # away past the turning point and back, without a stop there
            e = 1.0 if turn > th0 else -1.0
            ta, tr = e * FAST_NM, -e * FAST_NM
            n1, (_, n_turn) = self._search(lambda n: self.move(th0, [(ta, n)], tr), turn, e)
            n2, (th, n3) = self._search(
                lambda n: self.move(th0, [(ta, n1), (tr, n_turn + n)], ta), target, -e)
            return [(ta, n1), (tr, n_turn + n2), (ta, n3)], th
        if speed == "fast":
            ta, tr = d * FAST_NM, -d * FAST_NM
        else:
            lo, hi = _band(self.plant, th0)
            ta = (hi if d > 0 else lo) + d * SLOW_OVER_NM
            tr = -d * SLOW_BRAKE_NM
        n1, (th, n2) = self._search(lambda n: self.move(th0, [(ta, n)], tr), target, d)
        return [(ta, n1), (tr, n2)], th


def design(duration: float = 20.0, theta0: float = 0.0, plant: Plant | None = None) -> dict:
    """The excitation scenario (a TOML-ready dict) for ``duration`` s from rest at theta0."""
    plant = plant if plant is not None else Plant(PlantParams())
    des = _Designer(plant)
    moves, th, used = [], theta0, 0.0
    for target_deg, speed, hold, turn_deg in MOVES:
        phases, th1 = des.aim(th, math.radians(target_deg), speed,
                              None if turn_deg is None else math.radians(turn_deg))
        t_move = sum(n for _, n in phases) * DT
        if used + t_move + MIN_HOLD_S * (len(moves) + 2) > duration:
            break
        lo, hi = _band(plant, th1)
        tau_h = CATCH_FRACTION * (lo if phases[-1][0] < 0 else hi)
        moves.append((phases, tau_h, hold == "zero"))
        used += t_move
        th = th1
    hold = (duration - used) / (len(moves) + 1)
    sched = [[0.0, 0.0]]
    t = _grid(hold)
    for phases, tau_h, zero in moves:
        for tau, n in phases:
            sched.append([t, round(tau, 4)])
            t = _grid(t + n * DT)
        sched.append([t, round(tau_h, 4)])   # self-locked under a torque inside the band
        if zero:                             # then self-locked with no torque
            sched.append([_grid(t + hold / 2), 0.0])
        t = _grid(t + hold)
    sim = {"duration": float(duration), "dt_physics": DT, "dt_control": DT,
           "x0": [float(theta0), 0.0]}
    if plant.belt is not None:      # behind a belt: its resonance too
        sched, sim = _belt_chirps(sched, plant, sim)
    return {
        "name": "excite",
        "description": f"Identification experiment ({duration:g} s, a-axis excite): "
                       f"{len(moves)} open-loop moves from rest to rest (fast at "
                       f"{FAST_NM:g} Nm, slow just outside the self-locking band) on both sides "
                       "of -90 deg, with self-locked holds between them; log t, tau_m, theta "
                       "and fit with a-axis identify",
        "sim": sim,
        "reference": {"kind": "hold"},
        "controller": {"kind": "open_loop", "torque": sched},
        "sensors": {"velocity": "ideal"},
        "expect": {"status": "ok"},
    }


def belt_resonance(plant: Plant) -> float:
    """The belt's highest resonance (Hz) over the moving mesh modes."""
    b, g, der = plant.belt.values, plant.gear, plant.derived
    return max(b.frequencies(C, g.J_g, der.i_b)[0] for C in (g.C1, g.C2))


def _belt_chirps(sched: list, plant: Plant, sim: dict) -> tuple[list, dict]:
    """On every fast move's acceleration and braking (the axis moving: the belt's resonance
    shows in θ), a linear chirp of BELT_CHIRP_NM from BELT_CHIRP_LO_HZ to BELT_CHIRP_OVER ×
    the resonance, on a grid of DT/n with at least BELT_SAMPLES samples per resonance
    period; the simulation's step resolves the belt. Returns (schedule, sim)."""
    from twin.core.belt_step import fastest_rate
    f_r = belt_resonance(plant)
    n = max(1, math.ceil(DT * BELT_SAMPLES * f_r - 1e-9))
    dt = DT / n
    n_sub = max(1, math.ceil(dt * fastest_rate(plant) / BELT_STEP - 1e-9))
    f_hi = BELT_CHIRP_OVER * f_r
    out = []
    for (t0, tau), nxt in zip(sched, sched[1:] + [[sim["duration"], 0.0]]):
        span = nxt[0] - t0
        if abs(tau) != FAST_NM or span < 0.05:
            out.append([t0, tau])
            continue
        k = np.arange(round(span / dt))
        tk = k * dt
        phase = 2 * math.pi * (BELT_CHIRP_LO_HZ * tk + (f_hi - BELT_CHIRP_LO_HZ) * tk ** 2
                               / (2 * span))
        out += [[round(t0 + a, 9), round(tau + BELT_CHIRP_NM * math.sin(p), 4)]
                for a, p in zip(tk.tolist(), phase.tolist())]
    return out, {**sim, "dt_physics": dt / n_sub, "dt_control": dt}


def _grid(t: float) -> float:
    return round(round(t / DT) * DT, 9)


def check(scenario: dict, perturb=PERTURB, base_plant: dict | None = None) -> list[dict]:
    """Simulate the experiment on its plant and on perturbed ones (factors on that plant's
    values; viscous in Nm·s/rad): θ range (deg), modes visited, load signs, in range."""
    from twin.core.runner import simulate
    from twin.core.scenario import from_dict
    from twin.core.twin import build_plant
    from twin.core.wormgear import MODE_NAMES
    plant0 = dict(base_plant or scenario.get("plant", {}))
    p0 = build_plant(from_dict({**scenario, "plant": plant0}))
    values = p0.values
    lo, hi = (math.degrees(x) for x in p0.joint_range)
    out = []
    for p in perturb:
        plant = dict(plant0)
        plant.update({k: (v if k == "viscous" else v * values[k]) for k, v in p.items()})
        r = simulate({**scenario, "plant": plant})
        deg = np.degrees(r.theta)
        moving = r.theta_dot != 0.0
        out.append({
            "perturbation": p, "status": r.status,
            "theta_min_deg": float(deg.min()), "theta_max_deg": float(deg.max()),
            "modes": sorted({MODE_NAMES[m] for m in np.unique(r.mode)}),
            "load_signs_moving": sorted({int(s) for s in np.sign(np.cos(r.theta[moving]))}),
            "max_abs_speed_rad_s": float(np.max(np.abs(r.theta_dot))),
            "in_range": bool(r.status == "ok" and deg.min() >= lo + RANGE_MARGIN_DEG
                             and deg.max() <= hi - RANGE_MARGIN_DEG),
        })
    return out


def main(args) -> int:
    """The ``a-axis excite`` command (twin/cli.py parses the arguments)."""
    from twin import checks
    from twin.errors import ScenarioError
    from twin.outputs.files import write_atomic
    from twin.outputs.report import EXIT_OK, cannot_write
    from twin.core.scenario import Scenario, from_dict, load_scenario, to_toml
    from twin.core.twin import build_plant

    src = args.out
    checks.nonempty(args.out, "--out", src)
    if not (MIN_DURATION_S <= args.duration <= 3600.0):
        raise ScenarioError("--duration", f"must be between {MIN_DURATION_S:g} and 3600 s, got "
                            f"{args.duration:g}", src)
    base = load_scenario(args.base) if args.base else Scenario("excite")
    out = checks.out_file(args.out, "--out", src)
    plant = build_plant(base)
    try:
        sc = design(args.duration, plant=plant)
    except CannotMove as e:
        raise ScenarioError("--base", f"the experiment cannot be designed for this plant: {e}",
                            args.base or src) from None
    if base.plant.overrides():
        sc["plant"] = dict(base.plant.overrides())
    from_dict(sc, src)      # the scenario it writes loads cleanly
    try:
        write_atomic(out, to_toml(sc))
    except OSError as e:
        return cannot_write(e, out)
    n = len(sc["controller"]["torque"])
    print(f"{out}: {args.duration:g} s open-loop experiment, {n} torque steps; simulated:")
    for c in check(sc):
        what = ", ".join(f"{k} x{v:g}" if k != "viscous" else f"viscous {v:g} Nm*s/rad"
                         for k, v in c["perturbation"].items()) or "this plant"
        print(f"  {what:22s} theta [{c['theta_min_deg']:7.1f}, {c['theta_max_deg']:6.1f}] deg, "
              f"|theta_dot| <= {c['max_abs_speed_rad_s']:.2f} rad/s, modes "
              f"{'/'.join(c['modes'])}: "
              f"{'inside' if c['in_range'] else 'NOT inside'} the range less {RANGE_MARGIN_DEG:g} deg")
    return EXIT_OK
