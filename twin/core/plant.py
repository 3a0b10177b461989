"""The MuJoCo plant: the MJCF compiled with a scenario's parameters, and the mesh modes.

MuJoCo integrates the one DOF ``a_axis`` with a constant joint-space inertia
M = J_g (+ the block's, with ``load_inertia``) + A/C0' (the worm side reflected through the
lossless mesh, C0' = C0 of the chosen mesh): the compiled model's own inertia about the axis
(its gear-side parts as written) plus the joint's armature, which is the rest (A/C0' and the
change of the gear-side inertias, so that one compiled structure serves them all). Eq. 1 in
mode C asks for the generalized force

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

from twin.core import belt
from twin.errors import ModelError, PlantError
from twin.core.params import Derived, PlantParams
from twin.core.wormgear import BACK, FWD, STUCK, WormGear, mesh_coefficients
# the plant's API also names MODEL_XML, MODEL_DIR and model_defaults (twin.core.compiled's)
from twin.core.compiled import (  # noqa: F401
    MODEL_XML, JOINT, MOTOR, LOAD, CUTTING, check_finite,
    compile_fresh, edits_of, object_id, model_inertias, inertias_of, joint_inertia,
    reparameterised,
    reparameterise_in_place, resolved_values, same_structure, stepped_model, template,
    model_defaults, MODEL_DIR)


class Plant:
    """The compiled model for one set of parameters, with cached indices and mode gains.

    The MJCF is compiled once per path (and per place of a massless block, which MuJoCo
    fuses into the A-axis body); every other parameter is set on a copy of that compiled
    model (:func:`reparameterised`), the gear-side inertias as the joint's armature, which
    gives the very model a fresh compile does (tested field by field and run by run).
    ``fresh=True`` compiles this plant's own MJCF instead. ``reuse``: a plant nobody uses any
    more (its run is over, its Result dropped), whose compiled model and MjData this plant
    takes over when they are of its structure (no copy of the model, no new MjData: most of
    what building a plant costs; the same model field for field, tested); ``reuse`` is then
    spent (its ``model`` None).
    """

    def __init__(self, params: PlantParams | None = None, path: str | Path = MODEL_XML,
                 fresh: bool = False, reuse: Plant | None = None):
        self.params = params or PlantParams()
        self.path = str(path)
        base = model_defaults(self.path)
        self.values = p = resolved_values(self.params, base)   # resolved parameter values (SI)
        edits = edits_of(self.params, p, base, template(self.path))
        belt_args = None
        if self.params.belt_stiffness is not None:    # a second DOF: a model of its own
            fresh = True
            belt_args = (sum(p[n] for n in belt.MOTOR_PARTS), p["i_b"] * p["i_wg"],
                         self.params.belt_stiffness, self.params.belt_damping)
        taken = None if fresh or reuse is None else reuse.hand_over(self.path, edits)
        if fresh:
            self._full, self.model = compile_fresh(self.path, edits, belt_args=belt_args)
        elif taken is not None:
            self._full, (self.model, self.data) = None, taken
        else:
            self._full, self.model = None, stepped_model(self.path, edits)
        self._edits = edits
        if taken is None:
            self.data = mujoco.MjData(self.model)
        self._index()
        try:
            J_w, J_g = (inertias_of(self.full_model, p["i_b"], edits.keep) if fresh else
                        model_inertias(self.path, edits, p["i_b"]))
        except ArithmeticError as e:   # a ratio whose square overflows, say
            raise PlantError(self._culprits(), f"the plant's derived values are not usable: "
                             f"{type(e).__name__}: {e}") from None
        self._derive(J_w, J_g)
        self.M = self.gear.J_g + self.gear.A / self.derived.C0
        self._configure()
        # the compliant belt: the motor's own DOF, and mode gains of its own (twin/core/belt.py)
        self.belt = None if self.params.belt_stiffness is None else belt.BeltModel(self)
        if self.belt is not None:
            self.set_mode = self.belt.set_mode
        self.mode = -1
        self.set_mode(STUCK)

    @functools.cached_property
    def full_model(self) -> mujoco.MjModel:
        """The model as written: every part its own body (the twin reads the inertias from it,
        recordings draw it); built on first use."""
        return self._full if self._full is not None else \
            reparameterised(self.path, self._edits, fused=False)

    def _index(self) -> None:
        """Indices, looked up once (never by name in the loop)."""
        m = self.model
        self.dof = m.jnt_dofadr[object_id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)]
        self.qadr = m.jnt_qposadr[object_id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)]
        self.i_motor = object_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, MOTOR)
        self.i_load = object_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, LOAD)
        self.i_cut = object_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, CUTTING)
        nv = 1 if self.params.belt_stiffness is None else 2
        if m.nv != nv:
            raise ModelError(f"the A-axis model must have exactly {nv} DOF, it has {m.nv}")

    def _derive(self, J_w: float, J_g: float) -> None:
        """The worm gear and the derived values of docs/model.md (PlantError if unusable)."""
        p = self.values
        try:
            c1, c2, c0 = mesh_coefficients(p["alpha_deg"], p["lambda_deg"], p["r_w"], p["r_g"],
                                           p["mu"], self.params.mesh, p["i_wg"])
            A = J_w * p["i_wg"]
            check_finite(J_w=J_w, J_g=J_g, A=A, C1=c1, C2=c2, C0=c0)
            self.gear = WormGear(A=A, J_g=J_g, C1=c1, C2=c2, C0=c0, i_wg=p["i_wg"])
            check_finite(g1=self.gear.g1, g2=self.gear.g2, M=J_g + A / c0,
                          m_g_d=p["load_mass"] * p["gravity"] * p["load_arm"])
        except (ArithmeticError, ValueError) as e:
            # values that pass their own range checks but break eq. 1 together (a friction
            # that locks the worm both ways, a ratio whose square overflows, ...)
            why = str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
            raise PlantError(self._culprits(), f"the plant's derived values are not usable: "
                             f"{why}") from None
        self.gear.warn_if_energy_creating(self.params.mesh, p["mu"])
        tl = p["torque_limit"]
        self.derived = Derived(J_w=J_w, J_g=J_g, A=A, C1=c1, C2=c2, C0=c0, g1=self.gear.g1,
                               g2=self.gear.g2, i_b=p["i_b"], i_wg=p["i_wg"], mu=p["mu"],
                               load_mass=p["load_mass"], load_arm=p["load_arm"],
                               gravity=p["gravity"], torque_limit=tl if tl > 0 else math.inf,
                               viscous=self.params.viscous, mesh=self.params.mesh)

    def _configure(self) -> None:
        """Armature, what the stepping may skip, and the per-mode gains (PlantError if not
        finite)."""
        m = self.model
        # the worm side reflected, and what the compiled structure lacks of J_g (its gear-side
        # parts as written: nothing for them, ~1e-13 of the fusion's rounding)
        m.dof_armature[self.dof] = self.gear.A / self.derived.C0 + \
            (self.gear.J_g - self._hinge_inertia())
        # Skip what contributes nothing here: no geom collides, the runner reads qpos/qvel
        # itself, and gravity on the A-axis parts is zero (their COMs lie on the axis, a model
        # test checks it; the block's weight goes through the mesh via the `load` actuator).
        # The model has no constraint at all (the range is the runner's end stop).
        off = mujoco.mjtDisableBit
        m.opt.disableflags |= int(off.mjDSBL_CONTACT) | int(off.mjDSBL_SENSOR) | \
            int(off.mjDSBL_GRAVITY) | int(off.mjDSBL_CONSTRAINT)
        self._gains = self._mode_gains()
        try:
            check_finite(**{f"{('stuck', 'fwd', 'back')[mode]} gain {j}": g
                             for mode, gains in self._gains.items() for j, g in enumerate(gains)})
        except ValueError as e:
            raise PlantError(self._culprits(), f"the mesh's transmission gains are not "
                             f"usable: {e}") from None

    def hand_over(self, path: str, edits) -> tuple | None:
        """(model, data) of this plant re-parameterised for a new plant of ``path`` and
        ``edits`` if it steps a model of their structure (not behind a belt), the data reset;
        None otherwise. This plant is spent after a hand-over."""
        if self.model is None or self.belt is not None or path != self.path or \
                not same_structure(edits, self._edits):
            return None
        m, d = self.model, self.data
        reparameterise_in_place(m, path, edits)
        mujoco.mj_resetData(m, d)
        self.model = self.data = None
        return m, d

    # -- construction helpers ----------------------------------------------------------------
    def _hinge_inertia(self) -> float:
        """The stepped model's own inertia about the A-axis (kg m², no armature): J_g for the
        gear-side inertias as written, which the compiled structure keeps (compiled.py)."""
        self.model.dof_armature[self.dof] = 0.0
        return joint_inertia(self.model, self.data)

    def _culprits(self) -> str:
        """The parameters this plant sets (those to blame when the model breaks)."""
        names = sorted(k for k, v in self.params.overrides().items() if isinstance(v, float))
        return ", ".join(f"plant.{k}" for k in names) or "plant"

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

    def reset(self, theta0: float, theta_dot0: float, motor=None) -> None:
        """At rest of the mesh's mode logic, from (θ, θ̇); a compliant plant's motor at
        ``motor`` = (φ_m, φ̇_m), default where the belt is relaxed."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.qadr] = theta0
        d.qvel[self.dof] = theta_dot0
        if self.belt is not None:           # the belt relaxed: the motor at i_b i_wg θ
            self.belt.relax(theta0, theta_dot0)
            if motor is not None:
                d.qpos[self.belt.qadr], d.qvel[self.belt.dof] = motor
        self.mode = -1
        self.set_mode(STUCK)
        mujoco.mj_forward(m, d)

    @property
    def mode_gains(self) -> dict[int, tuple[float, float, float, float]]:
        """Per mesh mode (STUCK, FWD, BACK): the (motor gear, load bias, cutting gear, damping)
        set_mode writes into the model (a copy)."""
        return dict(self._gains)

    @property
    def joint_range(self) -> tuple[float, float]:
        """A-axis range (rad) from the MJCF (read from the model as written: the compiled
        plant has the limit switched off, and MuJoCo leaves an unused range unconverted)."""
        return model_defaults(self.path)["joint_range"]
