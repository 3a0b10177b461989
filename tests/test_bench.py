"""``a-axis bench``: every figure is measured, reported with its unit and given by --json (no
timing is asserted: speed is measured by the benchmark, never by a test).

The whole benchmark is not run here: the report is checked on a synthetic set of figures,
``measure`` on stand-ins for its parts, and the cheap parts (the closed-loop, open-loop and
per-controller runs, the recording without its fresh ``a-axis run`` processes, a short paced
run) for real, once each.
"""

from __future__ import annotations

import json
import math
import subprocess

import pytest

from twin import cli
from twin.studies import bench

# the figures of each part, as report() and --json give them
PARTS = {
    "closed_loop": ("real_time_factor", "overhead_ratio", "steps_per_second", "run_wall_time_s",
                    "bare_wall_time_s", "bare_steps_per_second", "dt_physics", "duration_s"),
    "open_loop": ("open_loop_steps_per_second", "open_loop_real_time_factor"),
    "per_controller": ("twin_step_us_per_period", "run_us_per_period", "twin_step_vs_run",
                       *(f"{n}_{k}" for n in bench.CONTROLLER_RUNS
                         for k in ("overhead_ratio", "real_time_factor"))),
    "recording": ("recording_wall_time_s", "recording_vs_run", "recording_vs_simulate",
                  "recording_run_wall_time_s", "recording_simulate_wall_time_s",
                  "cli_run_wall_time_s", "cli_run_rrd_wall_time_s", "cli_recording_overhead"),
    "streaming": ("streaming_run_wall_time_s", "streaming_rrd_run_wall_time_s",
                  "streaming_plain_run_wall_time_s", "streaming_added_s", "streaming_rrd_added_s"),
    "realtime": ("realtime_duration_s", "realtime_lateness_max_s", "realtime_lateness_p99_s",
                 "realtime_factor_achieved"),
    "sweep_throughput": ("sweep_runs_per_second_1_worker", "sweep_runs_per_second_all_workers",
                         "sweep_startup_s_1_worker", "sweep_startup_s_all_workers",
                         "sweep_run_duration_s", "sweep_efficiency_1_worker",
                         "sweep_efficiency_all_workers", "sweep_floor_runs_per_second_1_worker",
                         "sweep_floor_runs_per_second_all_workers"),
    "identify_ratio": ("identify_wall_time_s", "identify_bare_wall_time_s", "identify_ratio",
                       "identify_log_s", "identify_max_rel_error"),
    "peak_memory": ("memory_short_s", "memory_long_s", "memory_short_mb", "memory_long_mb",
                    "memory_ratio"),
}
SKIPPED_IN_QUICK = ("sweep_throughput", "identify_ratio")
COUNTS = {"n_steps": 2000, "recording_bytes": 1_234_567, "cli_repetitions": 7,
          "identify_nfev": 31, "identify_njev": 17,
          "realtime_overruns": 3, "realtime_periods": 1000, "sweep_runs": 20,
          "sweep_workers_all": 2, "cpu_count": 2, "repetitions": 5}
# a signed figure: its sign is printed
SIGNED = ("cli_recording_overhead", "streaming_added_s", "streaming_rrd_added_s")


def synthetic(quick: bool = False) -> dict:
    """Every figure, each a distinct number, as measure() returns them."""
    r = {k: 1.0 + 0.137 * i for i, k in enumerate(k for p in PARTS.values() for k in p)}
    r.update(COUNTS, quick=quick, integrator="mjINT_RK4", scenario="sine_fsmc.toml",
             python="3.11.9", mujoco="3.3.0", machine="x86_64")
    if quick:
        r.update(sweep_runs_per_second_1_worker=None, sweep_runs_per_second_all_workers=None,
                 identify_ratio=None)
    return r


def test_report_shows_every_figure_with_its_unit():
    r = synthetic()
    text = bench.report(r)
    assert f"{r['real_time_factor']:.1f} simulated s / wall s" in text
    assert f"{r['steps_per_second']:.0f} steps/s" in text
    assert f"{r['overhead_ratio']:.1f} × bare MuJoCo" in text
    assert f"{r['open_loop_steps_per_second']:.0f} steps/s" in text
    for name in bench.CONTROLLER_RUNS:
        assert f"{name}" in text and f"{r[f'{name}_overhead_ratio']:.2f} × bare MuJoCo" in text
    assert f"{r['twin_step_us_per_period']:.2f} µs a control period" in text
    assert f"{r['recording_wall_time_s'] * 1e3:.1f} ms ({r['recording_bytes'] / 1e6:.2f} MB)" \
        in text
    assert f"{r['recording_vs_run']:.1%} of runner.run" in text and "a-axis run, --rrd" in text
    assert f"{r['cli_recording_overhead']:+.1%} wall time" in text
    assert f"median of {r['cli_repetitions']}, fresh processes" in text
    assert f"{r['streaming_added_s'] * 1e3:+.1f} ms" in text
    assert f"{r['realtime_lateness_p99_s'] * 1e3:.2f} ms" in text
    assert f"{r['realtime_overruns']} overruns" in text
    assert f"{r['sweep_runs_per_second_1_worker']:.1f} runs/s" in text
    assert f"{r['sweep_runs_per_second_all_workers']:.1f} runs/s" in text
    assert f"{r['sweep_workers_all']} workers" in text
    assert f"{r['sweep_efficiency_all_workers']:.1%} of bare stepping on" in text
    assert f"{r['sweep_floor_runs_per_second_all_workers']:.0f} runs/s" in text
    assert f"= {r['identify_ratio']:.0f} × stepping the log once bare" in text
    assert f"({r['identify_nfev']} residuals, {r['identify_njev']} Jacobians" in text
    assert f"{r['memory_long_mb']:.0f} MB at {r['memory_long_s']:g} s against " \
        f"{r['memory_short_mb']:.0f} MB at {r['memory_short_s']:g} s " \
        f"({r['memory_ratio']:.2f} ×)" in text


