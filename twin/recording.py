"""A Rerun recording (.rrd) of one run, built from its Result (nothing is re-simulated).

Layout (docs/recording.md is the user's guide):

* ``world/<body path>``: one entity per body of the run's compiled MJCF
  (``result.plant.model``), nested as in the MJCF tree (``world/support/worm``,
  ``world/gear/load_block``), each holding its pose **relative to its parent body**, as
  MuJoCo's ``body_pos``/``body_quat`` do; Rerun composes them down the tree. The same entity
  holds the body's geoms as Rerun primitives in the body frame (static, one batch per kind,
  one instance per geom labelled with its name, the geom's colour; planes, height fields and
  meshes are skipped). Per-body rather than per-geom entities: every chunk costs ~0.2 ms to
  encode whatever its size, and the scene is sent with every recording.
* Moving bodies get one transform row per physics step, sent as columns:

  - ``world/gear`` (the body of the ``a_axis`` hinge): its model pose followed by the
    rotation by θ about the joint axis through the joint anchor (world +y through
    (0, 0, 1)). Its children (spindle box, support shaft, brake, encoder scale, load block)
    have static poses relative to it and so turn with it.
  - the motor side (static in MuJoCo, spin axis = local z = world +x): ``worm`` and
    ``big_pulley`` turn by i_wg·θ, ``small_pulley``, ``expansion_sleeve`` and ``motor_rotor``
    by i_b·i_wg·θ about their local z. Sign convention (the model does not fix the worm's
    hand): positive θ turns the motor side positively about its local z. An open belt turns
    both pulleys the same way, so one sign serves the whole motor side.

  The poses are computed here in closed form from θ, vectorised over all rows.
* ``signals/...``: the plant at the physics rate; series drawn alike and plotted together
  share one entity as a multi-series Scalars column (``signals/position`` holds θ and θ_ref,
  ``signals/speed`` θ̇ and θ̇_ref, one column each, named in its SeriesLines);
  ``controller/...``: the controller's output before saturation and its internal signals
  at the control instants; ``events/mesh_mode``: a text line at every change of the mesh
  mode; ``run/summary``.

Time: one timeline, ``sim_time`` (a duration, the simulated time in exact integer ns; the
physics step k is at k·dt, control instant k at step k·n_sub). Everything time-varying is
sent with ``send_columns``: there is no per-step log call. The file is written headless (no
viewer is started) to a temporary name beside the target and renamed into place.

Cost (the issue: recording a 10 s run must add < 20 % to its wall time). Nearly all of it
is per chunk (~0.1 ms each to send, encode and index in the footer, whatever its size), so
the layout keeps the chunk count low: one entity per body, grouped series, one timeline.
What depends only on the model or on the controller's signal names is built once per
process: the static scene chunks, the series styles, and the default blueprint, whose
chunks are replayed into each file through rerun's (private) bindings, falling back to the
public ``rec.save(default_blueprint=...)`` if those are missing.
"""

from __future__ import annotations

import functools
import os
import tempfile
import uuid
from pathlib import Path

import mujoco
import numpy as np
import rerun as rr          # imported here, so that importing this module checks it is there
import rerun.blueprint as rrb
from rerun.chunk import Chunk, RrdReader

from twin.wormgear import MODE_NAMES

APP_ID = "a_axis"
JOINT = "a_axis"
# motor-side bodies (static in MuJoCo, spin about local z) -> the ratio they turn with
MOTOR_SIDE = {"worm": "i_wg", "big_pulley": "i_wg", "small_pulley": "i_b*i_wg",
              "expansion_sleeve": "i_b*i_wg", "motor_rotor": "i_b*i_wg"}

