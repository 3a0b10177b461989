"""The Rerun recording: read back, the file holds the run's own numbers and a scene that moves
as the MJCF says it should (checked against MuJoCo's own forward kinematics)."""

from __future__ import annotations

import csv
import math
import os
import shutil
import subprocess
import uuid
from collections import defaultdict
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from twin.outputs import recording  # noqa: E402
from twin.outputs.files import write_run  # noqa: E402
from twin.core.runner import simulate  # noqa: E402
from twin.core.scenario import load_scenario  # noqa: E402

try:                                   # tests/ as a package or as a plain directory
    from tests.conftest import I_B, I_WG
except ImportError:                    # pragma: no cover
    from conftest import I_B, I_WG

ROOT = Path(__file__).resolve().parents[1]
SINE_FSMC = ROOT / "scenarios" / "paper" / "sine_fsmc.toml"
STEP_PID = ROOT / "scenarios" / "paper" / "step_pid.toml"
RERUN_CLI = shutil.which("rerun") or str(Path(os.sys.executable).with_name("rerun"))


@pytest.fixture(autouse=True)
def strict():
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


def _run(path, **overrides):
    return simulate(load_scenario(path, {"sim.duration": 3.0, **overrides}))


@pytest.fixture(scope="module")
def fsmc_run(tmp_path_factory):
    rr.set_strict_mode(True)
    result = _run(SINE_FSMC)
    d = tmp_path_factory.mktemp("rec")
    rrd = recording.write_rrd(result, d / "sine_fsmc.rrd", recording_id="test-fsmc")
    write_run(result, {}, d / "out")
    return result, rrd, d / "out" / "timeseries.csv"


class Recording:
    """The chunks of an .rrd, by entity path, decoded to numpy."""

    def __init__(self, path):
        self.reader = RrdReader(path)
        self.chunks = defaultdict(list)
        for ch in self.reader.stream():
            self.chunks[str(ch.entity_path).lstrip("/")].append(ch)

    def static(self, entity) -> dict:
        out = {}
        for ch in self.chunks[entity]:
            if ch.is_static:
                rb = ch.to_record_batch()
                out.update({f.name: rb.column(i) for i, f in enumerate(rb.schema)})
        return out

    def temporal(self, entity, component):
        """(sim_time ns, values (rows, ...)) of one component, sorted by time."""
        ts, vs = [], []
        for ch in self.chunks[entity]:
            if ch.is_static:
                continue
            rb = ch.to_record_batch()
            names = rb.schema.names
            if component not in names:
                continue
            col = rb.column(names.index(component))
            assert "step" not in names          # one timeline: sim_time
            ts.append(rb.column(names.index("sim_time")).to_numpy().astype("int64"))
            vals = col.flatten()
            while pa.types.is_list(vals.type) or pa.types.is_fixed_size_list(vals.type):
                vals = vals.flatten()
            vs.append(np.asarray(vals.to_numpy(zero_copy_only=False)).reshape(len(col), -1))
        assert ts, f"no temporal {component} on {entity}"
        t, v = np.concatenate(ts), np.concatenate(vs)
        order = np.argsort(t, kind="stable")
        return t[order], v[order]


@pytest.fixture(scope="module")
def rec(fsmc_run):
    return Recording(fsmc_run[1])


# ------------------------------------------------------------------ quaternion helpers (xyzw)

def qmul(a, b):
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def qconj(q):
    return q * np.array([-1, -1, -1, 1])


def qrot(q, v):
    vq = np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], axis=-1)
    return qmul(qmul(q, vq), qconj(q))[..., :3]


def angle_about(q, axis):
    """Signed rotation angle of the unit quaternions q (xyzw) about ``axis`` (they must be pure
    rotations about it)."""
    return 2 * np.arctan2(q[..., :3] @ np.asarray(axis, float), q[..., 3])


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------ the file itself

def test_rerun_rrd_verify_accepts_the_file(fsmc_run):
    proc = subprocess.run([RERUN_CLI, "rrd", "verify", str(fsmc_run[1])], capture_output=True,
                          text=True, timeout=120, env={**os.environ, "RERUN_ANALYTICS": "0"})
    assert proc.returncode == 0, proc.stderr + proc.stdout


def test_file_holds_one_recording_with_the_given_id_and_a_blueprint(fsmc_run):
    reader = RrdReader(fsmc_run[1])
    recs = reader.recordings()
    assert [r.recording_id for r in recs] == ["test-fsmc"]
    assert recs[0].application_id == recording.APP_ID
    assert len(reader.blueprints()) == 1


