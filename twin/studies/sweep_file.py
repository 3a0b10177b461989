"""The sweep file: read and checked once, then the [vary] values of any run computed on demand.

A sweep file (docs/sweeps.md) names a base scenario and a ``[vary]`` table. List-valued keys
span a grid (their cartesian product, in file order, the first key varying slowest); each grid
point is run ``runs`` times, and run ``r`` is point ``r // runs`` with draw ``i = r % runs`` of
the random keys (``{dist = "uniform", low, high}`` or ``{dist = "normal", mean, std}``). Draw i
of a key comes from ``numpy.random.default_rng([seed, i, crc32(key)])``: it depends on nothing
but (seed, i) and the key's name, so the results are the same for any number of workers or
any order of completion, every grid point sees the same draws (paired comparisons), and adding
a random key leaves the others' draws as they were. Grid points and draws are computed from
the run number when asked for, so a sweep of 10⁸ runs costs no more memory than one of ten.

Controller parameters: when ``controller.kind`` is varied, the base's ``[controller]``
parameters (written for the base's kind) are dropped and every kind runs with its paper
defaults, then the sweep's ``[controller_params.<kind>]`` table, then any ``controller.*`` keys
of ``[vary]``. When the kind is not varied the base's parameters are kept.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from twin.errors import ScenarioError
from twin.core.sampler import parse_dist, parse_seed
from twin.core.scenario import NAME_RE, SECTIONS, apply_override, from_dict, read_toml

SWEEP_KEYS = ("name", "description", "base", "runs", "seed", "vary", "controller_params")
TABLE_SECTIONS = tuple(s for s in SECTIONS if s not in ("name", "description"))
FORMAT = 1   # of sweep.json; part of the hash


@dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    source: str                 # the sweep file
    base_path: Path
    base_raw: dict              # the base scenario as parsed
    runs: int                   # draws per grid point
    seed: int
    keys: tuple[str, ...]       # [vary] keys in file order (the results.csv columns)
    grid: dict = field(default_factory=dict)        # key -> tuple of values
    random: dict = field(default_factory=dict)      # key -> Dist
    controller_params: dict = field(default_factory=dict)   # kind -> {param: value}
    digest: str = ""

    @property
    def grid_keys(self) -> tuple[str, ...]:
        return tuple(k for k in self.keys if k in self.grid)

    @property
    def n_points(self) -> int:
        return math.prod(len(self.grid[k]) for k in self.grid_keys)

    @property
    def n_runs(self) -> int:
        return self.n_points * self.runs

    def point(self, p: int) -> dict:
        """Grid point ``p`` (mixed radix, the first key varying slowest, as itertools.product)."""
        out = {}
        for k in reversed(self.grid_keys):
            p, j = divmod(p, len(self.grid[k]))
            out[k] = self.grid[k][j]
        return {k: out[k] for k in self.grid_keys}

    @property
    def varies_kind(self) -> bool:
        return "controller.kind" in self.keys

    @property
    def base_kind(self) -> str:
        return self.base_raw.get("controller", {}).get("kind", "open_loop")

    def draws(self, i: int) -> dict:
        """Draw i of every random key: a function of (seed, i) only."""
        return {k: d.draw(self.seed, i, k) for k, d in self.random.items()}

    def values(self, run: int) -> dict:
        """The [vary] values of run ``run``, in file order."""
        if not 0 <= run < self.n_runs:
            raise IndexError(f"run {run} outside 0..{self.n_runs - 1}")
        got = {**self.point(run // self.runs), **self.draws(run % self.runs)}
        return {k: got[k] for k in self.keys}

    def kind_of(self, values: dict) -> str:
        return values.get("controller.kind", self.base_kind) if self.varies_kind else self.base_kind

    def scenario_raw(self, values: dict) -> dict:
        """The base scenario with the controller rule and ``values`` applied (not validated)."""
        raw = copy.deepcopy(self.base_raw)
        kind = self.kind_of(values)
        ctrl = raw.get("controller", {})
        if self.varies_kind and isinstance(ctrl, dict):
            # the base's parameters belong to the base's kind: each kind starts from its defaults
            raw["controller"] = {k: v for k, v in ctrl.items() if k == "nominal"}
        if isinstance(kind, str) and kind in self.controller_params:
            raw.setdefault("controller", {}).update(copy.deepcopy(self.controller_params[kind]))
        for k, v in values.items():
            apply_override(raw, k, v)
        return raw


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file; ScenarioError (naming the file) on any bad input."""
    src = str(path)
    raw = read_toml(path)

    def bad(where, why):
        return ScenarioError(where, why, src)

    name, desc, runs = _header(raw, bad)
    seed = parse_seed(raw, src)
    base_path, base_raw, base = _base(raw, src, bad)
    grid, random = _vary(raw.get("vary", {}), src, bad)
    cp = _controller_params(raw.get("controller_params", {}), grid, base, bad)
    resolved = {"format": FORMAT, "sweep": raw, "base": base_raw}
    digest = hashlib.sha256(json.dumps(resolved, sort_keys=True, default=str).encode()).hexdigest()
    sw = Sweep(name, desc, src, base_path, base_raw, runs, seed, tuple(raw.get("vary", {})),
               grid, random, cp, digest)
    _check_runs(sw, bad)
    return sw


