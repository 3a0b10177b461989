"""A Rerun recording (.rrd) of one run, on rerun-sdk's public API (``rerun``): the scene, the
series and the default layout, sent from a Result (``writing_rrd``, ``write_rrd``) or batch by
batch while a run goes (``Recorder``, used by ``twin.faces.live``).

Layout (docs/recording.md is the user's guide):

* ``world``: the view coordinates (z up). The scene is drawn as four rigid groups, each one
  entity directly under ``world`` holding the geoms of all its bodies (transformed once,
  from the compiled model as written (``result.plant.full_model``) at qpos0, into the
  group's frame; static, one batch per primitive kind, one instance per geom labelled with
  its name, the geom's colour; planes, height fields and meshes are skipped) and the group's
  world transform:

  - ``world/frame``: every static body (support, motor housing, belt, locking mechanism,
    encoder head, ...), in the world frame, no transform;
  - ``world/a_axis``: the body of the ``a_axis`` hinge (the gear) and everything under it
    (spindle box, support shaft, brake, encoder scale, load block), in the gear's frame,
    turned by θ about the joint axis through the joint anchor (world +y through (0, 0, 1));
  - ``world/worm_shaft`` (worm, big pulley) and ``world/motor_shaft`` (motor rotor,
    expansion sleeve, small pulley): the motor side, static in MuJoCo, each body spinning
    about its local z (world +x); the bodies of one shaft are coaxial (checked: a body whose
    local z is not its shaft frame's z line gets a group of its own, ``world/<body>``), so
    the whole shaft turns as one, by i_wg·θ resp. i_b·i_wg·θ about the local z of its first
    body (worm, motor rotor). Sign convention (the model does not fix the worm's hand):
    positive θ turns the motor side positively about its local z. An open belt turns both
    pulleys the same way, so one sign serves the whole motor side.

  The three moving groups get one transform row per physics step (translation and
  quaternion columns), computed here in closed form from θ, vectorised over all rows.
* ``signals/...``: the plant at the physics rate, one entity per plot, series drawn alike
  and plotted together sharing it as a multi-series Scalars column (``PLANT_SERIES``:
  ``signals/position`` θ, θ_ref, θ_meas; ``signals/error`` e; ``signals/speed`` θ̇, θ̇_ref;
  ``signals/torque`` τ_m, τ_lt; ``signals/mesh`` P_loss and the mesh mode; one column each,
  named with its unit in its static SeriesLines); ``controller/...``: at the control
  instants, one entity per plot (``controller_plots``): ``controller/output`` τ_cmd (before
  saturation) with every controller signal in Nm, FSMC's s, f̂, ĝ and θ_p1, θ_p2 pairwise
  grouped (``CONTROLLER_PLOTS``), every other signal ``controller/<name>``.

Time: one timeline, ``sim_time`` (a duration, the simulated time in exact integer ns; the
physics step k is at k·dt, control instant k at step k·n_sub). Everything time-varying is
sent as whole columns (``RecordingStream.send_columns`` with a ``TimeColumn``), one call per
entity and batch; the static content (scene, view coordinates, series styles) with
``log(..., static=True)``; the default layout as an ``rerun.blueprint.Blueprint``.

The file: rerun encodes the stream into a ``BinaryStream`` and this module writes its bytes
(``RrdFile``) to a temporary name beside the target, renamed into place once complete, so
that a write error (a full disk, a file size limit) is an ordinary OSError raised here, at
once, and never leaves a partial file; a target that exists and is not a regular file (a
device, a directory) is refused and left alone.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
import uuid
from pathlib import Path

import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from twin.outputs.files import FILE_MODE

APP_ID = "a_axis"
JOINT = "a_axis"
# the rigid groups drawn as one entity each (see Kinematics)
FRAME = "world/frame"       # every static body
A_AXIS = "world/a_axis"     # the hinge's body and its descendants: turn by θ
# the motor side (static in MuJoCo, each body spins about its local z): per shaft, its path,
# the ratio it turns with, its bodies (the first one present gives the shaft's frame)
SHAFTS = (("world/worm_shaft", "i_wg", ("worm", "big_pulley")),
          ("world/motor_shaft", "i_b*i_wg", ("motor_rotor", "expansion_sleeve",
                                             "small_pulley")))

# entity, zero-order hold, and per series: Result attribute, series name (with unit), colour.
# Series drawn alike and plotted together share one entity (one multi-series Scalars column,
# one send_columns call per batch); one entity, one plot.
PLANT_SERIES = (
    ("signals/position", False, (("theta", "θ (rad)", (31, 119, 180)),
                                 ("theta_ref", "θ_ref = x_d (rad)", (255, 127, 14)),
                                 ("theta_meas", "θ measured, encoder (rad)", (148, 103, 189)))),
    ("signals/error", False, (("error", "e = θ − x_d (rad)", (214, 39, 40)),)),
    ("signals/speed", False, (("theta_dot", "θ̇ (rad/s)", (31, 119, 180)),
                              ("theta_ref_dot", "θ̇_ref = ẋ_d (rad/s)", (255, 127, 14)))),
    ("signals/torque", True, (("tau_m", "τ_m motor torque (Nm)", (44, 160, 44)),
                              ("tau_load", "τ_lt load torque on the gear (Nm)", (140, 86, 75)))),
    ("signals/mesh", True, (("p_loss", "P_loss mesh loss power (W)", (227, 119, 194)),
                            ("mode", "mesh mode (0 stuck, 1 fwd, 2 back)", (127, 127, 127)))),
)
PLANT_PLOTS = {"signals/position": "Position θ, θ_ref, θ_meas (rad)",
               "signals/error": "Tracking error e (rad)",
               "signals/speed": "Speed θ̇, θ̇_ref (rad/s)",
               "signals/torque": "Torque τ_m, τ_lt (Nm)",
               "signals/mesh": "Mesh loss power (W), mode"}
# the controller, at the control instants: its output before saturation and every internal
# signal in Nm share ``OUTPUT`` (one plot); then the ``CONTROLLER_PLOTS`` the controller has
# all the signals of (entity, plot title, signal names); every other signal gets its own
# entity controller/<name> and plot
OUTPUT = "controller/output"
TAU_CMD_LABEL = "τ_cmd controller output before saturation (Nm)"
CONTROLLER_PLOTS = (
    ("controller/estimates", "Sliding variable s, fuzzy estimates f̂, ĝ",
     ("s", "f_hat", "g_hat")),
    ("controller/pi_gains", "Adaptive PI gains θ_p1, θ_p2", ("theta_p1", "theta_p2")),
)
CONTROLLER_COLORS = ((188, 189, 34), (23, 190, 207), (214, 39, 40), (148, 103, 189),
                     (140, 86, 75))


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


def _model_key(m: mujoco.MjModel) -> bytes:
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
    identical, model for every run). ``key``: its ``_model_key``; ``kin``: its Kinematics if
    already built (any ratios)."""
    key = _model_key(model) if key is None else key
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
    k = (_model_key(model) if key is None else key, float(i_b), float(i_wg))
    kin = _KINEMATICS.get(k)
    if kin is None:
        if len(_KINEMATICS) >= 16:
            _KINEMATICS.clear()
        kin = _KINEMATICS[k] = Kinematics(model, i_b, i_wg)
    return kin


