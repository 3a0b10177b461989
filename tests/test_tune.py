"""`a-axis tune`: search ranges from the controllers' declarations, the one-line bad inputs,
reproducibility with a seed and one worker, best.toml as a scenario's [controller], the
scores against runs made here, --robust against the sweep's documented draws, interrupt and
--resume. Tiny searches (3 s runs, a few trials); no timing is asserted. The searches whose
property is not the cluster give --scheduler the session's one-worker cluster (conftest's
dask_scheduler) besides --workers 1: one trial at a time, as with a cluster of their own."""

from __future__ import annotations

import csv
import math
import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from controllers.base import Param, nonnegative, positive, search_range
from controllers.fsmc import FSMC
from controllers.pid import PID
from twin import cli
from twin.core.metrics import compute
from twin.core.runner import simulate
from twin.core.scenario import from_dict, read_toml, to_toml

optuna = pytest.importorskip("optuna")

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper"
A_AXIS = Path(sys.executable).with_name("a-axis")


def scenario_file(tmp: Path, name="sine_pid", duration=3.0) -> Path:
    raw = read_toml(PAPER / f"{name}.toml")
    raw["sim"]["duration"] = duration
    raw["metrics"] = {"settle_time": 1.0}
    raw.pop("expect", None)
    p = tmp / f"{name}.toml"
    p.write_text(to_toml(raw), encoding="utf-8")
    return p


def tune(capsys, scenario, out, *extra):
    rc = cli.main(["tune", str(scenario), "--out", str(out), *map(str, extra)])
    o, e = capsys.readouterr()
    return rc, o, e


def rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def run_with(raw: dict, controller: dict) -> dict:
    raw = {**raw, "controller": controller}
    return compute(simulate(from_dict(raw)))


# -- ranges ---------------------------------------------------------------------------------------
def test_derived_range_is_two_decades_each_side_of_a_positive_default():
    assert search_range(Param("c", 15.0, check=positive)) == pytest.approx((0.15, 1500.0, True))
    assert search_range(Param("k", 5.0, check=nonnegative)) == pytest.approx((0.05, 500.0, True))


def test_parameters_without_a_sign_or_with_default_zero_have_no_range():
    decl = {p.name: p for p in FSMC.PARAMS}
    assert search_range(decl["theta_f0"]) is None         # any sign
    assert search_range(decl["D"]) is None                # default 0: no decades around it
    assert search_range(decl["theta_p0"]) is None         # a vector


def test_pid_declares_a_range_reaching_the_gains_a_self_locking_gear_needs():
    decl = {p.name: p for p in PID.PARAMS}
    lo, hi, log = search_range(decl["kp"])
    # ~28 Nm of motor torque at a few mrad of error
    assert log and lo <= 20.0 and hi >= 28.0 / 3e-3


# -- bad input: exit 2, one line, nothing written ---------------------------------------------
BAD = [
    (("--params", "kx"), "--params", "kx"),
    (("--params", "kp,kp"), "--params", "twice"),
    (("--params", ""), "--params", ""),
    (("--params", "kp", "--range", "kp=10:1"), "--range", "low must be < high"),
    (("--params", "kp", "--range", "kp=0:10:log"), "--range", "low > 0"),
    (("--params", "kp", "--range", "kp=a:10"), "--range", "numbers"),
    (("--params", "kp", "--range", "kp=1:10:cubic"), "--range", "scale"),
    (("--params", "kp", "--range", "kp=-5:10"), "--range", ">= 0"),
    (("--params", "kp", "--range", "ki=1:10"), "--range", "not among --params"),
    (("--params", "kp", "--trials", "0"), "--trials", ">= 1"),
    (("--params", "kp", "--workers", "0"), "--workers", ">= 1"),
    (("--params", "kp", "--max-chattering", "-1"), "--max-chattering", "> 0"),
    (("--params", "kp", "--set", "sim.duration=-1"), "sim.duration", ""),
    (("--params", "kp", "--resume"), "--resume", "nothing to resume"),
    (("--params", "kp", "--robust", "nonexistent.toml"), "file", "not found"),
    (("--params", "kp", "--draws", "3"), "--draws", "only with --robust"),
    (("--params", "kp", "--scheduler", "tcp://127.0.0.1:9"), "--scheduler", "cannot connect"),
]


