"""The A-axis MJCF compiled once per structure: the values the model gives, and a plant's
values set on a copy of the model compiled for its structure (the place of the block while it
is massless; the gear-side inertias stay as written in it, the plant's armature carries their
change), the very model a fresh compile of the edited MJCF gives (tests/test_compile_once.py);
J_w and J_g read from the model as written, cached."""

from __future__ import annotations
import copy
import functools
import math
import threading
from dataclasses import dataclass, replace
from pathlib import Path
import mujoco
import numpy as np
from twin import resources
from twin.core import belt, inertia
from twin.errors import ModelError
from twin.core.params import INERTIA_BODIES, MOTOR_SIDE, PlantParams

MODEL_DIR = resources.model_dir()       # models/a_axis, shipped in the package (resources.py)
MODEL_XML = MODEL_DIR / "a_axis.xml"

JOINT, MOTOR, LOAD, CUTTING, BLOCK = "a_axis", "motor", "load", "cutting", "load_block"


@functools.lru_cache(maxsize=8)
def model_defaults(path: str = str(MODEL_XML)) -> dict:
    """The parameter values the MJCF itself gives (what ``None`` in PlantParams means)."""
    if not Path(path).is_file():
        raise ModelError(f"model file not found: {path}")
    m = mujoco.MjModel.from_xml_path(path)
    lo, hi = m.actuator_ctrlrange[object_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, MOTOR)]
    vals = {
        "mu": inertia.model_numeric(m, "mu_s"),
        "alpha_deg": inertia.model_numeric(m, "alpha_deg"),
        "lambda_deg": inertia.model_numeric(m, "lambda_deg"),
        "r_w": inertia.model_numeric(m, "r_w"),
        "r_g": inertia.model_numeric(m, "r_g"),
        "i_b": inertia.model_numeric(m, "i_b"),
        "i_wg": inertia.model_numeric(m, "i_wg"),
        "load_mass": inertia.load_mass(m),
        "load_arm": inertia.load_arm(m),
        "gravity": float(np.linalg.norm(m.opt.gravity)),
        "torque_limit": float(max(abs(lo), abs(hi))),
        "joint_range": tuple(float(x) for x in
                             m.jnt_range[object_id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)]),
    }
    for name, body in INERTIA_BODIES.items():
        vals[name] = (inertia.spin_inertia(m, body) if name in MOTOR_SIDE
                      else inertia.axis_inertia(m, body))
    return vals


def object_id(m, kind, name) -> int:
    """The id of the object of ``kind`` (an mjtObj) named ``name`` in model ``m`` (ModelError
    if it has none)."""
    i = mujoco.mj_name2id(m, kind, name)
    if i < 0:
        raise ModelError(f"the model has no {kind.name[6:].lower()} named {name!r}")
    return i


def check_finite(**values: float) -> None:
    """ValueError naming the first of ``values`` (name = value) that is not finite."""
    for name, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"{name} = {v}")


def resolved_values(params: PlantParams, base: dict) -> dict:
    """Every parameter's value (SI): the override, else the MJCF's."""
    return {k: (getattr(params, k) if getattr(params, k) is not None else base[k])
            for k in base if k != "joint_range"}


GEAR_SIDE = frozenset(body for name, body in INERTIA_BODIES.items() if name not in MOTOR_SIDE)


@dataclass(frozen=True)
class Template:
    """One MJCF parsed and compiled once (the joint's soft limit off, see edits_of): the spec's
    inertias and block as written, and the block's lever geometry at qpos0."""
    spec: mujoco.MjSpec
    full: mujoco.MjModel
    inertia0: dict            # body -> its diaginertia as written (kg m²)
    block_inertia0: np.ndarray
    block_pos0: np.ndarray
    arm_R: np.ndarray         # the block's parent frame at qpos0
    arm_r_perp: np.ndarray    # the load site's offset from the axis, normal to it (m)