# --------------------------------------------------------------------------- series and plots

def _ns(t) -> np.ndarray:
    """Times (s) as exact integer ns."""
    return np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64)


def _time(t_ns: np.ndarray) -> list:
    """The ``sim_time`` index of ``send_columns`` (int ns, exact)."""
    return [rr.TimeColumn("sim_time", duration=np.asarray(t_ns, dtype=np.int64)
                          .astype("timedelta64[ns]"))]


def plots(names, units: dict, has_cmd: bool) -> list[tuple[str, str, tuple]]:
    """(entity, plot title, signal names) of the controller's series at the control instants
    (controller signals ``names`` with their ``units``; ``has_cmd``: the output before
    saturation "tau_cmd" is recorded), one entity and plot each, in order: ``OUTPUT``
    (τ_cmd and every signal in Nm), the ``CONTROLLER_PLOTS`` the controller has all the
    signals of, then one per remaining signal (``controller/<name>``). Titles carry units."""
    names = list(names)
    out, used = [], set()
    nm_out = [nm for nm in names if units.get(nm) == "Nm"]
    if has_cmd or nm_out:
        sel = (("tau_cmd",) if has_cmd else ()) + tuple(nm_out)
        title = ", ".join((["τ_cmd"] if has_cmd else []) + nm_out)
        out.append((OUTPUT, f"Controller output {title} (Nm)", sel))
        used.update(nm_out)
    for path, title, sel in CONTROLLER_PLOTS:
        if (all(nm in names and nm not in used for nm in sel)
                and path.rpartition("/")[2] not in names):
            us = ", ".join(units.get(nm, "-") for nm in sel)
            out.append((path, f"{title} ({us})", sel))
            used.update(sel)
    out += [(f"controller/{nm}", f"{nm} ({units.get(nm, '-')})", (nm,)) for nm in names
            if nm not in used]
    return out


