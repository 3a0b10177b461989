"""`a-axis run` (docs/formats.md): exit statuses, the one-line errors, the outputs, --set,
--out, --controller, atomic writes. In-process through twin.cli.main where possible (each
subprocess costs a second of imports)."""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import pathlib
import re
import subprocess
import sys
import tempfile
import tomllib
import uuid

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import twin.outputs.files
import twin.core.runner
from twin.cli import main
from twin.core.params import PlantParams
from twin.core.scenario import to_toml

try:                                   # tests/ as a package or as a plain directory
    from tests.junk import insert_junk
except ImportError:                    # pragma: no cover
    from junk import insert_junk

ROOT = pathlib.Path(__file__).resolve().parents[1]
HEADER = "t,theta,theta_dot,theta_ref,theta_ref_dot,theta_meas,tau_m,mode"
A_AXIS = pathlib.Path(sys.executable).with_name("a-axis")

BASE = {
    "name": "cli-test",
    "description": "short TSMC sine",
    "sim": {"duration": 0.3, "dt_control": 0.01, "x0": [0.5, 0.0]},
    "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi},
    "controller": {"kind": "tsmc_sat", "c": 15.0, "k": 5.0, "delta": 0.05},
    "metrics": {"settle_time": 0.1},
}


def write_scenario(tmp_path, d=None, text=None, name="s.toml") -> pathlib.Path:
    p = tmp_path / name
    p.write_text(text if text is not None else to_toml(d if d is not None else BASE))
    return p


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def edited(**sections) -> dict:
    d = json.loads(json.dumps(BASE))
    for sec, kv in sections.items():
        if kv is None:
            del d[sec]
        elif isinstance(kv, dict):
            d.setdefault(sec, {}).update(kv)
        else:
            d[sec] = kv
    return d


def tree(path: pathlib.Path) -> dict:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file()}


# ---- bad input: exit 2, one line, nothing written ----------------------------------------------

BAD_FILES = {
    "unknown_section": (edited(simulation={"duration": 1.0}), "simulation"),
    "unknown_key_sim": (edited(sim={"dt": 0.01}), "sim.dt"),
    "unknown_key_reference": (edited(reference={"freq": 1.0}), "reference.freq"),
    "unknown_key_controller": (edited(controller={"gain": 1.0}), "controller.gain"),
    "unknown_key_plant": (edited(plant={"friction": 0.1}), "plant.friction"),
    "unknown_key_sensors": (edited(sensors={"noise": 0.1}), "sensors.noise"),
    "unknown_key_metrics": (edited(metrics={"window": 1.0}), "metrics.window"),
    "unknown_key_disturbance": (edited(disturbance={"kind": "sine", "phase": 1.0}),
                                "disturbance.phase"),
    "unknown_key_expect": (edited(expect={"max_error": {"lt": 1.0}}), "expect.max_error"),
    "string_for_number": (edited(sim={"dt_control": "0.01"}), "sim.dt_control"),
    "bool_for_number": (edited(plant={"mu": True}), "plant.mu"),
    "nan": (edited(plant={"mu": math.nan}), "plant.mu"),
    "inf": (edited(sim={"duration": math.inf}), "sim.duration"),
    "negative_duration": (edited(sim={"duration": -1.0}), "sim.duration"),
    "dt_control_not_multiple": (edited(sim={"dt_control": 0.0075}), "sim.dt_control"),
    "x0_outside_joint_range": (edited(sim={"x0": [1.0, 0.0]}), "sim.x0"),
    "x0_outside_joint_range_with_limit": (edited(sim={"x0": [-2.2, 0.0]},
                                                 plant={"joint_limit": True}), "sim.x0"),
    "unknown_controller_kind": (edited(controller={"kind": "lqr"}), "controller.kind"),
    "negative_gain": (edited(controller={"kind": "pid", "kp": -1.0, "c": None, "k": None,
                                         "delta": None}), "controller.kp"),
    "delta_zero": (edited(controller={"delta": 0.0}), "controller.delta"),
    "delta_negative": (edited(controller={"delta": -0.05}), "controller.delta"),
    "controller_param_wrong_type": (edited(controller={"c": "fast"}), "controller.c"),
    "parameter_of_another_kind": (edited(controller={"kind": "pid"}), "controller.c"),
    "missing_name": (edited(name=None), "name"),
    "bad_name_characters": (edited(name="my run!"), "name"),
}


