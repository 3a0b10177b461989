"""The twin as a user installs it: a wheel built from this tree carries the MJCF and the
scenarios, and runs from any directory with the source tree off the path (``a-axis
reproduce`` too: the suite's one run of it, its outputs checked in full); ``a-axis scenarios``
lists and copies the shipped files.

The wheel test builds with ``--no-build-isolation`` (the build backend, setuptools, comes with
the ``test`` extra), so it needs no network.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from twin.cli import main

ROOT = Path(__file__).resolve().parent.parent
# what the tree ships as data: every file of the model folder, every scenario file
SHIPPED = sorted([p for p in (ROOT / "models" / "a_axis").iterdir() if p.is_file()]
                 + list((ROOT / "scenarios").glob("*/*.toml")))
# the files a build reads (a clean clone without tests/, docs/, .git)
BUILD_INPUTS = ("pyproject.toml", "README.md", "twin", "controllers", "models", "scenarios")

SCENARIO = """\
name = "outside"
description = "written in an empty directory, run by the installed twin"
[sim]
duration = 1.0
[reference]
kind = "sine"
amplitude = 0.5
omega = 3.141592653589793
[controller]
kind = "tsmc_sat"
[expect]
status = "ok"
"""


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(target dir, environment) of the wheel built from a copy of this tree and installed
    with ``pip install --target``; the environment's PYTHONPATH is that target only."""
    base = tmp_path_factory.mktemp("pkg")
    src = base / "src"
    for name in BUILD_INPUTS:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=shutil.ignore_patterns(
                "__pycache__", "*.egg-info", "build"))
        else:
            src.mkdir(exist_ok=True)
            shutil.copy2(p, src / name)
    wheels, target = base / "wheels", base / "site"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    built = subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "--no-index",
                                  "-w", str(wheels), str(src)],
                           capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
    assert "warning" not in built.stderr.lower(), built.stderr[-3000:]   # e.g. license metadata
    (wheel,) = wheels.glob("a_axis_twin-*.whl")
    inst = subprocess.run(pip + ["install", "--no-deps", "--no-index", "--target", str(target),
                                 str(wheel)], capture_output=True, text=True, timeout=600)
    assert inst.returncode == 0, inst.stdout[-3000:] + inst.stderr[-3000:]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(target), MPLBACKEND="Agg")
    return wheel, target, env


def _run(cmd, cwd, env):
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def test_wheel_carries_the_model_and_every_scenario_unchanged(installed):
    wheel, _, _ = installed
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for p in SHIPPED:
            inside = "twin/" + p.relative_to(ROOT).as_posix()
            assert inside in names, f"{inside} missing from {wheel.name}"
            assert hashlib.sha256(z.read(inside)).hexdigest() == _sha(p), inside
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in meta
    assert "Requires-Dist: rerun-sdk" in meta


def test_installed_twin_runs_from_an_empty_directory(installed, tmp_path):
    _, target, env = installed
    work = tmp_path / "empty"
    work.mkdir()
    where = _run([sys.executable, "-c", "import twin, controllers, twin.core.plant as p; "
                  "print(twin.__file__); print(controllers.__file__); print(p.MODEL_XML)"],
                 work, env)
    assert where.returncode == 0, where.stderr
    for line in where.stdout.split():          # the wheel's files, not this tree's
        assert Path(line).is_relative_to(target), line

    (work / "my.toml").write_text(SCENARIO)
    run = _run([sys.executable, "-m", "twin.cli", "run", "my.toml"], work, env)
    assert run.returncode == 0, run.stderr
    met = json.loads((work / "runs" / "outside" / "metrics.json").read_text())
    # the same run as from this tree: the same model and scenario defaults got installed
    from twin import simulate
    from twin.core.metrics import compute
    here = compute(simulate(tomllib.loads(SCENARIO)))
    assert met["status"] == "ok" and met["max_abs_error"] == here["max_abs_error"]

    sim = _run([sys.executable, "-c",
                "import tomllib, twin\n"
                "sc = tomllib.loads(open('my.toml').read())\n"
                "r = twin.simulate(sc)\n"
                "print(r.status, len(r.t), r.t[-1])"], work, env)
    assert sim.returncode == 0, sim.stderr
    status, rows, t_end = sim.stdout.split()
    assert status == "ok" and float(t_end) == pytest.approx(1.0)
    assert int(rows) == len((work / "runs" / "outside" / "timeseries.csv")
                            .read_text().splitlines()) - 1


