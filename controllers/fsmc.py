"""The paper's fuzzy sliding mode control with an adaptive PI term (docs/controllers.md, "FSMC").

    u = ĝ⁻¹·[−c·ė − f̂ + ẍ_d − p̂]                          (eq. 17)
    f̂ = θ_fᵀξ(x),  ĝ = θ_gᵀξ(x),  x = (θ, θ̇)               (eq. 18)
    p̂ = θ_p1·s + θ_p2·∫s dt   if |s| < Δ,   (D + k)·sgn(s) otherwise
    θ̇_f = r1·s·ξ,  θ̇_g = r2·s·ξ·u,  θ̇_p = r3·s·[s, ∫s]     (eq. 19)
    τ_m = (u + (A/J_g)·τ̂_l)/i_b,  τ̂_l = m g d cos θ

Decisions the paper leaves open (docs/controllers.md, "Open readings"):

- Discretization: forward Euler at the control period dt. The law at t_k uses the state
  (θ_f, θ_g, θ_p, ∫s) of t_k; then θ_{k+1} = P(θ_k + dt·θ̇_k) with θ̇_k from the samples of
  t_k (s_k, ξ_k, u_k, [s_k, ∫s_k]) and ∫s_{k+1} = ∫s_k + dt·s_k.
- Projection (eqs. 20–24): after each Euler step the weights are mapped to the nearest point
  (Euclidean) of their constraint set, so the bounds hold exactly after every step whatever
  the sign convention: |θ_f|₂ ≤ M_f, |θ_p|₂ ≤ M_p (the Euclidean norm of the whole vector,
  as in Wang 1997), and θ_g in {|θ_g|₂ ≤ M_g, every θ_g,i ≥ ε} (exact projection onto that
  intersection, `project_ball_floor`). Then ĝ = θ_gᵀξ ≥ ε > 0 since ξ sums to 1.
- ε = 0.01 and D = 0 are assumed (the paper gives neither); f̂ learns everything, including
  the known load τ̂_l/J_g (no explicit compensation).

Kinds (docs/fsmc.md): ``fsmc`` is the law above read literally; the named variants are
`VARIANTS` below, each a `Reading` of the law's structure plus preset parameters:

- ``fsmc_worm_layer``: u is the worm torque τ_b, θ_f and θ_g adapt only inside the
  boundary layer, ∫s integrates only inside it (every printed number unchanged);
- ``fsmc_robust``: ``fsmc_worm_layer`` with θ_p(0) = [80, 0], i.e. θ_p1 starting on the
  printed bound M_p instead of at 4, so that p̂ is nearly continuous at |s| = Δ
  (θ_p1·Δ = 4 against D + k = 5 rad/s²) from the first step, whatever the start.

The structural readings (`Reading`) are not scenario parameters: the study that compares
them (tools/fsmc_study.py) builds ``FSMC(params, reading=Reading(...), ...)`` directly.

Speed: the per-call path works on Python floats and preallocated arrays (no array is
allocated per call; the only objects made are the floats, the membership tuple and the list
of f̂, ĝ); its results are bit for bit those of the plain numpy formulation. With numba
installed (the ``fast`` extra) ``controllers.make`` builds `controllers.fsmc_fast.CompiledFSMC`
instead: each call one compiled function, equal to this class to 1e-12 (``A_AXIS_NUMBA=0``
keeps this one).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .base import (ControllerConfigError, Measurement, NominalPlant, Param, check_dt,
                   nonnegative, parse_params, positive)
from .fuzzy import FuzzyBasis


def project_ball(v: np.ndarray, radius: float) -> np.ndarray:
    """Nearest point of {|v|₂ ≤ radius}, in place; returns v."""
    n = math.sqrt(float(np.dot(v, v)))
    if n > radius:
        v *= radius / n
    return v


def project_ball_floor(v: np.ndarray, radius: float, floor: float) -> np.ndarray:
    """Nearest point (Euclidean) of {|z|₂ ≤ radius, every z_i ≥ floor}, in place; returns v.

    Needs floor > 0 and floor·√n ≤ radius (the set is then non-empty). By the KKT conditions
    the answer is z = max(α·v, floor) with the largest α in (0, 1] that gives |z|₂ ≤ radius;
    α is found exactly from the entries that stay above the floor.
    """
    z = np.maximum(v, floor)
    if float(np.dot(z, z)) <= radius * radius:
        v[:] = z
        return v
    n = v.size
    y = np.sort(v)[::-1].tolist()   # descending, as Python floats (the loop is scalar)
    y.append(-math.inf)
    head = 0.0                      # Σ y_i² over the k largest entries
    alpha = 1.0
    r2, f2 = radius * radius, floor * floor
    for k in range(1, n + 1):
        yk = y[k - 1]
        if yk <= 0.0:               # entries <= 0 stay on the floor for every α > 0
            break
        head += yk * yk
        alpha = math.sqrt(max(r2 - (n - k) * f2, 0.0) / head)
        if alpha * yk > floor and alpha * y[k] <= floor:
            break
    z = np.maximum(alpha * v, floor)
    r2 = radius * radius
    for _ in range(4):  # rounding puts the exact solution (on the sphere) an ulp outside
        if float(np.dot(z, z)) <= r2:
            break
        alpha *= 1.0 - 4e-16 * n
        np.maximum(alpha * v, floor, out=z)
    if float(np.dot(z, z)) > r2:
        # still outside (ties at the floor, or an inconsistent free set): bisect on α,
        # keeping the end whose computed norm meets the bound (α = 0 gives z = floor)
        lo, hi = 0.0, alpha
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            np.maximum(mid * v, floor, out=z)
            if float(np.dot(z, z)) <= r2:
                lo = mid
            else:
                hi = mid
        np.maximum(lo * v, floor, out=z)
    v[:] = z
    return v


@dataclass(frozen=True)
class Reading:
    """How the structure of the printed law is read where the paper is ambiguous
    (docs/fsmc.md, "The open readings"). Every field False is the literal reading.

    - u_is_worm_torque: u is the worm torque τ_b itself, as the paper's eq. 5 reads
      (θ̈ = g_i·u + d_i·τ̂_l + e_i with d_i = g_i·C_i): the known part of f is g1·C1·τ̂_l
      (≈ 0.54 rad/s², not τ̂_l/J_g ≈ 13) and τ_m = u/i_b (no (A/J_g)·τ̂_l feed-forward).
    - compensate_load: the known part is added to f̂ explicitly (f̂ = known + θ_fᵀξ), so the
      fuzzy part learns only the remainder.
    - fuzzy_inside_layer_only: θ_f and θ_g adapt only inside the boundary layer |s| < Δ.
    - integral_inside_layer_only: ∫s integrates only inside the layer (θ_p adapts
      everywhere, as printed).
    - pi_inside_layer_only: ∫s and θ_p both evolve only inside the layer.
    """

    u_is_worm_torque: bool = False
    compensate_load: bool = False
    fuzzy_inside_layer_only: bool = False
    integral_inside_layer_only: bool = False
    pi_inside_layer_only: bool = False

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not isinstance(v, bool):
                raise TypeError(f"Reading.{k} must be a bool, got {v!r}")


LITERAL = Reading()
WORM_LAYER = Reading(u_is_worm_torque=True, fuzzy_inside_layer_only=True,
                     integral_inside_layer_only=True)


@dataclass(frozen=True)
class Variant:
    """A named FSMC variant: a structural reading and preset parameters (which a scenario's
    own parameters override)."""

    reading: Reading
    params: Mapping[str, Any] = field(default_factory=dict)
    doc: str = ""
    base: str = "fsmc"


# The named variants, each defined here once (controllers.make builds them by name).
VARIANTS: dict[str, Variant] = {
    "fsmc_worm_layer": Variant(
        WORM_LAYER, {},
        "u = τ_b, fuzzy weights and ∫s evolve only inside the layer; printed numbers"),
    "fsmc_robust": Variant(
        WORM_LAYER, {"theta_p0": (80.0, 0.0)},
        "fsmc_worm_layer with θ_p(0) = [80, 0]: θ_p1 starts on the printed bound M_p, p̂ "
        "nearly continuous at |s| = Δ from the first step"),
}


_cos, _hypot = math.cos, math.hypot
_ROUNDING = 1.0 + 1e-13   # bound on the relative rounding of a projected norm (49 terms)


class FSMC:
    """FSMC with PI control ("fsmc"). Adaptive state: theta_f, theta_g (49 each), theta_p
    (θ_p1, θ_p2) and integral_s (∫s dt); the rule base is `basis` (a FuzzyBasis), the
    structural reading `reading` (LITERAL unless a variant's)."""

    kind = "fsmc"
    PARAMS = (
        Param("c", 15.0, check=positive, doc="1/s, sliding-surface slope (paper)"),
        Param("k", 5.0, check=nonnegative, doc="rad/s², switching gain outside the layer (paper)"),
        Param("delta", 0.05, check=positive, doc="rad/s, boundary layer Δ (paper)"),
        Param("r1", 5.0, check=nonnegative, doc="adaptation rate of θ_f (paper)"),
        Param("r2", 1.0, check=nonnegative, doc="adaptation rate of θ_g (paper)"),
        Param("r3", 10.0, check=nonnegative, doc="adaptation rate of θ_p (paper)"),
        Param("M_f", 20.0, check=positive, doc="bound on |θ_f|₂ (paper)"),
        Param("M_g", 20.0, check=positive, doc="bound on |θ_g|₂ (paper)"),
        Param("M_p", 80.0, check=positive, doc="bound on |θ_p|₂ (paper)"),
        Param("eps", 0.01, check=positive, doc="floor of every θ_g,i (assumed: not in the paper)"),
        Param("D", 0.0, check=nonnegative, doc="rad/s², disturbance bound (assumed: not in the paper)"),
        Param("theta_f0", 0.1, doc="initial value of every θ_f,i (paper)"),
        Param("theta_g0", 0.1, check=positive, doc="initial value of every θ_g,i (paper)"),
        Param("theta_p0", (4.0, 10.0), kind="vector", length=2, doc="initial θ_p (paper)"),
    )
    signals = ("s", "f_hat", "g_hat", "theta_p1", "theta_p2", "u")
    units = ("rad/s", "rad/s²", "1/(kg m²)", "1/s", "1/s²", "Nm")

    def __init__(self, params: Mapping[str, Any] | None = None, *, nominal: NominalPlant,
                 dt: float, basis: FuzzyBasis | None = None, reading: Reading = LITERAL):
        if not isinstance(reading, Reading):
            raise TypeError(f"reading must be a Reading, got {type(reading).__name__}")
        p = parse_params(params, self.PARAMS, kind=self.kind)
        self.params = p
        self.reading = reading
        self.dt = check_dt(dt)
        self.basis = basis if basis is not None else FuzzyBasis.paper()
        n = self.basis.size
        self.c, self.k, self.delta = p["c"], p["k"], p["delta"]
        self.r1, self.r2, self.r3 = p["r1"], p["r2"], p["r3"]
        self.M_f, self.M_g, self.M_p, self.eps, self.D = (p["M_f"], p["M_g"], p["M_p"], p["eps"],
                                                          p["D"])
        root_n = math.sqrt(n)
        if self.eps * root_n > self.M_g:
            raise ControllerConfigError("eps", f"eps·√{n} must be <= M_g = {self.M_g} "
                                               f"(else no θ_g satisfies both bounds), got {self.eps!r}")
        if abs(p["theta_f0"]) * root_n > self.M_f:
            raise ControllerConfigError("theta_f0", f"|θ_f(0)|₂ = {abs(p['theta_f0']) * root_n:g}"
                                                    f" exceeds M_f = {self.M_f}")
        if p["theta_g0"] < self.eps:
            raise ControllerConfigError("theta_g0", f"must be >= eps = {self.eps}, "
                                                    f"got {p['theta_g0']!r}")
        if p["theta_g0"] * root_n > self.M_g:
            raise ControllerConfigError("theta_g0", f"|θ_g(0)|₂ = {p['theta_g0'] * root_n:g} "
                                                    f"exceeds M_g = {self.M_g}")
        if math.hypot(*p["theta_p0"]) > self.M_p:
            raise ControllerConfigError("theta_p0", f"|θ_p(0)|₂ exceeds M_p = {self.M_p}")

        if reading.u_is_worm_torque:
            # u = τ_b: θ̈ = g·u + g·C·τ_l; the known part (worm drives) is g1·C1·τ̂_l and no
            # load feed-forward is added to u on the way to τ_m
            known_f, a_over_jg = nominal.g1 * nominal.C1, 0.0
        else:
            known_f, a_over_jg = 1.0 / nominal.J_g, nominal.A / nominal.J_g
        inv_ib = 1.0 / nominal.i_b
        # per-call constants in one tuple (one attribute load per call); the products
        # dt·r_i are what `dt * r_i * s` computes first, so the results are unchanged
        dt_ = self.dt
        self._const = (self.c, self.delta, self.D + self.k, dt_, dt_ * self.r1, dt_ * self.r2,
                       dt_ * self.r3, self.M_p, nominal.mgd, known_f, a_over_jg, inv_ib,
                       reading.compensate_load, not reading.u_is_worm_torque,
                       not reading.fuzzy_inside_layer_only, not reading.pi_inside_layer_only,
                       not reading.integral_inside_layer_only)

        # θ_f and θ_g are the rows of one (2, n) array so that one product gives f̂ and ĝ and
        # one rank-1 update adapts both; self.theta_f / self.theta_g are views of the rows.
        self._theta = np.empty((2, n))
        self.theta_f = self._theta[0]
        self.theta_g = self._theta[1]
        n1, n2 = self.basis.shape
        # ξ = _xi_scale·_xi_raw: the normalisation is folded into the scalars (cheaper)
        self._mu = np.empty(n1 + n2)                  # memberships of the current sample
        self._mu1 = self._mu[:n1].reshape(n1, 1)
        self._mu2 = self._mu[n1:].reshape(1, n2)
        self._xi_raw2d = np.empty((n1, n2))
        self._xi_raw = self._xi_raw2d.reshape(n)
        self._xi_raw_row = self._xi_raw.reshape(1, n)
        self._xi_scale = 0.0
        self._rates = np.empty((2, 1))                # dt·[r1·s, r2·s·u]
        self._step = np.empty((2, n))                 # dt·θ̇ of both weight vectors
        # what a call touches, in one tuple (one attribute load per call); the products
        # use ndarray.dot, the same routine as np.dot without its dispatch layer
        self._buffers = (self.basis.memberships, self._mu, self._mu1, self._mu2, self._xi_raw2d,
                         self._xi_raw, self._xi_raw_row, self._theta, self._rates, self._step,
                         np.empty(2))
        self.reset()

    @classmethod
    def variant(cls, name: str, params: Mapping[str, Any] | None = None, *,
                nominal: NominalPlant, dt: float, basis: FuzzyBasis | None = None) -> "FSMC":
        """The named variant `name` of VARIANTS; `params` override its presets."""
        if name not in VARIANTS:
            raise ControllerConfigError("kind", f"unknown FSMC variant {name!r} "
                                                f"(known: {', '.join(VARIANTS)})")
        v = VARIANTS[name]
        given = dict(params or {})
        if given.get("kind") == name:
            given.pop("kind")
        ctl = cls({**v.params, **given}, nominal=nominal, dt=dt, basis=basis, reading=v.reading)
        ctl.kind = name
        return ctl

    def reset(self) -> None:
        p = self.params
        self.theta_f[:] = p["theta_f0"]
        self.theta_g[:] = p["theta_g0"]
        self.theta_p1, self.theta_p2 = p["theta_p0"]
        self.integral_s = 0.0  # rad, ∫s dt
        self._xi_raw[:] = 0.0
        self._xi_scale = 0.0
        # Cheap certificates that let most steps skip the exact bound checks: an upper bound
        # of |θ_f|₂, of |θ_g|₂ and a lower bound of min θ_g,i. They hold because |ξ|₂ ≤ Σξ = 1
        # and 0 ≤ ξ_i ≤ 1 (triangle inequality); they are refreshed exactly when they bite.
        self._nf_ub = math.sqrt(float(np.dot(self.theta_f, self.theta_f)))
        self._ng_ub = math.sqrt(float(np.dot(self.theta_g, self.theta_g)))
        self._g_lb = float(self.theta_g.min())
        self._last = (0.0, 0.0, 0.0, self.theta_p1, self.theta_p2, 0.0)

    def __call__(self, t: float, m: Measurement) -> float:
        theta, theta_dot, x_d, xd_dot, xd_ddot, _ = m      # _: the motor velocity, unused
        (c, delta, dk, dt, dt_r1, dt_r2, dt_r3, M_p, mgd, known_f, a_over_jg, inv_ib,
         compensate, feed_forward, fuzzy_always, pi_always, integral_always) = self._const
        memberships, mu, mu1, mu2, xi2d, xi, xi_row, weights, rates, step, fg = self._buffers
        e_dot = theta_dot - xd_dot
        s = c * (theta - x_d) + e_dot

        mu[:], scale = memberships(theta, theta_dot)
        self._xi_scale = scale
        mu1.dot(mu2, out=xi2d)                            # ξ/scale = outer(μ1, μ2)
        f_fuzzy, g_hat = weights.dot(xi, out=fg).tolist()   # [θ_f; θ_g]·ξ/scale
        f_fuzzy *= scale                                  # θ_fᵀξ (eq. 18)
        g_hat *= scale                                    # θ_gᵀξ

        if compensate or feed_forward:
            tau_l = mgd * _cos(theta)
            f_hat = f_fuzzy + tau_l * known_f if compensate else f_fuzzy
        else:
            tau_l = 0.0
            f_hat = f_fuzzy
        th1, th2, I = self.theta_p1, self.theta_p2, self.integral_s
        inside = -delta < s < delta
        if inside:
            p_hat = th1 * s + th2 * I
        else:
            p_hat = dk if s > 0.0 else -dk
        u = (-c * e_dot - f_hat + xd_ddot - p_hat) / g_hat   # eq. 17
        self._last = (s, f_hat, g_hat, th1, th2, u)

        # adaptive laws (eq. 19), forward Euler, then projection (eqs. 20-24)
        if inside or fuzzy_always:
            a_f = dt_r1 * s
            a_g = dt_r2 * s * u
            rates[0, 0] = a_f * scale
            rates[1, 0] = a_g * scale
            rates.dot(xi_row, out=step)                   # [a_f, a_g] ⊗ ξ
            weights += step
            self._bound_weights(abs(a_f), a_g)
        if inside or pi_always:
            a_p = dt_r3 * s
            th1 += a_p * s
            th2 += a_p * I
            n_p = _hypot(th1, th2)
            if n_p > M_p:
                th1 *= M_p / n_p
                th2 *= M_p / n_p
            self.theta_p1 = th1
            self.theta_p2 = th2
            if inside or integral_always:
                self.integral_s = I + dt * s

        if feed_forward:
            return (u + a_over_jg * tau_l) * inv_ib
        return u * inv_ib

    def _bound_weights(self, step_f: float, a_g: float) -> None:
        """Project θ_f and θ_g after a step of size step_f·ξ and a_g·ξ, using the cheap
        certificates to skip the exact checks while they prove the bounds still hold.

        The certificates decide only whether the exact projection runs, and the projection
        leaves weights inside their set unchanged: any valid bound gives the same weights."""
        nf = self._nf_ub + step_f
        if nf > self.M_f:
            theta_f = self.theta_f
            nf = math.sqrt(theta_f.dot(theta_f))
            if nf > self.M_f:                 # project_ball, with the norm already known
                theta_f *= self.M_f / nf
                nf = self.M_f * _ROUNDING     # |fl(v·(M/n))|₂ ≤ M·(1 + a few ulp)
        self._nf_ub = nf * (1.0 + 1e-15)  # absorb rounding of the bound itself
        ng = self._ng_ub + abs(a_g)
        lb = self._g_lb + (a_g if a_g < 0.0 else 0.0)
        if ng > self.M_g or lb < self.eps:
            # the floor first, in place; if that is outside the ball, the exact projection
            # of the floored vector is that of the original one: max(α·max(v, ε), ε) =
            # max(α·v, ε) for 0 < α <= 1 (project_ball_floor)
            theta_g = self.theta_g
            np.maximum(theta_g, self.eps, out=theta_g)
            ng2 = theta_g.dot(theta_g)
            if ng2 > self.M_g * self.M_g:
                project_ball_floor(theta_g, self.M_g, self.eps)
                ng2 = theta_g.dot(theta_g)
            ng = math.sqrt(ng2)
            lb = self.eps                     # every θ_g,i ≥ ε after either projection
        self._ng_ub = ng * (1.0 + 1e-15)
        self._g_lb = lb

    @property
    def xi(self) -> np.ndarray:
        """ξ of the last call (a copy), shape (49,)."""
        return self._xi_raw * self._xi_scale

    def internals(self) -> tuple[float, ...]:
        """(s, f̂, ĝ, θ_p1, θ_p2, u) of the last call: the values the law used at that step."""
        return self._last
