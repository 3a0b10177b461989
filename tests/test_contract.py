"""The one run contract of every command (docs/formats.md): a set of outputs replaced whole or
not at all, stale temporaries cleaned (twin.outputs.output_set); SIGINT = SIGTERM, every wait
checking for a stop (twin.stop); one set of input checks (twin.checks); one line, never a
traceback. In process through twin.cli.main where the behaviour allows; a subprocess only
for what needs one (signals to a real process, a file size limit, stdout on /dev/full)."""

from __future__ import annotations

import errno
import math
import os
import pathlib
import resource
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from twin import checks
from twin.cli import main
from twin.core.scenario import to_toml
from twin.errors import ScenarioError
from twin.outputs.output_set import OutputSet, clean_stale
from twin.outputs.report import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_OK, EXIT_WRITE
from twin.stop import POLL_S, Stop, deferred, interrupting, stopping

ROOT = pathlib.Path(__file__).resolve().parents[1]
RUN_SET = ["metrics.json", "scenario.toml", "timeseries.csv"]
BASE = {
    "name": "contract",
    "sim": {"duration": 0.3, "dt_control": 0.01, "x0": [0.5, 0.0]},
    "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi},
    "controller": {"kind": "tsmc_sat", "c": 15.0, "k": 5.0, "delta": 0.05},
    "metrics": {"settle_time": 0.1},
}


def scenario(tmp_path, **sim) -> pathlib.Path:
    p = tmp_path / "s.toml"
    p.write_text(to_toml({**BASE, "sim": {**BASE["sim"], **sim}}))
    return p


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def listing(d: pathlib.Path) -> list[str]:
    """Every entry under ``d`` (hidden ones too), relative."""
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


def env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


# -- 1. one writer: a set replaced whole or not at all -------------------------------------------
def test_a_failed_write_leaves_the_complete_old_set_and_no_temporary(tmp_path, capsys,
                                                                    monkeypatch):
    s = scenario(tmp_path)
    out = tmp_path / "o"
    assert cli(capsys, "run", s, "--out", out)[0] == EXIT_OK
    before = {n: (out / n).read_bytes() for n in RUN_SET}
    real = OutputSet.write
    calls = []

    def full_on_the_second(self, name, data):
        calls.append(name)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.out / name))
        return real(self, name, data)

    monkeypatch.setattr(OutputSet, "write", full_on_the_second)
    rc, _, err = cli(capsys, "run", s, "--out", out, "--set", "controller.k=7")
    assert rc == EXIT_WRITE and "cannot write (No space left on device)" in one_line(err)
    assert listing(out) == RUN_SET
    assert {n: (out / n).read_bytes() for n in RUN_SET} == before


def test_a_new_set_removes_the_old_members_it_does_not_have(tmp_path):
    (tmp_path / "best.toml").write_text("old")
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "old.png").write_text("old")
    (tmp_path / "mine.txt").write_text("not the set's")
    with OutputSet(tmp_path, ("best.toml", "trials.csv", "figures")) as s:
        s.write("trials.csv", "new")
        s.write("figures/new.png", "new")
        s.commit()
    assert listing(tmp_path) == ["figures", "figures/new.png", "mine.txt", "trials.csv"]


def test_stale_staging_and_temporaries_of_killed_runs_are_cleaned_by_the_next(tmp_path,
                                                                             capsys):
    s = scenario(tmp_path)
    out = tmp_path / "o"
    pid = dead_pid()
    stale = out / f".a-axis-staging.{pid}.abc123"
    stale.mkdir(parents=True)
    (stale / "timeseries.csv").write_text("t\n" * 1000)
    legacy = out / ".timeseries.csv.k2j4h5.tmp"          # an older version's temporary
    legacy.write_text("t\n")
    living = out / ".a-axis-staging.1.xyz789"            # pid 1 is alive: not touched
    living.mkdir()
    assert cli(capsys, "run", s, "--out", out)[0] == EXIT_OK
    assert listing(out) == [".a-axis-staging.1.xyz789", *RUN_SET]
    living.rmdir()


def test_clean_stale_keeps_other_files_and_live_processes_temporaries(tmp_path):
    mine = tmp_path / f".report.md.{os.getpid()}.abcdef.tmp"
    gone = tmp_path / f".report.md.{dead_pid()}.abcdef.tmp"
    other = tmp_path / ".notes.md.abcdef.tmp"
    for p in (mine, gone, other):
        p.write_text("x")
    assert clean_stale(tmp_path, ("report.md",)) == [gone]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([mine.name, other.name])


