"""The physics-step table of docs/model.md ("A compliant belt"): θ of the twin against the
independent oracle (tests/oracle_belt.py) on a stick-slip schedule, per belt stiffness and
dt_physics. Run from the source tree: PYTHONPATH=. python tools/belt_step_table.py"""
import numpy as np, math
from twin.core.runner import simulate
from tests import oracle_belt
S = [(0.0, 5.0), (0.3, -8.0), (0.6, -1.0), (0.8, 3.0)]
for k in (1e4, 1e5):
    c = 2 * 0.3 * math.sqrt(k * 0.019825)
    sol = oracle_belt.solve(S, 1.0, k=k, c=c)
    fr = max(oracle_belt.two_mass(m, k=k)["f_r"] for m in ("fwd", "back"))
    for dt in (1e-3, 5e-4, 2e-4, 1e-4, 5e-5):
        sc = {"name": "belt", "sim": {"duration": 1.0, "dt_physics": dt},
              "controller": {"kind": "open_loop", "torque": [list(r) for r in S]},
              "sensors": {"encoder_step_deg": 0}, "plant": {"belt_stiffness": k, "belt_damping": c}}
        try:
            r = simulate(sc)
        except Exception as e:
            print(k, dt, "refused"); continue
        o = sol(r.t)
        print(f"k={k:g} c={c:.3g} f_r={fr:.1f} Hz dt={dt:g} w*dt={2*math.pi*fr*dt:.3f} status={r.status} err={np.max(np.abs(r.theta-o['theta'])):.2e}")