@functools.lru_cache(maxsize=8)
def template(path: str) -> Template:
    """The MJCF at ``path`` parsed and compiled once (cached): see Template."""
    if not Path(path).is_file():
        raise ModelError(f"model file not found: {path}")
    try:
        spec = mujoco.MjSpec.from_file(path)
        # The A-axis range is enforced by the runner as a rigid end stop (an event like a
        # stop of the mesh), not by MuJoCo's soft limit: that would act on the mode-scaled
        # joint inertia and let the axis overshoot. The range stays in the model as data.
        spec.joint(JOINT).limited = mujoco.mjtLimited.mjLIMITED_FALSE
        full = spec.copy().compile()
    except ValueError as e:  # mujoco reports parse and compile errors as ValueError
        raise ModelError(f"{path}: {e}") from e
    d = mujoco.MjData(full)
    mujoco.mj_kinematics(full, d)
    j = object_id(full, mujoco.mjtObj.mjOBJ_JOINT, JOINT)
    r = d.site_xpos[object_id(full, mujoco.mjtObj.mjOBJ_SITE, "load_site")] - d.xanchor[j]
    ax = d.xaxis[j]
    parent = full.body_parentid[object_id(full, mujoco.mjtObj.mjOBJ_BODY, BLOCK)]
    blk = spec.body(BLOCK)
    return Template(spec=spec, full=full,
                     inertia0={b: np.array(spec.body(b).inertia)
                               for b in INERTIA_BODIES.values()},
                     block_inertia0=np.array(blk.inertia), block_pos0=np.array(blk.pos),
                     arm_R=d.xmat[parent].reshape(3, 3).copy(),
                     arm_r_perp=r - (r @ ax) * ax)


@dataclass(frozen=True)
class Edits:
    """What a plant's parameters change in the MJCF: the fields MuJoCo holds (hashable)."""
    inertias: tuple           # (body, diaginertia) of the overridden parts (kg m²)
    block_mass: float         # kg (0 unless the block's own inertia is kept)
    block_inertia: tuple      # kg m²
    block_pos: tuple          # m, in the gear's frame
    gravity: float            # m/s²
    torque_limit: float       # Nm (0: unlimited)
    keep: bool                # the block's own inertia is part of J_g

    @property
    def gear_side(self) -> tuple:
        """The overrides MuJoCo fuses into the A-axis body (they need a compile)."""
        return tuple(e for e in self.inertias if e[0] in GEAR_SIDE)


def edits_of(params: PlantParams, p: dict, base: dict, t: Template) -> Edits:
    """What ``params`` change in the MJCF of template ``t``: the parts' inertias scaled from
    the values as written, the block's mass, inertia and place (``p`` the resolved values,
    ``base`` the MJCF's own)."""
    inertias = tuple((body, tuple(t.inertia0[body] * (p[name] / base[name])))
                     for name, body in INERTIA_BODIES.items()
                     if getattr(params, name) is not None)
    keep = bool(params.load_inertia and p["load_mass"] > 0)
    scale_m = p["load_mass"] / base["load_mass"] if base["load_mass"] > 0 else 0.0
    pos = t.block_pos0
    if params.load_arm is not None and p["load_arm"] != base["load_arm"]:
        pos = pos + t.arm_R.T @ (t.arm_r_perp * (p["load_arm"] / base["load_arm"] - 1.0))
    return Edits(inertias=inertias, block_mass=p["load_mass"] if keep else 0.0,
                 block_inertia=tuple(t.block_inertia0 * (scale_m if keep else 0.0)),
                 block_pos=tuple(pos), gravity=p["gravity"], torque_limit=p["torque_limit"],
                 keep=keep)


