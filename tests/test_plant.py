"""The MuJoCo plant (twin/core/plant.py): parameter overrides go through the MJCF and change what
the docs/model.md formulas say they change, the load block sits where MuJoCo's own gravity gives
τ_l = m g d cos θ, the per-mode gains reproduce eq. 1, and the mesh options behave."""

from __future__ import annotations

import copy
import functools
import math
import warnings

import mujoco
import numpy as np
import pytest

from twin.core import inertia
from twin.core.params import PlantParams
from twin.core.plant import Plant
from twin.core.runner import simulate
from twin.core.wormgear import BACK, FWD, STUCK, EnergyCreatingMeshWarning

try:                                   # tests/ as a package or as a plain directory
    from tests import oracle
    from tests.conftest import (D, G, I_B, I_WG, J_B1, J_B2, J_E, J_G, J_M, J_W, J_W0, M, MGD,
                                MU_S, PRINTED, TORQUE_LIMIT)
except ImportError:                    # pragma: no cover
    import oracle
    from conftest import (D, G, I_B, I_WG, J_B1, J_B2, J_E, J_G, J_M, J_W, J_W0, M, MGD, MU_S,
                          PRINTED, TORQUE_LIMIT)

I_BLOCK = 0.0626                       # the block's own inertia about its COM (MJCF diaginertia)
TOL = 1e-6
SCHEDULE = [(0.0, -6.0), (0.8, 0.0), (2.0, 4.0), (3.0, -3.5), (4.2, 0.5)]   # fwd, back, stuck


def scenario(schedule, plant=None, duration=5.0, x0=(0.0, 0.0)) -> dict:
    return {"name": "plant", "sim": {"duration": duration, "x0": list(x0)},
            "controller": {"kind": "open_loop", "torque": [list(map(float, r)) for r in schedule]},
            "sensors": {"encoder_step_deg": 0}, "plant": dict(plant or {})}


def derived_of(plant: dict) -> dict:
    """r.derived of a short run with these [plant] overrides (through scenario + MJCF)."""
    return simulate(scenario([(0.0, 0.0)], plant, duration=0.01)).derived


@functools.lru_cache(maxsize=1)
def default_derived() -> dict:
    return derived_of({})


def max_err_vs_oracle(plant: dict, oracle_kw: dict, schedule=SCHEDULE, x0=(0.0, 0.0)):
    r = simulate(scenario(schedule, plant, x0=x0))
    assert r.status == "ok", r.message
    th, _, modes = oracle.exact_solution(schedule, r.t, x0=x0, **oracle_kw)
    return float(np.max(np.abs(r.theta - th))), r, modes


# --- defaults from the MJCF ----------------------------------------------------------------

def test_default_plant_derived_values_match_model_md():
    d = default_derived()
    assert d["J_w"] == pytest.approx(0.108463, rel=1e-6)
    assert d["J_g"] == pytest.approx(PRINTED["J_g"], rel=1e-12)
    assert d["A"] == pytest.approx(PRINTED["A"], rel=1e-6)
    assert d["C1"] == pytest.approx(PRINTED["C1"], rel=1e-5)
    assert d["C2"] == pytest.approx(PRINTED["C2"], rel=3e-5)
    assert d["C0"] == pytest.approx(0.019442, rel=2e-5)
    assert d["g1"] == pytest.approx(PRINTED["g1"], rel=1e-5)
    assert d["g2"] == pytest.approx(PRINTED["g2"], rel=1e-5)
    assert (d["i_b"], d["i_wg"], d["mu"], d["mesh"]) == (I_B, I_WG, MU_S, "paper")
    assert (d["load_mass"], d["load_arm"], d["gravity"]) == pytest.approx((M, D, G))
    assert d["torque_limit"] == TORQUE_LIMIT


# --- inertia overrides go through the MJCF --------------------------------------------------

def test_J_s_override_raises_J_g_by_exactly_1_32():
    d = derived_of({"J_s": 7.92})                 # 6.60 + 20 %
    assert d["J_g"] - default_derived()["J_g"] == pytest.approx(1.32, abs=1e-12)
    assert d["J_w"] == default_derived()["J_w"]


def test_J_s_override_is_the_compiled_spindle_box_inertia():
    p = Plant(PlantParams(J_s=7.92))
    assert inertia.spin_inertia(p.full_model, "spindle_box", axis=(0, 1, 0)) == pytest.approx(7.92,
                                                                                          rel=1e-12)
    assert p.derived.J_g == pytest.approx(J_G + 1.32, rel=1e-12)


def test_J_m_override_changes_J_w_by_delta_J_m_times_i_b_squared():
    dJ = 0.0214 - 178e-4                           # J_m + 20 %
    d = derived_of({"J_m": 0.0214})
    base = default_derived()
    assert d["J_w"] - base["J_w"] == pytest.approx(dJ * I_B ** 2, abs=1e-12)
    assert d["A"] - base["A"] == pytest.approx(dJ * I_B ** 2 * I_WG, abs=1e-10)
    assert d["J_g"] == base["J_g"]


