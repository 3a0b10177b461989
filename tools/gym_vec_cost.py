"""Per-step cost of AAxis-v0's sync and async vector envs (docs/gym.md, "Vector environments").

    PYTHONPATH=. python tools/gym_vec_cost.py DT_CONTROL STEPS [NUM_ENVS]

Two envs by default, zero torque, x_d = 0.3 sin(πt) rad from rest; 50 warm-up steps, then
STEPS calls of ``step``: the mean wall time per vector step, and the CPU time it costs in all
processes (this one and, async, its workers: /proc/<pid>/stat, Linux), which a machine
shared with other work measures more steadily than the wall time.
"""

import math
import os
import sys
import time

import gymnasium as gym
import numpy as np

import twin.faces.gym  # noqa: F401  (registers AAxis-v0)


def cpu_seconds(pids) -> float:
    """User + system CPU time of processes ``pids`` (s), from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def main(argv) -> int:
    dtc, steps = float(argv[0]), int(argv[1])
    n = int(argv[2]) if len(argv) > 2 else 2
    sc = {"name": "vec-cost", "sim": {"duration": 1000.0, "dt_control": dtc, "x0": [0.0, 0.0]},
          "reference": {"kind": "sine", "amplitude": 0.3, "omega": math.pi}}
    for mode in ("sync", "async"):
        v = gym.make_vec("AAxis-v0", num_envs=n, vectorization_mode=mode, scenario=sc,
                         max_episode_steps=10**9)
        try:
            v.reset(seed=0)
            a = np.zeros((n, 1), dtype=np.float32)
            for _ in range(50):
                v.step(a)
            workers = [p.pid for p in getattr(v, "processes", [])]
            c0, t0 = cpu_seconds([os.getpid(), *workers]), time.perf_counter()
            for _ in range(steps):
                v.step(a)
            dt = (time.perf_counter() - t0) / steps
            cpu = (cpu_seconds([os.getpid(), *workers]) - c0) / steps
        finally:
            v.close()
        print(f"{mode:5s} num_envs={n} dt_control={dtc:g} s: {dt * 1e6:8.1f} us wall and "
              f"{cpu * 1e6:8.1f} us CPU per vector step")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
