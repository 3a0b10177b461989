"""Stepping the compliant plant: physics steps with the belt as a state, events located.

The rigid twin decides the mesh mode from (θ̇, τ_b = i_b τ_m, τ_lt); behind an elastic belt
τ_b = i_b τ_s is a state (τ_s = k (φ_m − N θ) + c (ω_m − N θ̇), twin/core/belt.py), so the
power-flow rule runs at every physics step on the current belt torque. The events are those of
the rigid twin (θ̇ through zero: a stop; θ onto an end of the range; φ = J_g τ_b − A_2 τ_lt
through zero while moving: fwd <-> back) and one more: while stuck the motor winds the belt
and the axis starts when τ_b leaves the band [−C1 τ_l, −C2 τ_l]. A step holding an event is
redone from its saved state in sub-steps that end at the event (regula falsi on the sub-step
length, as twin.core.twin's ``_step_with_events``).
"""

from __future__ import annotations

import math

import mujoco

from twin.core.wormgear import BACK, FWD, STUCK
from twin.core.events import regula_falsi

MAX_EVENTS = 16      # events one physics step may hold (a stop, a start, a switch, ...)
RK4_LIMIT = 2.5      # |λ|·dt beyond which RK4 (stable to 2.78 on the imaginary axis) diverges


def fastest_rate(plant) -> float:
    """The largest eigenvalue magnitude (1/s) of the belt's dynamics over the mesh modes: the
    resonance 2π f_r when underdamped, the damping's c (1/J_1 + 1/J_2) when it dominates."""
    b, g, der = plant.belt.values, plant.gear, plant.derived
    rate = 0.0
    for C in (g.C1, g.C2):
        f_r, _ = b.frequencies(C, g.J_g, der.i_b)
        inv = 1.0 / b.J_1 + 1.0 / b.J_2(C, g.J_g, der.i_b)
        rate = max(rate, 2.0 * math.pi * f_r, b.c * inv)
    return rate


def check_step(plant, dt: float, source: str = "") -> None:
    """ScenarioError (bad input) when RK4 at ``dt`` cannot integrate the belt (it would
    diverge): |λ|·dt above RK4_LIMIT. Accuracy needs far less (docs/model.md)."""
    from twin.errors import ScenarioError
    rate = fastest_rate(plant)
    if rate * dt > RK4_LIMIT:
        raise ScenarioError("sim.dt_physics", f"{dt:g} s is too long for the belt "
                            f"(belt_stiffness = {plant.belt.values.k:g} Nm/rad): its fastest "
                            f"rate {rate:.4g} 1/s needs dt_physics <= {RK4_LIMIT / rate:.3g} s "
                            f"for RK4 to be stable, about {0.3 / rate:.2g} s for 1e-8 rad",
                            source)


def _root(f, f0: float, f1: float, h1: float, h0: float = 0.0) -> float:
    """Regula falsi on (h0, h1) (twin.core.events.regula_falsi, 40 iterations)."""
    return regula_falsi(f, f0, f1, h1, h0, iterations=40)


