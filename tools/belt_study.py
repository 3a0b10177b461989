#!/usr/bin/env python
"""What holds on a compliant axis (docs/model.md, "A compliant axis: what holds"): the paper's
sine under each controller, on the rigid plant and behind belts from stiff to soft.

    PYTHONPATH=. python tools/belt_study.py [--out DIR] [--stiffness K,K,...] [--zeta Z]

Every run is the controller's shipped scenario (scenarios/paper, scenarios/examples) with
`[plant] belt_stiffness = k`, `belt_damping = 2 ζ √(k J_1)` (damping ratio ζ on the motor
inertia, default 0.05) and `sim.dt_physics = 1e-4 s` (the rigid reference too, so that only
the belt differs). Machine conditions as shipped (encoder 0.0001°, velocity estimate, ±50 Nm,
control period 0.01 s). Writes DIR/belt_study.json (every run's metrics), DIR/belt_study.md
(the table) and DIR/belt_study.png (max |e| against k per controller).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
J_1 = 178e-4 + 8.79e-4 + 11.46e-4          # kg m², motor side (docs/model.md)
DT = 1e-4                                  # s, physics step of every run
UNSTABLE = 0.1                             # rad: max |e| above this counts as not holding

# (label, scenario file, controller overrides): the paper's gains and the tuned ones of README
CONTROLLERS = (
    ("PID, paper gains", "paper/sine_pid.toml", {}),
    ("PID, tuned (kp 1.63e4, ki 1.23e3, kd 387)", "paper/sine_pid.toml",
     {"kp": 1.63e4, "ki": 1.23e3, "kd": 387.0}),
    ("TSMC-sat, paper", "paper/sine_tsmc_sat.toml", {}),
    ("FSMC robust, paper", "paper/sine_fsmc_robust.toml", {}),
    ("FSMC robust, tuned (c 31.7, k 8.28, Δ 0.0841)", "paper/sine_fsmc_robust.toml",
     {"c": 31.7, "k": 8.28, "delta": 0.0841}),
    ("cascade, tuned on the rigid plant (shipped)", "examples/sine_cascade.toml", {}),
)


def run_one(path: Path, params: dict, k: float | None, zeta: float) -> dict:
    from twin.core import metrics
    from twin.core.runner import simulate
    from twin.core.scenario import read_toml
    raw = read_toml(path)
    raw.pop("expect", None)
    raw.setdefault("sim", {})["dt_physics"] = DT
    raw.setdefault("controller", {}).update(params)
    if k is not None:
        raw.setdefault("plant", {}).update(
            {"belt_stiffness": k, "belt_damping": 2 * zeta * math.sqrt(k * J_1)})
    t0 = time.perf_counter()
    r = simulate(raw)
    m = metrics.compute(r)
    return {"status": r.status, "max_abs_error": m.get("max_abs_error"),
            "chattering": m.get("chattering"), "wall_s": time.perf_counter() - t0}


def table(rows: dict, ks: list) -> str:
    head = "| controller | " + " | ".join("rigid" if k is None else f"k = {k:g}" for k in ks)
    out = [head + " |", "|---" * (len(ks) + 1) + "|"]
    for label, runs in rows.items():
        cells = []
        for k in ks:
            r = runs[str(k)]
            if r["status"] != "ok" or r["max_abs_error"] is None:
                cells.append(r["status"])
            else:
                e, c = r["max_abs_error"], r["chattering"]
                mark = " **×**" if e > UNSTABLE else ""
                cells.append(f"{e:.3g} rad, {c:.0f} Nm/s{mark}")
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def figure(rows: dict, ks: list, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 5))
    finite = [k for k in ks if k is not None]
    for label, runs in rows.items():
        ys = [runs[str(k)]["max_abs_error"] if runs[str(k)]["status"] == "ok" else math.nan
              for k in finite]
        line, = ax.loglog(finite, ys, "o-", label=label)
        rigid = runs["None"]["max_abs_error"]
        if rigid:
            ax.axhline(rigid, color=line.get_color(), ls=":", lw=0.8)
    ax.set_xlabel("belt stiffness k, Nm/rad (motor shaft); dotted: rigid")
    ax.set_ylabel("max |θ − x_d| on t ≥ 2 s, rad")
    ax.set_title("the paper's sine behind a compliant belt (ζ = 0.05, dt_control 0.01 s)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/belt_study")
    p.add_argument("--stiffness", default="1e5,3e4,1e4,3e3,1e3,300,100")
    p.add_argument("--zeta", type=float, default=0.05)
    a = p.parse_args(argv)
    ks = [None] + [float(x) for x in a.stiffness.split(",")]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = {}
    for label, rel, params in CONTROLLERS:
        rows[label] = {}
        for k in ks:
            r = run_one(ROOT / "scenarios" / rel, params, k, a.zeta)
            rows[label][str(k)] = r
            print(f"{label:48s} k={k}: {r}", file=sys.stderr, flush=True)
    (out / "belt_study.json").write_text(json.dumps({"zeta": a.zeta, "dt_physics": DT,
                                                     "runs": rows}, indent=1))
    (out / "belt_study.md").write_text(table(rows, ks))
    figure(rows, ks, out / "belt_study.png")
    print(table(rows, ks))
    return 0


if __name__ == "__main__":
    sys.exit(main())
