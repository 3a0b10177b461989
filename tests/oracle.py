"""Independent test oracle for the A-axis plant (the paper's eq. 1 with the lossy worm gear).

Written from ``docs/model.md`` only. It deliberately imports nothing from ``twin/`` and
was written without reading it: the fidelity tests compare the MuJoCo twin against this file,
so the two must not share code, constants or mistakes.

Method
------
Eq. 1, in mode C (C1 = worm drives the gear "fwd", C2 = gear drives the worm "back")::

    (A + C J_g) θ̈ = τ_b + C τ_lt,   τ_b = i_b τ_m,   τ_lt = m g d cos θ + τ_cut − b θ̇

is integrated with ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-11, atol 1e-13 by default)
segment by segment. Within a segment the mode and τ_m are constant, so the right-hand side is
smooth (analytic in θ, θ̇) and the high-order integrator is accurate to its tolerances.
A segment ends at

* the next time of the piecewise-constant torque schedule;
* θ̇ crossing zero (terminal event): θ̇ := 0 exactly and the rest rule decides what follows;
* the power-flow switching function S = J_g τ_b − A τ_lt crossing zero while moving (the sign
  of T_g·θ̇ is that of S·θ̇, and θ̇ keeps its sign within a moving segment). At S = 0 the
  acceleration τ_lt/J_g is the same in both modes, so the state is simply carried over.

Mode rules (docs/model.md "Equation of motion"):

* moving: T_g θ̇ > 0 -> C1 ("fwd"), otherwise C2 ("back");
* at rest: "stuck" while τ_b lies between −C1 τ_l and −C2 τ_l (inclusive). Outside the band the
  axis starts moving towards the side of the band τ_b lies on; the mode is chosen by the
  power-flow rule for that direction, and the oracle checks that the choice is consistent
  (the acceleration in that mode points that way) and that no other (direction, mode) pair is.

While stuck, θ̇ = 0 and τ_l depends only on θ, so nothing changes until the next torque
change: a stuck segment is constant and needs no integration.

Public API: :func:`mesh_coefficients`, :func:`derived`, :func:`rest_decision`,
:func:`torque_at`, :func:`solve` (an :class:`OracleSolution` with segments and events),
:func:`exact_solution` (arrays on a vectorised ``t_eval``) and :func:`mesh_loss_power`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.integrate import solve_ivp

__all__ = [
    "DEFAULTS",
    "MODE_NAMES",
    "OracleSolution",
    "Segment",
    "derived",
    "exact_solution",
    "mesh_coefficients",
    "mesh_loss_power",
    "rest_decision",
    "solve",
    "torque_at",
]

MODE_NAMES = ("stuck", "fwd", "back")  # same integer order as the twin's Result.mode

# Table 4 of the paper as restated in docs/model.md (SI units, angles in degrees).
DEFAULTS: dict[str, object] = {
    "J_w": 0.108463,      # kg m², worm side: J_w0 + J_b2 + (J_m + J_e + J_b1) i_b²
    "J_g": 7.393448,      # kg m², gear side: J_g0 + J_s + J_c + J_f
    "i_wg": 90.0,         # worm-gear ratio
    "i_b": 2.0,           # belt ratio
    "alpha_deg": 20.0,    # pressure angle
    "lambda_deg": 5.0,    # lead angle
    "r_w": 0.04,          # m, worm pitch radius
    "r_g": 0.18,          # m, gear pitch radius
    "mu": 0.15,           # static friction coefficient of the mesh
    "m": 20.0,            # kg, load block
    "d": 0.5,             # m, load arm
    "g": 9.80665,         # m/s²
    "b": 0.0,             # N m s/rad, viscous bearing friction on the gear (τ_lt = τ_l − b θ̇)
    "tau_cut": 0.0,       # N m, constant external (cutting) torque added to τ_l
    "mesh": "paper",      # "paper" (eq. 1 as printed) | "consistent" (C scaled by 1/(C0 i_wg))
}

# Names used by the scenario files ([plant] section) and other spellings, mapped to ours.
_ALIASES = {
    "alpha": "alpha_deg",
    "lambda": "lambda_deg",
    "lam": "lambda_deg",
    "mu_s": "mu",
    "load_mass": "m",
    "load_arm": "d",
    "gravity": "g",
    "viscous": "b",
}


def _params(params: dict) -> dict:
    """Defaults overridden by ``params``; unknown keys are an error (no silent typos)."""
    p = dict(DEFAULTS)
    for key, value in params.items():
        name = _ALIASES.get(key, key)
        if name not in DEFAULTS:
            raise TypeError(f"oracle: unknown parameter {key!r}; known: {sorted(DEFAULTS)}")
        p[name] = value
    if p["mesh"] not in ("paper", "consistent"):
        raise ValueError(f"oracle: mesh must be 'paper' or 'consistent', not {p['mesh']!r}")
    return p


def mesh_coefficients(**params) -> tuple[float, float, float]:
    """(C1, C2, C0) of the mesh, from the worm-gear geometry (docs/model.md "Derived values").

    C1 (worm drives) = r_w(cos α sin λ + μ cos λ) / (r_g(cos α cos λ − μ sin λ)),
    C2 (gear drives) = r_w(cos α sin λ − μ cos λ) / (r_g(cos α cos λ + μ sin λ)),
    C0 = r_w tan λ / r_g (both at μ = 0). With ``mesh="consistent"`` all three are scaled by
    1/(C0 i_wg), so the returned C0 is then 1/i_wg.
    """
    p = _params(params)
    a = math.radians(float(p["alpha_deg"]))
    lam = math.radians(float(p["lambda_deg"]))
    mu, r_w, r_g = float(p["mu"]), float(p["r_w"]), float(p["r_g"])
    ca, sl, cl = math.cos(a), math.sin(lam), math.cos(lam)
    c1 = r_w * (ca * sl + mu * cl) / (r_g * (ca * cl - mu * sl))
    c2 = r_w * (ca * sl - mu * cl) / (r_g * (ca * cl + mu * sl))
    c0 = r_w * math.tan(lam) / r_g
    if p["mesh"] == "consistent":
        k = 1.0 / (c0 * float(p["i_wg"]))
        c1, c2, c0 = c1 * k, c2 * k, c0 * k
    return c1, c2, c0


def derived(**params) -> dict[str, float]:
    """A, J_g, J_w, C1, C2, C0, g1, g2, i_b, i_wg (docs/model.md "Derived values")."""
    p = _params(params)
    c1, c2, c0 = mesh_coefficients(**params)
    A = float(p["J_w"]) * float(p["i_wg"])
    J_g = float(p["J_g"])
    return {
        "A": A, "J_g": J_g, "J_w": float(p["J_w"]), "C1": c1, "C2": c2, "C0": c0,
        "g1": 1.0 / (A + c1 * J_g), "g2": 1.0 / (A + c2 * J_g),
        "i_b": float(p["i_b"]), "i_wg": float(p["i_wg"]),
    }


def torque_at(schedule: Sequence[tuple[float, float]], t) -> np.ndarray | float:
    """Motor torque τ_m(t) of a piecewise-constant schedule [(t_i, τ_i), ...]: τ_i held on
    [t_i, t_{i+1}), 0 before the first t_i. Vectorised in ``t``."""
    times, taus = _schedule_arrays(schedule)
    t_arr = np.asarray(t, dtype=float)
    idx = np.searchsorted(times, t_arr, side="right") - 1
    out = np.where(idx >= 0, taus[np.clip(idx, 0, None)] if len(taus) else 0.0, 0.0)
    return float(out) if out.ndim == 0 else out


def _schedule_arrays(schedule) -> tuple[np.ndarray, np.ndarray]:
    sched = [(float(t), float(tau)) for t, tau in schedule]
    times = np.array([s[0] for s in sched], dtype=float)
    taus = np.array([s[1] for s in sched], dtype=float)
    if np.any(np.diff(times) < 0):
        raise ValueError("oracle: schedule times must be non-decreasing")
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(taus))):
        raise ValueError("oracle: schedule must be finite")
    return times, taus


def rest_decision(tau_b: float, tau_l: float, **params) -> tuple[str, int]:
    """What the axis does at rest (θ̇ = 0) under worm torque τ_b and load torque τ_l.

    Returns (mode, direction): ("stuck", 0), or ("fwd"|"back", ±1). The band rule decides
    stuck vs. moving and the direction; the mode is the power-flow one for that direction.
    Raises RuntimeError if the decision is not the unique consistent one (a spec check)."""
    d = derived(**params)
    A, J_g, c1, c2 = d["A"], d["J_g"], d["C1"], d["C2"]
    lo, hi = sorted((-c1 * tau_l, -c2 * tau_l))
    if lo <= tau_b <= hi:
        decision = ("stuck", 0)
    else:
        direction = 1 if tau_b > hi else -1
        s = J_g * tau_b - A * tau_l          # sign of T_g (A + C J_g > 0)
        decision = ("fwd" if s * direction > 0 else "back", direction)
    # "check both": enumerate every (direction, mode) whose own assumptions hold.
    consistent = []
    for direction in (1, -1):
        for mode, c in (("fwd", c1), ("back", c2)):
            push = tau_b + c * tau_l            # sign of θ̈ in this mode (A + C J_g > 0)
            s = J_g * tau_b - A * tau_l
            mode_ok = (s * direction > 0) == (mode == "fwd")
            if push * direction > 0 and mode_ok:
                consistent.append((mode, direction))
    if decision[0] == "stuck":
        if consistent:
            raise RuntimeError(f"oracle: band says stuck but {consistent} consistent "
                               f"(tau_b={tau_b}, tau_l={tau_l})")
    elif consistent != [decision]:
        raise RuntimeError(f"oracle: band rule gives {decision}, consistent set {consistent} "
                           f"(tau_b={tau_b}, tau_l={tau_l})")
    return decision


@dataclass
class Segment:
    """One piece of the trajectory on [t0, t1): constant mode and torque."""
    t0: float
    t1: float
    mode: str                      # "fwd" | "back" | "stuck"
    tau_m: float
    x0: tuple[float, float]        # state at t0
    x1: tuple[float, float]        # state at t1 (before any reset of θ̇ at a stop)
    sol: object = None             # scipy OdeSolution (moving segments only)

    def state(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.sol is None:
            return np.full(t.shape, self.x0[0]), np.full(t.shape, self.x0[1])
        y = self.sol(t)
        at_start = t == self.t0              # exactly the segment's initial state there
        return np.where(at_start, self.x0[0], y[0]), np.where(at_start, self.x0[1], y[1])


@dataclass
class OracleSolution:
    """The trajectory as a list of segments, plus the events that ended them."""
    segments: list[Segment]
    events: list[tuple[float, str]] = field(default_factory=list)  # (t, "stop"|"switch"|"start"|"torque")
    params: dict = field(default_factory=dict)

    @property
    def t_end(self) -> float:
        return self.segments[-1].t1

    def stop_times(self) -> list[float]:
        return [t for t, kind in self.events if kind == "stop"]

    def switch_times(self) -> list[float]:
        return [t for t, kind in self.events if kind == "switch"]

    def __call__(self, t_eval) -> tuple[np.ndarray, np.ndarray, list[str]]:
        t = np.atleast_1d(np.asarray(t_eval, dtype=float))
        starts = np.array([s.t0 for s in self.segments])
        if t.size and (t.min() < starts[0] - 1e-12 or t.max() > self.t_end + 1e-12):
            raise ValueError(f"oracle: t_eval outside [{starts[0]}, {self.t_end}]")
        # Segment in effect just after t: the last one starting at or before t (zero-length
        # segments are thereby skipped; the last segment also owns its end point).
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        theta = np.empty_like(t)
        theta_dot = np.empty_like(t)
        modes = [""] * t.size
        for k in np.unique(idx):
            sel = idx == k
            seg = self.segments[k]
            th, thd = seg.state(t[sel])
            theta[sel], theta_dot[sel] = th, thd
            for i in np.flatnonzero(sel):
                modes[i] = seg.mode
        return theta, theta_dot, modes


@dataclass(frozen=True)
class _Axis:
    """Eq. 1's constants for one solve, and its switching function and moving-mode rule."""

    A: float
    J_g: float
    C: dict          # mode name -> its coefficient
    mgd: float
    b: float
    tau_cut: float

    def tau_l(self, theta):               # load torque at rest (θ̇ = 0 part of τ_lt)
        return self.mgd * math.cos(theta) + self.tau_cut

    def switching(self, theta, theta_dot, tau_b):  # S = J_g τ_b − A τ_lt, sign of T_g
        return self.J_g * tau_b - self.A * (self.mgd * math.cos(theta) + self.tau_cut
                                            - self.b * theta_dot)

    def moving_mode(self, theta, theta_dot, tau_b):
        s = self.switching(theta, theta_dot, tau_b)
        if s == 0.0:
            # On the switching surface: use where S goes next, dS/dt = A(mgd sin θ θ̇ + b θ̈),
            # with θ̈ = τ_lt/J_g, the same in both modes there.
            acc = (self.mgd * math.cos(theta) + self.tau_cut - self.b * theta_dot) / self.J_g
            s = self.A * (self.mgd * math.sin(theta) * theta_dot + self.b * acc)
        return "fwd" if s * theta_dot > 0 else "back"