def _clean(d):
    """Drop the None placeholders used above to delete controller keys."""
    if isinstance(d, dict):
        return {k: _clean(v) for k, v in d.items() if v is not None}
    return d


def assert_one_error_line(err: str, file, where: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    line = lines[0]
    assert line.startswith(f"error: {file}: {where}: "), line
    assert len(line) > len(f"error: {file}: {where}: ")   # a reason follows
    return line


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_scenario_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, case):
    d, where = BAD_FILES[case]
    p = write_scenario(tmp_path, _clean(d))
    out = tmp_path / "out"
    rc, _, err = cli(capsys, "run", p, "--out", out)
    assert rc == 2
    assert_one_error_line(err, p, where)
    assert not out.exists()
    # an existing output directory is left exactly as it was
    old = tmp_path / "old"
    old.mkdir()
    (old / "metrics.json").write_text("previous")
    rc, _, err = cli(capsys, "run", p, "--out", old)
    assert rc == 2 and tree(old) == {"metrics.json": b"previous"}


def test_open_loop_without_schedule_names_the_torque_key(tmp_path, capsys):
    p = write_scenario(tmp_path, _clean(edited(controller={"kind": "open_loop", "c": None,
                                                           "k": None, "delta": None})))
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out")
    assert rc == 2
    assert_one_error_line(err, p, "controller.torque")


BAD_TEXTS = {
    "malformed_toml": ('name = "x"\n[sim\nduration = 1.0\n', "TOML"),
    "toml_nan": ('name = "x"\n[sim]\nduration = nan\n', "sim.duration"),
    "toml_inf": ('name = "x"\n[plant]\nload_mass = inf\n', "plant.load_mass"),
    "toml_neg_inf_in_x0": ('name = "x"\n[sim]\nx0 = [-inf, 0.0]\n', r"sim.x0\[0\]"),
    "duplicate_key": ('name = "x"\nname = "y"\n', "TOML"),
    "not_utf8": (None, "file"),
}


@pytest.mark.parametrize("case", list(BAD_TEXTS))
def test_bad_toml_text_exits_2_with_one_line(tmp_path, capsys, case):
    text, where = BAD_TEXTS[case]
    p = tmp_path / "s.toml"
    if text is None:
        p.write_bytes(b'name = "\xff\xfe"\n')
    else:
        p.write_text(text)
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out")
    assert rc == 2
    lines = err.splitlines()
    assert len(lines) == 1 and re.match(rf"error: {re.escape(str(p))}: {where}: .+", lines[0]), err
    assert not (tmp_path / "out").exists()


def test_missing_file_exits_2(tmp_path, capsys):
    p = tmp_path / "nope.toml"
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out")
    assert rc == 2
    assert "not found" in assert_one_error_line(err, p, "file")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("item,where", [
    ("sim.duration", "--set"), ("=0.1", "--set"), ("sim.duration.x=1", "sim.duration.x"),
    ("sim.bogus=1", "sim.bogus"), ("sim.duration=nan", "sim.duration"),
    ("sim.dt_control=abc", "sim.dt_control"), ("name=a/b", "name"),
    ("controller.kind=lqr", "controller.kind"), ("controller.delta=0", "controller.delta"),
])
def test_bad_set_exits_2_with_one_line(tmp_path, capsys, item, where):
    p = write_scenario(tmp_path)
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out", "--set", item)
    assert rc == 2
    assert_one_error_line(err, p, where)
    assert not (tmp_path / "out").exists()


def test_unwritable_out_exits_2_before_the_run(tmp_path, capsys, monkeypatch):
    p = write_scenario(tmp_path)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    ran = []
    monkeypatch.setattr(twin.core.runner, "run", lambda *a, **k: ran.append(1))
    for out in (blocker / "out", blocker / "deeper" / "out", blocker):
        rc, _, err = cli(capsys, "run", p, "--out", out)
        assert rc == 2
        assert_one_error_line(err, p, "--out")
    assert not ran and blocker.read_text() == "not a directory"


