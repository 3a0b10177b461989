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
sent as whole columns, one chunk per entity: there is no per-step log call. The file is
written headless (no viewer is started) to a temporary name beside the target and renamed
into place.

How it is written: each chunk is described (``Chunk``: entity, times, archetype fields),
encoded to Arrow here (``encode``) and handed to rerun-sdk's native layer,
``rerun_bindings`` (``ChunkInternal.from_columns``, ``send_chunks``, ``save``), the module
under the public ``rerun``
package. The public package is not imported: ``import rerun`` alone takes ~0.55 s (it loads
every archetype and the blueprint API) against ~0.05 s for ``rerun_bindings`` and pyarrow,
so a single ``a-axis run --rrd`` would pay more for the import than for the run.
tests/test_recording.py checks every column this module writes against the public API's
encoding of the same values (``rr.<Archetype>(...)``, ``.columns(...)``, ``rrb`` for the
blueprint), so a change of the format in a new rerun-sdk shows up as a failing test
(pyproject.toml pins rerun-sdk to 0.41.x).

Cost (the issue: recording a 10 s run must add < 20 % to its wall time). Most of it is in
the native encoder: ~0.07 ms per chunk plus ~0.025 ms per component column whatever their
size, and ~8 ms per MB of rows (each row also carries a 16-byte row id). Hence the layout
keeps chunks and columns few: one entity per rigid group, one entity per plot, one
timeline, and a blueprint of the 3D view and one view per plot entity only (no text views,
no time-panel entity). What depends only on the model or on the controller's signal names
is encoded once per process: the static scene, the series styles, the default blueprint.
"""

from __future__ import annotations

import contextlib
import functools
import uuid
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np
import pyarrow as pa
import rerun_bindings as _rb   # rerun-sdk's native layer (see "encoding" below)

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


# --------------------------------------------------------------------------- encoding
#
# A chunk is described as ``Chunk(path, times, parts)`` and ``encode`` turns it into the Arrow
# columns ``rerun_bindings.send_arrow_chunk`` takes, as the public API would (see the module
# docstring; tests/test_recording.py compares every column with the public API's).

VEC3, VEC4, F32, F64, COLOR, U8, TEXT, BOOL, UUID = ("vec3", "vec4", "f32", "f64", "color",
                                                     "u8", "text", "bool", "uuid")
_C, _BC = "rerun.components.", "rerun.blueprint.components."
_INSTANCES = {"colors": (_C + "Color", COLOR), "fill_mode": (_C + "FillMode", U8),
              "labels": (_C + "Text", TEXT), "show_labels": (_C + "ShowLabels", BOOL),
              "quaternions": (_C + "RotationQuat", VEC4)}
# archetype -> (its full name, {field: (component type, encoding)})
ARCHETYPES = {
    "Boxes3D": {"half_sizes": (_C + "HalfSize3D", VEC3), "centers": (_C + "Translation3D", VEC3),
                **_INSTANCES},
    "Cylinders3D": {"lengths": (_C + "Length", F32), "radii": (_C + "Radius", F32),
                    "centers": (_C + "Translation3D", VEC3), **_INSTANCES},
    "Capsules3D": {"lengths": (_C + "Length", F32), "radii": (_C + "Radius", F32),
                   "translations": (_C + "Translation3D", VEC3), **_INSTANCES},
    "Ellipsoids3D": {"half_sizes": (_C + "HalfSize3D", VEC3),
                     "centers": (_C + "Translation3D", VEC3), **_INSTANCES},
    "ViewCoordinates": {"xyz": (_C + "ViewCoordinates", "u8x3")},
    "Transform3D": {"translation": (_C + "Translation3D", VEC3),
                    "quaternion": (_C + "RotationQuat", VEC4)},
    "Scalars": {"scalars": (_C + "Scalar", F64)},
    "SeriesLines": {"names": (_C + "Name", TEXT), "colors": (_C + "Color", COLOR),
                    "interpolation_mode": (_C + "InterpolationMode", U8)},
    # the blueprint's
    "ViewBlueprint": {"class_identifier": (_BC + "ViewClass", TEXT),
                      "display_name": (_C + "Name", TEXT),
                      "space_origin": (_BC + "ViewOrigin", TEXT)},
    "ViewContents": {"query": (_BC + "QueryExpression", TEXT)},
    "ContainerBlueprint": {"container_kind": (_BC + "ContainerKind", U8),
                           "display_name": (_C + "Name", TEXT),
                           "contents": (_BC + "IncludedContent", TEXT),
                           "col_shares": (_BC + "ColumnShare", F32)},
    "ViewportBlueprint": {"root_container": (_BC + "RootContainer", UUID)},
}
BLUEPRINT_ARCHETYPES = ("ViewBlueprint", "ViewContents", "ContainerBlueprint",
                        "ViewportBlueprint")
# enum values as the public API writes them (rerun.components.FillMode, InterpolationMode)
ENUMS = {"fill_mode": {"solid": 3}, "interpolation_mode": {"StepAfter": 2},
         "container_kind": {"Horizontal": 2, "Vertical": 3}}
RIGHT_HAND_Z_UP = (3, 5, 1)      # rerun.components.ViewCoordinates: X=Right Y=Forward Z=Up


class Chunk(NamedTuple):
    """One chunk of the file: entity ``path``, ``times`` (sim_time, int64 ns, one per row) or
    None for static data (one row), and ``parts``: ((archetype, {field: values}), ...); a
    static field holds all its instances, a temporal one (rows, k) values (k per row)."""
    path: str
    times: np.ndarray | None
    parts: tuple


def _numeric(values, item) -> pa.Array:
    """A numpy array as an Arrow array of ``item``, in a buffer of Arrow's own (``_owned``;
    ``pa.array`` on an ndarray also imports numpy.ma on first use, ~15 ms a process)."""
    a = np.ascontiguousarray(values, dtype=_NUMPY[item]).reshape(-1)
    return pa.Array.from_buffers(item, len(a), [None, _owned(a)])


def _owned(a: np.ndarray) -> pa.Buffer:
    """A copy of ``a`` in a buffer allocated by Arrow. rerun's writer thread releases the
    arrays once written; a buffer wrapping a numpy array needs the GIL to be released, so a
    busy main thread (writing the other outputs inside ``writing_rrd``) stalls the writer:
    measured, 4.7 ms instead of 6.6 ms left to wait after 30 ms of Python work."""
    buf = pa.allocate_buffer(a.nbytes)
    np.frombuffer(buf, dtype=a.dtype)[:] = a
    return buf


_NUMPY = {pa.float32(): np.float32, pa.float64(): np.float64, pa.uint8(): np.uint8,
          pa.uint32(): np.uint32, pa.int64(): np.int64, pa.duration("ns"): np.int64}


def _fsl(values, size, item) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(
        _numeric(values, item), type=pa.list_(pa.field("item", item, nullable=False), size))


def _instances(field: str, kind: str, values) -> pa.Array:
    """The instances of ``values`` (all rows') as one flat Arrow array."""
    if kind in (VEC3, VEC4):
        d = 3 if kind == VEC3 else 4
        a = np.asarray(values, dtype=np.float32)
        return _fsl(a, d, pa.float32())
    if kind == "u8x3":
        return _fsl(np.asarray(values, dtype=np.uint8), 3, pa.uint8())
    if kind == UUID:
        return _fsl(np.frombuffer(bytes(values), dtype=np.uint8), 16, pa.uint8())
    if kind in (F32, F64):
        a = np.asarray(values, dtype=np.float32 if kind == F32 else np.float64)
        return _numeric(a, pa.float32() if kind == F32 else pa.float64())
    if kind == COLOR:   # rgba (n, 4) uint8 -> 0xRRGGBBAA
        c = np.asarray(values, dtype=np.uint32).reshape(-1, np.shape(values)[-1])
        if c.shape[1] == 3:
            c = np.column_stack([c, np.full(len(c), 255, dtype=np.uint32)])
        return _numeric(c[:, 0] << 24 | c[:, 1] << 16 | c[:, 2] << 8 | c[:, 3], pa.uint32())
    if kind == U8:
        v = [values] if isinstance(values, (str, int)) else list(values)
        table = ENUMS.get(field, {})
        return pa.array([table[x] if isinstance(x, str) else int(x) for x in v],
                        type=pa.uint8())
    if kind == TEXT:
        v = [values] if isinstance(values, str) else list(values)
        return pa.array(v, type=pa.utf8())
    if kind == BOOL:
        v = [values] if isinstance(values, bool) else list(values)
        return pa.array(v, type=pa.bool_())
    raise ValueError(f"unknown encoding {kind!r}")


@functools.lru_cache(maxsize=None)
def descriptor(archetype: str, field: str):
    """The native ComponentDescriptor of an archetype's field (e.g. "Boxes3D:centers")."""
    ctype = ARCHETYPES[archetype][field][0]
    ns = "rerun.blueprint.archetypes." if archetype in BLUEPRINT_ARCHETYPES else \
        "rerun.archetypes."
    return _rb.ComponentDescriptor(f"{archetype}:{field}", archetype=ns + archetype,
                                   component_type=ctype)


def encode(chunk: Chunk, timeline: str = "sim_time") -> tuple[dict, dict]:
    """(timelines, components) of ``chunk`` as ``rerun_bindings.send_arrow_chunk`` takes them:
    each component a list array, one list per row (static: one row of all instances)."""
    rows = 1 if chunk.times is None else len(chunk.times)
    comps = {}
    for archetype, fields in chunk.parts:
        spec = ARCHETYPES[archetype]
        for field, values in fields.items():
            flat = _instances(field, spec[field][1], values)
            k = len(flat) // rows if rows else 0      # values per row
            if k * rows != len(flat):
                raise ValueError(f"{chunk.path}: {archetype}:{field} has {len(flat)} values "
                                 f"for {rows} rows")
            offsets = np.arange(rows + 1, dtype=np.int32) * np.int32(k)
            # (from_buffers: ListArray.from_arrays imports numpy.ma on first use, ~15 ms)
            comps[descriptor(archetype, field)] = pa.Array.from_buffers(
                pa.list_(flat.type), len(offsets) - 1, [None, _owned(offsets)],
                children=[flat])
    if chunk.times is None:
        return {}, comps
    # sim_time a duration in ns; the blueprint's timeline a sequence (its edit history)
    return {timeline: _numeric(chunk.times, pa.int64() if timeline == "blueprint"
                               else pa.duration("ns"))}, comps


def native(chunks, timeline: str = "sim_time") -> tuple:
    """``chunks`` encoded and built into rerun's native chunks (row ids assigned now), for
    content sent unchanged to every file: built once, sent with one call (``send``)."""
    return tuple(_rb.ChunkInternal.from_columns(ch.path, *encode(ch, timeline))
                 for ch in chunks)


def send(stream, chunks) -> None:
    """Send ``Chunk``s (encoded now) or native chunks to the native recording ``stream``."""
    built = [ch if isinstance(ch, _rb.ChunkInternal) else
             _rb.ChunkInternal.from_columns(ch.path, *encode(ch)) for ch in chunks]
    _rb.send_chunks(built, recording=stream)


# --------------------------------------------------------------------------- static scene

def _rgba(m: mujoco.MjModel, gs) -> np.ndarray:
    return np.clip(np.round(m.geom_rgba[gs] * 255), 0, 255).astype(np.uint8)


def _primitives(m: mujoco.MjModel, geoms: list[int], pos: np.ndarray, quat: np.ndarray) -> list:
    """The geoms ``geoms`` as (archetype, fields) of Rerun primitives, at the poses ``pos``
    (n, 3), ``quat`` (n, 4) wxyz in their entity's frame: one batch per kind, one instance per
    geom (labelled with its name), MuJoCo's rgba as the colour."""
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
            out.append(("Boxes3D", dict(half_sizes=size, centers=p, **common)))
        elif kind == G.mjGEOM_CYLINDER:   # MuJoCo: radius, half-length along local z
            out.append(("Cylinders3D", dict(lengths=2 * size[:, 1], radii=size[:, 0],
                                            centers=p, **common)))
        elif kind == G.mjGEOM_CAPSULE:
            # MuJoCo's capsule is centred on pos; Rerun's starts at its translation, along +z
            zaxis = np.array([_quat_mat(x)[:, 2] for x in q])
            out.append(("Capsules3D", dict(lengths=2 * size[:, 1], radii=size[:, 0],
                                           translations=p - zaxis * size[:, 1:2], **common)))
        elif kind == G.mjGEOM_ELLIPSOID:   # a sphere is an ellipsoid of equal half sizes
            half = np.where((m.geom_type[gs] == G.mjGEOM_SPHERE)[:, None], size[:, :1], size)
            out.append(("Ellipsoids3D", dict(half_sizes=half, centers=p, **common)))
        # plane, height field, mesh, sdf: not drawn
    return out


def _model_key(m: mujoco.MjModel) -> bytes:
    """What the static scene depends on (the twin rebuilds models per run, often identical)."""
    parts = (m.geom_type, m.geom_size, m.geom_pos, m.geom_quat, m.geom_rgba, m.geom_bodyid,
             m.body_pos, m.body_quat, m.body_parentid, m.body_jntnum, m.jnt_bodyid, m.jnt_axis,
             m.jnt_pos, m.qpos0, m.names)
    return b"|".join(np.ascontiguousarray(a).tobytes() for a in parts)


def scene_chunks(m: mujoco.MjModel, kin: Kinematics | None = None) -> list[Chunk]:
    """Static chunks: the view coordinates on ``world``, and per rigid group one chunk with
    all its geoms in the group's frame (a chunk costs far more than its bytes)."""
    kin = Kinematics(m, 1.0, 1.0) if kin is None else kin   # (the groups: any ratios)
    chunks = [Chunk("world", None, (("ViewCoordinates", {"xyz": RIGHT_HAND_Z_UP}),))]
    for g in kin.groups:
        members = set(g.bodies)
        geoms = [i for i in range(m.ngeom) if int(m.geom_bodyid[i]) in members]
        if not geoms:
            continue
        poses = [kin.relative(g, kin.geom_xpos[i], kin.geom_xquat[i]) for i in geoms]
        parts = _primitives(m, geoms, np.array([p for p, _ in poses]),
                            np.array([q for _, q in poses]))
        if parts:
            chunks.append(Chunk(g.path, None, tuple(parts)))
    return chunks


_SCENES: dict[bytes, tuple] = {}   # model signature -> static scene, native chunks


def static_scene(model: mujoco.MjModel, key: bytes | None = None,
                 kin: Kinematics | None = None) -> tuple:
    """The static scene of ``model`` (native chunks), built once per distinct geometry (the
    twin compiles a fresh, usually identical, model for every run). ``key``: its
    ``_model_key``; ``kin``: its Kinematics if already built (any ratios)."""
    key = _model_key(model) if key is None else key
    scene = _SCENES.get(key)
    if scene is None:
        if len(_SCENES) >= 8:
            _SCENES.clear()
        scene = _SCENES[key] = native(scene_chunks(model, kin))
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


def style_chunk(path: str, names, colors, hold: bool) -> Chunk:
    """The static SeriesLines chunk of ``path``: one name and colour per series; ``hold``:
    drawn as a zero-order hold (the value of row i holds on [t_i, t_i+1))."""
    fields = {"names": list(names), "colors": np.array(colors, dtype=np.uint8)}
    if hold:
        fields["interpolation_mode"] = "StepAfter"
    return Chunk(path, None, (("SeriesLines", fields),))


@functools.lru_cache(maxsize=256)
def _series_style(path: str, names: tuple, colors: tuple, hold: bool):
    """``style_chunk``, built once per process."""
    return native([style_chunk(path, names, colors, hold)])[0]


# --------------------------------------------------------------------------- the recording

def _ns(t) -> np.ndarray:
    """Times (s) as exact integer ns."""
    return np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64)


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