def _blueprint_chunks(path):
    """The blueprint of a file, independent of its random view/container ids: the sorted
    list of (entity kind, component names) of its chunks, and the views' display names."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    kinds, titles = [], []
    for ch in reader.stream(store=store):
        rb = ch.to_record_batch()
        names = tuple(sorted(n for n in rb.schema.names if ":" in n))
        kinds.append((str(ch.entity_path).strip("/").split("/")[0], names))
        if "ViewBlueprint:display_name" in rb.schema.names:
            titles += rb.column(rb.schema.names.index("ViewBlueprint:display_name")).to_pylist()
    return sorted(kinds), sorted(map(str, titles))


# ------------------------------------------------------------------ the default layout

def _blueprint(path):
    """The default blueprint of a file as a tree read back from it: containers as
    (kind, name, column shares, [children]), views as (class, name, origin, query)."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    ents = defaultdict(dict)
    for ch in reader.stream(store=store):
        rb = ch.to_record_batch()
        for name, col in zip(rb.schema.names, rb.columns):
            if ":" in name:
                ents[str(ch.entity_path).strip("/")][name] = col.to_pylist()[-1]

    def one(v):
        return v[0] if isinstance(v, list) and len(v) == 1 else v

    def node(path):
        e = ents[path]
        if path.startswith("view/"):
            q = ents.get(f"{path}/ViewContents", {}).get("ViewContents:query")
            return (one(e["ViewBlueprint:class_identifier"]),
                    one(e.get("ViewBlueprint:display_name")),
                    one(e["ViewBlueprint:space_origin"]), q)
        kind = one(e["ContainerBlueprint:container_kind"])
        shares = e.get("ContainerBlueprint:col_shares")
        return (kind, one(e.get("ContainerBlueprint:display_name")),
                [round(x, 3) for x in shares] if shares else None,
                [node(c.strip("/")) for c in e["ContainerBlueprint:contents"]])

    (root,) = ents["viewport"]["ViewportBlueprint:root_container"]
    return node(f"container/{uuid.UUID(bytes=bytes(root))}")


def _kind(k):
    # the container kind as read back: the enum's name or its number (1-based: Tabs,
    # Horizontal, Vertical, Grid)
    return {2: "Horizontal", 3: "Vertical"}.get(k, k) if isinstance(k, int) else k


@pytest.mark.parametrize("scenario", [SINE_FSMC, STEP_PID])
def test_the_default_layout_is_the_scene_the_plant_and_the_controller(tmp_path, scenario):
    result = _run(scenario)
    tree = _blueprint(recording.write_rrd(result, tmp_path / "r.rrd"))
    kind, _, shares, cols = tree
    assert _kind(kind) == "Horizontal" and shares == [2.0, 2.0, 1.3]
    scene, plant, ctrl = cols
    assert scene[:3] == ("3D", "A-axis (MJCF geometry)", "/world")
    assert _kind(plant[0]) == "Vertical" and plant[1] == "Plant"
    # one time-series view per plant entity, titled with its units, showing that entity
    assert [v[2] for v in plant[3]] == ["/signals/position", "/signals/error",
                                        "/signals/speed", "/signals/torque", "/signals/mesh"]
    assert all(v[0] == "TimeSeries" and "(" in v[1] for v in plant[3])
    assert [v[1] for v in plant[3]][0] == "Position θ, θ_ref, θ_meas (rad)"
    assert _kind(ctrl[0]) == "Vertical" and ctrl[1] == "Controller state"
    names = set(result.signals)
    origins = [v[2] for v in ctrl[3]]
    if "f_hat" in names:      # FSMC
        assert origins == ["/controller/output", "/controller/estimates",
                           "/controller/pi_gains"]
    else:                     # PID: its terms in Nm with τ_cmd, the integral apart
        assert origins == ["/controller/output", "/controller/integral"]
    for v in plant[3] + ctrl[3] + [scene]:
        assert v[3] is None or v[3] == ["$origin/**"]


def test_the_layout_without_controller_signals_still_has_the_output(tmp_path):
    result = _run(SINE_FSMC, **{"controller.kind": "open_loop",
                                "controller.torque": [[0.0, 2.0]]})
    _, _, _, cols = _blueprint(recording.write_rrd(result, tmp_path / "ol.rrd"))
    assert [v[2] for v in cols[2][3]] == ["/controller/output"]


# ------------------------------------------------------------------ writing, and failing to

def test_no_private_rerun_module_nor_arrow_is_used():
    src = (ROOT / "twin").rglob("*.py")
    for p in src:
        text = p.read_text()
        assert "rerun_bindings" not in text, p
        assert "import pyarrow" not in text, p