def test_unwritable_rrd_exits_2_before_the_run(tmp_path, capsys, monkeypatch):
    p = write_scenario(tmp_path)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    ran = []
    monkeypatch.setattr(twin.core.runner, "run", lambda *a, **k: ran.append(1))
    out = tmp_path / "out"
    for rrd in (blocker / "run.rrd", tmp_path):
        rc, _, err = cli(capsys, "run", p, "--out", out, "--rrd", rrd)
        assert rc == 2
        assert_one_error_line(err, p, "--rrd")
    assert not ran and not out.exists()


# hypothesis: junk anywhere in a scenario file never gives a traceback -----------------------

class ReachedRun(Exception):
    """Raised in place of the simulation: the input was accepted."""


def _junk():
    scalars = st.one_of(st.booleans(), st.integers(), st.integers(-2**70, 2**70),
                        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6),
                        st.sampled_from(["sine", "hold", "step", "pid", "fsmc", "tsmc_sign",
                                         "open_loop", "none", "steps", "random", "ok"]))
    return st.recursive(scalars, lambda i: st.one_of(
        st.lists(i, max_size=3), st.dictionaries(st.text("abcdkpt_", max_size=5), i,
                                                 max_size=3)), max_leaves=5)


SLOTS = [("name",), ("description",), ("bogus",), ("sim",), ("sim", "duration"),
         ("sim", "dt_physics"), ("sim", "dt_control"), ("sim", "x0"), ("sim", "seed"),
         ("reference",), ("reference", "kind"), ("reference", "amplitude"),
         ("reference", "omega"), ("controller",), ("controller", "kind"), ("controller", "c"),
         ("controller", "delta"), ("controller", "kp"), ("controller", "torque"),
         ("controller", "theta_p0"), ("controller", "nominal"), ("plant",), ("plant", "mu"),
         ("plant", "torque_limit"), ("plant", "mesh"), ("plant", "J_g0"), ("sensors",),
         ("sensors", "velocity"), ("metrics", "settle_time"), ("disturbance",),
         ("disturbance", "kind"), ("disturbance", "torque"), ("expect",),
         ("expect", "max_abs_error"), ("expect", "status")]


@settings(max_examples=120, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(SLOTS), _junk()), min_size=1, max_size=3))
def test_cli_never_prints_a_traceback_for_junk_scenarios(edits):
    d = json.loads(json.dumps(BASE))
    for path, value in edits:
        insert_junk(d, path, value)
    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp:
        tmp = pathlib.Path(tmp)
        p = tmp / "junk.toml"
        p.write_text(to_toml(d))
        mp.setattr(twin.core.runner, "run", lambda *a, **k: (_ for _ in ()).throw(ReachedRun()))
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                rc = main(["run", str(p), "--out", str(tmp / "out")])
            except ReachedRun:
                return
        assert rc == 2
        lines = err.getvalue().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {p}: "), err.getvalue()
        assert not (tmp / "out").exists()


# ---- outputs --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    """One short run, in-process; (scenario path, out dir, rc, stdout)."""
    tmp = tmp_path_factory.mktemp("good")
    p = write_scenario(tmp, edited(disturbance={"kind": "sine", "amplitude": 10.0,
                                                "omega": 40.0, "start": 0.1}))
    out = tmp / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["run", str(p), "--out", str(out)])
    return p, out, rc, buf.getvalue()


def test_good_run_exits_0_and_writes_the_three_files(good_run):
    _, out, rc, stdout = good_run
    assert rc == 0
    assert {"timeseries.csv", "metrics.json", "scenario.toml"} <= set(os.listdir(out))
    assert not [f for f in os.listdir(out) if f.endswith(".tmp")]
    assert "cli-test: ok" in stdout


def test_timeseries_csv_has_the_contract_columns_one_row_per_physics_step(good_run):
    _, out, _, _ = good_run
    lines = (out / "timeseries.csv").read_text().splitlines()
    assert lines[0] == HEADER or lines[0].startswith(HEADER + ",")
    head = lines[0].split(",")
    rows = [ln.split(",") for ln in lines[1:]]
    assert len(rows) == round(0.3 / 0.005) + 1           # default dt_physics 0.005 s
    t = np.array([float(r[0]) for r in rows])
    assert t[0] == 0.0 and np.allclose(np.diff(t), 0.005, rtol=0, atol=1e-12)
    assert t[-1] == pytest.approx(0.3, abs=1e-12)
    modes = {r[head.index("mode")] for r in rows}
    assert modes <= {"fwd", "back", "stuck"} and modes
    assert all(len(r) == len(head) for r in rows)
    assert float(rows[0][1]) == 0.5                     # theta(0) = x0


