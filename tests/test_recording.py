"""The Rerun recording: read back, the file holds the run's own numbers and a scene that moves
as the MJCF says it should (checked against MuJoCo's own forward kinematics)."""

from __future__ import annotations

import csv
import math
import os
import shutil
import subprocess
from collections import defaultdict
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from twin import recording  # noqa: E402
from twin.io import write_run  # noqa: E402
from twin.runner import simulate  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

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


def test_cached_blueprint_is_replayed_and_equals_the_public_path(fsmc_run, tmp_path,
                                                                 monkeypatch):
    """The blueprint's chunks are built once per layout and replayed into every file (private
    bindings); the file's blueprint is the one ``rec.save(default_blueprint=...)`` writes, and
    without those bindings the public call is used."""
    result = fsmc_run[0]
    cached = recording.cached_blueprint(result)
    assert cached.chunks, "the replay path is not in use with this rerun-sdk"
    a = recording.write_rrd(result, tmp_path / "a.rrd")
    b = recording.write_rrd(result, tmp_path / "b.rrd")          # replayed a second time
    assert recording.cached_blueprint(result) is cached
    rec = rr.RecordingStream(recording.APP_ID, recording_id="public")
    rec.save(tmp_path / "public.rrd", default_blueprint=recording.blueprint(result))
    rec.disconnect()
    public = _blueprint_chunks(tmp_path / "public.rrd")
    assert len(public[0]) >= 20 and "A-axis (MJCF geometry)" in str(public[1])
    assert _blueprint_chunks(a) == _blueprint_chunks(b) == public
    # without the private pieces: the public path, same blueprint
    def missing(*a, **k):
        raise AttributeError("private piece gone")
    monkeypatch.setattr(recording, "_BLUEPRINTS", {})
    monkeypatch.setattr(recording, "RrdReader", missing)       # encoding fails: public path
    c = recording.write_rrd(result, tmp_path / "c.rrd")
    assert recording.cached_blueprint(result).tried
    assert recording.cached_blueprint(result).chunks is None
    monkeypatch.undo()
    assert _blueprint_chunks(c) == public
    monkeypatch.setattr(recording, "_BLUEPRINTS", {})
    recording.cached_blueprint(result).tried = True             # replay fails: public path
    recording.cached_blueprint(result).chunks = [object()]
    d = recording.write_rrd(result, tmp_path / "d.rrd")
    assert recording.cached_blueprint(result).chunks is None
    assert _blueprint_chunks(d) == public
    assert len(RrdReader(d).recordings()) == 1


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


# ------------------------------------------------------------------ time series

def _csv_column(path, name):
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
        np.testing.assert_array_equal(v, _csv_column(csv_path, attr))   # written file
        np.testing.assert_array_equal(t, _ns(result.t))
    _, v = rec.temporal("signals/position", "Scalars:scalars")     # θ and θ_ref together
    np.testing.assert_array_equal(v, np.column_stack([result.theta, result.theta_ref]))


def test_every_plant_series_is_there_with_a_named_unit_label(fsmc_run, rec):
    result = fsmc_run[0]
    expect = {"theta_ref": result.theta_ref, "error": result.error,
              "theta_dot": result.theta_dot, "theta_ref_dot": result.theta_ref_dot,
              "tau_load": result.tau_load, "p_loss": result.p_loss,
              "theta_meas": result.theta_meas}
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
    """Sent at its changes only and drawn as steps: holding each value reproduces every row."""
    result = fsmc_run[0]
    t, v = rec.temporal("signals/mode", "Scalars:scalars")
    ts = _ns(result.t)
    assert t[0] == ts[0] and t[-1] == ts[-1]
    held = v[np.searchsorted(t, ts, side="right") - 1, 0]
    np.testing.assert_array_equal(held, result.mode)
    assert "0 stuck, 1 fwd, 2 back" in rec.static("signals/mode")["SeriesLines:names"].to_pylist()[0][0]
    style = rec.static("signals/mode")
    assert any("interpolation" in k.lower() for k in style)


def test_controller_signals_are_at_the_control_instants(fsmc_run, rec):
    result = fsmc_run[0]
    assert set(result.signals) == {"s", "f_hat", "g_hat", "theta_p1", "theta_p2", "u"}
    n_sub = result.scenario.sim.n_sub
    for name, values in result.signals.items():
        t, v = rec.temporal(f"controller/{name}", "Scalars:scalars")
        np.testing.assert_array_equal(v[:, 0], values)
        np.testing.assert_array_equal(t, _ns(result.t_control))
        # control instant k is physics step k·n_sub
        np.testing.assert_array_equal(t, _ns(result.t[np.arange(len(values)) * n_sub]))
        label = rec.static(f"controller/{name}")["SeriesLines:names"].to_pylist()[0][0]
        assert label == f"{name} ({result.signal_units[name]})"
    _, v = rec.temporal("controller/tau_cmd", "Scalars:scalars")
    np.testing.assert_array_equal(v[:, 0], result.tau_cmd)


