"""A Rerun recording (.rrd) of one run, built from its Result (nothing is re-simulated).

Layout (docs/recording.md is the user's guide):

* ``world``: the view coordinates (z up). The scene is drawn as four rigid groups, each one
  entity directly under ``world`` holding the geoms of all its bodies (transformed once,
  from the compiled model as written (``result.plant.full_model``) at qpos0, into the group's frame; static,
  one batch per primitive kind, one instance per geom labelled with its name, the geom's
  colour; planes, height fields and meshes are skipped) and the group's world transform:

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
  Per-group rather than per-body or per-geom entities: every chunk costs ~0.1-0.2 ms to
  send, encode and index whatever its size, and the scene is sent with every recording.
* ``signals/...``: the plant at the physics rate, one entity per plot, series drawn alike
  and plotted together sharing it as a multi-series Scalars column (``PLANT_SERIES``:
  ``signals/position`` θ, θ_ref, θ_meas; ``signals/error`` e; ``signals/speed`` θ̇, θ̇_ref;
  ``signals/torque`` τ_m, τ_lt; ``signals/mesh`` P_loss and the mesh mode; one column each,
  named with its unit in its SeriesLines); ``controller/...``: at the control instants, one
  entity per plot (``controller_plots``): ``controller/output`` τ_cmd (before saturation)
  with every controller signal in Nm, FSMC's s, f̂, ĝ and θ_p1, θ_p2 pairwise grouped
  (``CONTROLLER_PLOTS``), every other signal ``controller/<name>``. No text log or summary
  document: each would be one more chunk (the mode is a series of ``signals/mesh``).

Time: one timeline, ``sim_time`` (a duration, the simulated time in exact integer ns; the
physics step k is at k·dt, control instant k at step k·n_sub). Everything time-varying is
sent with ``send_columns``: there is no per-step log call. The file is written headless (no
viewer is started) to a temporary name beside the target and renamed into place.

Cost (the issue: recording a 10 s run must add < 20 % to its wall time). Nearly all of it
is per chunk (~0.1 ms each to send, encode and index in the footer, whatever its size), so
the layout keeps the chunk count low: one entity per rigid group, one entity per plot, one
timeline, and a blueprint of the 3D view and one view per plot entity only (no text views,
no time-panel entity).
What depends only on the model or on the controller's signal names is built once per
process: the static scene chunks, the series styles, and the default blueprint, whose
chunks are replayed into each file through rerun's (private) bindings, falling back to the
public ``rec.save(default_blueprint=...)`` if those are missing.
"""

from __future__ import annotations

import functools
import tempfile
import uuid
from pathlib import Path

import mujoco
import numpy as np
import rerun as rr          # imported here, so that importing this module checks it is there
import rerun.blueprint as rrb
from rerun.chunk import Chunk, RrdReader

from twin.io import atomic_path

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
# Series drawn alike and plotted together share one entity (one chunk instead of several:
# every chunk costs far more to send and encode than its bytes); one entity, one plot.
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

