"""The compiled FSMC law (controllers/fsmc_fast.py, numba, optional): the paper's 10 s sine
runs of the literal law and of its variants give the numpy path's results to 1e-12 (the
49-term sums are added in another order, so not bit for bit), and the law's state after the
run is the same. Skipped without numba."""

from __future__ import annotations

import numpy as np
import pytest

import controllers
from controllers import FSMC, fsmc_fast
from twin.core.runner import nominal_plant, prepare, run
from twin.core.scenario import load_scenario
from twin.resources import scenario_dir

pytestmark = pytest.mark.skipif(not fsmc_fast.available(), reason="numba not installed")

RUNS = {"fsmc": "sine_fsmc", "fsmc_robust": "sine_fsmc_robust",
        "fsmc_worm_layer": "sine_fsmc_worm_layer"}


def _controller(prep, kind, compiled):
    sc = prep.scenario
    kw = dict(nominal=nominal_plant(prep.plant), dt=sc.sim.dt_control)
    params = dict(sc.controller.params)
    cls = fsmc_fast.CompiledFSMC if compiled else FSMC
    if kind == "fsmc":
        return cls(params, **kw)
    return cls.variant(kind, params, **kw)


@pytest.mark.parametrize("kind", RUNS)
def test_the_compiled_law_gives_the_numpy_results_to_1e_12(kind):
    sc = load_scenario(scenario_dir("paper") / f"{RUNS[kind]}.toml")
    slow = _controller(prepare(sc), kind, False)
    fast = _controller(prepare(sc), kind, True)
    assert type(slow) is FSMC and type(fast) is fsmc_fast.CompiledFSMC
    assert fast.kind == slow.kind == kind
    assert type(controllers.make(kind, {}, nominal=nominal_plant(prepare(sc).plant),
                                 dt=0.01)) is fsmc_fast.CompiledFSMC
    a, b = run(prepare(sc, slow)), run(prepare(sc, fast))
    assert a.status == b.status == "ok"
    for name in ("theta", "theta_dot", "tau_m", "tau_cmd", "mode", "p_loss"):
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-12 * max(1.0, np.abs(x).max()),
                                   err_msg=name)
    for name in a.signals:
        x, y = a.signals[name], b.signals[name]
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-12 * max(1.0, np.abs(x).max()),
                                   err_msg=name)
    np.testing.assert_allclose(fast.theta_f, slow.theta_f, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.theta_g, slow.theta_g, rtol=0, atol=1e-12)
    for name in ("theta_p1", "theta_p2", "integral_s"):
        assert getattr(fast, name) == pytest.approx(getattr(slow, name), rel=1e-12, abs=1e-15)
    assert np.array_equal(fast.xi, slow.xi) or np.allclose(fast.xi, slow.xi, rtol=1e-14)


def test_reset_restarts_the_compiled_law():
    sc = load_scenario(scenario_dir("paper") / "sine_fsmc.toml")
    prep = prepare(sc, _controller(prepare(sc), "fsmc", True))
    first = run(prep)
    again = run(prep)
    assert np.array_equal(first.theta, again.theta)
    assert np.array_equal(first.signals["u"], again.signals["u"])