def _axis(params: dict) -> _Axis:
    p = _params(params)
    d = derived(**params)
    A, J_g, c1, c2 = d["A"], d["J_g"], d["C1"], d["C2"]
    for c in (c1, c2):
        if not A + c * J_g > 0:
            raise ValueError("oracle: A + C J_g must be > 0 (docs/model.md assumes it)")
    return _Axis(A, J_g, {"fwd": c1, "back": c2}, float(p["m"]) * float(p["g"]) * float(p["d"]),
                 float(p["b"]), float(p["tau_cut"]))


def _integrate(ax: _Axis, mode: str, direction: int, tau_b: float, t: float, t_next: float,
               th: float, thd: float, rtol: float, atol: float, max_step: float):
    """One moving segment from (t, th, thd) towards t_next in ``mode``: solve_ivp's result,
    ended by θ̇ reaching 0 or S crossing 0 (terminal events) or at t_next."""
    mgd, tau_cut, b = ax.mgd, ax.tau_cut, ax.b
    c = ax.C[mode]
    inv_m = 1.0 / (ax.A + c * ax.J_g)

    def rhs(_t, y):      # eq. 1
        tau_lt = mgd * math.cos(y[0]) + tau_cut - b * y[1]
        return [y[1], (tau_b + c * tau_lt) * inv_m]

    # Event functions are signed so that they are >= 0 inside the segment and fire only
    # going down: an event sitting exactly at the segment start (g = 0, then > 0) is not
    # found again.
    def ev_stop(_t, y):
        return direction * y[1]
    ev_stop.terminal, ev_stop.direction = True, -1

    sgn = 1.0 if mode == "fwd" else -1.0   # fwd: S·dir > 0; back: S·dir <= 0

    def ev_switch(_t, y):
        return sgn * direction * ax.switching(y[0], y[1], tau_b)
    ev_switch.terminal, ev_switch.direction = True, -1

    res = solve_ivp(rhs, (t, t_next), [th, thd], method="DOP853", rtol=rtol, atol=atol,
                    dense_output=True, events=(ev_stop, ev_switch), max_step=max_step)
    if res.status < 0:
        raise RuntimeError(f"oracle: solve_ivp failed: {res.message}")
    # Guard against an event hidden inside one step (a grazing touch): at every interior
    # step point the mode's own assumptions must still hold.
    for y in res.y[:, 1:-1].T:
        if ev_stop(0.0, y) < 0 or ev_switch(0.0, y) < -1e-9 * (1.0 + abs(ax.J_g * tau_b)):
            raise RuntimeError(f"oracle: mode {mode!r} violated inside a step after t={t}")
    return res


