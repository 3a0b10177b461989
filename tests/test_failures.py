"""Every failure has a clear status (issue: the faults of an adversarial pass): plant values
that break eq. 1 together, states that go non-finite, MuJoCo's own warnings, controllers that
fail at run time, a failing write beside an earlier run, outputs that are not regular files,
and the small ones (empty paths, a FIFO, a too-short random hold). Each test asserts the exit
status, the one line and what is on disk."""

from __future__ import annotations

import errno
import json
import math
import os
import pathlib
import stat
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import twin.outputs.files
from twin.cli import EXIT_BAD_INPUT, EXIT_CONTROLLER, EXIT_DIVERGED, EXIT_WRITE, main
from twin.core.runner import simulate
from twin.core.scenario import to_toml

try:                                   # tests/ as a package or as a plain directory
    from tests.conftest import MU_LOCK
except ImportError:                    # pragma: no cover
    from conftest import MU_LOCK

B = {  # the adversarial pass's "B": a 1 s TSMC-sat sine
    "name": "B", "sim": {"duration": 1.0, "x0": [0.5, 0.0]},
    "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi},
    "controller": {"kind": "tsmc_sat"},
}
OUTPUTS = {"metrics.json", "scenario.toml", "timeseries.csv"}


@pytest.fixture
def scen(tmp_path):
    p = tmp_path / "B.toml"
    p.write_text(to_toml(B))
    return p


def run(capsys, *argv, cwd=None):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err.strip().splitlines()


def one_error_line(err):
    assert len(err) == 1, err
    return err[0]


# -- 1. plant values that pass their checks but break the model ----------------------------
@pytest.mark.parametrize("override, key", [
    (f"plant.mu={MU_LOCK!r}", "plant.mu"),        # cos α cos λ − μ sin λ = 0 exactly
    ("plant.mu=11.0", "plant.mu"),                # beyond: the worm could not drive at all
    ("plant.i_b=1e200", "plant.i_b"),             # i_b² overflows
    ("plant.i_wg=1e308", "plant.i_wg"),           # the armature A/C0 overflows
    ("plant.gravity=1e308", "plant.gravity"),     # m g d overflows
    ("plant.J_s=1e300", "plant.J_s"),             # A + C2 J_g < 0: no positive inertia
])
def test_plant_values_that_break_eq1_are_bad_input_naming_the_parameter(
        capsys, tmp_path, scen, override, key):
    rc, out, err = run(capsys, "run", scen, "--set", override, "--out", tmp_path / "o")
    line = one_error_line(err)
    assert rc == EXIT_BAD_INPUT and line.startswith(f"error: {scen}: {key}: ")
    assert not (tmp_path / "o").exists()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mu=st.floats(MU_LOCK, 1e6), r_w=st.floats(1e-6, 1.0))
def test_every_friction_that_locks_the_worm_both_ways_is_rejected(mu, r_w):
    from twin.errors import ScenarioError
    d = dict(B, plant={"mu": mu, "r_w": r_w})
    with pytest.raises(ScenarioError) as e:
        simulate(d)
    assert e.value.where == "plant.mu, plant.r_w" and "not usable" in e.value.why


