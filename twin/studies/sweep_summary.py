"""A sweep's summary.md, from its results.csv: per controller the distribution of each metric
over the runs (median, p95, max) and the failures, the paper's robustness verdict on those
numbers (twin.studies.reproduce) and the figures (twin.outputs.figures)."""

from __future__ import annotations

import math
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twin.outputs.output_set import OutputSet
from twin.core.metrics import UNITS
from twin.studies.sweep_file import Sweep
from twin.studies.sweep_results import iter_rows

SUMMARY = ("summary.md", "figures")   # the sweep's summary: one set, from results.csv
MAIN_METRICS = ("max_abs_error", "rms_error", "max_abs_speed_error", "chattering")
TABLE_METRICS = MAIN_METRICS + ("max_abs_torque",)
MAX_MESSAGES = 100   # distinct failure messages remembered per controller


@dataclass
class Group:
    """The runs of one controller: counts, failure messages, and the columns of its ok runs
    (aligned: index j of every column is the same run; NaN where a value is missing)."""
    runs: int = 0
    failures: int = 0
    statuses: Counter = field(default_factory=Counter)   # of the failed runs
    messages: set = field(default_factory=set)
    more_messages: bool = False
    ok: dict = field(default_factory=dict)     # column -> array('d')

    def column(self, name: str) -> np.ndarray:
        return np.frombuffer(self.ok[name], dtype=float) if name in self.ok else np.zeros(0)

    def finite(self, name: str) -> np.ndarray:
        v = self.column(name)
        return v[np.isfinite(v)]


def _num(s: str) -> float:
    try:
        return float(s) if s != "" else math.nan
    except ValueError:
        return math.nan


def key_unit(key: str) -> str:
    """The unit of a varied key, where the scenario's dataclasses give one (plant.*)."""
    from dataclasses import fields

    from twin.core.params import PlantParams
    sec, _, name = key.partition(".")
    if sec == "plant":
        for f in fields(PlantParams):
            if f.name == name:
                return f.metadata.get("unit", "")
    return ""


def numeric_keys(sw: Sweep) -> list[str]:
    """The varied keys other than the controller that take numbers (the scatter plots' x)."""
    return [k for k in sw.keys if k != "controller.kind" and
            (k in sw.random or (len(set(sw.grid[k])) > 1 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in sw.grid[k])))]


def collect(sw: Sweep, rows) -> dict[str, Group]:
    """The rows (dicts, any order, read once) gathered per controller."""
    key = "controller.kind" if sw.varies_kind else None
    order = [str(k) for k in sw.grid.get("controller.kind", ())] if key else [sw.base_kind]
    groups = {k: Group() for k in order}
    cols = TABLE_METRICS + tuple(numeric_keys(sw))
    for r in rows:
        g = groups.setdefault(r[key] if key else sw.base_kind, Group())
        g.runs += 1
        if r["status"] != "ok":
            g.failures += 1
            g.statuses[r["status"]] += 1
            if len(g.messages) < MAX_MESSAGES:
                g.messages.add(r["error"])
            elif r["error"] not in g.messages:
                g.more_messages = True
            continue
        for c in cols:
            g.ok.setdefault(c, array("d")).append(_num(r[c]))
    return groups


def stats(values: np.ndarray) -> dict:
    if not len(values):
        return {"median": math.nan, "p95": math.nan, "max": math.nan, "min": math.nan, "n": 0}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95)),
            "max": float(np.max(values)), "min": float(np.min(values)), "n": len(values)}


def _g(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.4g}"


def write_summary(sw: Sweep, csv_path: Path, out: Path, wall_time_s: float | None = None,
                  ran: int | None = None, figures: bool = True) -> dict[str, Group]:
    """summary.md and figures/*.png (unless not ``figures``) from results.csv (read once, row
    by row), replacing the folder's old summary and figures as one set; returns the rows
    gathered per controller."""
    with OutputSet(out, SUMMARY) as outputs:
        groups = _summary(sw, csv_path, outputs, wall_time_s, ran, figures)
        outputs.commit()
    return groups