def _scene_of(result) -> tuple | None:
    """(model as written, its ``_model_key``, its Kinematics with the run's ratios) of the
    run's plant, or None if there is nothing to draw."""
    model = getattr(result.plant, "full_model", None)
    if model is None or not len(result.t):
        return None
    key = _model_key(model)
    der = result.derived or {}
    return model, key, kinematics(model, float(der.get("i_b", 2.0)),
                                  float(der.get("i_wg", 90.0)), key)


def result_chunks(result, scene: tuple | None = None) -> tuple[list[Chunk], list]:
    """The time-varying chunks of ``result`` (body transforms, plant and controller series),
    and the keys of the static series styles they need (``_series_style`` arguments).
    ``scene``: ``_scene_of(result)`` if already computed."""
    t_ns = _ns(result.t)
    chunks, styles = [], []

    # 3D scene: the moving groups, one transform row per physics step
    scene = _scene_of(result) if scene is None else scene
    if scene is not None:
        kin = scene[2]
        theta = np.asarray(result.theta, dtype=float)
        ok = np.isfinite(theta)   # a diverged run's last row may not be
        body_t = t_ns if ok.all() else t_ns[ok]
        for path, pos, quat in kin.columns(theta[ok]):   # one column set per moving group
            chunks.append(Chunk(path, body_t, (("Transform3D", {"translation": pos,
                                                                "quaternion": quat}),)))

    # the plant, physics rate
    for path, hold, series in PLANT_SERIES:
        values = np.column_stack([np.asarray(getattr(result, attr), dtype=np.float64)
                                  for attr, _, _ in series])
        chunks.append(Chunk(path, t_ns, (("Scalars", {"scalars": values}),)))
        styles.append((path, tuple(nm for _, nm, _ in series),
                       tuple(c for _, _, c in series), hold))

    # the controller, control rate
    tc = np.asarray(result.t_control, dtype=float)
    if len(tc):
        tc_ns = _ns(tc)
        for path, _, names in controller_plots(result):
            values, labels = [], []
            for nm in names:
                if path == OUTPUT and nm == "tau_cmd":
                    values.append(np.asarray(result.tau_cmd, dtype=np.float64))
                    labels.append(TAU_CMD_LABEL)
                else:
                    values.append(np.asarray(result.signals[nm], dtype=np.float64)[:len(tc)])
                    labels.append(_label(result, nm))
            chunks.append(Chunk(path, tc_ns, (("Scalars", {"scalars":
                                                           np.column_stack(values)}),)))
            styles.append((path, tuple(labels), tuple(
                CONTROLLER_COLORS[i % len(CONTROLLER_COLORS)] for i in range(len(names))),
                True))
    return chunks, styles