def test_quick_report_says_the_sweep_was_skipped():
    text = bench.report(synthetic(quick=True))
    assert "sweep throughput: skipped (--quick)" in text and "runs/s" not in text
    assert "identify: skipped (--quick)" in text and "peak memory of a-axis run" in text
    assert text.startswith("a-axis bench (quick, best of 5;")


def test_measure_assembles_every_part_with_the_quick_settings(monkeypatch):
    calls = {}

    def stand_in(part):
        def fn(*args):
            calls[part] = args
            return {k: v for k, v in synthetic().items() if k in PARTS[part]}
        return fn
    for part in PARTS:
        monkeypatch.setattr(bench, part, stand_in(part))
    quick = bench.measure(quick=True)
    assert calls.pop("recording") == (2, 2) and calls.pop("realtime") == (2.0,)
    assert calls.pop("peak_memory") == (20.0,)
    assert set(calls) == set(PARTS) - {"recording", "realtime", "peak_memory", *SKIPPED_IN_QUICK}
    assert all(args == (2,) for args in calls.values())
    assert quick["sweep_runs_per_second_1_worker"] is None and quick["quick"] is True
    assert quick["identify_ratio"] is None
    for key in (k for p, keys in PARTS.items() if p not in SKIPPED_IN_QUICK for k in keys):
        assert quick[key] == synthetic()[key], key
    calls.clear()
    full = bench.measure(quick=False)
    assert calls["recording"] == (5, 7) and calls["realtime"] == (10.0,)
    assert calls["peak_memory"] == (400.0,) and calls["identify_ratio"] == ()
    assert calls["sweep_throughput"] == (full["cpu_count"],) and full["repetitions"] == 5
    for key in (k for p in SKIPPED_IN_QUICK for k in PARTS[p]):
        assert full[key] == synthetic()[key], key


def test_bench_json_prints_what_measure_returns(monkeypatch, capsys):
    monkeypatch.setattr(bench, "measure", lambda quick: synthetic(quick))
    assert cli.main(["bench", "--quick", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == synthetic(quick=True)
    assert cli.main(["bench", "--quick"]) == 0
    assert capsys.readouterr().out.strip() == bench.report(synthetic(quick=True))


def _finite_positive(figures: dict, keys, signed=()):
    for k in keys:
        v = figures[k]
        assert isinstance(v, float) and math.isfinite(v), k
        assert k in signed or v > 0, k


@pytest.mark.parametrize("part,args", [("closed_loop", (1,)), ("open_loop", (1,)),
                                       ("per_controller", (1,)), ("realtime", (0.1,))])
def test_cheap_parts_measure_their_figures(part, args):
    figures = getattr(bench, part)(*args)
    _finite_positive(figures, PARTS[part])
    if part == "closed_loop":
        assert figures["n_steps"] == 2000 and figures["integrator"] == "mjINT_RK4"
    if part == "realtime":
        assert figures["realtime_periods"] == 10 and figures["realtime_overruns"] >= 0


def test_recording_part_measures_its_figures(monkeypatch):
    # the fresh `a-axis run` processes are what makes this part slow: stood in for here
    ran = []

    def fake_run(cmd, **kw):
        ran.append(cmd)
        return subprocess.CompletedProcess(cmd, 0, b"", b"")
    monkeypatch.setattr(subprocess, "run", fake_run)
    figures = bench.recording(1, 1)
    _finite_positive(figures, PARTS["recording"], SIGNED)
    # the recording of the 10 s run holds 2001 rows of 8 plant/scene entities and more
    assert figures["recording_bytes"] > 300_000 and figures["cli_repetitions"] == 1
    assert len(ran) == 2 and ran[1][-2] == "--rrd" and "run" in ran[0]


def test_peak_memory_part_measures_its_figures():
    figures = bench.peak_memory(2.0)
    _finite_positive(figures, PARTS["peak_memory"])
    assert (figures["memory_short_s"], figures["memory_long_s"]) == (2.0, 20.0)
    # a Python process with numpy, MuJoCo and the twin: tens of MB, not kB or GB
    assert 20 < figures["memory_short_mb"] < 2000 and 20 < figures["memory_long_mb"] < 2000
    assert figures["memory_ratio"] == figures["memory_long_mb"] / figures["memory_short_mb"]


def test_peak_memory_is_the_childs_own_not_the_benchs():
    """ru_maxrss survives exec on Linux: a bench that had just run the sweep reported its own
    ~480 MB for every run. With 800 MB held here the child still measures tens of MB."""
    import numpy as np
    from twin.studies import bench_scale
    held = np.ones(100_000_000)          # 800 MB, touched
    mb = bench_scale.peak_rss_mb(0.5)
    assert held[-1] == 1.0
    assert 20 < mb < 400