def _limited(code, limit_bytes, *args, timeout=120):
    """Run ``code`` in a fresh interpreter whose files may not grow past ``limit_bytes``
    (RLIMIT_FSIZE: a write past it fails with EFBIG, as on a full disk)."""
    import resource
    import sys

    def cap():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, preexec_fn=cap,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "RERUN_ANALYTICS": "0"})


WRITE = ("import sys\n"
         "from twin.core.runner import simulate\n"
         "from twin.core.scenario import load_scenario\n"
         "from twin.outputs.recording import write_rrd\n"
         f"r = simulate(load_scenario({str(SINE_FSMC)!r}, {{'sim.duration': 3.0}}))\n"
         "try:\n"
         "    write_rrd(r, sys.argv[1])\n"
         "except OSError as e:\n"
         "    print('OSError', e.errno, e)\n"
         "    sys.exit(7)\n")


def test_a_recording_that_does_not_fit_is_an_error_and_leaves_no_file(fsmc_run, tmp_path):
    """A file size limit below the recording's size (the writes fail as on a full disk):
    write_rrd raises OSError promptly (no hang: the subprocess has a timeout), no file and
    no temporary file is left, a previous recording stays as it was."""
    size = fsmc_run[1].stat().st_size
    target = tmp_path / "run.rrd"
    target.write_bytes(b"old")
    proc = _limited(WRITE, size // 3, target)
    assert proc.returncode == 7, proc.stdout + proc.stderr
    assert "OSError 27" in proc.stdout       # EFBIG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]
    assert target.read_bytes() == b"old"
    # the same with room enough writes it
    proc = _limited(WRITE, 4 * size, target)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert Recording(target).temporal("signals/error", "Scalars:scalars")[1].shape == (601, 1)


def test_a_device_node_is_not_replaced(fsmc_run, tmp_path):
    """A path that is not a regular file (here a copy of /dev/full, a disk that is always
    full) is refused: an error, the node is left in place, no temporary file."""
    dev = tmp_path / "full.rrd"
    st = os.stat("/dev/full")
    try:
        os.mknod(dev, st.st_mode, st.st_rdev)
    except (PermissionError, OSError) as e:
        pytest.skip(f"cannot make a device node here ({e})")
    with pytest.raises(OSError):
        recording.write_rrd(fsmc_run[0], dev)
    import stat
    assert stat.S_ISCHR(os.stat(dev).st_mode) and os.stat(dev).st_rdev == st.st_rdev
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full.rrd"]
    with pytest.raises(OSError):          # a directory neither
        recording.write_rrd(fsmc_run[0], tmp_path)

def test_write_is_atomic_and_leaves_no_temporary_files(fsmc_run, tmp_path, monkeypatch):
    result = fsmc_run[0]
    target = tmp_path / "run.rrd"
    target.write_bytes(b"old")

    def boom(rec, res):
        raise RuntimeError("interrupted")
    monkeypatch.setattr(recording, "log_result", boom)
    with pytest.raises(RuntimeError):
        recording.write_rrd(result, target)
    assert target.read_bytes() == b"old"          # the old file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]
    monkeypatch.undo()
    assert recording.write_rrd(result, target) == target
    assert target.read_bytes()[:4] != b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]


def test_an_error_inside_writing_rrd_leaves_no_recording(fsmc_run, tmp_path):
    """The CLI writes the run's other outputs inside ``writing_rrd``: if that fails, the
    recording is dropped and a previous file is left as it was."""
    target = tmp_path / "run.rrd"
    target.write_bytes(b"old")
    with pytest.raises(OSError, match="disk full"):
        with recording.writing_rrd(fsmc_run[0], target):
            raise OSError("disk full")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]
    with recording.writing_rrd(fsmc_run[0], target) as path:
        assert path == target and target.read_bytes() == b"old"   # renamed on leaving
    assert Recording(target).temporal("signals/error", "Scalars:scalars")[1].shape == (601, 1)


# ------------------------------------------------------------------ time series

def csv_column(path, name):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return np.array([float(r[name]) for r in rows])


def _ns(t):
    return np.rint(np.asarray(t) * 1e9).astype(np.int64)


def _series(rec, attr):
    """(sim_time ns, values) of the plant series of Result attribute ``attr``, wherever
    PLANT_SERIES puts it (several series may share one entity, one column each)."""
    for path, _, series in recording.PLANT_SERIES:
        for k, (a, _, _) in enumerate(series):
            if a == attr:
                t, v = rec.temporal(path, "Scalars:scalars")
                assert v.shape[1] == len(series)
                return t, v[:, k]
    raise KeyError(attr)