@pytest.mark.parametrize("argv,where,why", BAD, ids=[" ".join(a) for a, _, _ in BAD])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, argv, where, why):
    sc = scenario_file(tmp_path)
    rc, out, err = tune(capsys, sc, tmp_path / "out", *argv)
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert f": {where}: " in err and why in err
    assert not (tmp_path / "out").exists()


def test_a_controller_without_those_parameters_exits_2(tmp_path, capsys):
    sc = scenario_file(tmp_path, "sine_tsmc_sat")
    rc, _, err = tune(capsys, sc, tmp_path / "out", "--params", "kp,ki,kd")
    assert rc == 2 and err.count("\n") == 1
    assert "'kp' is not a parameter of controller 'tsmc_sat'" in err


@pytest.mark.parametrize("param,why", [("theta_p0", "a vector parameter; only numbers"),
                                       ("D", "--range D=lo:hi"), ("theta_f0", "no default")])
def test_fsmc_parameters_that_cannot_be_searched_by_default_exit_2(tmp_path, capsys, param, why):
    sc = scenario_file(tmp_path, "sine_fsmc_worm_layer")
    rc, _, err = tune(capsys, sc, tmp_path / "out", "--params", f"c,{param}")
    assert rc == 2 and err.count("\n") == 1 and why in err


def test_a_sweep_that_varies_only_the_controller_is_refused(tmp_path, capsys):
    sc = scenario_file(tmp_path)
    sw = tmp_path / "sw.toml"
    sw.write_text(f'name = "k"\nbase = "{sc.name}"\n[vary]\n"controller.kind" = ["pid"]\n')
    rc, _, err = tune(capsys, sc, tmp_path / "out", "--params", "kp", "--robust", sw)
    assert rc == 2 and err.count("\n") == 1 and "no perturbed plants" in err