def test_an_interrupted_sweep_into_an_older_sweeps_folder_drops_its_summary(tmp_path, capsys,
                                                                           monkeypatch):
    import contextlib

    from twin.studies import sweep as sweep_mod
    sw = _sweep(tmp_path)
    out = tmp_path / "o"
    (out / "figures").mkdir(parents=True)
    (out / "figures" / "box_metrics.png").write_bytes(b"old")
    (out / "summary.md").write_text("# an older sweep")
    monkeypatch.setattr(sweep_mod, "dask_client", lambda *a: contextlib.nullcontext(None))

    def interrupted(client, tasks, on_result, started):
        raise KeyboardInterrupt
    monkeypatch.setattr(sweep_mod, "execute", interrupted)
    rc, _, err = cli(capsys, "sweep", sw, "--out", out, "--workers", "1")
    assert rc == EXIT_INTERRUPTED and "sweep interrupted: 0 of 3 rows" in one_line(err)
    assert listing(out) == ["results.csv", "sweep.json"]      # no summary of other rows


def test_a_file_size_limit_is_one_line_and_leaves_the_old_set(tmp_path):
    s = scenario(tmp_path, duration=4.0)
    out = tmp_path / "o"
    subprocess.run([sys.executable, "-m", "twin.cli", "run", str(s), "--out", str(out),
                    "--duration", "0.3"], env=env(), check=True, capture_output=True)
    before = {n: (out / n).read_bytes() for n in RUN_SET}
    limit = 64 * 1024                                         # timeseries.csv of 4 s: ~300 kB

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    p = subprocess.run([sys.executable, "-m", "twin.cli", "run", str(s), "--out", str(out)],
                       env=env(), capture_output=True, text=True, preexec_fn=small_files)
    assert p.returncode == EXIT_WRITE, p.stderr
    assert "cannot write (File too large)" in one_line(p.stderr)
    assert listing(out) == RUN_SET and {n: (out / n).read_bytes() for n in RUN_SET} == before


def test_stdout_on_a_full_device_is_one_line_and_exit_1(tmp_path):
    s = scenario(tmp_path)
    with open("/dev/full", "w") as full:
        p = subprocess.run([sys.executable, "-m", "twin.cli", "run", str(s), "--out",
                            str(tmp_path / "o")], env=env(), stdout=full,
                           stderr=subprocess.PIPE, text=True)
    assert p.returncode == EXIT_WRITE
    assert one_line(p.stderr) == "error: <stdout>: cannot write (No space left on device)"
    assert listing(tmp_path / "o") == RUN_SET


# -- 2. one stop policy -------------------------------------------------------------------------
def _signal_soon(sig):
    """A thread that sends ``sig`` to this process (handled in the main thread)."""
    return threading.Thread(target=lambda: os.kill(os.getpid(), sig), daemon=True)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_in_a_stopping_scope_a_signal_ends_a_long_wait_within_the_poll(sig):
    with stopping() as stop:
        t0 = time.monotonic()
        _signal_soon(sig).start()
        assert stop.wait(3600.0) is True
        assert time.monotonic() - t0 < 10 * POLL_S
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL     # restored


def test_a_second_signal_in_a_stopping_scope_is_an_interrupt():
    stop = Stop()
    stop.request(signal.SIGINT, None)
    with pytest.raises(KeyboardInterrupt):
        stop.request(signal.SIGINT, None)


def test_everywhere_else_sigterm_interrupts_as_sigint_does():
    with pytest.raises(KeyboardInterrupt), interrupting():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1.0)       # never reached in full: the handler raises at once


def test_renames_hold_a_signal_until_the_set_is_in_place():
    done = []
    with pytest.raises(KeyboardInterrupt), interrupting():
        with deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            done.append("renamed")
    assert done == ["renamed"]


def test_the_pacer_waits_a_far_deadline_only_until_a_stop():
    from twin.faces.realtime import Pacer
    pacer = Pacer(1e-9)
    pacer.start(0.0)
    flag = threading.Event()
    threading.Timer(0.05, flag.set).start()
    t0 = time.monotonic()
    pacer.wait(0.01, flag.is_set)                 # its deadline: 1e7 s away
    assert time.monotonic() - t0 < 0.05 + 3 * POLL_S


