"""``a-axis reproduce``: the paper's experiments on the twin, beside the paper's figures, and
the paper's claims judged on the twin's numbers (its ranking here, its robustness claim on a
sweep's distributions for the sweep summary).

Every scenario in ``scenarios/paper/`` runs as written (the machine: encoder 0.0001°,
velocity from the encoder at the control rate, ±50 Nm); the sine scenarios run a second
time under the paper's idealised simulation conditions (Section 4: ideal angle and velocity,
no torque limit), labelled ``<name>-ideal``. Outputs (docs/formats.md): ``table5.md``,
``table5.csv``, ``figures/*.png``, one ``.rrd`` per run, and each run's own files in
``runs/<label>/``.

"Tracking error" is undefined in the paper; here every displacement / speed error is the
largest |θ − x_d| / |θ̇ − ẋ_d| on t >= settle_time (2 s), the paper's figures read as the
largest error once the transient has passed. Chattering is the total variation of τ_m per
second on the same window (Nm/s); the paper grades it only in words.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

from twin.core import metrics as metrics_mod
from twin import resources
from twin.errors import ScenarioError
from twin.outputs.files import write_run
from twin.core.runner import prepare, run
from twin.core.scenario import SensorConfig, load_scenario

PAPER_DIR = resources.scenario_dir("paper")   # scenarios/paper, shipped in the package

# The paper's Table 5 (experiment, sine) and Section 4 (simulation, sine), docs/controllers.md.
PAPER = {
    "pid": {"disp": 2.462e-4, "speed": 1.638e-3, "chat": "smaller", "sim": None},
    "tsmc_sign": {"disp": 1.705e-4, "speed": 1.138e-3, "chat": "larger", "sim": 8.9303e-5},
    "tsmc_sat": {"disp": 2.329e-4, "speed": 1.411e-3, "chat": "moderate", "sim": 1.1596e-4},
    "fsmc": {"disp": 1.228e-4, "speed": 8.631e-4, "chat": "smaller", "sim": 6.7569e-5},
}
PAPER_STEP = {"pid": ("static error", 2.533e-4), "tsmc_sign": ("max error", 1.472e-4)}
LABELS = {"pid": "PID", "tsmc_sign": "TSMC (sign)", "tsmc_sat": "TSMC (saturation)",
          "fsmc": "FSMC (PI)"}


def idealised(sc):
    """The paper's Section 4 simulation conditions: ideal sensors, no torque limit."""
    return replace(sc, name=f"{sc.name}-ideal",
                   sensors=SensorConfig(encoder_step_deg=0.0, velocity="ideal"),
                   plant=replace(sc.plant, torque_limit=0.0), expect={})


def _progress(i, n, label, extra=""):
    print(f"[{i:2d}/{n}] {label:32s} {extra}", file=sys.stderr, flush=True)


OUTPUTS = ("runs", "figures", "rrd", "table5.md", "table5.csv")   # one set (docs/formats.md)


def main(args) -> int:
    from twin import checks
    from twin.outputs.output_set import OutputSet
    from twin.outputs.report import EXIT_INTERRUPTED
    from twin.stop import stopping
    files = sorted(PAPER_DIR.glob("*.toml"))
    if not files:
        raise ScenarioError("scenarios/paper", "no scenario files found", str(PAPER_DIR))
    out = checks.out_dir(args.out, Path("runs") / "reproduce", ("table5.md", "table5.csv"),
                         "--out", str(PAPER_DIR))
    overrides = list(getattr(args, "set", None) or [])   # e.g. a shorter sim.duration
    scenarios = [load_scenario(f, overrides) for f in files]   # all validated before any run
    if overrides:
        print(f"overrides on every run: {' '.join(overrides)} (the paper's runs are without)",
              file=sys.stderr)
    jobs = []
    for sc in scenarios:
        jobs.append(("machine", sc))
        if sc.reference.kind == "sine":
            jobs.append(("ideal", idealised(sc)))
    preps = [(cond, prepare(sc)) for cond, sc in jobs]
    writing_rrd = None
    if not getattr(args, "no_rrd", False):
        try:
            from twin.outputs.recording import writing_rrd
        except ImportError:  # recording module not available
            writing_rrd = None
    t0 = time.perf_counter()
    with OutputSet(out, OUTPUTS) as outputs:
        with stopping() as stop:   # SIGINT/SIGTERM: the run going on stops, no other starts
            results, failed_expect = _run_all(preps, outputs, writing_rrd, stop)
        if stop.requested:
            outputs.commit()
            print(f"interrupted: {len(results)} of {len(preps)} runs written in {out}/runs/ "
                  "(the last one up to the stop), no table", file=sys.stderr)
            return EXIT_INTERRUPTED
        md = _tables(results, outputs)
        outputs.commit()
    print(md)
    print(f"\n{len(preps)} runs in {time.perf_counter() - t0:.1f} s; outputs in {out}/",
          file=sys.stderr)
    for line in failed_expect:
        print(f"expect failed: {line}", file=sys.stderr)
    return 4 if failed_expect else 0