def test_metrics_json_has_the_contract_keys_and_agrees_with_the_csv(good_run):
    _, out, _, _ = good_run
    met = json.loads((out / "metrics.json").read_text())
    for k in ("status", "max_abs_error", "rms_error", "max_abs_speed_error", "rms_speed_error",
              "chattering", "max_abs_torque", "wall_time_s", "real_time_factor"):
        assert k in met
    assert met["status"] == "ok"
    data = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True, dtype=None,
                         encoding="utf-8")
    w = data["t"] >= 0.1 - 1e-12
    e = data["theta"][w] - data["theta_ref"][w]
    ev = data["theta_dot"][w] - data["theta_ref_dot"][w]
    tau, tw = data["tau_m"][w], data["t"][w]
    assert met["max_abs_error"] == pytest.approx(np.abs(e).max(), rel=1e-12)
    assert met["rms_error"] == pytest.approx(np.sqrt(np.mean(e ** 2)), rel=1e-12)
    assert met["max_abs_speed_error"] == pytest.approx(np.abs(ev).max(), rel=1e-12)
    assert met["rms_speed_error"] == pytest.approx(np.sqrt(np.mean(ev ** 2)), rel=1e-12)
    assert met["chattering"] == pytest.approx(np.abs(np.diff(tau)).sum() / (tw[-1] - tw[0]),
                                              rel=1e-12)
    assert met["max_abs_torque"] == pytest.approx(np.abs(data["tau_m"]).max(), rel=1e-12)
    assert met["real_time_factor"] == pytest.approx(0.3 / met["wall_time_s"], rel=1e-9)


def test_scenario_toml_has_every_default_filled_in(good_run):
    _, out, _, _ = good_run
    d = tomllib.loads((out / "scenario.toml").read_text())
    assert d["name"] == "cli-test" and d["description"] == "short TSMC sine"
    assert set(d["sim"]) == {"duration", "dt_physics", "dt_control", "x0", "seed"}
    assert d["sim"]["dt_physics"] == 0.005 and d["sim"]["seed"] == 0
    assert d["reference"] == {"kind": "sine", "amplitude": 0.5, "omega": math.pi, "phase": 0.0}
    assert d["controller"] == {"kind": "tsmc_sat", "c": 15.0, "k": 5.0, "delta": 0.05}
    assert set(d["plant"]) == {f for f in PlantParams.__dataclass_fields__}
    assert d["plant"]["mu"] == 0.15 and d["plant"]["torque_limit"] == 50.0
    assert d["sensors"] == {"encoder_step_deg": 1e-4, "velocity": "estimate"}
    assert d["metrics"] == {"settle_time": 0.1}
    assert d["disturbance"] == {"kind": "sine", "amplitude": 10.0, "omega": 40.0, "offset": 0.0,
                                "start": 0.1}


def test_rerunning_the_written_scenario_gives_an_identical_timeseries(good_run, tmp_path,
                                                                      capsys):
    _, out, _, _ = good_run
    again = tmp_path / "again"
    rc, _, _ = cli(capsys, "run", out / "scenario.toml", "--out", again)
    assert rc == 0
    assert (again / "timeseries.csv").read_bytes() == (out / "timeseries.csv").read_bytes()
    assert (again / "scenario.toml").read_bytes() == (out / "scenario.toml").read_bytes()


def test_defaulted_controller_parameters_round_trip(tmp_path, capsys):
    # fsmc with no parameters: every default (vectors, bools) is written and reads back
    p = write_scenario(tmp_path, _clean(edited(controller={"kind": "fsmc", "c": None, "k": None,
                                                           "delta": None},
                                               sim={"duration": 0.2})))
    rc, _, _ = cli(capsys, "run", p, "--out", tmp_path / "a")
    assert rc == 0
    ctrl = tomllib.loads((tmp_path / "a" / "scenario.toml").read_text())["controller"]
    assert ctrl["kind"] == "fsmc" and {"c", "k", "delta", "theta_p0"} <= set(ctrl)
    rc, _, _ = cli(capsys, "run", tmp_path / "a" / "scenario.toml", "--out", tmp_path / "b")
    assert rc == 0
    assert (tmp_path / "a" / "timeseries.csv").read_bytes() == \
        (tmp_path / "b" / "timeseries.csv").read_bytes()


