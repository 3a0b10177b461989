"""The fuzzy rule base of the paper's FSMC, kept apart from the adaptive weights.

Two inputs x = (θ, θ̇), seven Gaussian sets each (NB … PB), 49 rules, product inference,
singleton fuzzifier, centre-average defuzzifier (the paper's eqs. 12–14):

    ξ_l(x) = μ_1,i(x1)·μ_2,j(x2) / Σ_l' μ_1,i'(x1)·μ_2,j'(x2),   l = 7·i + j

with μ(x) = exp(−((x − c)/σ)²). Because the rule set is the full grid, the denominator
factors, Σ_l = (Σ_i μ_1,i)(Σ_j μ_2,j), so ξ = outer(w1, w2).ravel() with w_k = μ_k/Σ μ_k: two
7-vectors instead of 49 products. Each w_k is normalised in log space (the largest exponent
is subtracted before exponentiating), so the largest membership is exp(0) = 1 and the sum is
>= 1: ξ never becomes 0/0, not even at |θ̇| = 1e3 rad/s, far outside the sets' centres.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

# The paper's sets, shared by θ (rad) and θ̇ (rad/s): NB NM NS ZO PS PM PB
PAPER_CENTRES = (-math.pi / 4, -math.pi / 6, -math.pi / 12, 0.0, math.pi / 12, math.pi / 6,
                 math.pi / 4)
PAPER_SIGMA = math.pi / 24


class FuzzyBasis:
    """Fuzzy basis functions ξ(x1, x2) of a full grid of Gaussian rules (no adaptive state).

    `centres` is one sequence per input (or one sequence shared by both), `sigma` the common
    width. ``basis(x1, x2)`` returns ξ as a new (n1·n2,) array, rule l = n2·i + j pairing set i
    of x1 with set j of x2; ``basis.factors(x1, x2)`` returns the normalised per-input vectors
    (w1, w2) as lists, ξ = outer(w1, w2).ravel(); ``basis.memberships(x1, x2)`` is the same
    unnormalised, for hot loops that keep their own buffers.
    """

    def __init__(self, centres: Sequence[float] | Sequence[Sequence[float]] = PAPER_CENTRES,
                 sigma: float = PAPER_SIGMA):
        if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma: must be a finite number > 0, got {sigma!r}")
        first = centres[0]
        per_input = (centres, centres) if isinstance(first, (int, float)) else tuple(centres)
        if len(per_input) != 2:
            raise ValueError(f"centres: need one sequence per input (2), got {len(per_input)}")
        self.centres = tuple(tuple(float(c) for c in cs) for cs in per_input)
        for cs in self.centres:
            if not cs or not all(math.isfinite(c) for c in cs):
                raise ValueError(f"centres: must be non-empty and finite, got {cs!r}")
        self.sigma = float(sigma)
        self.shape = (len(self.centres[0]), len(self.centres[1]))
        self.size = self.shape[0] * self.shape[1]
        # centres in units of σ, so that the exponent is −(x/σ − c/σ)²
        self._inv_sigma = 1.0 / self.sigma
        self._cs1 = tuple(c / self.sigma for c in self.centres[0])
        self._cs2 = tuple(c / self.sigma for c in self.centres[1])
        if self.shape == (7, 7):   # the paper's grid: the same arithmetic, unrolled
            self.memberships = _unrolled_7x7(self._inv_sigma, self._cs1, self._cs2)

    @property
    def scaled_centres(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Each input's centres in units of σ (c/σ), and ``inv_sigma`` = 1/σ: the exponent of
        set i is −(x·inv_sigma − c_i/σ)² (what a compiled law needs)."""
        return self._cs1, self._cs2

    @property
    def inv_sigma(self) -> float:
        return self._inv_sigma

    @classmethod
    def paper(cls) -> "FuzzyBasis":
        """The paper's 7 × 7 sets: centres ±π/4, ±π/6, ±π/12, 0 and σ = π/24 for both inputs."""
        return cls(PAPER_CENTRES, PAPER_SIGMA)

    def factors(self, x1: float, x2: float) -> tuple[list[float], list[float]]:
        """Normalised memberships (w1, w2) of each input; each sums to 1."""
        mu, _ = self.memberships(x1, x2)
        n1 = self.shape[0]
        w1, w2 = mu[:n1], mu[n1:]
        k1, k2 = 1.0 / sum(w1), 1.0 / sum(w2)
        return [w * k1 for w in w1], [w * k2 for w in w2]

    def memberships(self, x1: float, x2: float) -> tuple[list[float], float]:
        """The hot path: (mu, scale) with mu = [μ_1 of x1 …, μ_2 of x2 …] (n1 + n2 plain
        floats, a list or a tuple), each input's memberships divided by its largest one (so
        its largest is exactly 1), and ξ = scale·outer(mu[:n1], mu[n1:]).ravel(),
        0 < scale <= 1. For the paper's 7 × 7 grid an unrolled version with the same bits
        replaces this method on the instance (`_unrolled_7x7`)."""
        # plain floats: for 7 sets this is several times faster than numpy calls
        exp = math.exp
        z = x1 * self._inv_sigma
        a = [(z - c) * (z - c) for c in self._cs1]   # −exponents of x1
        z = x2 * self._inv_sigma
        b = [(z - c) * (z - c) for c in self._cs2]   # −exponents of x2
        a0 = min(a)                                   # log-space shift: max μ becomes exp(0)
        b0 = min(b)
        mu = [exp(a0 - ai) for ai in a]
        s1 = _sum_left_to_right(mu)                   # >= 1: no 0/0
        mu2 = [exp(b0 - bi) for bi in b]
        scale = 1.0 / (s1 * _sum_left_to_right(mu2))
        mu += mu2
        return mu, scale

    def __call__(self, x1: float, x2: float) -> np.ndarray:
        """ξ(x1, x2), shape (size,), elements in [0, 1] summing to 1."""
        w1, w2 = self.factors(x1, x2)
        return np.outer(w1, w2).ravel()

    def naive(self, x1: float, x2: float) -> np.ndarray:
        """The textbook formula rule by rule (for tests): underflows to 0/0 far from the
        centres, where it returns NaN."""
        mu1 = [math.exp(-((x1 - c) / self.sigma) ** 2) for c in self.centres[0]]
        mu2 = [math.exp(-((x2 - c) / self.sigma) ** 2) for c in self.centres[1]]
        prod = np.array([a * b for a in mu1 for b in mu2])
        total = prod.sum()
        with np.errstate(invalid="ignore", divide="ignore"):
            return prod / total