def controller_plots(result) -> list[tuple[str, str, tuple]]:
    """``plots`` of ``result``'s controller (its signals with a value per control instant)."""
    n = len(result.t_control)
    names = [nm for nm, v in result.signals.items() if len(v) >= n]
    has_cmd = bool(result.tau_cmd is not None and n and len(result.tau_cmd) == n)
    return plots(names, result.signal_units, has_cmd)


def _label(units: dict, name: str) -> str:
    if name == "tau_cmd":
        return TAU_CMD_LABEL
    unit = units.get(name, "")
    return f"{name} ({unit})" if unit else name


def styles(ctrl_plots, units: dict) -> list[tuple[str, rr.SeriesLines]]:
    """The static series styles (entity, SeriesLines: one name with its unit and one colour
    per series; the held ones drawn as steps) of the plant's entities and ``ctrl_plots``."""
    out = []
    for path, hold, series in PLANT_SERIES:
        out.append((path, rr.SeriesLines(names=[nm for _, nm, _ in series],
                                         colors=[c for _, _, c in series],
                                         interpolation_mode="StepAfter" if hold else None)))
    for path, _, names in ctrl_plots:
        out.append((path, rr.SeriesLines(
            names=[_label(units, nm) for nm in names],
            colors=[CONTROLLER_COLORS[i % len(CONTROLLER_COLORS)] for i in range(len(names))],
            interpolation_mode="StepAfter")))
    return out


# --------------------------------------------------------------------------- the blueprint

def layout(ctrl_plots) -> tuple:
    """The default layout, as nested tuples: ("horizontal"|"vertical", name, column shares,
    children) and ("3D"|"TimeSeries", view name, origin). The 3D scene | the plant's plots
    (position, tracking error, speed, torque, mesh) | the controller's state."""
    plant = ("vertical", "Plant", None,
             tuple(("TimeSeries", title, f"/{path}") for path, title in PLANT_PLOTS.items()))
    views = tuple(("TimeSeries", title, f"/{path}") for path, title, _ in ctrl_plots)
    cols, shares = [("3D", "A-axis (MJCF geometry)", "/world"), plant], [2.0, 2.0]
    if views:
        cols.append(("vertical", "Controller state", None, views))
        shares.append(1.3)
    return ("horizontal", None, tuple(shares), tuple(cols))


def _node(node):
    if node[0] in ("horizontal", "vertical"):
        kind, name, shares, children = node
        cls = rrb.Horizontal if kind == "horizontal" else rrb.Vertical
        kw = {"column_shares": list(shares)} if shares and kind == "horizontal" else {}
        return cls(*(_node(c) for c in children), name=name, **kw)
    cls, name, origin = node
    view = rrb.Spatial3DView if cls == "3D" else rrb.TimeSeriesView
    return view(origin=origin, name=name)


def blueprint(lay) -> rrb.Blueprint:
    """The ``rerun.blueprint.Blueprint`` of a ``layout``."""
    return rrb.Blueprint(_node(lay))


# --------------------------------------------------------------------------- sending

def _col(src, name: str) -> np.ndarray:
    if name == "error":
        return np.asarray(_col(src, "theta"), dtype=np.float64) - _col(src, "theta_ref")
    v = src[name] if isinstance(src, dict) else getattr(src, name)
    return np.asarray(v, dtype=np.float64)


