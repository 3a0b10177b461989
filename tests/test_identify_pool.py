"""identify's Jacobian replays in helper processes (twin/studies/identify_pool.py): the same
floats as the serial fit, a dead helper one line and no process left, --workers checked."""

from __future__ import annotations

import multiprocessing
import signal

import numpy as np
import pytest

from twin import cli
from twin.core.scenario import Scenario
from twin.studies import identify_pool
from twin.studies.identify import DEFAULT_FIT, identify, noise_level
from twin.studies.identify_log import Log
from twin.studies.identify_pool import PoolFailure, ReplayPool, replay_pool
from twin.studies.identify_problem import Problem

try:
    from tests.test_identify import write_log
except ImportError:            # pytest run from inside tests/
    from test_identify import write_log

START = [0.15, 6.6, 20.0, 0.0]


@pytest.fixture(scope="module")
def log():
    """1.2 s at 1 kHz of the excite experiment on a perturbed plant, θ with 1e-5 rad of noise
    (as the bench's 20 s log): a coarse stage, then the full-rate fit."""
    from twin.core.runner import prepare, run
    from twin.core.scenario import from_dict
    from twin.studies.excite import design
    raw = design(1.2)
    raw.update(name="pool", plant={"mu": 0.13, "J_s": 7.5, "load_mass": 23.0, "viscous": 4.0},
               metrics={})
    raw["sim"] = {**raw.get("sim", {}), "duration": 1.2, "dt_control": 0.001,
                  "dt_physics": 0.001}
    raw["sensors"] = {"encoder_step_deg": 0}
    res = run(prepare(from_dict(raw)))
    t = np.asarray(res.t_control)
    theta = res.theta[np.searchsorted(res.t, t - 1e-12)]
    theta = theta + np.random.default_rng(1).normal(0.0, 1e-5, len(t))
    return Log(t, np.asarray(res.tau_cmd[:len(t)]), theta, None, 0.0, "pool")


def problem(log: Log) -> Problem:
    return Problem(log, DEFAULT_FIT, Scenario("identify"), 1.0, noise_level(log.theta))


@pytest.fixture
def helpers_only(monkeypatch):
    """Every replay of the pool's maps on a helper (none here, even while they start), and
    the pool used whatever the log's length."""
    monkeypatch.setattr(identify_pool, "POOL_MIN_PERIODS", 0)
    real = ReplayPool.map
    calls = []

    def map_(self, prob, xs, local):
        calls.append(len(xs))
        return real(self, prob, xs, None)
    monkeypatch.setattr(ReplayPool, "map", map_)
    return calls


def test_the_parallel_fit_is_the_serial_fit_bit_for_bit(log, helpers_only):
    serial = identify(log, window_s=0.4, workers=1)
    assert not helpers_only
    par = identify(log, window_s=0.4, workers=2)
    # every Jacobian but the optimum's (kept: P + 2 replays), and the residuals, each in
    # two halves of its windows
    assert len([c for c in helpers_only if c > 2]) == par.njev - 1
    assert helpers_only.count(2) >= par.nfev - par.njev
    for n in DEFAULT_FIT:
        assert np.array_equal(par.value[n], serial.value[n]), n
        assert np.array_equal(par.ci95[n], serial.ci95[n]), n
    assert np.array_equal(par.theta_fit, serial.theta_fit)
    assert (par.nfev, par.njev) == (serial.nfev, serial.njev)
    assert not multiprocessing.active_children()


def test_a_short_log_or_one_worker_is_fitted_without_helpers(log, monkeypatch):
    prob = problem(log)
    work = identify_pool.periods_per_jacobian(prob)
    # a replay per parameter, θ₀ (and θ̇₀ if a window starts moving), each of the whole log
    assert work == identify_pool.replays_per_jacobian(prob) * (log.n - 1) >= 5 * (log.n - 1)
    monkeypatch.setattr(identify_pool, "POOL_MIN_PERIODS", work + 1)
    with replay_pool(2, prob) as pool:
        assert pool is None
    monkeypatch.setattr(identify_pool, "POOL_MIN_PERIODS", work)
    with replay_pool(1, prob) as pool:
        assert pool is None


class _Poison:
    """Unpickled in a helper, it kills that helper (as the OOM killer would)."""

    def __reduce__(self):
        return signal.raise_signal, (signal.SIGKILL,)


def test_a_helper_that_dies_is_one_clear_error_and_leaves_no_process(log):
    prob = problem(log)
    x = prob.x0(START)
    prob.poison = _Poison()
    with pytest.raises(PoolFailure, match=r"a replay helper process died \(killed by SIGKILL\)"):
        with ReplayPool(2) as pool:
            pool.map(prob, [x, x], None)
    assert not multiprocessing.active_children()


def test_a_replays_error_in_a_helper_is_raised_here_as_it_is(log):
    from twin.errors import ScenarioError
    prob = problem(log)
    x = prob.x0(START)
    x[0] = -1.0                                  # mu < 0: the candidate plant is invalid
    with pytest.raises(ScenarioError, match="the candidate plant is invalid"):
        prob.replays([x])
    with pytest.raises(ScenarioError, match="the candidate plant is invalid"):
        with ReplayPool(1) as pool:
            pool.map(prob, [x], None)
    assert not multiprocessing.active_children()


def test_an_interrupt_while_waiting_for_the_helpers_ends_them(log, monkeypatch):
    prob = problem(log)
    x = prob.x0(START)
    real, calls = identify_pool.wait, []

    def wait(objects, timeout=None):          # Ctrl-C arrives in the second wait
        calls.append(timeout)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(objects, timeout)
    monkeypatch.setattr(identify_pool, "wait", wait)
    with pytest.raises(KeyboardInterrupt):
        with ReplayPool(2) as pool:
            pool.map(prob, [x, x], None)
    assert not multiprocessing.active_children()


@pytest.mark.parametrize("value", ["0", "-1", "100000", "two"])
def test_a_bad_worker_count_is_exit_2_naming_the_option(tmp_path, capsys, value):
    log = write_log(tmp_path / "log.csv", np.arange(50) * 0.01, np.zeros(50), np.zeros(50))
    try:
        code = cli.main(["identify", str(log), "--workers", value, "--out", str(tmp_path / "o")])
    except SystemExit as e:        # argparse's own (not an integer), through twin's Parser
        code = e.code
    assert code == 2 and not (tmp_path / "o").exists()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--workers" in err
    if value != "two":          # the shared check of sweep's and tune's --workers
        assert "--workers: must be an integer >= 1 and <= " in err


def test_a_script_without_the_main_guard_is_told_so(tmp_path):
    # spawn runs the main script again in each helper: there it would start helpers itself
    import subprocess
    import sys
    script = tmp_path / "unguarded.py"
    script.write_text("import numpy as np\n"
                      "from twin.studies.identify_pool import ReplayPool\n"
                      "with ReplayPool(1) as pool:\n"
                      "    pool.map(None, [np.zeros(1)], None)\n")
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 1
    last = p.stderr.strip().splitlines()[-1]
    assert "PoolFailure: a replay helper process could not start (exit status 1)" in last
    assert 'if __name__ == "__main__":' in last and "--workers 1" in last



def test_a_daemonic_process_fits_serially(log, monkeypatch):
    # a multiprocessing pool's or Dask's worker may not have children: there it stays serial
    import types
    monkeypatch.setattr(identify_pool, "POOL_MIN_PERIODS", 0)
    monkeypatch.setattr(multiprocessing, "current_process",
                        lambda: types.SimpleNamespace(daemon=True))
    with replay_pool(2, problem(log)) as pool:
        assert pool is None
