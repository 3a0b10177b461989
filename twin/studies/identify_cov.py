"""Calibration, the uncertainty of the fitted parameters: a sandwich covariance that holds for
correlated residuals (an encoder's quantisation error is constant while the axis is stuck and a
slow ramp while it creeps) and for the robust loss's weights.

The fit is an M-estimate: at the optimum Σ_i ψ_i J_i = 0 with ψ_i = ρ'(z_i) r_i (soft-L1:
ρ'(z) = (1 + z)^-1/2, z = (r/f)²). Linearised, the parameters' error is
δ_P = −B⁻¹ Σ_i g_i with, after the windows' start values are partialled out window by window
(Frisch–Waugh–Lovell, in the metric of the loss's curvature h_i = (1 + z_i)^-3/2),
J̃ = J_P − J_N (J_Nᵀ H J_N)⁻¹ J_Nᵀ H J_P, B = J̃ᵀ H J̃ and g_i = J̃_i ψ_i. So

    Cov(δ_P) = B⁻¹ · Var(Σ_i g_i) · B⁻¹

and Var(Σ g) is the sum over the windows (independent shooting segments) of each window's
long-run variance of its g_i: Newey–West's HAC estimate, Parzen kernel, bandwidth chosen from
the window's own scores by Andrews' AR(1) plug-in rule (Andrews 1991). For white residuals
with unit weights this is s²(JᵀJ)⁻¹ again, up to the estimate's noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

AR1_CAP = 0.97        # |ρ| of a score's AR(1) fit used in the bandwidth rule at most
PARZEN_C = 2.6614     # Andrews (1991): S = 2.6614 (α(2) T)^(1/5) for the Parzen kernel
QUANT_HARMONICS = 64  # terms of the quantisation error's Fourier series (the rest: < 1 %)


def covariance(J: np.ndarray) -> np.ndarray:
    """(JᵀJ)⁻¹ by the SVD of the column-normalised Jacobian; a direction the data do not see
    (a singular value below 1e-10 of the largest) gives an infinite variance to every
    parameter it involves, instead of a huge finite number."""
    norms = np.linalg.norm(J, axis=0)
    n = J.shape[1]
    cov = np.full((n, n), np.inf)
    ok = norms > 0
    if not np.any(ok):
        return cov
    Jn = J[:, ok] / norms[ok]
    _, S, Vt = np.linalg.svd(Jn, full_matrices=False)
    small = S < 1e-10 * S[0]
    inv = np.where(small, 0.0, 1.0 / np.where(small, 1.0, S) ** 2)
    c = (Vt.T * inv) @ Vt / np.outer(norms[ok], norms[ok])
    blind = np.any(np.abs(Vt[small]) > 1e-6, axis=0) if np.any(small) else np.zeros(ok.sum(), bool)
    d = np.diag(c).copy()
    d[blind] = np.inf
    idx = np.flatnonzero(ok)
    cov[np.ix_(idx, idx)] = c
    cov[idx, idx] = d
    return cov


def parzen(x: np.ndarray) -> np.ndarray:
    """The Parzen kernel (positive semi-definite spectral estimates)."""
    a = np.abs(x)
    return np.where(a <= 0.5, 1 - 6 * a ** 2 + 6 * a ** 3, np.where(a <= 1, 2 * (1 - a) ** 3, 0.0))


def bandwidth(g: np.ndarray) -> float:
    """Andrews' (1991) AR(1) plug-in bandwidth for the Parzen kernel, from the scores g
    (T × P) of one window: each component's AR(1) coefficient ρ_a and innovation variance
    σ_a², α(2) = Σ 4ρ²σ⁴/(1−ρ)⁸ / Σ σ⁴/(1−ρ)⁴ (unit weights), S = 2.6614 (α(2) T)^(1/5)."""
    T = len(g)
    if T < 4:
        return 1.0
    x, y = g[:-1], g[1:]
    xx = np.einsum("ij,ij->j", x, x)
    use = xx > 0
    if not np.any(use):
        return 1.0
    rho = np.clip(np.einsum("ij,ij->j", x, y)[use] / xx[use], -AR1_CAP, AR1_CAP)
    s2 = np.mean((y[:, use] - rho * x[:, use]) ** 2, axis=0)
    den = np.sum(s2 ** 2 / (1 - rho) ** 4)
    if not den > 0:
        return 1.0
    alpha = np.sum(4 * rho ** 2 * s2 ** 2 / (1 - rho) ** 8) / den
    return float(max(1.0, PARZEN_C * (alpha * T) ** 0.2))


def rest_runs(theta_fit: np.ndarray) -> np.ndarray:
    """A label per row: consecutive rows at which the fitted θ is the same (the twin holds a
    stuck axis exactly) share one; every other row has its own."""
    new = np.r_[True, np.diff(theta_fit) != 0.0]
    return np.cumsum(new)


def long_run_variance(g: np.ndarray, S: float | None = None,
                      labels: np.ndarray | None = None) -> np.ndarray:
    """Var(Σ_t g_t) of a (T × P) series by the Parzen-kernel HAC estimate:
    Σ_|l|<S k(l/S) Γ_l, Γ_l = Σ_t g_t g_{t−l}ᵀ (bandwidth S from :func:`bandwidth` if None).
    ``labels``: consecutive rows with the same label are one observation (their g summed
    first: their errors may be one and the same, as an encoder's while the axis rests)."""
    g, _ = _run_sums(g, labels)
    T = len(g)
    S = bandwidth(g) if S is None else float(S)
    out = g.T @ g
    for lag in range(1, min(T, math.ceil(S))):
        w = float(parzen(np.array(lag / S)))
        if w <= 0:
            break
        G = g[lag:].T @ g[:-lag]
        out += w * (G + G.T)
    return out


def partial_out(Jp: np.ndarray, Jn: np.ndarray, h: np.ndarray) -> np.ndarray:
    """J_P less its h-weighted projection on the nuisance columns J_N (one window's rows)."""
    if Jn.shape[1] == 0:
        return Jp
    W = Jn * h[:, None]
    coef, *_ = np.linalg.lstsq(Jn.T @ W, W.T @ Jp, rcond=None)
    return Jp - Jn @ coef


def soft_l1_weights(r: np.ndarray, f_scale: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(ψ weights ρ'(z), curvature weights ρ'(z) + 2zρ''(z)) of the loss at residuals r;
    f_scale None: plain least squares (both 1)."""
    if f_scale is None:
        one = np.ones_like(r)
        return one, one
    z = (r / f_scale) ** 2
    return (1 + z) ** -0.5, (1 + z) ** -1.5


@dataclass(frozen=True)
class Quantiser:
    """The encoder's quantisation as an error model: step Q (rad), the white noise σ_n (rad)
    added before quantising (its dither), the fitted θ (rad) at every row and the noise level
    σ (rad) the residuals are divided by. Over the encoder's unknown zero (a phase uniform
    over a step) the quantisation errors of two rows are correlated,
    C(Δ) = Σ_k Q²/(2π²k²)·exp(−4π²k²σ_n²/Q²)·cos(2πkΔ/Q) for their angle difference Δ
    (the sawtooth's Fourier series; the noise's characteristic function damps it): rows at
    rest share one error, and rows far apart in time are correlated through their angles."""

    step: float
    sigma_n: float
    theta: np.ndarray
    scale: float
    row_scale: np.ndarray | None = None   # per row, the factor the fit's residual carries
                                          # (:func:`reading_weights`, square-rooted)

    def coefficients(self) -> np.ndarray:
        k = np.arange(1, QUANT_HARMONICS + 1)
        c = self.step ** 2 / (2 * math.pi ** 2 * k ** 2) * \
            np.exp(-4 * math.pi ** 2 * k ** 2 * (self.sigma_n / self.step) ** 2)
        return c / self.scale ** 2

    def total(self, a: np.ndarray) -> np.ndarray:
        """Var over the encoder's zero of Σ_i a_i e_i, all row pairs (a: n × P)."""
        c = self.coefficients()
        out = np.zeros((a.shape[1], a.shape[1]))
        for k, ck in enumerate(c, start=1):
            if ck < 1e-12 * c[0]:
                break
            z = np.exp(2j * math.pi * k / self.step * self.theta) @ a
            out += ck * np.real(np.outer(z, z.conj()))
        return out

    def meat(self, a: np.ndarray) -> np.ndarray:
        """Var of Σ_i a_i e_i under this error model (a: n × P): the white noise and the
        quantisation's own variance on the diagonal (σ_n² + Q²/12), the quantisation's
        correlations between all pairs of rows."""
        if self.row_scale is not None:     # the error of a weighted residual is weighted
            a = a * self.row_scale[:, None]
        c_q0 = float(self.coefficients().sum())
        white = (self.sigma_n ** 2 + self.step ** 2 / 12) / self.scale ** 2 - c_q0
        return self.total(a) + white * (a.T @ a)

    def expected_hac(self, a: np.ndarray, rows, labels: np.ndarray | None,
                     S: float) -> np.ndarray:
        """What :func:`long_run_variance` of the scores a_i e_i over ``rows`` (one window,
        bandwidth S, runs of equal ``labels`` summed) would be on average if the errors were
        this model's: Σ_|l|<S k(l/S) Σ_t E[g_t g_{t−l}ᵀ], each run's rows at one angle. The
        kernel estimate is not the variance for these errors: the scores look nearly white
        to Andrews' rule (S of 1–5 rows), while rows 4 to 40 apart, near one another in
        angle (approaching and leaving a stop), have errors that partly cancel; measured on
        the 6 s excite log at 1 kHz, weighted, the lags beyond S take 15–40 % off a window's
        variance, and over the windows the HAC read up to 3× the model (median over encoder
        zeros, its largest direction) where the model is exact. Compared with this
        expectation, the HAC's excess is what the model does not explain."""
        a = a[rows]
        if self.row_scale is not None:
            a = a * self.row_scale[rows][:, None]
        theta = self.theta[rows]
        c = self.coefficients()
        k = np.arange(1, len(c) + 1)
        white = (self.sigma_n ** 2 + self.step ** 2 / 12) / self.scale ** 2 - float(c.sum())
        A, starts = _run_sums(a, labels)
        th = theta[starts]
        out = float(c.sum()) * (A.T @ A) + white * (a.T @ a)
        for lag in range(1, min(len(A), math.ceil(S))):
            w = float(parzen(np.array(lag / S)))
            if w <= 0:
                break
            d = th[lag:] - th[:-lag]
            C = np.cos(2 * math.pi / self.step * np.outer(d, k)) @ c
            G = (A[lag:] * C[:, None]).T @ A[:-lag]
            out += w * (G + G.T)
        return out

    def shared(self) -> float:
        """The correlation of the errors of two rows at the same angle (a run at rest):
        C(0)/(σ_n² + Q²/12); 1 without noise, → 0 as the noise dithers the quantiser. (The
        series to K = 4096 terms and its tail Σ_k>K 1/k² ≈ 1/(K + ½), damped as its K-th term:
        exact to 1e-11 without noise, where the 64 terms of the meat give 0.99.)"""
        K = 4096
        k = np.arange(1, K + 1)
        damp = np.exp(-4 * math.pi ** 2 * k ** 2 * (self.sigma_n / self.step) ** 2)
        c0 = float(np.sum(damp / k ** 2) + damp[-1] / (K + 0.5))
        return min(1.0, c0 * self.step ** 2 / (2 * math.pi ** 2)
                   / (self.sigma_n ** 2 + self.step ** 2 / 12))


def reading_weights(theta: np.ndarray, sigma: float) -> np.ndarray | None:
    """Per row, the weight of its squared residual in the fit: a run of L consecutive rows
    with one and the same reading of a quantised log counts as L/(1 + (L − 1)ρ) rows (weight
    1/(1 + (L − 1)ρ) each: the effective number of L draws correlated by ρ), ρ the
    correlation of their errors (:meth:`Quantiser.shared`, with the noise σ_n² = σ² − Q²/12
    from the log's noise level σ). None (all 1) when θ is not quantised or the noise
    dithers the quantiser (ρ → 0: with 1e-5 rad of noise on the 1e-4° step, 0 to the
    last bit).

    Why: without noise the rows of a run at rest share one error, a single draw of the
    quantiser (uniform over a step), which unit weights count L times. A hold of a few
    hundred rows then outweighs a thousand moving rows whose errors are nearly independent:
    the estimate rests on a few numbers whose errors, and their correlations, depend on the
    holds' angles modulo a step, which the fit does not determine (it moves each stop angle a
    fraction of a step towards its reading, and the covariance evaluated there came out
    0.6× the true spread of μ at 1 kHz). Weighted this way, a diagonal generalised least
    squares for that error (a run with one error is one observation), the estimate rests on
    the moving rows: on the 6 s excite log each parameter's spread over the encoder's zero
    is 2.3–4.6× smaller (μ's 2.6× at 200 Hz, 4.6× at 1 kHz), and the fitted angles are
    within a few hundredths of a step of the truth.
    """
    step = encoder_step(theta)
    if step is None:
        return None
    rho = Quantiser(step, math.sqrt(max(sigma ** 2 - step ** 2 / 12, 0.0)),
                    np.zeros(0), 1.0).shared()
    new = np.r_[True, theta[1:] != theta[:-1]]
    lab = np.cumsum(new)
    L = np.bincount(lab)[lab].astype(float)
    w = 1.0 / (1.0 + (L - 1.0) * rho)
    return None if np.all(w == 1.0) else w


def encoder_step(theta: np.ndarray) -> float | None:
    """The step (rad) of a quantised log: the smallest change of θ divided by the smallest
    n ≤ 10 that makes every change a whole number of steps (1e-3 of a step); None when θ is
    not on a grid (or has fewer than 10 changes)."""
    d = np.abs(np.diff(theta))
    d = d[d > 0]
    if len(d) < 10:
        return None
    for n in range(1, 11):
        q = float(d.min()) / n
        x = d / q
        if np.all(np.abs(x - np.round(x)) < 1e-3):
            return q
    return None


def _positive_part(m: np.ndarray) -> np.ndarray:
    vals, vecs = np.linalg.eigh((m + m.T) / 2)
    return (vecs * np.maximum(vals, 0.0)) @ vecs.T


def _run_sums(g: np.ndarray, labels: np.ndarray | None):
    """(g summed over runs of equal labels, the index of each run's first row)."""
    if labels is None or not len(g):
        return g, np.arange(len(g))
    starts = np.flatnonzero(np.r_[True, np.diff(labels) != 0])
    return np.add.reduceat(g, starts, axis=0), starts


def sandwich(J: np.ndarray, r: np.ndarray, P: int, blocks, f_scale: float | None = None,
             dof_correction: bool = True, labels: np.ndarray | None = None,
             quantiser: Quantiser | None = None) -> np.ndarray:
    """The P × P covariance of the first P unknowns of a (robust) least-squares fit whose
    other unknowns each act on one block of rows only.

    ``blocks``: [(rows, nuisance columns), ...] covering the rows, independent of each other
    (the windows); within a block the residuals may be correlated (HAC). ``f_scale``: the
    soft-L1 loss's scale, None for plain least squares. ``dof_correction``: scale by n/(n − p)
    for the unknowns fitted (the residuals are that much smaller than the errors).
    ``labels``: per row, rows of one run sharing their error (:func:`long_run_variance`).
    ``quantiser``: the encoder's error model (:class:`Quantiser`); its covariance of the
    scores is exact for white noise and quantisation, whose correlations the HAC cannot see
    (rows far apart in time, in other windows, and a run at rest whose error the fit's start
    value absorbs: its residual is smaller than its error). The meat is then the model's plus
    the positive part of (HAC − what the HAC would read under the model,
    :meth:`Quantiser.expected_hac`), so that a correlation the model does not have (a misfit)
    still widens the intervals, while the kernel estimate's own bias on quantisation errors
    does not (with white noise, a dithered quantiser, that expectation is the model itself:
    the larger of the two in every direction)."""
    psi_w, h = soft_l1_weights(r, f_scale)
    Jt = np.zeros((len(r), P))
    for rows, cols in blocks:
        Jt[rows] = partial_out(J[rows, :P], J[rows][:, cols], h[rows])
    Binv = covariance(Jt * np.sqrt(h)[:, None])
    finite = np.all(np.isfinite(Binv), axis=0)
    out = np.full((P, P), np.inf)
    if not np.any(finite):
        return out
    Bf = Binv[np.ix_(finite, finite)]
    a = Jt[:, finite] * psi_w[:, None]          # each row's weight on its error
    meat = np.zeros((finite.sum(), finite.sum()))
    expect = np.zeros_like(meat)       # the HAC's own reading of the model's errors
    for rows, _ in blocks:
        lab = None if labels is None else labels[rows]
        g = a[rows] * r[rows, None]
        S = bandwidth(_run_sums(g, lab)[0])
        meat += long_run_variance(g, S, lab)
        if quantiser is not None:
            expect += quantiser.expected_hac(a, rows, lab, S)
    if dof_correction:
        n, p = len(r), J.shape[1]
        meat *= n / max(n - p, 1)
    if quantiser is not None:   # the model, widened by what the HAC sees beyond it
        meat = quantiser.meat(a) + _positive_part(meat - expect)
    cov = Bf @ meat @ Bf
    idx = np.flatnonzero(finite)
    out[np.ix_(idx, idx)] = cov
    return out