def log_result(stream, result) -> None:
    """Send everything about ``result`` into the native recording stream ``stream``: the
    time-varying columns, then the static scene (cached per model) and series styles."""
    scene = _scene_of(result)
    chunks, styles = result_chunks(result, scene)
    if scene is not None:
        chunks += static_scene(*scene)
    send(stream, chunks + [_series_style(*s) for s in styles])


# --------------------------------------------------------------------------- the blueprint

def layout(result) -> tuple:
    """The default layout, as nested tuples: ("horizontal"|"vertical", name, column shares,
    children) and ("3D"|"TimeSeries", view name, origin). The 3D scene | the plant's plots
    (position, tracking error, speed, torque, mesh) | the controller's state. Nothing else:
    every view is two chunks and every container one in each file."""
    plant = ("vertical", "Plant", None,
             tuple(("TimeSeries", title, f"/{path}") for path, title in PLANT_PLOTS.items()))
    views = tuple(("TimeSeries", title, f"/{path}") for path, title, _ in
                  controller_plots(result))
    cols, shares = [("3D", "A-axis (MJCF geometry)", "/world"), plant], [2.0, 2.0]
    if views:
        cols.append(("vertical", "Controller state", None, views))
        shares.append(1.3)
    # no time panel: sim_time is the recording's only timeline, so the viewer selects it
    return ("horizontal", None, tuple(shares), tuple(cols))


