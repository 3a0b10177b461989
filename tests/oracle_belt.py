"""Independent test oracle for the compliant A-axis: eq. 1 behind an elastic timing belt.

Written from ``docs/model.md`` ("A compliant belt") only, like ``tests/oracle.py`` whose mesh
coefficients and torque schedules it reuses; it imports nothing from ``twin/``.

The model
---------
Two degrees of freedom: the motor angle φ_m (rad, motor shaft) and the A-axis angle θ (rad).
With N = i_b·i_wg, the belt twist δ = φ_m − N θ (rad, motor shaft) and its torque on the motor
shaft τ_s = k δ + c δ̇::

    J_1 φ̈_m = τ_m − τ_s,                      J_1 = J_m + J_e + J_b1
    (A_2 + C J_g) θ̈ = τ_b + C τ_lt,           A_2 = (J_w0 + J_b2)·i_wg,  τ_b = i_b τ_s
    τ_lt = m g d cos θ + τ_cut − b θ̇

The mesh coefficient C follows the power-flow rule with A_2 in place of A: moving, C1 (fwd)
when φ·θ̇ > 0 with φ = J_g τ_b − A_2 τ_lt, else C2 (back); at rest the axis is stuck (θ̈ = 0)
while τ_b lies in the band [−C1 τ_l, −C2 τ_l] (ends included) and the motor winds the belt
(J_1 δ̈ = τ_m − τ_s); it starts when τ_b leaves the band, in the direction of the edge it left
by, in the mode the power-flow rule gives for that direction.

Method
------
``scipy.integrate.solve_ivp`` (DOP853) segment by segment on the state (θ, θ̇, δ, δ̇) (the
twist, not φ_m, so that a stiff belt's small deflection keeps its digits). A segment has one
mode and one motor torque; it ends at a torque change or a terminal event: θ̇ through zero
(stop: θ̇ := 0), φ through zero while moving (fwd <-> back, the state carried over), τ_b
leaving the band while stuck (start). ``max_step`` is a quarter of the fastest belt period,
so that no event hides between two steps.

Public API: :func:`derived`, :func:`solve` (an :class:`BeltSolution`), :func:`two_mass`
(the resonance and antiresonance of the linearised drive), :func:`energy_terms`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

try:                                   # tests/ as a package or as a plain directory
    from tests import oracle
except ImportError:                    # pragma: no cover
    import oracle

# Table 4 as restated in docs/model.md, split at the belt (SI units).
DEFAULTS: dict[str, object] = {
    "J_1": 178e-4 + 8.79e-4 + 11.46e-4,   # kg m², motor side: J_m + J_e + J_b1 = 0.019825
    "J_wb": 97.29e-4 + 194.34e-4,         # kg m², worm side: J_w0 + J_b2 = 0.029163
    "J_g": 7.393448, "i_wg": 90.0, "i_b": 2.0, "alpha_deg": 20.0, "lambda_deg": 5.0,
    "r_w": 0.04, "r_g": 0.18, "mu": 0.15, "m": 20.0, "d": 0.5, "g": 9.80665, "b": 0.0,
    "tau_cut": 0.0, "mesh": "paper",
    "k": 1e4,                             # Nm/rad, belt stiffness on the motor shaft
    "c": 0.0,                             # Nm s/rad, belt damping on the motor shaft
}
MODE_NAMES = oracle.MODE_NAMES


def _params(params: dict) -> dict:
    p = dict(DEFAULTS)
    for key, value in params.items():
        if key not in DEFAULTS:
            raise TypeError(f"oracle_belt: unknown parameter {key!r}; known: {sorted(DEFAULTS)}")
        p[key] = value
    if not (p["k"] > 0 and math.isfinite(p["k"]) and p["c"] >= 0):
        raise ValueError("oracle_belt: k must be finite and > 0, c >= 0")
    return p


def derived(**params) -> dict[str, float]:
    """J_1, A_2, J_g, C1, C2, N = i_b i_wg and the rigid model's A = A_2 + J_1 i_b² i_wg."""
    p = _params(params)
    c1, c2, c0 = oracle.mesh_coefficients(alpha_deg=p["alpha_deg"], lambda_deg=p["lambda_deg"],
                                          r_w=p["r_w"], r_g=p["r_g"], mu=p["mu"],
                                          mesh=p["mesh"], i_wg=p["i_wg"])
    J_1, i_b, i_wg = float(p["J_1"]), float(p["i_b"]), float(p["i_wg"])
    A_2 = float(p["J_wb"]) * i_wg
    return {"J_1": J_1, "A_2": A_2, "J_g": float(p["J_g"]), "C1": c1, "C2": c2, "C0": c0,
            "i_b": i_b, "i_wg": i_wg, "N": i_b * i_wg, "A": A_2 + J_1 * i_b ** 2 * i_wg,
            "k": float(p["k"]), "c": float(p["c"])}


