"""The scene of a Rerun recording (twin.outputs.recording): the model's geoms as four rigid
groups, each one entity, drawn once (static) in its group's frame, and the groups' poses from
θ in closed form, vectorised over all rows (``Kinematics``). The layout is described in
twin/outputs/recording.py's docstring and docs/recording.md."""

from __future__ import annotations

import mujoco
import numpy as np
import rerun as rr

JOINT = "a_axis"
# the rigid groups drawn as one entity each (see Kinematics)
FRAME = "world/frame"       # every static body
A_AXIS = "world/a_axis"     # the hinge's body and its descendants: turn by θ
# the motor side (static in MuJoCo, each body spins about its local z): per shaft, its path,
# the ratio it turns with, its bodies (the first one present gives the shaft's frame)
SHAFTS = (("world/worm_shaft", "i_wg", ("worm", "big_pulley")),
          ("world/motor_shaft", "i_b*i_wg", ("motor_rotor", "expansion_sleeve",
                                             "small_pulley")))


# --------------------------------------------------------------------------- quaternions

def _axis_quat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """wxyz quaternions (N, 4) of the rotations by ``angle`` (N,) about the unit ``axis``."""
    h = 0.5 * np.asarray(angle, dtype=float)
    q = np.empty((len(h), 4))
    q[:, 0] = np.cos(h)
    q[:, 1:] = np.sin(h)[:, None] * axis
    return q