def test_without_optuna_twin_imports_and_tune_says_what_is_missing(tmp_path):
    sc = scenario_file(tmp_path)
    code = ("import sys; sys.modules['optuna'] = None\n"      # import optuna -> ImportError
            "import twin, twin.cli, twin.studies.tune, twin.core.runner\n"
            f"sys.exit(twin.cli.main(['tune', {str(sc)!r}, '--params', 'kp', '--out', "
            f"{str(tmp_path / 'o')!r}]))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "optuna is not installed" in p.stderr
    assert not (tmp_path / "o").exists()


# -- a search ------------------------------------------------------------------------------------
ARGS = ("--params", "kp,ki,kd", "--trials", "6", "--seed", "3", "--workers", "1")


@pytest.fixture(scope="module")
def searched(tmp_path_factory, dask_scheduler):
    tmp = tmp_path_factory.mktemp("tune")
    sc = scenario_file(tmp)
    outs = []
    for i in range(2):
        out = tmp / f"run{i}"
        assert cli.main(["tune", str(sc), "--out", str(out), *ARGS,
                         "--scheduler", dask_scheduler]) == 0
        outs.append(out)
    return sc, outs


def test_the_outputs_are_written(searched):
    _, (out, _) = searched
    for name in ("best.toml", "trials.csv", "pareto.png", "report.md", "study.db"):
        assert (out / name).stat().st_size > 0
    assert (out / "pareto.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob(".*.tmp"))


def test_same_seed_one_worker_gives_the_same_trials_and_best_twice(searched):
    _, (a, b) = searched
    assert (a / "best.toml").read_text() == (b / "best.toml").read_text()
    ra, rb = rows(a / "trials.csv"), rows(b / "trials.csv")
    assert [{k: r[k] for k in ("kp", "ki", "kd", "error")} for r in ra] == \
        [{k: r[k] for k in ("kp", "ki", "kd", "error")} for r in rb]
    assert len({(r["kp"], r["ki"], r["kd"]) for r in ra}) == 6    # six distinct points


def test_the_first_trial_is_the_scenarios_own_gains(searched):
    sc, (out, _) = searched
    first = rows(out / "trials.csv")[0]
    want = read_toml(sc)["controller"]
    assert first["trial"] == "0"
    assert {n: float(first[n]) for n in ("kp", "ki", "kd")} == \
        {n: float(want[n]) for n in ("kp", "ki", "kd")}


def test_trials_stay_in_the_declared_ranges(searched):
    _, (out, _) = searched
    decl = {p.name: search_range(p) for p in PID.PARAMS}
    for r in rows(out / "trials.csv"):
        for n in ("kp", "ki", "kd"):
            lo, hi, _ = decl[n]
            assert lo <= float(r[n]) <= hi


def test_each_trial_scores_the_scenario_run_with_its_gains(searched):
    sc, (out, _) = searched
    raw = read_toml(sc)
    for r in rows(out / "trials.csv")[:3]:
        met = run_with(raw, {"kind": "pid", **{n: float(r[n]) for n in ("kp", "ki", "kd")}})
        assert float(r["error"]) == met["max_abs_error"]
        assert float(r["chattering"]) == met["chattering"]


def test_best_toml_is_a_controller_table_that_gives_the_lowest_error_of_the_trials(searched):
    sc, (out, _) = searched
    best = read_toml(out / "best.toml")
    assert set(best) == {"controller"} and best["controller"]["kind"] == "pid"
    raw = read_toml(sc)
    raw.update(best)                     # pasted over the scenario's [controller]
    met = compute(simulate(from_dict(raw)))
    errors = [float(r["error"]) for r in rows(out / "trials.csv") if r["status"] == "ok"]
    assert met["max_abs_error"] == min(errors)
    paper = run_with(read_toml(sc), read_toml(sc)["controller"])
    assert met["max_abs_error"] < paper["max_abs_error"]


def test_pareto_column_marks_exactly_the_non_dominated_trials(searched):
    _, (out, _) = searched
    rs = [r for r in rows(out / "trials.csv") if r["status"] == "ok"]
    pts = [(float(r["error"]), float(r["chattering"])) for r in rs]
    for r, (e, c) in zip(rs, pts):
        dominated = any(e2 <= e and c2 <= c and (e2, c2) != (e, c) for e2, c2 in pts)
        assert (r["pareto"] == "true") == (not dominated)


def test_report_names_the_ranges_and_the_scenarios_gains(searched):
    _, (out, _) = searched
    text = (out / "report.md").read_text()
    assert "| kp | Nm/rad, proportional gain | 1 | 100000 | log | declared |" in text
    assert "scenario's gains | kp 20, ki 0.01, kd 5 |" in text
    assert "![error against chattering](pareto.png)" in text


def test_resume_continues_the_same_study(searched, tmp_path, capsys, dask_scheduler):
    sc, (first, _) = searched
    out = tmp_path / "r"
    assert tune(capsys, sc, out, *ARGS, "--scheduler", dask_scheduler)[0] == 0
    rc, _, _ = tune(capsys, sc, out, *ARGS[:2], "--trials", "9", "--seed", "3", "--workers", "1",
                    "--resume", "--scheduler", dask_scheduler)
    assert rc == 0
    before, after = rows(first / "trials.csv"), rows(out / "trials.csv")
    assert len(after) == 9
    key = ("trial", "kp", "ki", "kd", "error")
    assert [{k: r[k] for k in key} for r in after[:6]] == [{k: r[k] for k in key} for r in before]
    study = optuna.load_study(study_name="a-axis-tune", storage=f"sqlite:///{out / 'study.db'}")
    assert len(study.trials) == 9
    # the resumed sampler does not replay the first start-up points
    assert len({(r["kp"], r["ki"], r["kd"]) for r in after}) == 9


def test_resume_of_another_search_is_refused(searched, tmp_path, capsys, dask_scheduler):
    sc, (first, _) = searched
    out = tmp_path / "r"
    cluster = ("--scheduler", dask_scheduler)
    assert tune(capsys, sc, out, *ARGS, *cluster)[0] == 0
    rc, _, err = tune(capsys, sc, out, *ARGS, *cluster, "--range", "kp=1:10:log", "--resume")
    assert rc == 2 and err.count("\n") == 1 and "another search" in err


def test_interrupted_trials_are_kept_and_the_ones_in_flight_run_again(tmp_path, capsys,
                                                                      dask_scheduler):
    from twin.studies import tune as tune_mod
    sc = scenario_file(tmp_path)
    su = tune_mod.setup(str(sc), "kp,kd", trials=8, seed=2)
    out = tmp_path / "i"
    opt, study = tune_mod.open_study(su, out, resume=False)
    load_sweep, dask_client, run_one = tune_mod.sweep_api()

    class Stop(tune_mod.Progress):
        def update(self, best):
            super().update(best)
            if self.done == 3:
                raise KeyboardInterrupt

    with dask_client(dask_scheduler, 1) as client:      # one worker of one thread
        with pytest.raises(KeyboardInterrupt):
            # two in flight on one worker: one is cut by the interrupt
            tune_mod.search(su, study, opt, client, 2, run_one, progress=Stop(8, 0))
    trials = study.get_trials(deepcopy=False)
    assert tune_mod.n_done(study) == 3
    cut = [t for t in trials if t.state == opt.trial.TrialState.FAIL]
    waiting = [t for t in trials if t.state == opt.trial.TrialState.WAITING]
    assert len(cut) == 1 and len(waiting) == 1    # queued again (its point: checked below)
    capsys.readouterr()
    rc, _, _ = tune(capsys, sc, out, "--params", "kp,kd", "--trials", "8", "--seed", "2",
                    "--workers", "1", "--resume", "--scheduler", dask_scheduler)
    assert rc == 0
    done = rows(out / "trials.csv")
    assert len(done) == 8
    assert any(float(r["kp"]) == cut[0].params["kp"] for r in done)   # evaluated on resume


def test_ctrl_c_keeps_the_trials_done_and_resume_goes_on(tmp_path, capsys, dask_scheduler):
    sc = scenario_file(tmp_path)
    out = tmp_path / "c"
    argv = ["tune", str(sc), "--params", "kp,kd", "--seed", "4", "--workers", "1", "--out",
            str(out)]

    def sigint_default():          # a shell runs background jobs with SIGINT ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen([str(A_AXIS), *argv, "--trials", "500"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=sigint_default)
    done = 0
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "study.db").exists():
                try:    # read only: creating the tables here would race the search's own
                    storage = optuna.storages.RDBStorage(
                        f"sqlite:///{out / 'study.db'}", skip_table_creation=True,
                        skip_compatibility_check=True)
                    study = optuna.load_study(study_name="a-axis-tune", storage=storage)
                    done = len(study.get_trials(states=(optuna.trial.TrialState.COMPLETE,)))
                except Exception:     # the study is not created yet
                    done = 0
                if done >= 4:
                    break
            time.sleep(0.05)   # polling another process, not waiting on the simulation
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)   # Ctrl-C: the whole process group
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert done >= 4, f"the search ended before it could be interrupted: {err}"
    assert proc.returncode == 5, err
    assert "tune interrupted" in err and "--resume" in err
    # a clean stop: no warnings of leaked semaphores, no traceback, no SQLite journal left
    assert "resource_tracker" not in err and "Traceback" not in err, err
    assert sorted(p.name for p in out.iterdir()) == ["study.db"]
    study = optuna.load_study(study_name="a-axis-tune", storage=f"sqlite:///{out / 'study.db'}")
    kept = len(study.get_trials(states=(optuna.trial.TrialState.COMPLETE,)))
    assert 4 <= kept < 500
    first = [t.params for t in study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))]
    rc = cli.main([*argv, "--trials", str(kept + 2), "--resume", "--scheduler", dask_scheduler])
    capsys.readouterr()
    assert rc == 0
    after = rows(out / "trials.csv")
    assert len(after) == kept + 2
    assert [{"kp": float(r["kp"]), "kd": float(r["kd"])} for r in after[:kept]] == first