def test_installed_reproduce_writes_runs_reproduce_in_the_current_directory(installed, tmp_path):
    """The suite's one ``a-axis reproduce`` (its outputs, docs/formats.md, checked here in
    full): from the wheel, the paper's scenarios shipped in it, the outputs under the working
    directory. 2.5 s runs: the tables' numbers are measured on t >= 2 s; each paper
    scenario's [expect] at its full length is tests/test_scenarios.py's."""
    _, target, env = installed
    script = target / "bin" / "a-axis"          # the console script pip wrote
    rep = _run([str(script), "reproduce", "--set", "sim.duration=2.5"], tmp_path, env)
    assert rep.returncode == 0, rep.stderr[-3000:]   # 0: every run's [expect] held, too
    out = tmp_path / "runs" / "reproduce"
    rows = list(csv.DictReader(l for l in (out / "table5.csv").open() if not l.startswith("#")))
    paper = {p.stem for p in (ROOT / "scenarios" / "paper").glob("*.toml")}
    assert {r["scenario"] for r in rows} == paper
    md = (out / "table5.md").read_text()
    for label in ("PID", "TSMC (sign)", "TSMC (saturation)", "FSMC (PI)"):
        assert f"| {label} |" in md
    assert "2.462e-04" in md and "6.757e-05" in md          # the paper's figures beside
    assert "max |θ − x_d|" in md                              # the definition used
    # the table's twin numbers are the runs' own metrics.json numbers
    by = {r["scenario"]: r for r in rows}
    for name in ("sine_tsmc_sat", "sine_fsmc", "step_pid"):
        met = json.loads((out / "runs" / name / "metrics.json").read_text())
        assert float(by[name]["twin_disp"]) == met["max_abs_error"]
    # a figure per run and the comparison
    figs = {p.name for p in (out / "figures").glob("*.png")}
    assert figs == {"comparison.png"} | {f"{p.name}.png" for p in (out / "runs").iterdir()}
    # a recording per run (machine and idealised), each beside the run's own outputs
    runs = {p.name for p in (out / "runs").iterdir()}
    assert {p.stem for p in (out / "rrd").glob("*.rrd")} == runs
    sine = {p.stem for p in (ROOT / "scenarios" / "paper").glob("*.toml")
            if tomllib.loads(p.read_text())["reference"]["kind"] == "sine"}
    assert runs == paper | {f"{name}-ideal" for name in sine} and sine
    assert "Ranking check" in rep.stdout and md in rep.stdout   # the table, printed


def test_installed_scenarios_copy_out_and_run(installed, tmp_path):
    _, target, env = installed
    script = str(target / "bin" / "a-axis")
    cp = _run([script, "scenarios", "--copy", "mine"], tmp_path, env)
    assert cp.returncode == 0, cp.stderr
    copied = sorted(p.relative_to(tmp_path / "mine").as_posix()
                    for p in (tmp_path / "mine").rglob("*.toml"))
    assert copied == sorted(p.relative_to(ROOT / "scenarios").as_posix()
                            for p in SHIPPED if p.suffix == ".toml")
    run = _run([script, "run", "mine/examples/self_locking_hold.toml"], tmp_path, env)
    assert run.returncode == 0, run.stderr


# --- a-axis scenarios in this tree ---------------------------------------------------------

def _shipped_scenarios():
    out = {}
    for p in sorted((ROOT / "scenarios").glob("*/*.toml")):
        raw = tomllib.loads(p.read_text())
        out[p.relative_to(ROOT / "scenarios").as_posix()] = (raw["name"], raw["description"])
    return out


def test_scenarios_lists_each_shipped_file_with_its_name_and_description(capsys):
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    shipped = _shipped_scenarios()
    assert len(lines) == 1 + len(shipped)                    # a header, one line per file
    for rel, (name, desc) in shipped.items():
        (line,) = [l for l in lines if f" {rel} " in l]
        assert line.split()[0] == name
        shown = line.split(rel, 1)[1].strip()
        assert desc.startswith(shown.rstrip("…")) and len(shown) <= 90