def test_theta_and_tau_m_series_equal_the_run_exactly(fsmc_run, rec):
    result, _, csv_path = fsmc_run
    for attr in ("theta", "tau_m"):
        t, v = _series(rec, attr)
        np.testing.assert_array_equal(v, getattr(result, attr))
        np.testing.assert_array_equal(v, csv_column(csv_path, attr))   # written file
        np.testing.assert_array_equal(t, _ns(result.t))
    _, v = rec.temporal("signals/position", "Scalars:scalars")     # θ, θ_ref, θ_meas together
    np.testing.assert_array_equal(
        v, np.column_stack([result.theta, result.theta_ref, result.theta_meas]))
    _, v = rec.temporal("signals/torque", "Scalars:scalars")       # τ_m and τ_lt together
    np.testing.assert_array_equal(v, np.column_stack([result.tau_m, result.tau_load]))


def test_every_plant_series_is_there_with_a_named_unit_label(fsmc_run, rec):
    result = fsmc_run[0]
    expect = {"theta_ref": result.theta_ref, "error": result.error,
              "theta_dot": result.theta_dot, "theta_ref_dot": result.theta_ref_dot,
              "tau_load": result.tau_load, "p_loss": result.p_loss,
              "theta_meas": result.theta_meas, "mode": result.mode}
    for name, values in expect.items():
        t, v = _series(rec, name)
        np.testing.assert_array_equal(v, values)
        np.testing.assert_array_equal(t, _ns(result.t))
    seen = set()
    for path, _, series in recording.PLANT_SERIES:
        names = rec.static(path)["SeriesLines:names"].to_pylist()
        assert names == [[label for _, label, _ in series]]
        for attr, label, _ in series:
            assert "(" in label and label.endswith(")")      # a unit in brackets
            seen.add(attr)
    assert seen == set(expect) | {"theta", "tau_m"}


def test_mesh_mode_series_holds_the_mode_of_every_step(fsmc_run, rec):
    """The mode is series 1 of signals/mesh (with P_loss, plotted together), every row, drawn
    as steps."""
    result = fsmc_run[0]
    t, v = rec.temporal("signals/mesh", "Scalars:scalars")
    np.testing.assert_array_equal(t, _ns(result.t))
    np.testing.assert_array_equal(v, np.column_stack([result.p_loss, result.mode]))
    style = rec.static("signals/mesh")
    assert "0 stuck, 1 fwd, 2 back" in style["SeriesLines:names"].to_pylist()[0][1]
    assert any("interpolation" in k.lower() for k in style)


def _controller_entities(rec):
    """label -> (entity, column) of every controller series in the file, from the entities'
    SeriesLines names."""
    out = {}
    for entity in rec.chunks:
        if entity.startswith("controller/"):
            for k, label in enumerate(rec.static(entity)["SeriesLines:names"].to_pylist()[0]):
                assert label not in out
                out[label] = (entity, k)
    return out


def test_controller_signals_are_at_the_control_instants(fsmc_run, rec):
    """Every signal once, labelled with its unit, its own numbers at the control instants;
    FSMC's fuzzy estimates and adaptive gains share a plot (and an entity) pairwise."""
    result = fsmc_run[0]
    assert set(result.signals) == {"s", "f_hat", "g_hat", "theta_p1", "theta_p2", "u"}
    n_sub = result.scenario.sim.n_sub
    where = _controller_entities(rec)
    assert len(where) == len(result.signals) + 1          # and τ_cmd
    for name, values in result.signals.items():
        entity, k = where[f"{name} ({result.signal_units[name]})"]
        t, v = rec.temporal(entity, "Scalars:scalars")
        np.testing.assert_array_equal(v[:, k], values)
        np.testing.assert_array_equal(t, _ns(result.t_control))
        # control instant k is physics step k·n_sub
        np.testing.assert_array_equal(t, _ns(result.t[np.arange(len(values)) * n_sub]))
    assert (where["s (rad/s)"][0] == where["f_hat (rad/s²)"][0]
            == where["g_hat (1/(kg m²))"][0] == "controller/estimates")
    assert where["theta_p1 (1/s)"][0] == where["theta_p2 (1/s²)"][0] == "controller/pi_gains"
    # the output before saturation and the signal in Nm share one entity and plot
    assert where[recording.TAU_CMD_LABEL] == ("controller/output", 0)
    assert where["u (Nm)"] == ("controller/output", 1)
    t, v = rec.temporal("controller/output", "Scalars:scalars")
    np.testing.assert_array_equal(v[:, 0], result.tau_cmd)
    np.testing.assert_array_equal(t, _ns(result.t_control))
    # one plot per controller entity, each titled with its units
    titles = _blueprint_chunks(fsmc_run[1])[1]       # str() of each one-element list
    plots = recording.controller_plots(result)
    assert sorted(p for p, _, _ in plots) == sorted(set(e for e, _ in where.values()))
    for path, title, names in plots:
        assert str([title]) in titles
        assert all(result.signal_units.get(n, "Nm") in title for n in names)
    assert sum(t.startswith(("['Controller output", "['Sliding", "['Adaptive"))
               for t in titles) == 3