class Recorder:
    """What one run's recording sends to a ``rerun.RecordingStream``: ``start`` the static
    content (scene, series styles) once, then any number of batches of rows (``plant``: the
    physics-rate rows, ``control``: the control-rate rows), whose times follow each other.

    ``model``: the compiled model to draw (None: no scene); ``i_b``, ``i_wg``: the drive
    ratios; ``ctrl_plots``: ``plots(...)`` of the controller; ``units``: its signal units.
    """

    def __init__(self, rec: rr.RecordingStream, model, i_b: float, i_wg: float,
                 ctrl_plots, units: dict):
        self.rec, self.ctrl_plots, self.units = rec, list(ctrl_plots), dict(units)
        self.model = model
        if model is not None:
            self.key = _model_key(model)
            self.kin = kinematics(model, i_b, i_wg, self.key)
        else:
            self.key = self.kin = None

    def start(self, name: str | None = None) -> None:
        """The recording's name (shown by the viewer), the static scene and series styles."""
        if name:
            self.rec.send_recording_name(str(name))
        if self.model is not None:
            for path, parts in static_scene(self.model, self.key, self.kin):
                self.rec.log(path, *parts, static=True)
        for path, style in styles(self.ctrl_plots, self.units):
            self.rec.log(path, style, static=True)

    def plant(self, rows) -> None:
        """Physics-rate rows (a Result or a dict of arrays: t, theta, theta_dot, theta_ref,
        theta_ref_dot, theta_meas, tau_m, tau_load, p_loss, mode): the moving groups'
        transforms and the plant's series."""
        t_ns = _ns(_col(rows, "t"))
        if not len(t_ns):
            return
        send = self.rec.send_columns
        if self.kin is not None:
            theta = _col(rows, "theta")
            ok = np.isfinite(theta)   # a diverged run's last row may not be
            idx = _time(t_ns if ok.all() else t_ns[ok])
            if ok.any():
                for path, pos, quat in self.kin.columns(theta[ok]):
                    send(path, indexes=idx, columns=rr.Transform3D.columns(
                        translation=pos, quaternion=quat))
        idx = _time(t_ns)
        for path, _, series in PLANT_SERIES:
            values = np.column_stack([_col(rows, attr) for attr, _, _ in series])
            send(path, indexes=idx, columns=rr.Scalars.columns(scalars=values))

    def control(self, t_control, values: dict) -> None:
        """Control-rate rows: the instants (s) and per signal name (and "tau_cmd") its values."""
        tc_ns = _ns(t_control)
        if not len(tc_ns) or not self.ctrl_plots:
            return
        idx = _time(tc_ns)
        for path, _, names in self.ctrl_plots:
            cols = np.column_stack([np.asarray(values[nm], dtype=np.float64)[:len(tc_ns)]
                                    for nm in names])
            self.rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=cols))


def _drive_ratios(derived) -> tuple[float, float]:
    """(i_b, i_wg) of the run's plant; a result without them: the model's own."""
    der = derived or {}
    if "i_b" not in der or "i_wg" not in der:
        from twin.core.plant import model_defaults
        der = {**model_defaults(), **der}
    return float(der["i_b"]), float(der["i_wg"])


def recorder_of(rec: rr.RecordingStream, result) -> Recorder:
    """The ``Recorder`` of ``result`` (its model, drive ratios and controller)."""
    model = getattr(result.plant, "full_model", None)
    return Recorder(rec, model if len(result.t) else None, *_drive_ratios(result.derived),
                    controller_plots(result), result.signal_units)


def log_result(rec: rr.RecordingStream, result) -> None:
    """Send the whole recording of ``result`` (static content, then every row) to ``rec``."""
    r = recorder_of(rec, result)
    r.start(getattr(result.scenario, "name", None))
    r.plant(result)
    values = dict(result.signals)
    if result.tau_cmd is not None:
        values["tau_cmd"] = result.tau_cmd
    r.control(result.t_control, values)


# --------------------------------------------------------------------------- the file

FLUSH_TIMEOUT_S = 30.0   # the longest wait for rerun's encoder (an error past it)