def test_mesh_mode_changes_are_logged_as_text(fsmc_run, rec):
    result = fsmc_run[0]
    ch = [c for c in rec.chunks["events/mesh_mode"] if not c.is_static]
    rb = ch[0].to_record_batch()
    texts = [x[0] for x in rb.column(rb.schema.names.index("TextLog:text")).to_pylist()]
    times = rb.column(rb.schema.names.index("sim_time")).to_numpy().astype("int64")
    mode = result.mode
    changes = [0] + [i for i in range(1, len(mode)) if mode[i] != mode[i - 1]]
    np.testing.assert_array_equal(times, _ns(result.t[changes]))
    names = ("stuck", "fwd", "back")
    assert texts == [f"mesh mode → {names[mode[i]]} ({mode[i]})" for i in changes]


def test_pid_signals_are_recorded(tmp_path):
    result = _run(STEP_PID)
    rec = Recording(recording.write_rrd(result, tmp_path / "pid.rrd"))
    for name in ("p", "i", "d", "integral"):
        _, v = rec.temporal(f"controller/{name}", "Scalars:scalars")
        np.testing.assert_array_equal(v[:, 0], result.signals[name])


def test_open_loop_run_without_controller_signals_records(tmp_path):
    result = _run(SINE_FSMC, **{"controller.kind": "open_loop",
                                "controller.torque": [[0.0, 2.0]]})
    assert result.signals == {}
    path = recording.write_rrd(result, tmp_path / "ol.rrd")
    rec = Recording(path)
    assert not [e for e in rec.chunks if e.startswith("controller/") and e != "controller/tau_cmd"]
    _, v = _series(rec, "theta")
    np.testing.assert_array_equal(v, result.theta)


# ------------------------------------------------------------------ the 3D scene

def test_every_geom_is_drawn_with_its_colour_under_its_body(fsmc_run, rec):
    m = fsmc_run[0].plant.model
    kin = recording.Kinematics(m, 2.0, 90.0)
    kinds = ("Boxes3D", "Cylinders3D", "Capsules3D", "Ellipsoids3D")
    seen = {}
    for b in range(m.nbody):
        static = rec.static(kin.paths[b])
        for k in kinds:
            if f"{k}:labels" in static:
                labels = static[f"{k}:labels"].to_pylist()[0]
                colors = static[f"{k}:colors"].to_pylist()[0]
                for lab, c in zip(labels, colors):
                    seen[lab] = (b, k, c)
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            assert name not in seen
            continue
        body, kind, color = seen[name]
        assert body == m.geom_bodyid[g]
        expect_kind = {mujoco.mjtGeom.mjGEOM_BOX: "Boxes3D",
                       mujoco.mjtGeom.mjGEOM_CYLINDER: "Cylinders3D",
                       mujoco.mjtGeom.mjGEOM_CAPSULE: "Capsules3D"}.get(
                           int(m.geom_type[g]), "Ellipsoids3D")
        assert kind == expect_kind
        rgba = np.round(m.geom_rgba[g] * 255).astype(int)
        assert color == (int(rgba[0]) << 24 | int(rgba[1]) << 16 | int(rgba[2]) << 8
                         | int(rgba[3]))
    assert len(seen) == m.ngeom


def _tf_at(rec, entity, rows, t_ns):
    """(translation, quaternion xyzw) of an entity at physics rows (static or per step);
    ``t_ns``: the run's sim_time of every row."""
    static = rec.static(entity)
    if "Transform3D:quaternion" in static:
        tr = np.array(static["Transform3D:translation"].to_pylist()[0][0], float)
        q = np.array(static["Transform3D:quaternion"].to_pylist()[0][0], float)
        return np.tile(tr, (len(rows), 1)), np.tile(q, (len(rows), 1))
    if not rec.chunks.get(entity):
        return np.zeros((len(rows), 3)), np.tile([0, 0, 0, 1.0], (len(rows), 1))
    t, q = rec.temporal(entity, "Transform3D:quaternion")
    t2, tr = rec.temporal(entity, "Transform3D:translation")
    assert np.array_equal(t, t2)
    pos = np.searchsorted(t, t_ns[rows])
    assert np.array_equal(t[pos], t_ns[rows])
    return tr[pos].astype(float), q[pos].astype(float)


