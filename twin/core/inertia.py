"""Part inertias, ratios and the load geometry, read from a compiled ``mujoco.MjModel``.

The MJCF in ``models/a_axis`` is the one source of these numbers (Table 4 of the paper); this
module only reads them, so that no second copy lives in Python. All functions are pure: they
never modify the model they are given (``gear_side_inertia`` works on a copy).

Units: inertias kg m², masses kg, lengths m.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import mujoco
import numpy as np

from twin.errors import ModelError

JOINT = "a_axis"
LOAD_BODY = "load_block"
LOAD_SITE = "load_site"
# Motor-side bodies, in the order of J_w = J_w0 + J_b2 + (J_m + J_e + J_b1)·i_b².
WORM_SHAFT = ("worm", "big_pulley")
MOTOR_SHAFT = ("motor_rotor", "expansion_sleeve", "small_pulley")


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    """The id of the named element; ModelError (a ValueError) naming it if it is missing."""
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        what = kind.name[len("mjOBJ_"):].lower()
        raise ModelError(f"the model has no {what} named {name!r}")
    return i


def spin_inertia(model: mujoco.MjModel, body_name: str,
                 axis: Sequence[float] = (0.0, 0.0, 1.0)) -> float:
    """Moment of inertia (kg m²) of one body about its own spin axis through its COM.

    The spin axis is the body's local z by default (all motor-side bodies are built that way);
    ``axis`` gives another direction in the body frame (the A-axis-side bodies spin about local
    y). Computed as a^T R diag(I) R^T a, with R the rotation of the principal frame
    (``body_iquat``) and I the principal moments (``body_inertia``).
    """
    b = _id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
    a = np.asarray(axis, dtype=float)
    n = np.linalg.norm(a)
    if a.shape != (3,) or not n > 0:
        raise ValueError(f"axis must be a non-zero 3-vector, got {axis!r}")
    a = a / n
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, model.body_iquat[b])
    a_principal = rot.reshape(3, 3).T @ a
    return float(a_principal @ (model.body_inertia[b] * a_principal))


def axis_inertia(model: mujoco.MjModel, body_name: str) -> float:
    """Moment of inertia (kg m²) of one A-axis-side body about the A-axis (the model's one
    joint): its spin inertia about the joint axis expressed in the body's frame at qpos0.
    Equal to its contribution to J_g when its centre of mass lies on the axis."""
    b = _id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    axis_world = d.xaxis[0] if model.njnt else np.array([0.0, 1.0, 0.0])
    return spin_inertia(model, body_name, axis=d.xmat[b].reshape(3, 3).T @ axis_world)


def gear_side_inertia(model: mujoco.MjModel) -> float:
    """J_g (kg m²): the joint-space inertia of ``a_axis`` as MuJoCo computes it.

    Taken from the mass matrix (mj_forward, mj_fullM) of a copy of the model in which the load
    block is massless and the armature is 0, so it is J_g0 + J_s + J_c + J_f plus whatever
    else the MJCF hangs on the gear (the paper leaves the block's own inertia out).
    """
    j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, JOINT)
    blk = _id(model, mujoco.mjtObj.mjOBJ_BODY, LOAD_BODY)
    m = copy.deepcopy(model)
    m.body_mass[blk] = 0.0
    m.body_inertia[blk] = 0.0
    m.dof_armature[:] = 0.0
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    dof = model.jnt_dofadr[j]
    return float(full[dof, dof])


def worm_side_inertia(model: mujoco.MjModel, i_b: float) -> float:
    """J_w (kg m²) = J_w0 + J_b2 + (J_m + J_e + J_b1)·i_b², each about its local z.

    ``i_b`` is the belt ratio (motor speed / worm speed): the motor shaft's parts are
    reflected onto the worm shaft with i_b².
    """
    worm = sum(spin_inertia(model, b) for b in WORM_SHAFT)
    motor = sum(spin_inertia(model, b) for b in MOTOR_SHAFT)
    return float(worm + motor * i_b**2)


def model_numeric(model: mujoco.MjModel, name: str) -> float:
    """The value of the one-element ``<custom><numeric name=...>`` (unit as its name says)."""
    i = _id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if model.numeric_size[i] != 1:
        raise ModelError(f"custom numeric {name!r} must hold one number, it holds "
                         f"{model.numeric_size[i]}")
    return float(model.numeric_data[model.numeric_adr[i]])


def load_arm(model: mujoco.MjModel) -> float:
    """d (m): distance of ``load_site`` from the A-axis (the joint axis line) at qpos = 0."""
    j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, JOINT)
    s = _id(model, mujoco.mjtObj.mjOBJ_SITE, LOAD_SITE)
    d = mujoco.MjData(model)
    d.qpos[:] = 0.0
    mujoco.mj_kinematics(model, d)
    r = d.site_xpos[s] - d.xanchor[j]
    axis = d.xaxis[j] / np.linalg.norm(d.xaxis[j])
    return float(np.linalg.norm(r - (r @ axis) * axis))


def load_mass(model: mujoco.MjModel) -> float:
    """m (kg): the mass of the ``load_block`` body."""
    return float(model.body_mass[_id(model, mujoco.mjtObj.mjOBJ_BODY, LOAD_BODY)])
