#!/usr/bin/env python
"""Coverage of `a-axis identify`'s 95 % intervals over noise seeds (docs/identify.md).

Logs of the `a-axis excite` experiment made by the independent oracle (tests/oracle.py), the
measured θ encoder-quantised (RCN228 step, 1e-4°) and, per case, noisy:

* ``noise``: θ + N(0, σ²) (σ = 1e-5 rad, a new draw per seed), then quantised;
* ``quant``: quantisation alone, the encoder's zero a random fraction of a step per seed (the
  error is then constant while the axis is stuck and a sawtooth while it creeps).

Each log is fitted (all four parameters); per parameter the fraction of seeds whose interval
holds the truth, with the sandwich (the command's) and with s²(JᵀJ)⁻¹ alone, the median
half-width and the rms error of the estimates. Writes a figure and prints a markdown table.

    PYTHONPATH=. python tools/identify_coverage.py [--seeds 20] [--cases noise,quant]
        [--dt 0.005] [--duration 6] [--out docs/figures/identify_coverage.png] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
Q = math.radians(1e-4)                       # rad, the encoder step
J_G_REST = 0.07908 + 0.525368 + 0.189        # J_g0 + J_c + J_f (the oracle takes J_g)
TRUTH = {"mu": 0.12, "J_s": 7.5, "load_mass": 23.0, "viscous": 2.0}


def oracle_log(dt: float, duration: float):
    """(t, τ_m, true θ) of the excite experiment of ``duration`` s on a log grid of dt."""
    from tests import oracle
    from twin.studies.excite import design
    sched = [(round(t / dt) * dt, v) for t, v in design(duration)["controller"]["torque"]]
    t = np.arange(round(duration / dt) + 1) * dt
    th, _, _ = oracle.exact_solution(sched, t, (0.0, 0.0), mu=TRUTH["mu"],
                                     J_g=TRUTH["J_s"] + J_G_REST,
                                     load_mass=TRUTH["load_mass"], viscous=TRUTH["viscous"])
    return t, oracle.torque_at(sched, t + 1e-12), th


def measure(th: np.ndarray, case: str, seed: int, noise: float) -> np.ndarray:
    rng = np.random.default_rng(1000 + seed)
    if case == "noise":
        return np.round((th + rng.normal(0.0, noise, len(th))) / Q) * Q
    u = rng.uniform(0.0, Q)                  # the encoder's zero, a fraction of a step
    return np.round((th + u) / Q) * Q - u


def run_case(case: str, seeds: int, dt: float, duration: float, noise: float) -> list[dict]:
    from twin.studies.identify import identify
    from twin.studies.identify_log import Log
    t, tau, th = oracle_log(dt, duration)
    rows = []
    for s in range(seeds):
        t0 = time.perf_counter()
        ident = identify(Log(t, tau, measure(th, case, s, noise), None, 0.0, case))
        row = {"seed": s, "wall_s": time.perf_counter() - t0}
        for n in TRUTH:
            lo, hi = ident.ci95[n]
            row[n] = {"value": ident.value[n], "half": (hi - lo) / 2,
                      "half_jacobian": ident.half_jacobian[n]}
        rows.append(row)
        print(f"  {case} seed {s}: " + ", ".join(
            f"{n} {(row[n]['value'] - v) / row[n]['half']:+.2f}" for n, v in TRUTH.items())
            + f" half-widths ({row['wall_s']:.1f} s)", flush=True)
    return rows


def stats(rows: list[dict]) -> dict:
    out = {}
    for n, v in TRUTH.items():
        val = np.array([r[n]["value"] for r in rows])
        half = np.array([r[n]["half"] for r in rows])
        hj = np.array([r[n]["half_jacobian"] for r in rows])
        err = val - v
        rms = float(np.sqrt(np.mean(err ** 2)))
        out[n] = {"coverage": float(np.mean(np.abs(err) <= half)),
                  "coverage_jacobian": float(np.mean(np.abs(err) <= hj)),
                  "median_half": float(np.median(half)),
                  "median_half_jacobian": float(np.median(hj)), "rms_error": rms}
    return out


def table(results: dict) -> str:
    lines = ["| log | parameter | coverage, sandwich | coverage, s²(JᵀJ)⁻¹ | median half-width "
             "(sandwich) | rms error | half-width / rms error |", "|---|---|---|---|---|---|---|"]
    for case, res in results.items():
        for n, s in stats(res["rows"]).items():
            lines.append(f"| {case} | {n} | {s['coverage']:.0%} | {s['coverage_jacobian']:.0%} | "
                         f"{s['median_half']:.3g} | {s['rms_error']:.3g} | "
                         f"{s['median_half'] / s['rms_error']:.2f} |")
    return "\n".join(lines)


def figure(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cases = list(results)
    fig, axes = plt.subplots(len(cases), len(TRUTH), figsize=(13, 3.2 * len(cases)),
                             squeeze=False)
    for i, case in enumerate(cases):
        rows, st = results[case]["rows"], stats(results[case]["rows"])
        for j, (n, v) in enumerate(TRUTH.items()):
            ax = axes[i][j]
            seed = np.array([r["seed"] for r in rows], float)
            val = np.array([r[n]["value"] for r in rows])
            ax.errorbar(seed - 0.15, val, yerr=[r[n]["half_jacobian"] for r in rows], fmt="none",
                        ecolor="0.6", lw=1.0, label="s²(JᵀJ)⁻¹")
            ax.errorbar(seed + 0.15, val, yerr=[r[n]["half"] for r in rows], fmt="o", ms=3,
                        color="C0", lw=1.0, label="sandwich (HAC)")
            ax.axhline(v, color="C3", lw=1.0, label="truth")
            ax.set_title(f"{case}: {n}\ncoverage {st[n]['coverage']:.0%} "
                         f"(Jacobian alone {st[n]['coverage_jacobian']:.0%})", fontsize=9)
            ax.set_xlabel("seed", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.ticklabel_format(axis="y", useOffset=False)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle("a-axis identify: 95 % intervals over seeds against the truth "
                 "(oracle logs of the excite experiment)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--cases", default="noise,quant")
    p.add_argument("--dt", type=float, default=0.005, help="log period (s)")
    p.add_argument("--duration", type=float, default=6.0, help="experiment length (s)")
    p.add_argument("--noise", type=float, default=1e-5, help="rad, the noise case's σ")
    p.add_argument("--out", default=str(ROOT / "docs" / "figures" / "identify_coverage.png"))
    p.add_argument("--json", help="also write the per-seed results here")
    a = p.parse_args(argv)
    results = {}
    for case in a.cases.split(","):
        results[case] = {"rows": run_case(case, a.seeds, a.dt, a.duration, a.noise)}
    figure(results, Path(a.out))
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    print(table(results))
    print(f"figure: {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
