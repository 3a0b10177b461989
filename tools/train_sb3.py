"""SAC (Stable-Baselines3) learns to track a sine on AAxis-v0: the learning curve.

Not part of the test suite, nor of the project's dependencies: run it from a separate virtual
environment holding torch and stable-baselines3 (docs/gym.md says how), e.g.

    PYTHONPATH=. nice -n 10 /work/venv-rl/bin/python tools/train_sb3.py --steps 20000

The task (TASK): x_d = 0.3 sin(πt) rad from rest at θ = 0, 4 s (400 control periods of
0.01 s), the paper's plant, encoder and velocity estimate; the environment's reward (−|θ − x_d|
per period, the error bound for each period lost when θ leaves the range [−120°, +30°]). The
paper's own sine (0.5 rad from 0.5 rad) runs within 0.024 rad of the +30° end: the paper's
controllers overshoot it (docs/gym.md).

Every ``--eval-every`` steps the deterministic policy runs one whole episode; its mean and
largest |θ − x_d| (rad), its length (periods) and return are written to ``--csv`` and drawn in
``--png``.
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC

import twin.faces.gym as tg

ROOT = Path(__file__).resolve().parents[1]
AMPLITUDE = 0.3     # rad
TASK = {"name": "gym-sine", "sim": {"duration": 4.0, "x0": [0.0, 0.0]},
        "reference": {"kind": "sine", "amplitude": AMPLITUDE, "omega": math.pi}}


def errors_seen(env):
    """The observation as the tracking error and the reference: [x_d − θ_enc, ẋ_d − θ̇_est, x_d,
    ẋ_d, ẍ_d] / scale (rad, rad/s, rad/s²; the scale makes each of order 1). The same
    information as AAxis-v0's observation, in the coordinates a tracking law is linear in."""
    scale = np.array([AMPLITUDE, AMPLITUDE * math.pi, AMPLITUDE, AMPLITUDE * math.pi,
                      AMPLITUDE * math.pi ** 2], dtype=np.float32)
    bound = np.full(5, np.inf, dtype=np.float32)

    def shift(o):
        return (np.array([o[2] - o[0], o[3] - o[1], o[2], o[3], o[4]], dtype=np.float32)
                / scale)
    return gym.wrappers.TransformObservation(env, shift, gym.spaces.Box(-bound, bound))


def evaluate(model, env) -> dict:
    """One deterministic episode: mean and max |θ − x_d| (rad) over its periods, its length."""
    obs, _ = env.reset(seed=0)
    errs, ret = [], 0.0
    while True:
        a, _ = model.predict(obs, deterministic=True)
        obs, r, term, trunc, info = env.step(a)
        ret += r
        xd = AMPLITUDE * math.sin(math.pi * info["t"])
        errs.append(abs(info["theta"] - xd))
        if term or trunc:
            break
    return {"mean_err": float(np.mean(errs)), "max_err": float(np.max(errs)),
            "final_err": float(np.mean(errs[-100:])), "length": len(errs), "return": ret}


def baselines() -> dict:
    """Mean |θ − x_d| (rad) of two fixed laws on the same task: no torque (the self-locking
    gear holds θ = 0), and a PD of 400 Nm/rad, 40 Nm·s/rad on the encoder and the estimate."""
    env = gym.make(tg.ENV_ID, scenario=TASK)
    out = {}
    for name, law in (("no torque", lambda o: 0.0),
                      ("PD 400 Nm/rad, 40 Nm·s/rad", lambda o: 400.0 * (o[2] - o[0])
                       + 40.0 * (o[3] - o[1]))):
        obs, _ = env.reset(seed=0)
        errs = []
        while True:
            obs, _, term, trunc, info = env.step(np.array([law(obs) / 50.0], dtype=np.float32))
            errs.append(abs(info["theta"] - AMPLITUDE * math.sin(math.pi * info["t"])))
            if term or trunc:
                break
        out[name] = float(np.mean(errs))
    return out


def plot(rows: list[dict], png: Path, base: dict | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    steps = [r["steps"] for r in rows]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    a1.semilogy(steps, [r["mean_err"] for r in rows], "o-", label="mean |θ − x_d|")
    a1.semilogy(steps, [r["final_err"] for r in rows], "s--", label="mean over its last 1 s")
    for (name, err), style in zip((base or {}).items(), (":", "-.")):
        a1.axhline(err, color="gray", linestyle=style, label=f"{name}: {err:.3f} rad")
    a1.set_ylabel("tracking error (rad)")
    a1.legend()
    a1.grid(True, which="both", alpha=0.3)
    a1.set_title("SAC on AAxis-v0 (x_d = 0.3 sin(πt) rad, 4 s episodes): deterministic "
                 "evaluation", fontsize=10)
    a2.plot(steps, [r["length"] for r in rows], "o-")
    a2.set_ylabel("episode length (periods of 400)")
    a2.set_xlabel("training steps (control periods of 0.01 s)")
    a2.grid(True, alpha=0.3)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(png)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=15000, help="training steps (control periods)")
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=3e-4, help="SAC's learning rate")
    p.add_argument("--csv", type=Path, default=ROOT / "docs" / "figures" / "gym_sac_curve.csv")
    p.add_argument("--png", type=Path, default=ROOT / "docs" / "figures" / "gym_sac_curve.png")
    p.add_argument("--replot", action="store_true", help="only draw --png from --csv")
    a = p.parse_args(argv)
    base = baselines()
    print(base)
    if a.replot:
        with open(a.csv, newline="", encoding="utf-8") as f:
            rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
        plot(rows, a.png, base)
        return 0
    torch.set_num_threads(1)
    env, ev = (errors_seen(gym.make(tg.ENV_ID, scenario=TASK)) for _ in range(2))
    # small networks and batches: a few minutes of one (shared) CPU core; the entropy
    # coefficient starts at 0.1 (the default 1 outweighs rewards of a few tenths of a rad)
    model = SAC("MlpPolicy", env, seed=a.seed, learning_starts=1000, batch_size=128,
                ent_coef="auto_0.1", learning_rate=a.lr, policy_kwargs={"net_arch": [64, 64]},
                verbose=0)
    rows = [{"steps": 0, **evaluate(model, ev), "seconds": 0.0, "cpu_seconds": 0.0}]
    t0, c0 = time.perf_counter(), time.process_time()
    print(rows[-1])
    while rows[-1]["steps"] < a.steps:
        model.learn(a.eval_every, reset_num_timesteps=False)
        rows.append({"steps": model.num_timesteps, **evaluate(model, ev),
                     "seconds": time.perf_counter() - t0,
                     "cpu_seconds": time.process_time() - c0})
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in rows[-1].items()},
              flush=True)
        save(rows, a.csv, a.png, base)   # after every evaluation: an interrupted run keeps it
    print(f"wrote {a.csv} and {a.png}")
    return 0


def save(rows: list[dict], csv_path: Path, png: Path, base: dict) -> None:
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = csv_path.with_suffix(".tmp.csv")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(csv_path)
    plot(rows, png, base)


if __name__ == "__main__":
    raise SystemExit(main())