class BeltStepper:
    """Physics steps of a compliant plant (``plant.belt`` set) with the motor torque held.

    ``rest(θ, τ_b, τ_lt)`` is the twin's rule at rest (the band rule with the end stop, on the
    belt's WormGear); ``lo``, ``hi`` the end stops (rad, ±inf without)."""

    def __init__(self, plant, dt: float, rest, lo: float = -math.inf, hi: float = math.inf):
        self.plant, self.dt, self.rest, self.lo, self.hi = plant, dt, rest, lo, hi
        b = plant.belt
        self.gear, self.ratio = b.gear, b.values.ratio
        der = plant.derived
        self.mgd, self.visc, self.i_b = der.mgd, der.viscous, der.i_b
        self.k, self.c = b.values.k, b.values.c
        d = plant.data
        self._q = (d.qpos, d.qvel, plant.qadr, plant.dof, b.qadr, b.dof)

    # -- the state -----------------------------------------------------------------------------
    def state(self) -> tuple[float, float, float, float]:
        """(θ, θ̇, φ_m, ω_m) now (rad, rad/s)."""
        qpos, qvel, qa, va, qm, vm = self._q
        return qpos.item(qa), qvel.item(va), qpos.item(qm), qvel.item(vm)

    def _put(self, s) -> None:
        qpos, qvel, qa, va, qm, vm = self._q
        qpos[qa], qvel[va], qpos[qm], qvel[vm] = s

    def tau_b(self, s) -> float:
        """τ_b = i_b τ_s (Nm at the worm) in state s."""
        th, w, phm, wm = s
        return self.i_b * (self.k * (phm - self.ratio * th) + self.c * (wm - self.ratio * w))

    def tlt(self, s, cut: float) -> float:
        return self.mgd * math.cos(s[0]) + cut - self.visc * s[1]

    def mode_at(self, s, cut: float) -> tuple[int, int]:
        """The power-flow rule at state s (the band rule with the end stop at rest)."""
        tb, tl = self.tau_b(s), self.tlt(s, cut)
        return self.rest(s[0], tb, tl) if s[1] == 0.0 else self.gear.mode(s[1], tb, tl)

    # -- one physics step ----------------------------------------------------------------------
    def step(self, cut: float) -> int:
        """One physics step from the state in the model's data (ctrl already written); returns
        the mode it started in. The state after it is in the data."""
        plant = self.plant
        s0 = self.state()
        mode, sigma = self.mode_at(s0, cut)
        plant.set_mode(mode)
        mujoco.mj_step(plant.model, plant.data)
        s1 = self.state()
        if mode == STUCK:
            s1 = (s0[0], 0.0, s1[2], s1[3])
            self._put(s1)
            if self.mode_at(s1, cut)[0] == STUCK:
                return mode
        elif s1[1] * sigma > 0.0 and self.lo <= s1[0] <= self.hi and \
                self.mode_at(s1, cut)[0] == mode:
            return mode
        self._with_events(s0, plant.data.time - self.dt, cut)
        return mode

    def _trial(self, s, t: float, h: float):
        d = self.plant.data
        self._put(s)
        d.time = t
        self.plant.model.opt.timestep = h
        mujoco.mj_step(self.plant.model, d)
        return self.state()

    def _with_events(self, s, t: float, cut: float) -> None:
        """Redo one physics step from state s at time t in sub-steps ending at its events."""
        plant, gear = self.plant, self.gear
        left, forced = self.dt, None
        try:
            for _ in range(MAX_EVENTS):
                mode, sigma = forced if forced is not None else self.mode_at(s, cut)
                forced = None
                self._put(s)
                plant.set_mode(mode)
                found = self._events(s, t, left, mode, sigma, cut)
                if not found:
                    return
                h, kind, arg = min(found)
                s1 = self._trial(s, t, h) if h > 0.0 else s
                if mode == STUCK:
                    s1 = (s[0], 0.0, s1[2], s1[3])
                if kind == "stop":
                    s1 = (s1[0], 0.0, s1[2], s1[3])
                elif kind == "end":
                    s1 = (arg, 0.0, s1[2], s1[3])
                elif kind == "switch":
                    forced = (BACK if mode == FWD else FWD, sigma)
                else:        # the belt torque left the band: start in the edge's direction
                    phi = gear.power_flow(self.tau_b(s1), self.tlt(s1, cut))
                    forced = (FWD if phi * arg > 0.0 else BACK, arg)
                s, t, left = s1, t + h, left - h
                self._put(s)
                plant.data.time = t
                if left <= 1e-12 * self.dt:
                    return
            # more events than a step can hold: finish it in the mode reached (not expected)
            self._trial(s, t, left)
        finally:
            plant.model.opt.timestep = self.dt

    def _stop_after_start(self, s, t: float, left: float, sigma: int):
        """A sub-step from rest in direction σ that ends with σ θ̇ <= 0: find an instant where
        it moves (halving the sub-step) and the stop after it; none (the belt torque turned
        back at the band's edge): the axis stays, a stop at once."""
        h = left
        for _ in range(50):
            h *= 0.5
            w = self._trial(s, t, h)[1]
            if w * sigma > 0.0:
                w1 = self._trial(s, t, left)[1]
                return (_root(lambda x: self._trial(s, t, x)[1], w, w1, left, h), "stop", None)
        return (0.0, "stop", None)

    def _events(self, s, t: float, left: float, mode: int, sigma: int, cut: float) -> list:
        """Run the sub-step [t, t + left] in ``mode`` and list the events inside it, each as
        (h, kind, arg); the data then holds the sub-step's end (θ held when stuck)."""
        s1 = self._trial(s, t, left)
        found = []
        if mode == STUCK:
            s1 = (s[0], 0.0, s1[2], s1[3])
            self._put(s1)
            tl = self.tlt(s, cut)
            if self.rest(s[0], self.tau_b(s1), tl)[0] == STUCK:
                return found
            band_lo, band_hi = self.gear.stuck_band(tl)
            for edge, out in ((band_hi, 1), (band_lo, -1)):
                if (self.tau_b(s1) - edge) * out > 0.0:
                    def g(h, edge=edge, out=out):
                        return (self.tau_b(self._trial(s, t, h)) - edge) * out
                    found.append((_root(g, (self.tau_b(s) - edge) * out,
                                        (self.tau_b(s1) - edge) * out, left), "start", out))
            if found:
                self._put(s1)
            return found
        if s1[1] * sigma <= 0.0:
            if s[1] == 0.0:       # from rest, back at rest by the end: moved off and stopped?
                found.append(self._stop_after_start(s, t, left, sigma))
            else:
                found.append((_root(lambda h: self._trial(s, t, h)[1], s[1], s1[1], left),
                               "stop", None))
        for end, out in ((self.hi, 1.0), (self.lo, -1.0)):
            if (s1[0] - end) * out > 0.0:
                if (s[0] - end) * out >= 0.0:
                    found.append((0.0, "end", end))
                else:
                    found.append((_root(lambda h, e=end: self._trial(s, t, h)[0] - e,
                                        s[0] - end, s1[0] - end, left), "end", end))
        if s1[1] * sigma > 0.0 and self.gear.mode(s1[1], self.tau_b(s1), self.tlt(s1, cut))[0] \
                != mode:
            def phi(h):
                x = self._trial(s, t, h)
                return self.gear.power_flow(self.tau_b(x), self.tlt(x, cut))
            found.append((_root(phi, self.gear.power_flow(self.tau_b(s), self.tlt(s, cut)),
                                self.gear.power_flow(self.tau_b(s1), self.tlt(s1, cut)), left),
                          "switch", None))
        if found:
            self._put(s1)
        return found