# entity, zero-order hold, and per series: Result attribute, series name (with unit), colour.
# Series drawn alike and plotted together share one entity (one chunk instead of several:
# every chunk costs far more to send and encode than its bytes).
PLANT_SERIES = (
    ("signals/position", False, (("theta", "θ (rad)", (31, 119, 180)),
                                 ("theta_ref", "θ_ref = x_d (rad)", (255, 127, 14)))),
    ("signals/theta_meas", True, (("theta_meas", "θ measured, encoder (rad)", (148, 103, 189)),)),
    ("signals/error", False, (("error", "e = θ − x_d (rad)", (214, 39, 40)),)),
    ("signals/speed", False, (("theta_dot", "θ̇ (rad/s)", (31, 119, 180)),
                              ("theta_ref_dot", "θ̇_ref = ẋ_d (rad/s)", (255, 127, 14)))),
    ("signals/tau_m", True, (("tau_m", "τ_m motor torque (Nm)", (44, 160, 44)),)),
    ("signals/tau_load", False, (("tau_load", "τ_lt load torque on the gear (Nm)",
                                  (140, 86, 75)),)),
    ("signals/p_loss", True, (("p_loss", "P_loss mesh loss power (W)", (227, 119, 194)),)),
)
MODE_SERIES = ("signals/mode", "mesh mode (0 stuck, 1 fwd, 2 back)", (127, 127, 127))
TAU_CMD = ("controller/tau_cmd", "τ_cmd controller output before saturation (Nm)",
           (188, 189, 34))
CONTROLLER_COLOR = (23, 190, 207)
MODE_LEVELS = ("WARN", "INFO", "DEBUG")   # stuck, fwd, back: a stop stands out in the log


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

