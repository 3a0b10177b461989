"""Sweeps: worker-count independence, interrupt and resume, bad sweep files, failing runs,
draws that depend only on (seed, i). Tiny sweeps (0.3-0.5 s runs); no timing is asserted."""

from __future__ import annotations

import csv
import io
import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from twin import cli
from twin.core.scenario import read_toml, to_toml
from twin.studies.sweep_dask import Progress
from twin.studies.sweep_file import load_sweep

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper"
TIMING = {"wall_time_s", "real_time_factor"}
A_AXIS = Path(sys.executable).with_name("a-axis")


def base_file(tmp: Path, duration=0.3, dt_physics=None) -> Path:
    raw = read_toml(PAPER / "sine_tsmc_sat.toml")
    raw["sim"]["duration"] = duration
    if dt_physics:
        raw["sim"]["dt_physics"] = dt_physics
    raw["metrics"] = {"settle_time": 0.1}
    p = tmp / "base.toml"
    p.write_text(to_toml(raw), encoding="utf-8")
    return p


def sweep_file(tmp: Path, body: str, name="t", header=None) -> Path:
    p = tmp / f"{name}.toml"
    p.write_text((header if header is not None else f'name = "{name}"\nbase = "base.toml"\n')
                 + body, encoding="utf-8")
    return p


def rows(path: Path, drop_timing=True) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        out = list(csv.DictReader(f))
    if drop_timing:
        out = [{k: v for k, v in r.items() if k not in TIMING} for r in out]
    return out


def sweep(path, out, *extra, figures=False) -> int:
    """``a-axis sweep`` in this process; without the summary's figures (--no-figures, ~1 s
    of drawing each) unless ``figures``: the tests that look at them ask for them."""
    return cli.main(["sweep", str(path), "--out", str(out), *extra,
                     *(() if figures else ("--no-figures",))])


def test_two_workers_give_the_same_rows_as_one(tmp_path, dask_scheduler):
    base_file(tmp_path)
    f = sweep_file(tmp_path, 'runs = 4\nseed = 3\n[vary]\n'
                   '"controller.kind" = ["pid", "tsmc_sat", "fsmc"]\n'
                   '"plant.mu" = {dist = "uniform", low = 0.10, high = 0.20}\n'
                   '"plant.load_mass" = [15.0, 25.0]\n')
    # one worker of one thread: the session's cluster (conftest); two: a LocalCluster of
    # this sweep's own (--workers, the path that starts and closes one)
    assert sweep(f, tmp_path / "w1", "--scheduler", dask_scheduler) == 0
    assert sweep(f, tmp_path / "w2", "--workers", "2", figures=True) == 0
    r1, r2 = rows(tmp_path / "w1" / "results.csv"), rows(tmp_path / "w2" / "results.csv")
    assert r1 == r2
    assert [int(r["run"]) for r in r1] == list(range(24))
    assert list(r1[0])[:6] == ["run", "controller.kind", "plant.mu", "plant.load_mass",
                               "status", "error"]
    # the base's tsmc_sat parameters were dropped for pid (else pid would be bad input)
    assert {r["status"] for r in r1} == {"ok"}
    assert {r["controller.kind"] for r in r1} == {"pid", "tsmc_sat", "fsmc"}
    summary = (tmp_path / "w2" / "summary.md").read_text()
    for kind in ("pid", "tsmc_sat", "fsmc"):
        assert f"## {kind}" in summary
    assert "| max_abs_error | rad |" in summary
    assert (tmp_path / "w2" / "figures" / "box_metrics.png").stat().st_size > 0
    assert (tmp_path / "w2" / "figures" / "scatter_plant_mu.png").stat().st_size > 0
    assert "![Distribution of each metric per controller](figures/box_metrics.png)" in summary
    # --no-figures (w1): the same summary but for its figures, and no figures/ folder
    plain = (tmp_path / "w1" / "summary.md").read_text()
    assert not (tmp_path / "w1" / "figures").exists() and "figures/" not in plain
    assert "Not drawn (`--no-figures`)." in plain
    def tables(text):             # from the parameters to the figures (no timing in them)
        return text.split("## Controller parameters")[1].split("## Figures")[0]
    assert tables(plain) == tables(summary)