def _first_event(res, t_next: float):
    """(time, "stop" or "switch", state) of the event that ended a segment."""
    t_ev, kind, y_ev = math.inf, None, None
    for k, name in ((0, "stop"), (1, "switch")):
        if len(res.t_events[k]) and res.t_events[k][0] < t_ev:
            t_ev, kind, y_ev = float(res.t_events[k][0]), name, res.y_events[k][0]
    return min(t_ev, t_next), kind, y_ev


def solve(schedule, t_end: float, x0=(0.0, 0.0), *, t0: float = 0.0, rtol: float = 1e-11,
          atol: float = 1e-13, max_step: float = 0.02, max_segments: int = 100_000,
          **params) -> OracleSolution:
    """Integrate eq. 1 from (t0, x0) to t_end under the torque schedule.

    ``max_step`` bounds the solver step so that a sign change of an event function cannot
    hide inside one step (events are located between accepted steps)."""
    p = _params(params)
    ax = _axis(params)
    i_b = derived(**params)["i_b"]
    times, _ = _schedule_arrays(schedule)
    t_end = float(t_end)
    if not t_end >= t0:
        raise ValueError("oracle: t_end must be >= t0")
    breaks = sorted({float(x) for x in times if t0 < x < t_end} | {t_end})
    segments: list[Segment] = []
    events: list[tuple[float, str]] = []
    t = float(t0)
    th, thd = float(x0[0]), float(x0[1])
    forced = None   # (mode, valid_until): the mode right after a fwd/back switch event

    while True:
        if len(segments) > max_segments:
            raise RuntimeError("oracle: too many segments (chattering?)")
        tau_m = float(torque_at(schedule, t)) if len(times) else 0.0
        tau_b = i_b * tau_m
        # --- the mode in effect just after t ---------------------------------------------
        if thd == 0.0:
            mode, direction = rest_decision(tau_b, ax.tau_l(th), **params)
            if mode != "stuck" and t < t_end:
                events.append((t, "start"))
        elif forced is not None and t < forced[1]:
            # Just after a switch S sits at 0 to round-off: take the other mode, as the
            # crossing says, rather than the sign of a round-off residue.
            mode, direction = forced[0], (1 if thd > 0 else -1)
        else:
            mode, direction = ax.moving_mode(th, thd, tau_b), (1 if thd > 0 else -1)
        forced = None

        if t >= t_end:   # closing zero-length segment: owns t_end itself
            segments.append(Segment(t, t, mode, tau_m, (th, thd), (th, thd)))
            break
        t_next = next(x for x in breaks if x > t)

        if mode == "stuck":
            segments.append(Segment(t, t_next, mode, tau_m, (th, 0.0), (th, 0.0)))
            t, thd = t_next, 0.0
            if t < t_end:
                events.append((t, "torque"))
            continue

        res = _integrate(ax, mode, direction, tau_b, t, t_next, th, thd, rtol, atol, max_step)
        if res.status == 1:      # an event ended the segment
            t_ev, kind, y_ev = _first_event(res, t_next)
            segments.append(Segment(t, t_ev, mode, tau_m, (th, thd),
                                    (float(y_ev[0]), float(y_ev[1])), res.sol))
            events.append((t_ev, kind))
            t, th, thd = t_ev, float(y_ev[0]), float(y_ev[1])
            if kind == "stop" or thd * direction <= 0.0:
                thd = 0.0
            else:
                forced = ("back" if mode == "fwd" else "fwd", t_next)
            if t >= t_next and t < t_end:
                events.append((t, "torque"))
            continue
        y1 = res.y[:, -1]
        segments.append(Segment(t, t_next, mode, tau_m, (th, thd), (float(y1[0]), float(y1[1])),
                                res.sol))
        t, th, thd = t_next, float(y1[0]), float(y1[1])
        if t < t_end:
            events.append((t, "torque"))

    return OracleSolution(segments, events, p)


