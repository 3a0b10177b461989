"""The FSMC law compiled (numba, the optional ``fast`` extra): one call of the law in one
machine-code function, for the paper's literal law and every reading.

The same operations in the same order as :meth:`controllers.fsmc.FSMC.__call__` (the numpy
path, always kept and used without numba), except the three 49-term sums (θ_fᵀξ, θ_gᵀξ and
the squared norms), which numpy adds in its own (BLAS) order and this code left to right: the
results agree to ~1e-15 relative per call and to 1e-12 over the paper's 10 s runs (tested
when numba is installed, tests/test_fsmc_fast.py), not bit for bit.

``A_AXIS_NUMBA=0`` in the environment keeps the numpy path even with numba installed.
"""
from __future__ import annotations

import math
import os
import sys

import numpy as np

from .base import Measurement
from .fsmc import FSMC
from .fuzzy import FuzzyBasis

try:
    if os.environ.get("A_AXIS_NUMBA", "1") == "0":
        raise ImportError("A_AXIS_NUMBA=0")
    import numba
except ImportError:
    numba = None

# P, one float array (one argument; numba's cost per argument is what a call costs here):
# K, the constants of a controller, then S, the scalar state and what the last call used
# (internals()), then the centres of each input's sets in units of σ (N1 then N2 of them)
(C, DELTA, DK, DT, DT_R1, DT_R2, DT_R3, M_P, MGD, KNOWN_F, A_OVER_JG, INV_IB, M_F, M_G, EPS,
 INV_SIGMA, COMPENSATE, FEED_FORWARD, FUZZY_ALWAYS, PI_ALWAYS, INTEGRAL_ALWAYS, N1, N2,
 N_K) = range(24)
TH1, TH2, INTEG, NF_UB, NG_UB, G_LB, SCALE, L_S, L_F, L_G, L_TH1, L_TH2, L_U, N_S = \
    range(N_K, N_K + 14)
CENTRES = N_S
ROUNDING = 1.0 + 1e-13    # as controllers.fsmc._ROUNDING


def available() -> bool:
    return numba is not None


def _project_ball_floor(v, radius, floor):
    """controllers.fsmc.project_ball_floor, in place."""
    n = v.size
    z = np.maximum(v, floor)
    r2 = radius * radius
    if _dot(z, z) <= r2:
        v[:] = z
        return
    y = np.empty(n + 1)
    y[:n] = np.sort(v)[::-1]
    y[n] = -math.inf
    head = 0.0
    alpha = 1.0
    f2 = floor * floor
    for k in range(1, n + 1):
        yk = y[k - 1]
        if yk <= 0.0:
            break
        head += yk * yk
        alpha = math.sqrt(max(r2 - (n - k) * f2, 0.0) / head)
        if alpha * yk > floor and alpha * y[k] <= floor:
            break
    z = np.maximum(alpha * v, floor)
    for _ in range(4):
        if _dot(z, z) <= r2:
            break
        alpha *= 1.0 - 4e-16 * n
        z = np.maximum(alpha * v, floor)
    if _dot(z, z) > r2:
        lo, hi = 0.0, alpha
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            z = np.maximum(mid * v, floor)
            if _dot(z, z) <= r2:
                lo = mid
            else:
                hi = mid
        z = np.maximum(lo * v, floor)
    v[:] = z


def _dot(a, b):
    total = 0.0
    for i in range(a.size):
        total += a[i] * b[i]
    return total


def _bound_weights(K, S, W, step_f, a_g):
    """controllers.fsmc.FSMC._bound_weights on the state arrays."""
    M_f, M_g, eps = K[M_F], K[M_G], K[EPS]
    nf = S[NF_UB] + step_f
    if nf > M_f:
        tf = W[0]
        nf = math.sqrt(_dot(tf, tf))
        if nf > M_f:
            q = M_f / nf
            for i in range(tf.size):
                tf[i] *= q
            nf = M_f * ROUNDING
    S[NF_UB] = nf * (1.0 + 1e-15)
    ng = S[NG_UB] + abs(a_g)
    lb = S[G_LB] + (a_g if a_g < 0.0 else 0.0)
    if ng > M_g or lb < eps:
        tg = W[1]
        for i in range(tg.size):
            if tg[i] < eps:
                tg[i] = eps
        ng2 = _dot(tg, tg)
        if ng2 > M_g * M_g:
            _project_ball_floor(tg, M_g, eps)
            ng2 = _dot(tg, tg)
        ng = math.sqrt(ng2)
        lb = eps
    S[NG_UB] = ng * (1.0 + 1e-15)
    S[G_LB] = lb