def test_outputs_that_cannot_be_written_exit_1_and_resume_writes_them(tmp_path, capsys,
                                                                      monkeypatch,
                                                                      dask_scheduler):
    sc = scenario_file(tmp_path)
    out = tmp_path / "full"
    argv = ("--params", "kp", "--trials", "3", "--workers", "1", "--scheduler", dask_scheduler)
    from twin.outputs.output_set import OutputSet
    real = OutputSet.write

    def disk_full(self, name, data):
        raise OSError(28, "No space left on device", str(self.out / name))

    monkeypatch.setattr(OutputSet, "write", disk_full)
    rc, _, err = tune(capsys, sc, out, *argv)
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert rc == 1 and len(errors) == 1 and "No space left on device" in errors[0]
    assert not (out / "best.toml").exists() and (out / "study.db").exists()
    monkeypatch.setattr(OutputSet, "write", real)
    rc, _, _ = tune(capsys, sc, out, *argv, "--resume")
    assert rc == 0 and len(rows(out / "trials.csv")) == 3 and (out / "best.toml").exists()


# -- objectives ---------------------------------------------------------------------------------
def test_weighted_objective_is_the_documented_sum_and_its_minimum_is_best(tmp_path, capsys,
                                                                          dask_scheduler):
    sc = scenario_file(tmp_path)
    out = tmp_path / "w"
    rc, _, _ = tune(capsys, sc, out, "--params", "kp,kd", "--trials", "5", "--workers", "1",
                    "--objective", "weighted", "--weight", "0.5", "--scheduler", dask_scheduler)
    assert rc == 0
    rs = [r for r in rows(out / "trials.csv") if r["status"] == "ok"]
    for r in rs:
        want = math.log10(float(r["error"])) + 0.5 * math.log10(float(r["chattering"]))
        assert float(r["objective"]) == pytest.approx(want, rel=1e-12)
    best = min(rs, key=lambda r: float(r["objective"]))
    got = read_toml(out / "best.toml")["controller"]
    assert got["kp"] == float(best["kp"]) and got["kd"] == float(best["kd"])