def two_mass(mode: str, **params) -> dict[str, float]:
    """The linearised drive in a mesh mode: J_2 = (A_2 + C J_g)/(i_b² i_wg) (kg m², reflected to
    the motor shaft), resonance f_r = √(k(1/J_1 + 1/J_2))/2π and antiresonance f_a = √(k/J_2)/2π
    (Hz)."""
    d = derived(**params)
    C = d["C1"] if mode == "fwd" else d["C2"]
    J_2 = (d["A_2"] + C * d["J_g"]) / (d["i_b"] ** 2 * d["i_wg"])
    k = d["k"]
    return {"J_2": J_2, "f_r": math.sqrt(k * (1 / d["J_1"] + 1 / J_2)) / (2 * math.pi),
            "f_a": math.sqrt(k / J_2) / (2 * math.pi)}


@dataclass
class Segment:
    t0: float
    t1: float
    mode: str
    tau_m: float
    y0: tuple           # (θ, θ̇, δ, δ̇) at t0
    sol: object = None  # scipy OdeSolution (None: a zero-length segment)

    def state(self, t: np.ndarray) -> np.ndarray:
        if self.sol is None:
            return np.repeat(np.asarray(self.y0, float)[:, None], t.size, axis=1)
        y = self.sol(t)
        at0 = t == self.t0
        y[:, at0] = np.asarray(self.y0, float)[:, None]
        return y


@dataclass
class BeltSolution:
    segments: list[Segment]
    events: list[tuple[float, str]] = field(default_factory=list)   # (t, stop|switch|start)
    params: dict = field(default_factory=dict)

    def times(self, kind: str) -> list[float]:
        return [t for t, k in self.events if k == kind]

    def __call__(self, t_eval) -> dict[str, np.ndarray]:
        """θ, θ̇, φ_m, ω_m, δ, δ̇ and mode (names) at ``t_eval`` (the segment in effect just
        after each time)."""
        t = np.atleast_1d(np.asarray(t_eval, float))
        starts = np.array([s.t0 for s in self.segments])
        if t.min() < starts[0] - 1e-12 or t.max() > self.segments[-1].t1 + 1e-12:
            raise ValueError("oracle_belt: t_eval outside the solution")
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        y = np.empty((4, t.size))
        modes = np.empty(t.size, dtype=object)
        for j in np.unique(idx):
            sel = idx == j
            y[:, sel] = self.segments[j].state(t[sel])
            modes[sel] = self.segments[j].mode
        N = derived(**self.params)["N"]
        return {"theta": y[0], "theta_dot": y[1], "delta": y[2], "delta_dot": y[3],
                "motor_angle": y[2] + N * y[0], "motor_velocity": y[3] + N * y[1],
                "mode": list(modes)}


