"""The belt fit trial of docs/identify.md ("A compliant axis"): an excite experiment on a
compliant base, logged from tests/oracle_belt.py, fitted by twin.studies.identify.

    PYTHONPATH=. python tools/belt_identify_trial.py --dur 1.5
    PYTHONPATH=. python tools/belt_identify_trial.py --dur 1.5 --kstart 1.1e4   # fit from 1.1e4
    PYTHONPATH=. python tools/belt_identify_trial.py --dur 1.5 --seed 2         # other noise
"""
import sys, time, math, dataclasses
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import numpy as np
from tests import oracle, oracle_belt
from twin.core.params import PlantParams
from twin.core.plant import Plant
from twin.core.scenario import Scenario, from_dict
from twin.studies.excite import design
from twin.studies.identify_log import Log

J_G_REST = 0.07908 + 0.525368 + 0.189
TRUTH = {"mu": 0.13, "J_s": 7.5, "load_mass": 23.0, "viscous": 4.0}
NOISE = 1e-5

def make(duration=3.0, k=1.2e4, c=0.8, k_base=1e4, c_base=1.0, seed=1, noise=NOISE):
    base_plant = dict(TRUTH, belt_stiffness=k_base, belt_damping=c_base)
    plant = Plant(PlantParams(**base_plant))
    exp = design(duration, plant=plant)
    sched = exp["controller"]["torque"]
    dt = exp["sim"]["dt_control"]
    t0 = time.perf_counter()
    sol = oracle_belt.solve(sched, duration, mu=TRUTH["mu"], J_g=TRUTH["J_s"] + J_G_REST,
                            m=TRUTH["load_mass"], b=TRUTH["viscous"], k=k, c=c)
    t = np.arange(round(duration / dt) + 1) * dt
    o = sol(t)
    print(f"oracle {time.perf_counter()-t0:.1f}s dt={dt}", file=sys.stderr)
    rng = np.random.default_rng(seed)
    th = o["theta"] + rng.normal(0, noise, len(t))
    tau = oracle.torque_at(sched, t + 1e-12)
    log = Log(t, tau, th, None, 0.0, "log", o["motor_angle"], o["motor_velocity"])
    base = from_dict({"name": "b", "plant": base_plant})
    return log, base, o, exp


def trial_log(seed=1, dur=1.5, k_base=1e4, c_base=1.0, mnoise=NOISE):
    """The trial's log and base: (Log, base Scenario, the noisy motor angle), the motor's noise
    drawn from seed 11 for seed 1, else seed + 100."""
    log, base, o, exp = make(dur, k_base=k_base, c_base=c_base, seed=seed)
    rng = np.random.default_rng(11 if seed == 1 else seed + 100)
    return log, base, o["motor_angle"] + rng.normal(0, mnoise, log.n)


if __name__ == "__main__":
    import argparse
    from twin.studies.identify import identify
    ap = argparse.ArgumentParser()
    ap.add_argument("--dur", type=float, default=1.5)
    ap.add_argument("--names", default="belt_stiffness,belt_damping")
    ap.add_argument("--kb", type=float, default=1e4)
    ap.add_argument("--cb", type=float, default=1.0)
    ap.add_argument("--mnoise", type=float, default=1e-5)
    ap.add_argument("--nomotor", action="store_true")
    ap.add_argument("--window", type=float, default=None)
    ap.add_argument("--t0", type=float, default=0.0)
    ap.add_argument("--t1", type=float, default=None)
    ap.add_argument("--rigidbase", default="truth")
    ap.add_argument("--kstart", type=float, default=None, help="the fit's start k (default: --kb)")
    ap.add_argument("--seed", type=int, default=1, help="noise draw (θ: this seed; motor: 11 for 1, else seed + 100)")
    a = ap.parse_args()
    log, base, ph = trial_log(a.seed, a.dur, a.kb, a.cb, a.mnoise)
    sel = (log.t >= a.t0 - 1e-12) & (log.t <= (a.t1 if a.t1 else 1e9) + 1e-12)
    log = Log(log.t[sel] - log.t[sel][0], log.tau_m[sel], log.theta[sel], None, 0.0, "log",
              None if a.nomotor else ph[sel], None if a.nomotor else log.motor_velocity[sel])
    if a.rigidbase == "model":
        base = from_dict({"name": "b", "plant": {"belt_stiffness": a.kb, "belt_damping": a.cb}})
    if a.kstart is not None:
        base = from_dict({"name": "b", "plant": {**base.plant.overrides(), "belt_stiffness": a.kstart}})
    names = tuple(a.names.split(","))
    t0 = time.perf_counter()
    r = identify(log, names, base, a.window)
    rm = "-" if r.rms_motor_rad is None else f"{r.rms_motor_rad:.3g}"
    print(f"n={log.n} windows={len(r.windows)} wall={time.perf_counter()-t0:.1f}s nfev={r.nfev} njev={r.njev} rms={r.rms_residual_rad:.3g} rms_motor={rm} noise={r.noise_rad:.3g} {r.status}")
    for n in names:
        print(f"  {n}: {r.value[n]:.8g} [{r.ci95[n][0]:.8g}, {r.ci95[n][1]:.8g}] ident={r.identifiable[n]}")
