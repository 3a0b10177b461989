"""Checks of the MJCF (models/a_axis) and of twin.core.inertia, against Table 4 typed in here."""

from __future__ import annotations

import copy
import functools
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.core import inertia

try:                                   # tests/ as a package or as a plain directory
    from tests.conftest import (ALPHA_DEG, D, G, I_B, I_WG, J_B1, J_B2, J_C, J_E, J_F, J_G0, J_M,
                                J_S, J_W0, JOINT_RANGE_DEG, LAMBDA_DEG, M, MU_S, PRINTED, R_G, R_W,
                                TORQUE_LIMIT)
except ImportError:                    # pragma: no cover
    from conftest import (ALPHA_DEG, D, G, I_B, I_WG, J_B1, J_B2, J_C, J_E, J_F, J_G0, J_M, J_S,
                          J_W0, JOINT_RANGE_DEG, LAMBDA_DEG, M, MU_S, PRINTED, R_G, R_W,
                          TORQUE_LIMIT)

MODEL_DIR = Path(__file__).resolve().parent.parent / "models" / "a_axis"

# Table 4 of Zhao, Shi & Huang (2016), kg m² (tests/conftest.py), by the MJCF body of each part:
# the independent numbers the model must match.
TABLE4 = {"worm": J_W0, "big_pulley": J_B2, "motor_rotor": J_M, "expansion_sleeve": J_E,
          "small_pulley": J_B1, "gear": J_G0, "spindle_box": J_S, "support_shaft": J_C,
          "brake_fixed": J_F}
MOTOR_SIDE = ("worm", "big_pulley", "motor_rotor", "expansion_sleeve", "small_pulley")
GEAR_SIDE = ("gear", "spindle_box", "support_shaft", "brake_fixed")
THETA_MIN, THETA_MAX = (math.radians(x) for x in JOINT_RANGE_DEG)


@functools.lru_cache(maxsize=None)
def _model(name: str = "a_axis.xml") -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(MODEL_DIR / name))


def model() -> mujoco.MjModel:
    return copy.deepcopy(_model())


def _id(m, kind, name):
    i = mujoco.mj_name2id(m, kind, name)
    assert i >= 0, name
    return i


def _dof(m) -> int:
    return m.jnt_dofadr[_id(m, mujoco.mjtObj.mjOBJ_JOINT, "a_axis")]


@pytest.mark.parametrize("name", ["a_axis.xml", "scene.xml"])
def test_model_compiles_and_steps_without_warnings(name):
    m = _model(name)
    d = mujoco.MjData(m)
    d.ctrl[_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "motor")] = 1.0
    mujoco.mj_step(m, d, 100)
    counts = {mujoco.mjtWarning(i).name: d.warning[i].number for i in range(len(d.warning))}
    assert not any(counts.values()), counts
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))


def test_options_are_the_architecture_ones():
    m = _model()
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.opt.timestep == 0.005
    np.testing.assert_array_equal(m.opt.gravity, [0.0, 0.0, -G])
    assert m.nq == m.nv == 1


@pytest.mark.parametrize("kind, count", [
    (mujoco.mjtObj.mjOBJ_BODY, "nbody"), (mujoco.mjtObj.mjOBJ_JOINT, "njnt"),
    (mujoco.mjtObj.mjOBJ_GEOM, "ngeom"), (mujoco.mjtObj.mjOBJ_SITE, "nsite"),
    (mujoco.mjtObj.mjOBJ_ACTUATOR, "nu"), (mujoco.mjtObj.mjOBJ_SENSOR, "nsensor"),
    (mujoco.mjtObj.mjOBJ_NUMERIC, "nnumeric"),
])
def test_every_element_is_named(kind, count):
    m = _model("scene.xml")
    first = 1 if kind == mujoco.mjtObj.mjOBJ_BODY else 0   # the world body is "world"
    n = getattr(m, count)
    assert n > 0
    names = [mujoco.mj_id2name(m, kind, i) for i in range(first, n)]
    assert all(names), names
    assert len(set(names)) == len(names)


def test_geoms_never_collide():
    m = _model("scene.xml")
    assert not np.any(m.geom_contype) and not np.any(m.geom_conaffinity)


