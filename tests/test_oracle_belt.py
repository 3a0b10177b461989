"""Tests of the compliant-belt oracle (tests/oracle_belt.py) against things that do not depend
on its own integration: the rigid oracle as k → ∞, the energy balance, the closed-form winding
of the belt while the axis is stuck, and the split of Table 4's inertias at the belt."""

import math

import numpy as np
import pytest

try:                                   # tests/ as a package or as a plain directory
    from tests import oracle, oracle_belt
    from tests.conftest import A, I_B, I_WG, J_B1, J_B2, J_E, J_M, J_W0, MGD
except ImportError:                    # pragma: no cover
    import oracle
    import oracle_belt
    from conftest import A, I_B, I_WG, J_B1, J_B2, J_E, J_M, J_W0, MGD

# lowered, raised, stopped and held (fwd, back, stuck, stops) in one second
RAISE_LOWER_HOLD = [(0.0, 5.0), (0.3, -8.0), (0.6, -1.0), (0.8, 3.0)]
T_END = 1.0


def damping(k, zeta=0.3):
    """Belt damping (Nm s/rad) of damping ratio ζ on the motor inertia: 2ζ√(k J_1)."""
    return 2.0 * zeta * math.sqrt(k * oracle_belt.derived()["J_1"])


def test_inertias_split_at_the_belt_add_up_to_the_rigid_A():
    d = oracle_belt.derived()
    assert d["J_1"] == pytest.approx(J_M + J_E + J_B1, rel=1e-14)
    assert d["A_2"] == pytest.approx((J_W0 + J_B2) * I_WG, rel=1e-14)
    assert d["A"] == pytest.approx(A, rel=1e-14)


def test_two_mass_formula_numbers():
    tm = oracle_belt.two_mass("fwd", k=1e4)
    d = oracle_belt.derived(k=1e4)
    J_2 = (d["A_2"] + d["C1"] * d["J_g"]) / (I_B ** 2 * I_WG)
    assert tm["J_2"] == pytest.approx(J_2, rel=1e-14)
    assert tm["f_a"] < tm["f_r"]
    assert tm["f_r"] == pytest.approx(math.sqrt(1e4 * (1 / d["J_1"] + 1 / J_2)) / 2 / math.pi)


def test_stuck_axis_winds_the_belt_in_closed_form_and_starts_at_the_band_edge():
    """From rest, τ_m = 5 Nm beyond the band: while stuck J_1 δ̈ = τ_m − k δ, δ = (τ_m/k)(1 −
    cos ω_1 t); the axis starts when i_b τ_s = i_b k δ reaches −C1 τ_l... here the raising
    edge is −C1·τ_l < 0 and τ_m > 0 pushes towards the lowering edge −C2·τ_l > 0."""
    k, tau_m = 1e4, 5.0
    sol = oracle_belt.solve([(0.0, tau_m)], 0.05, k=k)
    d = oracle_belt.derived(k=k)
    hi = -d["C2"] * MGD                          # the lowering edge (Nm at the worm)
    w1 = math.sqrt(k / d["J_1"])
    t_start = math.acos(1.0 - hi / (I_B * tau_m)) / w1
    starts = sol.times("start")
    assert starts and starts[0] == pytest.approx(t_start, rel=1e-9, abs=1e-12)
    t = np.linspace(0.0, 0.999 * t_start, 50)
    s = sol(t)
    np.testing.assert_array_equal(s["theta"], 0.0)
    np.testing.assert_allclose(s["delta"], tau_m / k * (1 - np.cos(w1 * t)), rtol=1e-8,
                               atol=1e-12)
    assert sol(np.array([t_start * 1.5]))["mode"] == ["back"]    # lowered, gear drives
    assert sol(np.array([t_start * 1.5]))["theta_dot"][0] > 0


@pytest.mark.parametrize("c", [0.0, 0.5])
def test_energy_balance(c):
    sol = oracle_belt.solve(RAISE_LOWER_HOLD, T_END, k=3e3, c=c)
    e = oracle_belt.energy_terms(sol)
    assert {"stop", "start"} <= {kind for _, kind in sol.events}
    assert e["mesh"] > 0 and e["motor"] != 0
    residual = e["delta_E"] - (e["motor"] - e["damping"] - e["mesh"] + e["external"])
    scale = abs(e["motor"]) + e["mesh"] + e["damping"]
    assert abs(residual) <= 1e-7 * scale, e


def test_stiff_belt_approaches_the_rigid_oracle():
    """k → ∞ (at a fixed damping ratio) gives eq. 1 with A = A_2 + J_1 i_b² i_wg: the error in
    θ shrinks like 1/√k: the winding of the belt before the axis starts takes a time ∝ 1/ω_1
    = √(J_1/k), and the trajectory is shifted by it."""
    t = np.linspace(0.0, T_END, 501)
    rigid, _, _ = oracle.exact_solution(RAISE_LOWER_HOLD, t)
    errs = []
    for k in (1e4, 1e5, 1e6):
        th = oracle_belt.solve(RAISE_LOWER_HOLD, T_END, k=k, c=damping(k))(t)["theta"]
        errs.append(float(np.max(np.abs(th - rigid))))
    assert errs[0] < 1e-3
    assert errs[1] < errs[0] / 2.5 and errs[2] < errs[1] / 2.5, errs     # √10 = 3.16
    assert errs[2] < 2e-6, errs
