"""Random draws of scenario values: the distributions of a sweep's random ``[vary]`` keys.

A random key is ``{dist = "uniform", low, high}`` or ``{dist = "normal", mean, std}``. Draw i
of a key comes from ``numpy.random.default_rng([seed, i, crc32(key)])``: it depends on nothing
but (seed, i) and the key's name. The sweep study (twin.studies.sweep_file) and the
Gymnasium environment's plant sampler (twin.faces.gym) both draw through here.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from twin.errors import ScenarioError

DISTS = {"uniform": ("low", "high"), "normal": ("mean", "std")}


@dataclass(frozen=True)
class Dist:
    """A random [vary] key: uniform(low, high) or normal(mean, std)."""
    kind: str
    a: float
    b: float

    def draw(self, seed: int, i: int, key: str) -> float:
        rng = np.random.default_rng([seed, i, zlib.crc32(key.encode("utf-8"))])
        if self.kind == "uniform":
            return float(rng.uniform(self.a, self.b))
        return float(rng.normal(self.a, self.b))


def parse_seed(raw: dict, src: str) -> int:
    """The ``seed`` of a sweep's content (default 0): an integer >= 0, else ScenarioError."""
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError("seed", f"expected an integer >= 0, got {seed!r}", src)
    return seed


def parse_dist(spec: dict, where: str, src: str) -> Dist:
    """The :class:`Dist` of a random key's table ``spec`` (at ``where`` in ``src``), checked:
    a ScenarioError names the place and what was wrong."""
    def bad(w, why):
        return ScenarioError(w, why, src)

    kind = spec.get("dist")
    if kind is None:
        raise bad(where, "a random key needs dist = \"uniform\" (low, high) or \"normal\" "
                  "(mean, std)")
    if kind not in DISTS:
        raise bad(f"{where}.dist", f"unknown distribution {kind!r} (known: {', '.join(DISTS)})")
    names = DISTS[kind]
    for k in spec:
        if k != "dist" and k not in names:
            raise bad(f"{where}.{k}", f"unknown key for dist = {kind!r} (allowed: dist, "
                      f"{', '.join(names)})")
    vals = []
    for k in names:
        if k not in spec:
            raise bad(f"{where}.{k}", f"required for dist = {kind!r}")
        v = spec[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise bad(f"{where}.{k}", f"expected a finite number, got {v!r}")
        vals.append(float(v))
    a, b = vals
    if kind == "uniform" and a > b:
        raise bad(where, f"low > high ({a:g} > {b:g})")
    if kind == "normal" and b < 0:
        raise bad(f"{where}.std", f"must be >= 0, got {b:g}")
    return Dist(kind, a, b)