def test_the_file_holds_the_asked_entities_and_a_lean_blueprint(fsmc_run, rec):
    """Only the data asked for (the mesh mode is a series, not also a text log), and a
    default blueprint of the 3D view beside the plant's and the controller's plots, each
    time-series view showing exactly one entity."""
    result = fsmc_run[0]
    plant = [p for p, _, _ in recording.PLANT_SERIES]
    ctrl = [p for p, _, _ in recording.controller_plots(result)]
    assert sorted(e for e in rec.chunks if not e.startswith(("world", "__properties"))) == \
        sorted(plant + ctrl)
    reader = RrdReader(fsmc_run[1])
    (store,) = reader.blueprints()
    classes, queries = [], []
    for ch in reader.stream(store=store):
        rb = ch.to_record_batch()
        names = rb.schema.names
        if "ViewBlueprint:class_identifier" in names:
            classes += [x for x in rb.column(names.index("ViewBlueprint:class_identifier"))
                        .to_pylist()]
        if "ViewContents:query" in names:
            queries += rb.column(names.index("ViewContents:query")).to_pylist()
    assert sorted(map(str, classes)) == sorted(map(str, [["3D"]] + [["TimeSeries"]] *
                                                   (len(plant) + len(ctrl))))
    assert len(queries) == len(classes)


def test_pid_signals_are_recorded(tmp_path):
    result = _run(STEP_PID)
    rec = Recording(recording.write_rrd(result, tmp_path / "pid.rrd"))
    where = _controller_entities(rec)
    for name in ("p", "i", "d", "integral"):
        label = f"{name} ({result.signal_units[name]})"
        entity, k = where[label]
        assert entity == ("controller/integral" if name == "integral" else "controller/output")
        _, v = rec.temporal(entity, "Scalars:scalars")
        np.testing.assert_array_equal(v[:, k], result.signals[name])
    assert rec.static("controller/output")["SeriesLines:names"].to_pylist() == [
        [recording.TAU_CMD_LABEL] + [f"{n} (Nm)" for n in ("p", "i", "d")]]


def test_open_loop_run_without_controller_signals_records(tmp_path):
    result = _run(SINE_FSMC, **{"controller.kind": "open_loop",
                                "controller.torque": [[0.0, 2.0]]})
    assert result.signals == {}
    path = recording.write_rrd(result, tmp_path / "ol.rrd")
    rec = Recording(path)
    assert [e for e in rec.chunks if e.startswith("controller/")] == ["controller/output"]
    assert rec.static("controller/output")["SeriesLines:names"].to_pylist() == [
        [recording.TAU_CMD_LABEL]]
    _, v = _series(rec, "theta")
    np.testing.assert_array_equal(v, result.theta)


# ------------------------------------------------------------------ the 3D scene

# the rigid groups, written out independently of twin.outputs.recording: entity -> its bodies, and
# for the motor shafts the body giving the frame and the ratio (the worm turns by i_wg·θ, the
# motor by i_b·i_wg·θ)
GROUPS = {
    "world/frame": {"world", "support", "motor_housing", "belt", "locking_mechanism",
                    "encoder_head"},
    "world/a_axis": {"gear", "spindle_box", "support_shaft", "brake_fixed", "encoder_scale",
                     "load_block"},
    "world/worm_shaft": {"worm", "big_pulley"},
    "world/motor_shaft": {"motor_rotor", "expansion_sleeve", "small_pulley"},
}
SHAFT = {"world/worm_shaft": ("worm", I_WG), "world/motor_shaft": ("motor_rotor", I_B * I_WG)}
KINDS = ("Boxes3D", "Cylinders3D", "Capsules3D", "Ellipsoids3D")


def _group_of(m):
    """body id -> group entity, from GROUPS (every body in exactly one group)."""
    out = {}
    for path, names in GROUPS.items():
        for nm in names:
            out[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, nm)] = path
    assert sorted(out) == list(range(m.nbody))
    return out