def test_output_files_are_readable_like_ordinary_files(good_run):
    _, out, _, _ = good_run
    mask = os.umask(0o022)
    os.umask(mask)
    for f in ("timeseries.csv", "metrics.json", "scenario.toml"):
        assert (out / f).stat().st_mode & 0o777 == 0o666 & ~mask


def test_set_overrides_show_in_the_written_scenario(tmp_path, capsys):
    p = write_scenario(tmp_path, edited(controller={"kind": "fsmc"}))
    out = tmp_path / "out"
    rc, _, _ = cli(capsys, "run", p, "--out", out, "--set", "controller.kind=tsmc_sat",
                   "--set", "controller.delta=0.1", "--set", "plant.mu=0.12",
                   "--set", "sim.x0=[0.25, 0.0]", "--set", "sim.duration=0.2",
                   "--set", 'description="overridden"', "--set", "sensors.velocity=ideal")
    assert rc == 0
    d = tomllib.loads((out / "scenario.toml").read_text())
    assert d["controller"] == {"kind": "tsmc_sat", "c": 15.0, "k": 5.0, "delta": 0.1}
    assert d["plant"]["mu"] == 0.12 and d["sim"]["x0"] == [0.25, 0.0]
    assert d["sim"]["duration"] == 0.2 and d["description"] == "overridden"
    assert d["sensors"]["velocity"] == "ideal"
    t = np.genfromtxt(out / "timeseries.csv", delimiter=",", skip_header=1, usecols=(0, 1))
    assert len(t) == 41 and t[0, 1] == 0.25


# ---- exit statuses 3 and 4 ----------------------------------------------------------------------

def test_diverging_run_exits_3_and_still_writes_its_outputs(tmp_path, capsys):
    # an unlimited motor commanded 1e6 Nm: the axis is flung past any physical speed
    d = {"name": "diverge", "sim": {"duration": 0.5},
         "plant": {"torque_limit": 0.0},
         "controller": {"kind": "open_loop", "torque": [[0.0, -1e6]]},
         "expect": {"status": "ok"}}
    p = write_scenario(tmp_path, d)
    out = tmp_path / "out"
    rc, _, err = cli(capsys, "run", p, "--out", out)
    assert rc == 3
    assert "diverged" in err and "Traceback" not in err
    met = json.loads((out / "metrics.json").read_text())
    assert met["status"] == "diverged"
    data = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True, dtype=None,
                         encoding="utf-8")
    assert np.abs(data["theta_dot"]).max() >= 1e3       # really left the physical bounds
    assert data["t"][-1] < 0.5                           # stopped where it diverged
    assert (out / "scenario.toml").exists()


def test_failed_expect_exits_4_with_one_line_per_failed_check(tmp_path, capsys):
    d = edited(expect={"status": "ok", "max_abs_error": {"lt": 1e-9},
                       "chattering": {"lt": 1e-9}, "max_abs_torque": {"le": 1e3}})
    p = write_scenario(tmp_path, d)
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out")
    assert rc == 4
    lines = err.splitlines()
    assert len(lines) == 2, err
    assert "expect.max_abs_error" in lines[0] and "expect.chattering" in lines[1]
    assert (tmp_path / "out" / "metrics.json").exists()


def test_passing_expect_exits_0(tmp_path, capsys):
    p = ROOT / "scenarios" / "examples" / "self_locking_hold.toml"
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out", "--set", "sim.duration=0.5")
    assert rc == 0 and err == ""
    met = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert met["max_abs_error"] < 1e-9


@pytest.mark.parametrize("name", ["open_loop_sysid", "cutting_disturbance"])
def test_example_scenarios_run_and_pass_their_checks(tmp_path, capsys, name):
    p = ROOT / "scenarios" / "examples" / f"{name}.toml"
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out")
    assert rc == 0, err


def test_open_loop_sysid_visits_every_mesh_mode(tmp_path, capsys):
    p = ROOT / "scenarios" / "examples" / "open_loop_sysid.toml"
    rc, _, _ = cli(capsys, "run", p, "--out", tmp_path / "out")
    assert rc == 0
    data = np.genfromtxt(tmp_path / "out" / "timeseries.csv", delimiter=",", names=True,
                         dtype=None, encoding="utf-8")
    assert set(data["mode"]) == {"fwd", "back", "stuck"}


