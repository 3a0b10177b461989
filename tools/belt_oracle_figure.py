#!/usr/bin/env python
"""docs/figures/belt_vs_oracle.png: the compliant twin against the independent oracle
(tests/oracle_belt.py) on an open-loop stick-slip schedule.

    PYTHONPATH=. python tools/belt_oracle_figure.py [--out FILE] [--k K] [--c C] [--dt DT]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SCHEDULE = [(0.0, 5.0), (0.3, -8.0), (0.6, -1.0), (0.8, 3.0)]   # lowered, raised, held


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "figures" / "belt_vs_oracle.png"))
    p.add_argument("--k", type=float, default=1e4)
    p.add_argument("--c", type=float, default=0.5)
    p.add_argument("--dt", type=float, default=1e-4)
    a = p.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tests import oracle_belt
    from twin.core.runner import simulate
    sc = {"name": "belt_vs_oracle", "sim": {"duration": 1.0, "dt_physics": a.dt},
          "controller": {"kind": "open_loop", "torque": [list(r) for r in SCHEDULE]},
          "sensors": {"encoder_step_deg": 0},
          "plant": {"belt_stiffness": a.k, "belt_damping": a.c}}
    r = simulate(sc)
    o = oracle_belt.solve(SCHEDULE, 1.0, k=a.k, c=a.c)(r.t)
    N = 180.0
    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(8, 8))
    ax[0].plot(r.t, r.theta, label="twin")
    ax[0].plot(r.t, o["theta"], "--", label="oracle")
    ax[0].set_ylabel("θ, rad")
    ax[0].legend()
    ax[1].plot(r.t, 1e3 * (r.motor_angle - N * r.theta), label="twin")
    ax[1].plot(r.t, 1e3 * (o["motor_angle"] - N * o["theta"]), "--", label="oracle")
    ax[1].set_ylabel("belt twist φ_m − Nθ, mrad")
    ax[2].step(r.t, r.mode, where="post")
    ax[2].set_yticks([0, 1, 2], ["stuck", "fwd", "back"])
    ax[2].set_ylabel("mesh mode")
    ax[3].semilogy(r.t, np.abs(r.theta - o["theta"]) + 1e-18)
    ax[3].set_ylabel("|θ_twin − θ_oracle|, rad")
    ax[3].set_xlabel("t, s")
    ax[0].set_title(f"open loop, k = {a.k:g} Nm/rad, c = {a.c:g} Nm·s/rad, dt = {a.dt:g} s: "
                    f"max |Δθ| = {np.max(np.abs(r.theta - o['theta'])):.1e} rad")
    for x in ax:
        x.grid(True, alpha=0.3)
    fig.savefig(a.out, dpi=110, bbox_inches="tight")
    print(f"{a.out}: max |θ − θ_oracle| = {np.max(np.abs(r.theta - o['theta'])):.3e} rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