def blueprint_chunks(lay) -> list[Chunk]:
    """The blueprint chunks of a layout (fresh view and container ids), as
    ``rrb.Blueprint(...)`` logs them: per view its ViewBlueprint and its ViewContents (the
    origin's subtree), per container its ContainerBlueprint, and the viewport's root."""
    chunks = []
    t0 = np.zeros(1, dtype=np.int64)

    def add(node) -> tuple[str, uuid.UUID]:
        """Append the chunks of ``node`` (children first); its (entity path, id)."""
        if node[0] in ("horizontal", "vertical"):
            kind, name, shares, children = node
            fields = {"container_kind": kind.capitalize(),
                      "contents": [add(c)[0] for c in children]}
            if name:
                fields["display_name"] = name
            if shares:
                fields["col_shares"] = np.asarray(shares, dtype=np.float32)
            cid = uuid.uuid4()
            chunks.append(Chunk(f"container/{cid}", t0, (("ContainerBlueprint", fields),)))
            return f"container/{cid}", cid
        cls, name, origin = node
        vid = uuid.uuid4()
        chunks.append(Chunk(f"view/{vid}", t0, (("ViewBlueprint", {
            "class_identifier": cls, "display_name": name, "space_origin": origin}),)))
        chunks.append(Chunk(f"view/{vid}/ViewContents", t0,
                            (("ViewContents", {"query": ["$origin/**"]}),)))
        return f"view/{vid}", vid

    _, root = add(lay)
    chunks.append(Chunk("viewport", t0, (("ViewportBlueprint",
                                          {"root_container": root.bytes}),)))
    return chunks


