"""A finished run's outputs and exit status: metrics.json, timeseries.csv and scenario.toml
(and a recording), the summary it prints, and one line for what went wrong.

Exit status: 0 done; 2 bad input (nothing run, one line ``error: <file>: <where>: <why>``);
3 the simulation diverged (outputs still written); 4 an ``[expect]`` check failed; 5 the run
was stopped by SIGINT (Ctrl-C) or SIGTERM (outputs written up to the last finished control
period, status "interrupted"); 6 the controller failed while running (raised, or returned
something that is not a torque: one line ``controller failed: controller <Class> failed at
t = <s>: <error>``, outputs up to it written); 1 the outputs could not be written (one line
``error: <file>: cannot write (<why>)``).
"""

from __future__ import annotations

import contextlib
import sys

from twin.errors import ScenarioError

EXIT_OK, EXIT_WRITE, EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_EXPECT = 0, 1, 2, 3, 4
EXIT_INTERRUPTED = 5  # SIGINT/SIGTERM ended the run (outputs up to the last period written)
EXIT_CONTROLLER = 6   # the controller raised or returned a non-number (outputs up to it written)


def one_line(text: str) -> str:
    # the contract promises one line: a TOML or import error message may hold newlines
    return " ".join(str(text).split())


def fail(err: ScenarioError) -> int:
    print(f"error: {one_line(err.line())}", file=sys.stderr)
    return EXIT_BAD_INPUT


def cannot_write(e: OSError, where) -> int:
    """One line for an output that could not be written (a full disk, say): exit 1."""
    print(f"error: {one_line(e.filename or where)}: cannot write "
          f"({one_line(e.strerror or e)})", file=sys.stderr)
    return EXIT_WRITE


def write_outputs(sc, result, out, rrd, writing_rrd, extra_metrics=None, writer=None,
                  metrics=None) -> int:
    """A run's outputs as one set (twin.outputs.output_set): timeseries.csv, metrics.json,
    scenario.toml in ``out`` and the recording at ``rrd`` (``writing_rrd``: its writer),
    replaced together or not at all; then the summary and the run's exit status. ``writer``:
    the RunWriter a streamed run's windows went to (``result`` its last window), ``metrics``
    the run's metrics when they were streamed too (else computed from ``result``)."""
    from twin.core import metrics as metrics_mod
    from twin.outputs.files import RUN_FILES, write_run
    from twin.outputs.output_set import OutputSet

    met = metrics_mod.compute(result) if metrics is None else dict(metrics)
    met.update(extra_metrics or {})
    if writer is not None and metrics is None:   # the metrics of the last window held
        met["metrics_window_s"] = [float(result.t[0]), float(result.t[-1])]
    try:
        if writer is not None:  # a streamed run's set, written into its staging folder
            writer.finish(result, met)
        else:
            with OutputSet(out, RUN_FILES) as outputs:
                # the recording first: rerun encodes it in its own thread while the other
                # outputs are written (the block); it is finished into the set's staging
                with (writing_rrd(result, outputs.external(rrd)) if writing_rrd is not None
                      else contextlib.nullcontext()):
                    write_run(result, met, outputs)
                outputs.commit()
    except OSError as e:
        if writer is not None:
            writer.abort()
        return cannot_write(e, out)
    print_summary(result, met, out, rrd)
    if result.status == "interrupted":
        print(f"interrupted: {result.message}", file=sys.stderr)
        return EXIT_INTERRUPTED
    if result.status == "controller_failed":
        print(f"controller failed: {one_line(result.message)}", file=sys.stderr)
        return EXIT_CONTROLLER
    if result.status != "ok":
        print(f"diverged: {one_line(result.message)}", file=sys.stderr)
        return EXIT_DIVERGED
    failed = metrics_mod.check_expect(met, sc.expect)
    for line in failed:
        print(f"expect failed: {sc.source}: {line}", file=sys.stderr)
    return EXIT_EXPECT if failed else EXIT_OK


def fmt(v, unit=""):
    if v is None:
        return "n/a"
    return f"{v:.4g} {unit}".rstrip()


def print_summary(result, met, out, rrd) -> None:
    from twin.core.metrics import UNITS
    sc = result.scenario
    print(f"{sc.name}: {result.status}, {result.duration:g} s simulated in "
          f"{result.wall_time_s:.3f} s (real-time factor {fmt(met.get('real_time_factor'))})")
    for k in ("max_abs_error", "rms_error", "max_abs_speed_error", "chattering", "max_abs_torque"):
        print(f"  {k:20s} {fmt(met.get(k), UNITS[k])}")
    print(f"  outputs in {out}/" + (f", recording {rrd}" if rrd else ""))