def test_ctrl_c_ends_a_run_paced_at_1e_9_within_a_fraction_of_a_second(tmp_path):
    s = scenario(tmp_path, duration=3.0)
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "twin.cli", "run", str(s), "--out",
                             str(out), "--realtime", "1e-9"], env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        banner = proc.stderr.readline()         # written once the run is under way
        assert "running at 1e-09" in banner, banner
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        stopped_in = time.monotonic() - t0
    finally:
        proc.kill()
    assert proc.returncode == EXIT_INTERRUPTED, err
    assert stopped_in < 2.0                      # interpreter exit included
    assert err.strip().splitlines()[-1].startswith("interrupted: stopped at t = ")
    assert listing(out) == RUN_SET
    assert '"status": "interrupted"' in (out / "metrics.json").read_text()


# -- 3. one set of checks -----------------------------------------------------------------------
def _identify_log(tmp_path, rows=None) -> pathlib.Path:
    p = tmp_path / "log.csv"
    rows = rows if rows is not None else [f"{k * 0.01:.2f},0.5,0.0" for k in range(50)]
    p.write_text("t,tau_m,theta\n" + "\n".join(rows) + "\n")
    return p


def _sweep(tmp_path) -> pathlib.Path:
    s = scenario(tmp_path)
    sw = tmp_path / "sw.toml"
    sw.write_text(f'name = "c"\nbase = "{s.name}"\nruns = 3\nseed = 1\n[vary]\n'
                  '"plant.mu" = {dist = "uniform", low = 0.08, high = 0.12}\n')
    return sw


def _tune(tmp_path, *argv):
    return ("tune", scenario(tmp_path), "--params", "k", "--trials", "2",
            "--out", tmp_path / "t", *argv)


@pytest.mark.parametrize("argv,where", [
    (lambda p: ("identify", _identify_log(p), "--out", ""), "--out: empty path"),
    (lambda p: _tune(p)[:-2] + ("--out", ""), "--out: empty path"),
    (lambda p: ("serve", scenario(p), "--out", ""), "--out: empty path"),
    (lambda p: _tune(p, "--seed", str(2**32)), "--seed: must be an integer >= 0 and <= "
                                                "4294967295, got 4294967296"),
    (lambda p: _tune(p, "--workers", "100000"), "--workers: must be an integer >= 1 and <= "),
    (lambda p: _tune(p, "--set", "sim.duration=inf"), "sim.duration: inf"),
    (lambda p: ("sweep", _sweep(p), "--workers", "100000", "--out", p / "w"),
     "--workers: must be an integer >= 1 and <= "),
    (lambda p: ("serve", scenario(p), "--endpoint", "opc.tcp://[::1:48412/"),
     "--endpoint: expected opc.tcp://HOST:PORT/PATH, got 'opc.tcp://[::1:48412/'"),
    (lambda p: ("run", scenario(p), "--serve", "0"), "--serve: port must be 1-65535, got 0"),
    (lambda p: ("run", scenario(p), "--connect", "rerun+http://127.0.0.1:9/proxy"),
     "--connect: no viewer or server at rerun+http://127.0.0.1:9/proxy"),
    (lambda p: ("run", scenario(p), "--out", scenario(p)), "(it exists and is not a directory)"),
], ids=["identify-out", "tune-out", "serve-out", "tune-seed", "tune-workers", "tune-inf",
        "sweep-file", "serve-ipv6", "run-serve-0", "run-connect-dead",
        "run-out-file"])
def test_bad_input_of_any_command_is_one_line_exit_2_and_nothing_written(tmp_path, capsys,
                                                                          argv, where):
    before = listing(tmp_path)
    args = argv(tmp_path)
    made = set(listing(tmp_path)) - set(before)         # the inputs the case wrote
    rc, _, err = cli(capsys, *args)
    assert rc == EXIT_BAD_INPUT and where in one_line(err) and err.startswith("error: ")
    assert set(listing(tmp_path)) - set(before) == made


def test_tune_refuses_a_resume_file_that_is_not_a_study(tmp_path, capsys):
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "study.db").write_bytes(os.urandom(4096))
    rc, _, err = cli(capsys, *_tune(tmp_path, "--resume"))
    assert rc == EXIT_BAD_INPUT and "is not an SQLite database" in one_line(err)


