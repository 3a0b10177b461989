"""Sweeps that fail for reasons that are not a run's result: a full disk, a lost scheduler, a
bad --scheduler, a results.csv that --resume cannot trust, a sweep too large to hold in
memory; and runs whose values break the model, which are rows. Each asserts the exit status,
the one error line and what is on disk. Short runs (0.3 s), 1-2 workers, loopback only; the
sweeps whose property is not the cluster run on the session's one (conftest's dask_scheduler)."""

from __future__ import annotations

import csv
import errno
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from twin import cli
from twin.studies import sweep_results
from twin.errors import ScenarioError
from twin.studies.sweep_dask import execute, run_one
from twin.studies.sweep_file import Sweep, load_sweep
from twin.studies.sweep_results import cell

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_sweep import A_AXIS, base_file, rows, sweep, sweep_file  # noqa: E402

N = 12
BODY = (f'runs = {N // 2}\nseed = 2\n[vary]\n"controller.kind" = ["tsmc_sat", "fsmc"]\n'
        '"plant.mu" = {dist = "uniform", low = 0.10, high = 0.20}\n')


def error_lines(err: str) -> list[str]:
    """stderr without the progress lines: what a user reads as the sweep's message."""
    return [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("sweep: ")]


def temporaries(d: Path) -> list[Path]:
    return [p for p in d.rglob(".*.tmp")] + [p for p in d.rglob(".a-axis-staging.*")]


@pytest.fixture(scope="module")
def whole(tmp_path_factory, dask_scheduler):
    """The small sweep run uninterrupted once: the rows every recovery must end with."""
    tmp = tmp_path_factory.mktemp("whole")
    base_file(tmp)
    f = sweep_file(tmp, BODY)
    assert sweep(f, tmp / "out", "--scheduler", dask_scheduler) == 0
    return f, tmp / "out"


def small(tmp: Path) -> Path:
    base_file(tmp)
    return sweep_file(tmp, BODY)