# ---- atomic writes ------------------------------------------------------------------------------

def test_failed_replace_leaves_the_previous_file_and_no_temp_file(tmp_path, monkeypatch):
    target = tmp_path / "metrics.json"
    twin.outputs.files.write_atomic(target, "old\n")

    def boom(src, dst):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        twin.outputs.files.write_atomic(target, "new\n")
    assert target.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["metrics.json"]


def test_failed_write_leaves_the_previous_file_and_no_temp_file(tmp_path, monkeypatch):
    target = tmp_path / "timeseries.csv"
    twin.outputs.files.write_atomic(target, "old\n")

    def boom(fd):
        raise OSError(5, "Input/output error")
    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError):
        twin.outputs.files.write_atomic(target, b"new\n" * 1000)
    assert target.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["timeseries.csv"]


def test_interrupted_write_removes_the_temp_file(tmp_path, monkeypatch):
    def interrupt(fd):
        raise KeyboardInterrupt
    monkeypatch.setattr(os, "fsync", interrupt)
    with pytest.raises(KeyboardInterrupt):
        twin.outputs.files.write_atomic(tmp_path / "x.csv", "data")
    assert os.listdir(tmp_path) == []


def test_run_whose_outputs_cannot_be_written_keeps_old_files_and_says_so(tmp_path, capsys,
                                                                         monkeypatch):
    p = write_scenario(tmp_path, edited(sim={"duration": 0.2}))
    out = tmp_path / "out"
    assert cli(capsys, "run", p, "--out", out)[0] == 0
    before = tree(out)
    real_replace = os.replace
    calls = []

    def fail_second(src, dst):       # the first file goes in, the second write fails
        calls.append(dst)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(dst))
        real_replace(src, dst)
    monkeypatch.setattr(os, "replace", fail_second)
    rc, _, err = cli(capsys, "run", p, "--out", out, "--set", "plant.mu=0.1")
    assert rc == 1
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err
    after = tree(out)
    assert set(after) == set(before)                    # no temporary files left
    assert after["metrics.json"] == before["metrics.json"]   # the failed one is intact


# ---- --out default, --controller --------------------------------------------------------------------

def test_default_out_is_runs_name_under_the_working_directory(tmp_path):
    p = write_scenario(tmp_path, edited(sim={"duration": 0.2}))
    work = tmp_path / "work"
    work.mkdir()
    r = subprocess.run([str(A_AXIS), "run", str(p)], cwd=work, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert (work / "runs" / "cli-test" / "timeseries.csv").exists()
    assert (work / "runs" / "cli-test" / "metrics.json").exists()


def test_bad_input_from_the_console_script_has_no_traceback(tmp_path):
    p = write_scenario(tmp_path, edited(plant={"mu": "lots"}))
    r = subprocess.run([str(A_AXIS), "run", str(p)], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [r.stderr.strip()]
    assert r.stderr.startswith(f"error: {p}: plant.mu: ")
    assert not (tmp_path / "runs").exists()


USER_CONTROLLER = '''
class Hold:
    """A user's PD controller: built as Hold(nominal=..., dt=..., **params)."""
    signals = ("e",)
    units = ("rad",)
    built = []

    def __init__(self, nominal, dt, kp=100.0, kd=10.0, bias=0.0):
        if kp < 0:
            raise ValueError("kp must be >= 0")
        self.nominal, self.dt, self.kp, self.kd, self.bias = nominal, dt, kp, kd, bias
        self.params = {"kp": kp, "kd": kd, "bias": bias}
        Hold.built.append(self)
        self.e = 0.0

    def reset(self):
        self.e = 0.0

    def __call__(self, t, m):
        self.e = m.theta - m.x_d
        return -self.kp * self.e - self.kd * (m.theta_dot - m.xd_dot) + self.bias

    def internals(self):
        return (self.e,)
'''


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    name = f"user_ctrl_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{name}.py").write_text(USER_CONTROLLER)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    sys.modules.pop(name, None)


def test_user_controller_class_is_built_with_nominal_dt_and_params(tmp_path, capsys,
                                                                    user_module):
    from controllers import NominalPlant
    d = {"name": "user", "sim": {"duration": 0.2, "dt_control": 0.01, "x0": [0.1, 0.0]},
         "reference": {"kind": "step", "value": 0.2},
         "controller": {"kind": "open_loop", "kp": 200.0, "bias": 1.5},
         "sensors": {"encoder_step_deg": 0.0, "velocity": "ideal"}}
    p = write_scenario(tmp_path, d)
    out = tmp_path / "out"
    rc, _, err = cli(capsys, "run", p, "--out", out, "--controller", f"{user_module}:Hold")
    assert rc == 0, err
    cls = sys.modules[user_module].Hold
    (ctrl,) = cls.built
    assert isinstance(ctrl.nominal, NominalPlant) and ctrl.dt == 0.01
    assert ctrl.kp == 200.0 and ctrl.kd == 10.0 and ctrl.bias == 1.5
    data = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True, dtype=None,
                         encoding="utf-8")
    # the first control instant: e = 0.1 − 0.2, so τ = 200·0.1 + 1.5
    assert data["tau_m"][0] == pytest.approx(21.5)
    assert "ctrl_e" in data.dtype.names