def exact_solution(schedule, t_eval, x0=(0.0, 0.0), **params):
    """θ, θ̇ (arrays shaped like ``t_eval``) and mode_names (list of "fwd"|"back"|"stuck",
    the mode in effect just after each sample) of eq. 1 from x0 at t = 0.

    ``schedule``: [(t_i, τ_m_i), ...] motor torque (N m) held from each t_i, 0 before the
    first. ``params``: any key of :data:`DEFAULTS` (or an alias such as ``load_mass``).
    Solver options ``rtol``, ``atol``, ``max_step`` may be passed too."""
    t_eval = np.asarray(t_eval, dtype=float)
    if t_eval.size == 0:
        return np.empty(0), np.empty(0), []
    if t_eval.min() < 0:
        raise ValueError("oracle: t_eval must be >= 0 (the solution starts at t = 0)")
    sol = solve(schedule, float(t_eval.max()), x0, **params)
    theta, theta_dot, modes = sol(t_eval.ravel())
    return theta.reshape(t_eval.shape), theta_dot.reshape(t_eval.shape), modes


def mesh_loss_power(theta, theta_dot, tau_b, C, **params):
    """Power lost in the mesh, P = T_w ω_w − T_g θ̇ = T_g θ̇ (C i_wg − 1), with
    T_g = (J_g τ_b − A τ_lt)/(A + C J_g) and τ_lt = m g d cos θ + τ_cut − b θ̇.

    ``C``: a number or array of mesh coefficients, or mode names ("fwd"/"back"/"stuck",
    stuck giving 0: the mesh does not move). Vectorised; returns an array (W)."""
    p = _params(params)
    d = derived(**params)
    A, J_g, i_wg = d["A"], d["J_g"], d["i_wg"]
    theta = np.asarray(theta, dtype=float)
    theta_dot = np.asarray(theta_dot, dtype=float)
    tau_b = np.asarray(tau_b, dtype=float)
    moving = np.ones(np.broadcast(theta, theta_dot, tau_b).shape, dtype=bool)
    if isinstance(C, str) or (isinstance(C, (list, tuple, np.ndarray))
                              and len(C) and isinstance(np.asarray(C).flat[0], str)):
        names = np.broadcast_to(np.asarray(C), moving.shape)
        moving = names != "stuck"
        C = np.where(names == "fwd", d["C1"], d["C2"])
    C = np.asarray(C, dtype=float)
    tau_lt = float(p["m"]) * float(p["g"]) * float(p["d"]) * np.cos(theta) \
        + float(p["tau_cut"]) - float(p["b"]) * theta_dot
    T_g = (J_g * tau_b - A * tau_lt) / (A + C * J_g)
    return np.where(moving, T_g * theta_dot * (C * i_wg - 1.0), 0.0)