def test_names_of_the_architecture_exist():
    m = _model()
    O = mujoco.mjtObj
    for body in ("support", "locking_mechanism", "encoder_head", "motor_housing", "belt",
                 "gear", "spindle_box", "support_shaft", "brake_fixed", "encoder_scale",
                 "load_block", "worm", "big_pulley", "small_pulley", "expansion_sleeve",
                 "motor_rotor"):
        _id(m, O.mjOBJ_BODY, body)
    for site in ("axis_ref", "load_site"):
        _id(m, O.mjOBJ_SITE, site)
    for act in ("motor", "load", "cutting"):
        _id(m, O.mjOBJ_ACTUATOR, act)
    for sensor in ("theta", "theta_dot", "tau_m"):
        _id(m, O.mjOBJ_SENSOR, sensor)


def test_only_the_gear_moves():
    m = _model()
    gear = _id(m, mujoco.mjtObj.mjOBJ_BODY, "gear")
    j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, "a_axis")
    assert m.jnt_bodyid[j] == gear and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
    for b in ("spindle_box", "support_shaft", "brake_fixed", "encoder_scale", "load_block"):
        assert m.body_parentid[_id(m, mujoco.mjtObj.mjOBJ_BODY, b)] == gear, b
    for b in MOTOR_SIDE + ("support",):
        assert m.body_weldid[_id(m, mujoco.mjtObj.mjOBJ_BODY, b)] == 0, b   # static


def test_joint_axis_is_world_y_through_axis_ref():
    m = _model()
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, "a_axis")
    np.testing.assert_allclose(d.xaxis[j], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(d.xanchor[j], [0, 0, 1], atol=1e-15)
    s = _id(m, mujoco.mjtObj.mjOBJ_SITE, "axis_ref")
    np.testing.assert_allclose(d.site_xpos[s], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(d.site_xmat[s], np.eye(3).ravel(), atol=1e-15)


def test_joint_range_is_minus_120_to_plus_30_degrees():
    m = _model()
    j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, "a_axis")
    assert m.jnt_limited[j]
    np.testing.assert_allclose(m.jnt_range[j], [THETA_MIN, THETA_MAX], rtol=1e-15)


def test_motor_ctrlrange_is_50_nm():
    m = _model()
    a = _id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "motor")
    assert m.actuator_ctrllimited[a]
    np.testing.assert_array_equal(m.actuator_ctrlrange[a], [-TORQUE_LIMIT, TORQUE_LIMIT])
    assert m.actuator_gear[a, 0] == I_B * I_WG


def test_custom_numerics_present():
    m = _model()
    expected = {"i_b": I_B, "i_wg": I_WG, "alpha_deg": ALPHA_DEG, "lambda_deg": LAMBDA_DEG,
                "r_w": R_W, "r_g": R_G, "mu_s": MU_S}
    for name, value in expected.items():
        assert inertia.model_numeric(m, name) == value, name


def test_missing_names_raise_value_errors_that_name_them():
    m = _model()
    with pytest.raises(ValueError, match="nope"):
        inertia.model_numeric(m, "nope")
    with pytest.raises(ValueError, match="no_such_body"):
        inertia.spin_inertia(m, "no_such_body")


@pytest.mark.parametrize("body", MOTOR_SIDE)
def test_motor_side_spin_inertia_is_table4(body):
    assert inertia.spin_inertia(_model(), body) == pytest.approx(TABLE4[body], rel=1e-12)


@pytest.mark.parametrize("body", GEAR_SIDE)
def test_gear_side_spin_inertia_is_table4(body):
    got = inertia.spin_inertia(_model(), body, axis=(0.0, 1.0, 0.0))
    assert got == pytest.approx(TABLE4[body], rel=1e-12)


def test_inertias_are_physical():
    m = _model()
    for body in TABLE4:
        i = m.body_inertia[_id(m, mujoco.mjtObj.mjOBJ_BODY, body)]
        assert m.body_mass[_id(m, mujoco.mjtObj.mjOBJ_BODY, body)] > 0, body
        for k in range(3):   # triangle inequality of the principal moments
            assert i[k] <= i[(k + 1) % 3] + i[(k + 2) % 3], body