def _summary(sw: Sweep, csv_path: Path, outputs, wall_time_s, ran,
             figures=True) -> dict[str, Group]:
    from twin.outputs.figures import sweep_figures
    from twin.studies.reproduce import robustness_claim
    groups = collect(sw, iter_rows(csv_path))
    n_rows = sum(g.runs for g in groups.values())
    units = {**UNITS, **{k: key_unit(k) for k in sw.keys}}
    figs = sweep_figures(sw.name, {k: {c: g.column(c) for c in g.ok} for k, g in groups.items()},
                         MAIN_METRICS, numeric_keys(sw), units, outputs.path("figures")) \
        if figures else []
    L = [f"# Sweep {sw.name}", ""]
    if sw.description:
        L += [sw.description, ""]
    L += [f"- sweep file: `{sw.source}`; base scenario: `{sw.base_path.name}`",
          f"- {n_rows} runs: {sw.n_points} grid point(s) × {sw.runs} draw(s), seed {sw.seed}"
          + (f"; {ran} run in this invocation in {wall_time_s:.1f} s" if wall_time_s is not None
             and ran is not None else ""),
          "- varied: " + (", ".join(f"`{k}` = {_describe(sw, k)}" for k in sw.keys) or "nothing"),
          f"- statistics over the runs with status ok; errors on t >= settle_time "
          f"({_settle(sw)}); max_abs_error is the largest |θ − x_d| there", ""]
    L += ["## Controller parameters", "", _params_rule(sw), ""]
    for name, g in groups.items():
        kinds = ", ".join(f"{n} {'errors' if s == 'error' else s}"
                          for s, n in sorted(g.statuses.items()))
        L += [f"## {name}", "", f"{g.runs} runs, {g.failures} failures"
              + (f" ({kinds})" if kinds else ""), "",
              "| metric | unit | median | p95 | max | failures |", "|---|---|---|---|---|---|"]
        for m in TABLE_METRICS:
            s = stats(g.finite(m))
            L.append(f"| {m} | {UNITS.get(m, '')} | {_g(s['median'])} | {_g(s['p95'])} | "
                     f"{_g(s['max'])} | {g.failures} |")
        if g.failures:
            msgs = sorted(g.messages)
            more = len(msgs) - 5
            L += ["", "Failures: " + "; ".join(f"`{m}`" for m in msgs[:5])
                  + (f" (and {more}{' or more' if g.more_messages else ''} more kinds)"
                     if more > 0 or g.more_messages else "")]
        L.append("")
    L += robustness_claim({k: {m: stats(g.finite(m)) for m in MAIN_METRICS}
                           for k, g in groups.items()},
                          {k: g.failures for k, g in groups.items()})
    L += ["## Figures", ""] + ([] if figures else ["Not drawn (`--no-figures`).", ""])
    for title, rel in figs:
        L += [f"### {title}", "", f"![{title}]({rel})", ""]
    outputs.write("summary.md", "\n".join(L).rstrip() + "\n")
    return groups


def _settle(sw: Sweep) -> str:
    if "metrics.settle_time" in sw.keys:
        return "as varied"
    return f"{sw.base_raw.get('metrics', {}).get('settle_time', 0.0):g} s"


def _describe(sw: Sweep, k: str) -> str:
    u = key_unit(k)
    u = f" {u}" if u and u != "-" else ""
    if k in sw.random:
        d = sw.random[k]
        return (f"uniform({d.a:g}, {d.b:g}){u}" if d.kind == "uniform"
                else f"normal(mean {d.a:g}, std {d.b:g}){u}")
    return "[" + ", ".join(str(v) for v in sw.grid[k]) + "]" + u


def _params_rule(sw: Sweep) -> str:
    if sw.varies_kind:
        txt = ("`controller.kind` is varied, so the base scenario's `[controller]` parameters "
               "(written for its own kind) are dropped: each kind runs with its paper defaults, "
               "overridden by the sweep's `[controller_params.<kind>]` table and then by any "
               "`controller.*` key of `[vary]`.")
    else:
        txt = "The base scenario's `[controller]` parameters are used as written."
    for kind, p in sw.controller_params.items():
        txt += f" `{kind}`: " + ", ".join(f"{k} = {v}" for k, v in p.items()) + "."
    return txt
