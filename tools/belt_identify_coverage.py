#!/usr/bin/env python
"""Coverage of the belt fit's 95 % intervals over noise seeds (docs/identify.md, "A compliant
axis"): the trial of tools/belt_identify_trial.py (a 1.5 s `a-axis excite` log made by the
independent two-mass oracle, tests/oracle_belt.py, truth k = 1.2e4 Nm/rad, c = 0.8 Nm·s/rad,
fitted from the base's 1e4 / 1.0 with θ and the motor angle each with 1e-5 rad noise), one
noise draw per seed (``--vnoise``: the logged motor velocity noisy too), the seeds in
``--jobs`` processes. Prints one line per seed and a
markdown table; writes a figure of every interval and the fraction that holds the truth.

    PYTHONPATH=. python tools/belt_identify_coverage.py [--seeds 1-21] [--jobs 2]
        [--vnoise 0,0.03] [--out docs/figures/identify_coverage_belt.png] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TRUE = {"belt_stiffness": 1.2e4, "belt_damping": 0.8}
UNIT = {"belt_stiffness": "Nm/rad", "belt_damping": "Nm·s/rad"}


def trial(seed: int, vnoise: float = 0.0) -> dict:
    """One seed's fit: the trial's log (its θ noise from ``seed``, the motor's from seed + 100,
    11 for seed 1, as tools/belt_identify_trial.py draws them)."""
    import contextlib
    import importlib.util
    import io
    from twin.studies.identify import identify
    from twin.studies.identify_log import Log
    spec = importlib.util.spec_from_file_location("belt_trial", ROOT / "tools" / "belt_identify_trial.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with contextlib.redirect_stderr(io.StringIO()):
        log, base, ph = mod.trial_log(seed)
    wm = log.motor_velocity
    if vnoise > 0:       # the drive's velocity, e.g. its encoder differenced: noisy too
        wm = wm + np.random.default_rng(seed + 1000).normal(0.0, vnoise, log.n)
    log = Log(log.t, log.tau_m, log.theta, None, 0.0, "log", ph, wm)
    t0 = time.perf_counter()
    r = identify(log, tuple(TRUE), base, None, workers=1)
    return {"seed": seed, "wall_s": time.perf_counter() - t0, "nfev": r.nfev, "status": r.status,
            **{n: {"value": r.value[n], "ci95": list(r.ci95[n]), "identifiable": r.identifiable[n],
                  "half_jacobian": r.half_jacobian[n]}
               for n in TRUE}}


def summary(rows: list[dict]) -> dict:
    out = {}
    for n, truth in TRUE.items():
        rep = [r[n] for r in rows if r[n]["identifiable"]]
        hit = [p["ci95"][0] <= truth <= p["ci95"][1] for p in rep]
        v = np.array([p["value"] for p in rep])
        half = np.array([(p["ci95"][1] - p["ci95"][0]) / 2 for p in rep])
        out[n] = {"reported": len(rep), "flagged": len(rows) - len(rep), "held": int(sum(hit)),
                  "coverage": float(np.mean(hit)) if hit else float("nan"),
                  "mean_error": float(v.mean() - truth) if len(v) else float("nan"),
                  "se_mean": float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan"),
                  "rms_error": float(np.sqrt(np.mean((v - truth) ** 2))) if len(v) else float("nan"),
                  "median_half": float(np.median(half)) if len(half) else float("nan")}
    return out


def table(cases: dict) -> str:
    lines = ["| motor velocity logged | parameter (truth) | reported / flagged | interval holds "
             "the truth | mean error (± s.e.) | rms error | median half-width |",
             "|---|---|---|---|---|---|---|"]
    for vn, (_, s) in cases.items():
        for n, truth in TRUE.items():
            q, u = s[n], UNIT[n]
            lines.append(f"| {_case(vn)} | {n} ({truth:g} {u}) | {q['reported']} / "
                         f"{q['flagged']} | {q['held']} of {q['reported']} "
                         f"({100 * q['coverage']:.0f} %) | {q['mean_error']:+.3g} ± "
                         f"{q['se_mean']:.2g} {u} | {q['rms_error']:.3g} {u} | "
                         f"{q['median_half']:.3g} {u} |")
    return "\n".join(lines)


def _case(vnoise: float) -> str:
    return "exact" if vnoise == 0 else f"with {vnoise:g} rad/s noise"


def figure(cases: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(cases), 2, figsize=(10, 3.6 * len(cases)), squeeze=False)
    for row, (vn, (rows, s)) in zip(axes, cases.items()):
        for ax, (n, truth) in zip(row, TRUE.items()):
            halves = [(r[n]["ci95"][1] - r[n]["ci95"][0]) / 2 for r in rows
                      if r[n]["identifiable"]] or [abs(truth) * 1e-3]
            band = 4 * float(np.median(halves))     # a flagged fit far off: drawn at the edge
            for r in rows:
                p = r[n]
                lo, hi = p["ci95"]
                if not p["identifiable"]:
                    ax.plot([r["seed"]], [min(max(p["value"], truth - band), truth + band)], "x",
                            color="0.5")
                    continue
                ok = lo <= truth <= hi
                ax.errorbar([r["seed"]], [p["value"]],
                            yerr=[[p["value"] - lo], [hi - p["value"]]], fmt="o", ms=3,
                            capsize=2, color="tab:blue" if ok else "tab:red")
            ax.axhline(truth, color="k", lw=0.8)
            q = s[n]
            ax.set_title(f"motor velocity {_case(vn)}\n{n}: {q['held']} of {q['reported']} "
                         f"reported intervals hold the truth, {q['flagged']} flagged",
                         fontsize=8.5)
            ax.set_xlabel("noise seed")
            ax.set_ylabel(f"{n} ({UNIT[n]})")
    fig.suptitle("belt fit (1.5 s excite log, oracle k = 1.2e4 Nm/rad, c = 0.8 Nm·s/rad): 95 % "
                 "intervals over noise seeds\n(red: the truth outside; grey x: flagged not "
                 "identifiable, drawn at most 4 median half-widths off)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)


def seeds(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seeds, default=seeds("1-21"), help="a range, e.g. 1-21")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "docs/figures/identify_coverage_belt.png")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--vnoise", default="0,0.03",
                    help="the cases: noise on the logged motor velocity (rad/s, comma-separated; "
                    "0: exact)")
    ap.add_argument("--from-json", type=Path, default=None,
                    help="draw the figure and table of an earlier --json instead of fitting")
    a = ap.parse_args(argv)
    if a.from_json is not None:
        old = json.loads(a.from_json.read_text())
        cases = {float(vn): (c["rows"], c["summary"]) for vn, c in old.items()}
        print(table(cases))
        figure(cases, a.out)
        return 0
    cases = {}
    with ProcessPoolExecutor(a.jobs) as ex:
        for vn in (float(v) for v in a.vnoise.split(",")):
            rows = []
            for r in ex.map(trial, a.seeds, [vn] * len(a.seeds)):
                rows.append(r)
                k, c = r["belt_stiffness"], r["belt_damping"]
                print(f"{_case(vn)}, seed {r['seed']:3d}: k {k['value']:.8g} [{k['ci95'][0]:.8g}, "
                      f"{k['ci95'][1]:.8g}] c {c['value']:.8g} [{c['ci95'][0]:.8g}, "
                      f"{c['ci95'][1]:.8g}] identifiable {k['identifiable']}/"
                      f"{c['identifiable']}, {r['nfev']} evaluations, {r['wall_s']:.0f} s",
                      flush=True)
            cases[vn] = (rows, summary(rows))
    print(table(cases))
    figure(cases, a.out)
    if a.json is not None:
        a.json.write_text(json.dumps({str(vn): {"rows": rows, "summary": s}
                                      for vn, (rows, s) in cases.items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
