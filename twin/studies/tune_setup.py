"""What ``a-axis tune`` searches, checked before anything runs (``setup``: the scenario, the
parameters and their ranges, the objective, --robust's perturbed plants, the study's
identity), and a trial's score from the metrics of its runs (``score``, ``weighted``).
The search itself is twin/studies/tune.py."""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field

import numpy as np

from twin import checks
from twin.errors import ScenarioError
from twin.core.scenario import apply_override, from_dict, parse_value, read_toml

OBJECTIVES = ("pareto", "weighted")
FORMAT = 1            # of the study's identity (part of its hash)
CHATTER_FLOOR = 1e-9  # Nm/s: a constant torque has chattering 0, whose log10 is -inf


# -- what to search -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Range:
    """The search range of one parameter (its unit is the parameter's)."""
    name: str
    low: float
    high: float
    log: bool
    source: str          # "declared", "derived" (decades around the default) or "--range"

    def text(self) -> str:
        return f"{self.low:g} to {self.high:g}" + (" (log)" if self.log else " (linear)")


@dataclass
class Setup:
    """Everything a search needs, checked before anything runs or is written."""
    source: str                        # the scenario file
    raw: dict                          # the scenario as parsed, --set applied
    name: str                          # the scenario's name
    kind: str                          # the controller kind
    ranges: tuple[Range, ...]
    baseline: dict                     # the scenario's own values of the tuned parameters
    docs: dict                         # parameter name -> its declaration's doc (with unit)
    objective: str = "pareto"
    weight: float = 0.1
    seed: int = 0
    trials: int = 60
    robust: str | None = None          # the sweep file
    plants: tuple[dict, ...] = ()      # with --robust: the [vary] values of each plant
    robust_keys: tuple[str, ...] = ()
    max_chattering: float | None = None
    digest: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def params(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.ranges)

    @property
    def n_runs(self) -> int:
        """Runs per trial."""
        return len(self.plants) or 1


def parse_range(text: str, source: str) -> tuple[str, float, float, bool]:
    """``NAME=lo:hi[:log|:lin]`` -> (name, lo, hi, log); ScenarioError on bad input."""
    def bad(why):
        return ScenarioError("--range", f"{text!r}: {why} (expected NAME=lo:hi[:log])", source)
    name, eq, spec = text.partition("=")
    name = name.strip()
    if not eq or not name:
        raise bad("no NAME=")
    parts = [p.strip() for p in spec.split(":")]
    if len(parts) not in (2, 3):
        raise bad("expected two bounds")
    scale = parts[2] if len(parts) == 3 else None
    if scale not in (None, "log", "lin"):
        raise bad(f"unknown scale {scale!r} (log or lin)")
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise bad("the bounds must be numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise bad("the bounds must be finite")
    if not lo < hi:
        raise bad(f"low must be < high, got {lo:g} >= {hi:g}")
    log = scale == "log"
    if log and lo <= 0:
        raise bad(f"a log range needs low > 0, got {lo:g}")
    return name, lo, hi, log


def _declarations(raw: dict, source: str):
    """The controller's parameter declarations (controllers.base.Param) and the built
    controller's parameters, from the scenario as the runner builds it."""
    from twin.core.runner import prepare
    prep = prepare(from_dict(copy.deepcopy(raw), source))
    decl = getattr(prep.controller, "PARAMS", None)
    if not decl:
        raise ScenarioError("--params", f"controller {prep.scenario.controller.kind!r} declares "
                            "no parameters to tune", source)
    return prep.scenario, {p.name: p for p in decl}, prep.controller_params


def _ranges(names, decl, ranges, src) -> list[Range]:
    """The search range of each tuned parameter: --range, else its declaration's."""
    from controllers.base import search_range

    def bad(where, why):
        return ScenarioError(where, why, src)

    given = {}
    for text in ranges:
        n, lo, hi, log = parse_range(text, src)
        if n not in names:
            raise bad("--range", f"{n!r} is not among --params ({', '.join(names)})")
        if n in given:
            raise bad("--range", f"{n!r} is given twice")
        given[n] = (lo, hi, log)
    out = []
    for n in names:
        p = decl[n]
        if n in given:
            lo, hi, log = given[n]
            how = "--range"
        else:
            r = search_range(p)
            if r is None:
                raise bad("--params", f"{n!r} has no default search range (its declaration "
                          f"allows any sign or defaults to 0): give --range {n}=lo:hi")
            lo, hi, log = r
            how = "declared" if p.search is not None else "derived"
        for v in (lo, hi):
            why = p.check(v) if p.check is not None else None
            if why:
                raise bad("--range" if how == "--range" else "--params",
                          f"{n}: the bound {v:g} is not allowed ({why})")
        out.append(Range(n, lo, hi, log, how))
    return out


def setup(path: str, params: str, *, sets=(), ranges=(), robust=None, draws=None,
          objective="pareto", weight=0.1, seed=0, trials=60, max_chattering=None) -> Setup:
    """Check a tune command's input; ScenarioError (one line, exit 2) on anything wrong."""
    src = str(path)
    raw = read_toml(path)
    for item in sets:
        k, eq, v = item.partition("=")
        if not eq or not k.strip():
            raise ScenarioError("--set", f"expected SECTION.KEY=VALUE, got {item!r}", src)
        try:
            apply_override(raw, k.strip(), parse_value(v.strip()))
        except ScenarioError as e:
            raise e.in_file(src) from None
    sc, decl, built = _declarations(raw, src)

    def bad(where, why):
        return ScenarioError(where, why, src)

    if objective not in OBJECTIVES:
        raise bad("--objective", f"unknown objective {objective!r} "
                  f"(known: {', '.join(OBJECTIVES)})")
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise bad("--trials", f"must be an integer >= 1, got {trials!r}")
    checks.seed(seed, "--seed", src)
    # every trial would fail: a search needs runs that end
    checks.duration(sc.sim.duration, "sim.duration", src)
    if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight >= 0):
        raise bad("--weight", f"must be a finite number >= 0, got {weight!r}")
    if max_chattering is not None and not (math.isfinite(max_chattering) and max_chattering > 0):
        raise bad("--max-chattering", f"must be a finite number > 0 Nm/s, got {max_chattering!r}")

    names = [n.strip() for n in str(params).split(",")]
    if not params or not all(names):
        raise bad("--params", f"expected NAME[,NAME...], got {params!r}")
    if len(set(names)) != len(names):
        raise bad("--params", f"a parameter is named twice in {params!r}")
    known = ", ".join(sorted(decl))
    for n in names:
        if n not in decl:
            raise bad("--params", f"{n!r} is not a parameter of controller "
                      f"{sc.controller.kind!r} (known: {known})")
        if decl[n].kind != "float":
            raise bad("--params", f"{n!r} is a {decl[n].kind} parameter; only numbers are tuned")
    out = _ranges(names, decl, ranges, src)
    su = Setup(src, raw, sc.name, sc.controller.kind, tuple(out),
               {n: float(built[n]) for n in names}, {n: decl[n].doc for n in names},
               objective, float(weight), seed, trials, max_chattering=max_chattering)
    if robust is not None:
        _robust_plants(su, robust, draws)
    elif draws is not None:
        raise bad("--draws", "only with --robust (the sweep's draws)")
    su.digest = _digest(su)
    return su