def _world_pose(rec, path, rows, t_ns):
    parts = path.split("/")
    pos = np.zeros((len(rows), 3))
    quat = np.tile([0, 0, 0, 1.0], (len(rows), 1))
    for k in range(2, len(parts) + 1):
        tr, q = _tf_at(rec, "/".join(parts[:k]), rows, t_ns)
        pos = pos + qrot(quat, tr)
        quat = qmul(quat, q)
    return pos, quat


def test_a_axis_side_follows_theta_as_mujoco_computes_it(fsmc_run, rec):
    """Compose the recorded transforms down the entity tree and compare every body's world
    pose with mj_kinematics at the recorded θ (the motor side is static in MuJoCo)."""
    result = fsmc_run[0]
    m = result.plant.model
    kin = recording.Kinematics(m, 2.0, 90.0)
    d = mujoco.MjData(m)
    rows = np.linspace(0, len(result.t) - 1, 7).astype(int)
    jq = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "a_axis")]
    motor = set(kin.ratio) - {kin.joint_body}
    for b in range(1, m.nbody):
        if b in motor:
            continue
        pos, quat = _world_pose(rec, kin.paths[b], rows, _ns(result.t))
        for j, i in enumerate(rows):
            d.qpos[jq] = result.theta[i]
            mujoco.mj_kinematics(m, d)
            np.testing.assert_allclose(pos[j], d.xpos[b], atol=2e-6)
            q_mj = np.roll(d.xquat[b], -1)
            assert abs(abs(q_mj @ quat[j]) - 1) < 2e-6, kin.names[b]


def test_gear_turns_by_theta_about_plus_y(fsmc_run, rec):
    result = fsmc_run[0]
    rows = np.arange(0, len(result.t), 37)
    tr, q = _tf_at(rec, "world/gear", rows, _ns(result.t))
    np.testing.assert_allclose(angle_about(q, [0, 1, 0]), result.theta[rows], atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(q[:, [0, 2]], axis=1), 0, atol=1e-7)
    np.testing.assert_allclose(tr, [[0, 0, 1]] * len(rows), atol=1e-6)


@pytest.mark.parametrize("body, ratio", [("worm", 90.0), ("big_pulley", 90.0),
                                         ("small_pulley", 180.0), ("expansion_sleeve", 180.0),
                                         ("motor_rotor", 180.0)])
def test_motor_side_spins_about_local_z_by_the_ratio(fsmc_run, rec, body, ratio):
    result = fsmc_run[0]
    m = result.plant.model
    assert result.derived["i_wg"] * (result.derived["i_b"] if ratio == 180 else 1) == ratio
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    rows = np.arange(0, len(result.t), 53)
    tr, q = _tf_at(rec, f"world/support/{body}", rows, _ns(result.t))
    q_body = np.roll(m.body_quat[b], -1)
    spin = qmul(np.tile(qconj(q_body), (len(rows), 1)), q)     # q = q_body ⊗ q_z(φ)
    np.testing.assert_allclose(np.linalg.norm(spin[:, :2], axis=1), 0, atol=1e-6)
    phi = angle_about(spin, [0, 0, 1])
    np.testing.assert_allclose(wrap(phi - ratio * result.theta[rows]), 0, atol=2e-5)
    np.testing.assert_allclose(tr, np.tile(m.body_pos[b], (len(rows), 1)), atol=1e-6)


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
    assert code in (0, 4)        # [expect] bounds are for the full run
    rec = Recording(rrd)
    t, v = rec.temporal("signals/position", "Scalars:scalars")
    assert v.shape == (601, 2) and math.isclose(t[-1], 3e9)
    assert sorted(p.name for p in rrd.parent.iterdir()) == ["run.rrd"]


def test_a_diverged_run_records_and_skips_non_finite_poses(fsmc_run, tmp_path):
    import dataclasses
    result = fsmc_run[0]
    theta = result.theta.copy()
    theta[-3:] = np.nan
    bad = dataclasses.replace(result, theta=theta, status="diverged", message="test")
    rec = Recording(recording.write_rrd(bad, tmp_path / "div.rrd"))
    t, _ = rec.temporal("world/gear", "Transform3D:quaternion")
    np.testing.assert_array_equal(t, _ns(result.t[:-3]))
    _, v = _series(rec, "theta")
    assert np.isnan(v[-3:]).all() and len(v) == len(theta)
