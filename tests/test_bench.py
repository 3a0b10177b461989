"""``a-axis bench``: it runs and reports every figure with its unit (no timing is asserted:
speed is measured by the benchmark, never by a test)."""

from __future__ import annotations

import json
import math

from twin import bench, cli


def test_bench_quick_reports_every_figure(capsys):
    assert cli.main(["bench", "--quick", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    for key in ("real_time_factor", "overhead_ratio", "steps_per_second",
                "open_loop_steps_per_second", "recording_wall_time_s", "recording_vs_run",
                "recording_vs_simulate", "cli_run_wall_time_s", "cli_run_rrd_wall_time_s",
                "cli_recording_overhead", "twin_step_us_per_period", "run_us_per_period",
                "twin_step_vs_run", *(f"{n}_overhead_ratio" for n in bench.CONTROLLER_RUNS)):
        assert isinstance(r[key], float) and math.isfinite(r[key]), key
        assert key == "cli_recording_overhead" or r[key] > 0, key
    # the recording of the 10 s run holds 2001 rows of 8 plant/scene entities and more
    assert r["recording_bytes"] > 300_000
    assert r["cli_repetitions"] == 2 and r["n_steps"] == 2000
    text = bench.report(r)
    assert "write_rrd" in text and "% of runner.run" in text and "a-axis run, --rrd" in text