def _robust_plants(su: Setup, path: str, draws: int | None) -> None:
    """The sweep's perturbed plants: its grid points (but controller keys) times its first
    ``draws`` draws (all of them by default), each checked on the scenario."""
    from twin.studies.sweep_file import load_sweep
    sw = load_sweep(path)
    if draws is not None and (isinstance(draws, bool) or not isinstance(draws, int) or draws < 1):
        raise ScenarioError("--draws", f"must be an integer >= 1, got {draws!r}", su.source)
    keys = tuple(k for k in sw.keys if not k.startswith("controller."))
    if not keys:
        raise ScenarioError("--robust", f"{path}: the sweep varies only the controller: "
                            "no perturbed plants", su.source)
    grid = [k for k in keys if k in sw.grid]
    n = min(draws or sw.runs, sw.runs)
    plants = []
    for combo in itertools.product(*(sw.grid[k] for k in grid)):
        point = dict(zip(grid, combo))
        for i in range(n):
            d = sw.draws(i)
            plants.append({k: point[k] if k in point else d[k] for k in keys})
    for j, values in enumerate(plants[:1] + plants[-1:]):   # a wrong key is bad input now
        try:
            from_dict(plant_raw(su.raw, su.baseline, values), su.source)
        except ScenarioError as e:
            raise ScenarioError("--robust", f"{path}: {e.where}: {e.why}", su.source) from None
    su.robust, su.plants, su.robust_keys = str(path), tuple(plants), keys
    su.extra["sweep_digest"] = sw.digest
    su.extra["sweep_runs"] = sw.runs


def plant_raw(raw: dict, params: dict, values: dict | None = None) -> dict:
    """The scenario with the controller parameters ``params`` and the [vary] ``values``."""
    out = copy.deepcopy(raw)
    for k, v in params.items():
        apply_override(out, f"controller.{k}", float(v))
    for k, v in (values or {}).items():
        apply_override(out, k, v)
    return out


def _digest(su: Setup) -> str:
    ident = {"format": FORMAT, "scenario": su.raw, "ranges": [r.__dict__ for r in su.ranges],
             "objective": su.objective, "weight": su.weight if su.objective == "weighted" else None,
             "seed": su.seed, "robust": su.extra.get("sweep_digest"), "plants": su.plants}
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()


# -- one trial's score --------------------------------------------------------------------------
def score(mets: list[dict], robust: bool) -> dict:
    """A trial's numbers from the metrics of its runs (one, or one per perturbed plant).

    ``error``: max |e| (rad), with ``robust`` the p95 over the runs (numpy's linear
    interpolation, as the sweep summaries); ``chattering`` (Nm/s): the run's, or the median.
    A run that failed, diverged or has no error window makes the trial fail (``status``).
    """
    bad = [m for m in mets if m.get("status") != "ok" or m.get("max_abs_error") is None
           or m.get("chattering") is None]
    if bad:
        m = bad[0]
        return {"status": m.get("status") if m.get("status") != "ok" else "error",
                "error_text": str(m.get("error") or m.get("message") or "no error window"),
                "n_failed": len(bad), "n_runs": len(mets)}
    e = np.array([m["max_abs_error"] for m in mets], dtype=float)
    c = np.array([m["chattering"] for m in mets], dtype=float)
    out = {"status": "ok", "n_runs": len(mets), "n_failed": 0,
           "error": float(np.percentile(e, 95)) if robust else float(e[0]),
           "chattering": float(np.median(c)) if robust else float(c[0])}
    if robust:
        out["median_error"] = float(np.median(e))
        out["worst_error"] = float(np.max(e))
    return out


def weighted(err: float, chat: float, weight: float) -> float:
    """The weighted objective: log10(error / 1 rad) + weight * log10(chattering / 1 Nm/s)."""
    return math.log10(err) + weight * math.log10(max(chat, CHATTER_FLOOR))


