"""The compliant timing belt: the motor's own degree of freedom in the MuJoCo plant.

With ``[plant] belt_stiffness = k`` the model gains a hinge ``motor_angle`` (φ_m, rad, motor
shaft, on a massless-but-for-J_1 body ``motor_shaft``), the ``motor`` actuator drives it with
gear 1 and a fixed tendon ``belt`` of length L = φ_m − N θ (N = i_b i_wg) is the spring:
stiffness k, damping c, rest length 0, so the belt torque on the motor shaft is
τ_s = k L + c L̇ and the generalized force on θ is N τ_s. Eq. 1 with A_2 = (J_w0 + J_b2) i_wg
and τ_b = i_b τ_s asks, in mode C, for

    M_θ θ̈ = N τ_s + k_l τ_lt,   M_θ = i_wg (A_2 + C J_g),   k_l = i_wg C

so a mode change writes the joint's armature M_θ − J_g and the load gains (``load`` bias
m g k_l, ``cutting`` gear k_l, joint damping b k_l). In ``stuck`` the tendon's θ coefficient
is 0 and its rest length N θ (θ is fixed): the belt then winds the motor against the held
axis exactly, and no force reaches θ. Without belt_stiffness none of this exists and the
plant is the one-DOF model, unchanged (twin/core/plant.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.core.wormgear import BACK, FWD, STUCK, WormGear

BELT_BODY, BELT_JOINT, BELT_TENDON = "motor_shaft", "motor_angle", "belt"
MOTOR_PARTS = ("J_m", "J_e", "J_b1")     # on the motor shaft: J_1
WORM_PARTS = ("J_w0", "J_b2")            # on the worm shaft: A_2 = (J_w0 + J_b2) i_wg


def add_to_spec(spec, J_1: float, ratio: float, k: float, c: float) -> None:
    """Add the motor hinge, the belt tendon and move the motor actuator onto the hinge.

    J_1 (kg m²) the motor side's inertia, ratio N = i_b i_wg, k (Nm/rad) and c (Nm s/rad) the
    belt's. The hinge's body sits on the motor's axis (world +x, through the rotor) with
    inertia J_1 about it and its centre of mass on it; it has no geoms (the drawn motor side
    stays static)."""
    body = spec.worldbody.add_body(name=BELT_BODY, pos=list(spec.body("motor_rotor").pos))
    body.ipos, body.iquat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
    body.mass, body.inertia, body.explicitinertial = 1.0, [J_1, 0.5 * J_1, 0.5 * J_1], True
    body.add_joint(name=BELT_JOINT, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1.0, 0.0, 0.0])
    ten = spec.add_tendon(name=BELT_TENDON)
    ten.stiffness, ten.damping, ten.springlength = [k, 0.0, 0.0], [c, 0.0, 0.0], [0.0, 0.0]
    ten.wrap_joint(BELT_JOINT, 1.0)
    ten.wrap_joint("a_axis", -ratio)
    act = spec.actuator("motor")
    act.target, act.gear = BELT_JOINT, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]


@dataclass(frozen=True)
class BeltValues:
    """The compliant drive's numbers (SI; motor-shaft quantities)."""

    k: float          # Nm/rad, belt stiffness
    c: float          # Nm s/rad, belt damping
    J_1: float        # kg m², motor side J_m + J_e + J_b1 (the hinge's inertia in the model)
    A_2: float        # kg m², worm side (J_w0 + J_b2)·i_wg
    ratio: float      # N = i_b·i_wg, motor rad per A-axis rad

    def J_2(self, C: float, J_g: float, i_b: float) -> float:
        """The gear side reflected to the motor shaft in mesh mode C (kg m²):
        (A_2 + C J_g)/(i_b² i_wg)."""
        return (self.A_2 + C * J_g) / (i_b * self.ratio)

    def frequencies(self, C: float, J_g: float, i_b: float) -> tuple[float, float]:
        """(resonance, antiresonance) in Hz of the two-mass drive in mesh mode C:
        √(k(1/J_1 + 1/J_2))/2π and √(k/J_2)/2π."""
        J_2 = self.J_2(C, J_g, i_b)
        return (math.sqrt(self.k * (1 / self.J_1 + 1 / J_2)) / (2 * math.pi),
                math.sqrt(self.k / J_2) / (2 * math.pi))


class BeltModel:
    """The compiled plant's belt: indices, the mesh modes' gains, the belt's state."""

    def __init__(self, plant):
        m, p, der = plant.model, plant.values, plant.derived
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, BELT_JOINT)
        tid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, BELT_TENDON)
        self.plant = plant
        self.dof, self.qadr, self.tendon = m.jnt_dofadr[jid], m.jnt_qposadr[jid], tid
        adr, num = m.tendon_adr[tid], m.tendon_num[tid]
        theta_joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "a_axis")
        self.wrap_theta = next(a for a in range(adr, adr + num) if m.wrap_objid[a] == theta_joint)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        J_1 = float(full[self.dof, self.dof])
        A_2 = sum(p[n] for n in WORM_PARTS) * p["i_wg"]
        self.values = BeltValues(k=float(m.tendon_stiffness[tid]), c=float(m.tendon_damping[tid]),
                                 J_1=J_1, A_2=A_2, ratio=p["i_b"] * p["i_wg"])
        g = plant.gear
        # eq. 1 behind the belt: the power-flow rule with A_2 (the motor side is its own DOF)
        self.gear = WormGear(A=A_2, J_g=g.J_g, C1=g.C1, C2=g.C2, C0=g.C0, i_wg=g.i_wg)
        mg = der.load_mass * der.gravity
        J_g_joint = plant.M - float(m.dof_armature[plant.dof])   # the hinge's own inertia
        self._gains = {STUCK: (0.0, 0.0, 0.0, None, 0.0)}
        for mode, C in ((FWD, g.C1), (BACK, g.C2)):
            k_l = p["i_wg"] * C
            arm = p["i_wg"] * (A_2 + C * g.J_g) - J_g_joint
            self._gains[mode] = (mg * k_l, k_l, der.viscous * k_l, arm, -self.values.ratio)

    def set_mode(self, mode: int) -> None:
        """Write the mode's gains; in STUCK the belt's rest length N θ at the current θ."""
        plant = self.plant
        m = plant.model
        if mode == STUCK:
            m.tendon_lengthspring[self.tendon, :] = \
                self.values.ratio * float(plant.data.qpos[plant.qadr])
        if mode == plant.mode:
            return
        load, cut, damp, arm, coef = self._gains[mode]
        m.actuator_biasprm[plant.i_load, 0], m.actuator_gear[plant.i_cut, 0] = load, cut
        m.dof_damping[plant.dof] = damp
        if arm is not None:
            m.dof_armature[plant.dof] = arm
            m.tendon_lengthspring[self.tendon, :] = 0.0
        m.wrap_prm[self.wrap_theta] = coef
        plant.mode = mode

    def relax(self, theta0: float, theta_dot0: float) -> None:
        """The motor where the belt is relaxed: φ_m = N θ, ω_m = N θ̇."""
        d = self.plant.data
        d.qpos[self.qadr] = self.values.ratio * theta0
        d.qvel[self.dof] = self.values.ratio * theta_dot0

    def belt_torque(self, th: float, w: float, phm: float, wm: float) -> float:
        """τ_s = k (φ_m − N θ) + c (ω_m − N θ̇) (Nm, motor shaft)."""
        v = self.values
        return v.k * (phm - v.ratio * th) + v.c * (wm - v.ratio * w)