def _left_matrix(q0) -> np.ndarray:
    """L with q0 ⊗ q = L q (wxyz)."""
    w, x, y, z = q0
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def _quat_mat(q) -> np.ndarray:
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=float))
    return R.reshape(3, 3)


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo's wxyz -> Rerun's xyzw, float32."""
    return np.ascontiguousarray(np.asarray(q_wxyz)[..., [1, 2, 3, 0]], dtype=np.float32)


# --------------------------------------------------------------------------- kinematics

def _qmul(a, b) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return out


def _qconj(q) -> np.ndarray:
    return np.asarray(q, dtype=float) * np.array([1.0, -1.0, -1.0, -1.0])


def _mat_quat(mat9) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(mat9, dtype=float).ravel())
    return q


class Group:
    """One rigid group of bodies drawn as one entity: ``path``, its member ``bodies``, the
    pose of its frame in the world at qpos0 (``pos0``, ``quat0`` wxyz), and how it moves:
    ``kind`` "static", "joint" (the hinge's body and its descendants) or "shaft" (turns by
    ``ratio``·θ about the local z of its frame)."""

    def __init__(self, path, kind, frame_body, pos0, quat0, ratio=None):
        self.path, self.kind, self.frame_body = path, kind, frame_body
        self.pos0, self.quat0, self.ratio = pos0, quat0, ratio
        self.bodies: list[int] = []


class Kinematics:
    """The rigid groups of the compiled model and their world transforms as functions of θ.

    Every body is assigned to one group: the hinge's body and all its descendants to
    ``world/a_axis`` (frame: the hinge's body); a motor-side body to its shaft (frame: the
    first of its ``SHAFTS`` bodies in the model) if it is coaxial with that frame (same
    local z line, so that turning the whole group about the frame's z turns the body about
    its own z), else to a group of its own, ``world/<body>``; its descendants with it;
    every other body to ``world/frame`` (the world frame). The world poses at qpos0 come from mj_kinematics;
    ``relative`` expresses one (a member body's, a geom's) in a group's frame, where it stays
    fixed.

    Transforms: ``world/frame`` none (identity); ``world/a_axis`` the hinge body's parent
    pose (static) ∘ its model pose ∘ the rotation by θ − qpos0 about the joint axis through
    the joint anchor, as MuJoCo composes it; a shaft its frame's pose ∘ the rotation by
    ratio·θ about local z.
    """

    def __init__(self, model: mujoco.MjModel, i_b: float, i_wg: float):
        m = model
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)
        if jid < 0:
            raise ValueError(f"the model has no joint {JOINT!r}")
        d = mujoco.MjData(m)            # qpos = qpos0
        mujoco.mj_kinematics(m, d)
        self.joint_body = jb = int(m.jnt_bodyid[jid])
        self.axis = np.array(m.jnt_axis[jid], dtype=float)      # body frame, unit
        self.anchor = np.array(m.jnt_pos[jid], dtype=float)     # body frame
        self.qpos0 = float(m.qpos0[m.jnt_qposadr[jid]])
        self.names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
                      for b in range(m.nbody)]
        self.parent = [int(p) for p in m.body_parentid]
        self.xpos = np.array(d.xpos, dtype=float)          # world poses at qpos0
        self.xquat = np.array(d.xquat, dtype=float)
        self.geom_xpos = np.array(d.geom_xpos, dtype=float)
        self.geom_xquat = np.array([_mat_quat(x) for x in d.geom_xmat]).reshape(-1, 4)
        ratios = {"i_wg": i_wg, "i_b*i_wg": i_b * i_wg}
        ident = (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        frame = Group(FRAME, "static", 0, *ident)
        b = self.parent[jb]
        while b:
            if m.body_jntnum[b]:
                raise ValueError(f"the body of {JOINT!r} must hang from static bodies")
            b = self.parent[b]
        a_axis = Group(A_AXIS, "joint", jb, self.xpos[jb], self.xquat[jb], 1.0)
        self.groups = [frame, a_axis]
        shaft_of = {}                       # body name -> (group path, ratio key)
        shaft_frame = {}                    # group path -> the body giving its frame
        ids = {nm: b for b, nm in enumerate(self.names)}
        for path, key, members in SHAFTS:
            for nm in members:
                shaft_of[nm] = (path, key)
            present = [ids[nm] for nm in members if nm in ids]
            if present:
                shaft_frame[path] = present[0]
        shafts: dict[str, Group] = {}
        self.group_of = [frame] * m.nbody
        for b in range(1, m.nbody):     # MuJoCo numbers parents before their children
            nm = self.names[b]
            if b == jb:
                g = a_axis
            elif (nm in shaft_of and m.body_jntnum[b] == 0
                    and self.group_of[self.parent[b]] is frame):
                path, key = shaft_of[nm]
                g = shafts.get(path)
                if g is None:
                    f = shaft_frame[path]
                    g = shafts[path] = Group(path, "shaft", f, self.xpos[f], self.xquat[f],
                                             ratios[key])
                    self.groups.append(g)
                if not self._coaxial(g, b):
                    g = Group(f"world/{nm}", "shaft", b, self.xpos[b], self.xquat[b],
                              ratios[key])
                    self.groups.append(g)
            else:
                g = self.group_of[self.parent[b]]
                if g is not a_axis and g is not frame and m.body_jntnum[b]:
                    raise ValueError(f"body {nm!r} has a joint under a drawn shaft")
            if g is a_axis and b != jb and m.body_jntnum[b]:
                raise ValueError(f"body {nm!r}: only the one hinge {JOINT!r} is drawn")
            self.group_of[b] = g
            g.bodies.append(b)
        frame.bodies.insert(0, 0)
        self.moving = [g for g in self.groups if g.kind != "static"]

    def _coaxial(self, g: Group, b: int, tol: float = 1e-9) -> bool:
        """Whether body ``b`` turning about its own local z equals it turning with the group
        ``g`` about the group frame's z: its pose in that frame is a rotation about z and a
        shift along z."""
        p, q = self.relative(g, self.xpos[b], self.xquat[b])
        return abs(p[0]) < tol and abs(p[1]) < tol and abs(q[1]) < tol and abs(q[2]) < tol

    @staticmethod
    def relative(g: Group, pos, quat) -> tuple[np.ndarray, np.ndarray]:
        """A world pose at qpos0 (pos, wxyz) expressed in the frame of group ``g``."""
        qi = _qconj(g.quat0)
        p = np.empty(3)
        mujoco.mju_rotVecQuat(p, np.asarray(pos, dtype=float) - g.pos0, qi)
        return p, _qmul(qi, quat)

    def pose(self, g: Group, theta) -> tuple[np.ndarray, np.ndarray]:
        """(translation (N, 3), quaternion wxyz (N, 4)) of the frame of group ``g`` in the
        world at the angles ``theta`` (N,)."""
        theta = np.asarray(theta, dtype=float)
        n = len(theta)
        if g.kind == "static":
            return np.broadcast_to(g.pos0, (n, 3)), np.broadcast_to(g.quat0, (n, 4))
        if g.kind == "shaft":
            spin = _axis_quat(np.array([0.0, 0.0, 1.0]), g.ratio * theta)
            return np.broadcast_to(g.pos0, (n, 3)), spin @ _left_matrix(g.quat0).T
        # the hinge: its world pose at qpos0 (parent pose ∘ model pose, the parent static)
        # followed by the rotation by θ − qpos0 about the joint axis through the anchor
        jb = g.frame_body
        ang = theta - self.qpos0
        a = self.anchor
        if a.any():   # p = p0 + R0 (a − Rj a): the anchor stays put while the body turns
            c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
            ra = a * c + np.cross(self.axis, a) * s + self.axis * (self.axis @ a) * (1 - c)
            pos = self.xpos[jb] + (a - ra) @ _quat_mat(g.quat0).T
        else:
            pos = np.broadcast_to(self.xpos[jb], (n, 3))
        return pos, _axis_quat(self.axis, ang) @ _left_matrix(g.quat0).T

    def columns(self, theta) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(entity path, translation (N, 3) float32, quaternion xyzw (N, 4) float32) of every
        moving group, in the world frame (the groups are children of ``world``)."""
        out = []
        for g in self.moving:
            pos, q = self.pose(g, theta)
            out.append((g.path, np.asarray(pos, dtype=np.float32), _xyzw(q)))
        return out



# --------------------------------------------------------------------------- static scene

