"""``a-axis sweep``: runs (the rest of) a sweep file's runs on Dask into results.csv and writes
its summary, tying together the sweep file (twin.studies.sweep_file), the execution (twin.studies.sweep_dask),
the results file and resume (twin.studies.sweep_results) and the summary (twin.studies.sweep_summary).

The folder's outputs: sweep.json and results.csv are the sweep's journal, written as it goes
(a row per finished run, appended, so that ``--resume`` runs only the rest: the documented
exception to "a set is replaced whole"); summary.md and figures/ are one set made from
results.csv when every row is in (twin.outputs.output_set). As soon as a sweep starts to
append, the old summary and figures are removed: they would describe other rows.

Exit status: 0 done (failed or diverged runs are rows, not a failure of the sweep); 2 bad input
(the sweep file, the command line, a results.csv that ``--resume`` cannot trust), nothing run;
1 the sweep stopped: its outputs could not be written (a full disk) or the cluster failed (a
lost scheduler, cancelled runs); 5 stopped by SIGINT/SIGTERM. Then every row written is
complete and ``--resume`` runs the rest.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

from twin import checks
from twin.outputs.output_set import OutputSet
from twin.outputs.report import EXIT_INTERRUPTED
from twin.studies.sweep_dask import ClusterFailure, Progress, dask_client, error_metrics, execute
from twin.studies.sweep_file import Sweep, load_sweep
from twin.studies.sweep_results import ResultsFile, check_same_sweep, make_row, write_meta
from twin.studies.sweep_summary import SUMMARY, write_summary

EXIT_STOPPED = 1


def run_sweep(sw: Sweep, out: Path, *, workers=None, scheduler=None, resume=False,
              progress_stream=None, client=None, figures=True) -> dict:
    """Run (the rest of) a sweep into ``out``; returns counts. ScenarioError on bad input,
    raised before anything is written; ClusterFailure or OSError stop it with every row
    written complete. ``figures``: the summary's figures/ too."""
    out = Path(out)
    meta_path, csv_path = out / "sweep.json", out / "results.csv"
    results = ResultsFile(sw, csv_path)
    if resume and csv_path.exists():
        check_same_sweep(sw, meta_path, csv_path)
        results.load()
        if results.stale:
            print(f"note: {len(results.stale)} rows of {csv_path} record a failure of the "
                  "cluster, not of their runs (an earlier version wrote them): those runs run "
                  "again", file=sys.stderr)
    n_pending = sw.n_runs - len(results.done)
    ran = 0
    with contextlib.ExitStack() as stack:
        if n_pending and client is None:      # connect first: a bad --scheduler writes nothing
            client = stack.enter_context(dask_client(scheduler, workers, sw.source))
        OutputSet(out, SUMMARY).retire(SUMMARY)     # it would describe other rows
        results.start(resume)
        write_meta(sw, meta_path)
        prog = Progress(sw.n_runs, len(results.done), progress_stream)
        t0 = time.perf_counter()

        def on_result(r, met):
            nonlocal ran
            results.append(make_row(sw, r, sw.values(r), met))
            ran += 1
            prog.update(met.get("status") != "ok")

        def tasks():
            """The pending runs' scenarios, made one at a time as they are submitted."""
            for r in range(sw.n_runs):
                if r in results.done:
                    continue
                try:
                    raw = sw.scenario_raw(sw.values(r))
                except Exception as e:   # these values do not make a scenario: the run's row
                    on_result(r, error_metrics(e))
                    continue
                yield r, raw

        try:
            if n_pending:
                execute(client, tasks(), on_result, prog.start)
            prog.close()
            results.finish()
        except KeyboardInterrupt:
            prog.close()
            print(f"sweep interrupted: {len(results.done)} of {sw.n_runs} rows kept in "
                  f"{csv_path}; rerun with --resume to run the rest", file=sys.stderr)
            raise
        except ClusterFailure:
            prog.close()
            results.finish()
            raise
        finally:
            results.close()
            prog.close()
        wall = time.perf_counter() - t0
    groups = write_summary(sw, csv_path, out, wall_time_s=wall, ran=ran, figures=figures)
    failed = sum(g.failures for g in groups.values())
    return {"runs": len(results.done), "ran": ran, "failed": failed, "wall_time_s": wall}


def _one_line(text) -> str:
    return " ".join(str(text).split())


def main(args) -> int:
    sw = load_sweep(args.sweep)
    out = checks.out_dir(args.out, Path("runs") / "sweeps" / sw.name,
                         ("results.csv", "sweep.json", "summary.md"), "--out", sw.source)
    checks.nonempty(args.scheduler, "--scheduler", sw.source)
    checks.workers(args.workers, "--workers", sw.source)
    csv_path = out / "results.csv"
    if not args.resume and csv_path.exists():
        print(f"note: replacing {csv_path} (use --resume to keep its rows)", file=sys.stderr)
    try:
        res = run_sweep(sw, out, workers=args.workers, scheduler=args.scheduler,
                        resume=args.resume, figures=not args.no_figures)
    except KeyboardInterrupt:     # run_sweep said what is kept
        return EXIT_INTERRUPTED
    except ClusterFailure as e:
        print(f"error: {sw.source}: sweep stopped, the cluster failed ({_one_line(e)}); the "
              f"finished rows are in {csv_path}: rerun with --resume to run the rest",
              file=sys.stderr)
        return EXIT_STOPPED
    except OSError as e:
        print(f"error: {_one_line(e.filename or out)}: cannot write "
              f"({_one_line(e.strerror or e)}); every row in {csv_path} is complete: free space "
              f"and rerun with --resume to run the rest", file=sys.stderr)
        return EXIT_STOPPED
    print(f"{sw.name}: {res['runs']} runs ({res['ran']} run now, {res['failed']} failed or "
          f"diverged) in {res['wall_time_s']:.1f} s; results in {out}/results.csv, "
          f"summary in {out}/summary.md")
    return 0