class Kinematics:
    """The bodies' transforms relative to their parent body, as functions of θ.

    For a static body: the model's ``body_pos``/``body_quat``. For the hinge's body: that
    pose followed by the rotation by θ − qpos0 about the joint axis through the joint anchor
    (both in the body frame), as MuJoCo composes it. For a motor-side body: that pose followed
    by the rotation by ratio·θ about its local z. Built once per model.
    """

    def __init__(self, model: mujoco.MjModel, i_b: float, i_wg: float):
        m = model
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT)
        if jid < 0:
            raise ValueError(f"the model has no joint {JOINT!r}")
        self.joint_body = int(m.jnt_bodyid[jid])
        self.axis = np.array(m.jnt_axis[jid], dtype=float)      # body frame, unit
        self.anchor = np.array(m.jnt_pos[jid], dtype=float)     # body frame
        self.qpos0 = float(m.qpos0[m.jnt_qposadr[jid]])
        self.names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
                      for b in range(m.nbody)]
        self.parent = [int(p) for p in m.body_parentid]
        self.paths = ["world"] * m.nbody
        for b in range(1, m.nbody):     # MuJoCo numbers parents before their children
            self.paths[b] = f"{self.paths[self.parent[b]]}/{self.names[b]}"
        self.local = {b: (np.array(m.body_pos[b], dtype=float),
                          np.array(m.body_quat[b], dtype=float)) for b in range(1, m.nbody)}
        ratios = {"i_wg": i_wg, "i_b*i_wg": i_b * i_wg}
        self.ratio = {b: ratios[MOTOR_SIDE[self.names[b]]] for b in range(1, m.nbody)
                      if self.names[b] in MOTOR_SIDE and m.body_jntnum[b] == 0}
        self.ratio[self.joint_body] = 1.0
        self.moving = [self.joint_body] + [b for b in self.ratio if b != self.joint_body]
        self.static = [b for b in range(1, m.nbody) if b not in self.ratio]

    def local_pose(self, body: int, theta) -> tuple[np.ndarray, np.ndarray]:
        """(translation (N, 3), quaternion wxyz (N, 4)) of a moving body in its parent frame."""
        theta = np.asarray(theta, dtype=float)
        p0, q0 = self.local[body]
        L = _left_matrix(q0)
        if body == self.joint_body:
            ang = theta - self.qpos0
            a = self.anchor
            if a.any():   # p = p0 + R0 (a − Rj a): the anchor stays put while the body turns
                c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
                ra = a * c + np.cross(self.axis, a) * s + self.axis * (self.axis @ a) * (1 - c)
                pos = p0 + (a - ra) @ _quat_mat(q0).T
            else:
                pos = np.broadcast_to(p0, (len(ang), 3))
            return pos, _axis_quat(self.axis, ang) @ L.T
        spin = _axis_quat(np.array([0.0, 0.0, 1.0]), self.ratio[body] * theta)
        return np.broadcast_to(p0, (len(theta), 3)), spin @ L.T

    def columns(self, theta) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(entity path, translation (N, 3) float32, quaternion xyzw (N, 4) float32) of every
        moving body: ``local_pose`` for all of them, the spin of each motor-side ratio
        computed once (the five motor-side bodies share two ratios)."""
        theta = np.asarray(theta, dtype=float)
        out = []
        spins: dict[float, np.ndarray] = {}
        z = np.array([0.0, 0.0, 1.0])
        for b in self.moving:
            if b == self.joint_body:
                pos, q = self.local_pose(b, theta)
                out.append((self.paths[b], np.asarray(pos, dtype=np.float32), _xyzw(q)))
                continue
            r = self.ratio[b]
            spin = spins.get(r)
            if spin is None:
                spin = spins[r] = _axis_quat(z, r * theta)
            p0, q0 = self.local[b]
            # q0 ⊗ spin, straight to xyzw: permute the columns of Lᵀ instead of the result
            q = (spin @ _left_matrix(q0).T[:, [1, 2, 3, 0]]).astype(np.float32)
            out.append((self.paths[b], np.broadcast_to(p0.astype(np.float32),
                                                       (len(theta), 3)), q))
        return out


# --------------------------------------------------------------------------- static scene

def _body_primitives(m: mujoco.MjModel, geoms: list[int]) -> list:
    """The geoms of one body as Rerun primitives in the body frame: one batch per kind, one
    instance per geom (labelled with its name), MuJoCo's rgba as the colour."""
    G = mujoco.mjtGeom
    kinds: dict[int, list[int]] = {}
    for g in geoms:
        t = int(m.geom_type[g])
        kinds.setdefault(G.mjGEOM_ELLIPSOID if t == G.mjGEOM_SPHERE else t, []).append(g)
    out = []
    for kind, gs in kinds.items():
        size, pos, quat = m.geom_size[gs], m.geom_pos[gs], m.geom_quat[gs]
        kw = dict(quaternions=_xyzw(quat), fill_mode="solid", show_labels=False,
                  labels=[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
                          for g in gs],
                  colors=np.clip(np.round(m.geom_rgba[gs] * 255), 0, 255).astype(np.uint8))
        if kind == G.mjGEOM_BOX:
            out.append(rr.Boxes3D(half_sizes=size, centers=pos, **kw))
        elif kind == G.mjGEOM_CYLINDER:   # MuJoCo: radius, half-length along local z
            out.append(rr.Cylinders3D(lengths=2 * size[:, 1], radii=size[:, 0], centers=pos,
                                      **kw))
        elif kind == G.mjGEOM_CAPSULE:
            # MuJoCo's capsule is centred on pos; Rerun's starts at its translation, along +z
            zaxis = np.array([_quat_mat(q)[:, 2] for q in quat])
            out.append(rr.Capsules3D(lengths=2 * size[:, 1], radii=size[:, 0],
                                     translations=pos - zaxis * size[:, 1:2], **kw))
        elif kind == G.mjGEOM_ELLIPSOID:   # a sphere is an ellipsoid of equal half sizes
            half = np.where((m.geom_type[gs] == G.mjGEOM_SPHERE)[:, None], size[:, :1], size)
            out.append(rr.Ellipsoids3D(half_sizes=half, centers=pos, **kw))
        # plane, height field, mesh, sdf: not drawn
    return out


def _model_key(m: mujoco.MjModel) -> bytes:
    """What the static scene depends on (the twin rebuilds models per run, often identical)."""
    parts = (m.geom_type, m.geom_size, m.geom_pos, m.geom_quat, m.geom_rgba, m.geom_bodyid,
             m.body_pos, m.body_quat, m.body_parentid, m.names)
    return b"|".join(np.ascontiguousarray(a).tobytes() for a in parts)


_SCENES: dict[bytes, tuple] = {}   # model signature -> static scene