def compile_fresh(path: str, e: Edits, fused_only: bool = False, belt_args=None):
    """The MJCF compiled with the edits: (model as written, stepped model). The stepped one
    has MuJoCo's fusestatic, which merges every body without a joint into its parent (the
    motor side and the frame into the world, the A-axis parts into the gear; their inertias
    combine exactly): 3 bodies instead of 17, a third less per RK4 step, the same dynamics
    (tested). ``fused_only``: only the stepped model. ``belt_args`` = (J_1, N, k, c): the
    compliant belt's hinge and tendon added (twin/core/belt.py)."""
    spec = template(path).spec.copy()
    for body, part in e.inertias:
        spec.body(body).inertia = np.array(part)
    blk = spec.body(BLOCK)
    blk.mass, blk.inertia, blk.pos = e.block_mass, np.array(e.block_inertia), \
        np.array(e.block_pos)
    spec.option.gravity = [0.0, 0.0, -e.gravity]
    act = spec.actuator(MOTOR)
    if e.torque_limit > 0:
        act.ctrlrange = [-e.torque_limit, e.torque_limit]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    else:
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    if belt_args is not None:
        belt.add_to_spec(spec, *belt_args)
    try:
        full = None if fused_only else spec.compile()
        # The stepped model keeps the gear-side inertias as written: the plant writes the
        # difference onto the joint as armature (Plant._configure), so that one compiled
        # structure serves every J_g0, J_s, J_c, J_f.
        t = template(path)
        for body, _ in e.gear_side:
            spec.body(body).inertia = np.array(t.inertia0[body])
        spec.compiler.fusestatic = True
        return full, spec.compile()
    except ValueError as err:  # mujoco reports compile errors as ValueError
        raise ModelError(f"{path}: {err}") from err


def _structure(e: Edits) -> tuple:
    """What of the edits changes what fusestatic builds (they need a compile): the block's
    place while it is massless (then it is fused into the gear; a block with mass stays a
    body of its own, its fields set like any other's). The gear-side inertias do not: the
    stepped model has them as written, the plant's armature the difference."""
    return (None if e.block_mass > 0 else e.block_pos,)


@functools.lru_cache(maxsize=16)
def _fused_base(path: str, structure: tuple) -> mujoco.MjModel:
    """The stepped model compiled once per structure (never modified)."""
    fused_block_at, = structure
    t = template(path)
    block = (1.0, tuple(t.block_inertia0), tuple(t.block_pos0)) if fused_block_at is None \
        else (0.0, (0.0, 0.0, 0.0), fused_block_at)
    return compile_fresh(path, Edits((), *block, 0.0, 0.0, False), fused_only=True)[1]


@functools.lru_cache(maxsize=8)
def _scratch(path: str, fused: bool, block_apart: bool):
    """An MjData for mj_setConst on models of one shape (an MjData costs as much as a model's
    copy), with the lock that keeps two threads from sharing it at once."""
    t = template(path)
    base = _fused_base(path, (None if block_apart else tuple(t.block_pos0),)) if fused \
        else t.full
    return mujoco.MjData(base), threading.Lock()


def _set_edits(m: mujoco.MjModel, e: Edits, fused: bool, path: str) -> None:
    """The edits set on a compiled model, then MuJoCo's constants recomputed (mj_setConst,
    and the two statistics the compiler adds): the fields a fresh compile gives."""
    body = functools.partial(object_id, m, mujoco.mjtObj.mjOBJ_BODY)
    if not fused:          # fused, the parts are in the world or compiled into the A-axis body
        given = dict(e.inertias)
        for name, inertia0 in template(path).inertia0.items():
            m.body_inertia[body(name)] = given.get(name, inertia0)
    if not fused or e.block_mass > 0:   # a massless block is fused into the gear
        b = body(BLOCK)
        m.body_mass[b], m.body_inertia[b], m.body_pos[b] = e.block_mass, e.block_inertia, \
            e.block_pos
    m.opt.gravity[:] = (0.0, 0.0, -e.gravity)
    i = object_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, MOTOR)
    m.actuator_ctrllimited[i] = e.torque_limit > 0
    if e.torque_limit > 0:
        m.actuator_ctrlrange[i] = (-e.torque_limit, e.torque_limit)
    scratch, lock = _scratch(path, fused, fused and e.block_mass > 0)
    with lock:
        mujoco.mj_setConst(m, scratch)
    m.stat.meanmass = sum(float(x) for x in m.body_mass[1:]) / (m.nbody - 1)
    m.stat.meaninertia = sum(float(x) for x in m.dof_M0) / m.nv


def reparameterised(path: str, e: Edits, fused: bool) -> mujoco.MjModel:
    """A copy of the once-compiled model with the edits set on it: the model a fresh compile
    gives, field for field."""
    m = copy.copy(_fused_base(path, _structure(e)) if fused else template(path).full)
    _set_edits(m, e, fused, path)
    return m