def _drawn_geoms(rec):
    """geom label -> list of (entity, kind, colour, pos, quat xyzw) as recorded (pos: the
    instance's centre; Capsules3D's translation is its start, shifted here to its centre)."""
    seen = defaultdict(list)
    for entity in rec.chunks:
        static = rec.static(entity)
        for k in KINDS:
            if f"{k}:labels" not in static:
                continue
            labels = static[f"{k}:labels"].to_pylist()[0]
            colors = static[f"{k}:colors"].to_pylist()[0]
            quats = np.array(static[f"{k}:quaternions"].to_pylist()[0], float)
            if k == "Capsules3D":
                start = np.array(static[f"{k}:translations"].to_pylist()[0], float)
                half = np.array(static[f"{k}:lengths"].to_pylist()[0], float)[:, None] / 2
                pos = start + qrot(quats, np.tile([0, 0, 1.0], (len(half), 1))) * half
            else:
                pos = np.array(static[f"{k}:centers"].to_pylist()[0], float)
            for lab, c, p, q in zip(labels, colors, pos, quats):
                seen[lab].append((entity, k, c, p, q))
    return seen


def test_every_geom_is_drawn_once_with_its_colour_in_its_group(fsmc_run, rec):
    m = fsmc_run[0].plant.full_model
    group = _group_of(m)
    seen = _drawn_geoms(rec)
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            assert name not in seen
            continue
        assert len(seen[name]) == 1, name
        entity, kind, color, _, _ = seen[name][0]
        assert entity == group[int(m.geom_bodyid[g])], name
        expect_kind = {mujoco.mjtGeom.mjGEOM_BOX: "Boxes3D",
                       mujoco.mjtGeom.mjGEOM_CYLINDER: "Cylinders3D",
                       mujoco.mjtGeom.mjGEOM_CAPSULE: "Capsules3D"}.get(
                           int(m.geom_type[g]), "Ellipsoids3D")
        assert kind == expect_kind
        rgba = np.round(m.geom_rgba[g] * 255).astype(int)
        assert color == (int(rgba[0]) << 24 | int(rgba[1]) << 16 | int(rgba[2]) << 8
                         | int(rgba[3]))
    assert len(seen) == m.ngeom
    # the scene entities: the view coordinates on world, one entity per group
    scene = sorted(e for e in rec.chunks if e.startswith("world"))
    assert scene == sorted(["world", *GROUPS])


def _tf_at(rec, entity, rows, t_ns):
    """(translation, quaternion xyzw) of a group entity at physics rows (identity if it has
    no transform); ``t_ns``: the run's sim_time of every row."""
    static = rec.static(entity)
    assert "Transform3D:quaternion" not in static and "Transform3D:translation" not in static
    if not [c for c in rec.chunks[entity] if not c.is_static]:
        return np.zeros((len(rows), 3)), np.tile([0, 0, 0, 1.0], (len(rows), 1))
    t, q = rec.temporal(entity, "Transform3D:quaternion")
    t2, tr = rec.temporal(entity, "Transform3D:translation")
    assert np.array_equal(t, t2)
    pos = np.searchsorted(t, t_ns[rows])
    assert np.array_equal(t[pos], t_ns[rows])
    return tr[pos].astype(float), q[pos].astype(float)


def _mj_poses(m, theta, what):
    """World poses (pos (3,), quat xyzw) of the bodies (what="body") or geoms (what="geom")
    at θ as the drawing must show them: MuJoCo's mj_kinematics at θ; for the motor side,
    static in MuJoCo, its model pose followed by the spin ratio·θ about the shaft body's
    local z (its frame at qpos0 composed with the spin: the same axis for every member)."""
    d = mujoco.MjData(m)
    jq = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "a_axis")]
    d.qpos[jq] = theta
    mujoco.mj_kinematics(m, d)
    group = _group_of(m)
    n = m.nbody if what == "body" else m.ngeom
    out = []
    for i in range(n):
        b = i if what == "body" else int(m.geom_bodyid[i])
        if what == "body":
            p, q = d.xpos[i].copy(), d.xquat[i].copy()
        else:
            q = np.empty(4)
            mujoco.mju_mat2Quat(q, d.geom_xmat[i])
            p = d.geom_xpos[i].copy()
        q = np.roll(q, -1)
        if group[b] in SHAFT:
            frame_body, ratio = SHAFT[group[b]]
            f = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, frame_body)
            qf = np.roll(d.xquat[f], -1)
            half = 0.5 * ratio * theta
            spin = qmul(qmul(qf, np.array([0, 0, np.sin(half), np.cos(half)])), qconj(qf))
            p = d.xpos[f] + qrot(spin, p - d.xpos[f])     # turn about the shaft's axis
            q = qmul(spin, q)
        out.append((p, q))
    return out


def _same_rotation(q1, q2, tol=2e-6):
    return abs(abs(np.dot(q1, q2)) - 1) < tol


