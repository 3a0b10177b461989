"""The outputs of ``a-axis tune`` from its optuna study: the best trial picked, best.toml (a
``[controller]`` table), trials.csv, pareto.png and report.md, each written atomically."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from twin.core.scenario import to_toml

OUTPUTS = ("best.toml", "trials.csv", "pareto.png", "report.md")


def is_evaluated(t) -> bool:
    """Whether trial ``t`` was told after all its runs came back: complete with a score, or
    failed by a run. (Interrupted trials fail without a status, or with "ok" if cut between
    their numbers and the telling: they are evaluated again.)"""
    st = t.user_attrs.get("status")
    return (st == "ok" and t.state.name == "COMPLETE") or \
        (st is not None and st != "ok" and t.state.name == "FAIL")


def evaluated(study) -> list:
    """The evaluated trials, in trial order."""
    return [t for t in study.get_trials(deepcopy=False) if is_evaluated(t)]


def _ok(study) -> list:
    """The trials whose runs all finished with a score, in trial order."""
    return [t for t in evaluated(study) if t.user_attrs["status"] == "ok"]


def pareto(trials: list) -> list:
    """The trials no other trial beats in both error and chattering (ties kept), by error."""
    pts = [(t.user_attrs["error"], t.user_attrs["chattering"], t) for t in trials]
    front = [t for e, c, t in pts
             if not any(e2 <= e and c2 <= c and (e2 < e or c2 < c) for e2, c2, _ in pts)]
    return sorted(front, key=lambda t: (t.user_attrs["error"], t.number))


def pick(study, su):
    """The best trial (None if no trial is ok): the lowest weighted objective, or on a Pareto
    search the lowest error; with --max-chattering among the trials within it (all trials if
    none is). Ties go to the earlier trial."""
    trials = _ok(study)
    if not trials:
        return None
    pool = trials
    if su.max_chattering is not None:
        pool = [t for t in trials if t.user_attrs["chattering"] <= su.max_chattering] or trials
    if su.objective == "weighted":
        return min(pool, key=lambda t: (t.values[0], t.number))
    return min(pool, key=lambda t: (t.user_attrs["error"], t.number))


def best_toml(su, best) -> str:
    """The scenario's ``[controller]`` table with the best trial's parameters."""
    ctrl = dict(su.raw.get("controller", {}))
    ctrl.setdefault("kind", su.kind)
    for r in su.ranges:
        ctrl[r.name] = float(best.params[r.name])
    a = best.user_attrs
    what = "p95 over the perturbed plants of max |e|" if su.plants else "max |e|"
    head = (f"# a-axis tune: trial {best.number} of {su.name} ({su.source}), objective "
            f"{su.objective}\n# {what} = {a['error']:.4g} rad, chattering = "
            f"{a['chattering']:.4g} Nm/s (on t >= settle_time)\n")
    return head + to_toml({"controller": ctrl}).lstrip("\n")


def trials_csv(su, study) -> str:
    front = {t.number for t in pareto(_ok(study))}
    cols = ["trial", "state", "status", *su.params, "error", "chattering"]
    if su.objective == "weighted":
        cols.append("objective")
    if su.plants:
        cols += ["median_error", "worst_error", "n_runs", "n_failed"]
    cols += ["pareto", "message"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for t in evaluated(study):        # not the interrupted: they are evaluated again
        a = t.user_attrs
        row = {"trial": t.number, "state": t.state.name, "status": a["status"],
               **{n: t.params.get(n) for n in su.params},
               "error": a.get("error"), "chattering": a.get("chattering"),
               "objective": t.values[0] if t.values and su.objective == "weighted" else None,
               "median_error": a.get("median_error"), "worst_error": a.get("worst_error"),
               "n_runs": a.get("n_runs"), "n_failed": a.get("n_failed"),
               "pareto": "true" if t.number in front else "false",
               "message": " ".join(str(a.get("error_text", "")).split())}
        w.writerow(["" if row[c] is None else (repr(row[c]) if isinstance(row[c], float)
                                               else row[c]) for c in cols])
    return buf.getvalue()


def _labels(su, md: bool = False) -> tuple[str, str]:
    """Axis labels (error, chattering); ``md``: with the bars escaped for a Markdown table."""
    e = "max \\|e\\|" if md else "max |e|"
    if su.plants:
        return (f"p95 of {e} over {len(su.plants)} perturbed plants (rad)",
                "median chattering (Nm/s)")
    return f"{e} on t ≥ settle_time (rad)", "chattering (Nm/s)"


def _gains(su, params: dict) -> str:
    return ", ".join(f"{n} {params[n]:.3g}" for n in su.params)


def pareto_figure(su, study, best, baseline):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ok = _ok(study)
    front = pareto(ok)
    ylab, xlab = _labels(su)
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    ax.scatter([t.user_attrs["chattering"] for t in ok], [t.user_attrs["error"] for t in ok],
               s=14, color="0.6", label=f"trials ({len(ok)} ok)")
    if front:
        front = sorted(front, key=lambda t: t.user_attrs["chattering"])
        ax.plot([t.user_attrs["chattering"] for t in front], [t.user_attrs["error"] for t in front],
                "o-", color="C0", ms=5, lw=1, drawstyle="steps-post", label="Pareto front")
    if best is not None:
        ax.scatter([best.user_attrs["chattering"]], [best.user_attrs["error"]], marker="*",
                   s=220, color="C2", zorder=5,
                   label=f"best, trial {best.number} ({_gains(su, best.params)})")
    b = baseline.get("robust" if su.plants else "nominal", {})
    if b.get("status") == "ok":
        ax.scatter([b["chattering"]], [b["error"]], marker="X", s=120, color="C3", zorder=5,
                   label=f"scenario's gains ({_gains(su, su.baseline)})")
    if su.max_chattering:
        ax.axvline(su.max_chattering, color="C2", ls="--", lw=0.8,
                   label=f"--max-chattering {su.max_chattering:g} Nm/s")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(xlab)
    ax.set_ylabel(ylab)
    ax.set_title(f"{su.name}: {su.kind}, error against chattering", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return fig


def _g(v) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.4g}"


def _row(label, params_text, ev) -> str:
    n = ev.get("nominal", {})
    r = ev.get("robust")
    cells = [label, params_text, _g(n.get("error")) if n.get("status") == "ok" else n.get("status"),
             _g(n.get("chattering"))]
    if r is not None:
        cells += [_g(r.get("error")) if r.get("status") == "ok" else
                  f"{r.get('status')} ({r.get('n_failed')} runs)", _g(r.get("median_error")),
                  _g(r.get("chattering"))]
    return "| " + " | ".join(str(c) for c in cells) + " |"


def report_md(su, study, best, baseline, best_eval, info) -> str:
    trials = evaluated(study)
    ok = _ok(study)
    L = [f"# Tuning `{su.name}` ({su.kind})", "",
         f"- scenario `{su.source}`; tuned: " + ", ".join(f"`{n}`" for n in su.params),
         f"- {len(trials)} trials ({len(ok)} ok, {len(trials) - len(ok)} failed), TPE sampler "
         f"(optuna, multivariate, constant liar), seed {su.seed}; this invocation ran "
         f"{info['ran']} on {info['workers']} worker(s) in {info['wall_time_s']:.1f} s"]
    if su.plants:
        L.append(f"- each trial runs the scenario on {len(su.plants)} perturbed plants of "
                 f"`{su.robust}` (varied: " + ", ".join(f"`{k}`" for k in su.robust_keys) +
                 "; its controller keys are left to the tuning); error = p95 of max |e| over "
                 "them, chattering = their median")
    else:
        L.append("- each trial runs the scenario once; error = max |e| on t >= settle_time")
    if su.objective == "pareto":
        L.append("- objectives: error (rad) and chattering (Nm/s), both minimized (a Pareto "
                 "front); best = the lowest error" + (f" with chattering <= "
                 f"{su.max_chattering:g} Nm/s" if su.max_chattering else ""))
    else:
        L.append(f"- objective: log10(error / 1 rad) + {su.weight:g} * log10(chattering / "
                 "1 Nm/s), minimized" + (f"; best among chattering <= {su.max_chattering:g} "
                                         "Nm/s" if su.max_chattering else ""))
    L += ["", "## Ranges", "", "| parameter | unit, meaning | low | high | scale | from |",
          "|---|---|---|---|---|---|"]
    for r in su.ranges:
        L.append(f"| {r.name} | {su.docs.get(r.name, '')} | {r.low:g} | {r.high:g} | "
                 f"{'log' if r.log else 'linear'} | {r.source} |")
    head = ["", "## Best against the scenario's gains", ""]
    cols = "| | parameters | max \\|e\\| (rad) | chattering (Nm/s) |"
    sep = "|---|---|---|---|"
    if su.plants:
        cols += (" p95 max \\|e\\| perturbed (rad) | median max \\|e\\| (rad) |"
                 " median chattering (Nm/s) |")
        sep += "---|---|---|"
    L += head + [cols, sep, _row("scenario's gains", _gains(su, su.baseline), baseline)]
    if best is not None:
        L.append(_row(f"best (trial {best.number})", _gains(su, best.params), best_eval))
        n0, n1 = baseline["nominal"], best_eval["nominal"]
        if n0.get("status") == "ok" and n1.get("status") == "ok" and n1["error"] > 0:
            L += ["", f"The best trial's max |e| on the scenario is {n0['error'] / n1['error']:.3g}"
                  f"× below the scenario's gains' ({_g(n1['error'])} against {_g(n0['error'])} "
                  "rad). `best.toml` holds its `[controller]` table (full precision)."]
        if su.max_chattering and best.user_attrs["chattering"] > su.max_chattering:
            L += ["", f"No trial has chattering <= {su.max_chattering:g} Nm/s: the best is "
                  "picked among all trials."]
    else:
        L += ["", "No trial finished ok: no best.toml."]
    front = pareto(ok)
    ylab, xlab = _labels(su, md=True)
    L += ["", f"## Pareto front ({len(front)} trials)", "",
          f"| trial | {' | '.join(su.params)} | {ylab} | {xlab} |",
          "|---|" + "---|" * (len(su.params) + 2)]
    for t in front:
        L.append(f"| {t.number} | " + " | ".join(f"{t.params[n]:.4g}" for n in su.params) +
                 f" | {_g(t.user_attrs['error'])} | {_g(t.user_attrs['chattering'])} |")
    fails = sorted({t.user_attrs.get("error_text", "") for t in trials
                    if t.user_attrs["status"] != "ok"})
    if fails:
        L += ["", "Failed trials: " + "; ".join(f"`{m}`" for m in fails[:5])]
    L += ["", "## Error against chattering", "", "![error against chattering](pareto.png)", ""]
    return "\n".join(L)


def write_all(out: Path, su, study, best, baseline, best_eval, info) -> dict[str, Path]:
    """The outputs as one set (twin.outputs.output_set): the folder's old set replaced whole."""
    from twin.outputs.figures import png
    from twin.outputs.output_set import OutputSet
    with OutputSet(out, OUTPUTS) as outputs:
        if best is not None:
            outputs.write("best.toml", best_toml(su, best))
        outputs.write("trials.csv", trials_csv(su, study))
        outputs.write("pareto.png", png(pareto_figure(su, study, best, baseline)))
        outputs.write("report.md", report_md(su, study, best, baseline, best_eval, info))
        return outputs.commit()


def summary_line(su, study, best, baseline, best_eval, out: Path) -> str:
    n = len(evaluated(study))
    if best is None:
        return f"{su.name}: {n} trials, none ok; trials in {out}/trials.csv"
    e = best_eval["nominal"]
    e0 = baseline["nominal"]
    txt = (f"{su.name}: {n} trials; best trial {best.number}: {_gains(su, best.params)}: "
           f"max |e| {_g(e.get('error'))} rad (scenario's gains {_g(e0.get('error'))} rad), "
           f"chattering {_g(e.get('chattering'))} Nm/s")
    if "robust" in best_eval:
        txt += (f"; p95 over {len(su.plants)} perturbed plants "
                f"{_g(best_eval['robust'].get('error'))}"
                f" rad (scenario's gains {_g(baseline['robust'].get('error'))} rad)")
    return txt + f"\n  outputs in {out}/ (best.toml, trials.csv, pareto.png, report.md)"