class _Model:
    """The two-DOF equations of one parameter set: torques, the band, the mode rules and the
    right-hand side and event functions of a segment (state s = (θ, θ̇, δ, δ̇))."""

    def __init__(self, **params):
        p = _params(params)
        d = derived(**params)
        self.p, self.d = p, d
        self.J_1, self.A_2, self.J_g, self.i_b, self.N = (d[x] for x in
                                                          ("J_1", "A_2", "J_g", "i_b", "N"))
        self.k, self.c, self.C = d["k"], d["c"], {"fwd": d["C1"], "back": d["C2"]}
        self.mgd = float(p["m"]) * float(p["g"]) * float(p["d"])
        self.b, self.tau_cut = float(p["b"]), float(p["tau_cut"])

    def tau_lt(self, th, w):
        return self.mgd * math.cos(th) + self.tau_cut - self.b * w

    def tau_b(self, s):
        return self.i_b * (self.k * s[2] + self.c * s[3])

    def phi(self, s):
        return self.J_g * self.tau_b(s) - self.A_2 * self.tau_lt(s[0], s[1])

    def rest(self, s):
        """The band rule at rest (tests/oracle.py's, with A_2 for A)."""
        p = self.p
        return oracle.rest_decision(
            self.tau_b(s), self.tau_lt(s[0], 0.0), J_w=self.A_2 / self.d["i_wg"], J_g=self.J_g,
            i_wg=self.d["i_wg"], i_b=self.i_b, alpha_deg=p["alpha_deg"],
            lambda_deg=p["lambda_deg"], r_w=p["r_w"], r_g=p["r_g"], mu=p["mu"], m=p["m"],
            d=p["d"], g=p["g"], b=self.b, tau_cut=self.tau_cut, mesh=p["mesh"])

    def segment(self, mode, direction, tau_m, s0):
        """(rhs, event functions, their names) of a segment in ``mode`` under τ_m."""
        k, c, J_1, N = self.k, self.c, self.J_1, self.N
        if mode == "stuck":
            tl = self.tau_lt(s0[0], 0.0)
            lo, hi = sorted((-self.C["fwd"] * tl, -self.C["back"] * tl))

            def rhs(_t, s):
                return [0.0, 0.0, s[3], (tau_m - k * s[2] - c * s[3]) / J_1]
            evs = (lambda _t, s: hi - self.tau_b(s), lambda _t, s: self.tau_b(s) - lo)
            names = ("start+", "start-")
        else:
            Cm, sgn = self.C[mode], (1.0 if mode == "fwd" else -1.0)
            inv = 1.0 / (self.A_2 + Cm * self.J_g)

            def rhs(_t, s):
                ts = k * s[2] + c * s[3]
                acc = (self.i_b * ts + Cm * self.tau_lt(s[0], s[1])) * inv
                return [s[1], acc, s[3], (tau_m - ts) / J_1 - N * acc]
            evs = (lambda _t, s: direction * s[1], lambda _t, s: sgn * direction * self.phi(s))
            names = ("stop", "switch")
        for e in evs:
            e.terminal, e.direction = True, -1
        return rhs, evs, names


def solve(schedule, t_end: float, x0=(0.0, 0.0), *, rtol: float = 1e-11, atol: float = 1e-13,
          max_step: float | None = None, max_segments: int = 100_000,
          **params) -> BeltSolution:
    """Integrate the two-DOF model from rest of the belt: θ(0), θ̇(0) = x0, δ(0) = δ̇(0) = 0
    (φ_m(0) = N θ0, ω_m(0) = N θ̇0), under the motor-torque schedule [(t_i, τ_m_i), ...]."""
    model = _Model(**params)
    if max_step is None:
        f_fast = max(two_mass(m, **params)["f_r"] for m in ("fwd", "back"))
        max_step = min(0.02, 1.0 / (4.0 * f_fast))
    times = [float(t) for t, _ in schedule]
    breaks = sorted({x for x in times if 0.0 < x < t_end} | {float(t_end)})
    segments: list[Segment] = []
    events: list[tuple[float, str]] = []
    t = 0.0
    y = [float(x0[0]), float(x0[1]), 0.0, 0.0]
    forced = None        # (mode, direction) decided by the event that ended the last segment
    while True:
        if len(segments) > max_segments:
            raise RuntimeError("oracle_belt: too many segments")
        tau_m = float(oracle.torque_at(schedule, t)) if schedule else 0.0
        if forced is not None:
            mode, direction = forced
        elif y[1] == 0.0:
            mode, direction = model.rest(y)
        else:
            direction = 1 if y[1] > 0 else -1
            mode = "fwd" if model.phi(y) * direction > 0 else "back"
        forced = None
        if t >= t_end:
            segments.append(Segment(t, t, mode, tau_m, tuple(y)))
            break
        t_next = next(x for x in breaks if x > t)
        rhs, evs, names = model.segment(mode, direction, tau_m, y)
        res = solve_ivp(rhs, (t, t_next), y, method="DOP853", rtol=rtol, atol=atol,
                        dense_output=True, events=evs, max_step=max_step)
        if res.status < 0:
            raise RuntimeError(f"oracle_belt: solve_ivp failed: {res.message}")
        segments.append(Segment(t, t_next, mode, tau_m, tuple(y), res.sol))
        if res.status != 1:
            t, y = t_next, [float(v) for v in res.y[:, -1]]
            continue
        t_ev, kind, y_ev = math.inf, None, None
        for j, name in enumerate(names):
            if len(res.t_events[j]) and res.t_events[j][0] < t_ev:
                t_ev, kind, y_ev = float(res.t_events[j][0]), name, res.y_events[j][0]
        segments[-1].t1 = t_ev
        t, y = t_ev, [float(v) for v in y_ev]
        if kind == "stop":
            y[1] = 0.0
        elif kind == "switch":
            forced = ("back" if mode == "fwd" else "fwd", direction)
        else:                      # the belt torque left the band: the axis starts
            direction = 1 if kind == "start+" else -1
            forced = ("fwd" if model.phi(y) * direction > 0 else "back", direction)
            kind = "start"
        events.append((t, kind))
    return BeltSolution(segments, events, model.p)


