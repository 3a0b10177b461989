"""The MuJoCo plant: the MJCF compiled with a scenario's parameters, and the mesh modes.

MuJoCo integrates the one DOF ``a_axis`` with a constant joint-space inertia
M = J_g (+ the block's, with ``load_inertia``) + armature, armature = A/C0' (the worm side
reflected through the lossless mesh, C0' = C0 of the chosen mesh). Eq. 1 in mode C asks for the
generalized force

    M θ̈ = k_b τ_b + k_l τ_lt,   k_b = M/(A + C J_g),   k_l = M C/(A + C J_g),

affine in τ_b and τ_lt = m g d cos θ + τ_cut − b θ̇ with gains that are constant within a mode.
So a mode change writes four numbers into the model (the ``motor`` gear i_b·k_b, the ``load``
bias m·g·k_l, the ``cutting`` gear k_l and the joint damping b·k_l) and MuJoCo evaluates
everything state dependent itself at every RK4 stage, with no Python callback in the step.
With μ = 0 the gains are those of a lossless gearbox (k_b = 1/C0', k_l = 1): what differs is
the worm-gear friction. In ``stuck`` every gain is 0 and θ̇ = 0, so θ̈ = 0 exactly.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import mujoco
import numpy as np

from twin import resources
from twin.core import belt, inertia
from twin.errors import ModelError, PlantError
from twin.core.params import INERTIA_BODIES, MOTOR_SIDE, Derived, PlantParams
from twin.core.wormgear import BACK, FWD, STUCK, WormGear, mesh_coefficients

MODEL_DIR = resources.model_dir()       # models/a_axis, shipped in the package (resources.py)
MODEL_XML = MODEL_DIR / "a_axis.xml"

JOINT, MOTOR, LOAD, CUTTING, BLOCK = "a_axis", "motor", "load", "cutting", "load_block"


@functools.lru_cache(maxsize=8)
def model_defaults(path: str = str(MODEL_XML)) -> dict:
    """The parameter values the MJCF itself gives (what ``None`` in PlantParams means)."""
    if not Path(path).is_file():
        raise ModelError(f"model file not found: {path}")
    m = mujoco.MjModel.from_xml_path(path)
    lo, hi = m.actuator_ctrlrange[_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, MOTOR)]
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
                             m.jnt_range[_id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)]),
    }
    for name, body in INERTIA_BODIES.items():
        vals[name] = (inertia.spin_inertia(m, body) if name in MOTOR_SIDE
                      else inertia.axis_inertia(m, body))
    return vals


def _id(m, kind, name) -> int:
    i = mujoco.mj_name2id(m, kind, name)
    if i < 0:
        raise ModelError(f"the model has no {kind.name[6:].lower()} named {name!r}")
    return i


def _check_finite(**values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"{name} = {v}")


class Plant:
    """The compiled model for one set of parameters, with cached indices and mode gains."""

    def __init__(self, params: PlantParams | None = None, path: str | Path = MODEL_XML):
        self.params = params or PlantParams()
        self.path = str(path)
        base = model_defaults(self.path)
        p = {k: (getattr(self.params, k) if getattr(self.params, k) is not None else base[k])
             for k in base if k != "joint_range"}
        self.values = p  # resolved parameter values (SI)

        spec = mujoco.MjSpec.from_file(self.path)
        for name, body in INERTIA_BODIES.items():
            if getattr(self.params, name) is not None:
                b = spec.body(body)
                b.inertia = np.asarray(b.inertia) * (p[name] / base[name])
        blk = spec.body(BLOCK)
        keep = self.params.load_inertia and p["load_mass"] > 0
        scale_m = p["load_mass"] / base["load_mass"] if base["load_mass"] > 0 else 0.0
        blk.mass = p["load_mass"] if keep else 0.0
        blk.inertia = np.asarray(blk.inertia) * (scale_m if keep else 0.0)
        if self.params.load_arm is not None and p["load_arm"] != base["load_arm"]:
            blk.pos = np.asarray(blk.pos) + self._arm_shift(base["load_arm"], p["load_arm"])
        spec.option.gravity = [0.0, 0.0, -p["gravity"]]
        # The A-axis range is enforced by the runner as a rigid end stop (an event like a
        # stop of the mesh), not by MuJoCo's soft limit: that would act on the mode-scaled
        # joint inertia and let the axis overshoot. The range stays in the model as data.
        spec.joint(JOINT).limited = mujoco.mjtLimited.mjLIMITED_FALSE
        if self.params.belt_stiffness is not None:
            belt.add_to_spec(spec, p, self.params.belt_stiffness, self.params.belt_damping)
        act = spec.actuator(MOTOR)
        tl = p["torque_limit"]
        if tl > 0:
            act.ctrlrange = [-tl, tl]
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        else:
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        try:
            # The model as written: every part its own body. The twin reads the inertias from
            # it, and recordings draw it.
            self.full_model = spec.compile()
            # The model that is stepped: the same MJCF with MuJoCo's fusestatic, which merges
            # every body without a joint into its parent (the motor side and the frame into the
            # world, the A-axis parts into the gear; their inertias combine exactly). 3 bodies
            # instead of 17: a third less per RK4 step, the same dynamics (tested).
            spec.compiler.fusestatic = True
            self.model = spec.compile()
        except ValueError as e:  # mujoco reports compile errors as ValueError
            raise ModelError(f"{self.path}: {e}") from e
        m = self.model
        self.data = mujoco.MjData(m)

        # Indices, looked up once (never by name in the loop).
        self.dof = m.jnt_dofadr[_id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)]
        self.qadr = m.jnt_qposadr[_id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)]
        self.i_motor = _id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, MOTOR)
        self.i_load = _id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, LOAD)
        self.i_cut = _id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, CUTTING)
        nv = 1 if self.params.belt_stiffness is None else 2
        if m.nv != nv:
            raise ModelError(f"the A-axis model must have exactly {nv} DOF, it has {m.nv}")

        try:
            J_w = inertia.worm_side_inertia(self.full_model, p["i_b"])
            J_g = self._joint_inertia() if keep else inertia.gear_side_inertia(self.full_model)
            c1, c2, c0 = mesh_coefficients(p["alpha_deg"], p["lambda_deg"], p["r_w"], p["r_g"],
                                           p["mu"], self.params.mesh, p["i_wg"])
            A = J_w * p["i_wg"]
            _check_finite(J_w=J_w, J_g=J_g, A=A, C1=c1, C2=c2, C0=c0)
            self.gear = WormGear(A=A, J_g=J_g, C1=c1, C2=c2, C0=c0, i_wg=p["i_wg"])
            _check_finite(g1=self.gear.g1, g2=self.gear.g2, M=J_g + A / c0,
                          m_g_d=p["load_mass"] * p["gravity"] * p["load_arm"])
        except (ArithmeticError, ValueError) as e:
            # values that pass their own range checks but break eq. 1 together (a friction
            # that locks the worm both ways, a ratio whose square overflows, ...)
            why = str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
            raise PlantError(self._culprits(), f"the plant's derived values are not usable: "
                             f"{why}") from None
        self.gear.warn_if_energy_creating(self.params.mesh, p["mu"])
        self.derived = Derived(J_w=J_w, J_g=J_g, A=A, C1=c1, C2=c2, C0=c0, g1=self.gear.g1,
                               g2=self.gear.g2, i_b=p["i_b"], i_wg=p["i_wg"], mu=p["mu"],
                               load_mass=p["load_mass"], load_arm=p["load_arm"],
                               gravity=p["gravity"], torque_limit=tl if tl > 0 else math.inf,
                               viscous=self.params.viscous, mesh=self.params.mesh)
        m.dof_armature[self.dof] = A / c0
        # Skip what contributes nothing here: no geom collides, the runner reads qpos/qvel
        # itself, and gravity on the A-axis parts is zero (their COMs lie on the axis, a model
        # test checks it; the block's weight goes through the mesh via the `load` actuator).
        # The model has no constraint at all (the range is the runner's end stop).
        off = mujoco.mjtDisableBit
        m.opt.disableflags |= int(off.mjDSBL_CONTACT) | int(off.mjDSBL_SENSOR) | \
            int(off.mjDSBL_GRAVITY) | int(off.mjDSBL_CONSTRAINT)
        self.M = J_g + A / c0
        self._gains = self._mode_gains()
        try:
            _check_finite(**{f"{('stuck', 'fwd', 'back')[mode]} gain {j}": g
                             for mode, gains in self._gains.items() for j, g in enumerate(gains)})
        except ValueError as e:
            raise PlantError(self._culprits(), f"the mesh's transmission gains are not "
                             f"usable: {e}") from None
        # the compliant belt: the motor's own DOF, and mode gains of its own (twin/core/belt.py)
        self.belt = None if self.params.belt_stiffness is None else belt.BeltModel(self)
        if self.belt is not None:
            self.set_mode = self.belt.set_mode
        self.mode = -1
        self.set_mode(STUCK)

    # -- construction helpers ----------------------------------------------------------------
    def _culprits(self) -> str:
        """The parameters this plant sets (those to blame when the model breaks)."""
        names = sorted(k for k, v in self.params.overrides().items() if isinstance(v, float))
        return ", ".join(f"plant.{k}" for k in names) or "plant"

    def _arm_shift(self, d_old: float, d_new: float) -> np.ndarray:
        """Offset of the block body (in its parent's frame) that moves it to arm d_new."""
        m = mujoco.MjModel.from_xml_path(self.path)
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        s = _id(m, mujoco.mjtObj.mjOBJ_SITE, "load_site")
        j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)
        r = d.site_xpos[s] - d.xanchor[j]
        ax = d.xaxis[j]
        r_perp = r - (r @ ax) * ax
        parent = m.body_parentid[_id(m, mujoco.mjtObj.mjOBJ_BODY, BLOCK)]
        R = d.xmat[parent].reshape(3, 3)
        return R.T @ (r_perp * (d_new / d_old - 1.0))

    def _joint_inertia(self) -> float:
        """Joint-space inertia of the A-axis, block included (MuJoCo's mass matrix of the
        model as written, which has no armature)."""
        m = self.full_model
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        return float(full[0, 0])

    def _mode_gains(self) -> dict[int, tuple[float, float, float, float]]:
        g, v = self.gear, self.values
        mg = v["load_mass"] * v["gravity"]
        gains = {STUCK: (0.0, 0.0, 0.0, 0.0)}
        for mode, c in ((FWD, g.C1), (BACK, g.C2)):
            k_b = self.M / (g.A + c * g.J_g)
            k_l = self.M * c / (g.A + c * g.J_g)
            gains[mode] = (v["i_b"] * k_b, mg * k_l, k_l, self.params.viscous * k_l)
        return gains

    # -- running -----------------------------------------------------------------------------
    def set_mode(self, mode: int) -> None:
        """Write the mode's transmission gains into the model (only on a change)."""
        if mode == self.mode:
            return
        m = self.model
        m.actuator_gear[self.i_motor, 0], m.actuator_biasprm[self.i_load, 0], \
            m.actuator_gear[self.i_cut, 0], m.dof_damping[self.dof] = self._gains[mode]
        self.mode = mode

    def reset(self, theta0: float, theta_dot0: float) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.qadr] = theta0
        d.qvel[self.dof] = theta_dot0
        if self.belt is not None:           # the belt relaxed: the motor at i_b i_wg θ
            self.belt.relax(theta0, theta_dot0)
        self.mode = -1
        self.set_mode(STUCK)
        mujoco.mj_forward(m, d)

    @property
    def joint_range(self) -> tuple[float, float]:
        """A-axis range (rad) from the MJCF (read from the model as written: the compiled
        plant has the limit switched off, and MuJoCo leaves an unused range unconverted)."""
        return model_defaults(self.path)["joint_range"]