def test_max_chattering_picks_the_lowest_error_within_it(searched, tmp_path, capsys):
    from twin.studies import tune as tune_mod
    from twin.studies import tune_report
    sc, (first, _) = searched
    rs = [r for r in rows(first / "trials.csv") if r["status"] == "ok"]
    limit = float(np.median([float(r["chattering"]) for r in rs]))
    su = tune_mod.setup(str(sc), "kp,ki,kd", trials=6, seed=3, max_chattering=limit)
    study = optuna.load_study(study_name="a-axis-tune", storage=f"sqlite:///{first / 'study.db'}")
    best = tune_report.pick(study, su)
    within = [r for r in rs if float(r["chattering"]) <= limit]
    assert best.number == int(min(within, key=lambda r: float(r["error"]))["trial"])


# -- robust ---------------------------------------------------------------------------------------
def test_robust_scores_the_p95_over_the_sweeps_documented_draws(tmp_path, capsys,
                                                                dask_scheduler):
    sc = scenario_file(tmp_path)
    sw = tmp_path / "sw.toml"
    sw.write_text(f'name = "r"\nbase = "{sc.name}"\nruns = 4\nseed = 7\n[vary]\n'
                  '"controller.kind" = ["pid", "tsmc_sat"]\n'
                  '"plant.mu" = {dist = "uniform", low = 0.10, high = 0.20}\n'
                  '[controller_params.tsmc_sat]\nc = 10.0\n')
    out = tmp_path / "rob"
    rc, o, _ = tune(capsys, sc, out, "--params", "kp,kd", "--trials", "2", "--workers", "1",
                    "--robust", sw, "--draws", "3", "--scheduler", dask_scheduler)
    assert rc == 0, o
    r = rows(out / "trials.csv")[0]
    assert r["n_runs"] == "3"
    raw = read_toml(sc)
    errs, chats = [], []
    for i in range(3):   # draw i of a key: default_rng([seed, i, crc32(key)]) (docs/sweeps.md)
        mu = float(np.random.default_rng([7, i, zlib.crc32(b"plant.mu")]).uniform(0.10, 0.20))
        m = run_with({**raw, "plant": {"mu": mu}},
                     {"kind": "pid", "kp": float(r["kp"]), "ki": 0.01, "kd": float(r["kd"])})
        errs.append(m["max_abs_error"])
        chats.append(m["chattering"])
    assert float(r["error"]) == pytest.approx(np.percentile(errs, 95), rel=1e-12)
    assert float(r["worst_error"]) == max(errs)
    assert float(r["chattering"]) == pytest.approx(np.median(chats), rel=1e-12)
    assert "p95 max \\|e\\| perturbed (rad)" in (out / "report.md").read_text()