# -- 2./3. non-finite states and MuJoCo's warnings: diverged, with outputs -------------------
@pytest.mark.parametrize("overrides, warning", [
    (["plant.viscous=1e300"], "mjWARN_BADQPOS"),
    (["sim.x0=[0.0, 1e300]"], "mjWARN_BADQVEL"),
    (["plant.torque_limit=0", "controller.k=1e300"], "mjWARN_BADCTRL"),
])
def test_mujoco_instability_ends_the_run_as_diverged_with_outputs(
        capsys, tmp_path, scen, overrides, warning, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sets = [a for o in overrides for a in ("--set", o)]
    rc, out, err = run(capsys, "run", scen, *sets, "--out", tmp_path / "o")
    line = one_error_line(err)
    assert rc == EXIT_DIVERGED and line.startswith("diverged: MuJoCo warned") and warning in line
    assert {p.name for p in (tmp_path / "o").iterdir()} == OUTPUTS
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["status"] == "diverged" and warning in m["message"]
    # MuJoCo's default handler would have written MUJOCO_LOG.TXT into the working directory
    assert sorted(p.name for p in tmp_path.iterdir()) == ["B.toml", "o"]


def test_a_state_that_leaves_the_bounds_is_diverged_and_the_encoder_never_sees_nan(tmp_path):
    r = simulate(dict(B, plant={"torque_limit": 0.0}, controller={"kind": "open_loop",
                                                                   "torque": [[0.0, 1e6]]}))
    assert r.status == "diverged" and "left the bounds" in r.message
    assert np.all(np.isfinite(r.theta_meas[:-1]))


class Huge:
    def __init__(self, value):
        self.value = value

    def reset(self):
        pass

    def __call__(self, t, m):
        return self.value


@pytest.mark.parametrize("value", [1e300, -1e300, 1e200])
def test_a_huge_command_without_a_torque_limit_is_diverged_not_discarded(value):
    r = simulate(dict(B, plant={"torque_limit": 0.0}), controller=Huge(value))
    assert r.status == "diverged"
    assert "BADCTRL" in r.message or "left the bounds" in r.message
    assert len(r.t) < 201      # it stopped; MuJoCo did not quietly zero the input and go on


# -- 4. a controller failing at run time ----------------------------------------------------
CONTROLLERS = textwrap.dedent('''
    class Base:
        def __init__(self, nominal=None, dt=0.01, **kw):
            pass
        def reset(self):
            pass
        def out(self):
            return 1.0
        def __call__(self, t, m):
            return self.out() if t >= 0.5 else 0.0
    class Raises(Base):
        def out(self): raise RuntimeError("boom")
    class Text(Base):
        def out(self): return "1.0"
    class Nothing(Base):
        def out(self): return None
    class AList(Base):
        def out(self): return [1.0]
    class Complex(Base):
        def out(self): return 1 + 2j
    class Boolean(Base):
        def out(self): return True
    class Exits(Base):
        def out(self): raise SystemExit(3)
    class ResetRaises(Base):
        def reset(self): raise ValueError("no reset")
    class WrongLength(Base):
        signals = ("a", "b")
        def internals(self): return (1.0,)
    class NoInternals(Base):
        signals = ("a",)
''')


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    (tmp_path / "usrctl.py").write_text(CONTROLLERS)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("usrctl", None)


@pytest.mark.parametrize("cls, at, why", [
    ("Raises", 0.5, "RuntimeError: boom"), ("Text", 0.5, "TypeError: returned str '1.0'"),
    ("Nothing", 0.5, "returned NoneType None"), ("AList", 0.5, "returned list [1.0]"),
    ("Complex", 0.5, "returned complex (1+2j)"), ("Boolean", 0.5, "returned bool True"),
    ("Exits", 0.5, "SystemExit: 3"), ("ResetRaises", 0.0, "reset(): ValueError: no reset"),
    ("WrongLength", 0.0, "internals() returned 1 values for the 2 signals a, b"),
])
def test_a_failing_controller_has_its_own_status_and_leaves_the_outputs_up_to_it(
        capsys, tmp_path, scen, user_module, cls, at, why):
    rc, out, err = run(capsys, "run", scen, "--controller", f"usrctl:{cls}", "--out", "o")
    line = one_error_line(err)
    assert rc == EXIT_CONTROLLER
    assert line == f"controller failed: controller {cls} failed at t = {at:.4f} s: " + \
        line.split(f"at t = {at:.4f} s: ", 1)[1] and why in line
    assert {p.name for p in (tmp_path / "o").iterdir()} == OUTPUTS
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["status"] == "controller_failed"
    rows = (tmp_path / "o" / "timeseries.csv").read_text().splitlines()
    # the control periods before the failure, and the state at the failure: t = at
    assert float(rows[-1].split(",")[0]) == pytest.approx(at)


def test_signals_without_internals_is_bad_input(capsys, tmp_path, scen, user_module):
    rc, out, err = run(capsys, "run", scen, "--controller", "usrctl:NoInternals", "--out", "o")
    assert rc == EXIT_BAD_INPUT and "declares signals but has no internals()" in \
        one_error_line(err)
    assert not (tmp_path / "o").exists()


# -- 6. the outputs of a run are replaced as a whole ----------------------------------------
def test_a_run_that_fails_while_writing_leaves_the_earlier_run_whole(
        capsys, tmp_path, scen, monkeypatch):
    out = tmp_path / "o"
    assert run(capsys, "run", scen, "--out", out)[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real_fsync, calls = os.fsync, []

    def full_disk(fd):
        calls.append(fd)
        if len(calls) == 2:             # the second of the three files hits a full disk
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)
    monkeypatch.setattr(os, "fsync", full_disk)
    rc, _, err = run(capsys, "run", scen, "--set", "plant.mu=0.12", "--out", out)
    assert rc == EXIT_WRITE and "No space left on device" in one_error_line(err)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before   # no mix, no temp file


def test_an_output_set_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    from twin.outputs.output_set import OutputSet
    names = [f"f{j}.txt" for j in range(4)]
    for n in names:
        (tmp_path / n).write_text("old")
    real = os.fsync
    n = iter(range(100))
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(errno.EIO, "EIO"))
                        if next(n) == 3 else real(fd))
    with pytest.raises(OSError), OutputSet(tmp_path, names) as s:
        for j, name in enumerate(names):
            s.write(name, f"new {j}")
        s.commit()
    assert sorted(p.name for p in tmp_path.iterdir()) == names      # no staging folder left
    assert all((tmp_path / p).read_text() == "old" for p in names)
    monkeypatch.setattr(os, "fsync", real)
    with OutputSet(tmp_path, names) as s:
        for j, name in enumerate(names):
            s.write(name, f"new {j}")
        s.commit()
    assert [(tmp_path / p).read_text() for p in names] == [f"new {j}" for j in range(4)]


