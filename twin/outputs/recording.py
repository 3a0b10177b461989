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

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from twin.outputs.files import FILE_MODE
from twin.outputs.recording_scene import (A_AXIS, FRAME, JOINT, SHAFTS,  # noqa: F401
                                          Kinematics, model_key, kinematics, static_scene)

APP_ID = "a_axis"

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
            self.key = model_key(model)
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
            if not disconnect(rec, FLUSH_TIMEOUT_S):      # ends the stream: the footer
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


def disconnect(rec: rr.RecordingStream, timeout: float) -> bool:
    """End the recording stream ``rec``: ``rec.disconnect()`` (flushes and closes every sink:
    a file gets its footer, a viewer the end of the stream), waited for at most ``timeout`` s
    in a thread of its own (rerun's disconnect has no timeout, and an unreachable viewer can
    hold it). Returns whether it finished within ``timeout``; if not, the thread (a daemon)
    is left to end on its own."""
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