def energy_terms(sol: BeltSolution, n_per_segment: int = 2001) -> dict[str, float]:
    """The energy balance of a solution, each term from the states alone (J):

    E = ½J_1 ω_m² + ½k δ² + ½(A_2 i_wg + J_g) θ̇² − m g d sin θ (kinetic, belt, gravity), and
    the integrals (Simpson on each segment) of the motor's power τ_m ω_m, the belt damping's
    loss c δ̇², the mesh loss T_g θ̇ (C i_wg − 1) with T_g = (J_g τ_b − A_2 τ_lt)/(A_2 + C J_g)
    and the cutting and viscous power (τ_cut − b θ̇) θ̇. Balance: ΔE = motor − damping − mesh
    + external.
    """
    from scipy.integrate import simpson
    p = sol.params
    d = derived(**p)
    J_1, A_2, J_g, i_b, i_wg, N, k, c = (d[x] for x in ("J_1", "A_2", "J_g", "i_b", "i_wg",
                                                         "N", "k", "c"))
    mgd = float(p["m"]) * float(p["g"]) * float(p["d"])
    b, tau_cut = float(p["b"]), float(p["tau_cut"])

    def energy(y):
        wm = y[3] + N * y[1]
        return (0.5 * J_1 * wm ** 2 + 0.5 * k * y[2] ** 2
                + 0.5 * (A_2 * i_wg + J_g) * y[1] ** 2 - mgd * math.sin(y[0]))

    tot = {"motor": 0.0, "damping": 0.0, "mesh": 0.0, "external": 0.0}
    for s in sol.segments:
        if s.t1 <= s.t0:
            continue
        t = np.linspace(s.t0, s.t1, n_per_segment)
        y = s.state(t)
        wm = y[3] + N * y[1]
        tot["motor"] += simpson(s.tau_m * wm, x=t)
        tot["damping"] += simpson(c * y[3] ** 2, x=t)
        if s.mode != "stuck":
            Cm = d["C1"] if s.mode == "fwd" else d["C2"]
            tlt = mgd * np.cos(y[0]) + tau_cut - b * y[1]
            tg = (J_g * i_b * (k * y[2] + c * y[3]) - A_2 * tlt) / (A_2 + Cm * J_g)
            tot["mesh"] += simpson(tg * y[1] * (Cm * i_wg - 1.0), x=t)
            tot["external"] += simpson((tau_cut - b * y[1]) * y[1], x=t)
    first, last = sol.segments[0], sol.segments[-1]
    tot["delta_E"] = energy(last.state(np.array([last.t1]))[:, 0]) - energy(first.y0)
    return tot