def test_every_geom_is_where_mujoco_puts_it(fsmc_run, rec):
    """Compose each group's recorded transform with each geom's recorded pose in the group
    and compare with the geom's world pose at the recorded θ (mj_kinematics; for the motor
    side its spin about its shaft by the ratio)."""
    result = fsmc_run[0]
    m = result.plant.full_model
    seen = _drawn_geoms(rec)
    rows = np.linspace(0, len(result.t) - 1, 6).astype(int)
    tfs = {e: _tf_at(rec, e, rows, _ns(result.t)) for e in GROUPS}
    for j, i in enumerate(rows):
        expect = _mj_poses(m, result.theta[i], "geom")
        for g in range(m.ngeom):
            entity, _, _, p, q = seen[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)][0]
            tr, qg = tfs[entity][0][j], tfs[entity][1][j]
            np.testing.assert_allclose(tr + qrot(qg, p), expect[g][0], atol=2e-6)
            assert _same_rotation(qmul(qg, q), expect[g][1]), (g, i)


def test_member_bodies_follow_their_group_with_a_fixed_offset(fsmc_run, rec):
    """For every body: group transform × a fixed offset = its world pose at the recorded θ
    (the offset taken at the first row and then held for all others)."""
    result = fsmc_run[0]
    m = result.plant.full_model
    group = _group_of(m)
    rows = np.linspace(0, len(result.t) - 1, 9).astype(int)
    tfs = {e: _tf_at(rec, e, rows, _ns(result.t)) for e in GROUPS}
    poses = [_mj_poses(m, result.theta[i], "body") for i in rows]
    moved = set()
    for b in range(m.nbody):
        tr, q = tfs[group[b]]
        off_p = qrot(qconj(q[0]), poses[0][b][0] - tr[0])
        off_q = qmul(qconj(q[0]), poses[0][b][1])
        for j in range(1, len(rows)):
            np.testing.assert_allclose(tr[j] + qrot(q[j], off_p), poses[j][b][0], atol=2e-6)
            assert _same_rotation(qmul(q[j], off_q), poses[j][b][1])
            if not _same_rotation(poses[j][b][1], poses[0][b][1], 1e-6):
                moved.add(group[b])
    assert moved == {"world/a_axis", "world/worm_shaft", "world/motor_shaft"}


def test_a_axis_turns_by_theta_about_plus_y(fsmc_run, rec):
    result = fsmc_run[0]
    rows = np.arange(0, len(result.t), 37)
    tr, q = _tf_at(rec, "world/a_axis", rows, _ns(result.t))
    np.testing.assert_allclose(angle_about(q, [0, 1, 0]), result.theta[rows], atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(q[:, [0, 2]], axis=1), 0, atol=1e-7)
    np.testing.assert_allclose(tr, [[0, 0, 1]] * len(rows), atol=1e-6)


@pytest.mark.parametrize("entity", sorted(SHAFT))
def test_motor_shafts_spin_about_world_x_by_the_ratio(fsmc_run, rec, entity):
    result = fsmc_run[0]
    m = result.plant.full_model
    body, ratio = SHAFT[entity]
    assert result.derived["i_wg"] * (result.derived["i_b"] if ratio == I_B * I_WG else 1) == ratio
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    rows = np.arange(0, len(result.t), 53)
    tr, q = _tf_at(rec, entity, rows, _ns(result.t))
    q_body = np.roll(m.body_quat[b], -1)                      # support = world frame
    spin = qmul(np.tile(qconj(q_body), (len(rows), 1)), q)     # q = q_body ⊗ q_z(φ)
    np.testing.assert_allclose(np.linalg.norm(spin[:, :2], axis=1), 0, atol=1e-6)
    phi = angle_about(spin, [0, 0, 1])
    np.testing.assert_allclose(wrap(phi - ratio * result.theta[rows]), 0, atol=2e-5)
    np.testing.assert_allclose(tr, np.tile(m.body_pos[b], (len(rows), 1)), atol=1e-6)
    np.testing.assert_allclose(qrot(q_body, np.array([0, 0, 1.0])), [1, 0, 0], atol=1e-9)


def test_a_body_off_its_shaft_gets_its_own_group():
    """Grouping needs coaxial bodies: a pulley moved off the worm's axis is drawn apart,
    still turning about its own local z."""
    xml = (ROOT / "models" / "a_axis" / "a_axis.xml").read_text()
    old = '<body name="big_pulley" pos="-0.30 0.40 0.78"'
    assert old in xml
    m = mujoco.MjModel.from_xml_string(xml.replace(old, old.replace("0.78", "0.80")))
    kin = recording.Kinematics(m, I_B, I_WG)
    paths = {g.path: sorted(kin.names[b] for b in g.bodies) for g in kin.groups}
    assert paths["world/worm_shaft"] == ["worm"]
    assert paths["world/big_pulley"] == ["big_pulley"]
    assert paths["world/motor_shaft"] == sorted(GROUPS["world/motor_shaft"])
    theta = np.array([0.0, 0.3])
    (pos, q), = [(p, q) for path, p, q in kin.columns(theta) if path == "world/big_pulley"]
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "big_pulley")
    np.testing.assert_allclose(pos, np.tile(m.body_pos[b], (2, 1)), atol=1e-6)
    spin = qmul(qconj(np.roll(m.body_quat[b], -1)), q.astype(float))
    np.testing.assert_allclose(wrap(angle_about(spin, [0, 0, 1]) - I_WG * theta), 0, atol=1e-5)