def test_scenarios_copy_keeps_the_folders_and_sweeps_find_their_base(tmp_path, capsys):
    dest = tmp_path / "a" / "b"                               # made as needed
    assert main(["scenarios", "--copy", str(dest)]) == 0
    for rel in _shipped_scenarios():
        assert (dest / rel).read_bytes() == (ROOT / "scenarios" / rel).read_bytes()
    from twin.studies.sweep import load_sweep
    sw = load_sweep(dest / "sweeps" / "robustness.toml")
    assert sw.base_path == (dest / "paper" / "sine_tsmc_sat.toml").resolve()


def test_scenarios_copy_never_overwrites_without_force(tmp_path, capsys):
    mine = tmp_path / "paper" / "sine_pid.toml"
    mine.parent.mkdir()
    mine.write_text("# my edits\n")
    assert main(["scenarios", "--copy", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "--force" in err
    assert mine.read_text() == "# my edits\n"
    assert list(tmp_path.rglob("*.toml")) == [mine]           # nothing else copied either
    assert main(["scenarios", "--copy", str(tmp_path), "--force"]) == 0
    assert mine.read_bytes() == (ROOT / "scenarios" / "paper" / "sine_pid.toml").read_bytes()


@pytest.mark.parametrize("bad", ["a_file", "a_file/below"])
def test_scenarios_copy_to_a_bad_directory_is_one_error_line(tmp_path, capsys, bad):
    (tmp_path / "a_file").write_text("x")
    assert main(["scenarios", "--copy", str(tmp_path / bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {tmp_path / bad}: --copy: ") and err.count("\n") == 1
    assert (tmp_path / "a_file").read_text() == "x"


def test_scenarios_copy_into_an_unwritable_directory_is_one_error_line(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK) and os.geteuid() == 0:
            pytest.skip("root writes everywhere")
        assert main(["scenarios", "--copy", str(ro / "x")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and "cannot write" in err
    finally:
        ro.chmod(0o700)


# --- the repository points only inside itself ----------------------------------------------

TEXT_SUFFIXES = (".py", ".md", ".toml", ".xml", ".cfg", ".txt")
SKIP_DIRS = {".git", "runs", "build", "__pycache__", ".hypothesis", ".pytest_cache",
             "node_modules"}   # node_modules: the interop test's packages, installed by .ci/run
# pointers out of the repository: a sibling 'shared' folder, absolute paths of the machine's
# work folder, a 'spec' folder (spelled in pieces so that this file does not match itself)
OUTSIDE = re.compile("|".join([r"\.\./" + "shared", "/" + "work/", r"\bspec" + "/"]))
# a path of this tree named in a file: a top folder, sub-folders, a file name with a suffix
IN_TREE = re.compile(r"(?<![\w/.])((?:docs|twin|controllers|tests|scenarios|models)/[\w/.-]*\w"
                     r"\.(?:md|py|toml|xml|png))\b")


def _text_files():
    for here, dirs, files in os.walk(ROOT):
        # not into outputs, caches or virtual environments (.ci/run makes one in the tree),
        # nor pip's egg-info (generated, and stale after a file of the tree is removed)
        dirs[:] = sorted(d for d in dirs if d not in SKIP_DIRS and not d.startswith(".venv")
                         and not d.endswith(".egg-info"))
        for name in sorted(files):
            p = Path(here, name)
            if p.suffix in TEXT_SUFFIXES:
                yield p.relative_to(ROOT), p.read_text(encoding="utf-8")


def test_no_file_points_outside_the_repository():
    hits = [f"{rel}:{n}: {line.strip()}" for rel, text in _text_files()
            for n, line in enumerate(text.splitlines(), 1) if OUTSIDE.search(line)]
    assert not hits, "\n".join(hits)


def test_every_path_of_the_tree_named_in_a_file_exists():
    missing = sorted({f"{rel}: {m}" for rel, text in _text_files()
                      for m in IN_TREE.findall(text) if not (ROOT / m).exists()})
    assert not missing, "\n".join(missing)