def test_interrupted_sweep_resumes_to_the_uninterrupted_result(tmp_path, dask_scheduler):
    base_file(tmp_path, duration=0.5, dt_physics=0.001)
    f = sweep_file(tmp_path, 'runs = 40\nseed = 5\n[vary]\n'
                   '"controller.kind" = ["tsmc_sat", "fsmc"]\n'
                   '"plant.J_s" = {dist = "uniform", low = 5.28, high = 7.92}\n')
    total = 80
    out = tmp_path / "killed"
    csv_path = out / "results.csv"
    proc = subprocess.Popen([str(A_AXIS), "sweep", str(f), "--workers", "1", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if csv_path.exists() and csv_path.read_bytes().count(b"\n") >= 1 + 3:
                break
            time.sleep(0.01)   # polling another process, not waiting on the simulation
    finally:
        os.killpg(proc.pid, signal.SIGKILL)   # the sweep and its worker processes
        proc.wait()
    text = csv_path.read_text()
    assert text.endswith("\n")                  # no half row
    done = rows(csv_path)
    assert 3 <= len(done) < total, "the sweep was not interrupted mid-way"
    assert all(None not in r.values() and None not in r for r in done)

    # resumed and whole on the session's cluster (conftest): worker counts are the test above's
    assert sweep(f, out, "--scheduler", dask_scheduler, "--resume") == 0
    resumed = rows(csv_path)
    assert sweep(f, tmp_path / "whole", "--scheduler", dask_scheduler) == 0
    assert resumed == rows(tmp_path / "whole" / "results.csv")
    assert len(resumed) == total

    # a changed sweep file is refused on --resume, before anything runs
    f.write_text(f.read_text().replace("seed = 5", "seed = 6"))
    assert sweep(f, out, "--resume") == 2


BAD = [
    ('[vary]\n"plant.muu" = [0.1]\n', 'vary."plant.muu"', "unknown key"),
    ('[vary]\n"plnt.mu" = [0.1]\n', 'vary."plnt.mu"', "unknown section"),
    ('[vary]\n"plant.mu" = []\n', 'vary."plant.mu"', "empty list"),
    ('[vary]\n"plant.mu" = {dist = "uniform", low = 0.2, high = 0.1}\n', 'vary."plant.mu"',
     "low > high"),
    ('[vary]\n"plant.mu" = {dist = "normal", mean = 0.1, std = -0.1}\n', 'vary."plant.mu".std',
     ">= 0"),
    ('[vary]\n"plant.mu" = {dist = "beta", low = 0.1, high = 0.2}\n', 'vary."plant.mu".dist',
     "unknown distribution"),
    ('runs = 0\n[vary]\n"plant.mu" = [0.1]\n', "runs", ">= 1"),
    ('runz = 3\n[vary]\n"plant.mu" = [0.1]\n', "runz", "unknown key"),
    ('[vary]\n"controller.kind" = ["pid"]\n"controller.kpp" = [1.0]\n',
     'vary."controller.kpp"', "kpp"),
    ('[vary]\n"controller.kind" = ["pid"]\n[controller_params.tsmc_sat]\nc = 1.0\n',
     "controller_params.tsmc_sat", "runs no"),
]


@pytest.mark.parametrize("body,where,why", BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_bad_sweep_file_exits_2_naming_the_problem(tmp_path, capsys, body, where, why):
    base_file(tmp_path)
    f = sweep_file(tmp_path, body)
    assert sweep(f, tmp_path / "out") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"error: {f}: {where}: "), err[0]
    assert why in err[0]
    assert not (tmp_path / "out").exists()


def test_missing_base_file_exits_2(tmp_path, capsys):
    f = sweep_file(tmp_path, '[vary]\n"plant.mu" = [0.1]\n',
                   header='name = "t"\nbase = "no_such.toml"\n')
    assert sweep(f, tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {f}: base: ") and "no such file" in err


def _normal_draw(seed, i, key, mean, std):
    return np.random.default_rng([seed, i, zlib.crc32(key.encode())]).normal(mean, std)


def test_a_failing_run_is_a_row_with_its_error_and_the_sweep_goes_on(tmp_path, dask_scheduler):
    # plant.mu ~ normal(0.02, 0.05): some draws are negative, an invalid friction coefficient.
    # Pick a seed whose draw 0 is valid (draw 0 is checked as bad input) and some later is not.
    seed = next(s for s in range(100)
                if _normal_draw(s, 0, "plant.mu", 0.02, 0.05) >= 0
                and any(_normal_draw(s, i, "plant.mu", 0.02, 0.05) < 0 for i in range(1, 6)))
    base_file(tmp_path)
    f = sweep_file(tmp_path, f'runs = 6\nseed = {seed}\n[vary]\n'
                   '"plant.mu" = {dist = "normal", mean = 0.02, std = 0.05}\n')
    assert sweep(f, tmp_path / "out", "--scheduler", dask_scheduler) == 0
    got = rows(tmp_path / "out" / "results.csv")
    assert len(got) == 6
    for i, r in enumerate(got):
        mu = _normal_draw(seed, i, "plant.mu", 0.02, 0.05)
        assert float(r["plant.mu"]) == mu
        if mu < 0:
            assert r["status"] == "error" and "plant.mu" in r["error"]
            assert r["max_abs_error"] == ""
        else:
            assert r["status"] == "ok" and r["error"] == "" and float(r["max_abs_error"]) >= 0
    assert "failures" in (tmp_path / "out" / "summary.md").read_text()


def test_draws_depend_only_on_seed_and_index(tmp_path):
    base_file(tmp_path)
    body = ('runs = 10\n[vary]\n"controller.kind" = ["tsmc_sat", "fsmc"]\n'
            '"plant.mu" = {dist = "uniform", low = 0.10, high = 0.20}\n'
            '"plant.load_mass" = {dist = "normal", mean = 20.0, std = 2.0}\n')
    sw = load_sweep(sweep_file(tmp_path, "seed = 4\n" + body))
    later_first = [sw.draws(i) for i in (9, 3, 0)]
    assert later_first == [sw.draws(i) for i in (9, 3, 0)]
    for i in (0, 3, 9):
        rng = np.random.default_rng([4, i, zlib.crc32(b"plant.mu")])
        assert sw.draws(i)["plant.mu"] == rng.uniform(0.10, 0.20)
        assert sw.draws(i)["plant.load_mass"] == _normal_draw(4, i, "plant.load_mass", 20.0, 2.0)
    # run r is grid point r // runs with draw r % runs: every controller sees the same plants
    assert sw.values(3)["plant.mu"] == sw.values(13)["plant.mu"] == sw.draws(3)["plant.mu"]
    assert (sw.values(3)["controller.kind"], sw.values(13)["controller.kind"]) == \
        ("tsmc_sat", "fsmc")
    # another seed, other draws; another key added, the same draws for the others
    other = load_sweep(sweep_file(tmp_path, "seed = 5\n" + body, name="u"))
    assert other.draws(3)["plant.mu"] != sw.draws(3)["plant.mu"]
    more = load_sweep(sweep_file(tmp_path, "seed = 4\n" + body +
                                 '"plant.J_s" = {dist = "uniform", low = 6.0, high = 7.0}\n',
                                 name="v"))
    assert more.draws(3)["plant.mu"] == sw.draws(3)["plant.mu"]


def test_progress_without_a_tty_prints_a_line_every_tenth():
    buf = io.StringIO()
    p = Progress(40, stream=buf)
    for k in range(40):
        p.update(failed=(k == 5))
    lines = buf.getvalue().splitlines()
    assert len(lines) == 10
    assert lines[-1].startswith("sweep: 40/40 runs (100 %), 1 failed")
    assert "\r" not in buf.getvalue()


def test_robustness_sweep_file_is_valid():
    sw = load_sweep(ROOT / "scenarios" / "sweeps" / "robustness.toml")
    assert sw.n_runs == 500
    assert sw.grid["controller.kind"] == ("pid", "tsmc_sign", "tsmc_sat", "fsmc", "fsmc_worm_layer")
    assert sw.random["plant.J_s"].a == pytest.approx(0.8 * 6.60)
    assert sw.random["plant.J_s"].b == pytest.approx(1.2 * 6.60)
    load_sweep(ROOT / "scenarios" / "sweeps" / "example_small.toml")


def test_grid_points_are_the_cartesian_product_in_file_order(tmp_path):
    import itertools
    base_file(tmp_path)
    grid = {"controller.kind": ["tsmc_sat", "fsmc"], "plant.mu": [0.1, 0.15, 0.2],
            "plant.load_mass": [10.0, 20.0, 25.0, 30.0]}
    body = "runs = 2\n[vary]\n" + "".join(f'"{k}" = {v!r}\n'.replace("'", '"')
                                          for k, v in grid.items())
    sw = load_sweep(sweep_file(tmp_path, body))
    product = list(itertools.product(*grid.values()))   # the first key varying slowest
    assert sw.n_points == len(product) == 24 and sw.n_runs == 48
    for p, combo in enumerate(product):
        assert sw.point(p) == dict(zip(grid, combo))
        assert sw.values(2 * p + 1) == dict(zip(grid, combo))
    with pytest.raises(IndexError):
        sw.values(48)