_BLUEPRINTS: dict[tuple, tuple] = {}   # layout -> its blueprint, native chunks


def cached_blueprint(result) -> tuple:
    """The default blueprint of ``result``'s layout (native chunks), built once per layout and
    process (the same view ids in every file of a process, as one blueprint)."""
    lay = layout(result)
    hit = _BLUEPRINTS.get(lay)
    if hit is None:
        if len(_BLUEPRINTS) >= 16:
            _BLUEPRINTS.clear()
        hit = _BLUEPRINTS[lay] = native(blueprint_chunks(lay), "blueprint")
    return hit


# --------------------------------------------------------------------------- the file

@contextlib.contextmanager
def writing_rrd(result, path, *, recording_id=None):
    """Send the recording of ``result`` to ``path`` and yield while rerun's writer thread
    encodes and writes it: work done inside the block (other outputs of the run) overlaps
    with that. Leaving the block waits for the writer, writes the footer and renames the
    file into place; an exception inside the block (or while sending) leaves no file, and
    a previous file at ``path`` as it was.

    ``recording_id``: the Rerun recording id (default: a fresh UUID, so that several runs
    opened in one viewer stay apart).
    """
    path = Path(path)
    bp = cached_blueprint(result)
    with atomic_path(path) as tmp:
        rid = str(recording_id) if recording_id is not None else str(uuid.uuid4())
        stream = _rb.new_recording(application_id=APP_ID, recording_id=rid,
                                   make_default=False, make_thread_default=False,
                                   default_enabled=True, send_properties=True)
        try:
            bp_stream = _rb.new_blueprint(application_id=APP_ID, make_default=False,
                                          make_thread_default=False, default_enabled=True)
            storage = _rb.memory_recording(bp_stream)
            send(bp_stream, bp)
            _rb.save(path=str(tmp), default_blueprint=storage, recording=stream,
                     write_footer=True)
            name = getattr(result.scenario, "name", None)
            if name:
                _rb.send_recording_name(str(name), recording=stream)
            log_result(stream, result)
            yield path
        finally:
            _rb.disconnect(recording=stream)      # flushes, writes the footer, closes the file


def write_rrd(result, path, *, recording_id=None) -> Path:
    """Write the recording of ``result`` to ``path`` (atomically, no viewer) and return it
    (``writing_rrd`` with nothing to overlap)."""
    with writing_rrd(result, path, recording_id=recording_id):
        pass
    return Path(path)