def test_J_w0_override_changes_J_w_one_to_one():
    d = derived_of({"J_w0": 0.02})
    assert d["J_w"] - default_derived()["J_w"] == pytest.approx(0.02 - J_W0, abs=1e-12)


# --- the load block --------------------------------------------------------------------------

def _gravity_torque_of_block(model, theta: float, mass: float) -> float:
    """MuJoCo's own gravity torque of the block on the A-axis: a copy of the model with the
    block given ``mass``, gravity enabled and no gravity compensation."""
    m = copy.deepcopy(model)
    blk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "load_block")
    m.body_mass[blk] = mass
    m.body_gravcomp[blk] = 0.0
    m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
    d = mujoco.MjData(m)
    d.qpos[0], d.qvel[0] = theta, 0.0
    mujoco.mj_forward(m, d)
    return -float(d.qfrc_bias[0])


@pytest.mark.parametrize("arm", [0.5, 0.4, 0.65])
def test_load_arm_override_moves_block_so_gravity_gives_m_g_d_cos_theta(arm):
    p = Plant(PlantParams(load_arm=arm))
    assert inertia.load_arm(p.full_model) == pytest.approx(arm, abs=1e-12)
    assert p.derived.load_arm == pytest.approx(arm)
    for theta in (0.0, 0.3, -1.2, 0.5):
        assert _gravity_torque_of_block(p.full_model, theta, M) == pytest.approx(
            M * G * arm * math.cos(theta), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("mode", [FWD, BACK])
@pytest.mark.parametrize("params,m,dd", [({"load_arm": 0.4}, M, 0.4),
                                         ({"load_mass": 30.0}, 30.0, D),
                                         ({}, M, D)])
def test_injected_load_torque_gives_eq1_acceleration(params, m, dd, mode):
    """In a moving mode with no motor torque MuJoCo's θ̈ equals eq. 1's C τ_l/(A + C J_g)
    with τ_l = m g d' cos θ: the `load` actuator injects the block's torque at its new place."""
    p = Plant(PlantParams(**params))
    od = oracle.derived()
    c = od["C1"] if mode == FWD else od["C2"]
    for theta in (0.0, 0.7, -1.0):
        p.reset(theta, 0.0)
        p.set_mode(mode)
        p.data.ctrl[:] = 0.0
        mujoco.mj_forward(p.model, p.data)
        tau_l = m * G * dd * math.cos(theta)
        assert p.data.qacc[p.dof] == pytest.approx(c * tau_l / (od["A"] + c * od["J_g"]),
                                                   rel=1e-9, abs=1e-12)


def test_motor_torque_gives_eq1_acceleration():
    p = Plant()
    od = oracle.derived()
    for mode, c in ((FWD, od["C1"]), (BACK, od["C2"])):
        p.reset(0.3, 0.0)
        p.set_mode(mode)
        p.data.ctrl[p.i_motor] = 7.0
        mujoco.mj_forward(p.model, p.data)
        tau_b = 2.0 * 7.0
        expect = (tau_b + c * M * G * D * math.cos(0.3)) / (od["A"] + c * od["J_g"])
        assert p.data.qacc[p.dof] == pytest.approx(expect, rel=1e-9)
    p.reset(0.3, 0.0)
    p.set_mode(STUCK)
    p.data.ctrl[p.i_motor] = 7.0
    mujoco.mj_forward(p.model, p.data)
    assert p.data.qacc[p.dof] == 0.0


def test_load_arm_override_trajectory_matches_oracle():
    err, r, modes = max_err_vs_oracle({"load_arm": 0.4}, {"d": 0.4})
    assert set(modes) == {"fwd", "back", "stuck"}
    assert err <= TOL


def test_load_mass_override_trajectory_matches_oracle():
    err, r, modes = max_err_vs_oracle({"load_mass": 30.0}, {"m": 30.0})
    assert r.derived["load_mass"] == 30.0
    assert r.derived["J_g"] == default_derived()["J_g"]       # mass kept out of the dynamics
    assert err <= TOL


@pytest.mark.parametrize("plant,okw", [
    ({"gravity": 9.0}, {"g": 9.0}),
    ({"mu": 0.2}, {"mu": 0.2}),
    ({"i_b": 3.0}, {"i_b": 3.0, "J_w": J_W0 + J_B2 + (J_M + J_E + J_B1) * 3.0 ** 2}),
    ({"J_s": 7.92}, {"J_g": J_G + 1.32}),
    ({"viscous": 12.0, "mesh": "consistent"}, {"b": 12.0, "mesh": "consistent"}),
], ids=["gravity", "mu", "i_b", "J_s", "viscous-consistent"])
def test_other_overrides_trajectory_matches_oracle(plant, okw):
    err, _, _ = max_err_vs_oracle(plant, okw)
    assert err <= TOL


def test_load_inertia_adds_m_d2_plus_block_inertia_to_J_g():
    d = derived_of({"load_inertia": True})
    assert d["J_g"] - default_derived()["J_g"] == pytest.approx(
        M * D ** 2 + I_BLOCK, abs=1e-9)         # 5.0626 kg m²


def test_load_inertia_with_moved_block_adds_m_d_new_squared():
    d = derived_of({"load_inertia": True, "load_arm": 0.4})
    assert d["J_g"] - default_derived()["J_g"] == pytest.approx(
        M * 0.4 ** 2 + I_BLOCK, abs=1e-9)           # 3.2626 kg m²


def test_load_inertia_stuck_run_stays_exactly_stuck():
    """The block keeps its mass (gravity and gravcomp on it) but the held axis must not move."""
    r = simulate(scenario([(0.0, 0.0)], {"load_inertia": True}, duration=3.0, x0=(0.3, 0.0)))
    assert r.status == "ok"
    assert np.all(r.theta == 0.3) and np.all(r.theta_dot == 0.0)
    assert np.all(r.mode == STUCK)


def test_load_inertia_trajectory_matches_oracle_with_heavier_J_g():
    err, _, modes = max_err_vs_oracle({"load_inertia": True},
                                      {"J_g": J_G + M * D ** 2 + I_BLOCK})
    assert set(modes) == {"fwd", "back", "stuck"}
    assert err <= TOL


# --- mesh options ------------------------------------------------------------------------

def test_consistent_mesh_derived_values():
    d = derived_of({"mesh": "consistent"})
    base = default_derived()
    k = 1.0 / (base["C0"] * I_WG)
    assert d["C0"] == pytest.approx(1.0 / I_WG, rel=1e-14)
    assert d["C1"] == pytest.approx(base["C1"] * k, rel=1e-14)
    assert d["C2"] == pytest.approx(base["C2"] * k, rel=1e-14)
    assert d["mesh"] == "consistent"


def test_consistent_mesh_trajectory_matches_oracle():
    err, _, modes = max_err_vs_oracle({"mesh": "consistent"}, {"mesh": "consistent"},
                                      schedule=[(0.0, 5.0), (1.0, -8.0), (2.0, -1.0),
                                                (3.0, 3.0), (3.6, -0.5)])
    assert set(modes) == {"fwd", "back", "stuck"}
    assert err <= TOL


def test_consistent_lossless_mesh_conserves_energy():
    """μ = 0, consistent mesh: the loss is zero to rounding and the mechanical energy
    ½ (J_g + J_w i_wg²) θ̇² − m g d sin θ stays constant."""
    r = simulate(scenario([(0.0, 0.0)], {"mesh": "consistent", "mu": 0.0}, duration=3.0))
    assert np.max(np.abs(r.p_loss)) <= 1e-9
    d = r.derived
    J = d["J_g"] + d["J_w"] * d["i_wg"] ** 2
    E = 0.5 * J * r.theta_dot ** 2 - M * G * D * np.sin(r.theta)
    assert np.ptp(E) <= 1e-6 * (1.0 + np.max(np.abs(E)))


def test_energy_creating_mesh_warning_for_paper_mesh_mu_001():
    with pytest.warns(EnergyCreatingMeshWarning):
        Plant(PlantParams(mu=0.01))
    with pytest.warns(EnergyCreatingMeshWarning):
        simulate(scenario([(0.0, 0.0)], {"mu": 0.01}, duration=0.01))


def test_no_warning_for_self_locking_or_consistent_mesh():
    with warnings.catch_warnings():
        warnings.simplefilter("error", EnergyCreatingMeshWarning)
        Plant(PlantParams())
        Plant(PlantParams(mu=0.01, mesh="consistent"))
        Plant(PlantParams(mu=0.0, mesh="consistent"))


def test_the_stepped_model_is_the_full_model_with_static_bodies_fused():
    """The runner steps a fusestatic compile of the same MJCF: same joint, same inertia about
    it, same load torque; only the body count differs."""
    p = Plant(PlantParams())
    full, fused = p.full_model, p.model
    assert fused.nbody < full.nbody and fused.nv == full.nv == 1
    for theta in (-1.2, 0.0, 0.4):
        d = mujoco.MjData(fused)
        d.qpos[0] = theta
        p.set_mode(1)                                   # fwd gains
        mujoco.mj_forward(fused, d)
        qM = np.zeros((1, 1))
        mujoco.mj_fullM(fused, d, qM)
        assert qM[0, 0] == pytest.approx(p.derived.J_g + fused.dof_armature[0], rel=1e-12)
        # the load actuator alone: m g d cos θ times the fwd load gain
        k_l = p.M * p.gear.C1 / (p.gear.A + p.gear.C1 * p.gear.J_g)
        d.ctrl[:] = 0.0
        mujoco.mj_forward(fused, d)
        assert d.qfrc_actuator[0] == pytest.approx(
            k_l * MGD * math.cos(theta), rel=1e-9, abs=1e-9)