def test_worm_side_inertia_is_0_108463():
    expected = (TABLE4["worm"] + TABLE4["big_pulley"]
                + (TABLE4["motor_rotor"] + TABLE4["expansion_sleeve"] + TABLE4["small_pulley"])
                * I_B**2)
    assert expected == pytest.approx(PRINTED["J_w"], rel=1e-6)
    assert inertia.worm_side_inertia(_model(), I_B) == pytest.approx(expected, rel=1e-6)


def test_gear_side_inertia_is_7_393448():
    expected = (TABLE4["gear"] + TABLE4["spindle_box"] + TABLE4["support_shaft"]
                + TABLE4["brake_fixed"])
    assert expected == pytest.approx(PRINTED["J_g"], rel=1e-6)
    m = model()
    m.dof_armature[:] = 3.0          # must be ignored, as must the block
    assert inertia.gear_side_inertia(m) == pytest.approx(expected, rel=1e-6)
    assert m.dof_armature[0] == 3.0  # on a copy: the argument is untouched
    assert inertia.load_mass(m) == M


def test_load_block_mass_and_arm():
    m = _model()
    assert inertia.load_mass(m) == M
    assert inertia.load_arm(m) == pytest.approx(D, rel=1e-12)
    blk = _id(m, mujoco.mjtObj.mjOBJ_BODY, "load_block")
    assert m.body_gravcomp[blk] == 1.0


def _bias_at(m, theta):
    d = mujoco.MjData(m)
    d.qpos[:] = theta
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    return d


@settings(max_examples=50, deadline=None)
@given(theta=st.floats(THETA_MIN, THETA_MAX))
def test_mujoco_gravity_on_the_block_is_m_g_d_cos_theta(theta):
    m = model()
    blk = _id(m, mujoco.mjtObj.mjOBJ_BODY, "load_block")
    m.body_gravcomp[blk] = 0.0
    m.body_mass[blk] = M
    assert m.actuator_biasprm[_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "load"), 0] == 0.0
    d = _bias_at(m, theta)
    dof = _dof(m)
    # the atol only matters at theta = -90°, where the torque crosses zero
    np.testing.assert_allclose(d.qfrc_bias[dof], -M * G * D * math.cos(theta),
                               rtol=1e-9, atol=1e-9 * M * G * D)
    assert d.qfrc_actuator[dof] == 0.0
    assert d.qfrc_passive[dof] == 0.0     # gravcomp off: nothing cancels it


@settings(max_examples=50, deadline=None)
@given(theta=st.floats(THETA_MIN, THETA_MAX))
def test_other_parts_give_no_gravity_torque(theta):
    m = model()
    m.body_mass[_id(m, mujoco.mjtObj.mjOBJ_BODY, "load_block")] = 0.0
    d = _bias_at(m, theta)
    assert abs(d.qfrc_bias[_dof(m)]) < 1e-12


@settings(max_examples=50, deadline=None)
@given(theta=st.floats(THETA_MIN, THETA_MAX))
def test_block_weight_is_cancelled_by_gravcomp_by_default(theta):
    d = _bias_at(_model(), theta)
    dof = _dof(_model())
    # M qacc = qfrc_passive - qfrc_bias + ...: gravcomp's passive force cancels the bias
    assert abs(d.qfrc_passive[dof] - d.qfrc_bias[dof]) < 1e-9


@settings(max_examples=50, deadline=None)
@given(theta=st.floats(THETA_MIN, THETA_MAX))
def test_load_actuator_gives_m_g_d_cos_theta(theta):
    m = model()
    m.actuator_biasprm[_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "load"), 0] = M * G
    d = _bias_at(m, theta)
    np.testing.assert_allclose(d.qfrc_actuator[_dof(m)], M * G * D * math.cos(theta),
                               rtol=1e-9, atol=1e-9 * M * G * D)


def test_sensors_read_theta_theta_dot_and_motor_torque():
    m = _model()
    d = mujoco.MjData(m)
    d.qpos[:] = 0.3
    d.qvel[:] = -0.2
    d.ctrl[_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "motor")] = 12.5
    mujoco.mj_forward(m, d)
    assert d.sensor("theta").data[0] == 0.3
    assert d.sensor("theta_dot").data[0] == -0.2
    assert d.sensor("tau_m").data[0] == 12.5