def _sum_left_to_right(xs) -> float:
    """Σ xs in plain left-to-right double additions (sum() of floats compensates its rounding
    from Python 3.12 on; this keeps the bits the same on every version and equal to the
    unrolled sums below)."""
    total = 0.0
    for x in xs:
        total += x
    return total


def _unrolled_7x7(inv_sigma: float, cs1: Sequence[float], cs2: Sequence[float]):
    """FuzzyBasis.memberships for 7 × 7 sets with the loops unrolled: the same operations in
    the same order (so the same bits) without building intermediate lists; about 2× faster."""
    a0, a1, a2, a3, a4, a5, a6 = cs1
    b0, b1, b2, b3, b4, b5, b6 = cs2
    exp = math.exp

    def memberships(x1: float, x2: float) -> tuple[tuple[float, ...], float]:
        z = x1 * inv_sigma
        d0 = z - a0; d1 = z - a1; d2 = z - a2; d3 = z - a3; d4 = z - a4; d5 = z - a5; d6 = z - a6  # noqa: E702
        d0 *= d0; d1 *= d1; d2 *= d2; d3 *= d3; d4 *= d4; d5 *= d5; d6 *= d6  # noqa: E702
        m = min(d0, d1, d2, d3, d4, d5, d6)
        m0 = exp(m - d0); m1 = exp(m - d1); m2 = exp(m - d2); m3 = exp(m - d3)  # noqa: E702
        m4 = exp(m - d4); m5 = exp(m - d5); m6 = exp(m - d6)  # noqa: E702
        z = x2 * inv_sigma
        e0 = z - b0; e1 = z - b1; e2 = z - b2; e3 = z - b3; e4 = z - b4; e5 = z - b5; e6 = z - b6  # noqa: E702
        e0 *= e0; e1 *= e1; e2 *= e2; e3 *= e3; e4 *= e4; e5 *= e5; e6 *= e6  # noqa: E702
        m = min(e0, e1, e2, e3, e4, e5, e6)
        n0 = exp(m - e0); n1 = exp(m - e1); n2 = exp(m - e2); n3 = exp(m - e3)  # noqa: E702
        n4 = exp(m - e4); n5 = exp(m - e5); n6 = exp(m - e6)  # noqa: E702
        # Σ left to right, as _sum_left_to_right adds them
        scale = 1.0 / ((m0 + m1 + m2 + m3 + m4 + m5 + m6) * (n0 + n1 + n2 + n3 + n4 + n5 + n6))
        return (m0, m1, m2, m3, m4, m5, m6, n0, n1, n2, n3, n4, n5, n6), scale

    return memberships