# -- 7. outputs go only to regular files or new names ----------------------------------------
def _device_copy(tmp_path) -> pathlib.Path:
    dev = tmp_path / "full"
    st_full = os.stat("/dev/full")
    try:
        os.mknod(dev, stat.S_IFCHR | 0o666, st_full.st_rdev)
    except PermissionError:
        pytest.skip("mknod needs root")
    return dev


@pytest.mark.parametrize("flag", ["--rrd", "--out"])
def test_a_device_node_or_a_fifo_is_never_replaced(capsys, tmp_path, scen, flag):
    dev = _device_copy(tmp_path)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for target in (dev, fifo):
        rc, _, err = run(capsys, "run", scen, flag, target)
        assert rc == EXIT_BAD_INPUT and f"{flag}: cannot write {target}" in one_error_line(err)
    assert stat.S_ISCHR(os.stat(dev).st_mode) and stat.S_ISFIFO(os.stat(fifo).st_mode)


# -- 9. the small ones ------------------------------------------------------------------------
@pytest.mark.parametrize("flag", ["--out", "--rrd"])
@pytest.mark.parametrize("value", ["", "  "])
def test_an_empty_output_path_is_bad_input(capsys, tmp_path, scen, flag, value, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, _, err = run(capsys, "run", scen, flag, value)
    assert rc == EXIT_BAD_INPUT and one_error_line(err).endswith(f"{flag}: empty path")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["B.toml"]


def test_a_fifo_as_the_scenario_is_bad_input_and_does_not_hang(capsys, tmp_path):
    fifo = tmp_path / "s.toml"
    os.mkfifo(fifo)
    rc, _, err = run(capsys, "run", fifo)
    assert rc == EXIT_BAD_INPUT and one_error_line(err) == f"error: {fifo}: file: not a regular file"


@settings(max_examples=20, deadline=None)
@given(exp=st.integers(-320, -9))   # 1 s / 1e-9 s = 1e9 draws > 1e8
def test_a_random_hold_too_short_to_draw_is_bad_input(exp):
    from twin.errors import ScenarioError
    hold = 10.0 ** exp
    d = dict(B, disturbance={"kind": "random", "std": 1.0, "hold": hold})
    if hold == 0.0:
        return
    with pytest.raises(ScenarioError) as e:
        simulate(d)
    assert e.value.where == "disturbance.hold" and "draws" in e.value.why