def _header(raw: dict, bad) -> tuple[str, str, int]:
    """The sweep's known keys, name, description and runs."""
    for k in raw:
        if k not in SWEEP_KEYS:
            raise bad(k, f"unknown key (allowed: {', '.join(SWEEP_KEYS)})")
    if "name" not in raw:
        raise bad("name", "required key missing")
    name = raw["name"]
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise bad("name", f"must be a string matching [A-Za-z0-9_-]+, got {name!r}")
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        raise bad("description", f"expected a string, got {desc!r}")
    runs = raw.get("runs", 1)
    if isinstance(runs, bool) or not isinstance(runs, int):
        raise bad("runs", f"expected an integer, got {runs!r}")
    if runs < 1:
        raise bad("runs", f"must be >= 1, got {runs}")
    return name, desc, runs


def _base(raw: dict, src: str, bad):
    """The base scenario: its path, its content as parsed and as validated."""
    if "base" not in raw:
        raise bad("base", "required key missing (the base scenario file, relative to this file)")
    if not isinstance(raw["base"], str):
        raise bad("base", f"expected a file name, got {raw['base']!r}")
    base_path = (Path(src).parent / raw["base"]).resolve()
    if not base_path.is_file():
        raise bad("base", f"{raw['base']!r}: no such file ({base_path})")
    base_raw = read_toml(base_path)
    base = from_dict(copy.deepcopy(base_raw), str(base_path))   # a bad base names the base file
    return base_path, base_raw, base


def _vary(vary, src: str, bad) -> tuple[dict, dict]:
    """The [vary] table: grid keys (key -> tuple of values) and random keys (key -> Dist)."""
    if not isinstance(vary, dict):
        raise bad("vary", "expected a table of \"section.key\" = list or {dist = ...}")
    grid, random = {}, {}
    for key, spec in vary.items():
        w = f'vary."{key}"'
        parts = key.split(".")
        if len(parts) != 2 or not all(parts):
            raise bad(w, "expected \"section.key\" of the base scenario")
        if parts[0] not in TABLE_SECTIONS:
            raise bad(w, f"unknown section {parts[0]!r} (known: {', '.join(TABLE_SECTIONS)})")
        if isinstance(spec, list):
            if not spec:
                raise bad(w, "empty list: a grid key needs at least one value")
            grid[key] = tuple(spec)
        elif isinstance(spec, dict):
            random[key] = parse_dist(spec, w, src)
        else:
            raise bad(w, f"expected a list (grid) or {{dist = \"uniform\" | \"normal\", ...}}, "
                      f"got {spec!r}")
    return grid, random


def _controller_params(cp, grid: dict, base, bad) -> dict:
    """The [controller_params.<kind>] tables, each of a kind the sweep runs."""
    if not isinstance(cp, dict):
        raise bad("controller_params", "expected tables [controller_params.<kind>]")
    import controllers
    run_kinds = set(grid.get("controller.kind", ())) if "controller.kind" in grid else \
        {base.controller.kind}
    for kind, params in cp.items():
        w = f"controller_params.{kind}"
        if kind not in controllers.KINDS:
            raise bad(w, f"unknown controller kind (known: {', '.join(controllers.KINDS)})")
        if kind not in run_kinds:
            raise bad(w, f"this sweep runs no {kind!r} controller "
                      f"(it runs {', '.join(sorted(map(str, run_kinds)))})")
        if not isinstance(params, dict):
            raise bad(w, "expected a table of parameters")
    return {k: dict(v) for k, v in cp.items()}


def _check_runs(sw: Sweep, bad) -> None:
    """Apply draw 0 at every grid point to the base and validate (from_dict), and build each
    distinct controller once (prepare): a wrong key or value is bad input before anything runs.
    Later draws that fall out of a parameter's range are error rows, not bad input."""
    from twin.core.runner import prepare
    seen = set()
    for p in range(sw.n_points):
        values = sw.values(p * sw.runs)
        try:
            sc = from_dict(sw.scenario_raw(values))
            ckey = json.dumps([sc.controller.kind, sc.controller.params, sc.controller.nominal],
                              sort_keys=True, default=str)
            if ckey not in seen:
                seen.add(ckey)
                prepare(sc)
        except ScenarioError as e:
            raise bad(_blame(sw, e.where, values), e.why) from None
        except Exception as e:  # the model cannot be built from these values: still bad input
            shown = ", ".join(f"{k} = {v!r}" for k, v in values.items())
            raise bad(f"run {p * sw.runs} ({shown})", f"{type(e).__name__}: {e}") from None


def _blame(sw: Sweep, where: str, values: dict) -> str:
    """The place in the sweep file behind an error at scenario key ``where``."""
    for k in sw.keys:
        if where == k or where.startswith(k + "[") or where.startswith(k + "."):
            return f'vary."{k}"'
    kind = sw.kind_of(values)
    sec, _, key = where.partition(".")
    if sec == "controller" and key in sw.controller_params.get(kind, {}):
        return f"controller_params.{kind}.{key}"
    return where