# -- full disk ----------------------------------------------------------------------------------
def test_a_full_disk_mid_row_stops_at_a_complete_line_and_resume_finishes(
        tmp_path, capsys, monkeypatch, whole, dask_scheduler):
    f = small(tmp_path)
    out = tmp_path / "out"
    real = os.write
    calls = []

    def filling(fd, data):   # the 5th row: half of it reaches the disk, then the disk is full
        calls.append(1)
        if len(calls) < 5:
            return real(fd, data)
        real(fd, bytes(data[:len(data) // 2]))
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(sweep_results, "write_fd", filling)
    assert sweep(f, out, "--scheduler", dask_scheduler) == 1
    err = error_lines(capsys.readouterr().err)
    assert len(err) == 1, err
    assert err[0].startswith(f"error: {out / 'results.csv'}: cannot write (No space left on device)")
    assert "--resume" in err[0]
    text = (out / "results.csv").read_text()
    assert text.endswith("\n")
    assert len(text.splitlines()) == 1 + 4          # header and the 4 rows written whole
    assert not temporaries(out)
    assert not (out / "summary.md").exists()

    monkeypatch.setattr(sweep_results, "write_fd", real)
    assert sweep(f, out, "--scheduler", dask_scheduler, "--resume") == 0
    assert rows(out / "results.csv") == rows(whole[1] / "results.csv")


def test_a_full_disk_when_the_summary_is_written_is_exit_1_and_resume_writes_it(
        tmp_path, capsys, monkeypatch, whole, dask_scheduler):
    from twin.outputs.output_set import OutputSet
    f = small(tmp_path)
    out = tmp_path / "out"
    real = OutputSet.write

    def full(self, name, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(OutputSet, "write", full)
    assert sweep(f, out, "--scheduler", dask_scheduler) == 1
    err = error_lines(capsys.readouterr().err)
    assert len(err) == 1 and "cannot write (No space left on device)" in err[0], err
    assert not (out / "summary.md").exists() and not temporaries(out)
    assert rows(out / "results.csv") == rows(whole[1] / "results.csv")   # every run has its row

    monkeypatch.setattr(OutputSet, "write", real)
    assert sweep(f, out, "--resume") == 0                                # nothing left to run
    assert "## fsmc" in (out / "summary.md").read_text()


def test_a_file_size_limit_is_a_clean_exit_1_and_resume_finishes(tmp_path, whole,
                                                                  dask_scheduler):
    # the real thing, in a subprocess: RLIMIT_FSIZE makes write() fail with EFBIG (Python
    # ignores SIGXFSZ) once results.csv reaches half its full size, part of a row written first
    f = small(tmp_path)
    out = tmp_path / "out"
    size = (whole[1] / "results.csv").stat().st_size // 2

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))

    p = subprocess.run([str(A_AXIS), "sweep", str(f), "--scheduler", dask_scheduler, "--out",
                        str(out)], capture_output=True, text=True, preexec_fn=limit, timeout=120)
    assert p.returncode == 1, p.stderr
    err = error_lines(p.stderr)
    assert len(err) == 1, err
    assert err[0].startswith(f"error: {out / 'results.csv'}: cannot write (File too large)")
    data = (out / "results.csv").read_bytes()
    assert data.endswith(b"\n") and len(data) <= size
    assert 1 < data.count(b"\n") < 1 + N
    assert not temporaries(out)
    assert sweep(f, out, "--scheduler", dask_scheduler, "--resume") == 0
    assert rows(out / "results.csv") == rows(whole[1] / "results.csv")


# -- the cluster --------------------------------------------------------------------------------
def _wait_for(cond, what, timeout=60):
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)   # polling other processes, not waiting on a simulation


def _row_count(path: Path) -> int:
    return path.read_bytes().count(b"\n") - 1 if path.exists() else 0


def test_losing_the_scheduler_stops_the_sweep_and_resume_reruns_the_rest(tmp_path,
                                                                         dask_scheduler):
    base_file(tmp_path)
    total = 300
    f = sweep_file(tmp_path, f'runs = {total}\n[vary]\n'
                   '"plant.mu" = {dist = "uniform", low = 0.10, high = 0.20}\n')
    out, sched_file = tmp_path / "out", tmp_path / "scheduler.json"
    py = sys.executable
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    scheduler = subprocess.Popen([py, "-m", "distributed.cli.dask_scheduler", "--host",
                                  "127.0.0.1", "--port", "0", "--no-dashboard",
                                  "--scheduler-file", str(sched_file)], **quiet)
    worker = None
    try:
        _wait_for(lambda: sched_file.exists() and sched_file.stat().st_size, "the scheduler")
        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen([py, "-m", "distributed.cli.dask_worker", address,
                                   "--nworkers", "1", "--nthreads", "1", "--no-dashboard"],
                                  **quiet)
        sw = subprocess.Popen([str(A_AXIS), "sweep", str(f), "--scheduler", address,
                               "--out", str(out)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
        _wait_for(lambda: _row_count(out / "results.csv") >= 5, "the first rows")
        scheduler.kill()
        _, err = sw.communicate(timeout=60)
    finally:
        for p in (scheduler, worker):
            if p is not None:
                p.kill()
                p.wait()
    assert sw.returncode == 1, err
    lines = error_lines(err)
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"error: {f}: sweep stopped, the cluster failed")
    assert "--resume" in lines[0]
    text = (out / "results.csv").read_text()
    assert text.endswith("\n")
    kept = rows(out / "results.csv")
    assert 5 <= len(kept) < total
    assert {r["status"] for r in kept} == {"ok"}      # no row for a run the cluster lost

    assert sweep(f, out, "--scheduler", dask_scheduler, "--resume") == 0   # another cluster
    done = rows(out / "results.csv")
    assert [int(r["run"]) for r in done] == list(range(total))
    assert {r["status"] for r in done} == {"ok"}
    assert all(r in done for r in kept)                # the rows kept are kept as they were


def test_a_worker_killed_beyond_dasks_retries_stops_the_sweep_and_resume_reruns_it(tmp_path):
    import psutil
    base_file(tmp_path)
    total = 3000
    f = sweep_file(tmp_path, f'runs = {total}\n[vary]\n'
                   '"plant.mu" = {dist = "uniform", low = 0.10, high = 0.20}\n')
    out = tmp_path / "out"
    env = dict(os.environ, DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES="0")   # no retry
    sw = subprocess.Popen([str(A_AXIS), "sweep", str(f), "--workers", "1", "--out", str(out)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        _wait_for(lambda: _row_count(out / "results.csv") >= 5, "the first rows")
        workers = [c for c in psutil.Process(sw.pid).children(recursive=True)
                   if "spawn_main" in " ".join(c.cmdline())]
        assert len(workers) == 1
        workers[0].kill()
        _, err = sw.communicate(timeout=60)
    finally:
        sw.kill()
        sw.wait()
    assert sw.returncode == 1, err
    lines = error_lines(err)
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"error: {f}: sweep stopped, the cluster failed (run ")
    assert "KilledWorker" in lines[0]
    kept = rows(out / "results.csv")
    assert 5 <= len(kept) < total and {r["status"] for r in kept} == {"ok"}
    assert (out / "results.csv").read_bytes().endswith(b"\n")


@pytest.mark.parametrize("address", ["notaurl", "inproc://x", "http://localhost:8786",
                                     "tcp://localhost:port", "tcp://", ""])
def test_a_scheduler_that_is_not_an_address_is_bad_input(tmp_path, capsys, address):
    f = small(tmp_path)
    assert sweep(f, tmp_path / "out", "--scheduler", address) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"error: {f}: --scheduler: "), err[0]
    assert not (tmp_path / "out").exists()


def test_an_empty_out_is_bad_input(tmp_path, capsys):
    f = small(tmp_path)
    assert cli.main(["sweep", str(f), "--out", ""]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {f}: --out: ")


# -- --resume on a file it cannot trust ---------------------------------------------------------
def _replace_line(n: int, new: bytes):
    def edit(data: bytes) -> bytes:
        lines = data.split(b"\n")
        lines[n - 1] = new if not callable(new) else new(lines[n - 1])
        return b"\n".join(lines)
    return edit


def _other_run(run: int):
    return lambda line: str(run).encode() + line[line.index(b","):]


CORRUPT = {
    "a non-UTF-8 byte": (3, lambda line: line[:10] + b"\xff" + line[10:], "not UTF-8"),
    "an unterminated quote": (4, lambda line: line.replace(b",", b',"', 1), "not a CSV row"),
    "a run the sweep does not have": (5, _other_run(N + 7), f"runs 0 to {N - 1}"),
    "a run that is not a number": (5, _other_run("x1"), "not a run number"),
    "a second row for a run": (6, _other_run(0), "a second row for run 0"),
    "values that are not the run's": (2, lambda line: line.replace(b"tsmc_sat", b"fsmc", 1),
                                      "this sweep's run 0 has tsmc_sat"),
    "a missing field": (7, lambda line: line[:line.rindex(b",")], "fields, expected"),
    "an unknown status": (8, lambda line: line.replace(b",ok,", b",fine,", 1), "status 'fine'"),
    "a blank line": (9, lambda line: b"", "0 fields"),
}


@pytest.mark.parametrize("what", list(CORRUPT))
def test_resume_refuses_a_line_that_is_not_a_row_of_this_sweep(tmp_path, capsys, whole, what):
    f, src = whole
    out = tmp_path / "out"
    shutil.copytree(src, out)
    n, edit, why = CORRUPT[what]
    csv_path = out / "results.csv"
    csv_path.write_bytes(_replace_line(n, edit)(csv_path.read_bytes()))
    before = csv_path.read_bytes()
    summary = (out / "summary.md").read_bytes()
    assert sweep(f, out, "--resume") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"error: {csv_path}: line {n}: "), err[0]
    assert why in err[0], err[0]
    assert csv_path.read_bytes() == before and (out / "summary.md").read_bytes() == summary


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_resume_takes_a_damaged_line_only_if_it_is_still_a_row_of_this_run(tmp_path, whole, data):
    # any one byte of a data line replaced by any byte: --resume's check either refuses that
    # line by number, or the line still names the run, values and status the sweep has there
    f, src = whole
    lines = (src / "results.csv").read_bytes().split(b"\n")[:-1]
    n = data.draw(st.integers(2, len(lines)), label="line")
    old = lines[n - 1]
    at = data.draw(st.integers(0, len(old) - 1), label="byte")
    new = data.draw(st.integers(0, 255).filter(lambda b: b != old[at]), label="value")
    lines[n - 1] = old[:at] + bytes([new]) + old[at + 1:]
    path = tmp_path / "results.csv"
    path.write_bytes(b"\n".join(lines) + b"\n")
    sw = load_sweep(f)
    results = sweep_results.ResultsFile(sw, path)
    try:
        results.load()
    except ScenarioError as e:
        if n == 1:
            assert e.where == "--resume" and "columns" in e.why
        else:
            assert e.file == str(path) and e.where.startswith("line ")
            assert e.where in (f"line {n}", f"line {n + 1}"), e.where   # a newline byte splits it
        return
    assert n > 1 and len(results.done) == N
    row = next(csv.reader([lines[n - 1].decode("utf-8")]))
    r = int(row[0])
    assert row[1:1 + len(sw.keys)] == [cell(v) for v in sw.values(r).values()]
    assert row[1 + len(sw.keys)] in sweep_results.STATUSES


def test_resume_reruns_the_cluster_failure_rows_of_earlier_versions(tmp_path, capsys, whole,
                                                                    dask_scheduler):
    f, src = whole
    out = tmp_path / "out"
    shutil.copytree(src, out)
    csv_path = out / "results.csv"
    lines = csv_path.read_text().splitlines(keepends=True)
    sw = load_sweep(f)
    for r, msg in ((3, "FutureCancelledError: a-axis-run-3 cancelled for reason: "
                       "scheduler-connection-lost."), (8, "KilledWorker: Attempted to run task")):
        lines[1 + r] = sweep_results.line(sweep_results.make_row(
            sw, r, sw.values(r), {"status": "error", "error": msg}))
    csv_path.write_text("".join(lines))
    assert sweep(f, out, "--scheduler", dask_scheduler, "--resume") == 0
    err = capsys.readouterr().err
    assert "note: 2 rows of" in err and "run again" in err
    assert rows(csv_path) == rows(src / "results.csv")


def test_resume_reruns_a_last_line_cut_mid_row(tmp_path, whole, dask_scheduler):
    f, src = whole
    out = tmp_path / "out"
    shutil.copytree(src, out)
    csv_path = out / "results.csv"
    data = csv_path.read_bytes()
    last = data.rstrip(b"\n").rfind(b"\n") + 1
    csv_path.write_bytes(data[:last + (len(data) - last) // 2])    # half the last row
    assert sweep(f, out, "--scheduler", dask_scheduler, "--resume") == 0
    assert rows(csv_path) == rows(src / "results.csv")


# -- a sweep too large to hold ------------------------------------------------------------------
def test_a_sweep_of_10_8_runs_starts_at_once_in_bounded_memory(tmp_path):
    base_file(tmp_path)
    f = sweep_file(tmp_path, 'runs = 100000000\n[vary]\n"controller.kind" = ["tsmc_sat", "fsmc"]\n'
                   '"plant.mu" = {dist = "uniform", low = 0.10, high = 0.20}\n')
    out = tmp_path / "out"
    p = subprocess.Popen([str(A_AXIS), "sweep", str(f), "--workers", "1", "--out", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    try:
        _wait_for(lambda: _row_count(out / "results.csv") >= 20, "the first rows", timeout=90)
        status = Path(f"/proc/{p.pid}/status").read_text()
        rss_kb = int(next(ln for ln in status.splitlines() if ln.startswith("VmRSS:")).split()[1])
    finally:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
    # one int per run would be 1.6 GB; the sweep's own process holds the twin and a client
    assert rss_kb < 600_000, f"{rss_kb} kB"
    got = rows(out / "results.csv")
    sw = load_sweep(f)
    for r in got:
        assert r["plant.mu"] == cell(sw.values(int(r["run"]))["plant.mu"])


def test_execute_takes_tasks_from_a_lazy_iterable_only_as_it_submits():
    from distributed import Client, LocalCluster
    pulled = []

    def tasks():
        for r in range(10**9):
            pulled.append(r)
            yield r, {}            # not a scenario: run_one makes it an error, at once

    class Enough(Exception):
        pass

    got = []

    def on_result(r, met):
        got.append((r, met["status"]))
        if len(got) == 30:
            raise Enough

    with LocalCluster(n_workers=1, processes=False, threads_per_worker=1,
                      dashboard_address=None,
                      scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster, Client(cluster) as client:
        with pytest.raises(Enough):
            execute(client, tasks(), on_result, in_flight=5)
    assert {s for _, s in got} == {"error"}
    assert len(pulled) <= 30 + 5


# -- runs whose values break the model: rows ----------------------------------------------------
def test_an_exception_while_preparing_a_run_is_that_runs_error_row(tmp_path, monkeypatch,
                                                                   dask_scheduler):
    f = small(tmp_path)
    real = Sweep.scenario_raw

    def breaking(self, values):
        if values["plant.mu"] == self.draws(2)["plant.mu"] and values["controller.kind"] == "fsmc":
            raise ZeroDivisionError("float division by zero")
        return real(self, values)

    sw = load_sweep(f)
    monkeypatch.setattr(Sweep, "scenario_raw", breaking)
    assert sweep(f, tmp_path / "out", "--scheduler", dask_scheduler) == 0
    got = {int(r["run"]): r for r in rows(tmp_path / "out" / "results.csv")}
    assert len(got) == N
    bad = N // 2 + 2                      # fsmc, draw 2
    assert sw.values(bad)["controller.kind"] == "fsmc"
    assert got[bad]["status"] == "error"
    assert got[bad]["error"] == "ZeroDivisionError: float division by zero"
    assert got[bad]["max_abs_error"] == ""
    assert all(r["status"] == "ok" for k, r in got.items() if k != bad)


def test_run_one_never_raises_on_plant_values_that_break_the_model(tmp_path):
    from twin.core.scenario import read_toml
    raw = read_toml(base_file(tmp_path))
    raw.setdefault("plant", {})
    for mu in (10.740735804101815, 15.0, 1e300):       # a zero denominator, negative inertia
        raw["plant"]["mu"] = mu
        met = run_one(raw)
        assert met["status"] == "error", (mu, met)
        assert met["error"] and "max_abs_error" not in met
    raw["plant"]["mu"] = 0.15
    raw["plant"]["i_b"] = 1e200                         # overflows the reflected inertia
    met = run_one(raw)
    assert met["status"] in ("error", "diverged") and met["error"]


def _uniform(seed, i, key, lo, hi):
    return np.random.default_rng([seed, i, zlib.crc32(key.encode())]).uniform(lo, hi)


def test_draws_that_break_the_model_are_error_rows_and_the_sweep_goes_on(tmp_path,
                                                                         dask_scheduler):
    # mu ~ U(0.1, 30): above about 10.7 the back-driven mesh has no positive inertia (eq. 1);
    # a seed whose draw 0 is well below and some draws well above, none near the edge
    lo, hi, n = 0.1, 30.0, 6
    seed = next(s for s in range(1000)
                if _uniform(s, 0, "plant.mu", lo, hi) < 5
                and all(not 9 < _uniform(s, i, "plant.mu", lo, hi) < 12 for i in range(n))
                and any(_uniform(s, i, "plant.mu", lo, hi) > 12 for i in range(n)))
    base_file(tmp_path)
    f = sweep_file(tmp_path, f'runs = {n}\nseed = {seed}\n[vary]\n'
                   f'"plant.mu" = {{dist = "uniform", low = {lo}, high = {hi}}}\n')
    assert sweep(f, tmp_path / "out", "--scheduler", dask_scheduler) == 0
    got = rows(tmp_path / "out" / "results.csv")
    assert len(got) == n
    for i, r in enumerate(got):
        mu = _uniform(seed, i, "plant.mu", lo, hi)
        assert float(r["plant.mu"]) == mu
        if mu > 12:
            assert r["status"] == "error" and "plant" in r["error"], r
            assert r["max_abs_error"] == ""
        else:
            assert r["status"] == "ok", r
    k = sum(_uniform(seed, i, "plant.mu", lo, hi) > 12 for i in range(n))
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert f"{n} runs, {k} failures ({k} errors)" in summary


def test_a_grid_point_whose_plant_breaks_the_model_is_an_error_row(tmp_path, dask_scheduler):
    # the file's values are checked (from_dict) but only each distinct controller is built at
    # load: a plant that cannot be built is that run's error row, like any draw
    base_file(tmp_path)
    f = sweep_file(tmp_path, '[vary]\n"plant.mu" = [0.15, 10.740735804101815]\n')
    assert sweep(f, tmp_path / "out", "--scheduler", dask_scheduler) == 0
    ok, bad = rows(tmp_path / "out" / "results.csv")
    assert ok["status"] == "ok" and ok["plant.mu"] == "0.15"
    assert bad["status"] == "error" and bad["error"] and bad["max_abs_error"] == ""