def _rgba(m: mujoco.MjModel, gs) -> np.ndarray:
    return np.clip(np.round(m.geom_rgba[gs] * 255), 0, 255).astype(np.uint8)


def _primitives(m: mujoco.MjModel, geoms: list[int], pos: np.ndarray, quat: np.ndarray) -> list:
    """The geoms ``geoms`` as Rerun archetypes, at the poses ``pos`` (n, 3), ``quat`` (n, 4)
    wxyz in their entity's frame: one batch per kind, one instance per geom (labelled with
    its name), MuJoCo's rgba as the colour."""
    G = mujoco.mjtGeom
    kinds: dict[int, list[int]] = {}
    for i, g in enumerate(geoms):
        t = int(m.geom_type[g])
        kinds.setdefault(G.mjGEOM_ELLIPSOID if t == G.mjGEOM_SPHERE else t, []).append(i)
    out = []
    for kind, ii in kinds.items():
        gs = [geoms[i] for i in ii]
        size, p, q = m.geom_size[gs], pos[ii], quat[ii]
        common = dict(quaternions=_xyzw(q), colors=_rgba(m, gs), fill_mode="solid",
                      labels=[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
                              for g in gs], show_labels=False)
        if kind == G.mjGEOM_BOX:
            out.append(rr.Boxes3D(half_sizes=size, centers=p, **common))
        elif kind == G.mjGEOM_CYLINDER:   # MuJoCo: radius, half-length along local z
            out.append(rr.Cylinders3D(lengths=2 * size[:, 1], radii=size[:, 0], centers=p,
                                      **common))
        elif kind == G.mjGEOM_CAPSULE:
            # MuJoCo's capsule is centred on pos; Rerun's starts at its translation, along +z
            zaxis = np.array([_quat_mat(x)[:, 2] for x in q])
            out.append(rr.Capsules3D(lengths=2 * size[:, 1], radii=size[:, 0],
                                     translations=p - zaxis * size[:, 1:2], **common))
        elif kind == G.mjGEOM_ELLIPSOID:   # a sphere is an ellipsoid of equal half sizes
            half = np.where((m.geom_type[gs] == G.mjGEOM_SPHERE)[:, None], size[:, :1], size)
            out.append(rr.Ellipsoids3D(half_sizes=half, centers=p, **common))
        # plane, height field, mesh, sdf: not drawn
    return out


def model_key(m: mujoco.MjModel) -> bytes:
    """What the static scene depends on (the twin rebuilds models per run, often identical)."""
    parts = (m.geom_type, m.geom_size, m.geom_pos, m.geom_quat, m.geom_rgba, m.geom_bodyid,
             m.body_pos, m.body_quat, m.body_parentid, m.body_jntnum, m.jnt_bodyid, m.jnt_axis,
             m.jnt_pos, m.qpos0, m.names)
    return b"|".join(np.ascontiguousarray(a).tobytes() for a in parts)


def scene(m: mujoco.MjModel, kin: Kinematics | None = None) -> list[tuple[str, list]]:
    """The static scene as (entity path, [archetypes]): the view coordinates on ``world``, and
    per rigid group all its geoms in the group's frame."""
    kin = Kinematics(m, 1.0, 1.0) if kin is None else kin   # (the groups: any ratios)
    out = [("world", [rr.ViewCoordinates.RIGHT_HAND_Z_UP])]
    for g in kin.groups:
        members = set(g.bodies)
        geoms = [i for i in range(m.ngeom) if int(m.geom_bodyid[i]) in members]
        if not geoms:
            continue
        poses = [kin.relative(g, kin.geom_xpos[i], kin.geom_xquat[i]) for i in geoms]
        parts = _primitives(m, geoms, np.array([p for p, _ in poses]),
                            np.array([q for _, q in poses]))
        if parts:
            out.append((g.path, parts))
    return out


_SCENES: dict[bytes, list] = {}   # model signature -> its static scene


def static_scene(model: mujoco.MjModel, key: bytes | None = None,
                 kin: Kinematics | None = None) -> list:
    """``scene(model)``, built once per distinct geometry (the twin compiles a fresh, usually
    identical, model for every run). ``key``: its ``model_key``; ``kin``: its Kinematics if
    already built (any ratios)."""
    key = model_key(model) if key is None else key
    hit = _SCENES.get(key)
    if hit is None:
        if len(_SCENES) >= 8:
            _SCENES.clear()
        hit = _SCENES[key] = scene(model, kin)
    return hit


_KINEMATICS: dict[tuple, Kinematics] = {}


def kinematics(model: mujoco.MjModel, i_b: float, i_wg: float,
               key: bytes | None = None) -> Kinematics:
    """``Kinematics(model, i_b, i_wg)``, cached per geometry and ratios."""
    k = (model_key(model) if key is None else key, float(i_b), float(i_wg))
    kin = _KINEMATICS.get(k)
    if kin is None:
        if len(_KINEMATICS) >= 16:
            _KINEMATICS.clear()
        kin = _KINEMATICS[k] = Kinematics(model, i_b, i_wg)
    return kin