def _memberships(z, cs, mu):
    """One input's memberships (controllers.fuzzy, the same operations) into ``mu``, for the
    input z in units of σ and the sets' centres ``cs``; their sum."""
    m = math.inf
    for i in range(cs.size):
        d = z - cs[i]
        d *= d
        mu[i] = d
        if d < m:
            m = d
    total = 0.0
    for i in range(cs.size):
        mu[i] = math.exp(m - mu[i])
        total += mu[i]
    return total


def _adapt_pi(K, S, s, th1, th2, integ, inside):
    """The PI part's adaptation (θ_p1, θ_p2 projected on their ball) and the integral of s."""
    a_p = K[DT_R3] * s
    th1 += a_p * s
    th2 += a_p * integ
    n_p = math.hypot(th1, th2)
    M_p = K[M_P]
    if n_p > M_p:
        th1 *= M_p / n_p
        th2 *= M_p / n_p
    S[TH1] = th1
    S[TH2] = th2
    if inside or K[INTEGRAL_ALWAYS] != 0.0:
        S[INTEG] = integ + K[DT] * s


def _law(theta, theta_dot, x_d, xd_dot, xd_ddot, P, WX):
    """One call of the law: returns τ_m (Nm); P's state, WX's θ_f, θ_g (rows 0, 1) and ξ/scale
    (row 2) updated."""
    K = S = P
    W, X = WX[:2], WX[2]
    n1, n2 = int(P[N1]), int(P[N2])
    cs1, cs2 = P[CENTRES:CENTRES + n1], P[CENTRES + n1:CENTRES + n1 + n2]
    c = K[C]
    e_dot = theta_dot - xd_dot
    s = c * (theta - x_d) + e_dot
    # memberships (controllers.fuzzy, the same operations)
    inv_sigma = K[INV_SIGMA]
    mu1 = np.empty(n1)
    mu2 = np.empty(n2)
    s1 = _memberships(theta * inv_sigma, cs1, mu1)
    s2 = _memberships(theta_dot * inv_sigma, cs2, mu2)
    scale = 1.0 / (s1 * s2)
    S[SCALE] = scale
    f_fuzzy = 0.0
    g_hat = 0.0
    for i in range(n1):
        for j in range(n2):
            x = mu1[i] * mu2[j]
            X[i * n2 + j] = x
            f_fuzzy += W[0, i * n2 + j] * x
            g_hat += W[1, i * n2 + j] * x
    f_fuzzy *= scale
    g_hat *= scale
    compensate, feed_forward = K[COMPENSATE] != 0.0, K[FEED_FORWARD] != 0.0
    if compensate or feed_forward:
        tau_l = K[MGD] * math.cos(theta)
        f_hat = f_fuzzy + tau_l * K[KNOWN_F] if compensate else f_fuzzy
    else:
        tau_l = 0.0
        f_hat = f_fuzzy
    th1, th2, integ = S[TH1], S[TH2], S[INTEG]
    delta = K[DELTA]
    inside = -delta < s < delta
    if inside:
        p_hat = th1 * s + th2 * integ
    else:
        p_hat = K[DK] if s > 0.0 else -K[DK]
    u = (-c * e_dot - f_hat + xd_ddot - p_hat) / g_hat
    S[L_S], S[L_F], S[L_G], S[L_TH1], S[L_TH2], S[L_U] = s, f_hat, g_hat, th1, th2, u
    if inside or K[FUZZY_ALWAYS] != 0.0:
        a_f = K[DT_R1] * s
        a_g = K[DT_R2] * s * u
        r_f = a_f * scale
        r_g = a_g * scale
        for l in range(X.size):
            W[0, l] += r_f * X[l]
            W[1, l] += r_g * X[l]
        _bound_weights(K, S, W, abs(a_f), a_g)
    if inside or K[PI_ALWAYS] != 0.0:
        _adapt_pi(K, S, s, th1, th2, integ, inside)
    if feed_forward:
        return (u + K[A_OVER_JG] * tau_l) * K[INV_IB]
    return u * K[INV_IB]