def _primitives(m: mujoco.MjModel, geoms: list[int], pos: np.ndarray, quat: np.ndarray) -> list:
    """The geoms ``geoms`` as Rerun primitives, at the poses ``pos`` (n, 3), ``quat`` (n, 4)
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
        kw = dict(quaternions=_xyzw(q), fill_mode="solid", show_labels=False,
                  labels=[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
                          for g in gs],
                  colors=np.clip(np.round(m.geom_rgba[gs] * 255), 0, 255).astype(np.uint8))
        if kind == G.mjGEOM_BOX:
            out.append(rr.Boxes3D(half_sizes=size, centers=p, **kw))
        elif kind == G.mjGEOM_CYLINDER:   # MuJoCo: radius, half-length along local z
            out.append(rr.Cylinders3D(lengths=2 * size[:, 1], radii=size[:, 0], centers=p,
                                      **kw))
        elif kind == G.mjGEOM_CAPSULE:
            # MuJoCo's capsule is centred on pos; Rerun's starts at its translation, along +z
            zaxis = np.array([_quat_mat(x)[:, 2] for x in q])
            out.append(rr.Capsules3D(lengths=2 * size[:, 1], radii=size[:, 0],
                                     translations=p - zaxis * size[:, 1:2], **kw))
        elif kind == G.mjGEOM_ELLIPSOID:   # a sphere is an ellipsoid of equal half sizes
            half = np.where((m.geom_type[gs] == G.mjGEOM_SPHERE)[:, None], size[:, :1], size)
            out.append(rr.Ellipsoids3D(half_sizes=half, centers=p, **kw))
        # plane, height field, mesh, sdf: not drawn
    return out


def _model_key(m: mujoco.MjModel) -> bytes:
    """What the static scene depends on (the twin rebuilds models per run, often identical)."""
    parts = (m.geom_type, m.geom_size, m.geom_pos, m.geom_quat, m.geom_rgba, m.geom_bodyid,
             m.body_pos, m.body_quat, m.body_parentid, m.body_jntnum, m.jnt_bodyid, m.jnt_axis,
             m.jnt_pos, m.qpos0, m.names)
    return b"|".join(np.ascontiguousarray(a).tobytes() for a in parts)


_SCENES: dict[bytes, tuple] = {}   # model signature -> static scene


def _build_static_scene(m: mujoco.MjModel) -> tuple:
    """Static chunks: the view coordinates on ``world``, and per rigid group one chunk with
    all its geoms in the group's frame (a chunk costs far more than its bytes)."""
    kin = Kinematics(m, 1.0, 1.0)
    chunks = [_static_chunk("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)]
    for g in kin.groups:
        members = set(g.bodies)
        geoms = [i for i in range(m.ngeom) if int(m.geom_bodyid[i]) in members]
        if not geoms:
            continue
        poses = [kin.relative(g, kin.geom_xpos[i], kin.geom_xquat[i]) for i in geoms]
        archs = _primitives(m, geoms, np.array([p for p, _ in poses]),
                            np.array([q for _, q in poses]))
        if archs:
            chunks.append(_static_chunk(g.path, *archs))
    return tuple(chunks)


def static_scene(model: mujoco.MjModel, key: bytes | None = None) -> tuple:
    """The static scene of ``model``, built once per distinct geometry (the twin compiles a
    fresh, usually identical, model for every run). ``key``: ``_model_key(model)``."""
    key = _model_key(model) if key is None else key
    scene = _SCENES.get(key)
    if scene is None:
        if len(_SCENES) >= 8:
            _SCENES.clear()
        scene = _SCENES[key] = _build_static_scene(model)
    return scene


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


def _static_chunk(path: str, *archs):
    """One static chunk holding the archetypes ``archs``: built once, sent to every recording
    (sending a prebuilt chunk skips the conversion that dominates a small ``log``)."""
    cols = [b.partition([len(b.as_arrow_array())])
            for arch in archs for b in arch.as_component_batches()]
    return Chunk.from_columns(path, indexes=[], columns=cols)


@functools.lru_cache(maxsize=256)
def _series_style(path: str, names: tuple, colors: tuple, hold: bool):
    """The static SeriesLines chunk of ``path`` (one name and colour per series)."""
    if hold:   # zero-order hold: the value of row i holds on [t_i, t_i+1)
        style = rr.SeriesLines(names=list(names), colors=list(colors),
                               interpolation_mode="StepAfter")
    else:
        style = rr.SeriesLines(names=list(names), colors=list(colors))
    return _static_chunk(path, style)


# --------------------------------------------------------------------------- the recording

def _indexes(t: np.ndarray) -> list:
    """The ``sim_time`` index of rows at the times ``t`` (s), in exact integer ns."""
    ns = np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    return [rr.TimeColumn("sim_time", duration=ns)]


def _send_series(rec, path, values, names, colors, hold, idx, statics: list) -> None:
    """``values``: (rows,) for one series or (rows, k) for k series on one entity."""
    statics.append(_series_style(path, tuple(names), tuple(colors), hold))
    rec.send_columns(path, indexes=idx,
                     columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))


def _label(result, name: str) -> str:
    unit = result.signal_units.get(name, "")
    return f"{name} ({unit})" if unit else name


def controller_plots(result) -> list[tuple[str, str, tuple]]:
    """(entity, plot title, signal names) of the controller's series at the control instants,
    one entity and plot each, in order: ``OUTPUT`` (``"tau_cmd"``, the output before
    saturation, if the run has it, and every signal in Nm), the ``CONTROLLER_PLOTS`` the
    controller has all the signals of, then one per remaining signal (``controller/<name>``).
    Titles carry the units."""
    sig, units = result.signals, result.signal_units
    n = len(result.t_control)
    sig = {nm: v for nm, v in sig.items() if len(v) >= n}
    out, used = [], set()
    nm_out = [nm for nm in sig if units.get(nm) == "Nm"]
    has_cmd = result.tau_cmd is not None and n and len(result.tau_cmd) == n
    if has_cmd or nm_out:
        names = (("tau_cmd",) if has_cmd else ()) + tuple(nm_out)
        title = ", ".join((["τ_cmd"] if has_cmd else []) + nm_out)
        out.append((OUTPUT, f"Controller output {title} (Nm)", names))
        used.update(nm_out)
    for path, title, names in CONTROLLER_PLOTS:
        if (all(nm in sig and nm not in used for nm in names)
                and path.rpartition("/")[2] not in sig):
            us = ", ".join(units.get(nm, "-") for nm in names)
            out.append((path, f"{title} ({us})", names))
            used.update(names)
    out += [(f"controller/{nm}", f"{nm} ({units.get(nm, '-')})", (nm,)) for nm in sig
            if nm not in used]
    return out


def blueprint(result):
    """The default layout: the 3D scene | the plant's plots (position, tracking error, speed,
    torque, mesh) | the controller's state. Nothing else: every view is two chunks and every
    container one in each file."""
    TS = rrb.TimeSeriesView
    plant = rrb.Vertical(*[TS(name=title, origin=f"/{path}")
                           for path, title in PLANT_PLOTS.items()], name="Plant")
    views = [TS(name=title, origin=f"/{path}") for path, title, _ in controller_plots(result)]
    cols = [rrb.Spatial3DView(name="A-axis (MJCF geometry)", origin="/world"), plant]
    shares = [2, 2]
    if views:
        cols.append(rrb.Vertical(*views, name="Controller state"))
        shares.append(1.3)
    # no TimePanel: sim_time is the recording's only timeline, so the viewer selects it (the
    # panel's blueprint entity would be one more chunk in every file)
    return rrb.Blueprint(rrb.Horizontal(*cols, column_shares=shares), collapse_panels=False)


def log_result(rec, result) -> None:
    """Log everything about ``result`` into the recording stream ``rec``."""

    n = len(result.t)
    t = np.asarray(result.t, dtype=float)
    idx = _indexes(t)
    statics = []     # static chunks, sent together at the end

    # 3D scene: the static part is cached per model; the moving bodies are columns
    model = getattr(result.plant, "full_model", None)
    if model is not None and n:
        key = _model_key(model)
        statics.extend(static_scene(model, key))
        der = result.derived or {}
        kin = kinematics(model, float(der.get("i_b", 2.0)), float(der.get("i_wg", 90.0)), key)
        theta = np.asarray(result.theta, dtype=float)
        ok = np.isfinite(theta)   # a diverged run's last row may not be
        body_idx = idx if ok.all() else _indexes(t[ok])
        for path, pos, quat in kin.columns(theta[ok]):   # one column set per moving group
            rec.send_columns(path, indexes=body_idx, columns=rr.Transform3D.columns(
                translation=pos, quaternion=quat))

    # the plant, physics rate
    for path, hold, series in PLANT_SERIES:
        values = [np.asarray(getattr(result, attr), dtype=np.float64) for attr, _, _ in series]
        _send_series(rec, path, values[0] if len(values) == 1 else np.column_stack(values),
                     [nm for _, nm, _ in series], [c for _, _, c in series], hold, idx, statics)

    # the controller, control rate
    tc = np.asarray(result.t_control, dtype=float)
    if len(tc):
        cidx = _indexes(tc)
        for path, _, names in controller_plots(result):
            values, labels = [], []
            for nm in names:
                if path == OUTPUT and nm == "tau_cmd":
                    values.append(np.asarray(result.tau_cmd, dtype=np.float64))
                    labels.append(TAU_CMD_LABEL)
                else:
                    values.append(np.asarray(result.signals[nm], dtype=np.float64)[:len(tc)])
                    labels.append(_label(result, nm))
            _send_series(rec, path, values[0] if len(values) == 1 else np.column_stack(values),
                         labels, [CONTROLLER_COLORS[i % len(CONTROLLER_COLORS)]
                                              for i in range(len(names))], True, cidx, statics)
    rec.send_chunks(statics)


# ------------------------------------------------------------------- the blueprint, cached

def _blueprint_key(result) -> tuple:
    """What the blueprint depends on: the controller's plots (signal names and units)."""
    return tuple(controller_plots(result))


class _CachedBlueprint:
    """The default blueprint of one controller-signal layout, built once per process.

    ``chunks`` is the blueprint already converted to chunks (or None): converting a
    blueprint to its ~30 chunks costs several ms in Python on every ``save``; replaying
    the converted chunks into a fresh blueprint stream costs a fraction of that.
    """

    def __init__(self, bp):
        self.blueprint = bp
        self.chunks = None
        self.tried = False


_BLUEPRINTS: dict[tuple, _CachedBlueprint] = {}


def cached_blueprint(result) -> _CachedBlueprint:
    key = _blueprint_key(result)
    hit = _BLUEPRINTS.get(key)
    if hit is None:
        if len(_BLUEPRINTS) >= 16:
            _BLUEPRINTS.clear()
        hit = _BLUEPRINTS[key] = _CachedBlueprint(blueprint(result))
    return hit


def _new_blueprint_stream():
    return rr.bindings.new_blueprint(application_id=APP_ID, make_default=False,
                                     make_thread_default=False, default_enabled=True)


def _encode_blueprint(bp) -> list | None:
    """The blueprint ``bp`` as a list of (native) chunks, exactly as ``rec.save`` would send
    them, or None if this rerun-sdk lacks the (private) pieces this needs.

    Done once per layout: logged into a blueprint stream as ``save`` does
    (``rerun.blueprint.api.create_in_memory_blueprint``), written to a temporary .rbl and
    read back as chunks."""
    try:
        b = rr.bindings
        stream = _new_blueprint_stream()
        storage = b.memory_recording(stream)
        wrapped = rr.RecordingStream._from_native(stream)
        wrapped.set_time("blueprint", sequence=0)
        bp.to_blueprint()._log_to_stream(wrapped)
        data = storage.drain_as_bytes()
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "blueprint.rbl"
            p.write_bytes(data)
            reader = RrdReader(p)
            stores = reader.blueprints()
            if len(stores) != 1:
                return None
            chunks = [c._internal for c in reader.stream(store=stores[0]).to_chunks()]
        return chunks or None
    except Exception:   # noqa: BLE001 - any change in the private API: use the public path
        return None


def _save_with_blueprint(rec, path, cached: _CachedBlueprint) -> None:
    """``rec.save(path, default_blueprint=...)``, replaying the blueprint's cached chunks
    when possible (private bindings; falls back to the public call if they are missing)."""
    if not cached.tried:
        cached.tried = True
        cached.chunks = _encode_blueprint(cached.blueprint)
    if cached.chunks is not None:
        try:
            b = rr.bindings
            stream = _new_blueprint_stream()
            storage = b.memory_recording(stream)
            b.send_chunks(cached.chunks, recording=stream)
            b.save(path=str(path), default_blueprint=storage, recording=rec.to_native(),
                   write_footer=True)
            return
        except (AttributeError, TypeError):
            cached.chunks = None
    rec.save(path, default_blueprint=cached.blueprint)


def write_rrd(result, path, *, recording_id=None) -> Path:
    """Write the recording of ``result`` to ``path`` (atomically, no viewer) and return it.

    ``recording_id``: the Rerun recording id (default: a fresh UUID, so that several runs
    opened in one viewer stay apart).
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        rid = str(recording_id) if recording_id is not None else str(uuid.uuid4())
        rec = rr.RecordingStream(APP_ID, recording_id=rid)
        try:
            _save_with_blueprint(rec, tmp, cached_blueprint(result))
            name = getattr(result.scenario, "name", None)
            if name:
                rec.send_recording_name(str(name))
            log_result(rec, result)
        finally:
            rec.disconnect()      # flushes, writes the footer, closes the file
    return path