def _run_all(preps, outputs, writing_rrd, stop):
    """Every run, its files staged in ``outputs``; until ``stop`` is requested."""
    from twin.outputs.figures import png, run_figure
    results = {}
    failed_expect = []
    for i, (cond, prep) in enumerate(preps, 1):
        if stop.requested:
            break
        sc = prep.scenario
        r = run(prep, observer=stop)
        met = metrics_mod.compute(r)
        # the recording is encoded in rerun's own thread while the other outputs are written
        with (writing_rrd(r, outputs.path(f"rrd/{sc.name}.rrd")) if writing_rrd is not None
              else contextlib.nullcontext()):
            write_run(r, met, outputs, prefix=f"runs/{sc.name}/")
            outputs.write(f"figures/{sc.name}.png",
                          png(run_figure(r, f"{sc.name}: {sc.description[:90]}")))
        results[sc.name] = (cond, sc, r, met)
        if cond == "machine":
            failed_expect += [f"{sc.name}: {x}" for x in metrics_mod.check_expect(met, sc.expect)]
        _progress(i, len(preps), sc.name,
                  f"{r.status}, max|e| {_e(met.get('max_abs_error'))} rad, "
                  f"chattering {_e(met.get('chattering'))} Nm/s")
    return results, failed_expect


def _tables(results, outputs) -> str:
    """table5.md, table5.csv and the comparison figure, staged in ``outputs``; the markdown."""
    from twin.outputs.figures import comparison_figure, png
    rows = table_rows(results)
    outputs.write("figures/comparison.png",
                  png(comparison_figure([r for r in rows if r["kind"] == "sine"])))
    md = table_markdown(rows, results)
    outputs.write("table5.md", md)
    outputs.write("table5.csv", table_csv(rows))
    return md


def _e(v):
    return "n/a" if v is None else f"{v:.3e}"


def table_rows(results) -> list[dict]:
    rows = []
    for name, (cond, sc, r, met) in results.items():
        if cond != "machine":
            continue
        kind = sc.controller.kind
        if kind.startswith("fsmc_"):          # a named FSMC variant (controllers.VARIANTS)
            kind = "fsmc"
        paper = PAPER.get(kind, {})
        label = LABELS.get(kind, kind)
        variant = name.split("_", 2)[-1] if name.startswith("sine_fsmc_") else ""
        if variant:
            label = f"FSMC ({variant})"
        row = {"scenario": name, "label": label, "controller": kind,
               "kind": sc.reference.kind, "status": r.status,
               "twin_disp": met.get("max_abs_error"), "twin_rms": met.get("rms_error"),
               "twin_speed": met.get("max_abs_speed_error"), "twin_chat": met.get("chattering"),
               "twin_max_torque": met.get("max_abs_torque")}
        if sc.reference.kind == "sine":
            ideal = results.get(f"{name}-ideal")
            if ideal:
                row["twin_sim"] = ideal[3].get("max_abs_error")
                row["twin_sim_chat"] = ideal[3].get("chattering")
            row.update(paper_disp=paper.get("disp"), paper_speed=paper.get("speed"),
                       paper_chat=paper.get("chat"), paper_sim=paper.get("sim"))
        else:
            what, val = PAPER_STEP.get(kind, ("", None))
            row["twin_static"] = met.get("static_error")
            row["twin_overshoot"] = met.get("overshoot")
            row["paper_step_what"], row["paper_step"] = what, val
        rows.append(row)
    order = {"pid": 0, "tsmc_sign": 1, "tsmc_sat": 2, "fsmc": 3}
    rows.sort(key=lambda r: (r["kind"] != "sine", order.get(r["controller"], 9), r["scenario"]))
    return rows