if numba is not None:
    _dot = numba.njit(cache=True)(_dot)
    _project_ball_floor = numba.njit(cache=True)(_project_ball_floor)
    _bound_weights = numba.njit(cache=True)(_bound_weights)
    _memberships = numba.njit(cache=True)(_memberships)
    _adapt_pi = numba.njit(cache=True)(_adapt_pi)
    law = numba.njit(cache=True)(_law)
else:                                 # pragma: no cover - the class is never made then
    law = None


def _state(name: str):
    """A scalar of the law's state, kept in the compiled law's array (fsmc_fast.P)."""
    i = globals()[name]
    return property(lambda self: float(self._P[i]),
                    lambda self, v: self._P.__setitem__(i, v))


class CompiledFSMC(FSMC):
    """FSMC with each call one compiled function (controllers.fsmc_fast, numba): the same
    law, state and attributes; results equal to the numpy path's to 1e-12 (not bit for bit:
    the 49-term sums are added in another order)."""

    def __init__(self, *args, **kwargs):
        fast = sys.modules[__name__]
        basis = kwargs.get("basis") or FuzzyBasis.paper()
        cs1, cs2 = basis.scaled_centres
        self._fast = fast
        self._P = np.zeros(fast.CENTRES + len(cs1) + len(cs2))
        self._signals = self._P[fast.L_S:fast.L_U + 1]   # a view: the law writes them there
        super().__init__(*args, **{**kwargs, "basis": basis})
        n = self.basis.size
        # θ_f, θ_g and ξ/scale as the rows of one array (the second argument of the law)
        self._WX = np.empty((3, n))
        self._WX[:2] = self._theta
        self._theta = self._WX[:2]
        self.theta_f, self.theta_g, self._xi_raw = self._WX[0], self._WX[1], self._WX[2]
        (c, delta, dk, dt_, dt_r1, dt_r2, dt_r3, M_p, mgd, known_f, a_over_jg, inv_ib,
         compensate, feed_forward, fuzzy_always, pi_always, integral_always) = self._const
        self._P[:fast.N_K] = (c, delta, dk, dt_, dt_r1, dt_r2, dt_r3, M_p, mgd, known_f,
                              a_over_jg, inv_ib, self.M_f, self.M_g, self.eps,
                              basis.inv_sigma, compensate, feed_forward, fuzzy_always,
                              pi_always, integral_always, len(cs1), len(cs2))
        self._P[fast.CENTRES:] = cs1 + cs2
        self.reset()

    theta_p1 = _state("TH1")
    theta_p2 = _state("TH2")
    integral_s = _state("INTEG")
    _nf_ub = _state("NF_UB")
    _ng_ub = _state("NG_UB")
    _g_lb = _state("G_LB")
    _xi_scale = _state("SCALE")

    @property
    def _last(self) -> tuple[float, ...]:
        f = self._fast
        return tuple(self._P[f.L_S:f.L_U + 1].tolist())

    @_last.setter
    def _last(self, values) -> None:
        f = self._fast
        self._P[f.L_S:f.L_U + 1] = values

    def __call__(self, t: float, m: Measurement) -> float:
        theta, theta_dot, x_d, xd_dot, xd_ddot = m[:5]      # the motor velocity: unused
        return self._fast.law(theta, theta_dot, x_d, xd_dot, xd_ddot, self._P, self._WX)

    def internals(self) -> tuple[float, ...]:
        """(s, f̂, ĝ, θ_p1, θ_p2, u) of the last call (as FSMC's; read every period)."""
        return tuple(self._signals.tolist())