def check_target(path: Path) -> None:
    """Raise OSError if ``path`` exists and is not a regular file (a directory, a device, a
    pipe): a recording replaces only a regular file."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISREG(st.st_mode):
        raise OSError(errno.EEXIST if not stat.S_ISDIR(st.st_mode) else errno.EISDIR,
                      "exists and is not a regular file", str(path))


class RrdFile:
    """An .rrd file filled from a ``rerun.BinaryStream``: ``close`` flushes the recording,
    disconnects it (the footer), writes the stream's bytes to a temporary file beside
    ``path``, fsyncs and renames it into place; ``discard`` drops it. Any write error is an
    OSError from here; the temporary file is then gone, ``path`` untouched.

    The bytes are read from the stream once, at the end: rerun's binary sink writes the
    footer's chunk offsets relative to what is still unread, so a file read in pieces while
    chunks are still coming gets a corrupt footer (seen with rerun-sdk 0.41). Until then
    rerun holds the encoded stream in memory (~0.07 MB per simulated second here)."""

    def __init__(self, path, stream: rr.BinaryStream):
        self.path = Path(path)
        check_target(self.path)
        self.stream = stream
        self.tmp = self.f = None

    def _open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp",
                                   dir=self.path.parent)
        self.tmp, self.f = Path(tmp), os.fdopen(fd, "wb")

    def close(self, rec: rr.RecordingStream) -> Path:
        """Finish the file (everything sent to ``rec`` so far, the footer) and rename it.
        ``rec`` is flushed (a failing other sink, e.g. an unreachable viewer, does not cost
        the file) and disconnected, each waited for at most ``FLUSH_TIMEOUT_S``."""
        try:
            with contextlib.suppress(Exception):   # rerun: RuntimeError (timeout, gRPC)
                rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            if not _disconnect(rec, FLUSH_TIMEOUT_S):      # ends the stream: the footer
                raise OSError(errno.ETIMEDOUT, "the recording was not finished within "
                              f"{FLUSH_TIMEOUT_S:g} s", str(self.path))
            data = self.stream.read(flush=False)
            check_target(self.path)
            self._open()
            if data:
                self.f.write(data)
            self.f.flush()
            os.fchmod(self.f.fileno(), FILE_MODE)
            os.fsync(self.f.fileno())
            self.f.close()
            check_target(self.path)
            os.replace(self.tmp, self.path)
        except BaseException:
            self.discard()
            raise
        return self.path

    def discard(self) -> None:
        if self.f is not None:
            with contextlib.suppress(OSError):
                self.f.close()
        if self.tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.tmp)


def _disconnect(rec: rr.RecordingStream, timeout: float) -> bool:
    """``rec.disconnect()`` (flushes and closes every sink), waited for at most ``timeout``
    s (in a thread of its own: rerun's disconnect has no timeout); whether it finished."""
    import threading
    th = threading.Thread(target=rec.disconnect, name="rerun-disconnect", daemon=True)
    th.start()
    th.join(timeout)
    return not th.is_alive()


def new_recording(recording_id=None) -> rr.RecordingStream:
    """A recording stream of its own (not the global one), id ``recording_id`` or a fresh
    UUID (so that several runs opened in one viewer stay apart)."""
    rid = str(recording_id) if recording_id is not None else str(uuid.uuid4())
    return rr.RecordingStream(APP_ID, recording_id=rid)


@contextlib.contextmanager
def writing_rrd(result, path, *, recording_id=None):
    """Send the recording of ``result`` to ``path`` and yield while rerun encodes it: work
    done inside the block (other outputs of the run) overlaps with that. Leaving the block
    waits for the encoder, writes the file and renames it into place; an exception inside
    the block (or while writing) leaves no file, and a previous file at ``path`` as it was.

    ``recording_id``: the Rerun recording id (default: a fresh UUID).
    """
    rec = new_recording(recording_id)
    stream = rec.binary_stream()
    out = RrdFile(path, stream)
    try:
        rec.send_blueprint(blueprint(layout(controller_plots(result))), make_active=False,
                           make_default=True)
        log_result(rec, result)
        yield out.path
    except BaseException:
        out.discard()
        rec.disconnect()
        raise
    out.close(rec)


def write_rrd(result, path, *, recording_id=None) -> Path:
    """Write the recording of ``result`` to ``path`` (atomically, no viewer) and return it
    (``writing_rrd`` with nothing to overlap)."""
    with writing_rrd(result, path, recording_id=recording_id):
        pass
    return Path(path)
