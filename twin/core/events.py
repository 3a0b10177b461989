"""One physics step redone exactly at its events: stops, end stops and fwd <-> back switches.

When a step of :class:`twin.core.twin.Twin` carries θ̇ or the mesh torque through zero, or θ
onto an end of the range, it is redone from the saved state in sub-steps that end exactly at
the event (a stop taken a step late would shift the whole trajectory). Each event is located
by regula falsi on the sub-step length: the functions are smooth and nearly linear over one
step. When several fall in one sub-step the earliest is taken.
"""

from __future__ import annotations

import math

import mujoco

from twin.core.wormgear import BACK, FWD, STUCK

MAX_EVENTS = 8     # a step holds at most a few events


def regula_falsi(f_of_h, f0: float, f1: float, h1: float, h0: float = 0.0,
                 iterations: int = 30) -> float:
    """The root of f(h) = 0 on (h0, h1), f0 = f(h0) and f1 = f(h1) of opposite signs (f0 = 0:
    the root is h0). Illinois variant: the retained end's value is halved when one side
    repeats."""
    if f0 == 0.0:
        return h0
    lo_, flo, hi_, fhi = h0, f0, h1, f1
    h, side = h0 + (h1 - h0) * f0 / (f0 - f1), 0
    for _ in range(iterations):
        fh = f_of_h(h)
        if fh == 0.0 or hi_ - lo_ <= 1e-15 * h1:
            break
        if (fh > 0.0) == (flo > 0.0):
            lo_, flo = h, fh
            if side == -1:
                fhi *= 0.5
            side = -1
        else:
            hi_, fhi = h, fh
            if side == 1:
                flo *= 0.5
            side = 1
        if abs(fh) <= 1e-14 * (abs(f0) + abs(f1)):
            break
        h = lo_ + (hi_ - lo_) * flo / (flo - fhi)
    return h


class _SubStep:
    """Trial steps of a chosen length from one state, on the plant's model and data."""

    def __init__(self, plant, tb: float, cut: float):
        self.m, self.d = plant.model, plant.data
        self.qa, self.va = plant.qadr, plant.dof
        self.gear, self.tb, self.cut = plant.gear, tb, cut
        der = plant.derived
        self.mgd, self.visc = der.mgd, der.viscous
        self.th = self.w = self.t = 0.0

    def tlt(self, th: float, w: float) -> float:
        """τ_lt on Python floats (Twin.load_torque's formula)."""
        return self.mgd * math.cos(th) + self.cut - self.visc * w

    def phi(self, th: float, w: float) -> float:
        return self.gear.power_flow(self.tb, self.tlt(th, w))

    def place(self, th: float, w: float) -> None:
        d = self.d
        d.qpos[self.qa], d.qvel[self.va] = th, w

    def trial(self, h: float) -> tuple[float, float]:
        """(θ, θ̇) after a step of h from the current sub-step's start."""
        d = self.d
        d.qpos[self.qa], d.qvel[self.va], d.time = self.th, self.w, self.t
        self.m.opt.timestep = h
        mujoco.mj_step(self.m, d)
        return float(d.qpos[self.qa]), float(d.qvel[self.va])


def _events(s: _SubStep, mode: int, sigma: float, th1: float, w1: float, left: float,
            lo: float, hi: float) -> list:
    """(h, kind, end) of each event inside the sub-step from (s.th, s.w) to (th1, w1)."""
    th, w = s.th, s.w
    found = []
    if w1 * sigma <= 0.0:
        found.append((regula_falsi(lambda h: s.trial(h)[1], w, w1, left), "stop", None))
    for end, out in ((hi, 1.0), (lo, -1.0)):
        if (th1 - end) * out > 0.0:        # the sub-step ends beyond this end
            if (th - end) * out >= 0.0:    # already there, moving out: stop now
                found.append((0.0, "end", end))
            else:
                found.append((regula_falsi(lambda h, e=end: s.trial(h)[0] - e, th - end,
                                           th1 - end, left), "end", end))
    if w1 * sigma > 0.0 and s.gear.mode(w1, s.tb, s.tlt(th1, w1))[0] != mode:
        found.append((regula_falsi(lambda h: s.phi(*s.trial(h)), s.phi(th, w),
                                   s.phi(th1, w1), left), "switch", None))
    return found


def step_with_events(plant, th0: float, w0: float, t0: float, dt: float, tb: float,
                     cut: float, rest, lo: float = -math.inf, hi: float = math.inf) -> None:
    """Redo one physics step of length dt from (th0, w0) at t0 in sub-steps that end at its
    events, leaving the state after it in the plant's data.

    Events: θ̇ reaching zero (a stop: θ̇ := 0, then the band rule), θ reaching an end of the
    range [lo, hi] (a rigid end stop: θ := the end, θ̇ := 0; pushed on, the axis stays), and
    the power-flow function φ = J_g τ_b − A τ_lt changing sign while moving (fwd <-> back; at
    φ = 0 the acceleration is the same in both modes). ``rest(th, tb, tlt)`` is the twin's
    mode rule at rest (with the end stop).
    """
    s = _SubStep(plant, tb, cut)
    s.th, s.w, s.t = th0, w0, t0
    left = dt
    forced = None
    try:
        for _ in range(MAX_EVENTS):
            th, w = s.th, s.w
            if w == 0.0:
                mode, sigma = rest(th, tb, s.tlt(th, 0.0))
            else:
                sigma = 1.0 if w > 0.0 else -1.0
                mode = forced if forced is not None else s.gear.mode(w, tb, s.tlt(th, w))[0]
            forced = None
            plant.set_mode(mode)
            th1, w1 = s.trial(left)
            if mode == STUCK:
                s.place(th, 0.0)
                return
            found = _events(s, mode, sigma, th1, w1, left, lo, hi)
            if not found:
                return
            h, kind, end = min(found)
            th1, w1 = s.trial(h) if h > 0.0 else (th, w)
            if kind == "stop":
                w1 = 0.0
            elif kind == "end":
                th1, w1 = end, 0.0
            else:
                forced = BACK if mode == FWD else FWD
            s.place(th1, w1)
            s.th, s.w, s.t, left = th1, w1, s.t + h, left - h
            if left <= 1e-12 * dt:
                s.place(s.th, s.w)
                s.d.time = s.t
                return
        s.place(s.th, s.w)
        s.d.time = s.t
    finally:
        plant.model.opt.timestep = dt
