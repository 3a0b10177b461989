"""Every scenario file under scenarios/ is a test case of its own: it loads, runs to the end
and meets its own [expect] bounds. A user's scenario files are thereby their regression suite.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from twin.core import metrics
from twin.outputs.files import timeseries_csv
from twin.core.runner import simulate
from twin.core.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted(p for p in (ROOT / "scenarios").rglob("*.toml") if "sweeps" not in p.parts)


def check_scenario(path: Path) -> list[str]:
    """Run a scenario file; the list of what failed (empty: it passes)."""
    sc = load_scenario(path)
    r = simulate(sc)
    met = metrics.compute(r)
    problems = metrics.check_expect(met, sc.expect)
    if r.status != "ok" and "status" not in sc.expect:
        problems.append(f"status {r.status}: {r.message}")
    return problems


def test_there_are_scenarios():
    assert len(SCENARIOS) >= 6


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: str(p.relative_to(ROOT / "scenarios")))
def test_scenario_meets_its_expectations(path):
    assert check_scenario(path) == []


def test_paper_scenarios_carry_bounds():
    for p in sorted((ROOT / "scenarios" / "paper").glob("*.toml")):
        sc = load_scenario(p)
        assert sc.expect, f"{p.name} has no [expect] bounds"


def test_a_broken_scenario_fails(tmp_path):
    good = (ROOT / "scenarios" / "paper" / "sine_tsmc_sat.toml").read_text()
    bad = tmp_path / "broken.toml"
    # an impossible bound: the check must report it, not pass silently
    bad.write_text(good.split("[expect]")[0] + "\n[expect]\nmax_abs_error = {lt = 1e-12}\n")
    problems = check_scenario(bad)
    assert len(problems) == 1 and "max_abs_error" in problems[0]


def test_same_scenario_and_seed_give_identical_timeseries():
    path = ROOT / "scenarios" / "paper" / "sine_fsmc.toml"
    sc = load_scenario(path, ["sim.duration=3.0"])
    a, b = simulate(sc), simulate(sc)
    assert timeseries_csv(a) == timeseries_csv(b)
    assert np.array_equal(a.theta, b.theta)