def test_capsules_and_spheres_are_drawn_where_mujoco_puts_them(tmp_path):
    """Kinds the A-axis model does not use: a capsule (Rerun's starts at its translation,
    MuJoCo's is centred) and a sphere (an ellipsoid of equal half sizes), read back."""
    m = mujoco.MjModel.from_xml_string("""<mujoco><worldbody>
        <geom name="c" type="capsule" size="0.1 0.3" pos="1 0 0" euler="0 90 0" rgba="1 0 0 1"/>
        <geom name="s" type="sphere" size="0.2" pos="0 1 0"/>
        <body name="b"><joint name="a_axis" axis="0 1 0"/><geom name="x" type="box" size="1 1 1"/></body>
        </worldbody></mujoco>""")
    rec = recording.new_recording()
    out = recording.RrdFile(tmp_path / "s.rrd", rec.binary_stream())
    recording.Recorder(rec, m, I_B, I_WG, [], {}).start()
    got = Recording(out.close(rec))
    seen = _drawn_geoms(got)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    for name, kind in (("c", "Capsules3D"), ("s", "Ellipsoids3D"), ("x", "Boxes3D")):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        (entity, k, _, p, q), = seen[name]
        assert k == kind
        np.testing.assert_allclose(p, d.geom_xpos[g], atol=1e-6)   # both at rest: the world
        qm = np.empty(4)
        mujoco.mju_mat2Quat(qm, d.geom_xmat[g])
        assert _same_rotation(q, np.roll(qm, -1))
    half = got.static("world/frame")["Ellipsoids3D:half_sizes"].to_pylist()[0]
    np.testing.assert_allclose(half, [[0.2, 0.2, 0.2]], atol=1e-7)


# ------------------------------------------------------------------ the command line

def test_unwritable_rrd_path_exits_2_before_running(tmp_path, capsys):
    from twin import cli
    out = tmp_path / "out"
    assert cli.main(["run", str(SINE_FSMC), "--rrd", "/proc/x/y.rrd", "--out", str(out)]) == 2
    assert not out.exists()
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "--rrd" in err and len(err.strip().splitlines()) == 1


def test_cli_run_writes_the_recording(tmp_path):
    from twin import cli
    rrd = tmp_path / "rec" / "run.rrd"
    code = cli.main(["run", str(SINE_FSMC), "--set", "sim.duration=3", "--out",
                     str(tmp_path / "out"), "--rrd", str(rrd)])
    assert code == 0             # the 3 s run meets the scenario's [expect] too
    rec = Recording(rrd)
    t, v = rec.temporal("signals/position", "Scalars:scalars")
    assert v.shape == (601, 3) and math.isclose(t[-1], 3e9)
    assert sorted(p.name for p in rrd.parent.iterdir()) == ["run.rrd"]


def test_a_diverged_run_records_and_skips_non_finite_poses(fsmc_run, tmp_path):
    import dataclasses
    result = fsmc_run[0]
    theta = result.theta.copy()
    theta[-3:] = np.nan
    bad = dataclasses.replace(result, theta=theta, status="diverged", message="test")
    rec = Recording(recording.write_rrd(bad, tmp_path / "div.rrd"))
    for entity in ("world/a_axis", "world/worm_shaft", "world/motor_shaft"):
        t, _ = rec.temporal(entity, "Transform3D:quaternion")
        np.testing.assert_array_equal(t, _ns(result.t[:-3]))
    _, v = _series(rec, "theta")
    assert np.isnan(v[-3:]).all() and len(v) == len(theta)


def test_cli_refuses_a_device_node_as_rrd_before_running(tmp_path, capsys):
    from twin import cli
    dev = tmp_path / "full.rrd"
    st = os.stat("/dev/full")
    try:
        os.mknod(dev, st.st_mode, st.st_rdev)
    except (PermissionError, OSError) as e:
        pytest.skip(f"cannot make a device node here ({e})")
    out = tmp_path / "out"
    assert cli.main(["run", str(SINE_FSMC), "--rrd", str(dev), "--out", str(out)]) == 2
    assert not out.exists()
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not a regular file" in err
    assert len(err.strip().splitlines()) == 1