def _f(v):
    if v is None:
        return "–"
    if isinstance(v, str):
        return v
    return f"{v:.3e}"


def table_markdown(rows, results) -> str:
    s = io.StringIO()
    s.write("# The paper's comparison on the twin\n\n")
    s.write("Sine x_d = 0.5 sin(πt) (rad), x(0) as in each scenario, control period 0.01 s.\n"
            "Definitions (the paper gives none): displacement / speed error = max |θ − x_d| / "
            "max |θ̇ − ẋ_d| on t ≥ settle time (2 s), true θ from the twin; chattering = total "
            "variation of τ_m per second on that window (Nm/s). *Machine*: the scenario as "
            "written (encoder 0.0001°, velocity from the encoder, ±50 Nm). *Idealised*: ideal "
            "sensors, no torque limit (the paper's Section 4 simulation).\n\n")
    s.write("| controller | scenario | twin disp. error, machine (rad) | paper Table 5 (rad) | "
            "twin speed error (rad/s) | paper Table 5 (rad/s) | twin chattering (Nm/s) | "
            "paper chattering | twin disp. error, idealised (rad) | paper Sec. 4 (rad) |\n")
    s.write("|" + "---|" * 10 + "\n")
    for r in rows:
        if r["kind"] != "sine":
            continue
        s.write(f"| {r['label']} | {r['scenario']} | {_f(r['twin_disp'])} | {_f(r['paper_disp'])} | "
                f"{_f(r['twin_speed'])} | {_f(r['paper_speed'])} | {_f(r['twin_chat'])} | "
                f"{_f(r['paper_chat'])} | {_f(r.get('twin_sim'))} | {_f(r['paper_sim'])} |\n")
    steps = [r for r in rows if r["kind"] == "step"]
    if steps:
        s.write("\nStep x_d = 0.5 rad from rest (paper's experiments, Figs. 7–8):\n\n")
        s.write("| controller | scenario | twin max error t ≥ 2 s (rad) | twin static error (rad) | "
                "twin overshoot (rad) | paper |\n|---|---|---|---|---|---|\n")
        for r in steps:
            paper = f"{r['paper_step_what']} {_f(r['paper_step'])}" if r.get("paper_step") else "–"
            s.write(f"| {r['label']} | {r['scenario']} | {_f(r['twin_disp'])} | "
                    f"{_f(r['twin_static'])} | {_f(r['twin_overshoot'])} | {paper} |\n")
    s.write("\n" + ranking_text(rows) + "\n")
    return s.getvalue()


def ranking_text(rows) -> str:
    sine = {r["scenario"]: r for r in rows if r["kind"] == "sine"}
    ts, tt = sine.get("sine_tsmc_sign"), sine.get("sine_tsmc_sat")
    out = []
    if not (ts and tt):
        return ""
    for name, r in sine.items():
        if r["controller"] != "fsmc" or r["twin_disp"] is None:
            continue
        best = r["twin_disp"] < min(ts["twin_disp"], tt["twin_disp"])
        calmer = r["twin_chat"] < ts["twin_chat"]
        verdict = "holds" if best and calmer else "does not hold"
        out.append(f"- **{r['label']}** (`{name}`): the paper's ranking (FSMC below both TSMCs "
                   f"in displacement error, less chattering than TSMC-sign) **{verdict}** on "
                   f"the twin: {r['twin_disp']:.3e} rad vs {ts['twin_disp']:.3e} (sign) and "
                   f"{tt['twin_disp']:.3e} (sat); chattering {r['twin_chat']:.3g} vs "
                   f"{ts['twin_chat']:.3g} Nm/s.")
    return "Ranking check (machine conditions):\n\n" + "\n".join(out) if out else ""


CSV_COLS = ("scenario", "label", "controller", "kind", "status", "twin_disp", "paper_disp",
            "twin_speed", "paper_speed", "twin_chat", "paper_chat", "twin_sim", "paper_sim",
            "twin_sim_chat", "twin_rms", "twin_max_torque", "twin_static", "twin_overshoot",
            "paper_step_what", "paper_step")