def _build_static_scene(m: mujoco.MjModel) -> tuple:
    """Static chunks: the view coordinates, and per body its geoms (and its transform if
    the body does not move). One chunk per body: a chunk costs far more than its bytes."""
    kin = Kinematics(m, 1.0, 1.0)
    geoms: dict[int, list[int]] = {}
    for g in range(m.ngeom):
        geoms.setdefault(int(m.geom_bodyid[g]), []).append(g)
    chunks = [_static_chunk("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, *_body_primitives(
        m, geoms.get(0, [])))]
    for b in range(1, m.nbody):
        archs = _body_primitives(m, geoms.get(b, []))
        if b in kin.static:
            p, q = kin.local[b]
            archs.append(rr.Transform3D(translation=p, quaternion=_xyzw(q)))
        if archs:
            chunks.append(_static_chunk(kin.paths[b], *archs))
    return tuple(chunks)


def static_scene(model: mujoco.MjModel) -> tuple:
    """The static scene of ``model``, built once per distinct geometry (the twin compiles a
    fresh, usually identical, model for every run)."""
    key = _model_key(model)
    scene = _SCENES.get(key)
    if scene is None:
        if len(_SCENES) >= 8:
            _SCENES.clear()
        scene = _SCENES[key] = _build_static_scene(model)
    return scene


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


def _summary(result) -> str:
    sc = result.scenario
    ctrl = getattr(getattr(sc, "controller", None), "kind", "?")
    lines = [f"# {getattr(sc, 'name', 'run')}", "", getattr(sc, "description", "") or "", "",
             f"- status: **{result.status}**" + (f" ({result.message})" if result.message else ""),
             f"- simulated {result.duration:g} s in {result.wall_time_s:.3f} s wall time",
             f"- controller: `{ctrl}`",
             "- motor side sign: positive θ turns the worm (i_wg·θ) and the motor "
             "(i_b·i_wg·θ) positively about their local z (world +x)"]
    if result.derived:
        lines += ["", "| derived | value |", "|---|---|"]
        lines += [f"| {k} | {v:.6g} |" if isinstance(v, float) else f"| {k} | {v} |"
                  for k, v in result.derived.items()]
    return "\n".join(lines) + "\n"


def blueprint(result):
    """The default layout: 3D scene and mode log | plant plots | controller state."""
    TS = rrb.TimeSeriesView
    plant = rrb.Vertical(
        TS(name="Position θ, θ_ref (rad)", origin="/signals",
           contents=["/signals/position", "/signals/theta_meas"]),
        TS(name="Tracking error e (rad)", origin="/signals", contents=["/signals/error"]),
        TS(name="Speed θ̇, θ̇_ref (rad/s)", origin="/signals", contents=["/signals/speed"]),
        TS(name="Torque τ_m, τ_lt (Nm)", origin="/signals",
           contents=["/signals/tau_m", "/signals/tau_load", "/controller/tau_cmd"]),
        TS(name="Mesh loss power (W), mode", origin="/signals",
           contents=["/signals/p_loss", "/signals/mode"]),
        name="Plant")
    views = [TS(name=f"{n} ({result.signal_units.get(n, '-')})", origin="/controller",
                contents=[f"/controller/{n}"]) for n in result.signals]
    side = rrb.Vertical(*views, name="Controller state") if views else \
        rrb.TextDocumentView(origin="/run/summary", name="Run")
    scene = rrb.Vertical(
        rrb.Spatial3DView(name="A-axis (MJCF geometry)", origin="/world"),
        rrb.TextLogView(name="Mesh mode changes", origin="/events"),
        row_shares=[4, 1], name="Scene")
    return rrb.Blueprint(rrb.Horizontal(scene, plant, side, column_shares=[2, 2, 1.3]),
                         rrb.TimePanel(timeline="sim_time"), collapse_panels=False)


