"""Closed loop against an independent simulation of eq. 1.

The reference loop here shares no code with the twin: the plant is the oracle's exact
event-driven integration of eq. 1 (tests/oracle.py, written from docs/model.md), stepped one
control period at a time with the torque held (zero-order hold), and the TSMC with saturation
is written out again below from docs/controllers.md with the numbers of docs/model.md typed in.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.core.runner import simulate

try:                                   # tests/ as a package or as a plain directory
    from tests import oracle
    from tests.conftest import A, I_B, J_G, MGD, PRINTED, TORQUE_LIMIT, mesh_c1
except ImportError:                    # pragma: no cover
    import oracle
    from conftest import A, I_B, J_G, MGD, PRINTED, TORQUE_LIMIT, mesh_c1

# Table 4, and docs/model.md's formulas for the derived values (exactly, not the rounded figures)
C1 = mesh_c1()
G1 = 1.0 / (A + C1 * J_G)
assert abs(G1 - PRINTED["g1"]) < 5e-7 and abs(A - PRINTED["A"]) < 5e-6   # docs/model.md's figures
C, K, DELTA = 15.0, 5.0, 0.05          # docs/controllers.md, TSMC
LIMIT = TORQUE_LIMIT                   # Nm, the motor's static torque
DT = 0.01                              # s, control period


def tsmc_sat_torque(theta, theta_dot, t, amp=0.5, omega=math.pi):
    """u = g1⁻¹[−c ė − f + ẍ_d − k sat(s/Δ)], f = τ̂_l/J_g; τ_m = (u + (A/J_g) τ̂_l)/i_b."""
    xd, xdd, xddd = amp * math.sin(omega * t), amp * omega * math.cos(omega * t), \
        -amp * omega ** 2 * math.sin(omega * t)
    e, ed = theta - xd, theta_dot - xdd
    s = C * e + ed
    tau_l = MGD * math.cos(theta)
    u = (-C * ed - tau_l / J_G + xddd - K * max(-1.0, min(1.0, s / DELTA))) / G1
    return max(-LIMIT, min(LIMIT, (u + A / J_G * tau_l) / I_B))


def reference_loop(x0, duration):
    th, w = x0
    out = [(th, w)]
    for k in range(round(duration / DT)):
        tau = tsmc_sat_torque(th, w, k * DT)
        a, b, _ = oracle.exact_solution([(0.0, tau)], [DT], x0=(th, w))
        th, w = float(a[0]), float(b[0])
        out.append((th, w))
    return np.array(out)


@pytest.mark.parametrize("x0", [(0.5, 0.0), (0.0, 0.0)])
def test_tsmc_sat_closed_loop_matches_an_independent_simulation(x0):
    duration = 3.0
    ref = reference_loop(x0, duration)
    r = simulate({
        "name": "closed-loop-check",
        "sim": {"duration": duration, "dt_control": DT, "x0": list(x0)},
        "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi},
        "controller": {"kind": "tsmc_sat", "c": C, "k": K, "delta": DELTA},
        "sensors": {"encoder_step_deg": 0.0, "velocity": "ideal"},
    })
    n_sub = round(DT / r.scenario.sim.dt_physics)
    twin = np.column_stack([r.theta[::n_sub], r.theta_dot[::n_sub]])
    assert twin.shape == ref.shape
    # the loop is closed (errors would feed back), the torque saturates early on, and the
    # mesh switches fwd/back every half period: agreement to 1e-9 rad means the same plant
    # (measured: 2e-12 rad, 3e-11 rad/s over 3 s)
    assert np.max(np.abs(twin[:, 0] - ref[:, 0])) < 1e-9
    assert np.max(np.abs(twin[:, 1] - ref[:, 1])) < 1e-8
    assert set(r.mode_names) >= {"fwd", "back"}
    assert np.max(np.abs(r.tau_m)) == pytest.approx(LIMIT) if x0[0] else True