def table_csv(rows) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_COLS})
    buf.write("# units: *_disp, *_sim, twin_rms, twin_static, twin_overshoot, paper_step: rad; "
              "*_speed: rad/s; *_chat: Nm/s; twin_max_torque: Nm. errors: max |e| on t >= 2 s\n")
    return buf.getvalue()


def _g(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.4g}"


def robustness_claim(stats: dict, fails: dict) -> list[str]:
    """The paper's claim (FSMC robust to parameter perturbation, more precise than both TSMCs,
    less chattering), checked on a sweep's distributions for every FSMC kind it runs (the
    literal ``fsmc`` and named variants such as ``fsmc_worm_layer``): markdown lines, none when
    the sweep lacks an FSMC or a TSMC. ``stats[kind][metric]`` holds the median, p95, min, max
    and count n over the runs with status ok (max_abs_error in rad, chattering in Nm/s);
    ``fails[kind]`` the runs that failed."""
    fsmcs = [k for k in stats if k.startswith("fsmc")]
    tsmcs = [k for k in ("tsmc_sign", "tsmc_sat") if k in stats]
    if not fsmcs or not tsmcs:
        return []
    st = stats
    L = ["## The paper's robustness claim on the twin", "",
         "The paper (Sec. 4-5) claims the FSMC with PI control is robust to the uncertain load "
         "and parameter perturbation, tracks better than both TSMCs (simulation: 6.76e-5 rad "
         "against 8.93e-5 and 1.16e-4 rad) and chatters less (Table 5: FSMC \"smaller\", "
         "TSMC-sat \"moderate\", TSMC-sign \"larger\"). Over these draws (precision compared "
         "on the p95 of max_abs_error, chattering on the median):", ""]
    L += ["| controller | max_abs_error median (rad) | p95 | max | chattering median (Nm/s) | "
          "failures |", "|---|---|---|---|---|---|"]
    for k in stats:
        s = st[k]
        L.append(f"| {k} | {_g(s['max_abs_error']['median'])} | {_g(s['max_abs_error']['p95'])} |"
                 f" {_g(s['max_abs_error']['max'])} | {_g(s['chattering']['median'])} | "
                 f"{fails[k]} |")
    L.append("")
    best_p95 = min(stats, key=lambda k: st[k]["max_abs_error"]["p95"]
                   if math.isfinite(st[k]["max_abs_error"]["p95"]) else math.inf)
    L.append(f"- The most precise controller over the draws is {best_p95}.")
    for k in stats:
        s = st[k]["max_abs_error"]
        if s["n"]:
            L.append(f"- Spread of max_abs_error over the draws, {k}: {_g(s['min'])} to "
                     f"{_g(s['max'])} rad (max/median {s['max'] / s['median']:.3g}).")
    L.append("")
    for k in fsmcs:
        f = st[k]
        better = all(f["max_abs_error"]["p95"] < st[t]["max_abs_error"]["p95"] for t in tsmcs)
        calmer = {t: f["chattering"]["median"] < st[t]["chattering"]["median"] for t in tsmcs}
        what = "the literal reading of the paper's parameters" if k == "fsmc" else \
            "a named variant, docs/fsmc.md"
        parts = [f"{'more' if better else 'not more'} precise than both TSMCs (p95 "
                 f"{_g(f['max_abs_error']['p95'])} rad against "
                 + ", ".join(f"{t} {_g(st[t]['max_abs_error']['p95'])}" for t in tsmcs) + ")"]
        parts += [f"{'less' if calmer[t] else 'not less'} chattering than {t} "
                  f"({_g(f['chattering']['median'])} against {_g(st[t]['chattering']['median'])}"
                  " Nm/s)" for t in tsmcs]
        if fails[k]:
            parts.append(f"{fails[k]} runs failed")
        holds = better and all(calmer.values()) and not fails[k]
        ranking = better and calmer.get("tsmc_sign", True) and not fails[k]
        verdict = ("holds" if holds else
                   "holds in part (the ranking: more precise than both TSMCs, less chattering "
                   "than TSMC-sign)" if ranking else "does not hold")
        L.append(f"**{k}** ({what}): the claim **{verdict}** on the twin: " + "; ".join(parts)
                 + ".")
        L.append("")
    return L