def test_a_binary_password_file_is_one_line(tmp_path, capsys):
    pw = tmp_path / "pw"
    pw.write_bytes(b"\x00\xff\xfe binary\n\x01")
    rc, _, err = cli(capsys, "serve", scenario(tmp_path), "--user", "u", "--password-file", pw)
    assert rc == EXIT_BAD_INPUT and "--password-file:" in one_line(err)
    assert "not UTF-8 text" in err


def test_a_password_file_of_one_line_is_read_without_its_line_end(tmp_path):
    pw = tmp_path / "pw"
    pw.write_text("s3cret\r\n")
    assert checks.password_file(pw, "--password-file", "x") == "s3cret"
    pw.write_text("two\nlines\n")
    with pytest.raises(ScenarioError, match="one line"):
        checks.password_file(pw, "--password-file", "x")


def test_identify_on_a_fifo_with_no_writer_is_refused_at_once(tmp_path, capsys):
    import twin.studies.identify  # noqa: F401  (its imports are not what is timed)
    fifo = tmp_path / "log.csv"
    os.mkfifo(fifo)
    got = []
    th = threading.Thread(target=lambda: got.append(
        main(["identify", str(fifo), "--out", str(tmp_path / "o")])), daemon=True)
    t0 = time.monotonic()
    th.start()
    th.join(30.0)                                 # a read of the FIFO would block forever
    assert not th.is_alive() and time.monotonic() - t0 < 5.0
    err = capsys.readouterr().err
    assert got == [EXIT_BAD_INPUT] and "is not a regular file" in one_line(err)
    assert not (tmp_path / "o").exists()


# -- 4. one line, never a traceback -------------------------------------------------------------
@pytest.mark.parametrize("rows,where", [
    (["0,0.5,0", "0.01,0.5,1e300"], "line 3: theta = 1e300 rad is beyond"),
    ([f"{k * 1e298:.3e},0.5,0" for k in range(50)], "rows: the log spans"),
    (["0,0.5,0", "0.01,0.5,1_0"], "line 3: theta = '1_0' is not a number"),
    (["0,0.5,0", "0.01,0.5,0,7"], "line 3: has 4 fields, the header 3"),
], ids=["theta-1e300", "t-times-1e300", "underscore", "extra-field"])
def test_identify_refuses_a_log_it_cannot_use_in_one_line(tmp_path, capsys, rows, where):
    rc, _, err = cli(capsys, "identify", _identify_log(tmp_path, rows), "--out", tmp_path / "o")
    assert rc == EXIT_BAD_INPUT and where in one_line(err)
    assert not (tmp_path / "o").exists()


def test_excite_for_a_load_the_motor_cannot_move_is_one_line(tmp_path, capsys):
    base = tmp_path / "heavy.toml"
    base.write_text('name = "heavy"\n[plant]\nload_mass = 2000.0\n')
    rc, _, err = cli(capsys, "excite", "--out", tmp_path / "e.toml", "--base", base)
    assert rc == EXIT_BAD_INPUT
    assert "--base: the experiment cannot be designed for this plant" in one_line(err)
    assert not (tmp_path / "e.toml").exists()


def test_a_diverging_run_says_so_in_one_line_without_numpy_warnings(tmp_path, capsys):
    s = scenario(tmp_path)
    rc, _, err = cli(capsys, "run", s, "--out", tmp_path / "o", "--set", "controller.k=1e300",
                     "--set", "controller.c=1e300", "--set", "plant.torque_limit=0")
    assert rc == 3 and one_line(err).startswith("diverged: ")
    with np.errstate(over="warn"):               # the command's silence was its own
        assert np.geterr()["over"] == "warn"


def test_a_study_that_cannot_be_written_is_one_line_exit_1(tmp_path, capsys, monkeypatch):
    """Under a full disk or ``ulimit -f`` SQLite fails inside optuna (SQLAlchemy's error)."""
    import contextlib

    sqlalchemy = pytest.importorskip("sqlalchemy")
    from twin.studies import tune as tune_mod

    def full(*a, **k):
        raise sqlalchemy.exc.OperationalError("INSERT", {}, Exception("database or disk is full"))
    monkeypatch.setattr(tune_mod, "sweep_api", lambda: (None, lambda *a: contextlib.nullcontext(
        None), None))
    monkeypatch.setattr(tune_mod, "open_study", full)
    rc, _, err = cli(capsys, *_tune(tmp_path))
    assert rc == EXIT_WRITE and "cannot write the study" in one_line(err)
    assert "database or disk is full" in err