# what a plant's life writes into its stepped model beside the edits: the mode gains, the
# armature, the step size, what the stepping skips (Plant._configure, set_mode, Twin.reset)
_LIFE = ("dof_armature", "dof_damping", "actuator_gear", "actuator_biasprm")


def reparameterise_in_place(m: mujoco.MjModel, path: str, e: Edits) -> None:
    """Set the edits ``e`` on ``m``, a stepped model of their structure that a plant has
    used: what its life wrote restored from the structure's compiled model, then the edits
    set as on a copy: the model :func:`reparameterised` gives, without the copy."""
    base = _fused_base(path, _structure(e))
    for name in _LIFE:
        getattr(m, name)[:] = getattr(base, name)
    m.opt.timestep, m.opt.disableflags = base.opt.timestep, base.opt.disableflags
    _set_edits(m, e, True, path)


def same_structure(a: Edits, b: Edits) -> bool:
    """Whether plants of edits a and b step models of one structure (see _structure)."""
    return _structure(a) == _structure(b)


_SEEN: set = set()            # structures met once (a second plant of one is compiled for it)


def stepped_model(path: str, e: Edits) -> mujoco.MjModel:
    """The stepped model: re-parameterised from its structure's compiled model once the
    structure is met again; the first plant of one compiled with its edits: no dearer, and
    it spares the copy."""
    key = (path, _structure(e))
    if key not in _SEEN:
        if len(_SEEN) > 4096:
            _SEEN.clear()
        _SEEN.add(key)
        return compile_fresh(path, e, fused_only=True)[1]
    return reparameterised(path, e, fused=True)


def inertias_of(full: mujoco.MjModel, i_b: float, keep: bool) -> tuple[float, float]:
    """(J_w, J_g) in kg m², read from the model as written."""
    return inertia.worm_side_inertia(full, i_b), \
        (joint_inertia(full) if keep else inertia.gear_side_inertia(full))


@functools.lru_cache(maxsize=4)
def _scratch_full(path: str):
    """A model as written to set edits on and read inertias from, an MjData for it, and
    their lock."""
    m = copy.copy(template(path).full)
    return m, mujoco.MjData(m), threading.Lock()


@functools.lru_cache(maxsize=64)
def _worm_side(path: str, e: Edits, i_b: float) -> float:
    m, _, lock = _scratch_full(path)
    with lock:
        _set_edits(m, e, False, path)
        return inertia.worm_side_inertia(m, i_b)


@functools.lru_cache(maxsize=64)
def _gear_side(path: str, e: Edits) -> float:
    m, d, lock = _scratch_full(path)
    with lock:
        _set_edits(m, e, False, path)
        if e.keep or (e.block_mass == 0.0 and not any(e.block_inertia)
                      and not m.dof_armature.any()):
            # the block massless (not kept) and no armature: the scratch model is already the
            # copy inertia.gear_side_inertia would make, its mass matrix the same numbers
            return joint_inertia(m, d)
        return inertia.gear_side_inertia(m)


def model_inertias(path: str, e: Edits, i_b: float) -> tuple[float, float]:
    """(J_w, J_g) of a re-parameterised plant, each once per set of the inertias it is made
    of (the motor side; the gear side, and the block while its inertia is kept)."""
    neutral = replace(e, gravity=0.0, torque_limit=0.0)
    if not e.keep:                      # the block is not part of J_g: nothing of it matters
        neutral = replace(neutral, block_mass=0.0, block_inertia=(0.0, 0.0, 0.0),
                          block_pos=tuple(template(path).block_pos0))
    motor = tuple(x for x in e.inertias if x[0] not in GEAR_SIDE)
    return (_worm_side(path, replace(neutral, inertias=motor), i_b),
            _gear_side(path, replace(neutral, inertias=e.gear_side)))


def joint_inertia(m: mujoco.MjModel, d: mujoco.MjData | None = None) -> float:
    """Joint-space inertia of the A-axis, block included (MuJoCo's mass matrix of the
    model as written, which has no armature), at qpos0; ``d`` an MjData of m to use (reset
    first, as a new one starts)."""
    if d is None:
        d = mujoco.MjData(m)
    else:
        mujoco.mj_resetData(m, d)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    j = object_id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)
    return float(full[m.jnt_dofadr[j], m.jnt_dofadr[j]])