def log_result(rec, result) -> None:
    """Log everything about ``result`` into the recording stream ``rec``."""

    n = len(result.t)
    t = np.asarray(result.t, dtype=float)
    idx = _indexes(t)
    statics = []     # static chunks, sent together at the end
    statics.append(_static_chunk(
        "run/summary", rr.TextDocument(_summary(result), media_type="text/markdown")))

    # 3D scene: the static part is cached per model; the moving bodies are columns
    model = getattr(result.plant, "model", None)
    if model is not None and n:
        statics.extend(static_scene(model))
        der = result.derived or {}
        kin = Kinematics(model, float(der.get("i_b", 2.0)), float(der.get("i_wg", 90.0)))
        theta = np.asarray(result.theta, dtype=float)
        ok = np.isfinite(theta)   # a diverged run's last row may not be
        body_idx = idx if ok.all() else _indexes(t[ok])
        for path, pos, quat in kin.columns(theta[ok]):
            rec.send_columns(path, indexes=body_idx, columns=rr.Transform3D.columns(
                translation=pos, quaternion=quat))

    # the plant, physics rate
    for path, hold, series in PLANT_SERIES:
        values = [np.asarray(getattr(result, attr), dtype=np.float64) for attr, _, _ in series]
        _send_series(rec, path, values[0] if len(values) == 1 else np.column_stack(values),
                     [nm for _, nm, _ in series], [c for _, _, c in series], hold, idx, statics)

    # the mesh mode: piecewise constant, so only its changes (and the last row) are sent,
    # drawn as steps; the same changes as text lines
    if n:
        mode = np.asarray(result.mode)
        change = np.flatnonzero(np.r_[True, mode[1:] != mode[:-1]])
        rows = change if change[-1] == n - 1 else np.r_[change, n - 1]
        _send_series(rec, MODE_SERIES[0], mode[rows].astype(np.float64), [MODE_SERIES[1]],
                     [MODE_SERIES[2]], True, _indexes(t[rows]), statics)
        rec.send_columns("events/mesh_mode", indexes=_indexes(t[change]),
                         columns=rr.TextLog.columns(
                             text=[f"mesh mode → {MODE_NAMES[k]} ({k})" for k in mode[change]],
                             level=[MODE_LEVELS[k] for k in mode[change]]))

    # the controller, control rate
    tc = np.asarray(result.t_control, dtype=float)
    if len(tc):
        cidx = _indexes(tc)
        if result.tau_cmd is not None and len(result.tau_cmd) == len(tc):
            _send_series(rec, TAU_CMD[0], result.tau_cmd, [TAU_CMD[1]], [TAU_CMD[2]], True,
                         cidx, statics)
        for name, values in result.signals.items():
            unit = result.signal_units.get(name, "")
            _send_series(rec, f"controller/{name}", np.asarray(values)[:len(tc)],
                         [f"{name} ({unit})" if unit else name], [CONTROLLER_COLOR], True,
                         cidx, statics)
    rec.send_chunks(statics)


# ------------------------------------------------------------------- the blueprint, cached

def _blueprint_key(result) -> tuple:
    """What the blueprint depends on: the controller's signal names and units."""
    return tuple((n, result.signal_units.get(n, "-")) for n in result.signals)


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


def recording_stream(result, *, recording_id=None):
    """A new RecordingStream (buffered, no sink yet) and the default blueprint for ``result``.

    Log into it with ``log_result(rec, result)`` after giving it a sink (``rec.save``,
    ``rec.memory_recording()``, ...). The blueprint object is cached per signal layout.
    """
    rid = str(recording_id) if recording_id is not None else str(uuid.uuid4())
    return rr.RecordingStream(APP_ID, recording_id=rid), cached_blueprint(result).blueprint


def write_rrd(result, path, *, recording_id=None) -> Path:
    """Write the recording of ``result`` to ``path`` (atomically, no viewer) and return it.

    ``recording_id``: the Rerun recording id (default: a fresh UUID, so that several runs
    opened in one viewer stay apart).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    rec = None
    try:
        rid = str(recording_id) if recording_id is not None else str(uuid.uuid4())
        rec = rr.RecordingStream(APP_ID, recording_id=rid)
        _save_with_blueprint(rec, tmp, cached_blueprint(result))
        name = getattr(result.scenario, "name", None)
        if name:
            rec.send_recording_name(str(name))
        log_result(rec, result)
        rec.disconnect()          # flushes, writes the footer, closes the file
        rec = None
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if rec is not None:
            rec.disconnect()      # close the temporary file before removing it
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path