@pytest.mark.parametrize("spec_fmt,why", [
    ("no_such_module_xyz:Hold", "cannot import"), ("{mod}:Missing", "has no"),
    ("{mod}", "module:Class"), (":Hold", "cannot import"),
])
def test_bad_controller_path_exits_2(tmp_path, capsys, user_module, spec_fmt, why):
    p = write_scenario(tmp_path, edited(sim={"duration": 0.2}))
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out",
                     "--controller", spec_fmt.format(mod=user_module))
    assert rc == 2
    assert why in assert_one_error_line(err, p, "--controller")
    assert not (tmp_path / "out").exists()


def test_user_controller_rejecting_its_parameters_exits_2(tmp_path, capsys, user_module):
    p = write_scenario(tmp_path, {"name": "u", "controller": {"kind": "open_loop", "kp": -1.0}})
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out",
                     "--controller", f"{user_module}:Hold")
    assert rc == 2
    assert "kp must be >= 0" in assert_one_error_line(err, p, "controller")
    p = write_scenario(tmp_path, {"name": "u", "controller": {"kind": "open_loop", "gain": 1.0}})
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out",
                     "--controller", f"{user_module}:Hold")
    assert rc == 2
    assert_one_error_line(err, p, "controller")
    assert not (tmp_path / "out").exists()


def test_user_module_that_fails_to_import_exits_2(tmp_path, capsys, monkeypatch):
    name = f"broken_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{name}.py").write_text("raise RuntimeError('broken\\nmodule')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    p = write_scenario(tmp_path, edited(sim={"duration": 0.2}))
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out", "--controller", f"{name}:X")
    assert rc == 2
    assert "broken module" in assert_one_error_line(err, p, "--controller")


@pytest.fixture
def warnings_to_stderr(monkeypatch):
    """Show warnings on stderr as the console script does (pytest would collect them)."""
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        sys.stderr.write(f"warning: {message}\n")
    monkeypatch.setattr(warnings, "showwarning", show)


def test_bad_input_hides_plant_warnings_behind_its_one_error_line(tmp_path, capsys,
                                                                  warnings_to_stderr):
    # mu = 0 with the paper's mesh warns (energy-creating mesh); the bad gain is the error
    d = _clean(edited(plant={"mu": 0.0}, controller={"kind": "pid", "kp": -1.0, "c": None,
                                                     "k": None, "delta": None}))
    p = write_scenario(tmp_path, d)
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out")
    assert rc == 2
    assert_one_error_line(err, p, "controller.kp")


def test_accepted_input_still_shows_its_warnings(tmp_path, capsys, warnings_to_stderr):
    p = write_scenario(tmp_path, edited(plant={"mu": 0.0}, sim={"duration": 0.2}))
    rc, _, err = cli(capsys, "run", p, "--out", tmp_path / "out")
    assert rc == 0                       # a warning, not a failure: the run is ok
    assert err.startswith("warning: mesh = 'paper' with mu = 0"), err


@pytest.mark.parametrize("argv", [["run"], [], ["run", "x.toml", "--bogus"], ["launch"]])
def test_command_line_mistake_exits_2_with_one_line(capsys, argv):
    with pytest.raises(SystemExit) as ei:
        main(argv)
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("error: a-axis"), err
