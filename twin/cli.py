"""The ``a-axis`` command line (docs/formats.md): the parser, ``a-axis run``, and the other
commands handed to their modules. The exit statuses are twin.outputs.report' (re-exported here)."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import os
import sys
import time
import warnings
from pathlib import Path

from twin import checks
from twin.errors import ScenarioError
from twin.outputs.files import RUN_FILES
from twin.outputs.report import (EXIT_BAD_INPUT, EXIT_CONTROLLER, EXIT_DIVERGED,  # noqa: F401
                          EXIT_EXPECT, EXIT_INTERRUPTED, EXIT_OK, EXIT_WRITE, cannot_write,
                          fail, one_line, write_outputs)
from twin.stop import stopping

DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"   # rerun's local viewer / server

def _warning_line(message, category, filename, lineno, line=None):
    return f"warning: {message}\n"


def _user_controller(cls, spec: str, sc):
    """Build ``cls(nominal=..., dt=..., **[controller] parameters)``; ScenarioError if it fails."""
    from twin.core.plant import MODEL_XML, Plant
    from twin.core.runner import default_plant, nominal_plant
    src = sc.source
    try:
        plant = Plant(sc.plant) if sc.controller.nominal == "plant" else \
            default_plant(str(MODEL_XML))
    except ValueError as e:
        raise ScenarioError("plant", str(e), src) from None
    try:
        return cls(nominal=nominal_plant(plant), dt=sc.sim.dt_control, **sc.controller.params)
    except Exception as e:  # whatever user code raises while checking its parameters
        key = getattr(e, "key", None)
        raise ScenarioError("controller" + (f".{key}" if key else ""),
                            f"{spec}: {type(e).__name__}: {e}", src) from None


def load_user_controller(spec: str, source: str):
    """``module:Class`` → the class (the module is imported from the current directory too)."""
    if ":" not in spec:
        raise ScenarioError("--controller", f"expected module:Class, got {spec!r}", source)
    mod_name, cls_name = spec.split(":", 1)
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        mod = importlib.import_module(mod_name)
    except Exception as e:  # an import error in user code is bad input, shown in one line
        raise ScenarioError("--controller", f"cannot import {mod_name!r}: {e}", source) from None
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise ScenarioError("--controller", f"module {mod_name!r} has no {cls_name!r}", source)
    return cls


def cmd_run(args) -> int:
    from twin.core.runner import run

    # Warnings raised while checking (e.g. an energy-creating mesh) are shown only once the
    # input is accepted: bad input gets its one error line and nothing else.
    with warnings.catch_warnings(record=True) as caught:
        checked = _check_run(args)
    if isinstance(checked, ScenarioError):
        return fail(checked)
    for w in caught:
        warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    sc, prep, out, rrd, writing_rrd, sinks = checked
    progress = _tty_progress(sc.name, sc.sim.duration)
    if math.isinf(sc.sim.duration):       # a live twin: rows streamed to disk as it runs
        return _run_unbounded(sc, prep, out, sinks, args.realtime, progress)
    if sinks.live or args.realtime is not None:
        from twin.faces import live
        return live.cli_run(sc, prep, out, rrd, writing_rrd, sinks, args.realtime, progress,
                            write_outputs)
    from twin.core import twin as plant_twin
    if rrd is None and sc.sim.n_steps > plant_twin.WINDOW_PERIODS * sc.sim.n_sub:
        return _run_streamed(sc, prep, out, progress)
    with stopping() as stop:      # SIGINT/SIGTERM end the run after the current period
        result = run(prep, progress=progress, observer=stop)
    return write_outputs(sc, result, out, rrd, writing_rrd)


def _run_streamed(sc, prep, out, progress) -> int:
    """A run longer than one window of the twin: its rows go to timeseries.csv a window at a
    time and its metrics are taken window by window (twin.core.metrics.Stream), so memory does
    not grow with the run's length."""
    from twin.core.metrics import Stream
    from twin.core.runner import run
    from twin.outputs.files import RunWriter
    try:
        writer = RunWriter(out)
    except OSError as e:
        return cannot_write(e, out)
    stream = Stream(sc)

    def sink(part):
        stream.add(part)
        writer.add(part)
    try:
        with stopping() as stop:
            result = run(prep, progress=progress, observer=stop, sink=sink)
        met = stream.finish(result)
    except OSError as e:       # a window could not be written (a full disk, say)
        writer.abort()
        return cannot_write(e, out)
    except BaseException:
        writer.abort()
        raise
    return write_outputs(sc, result, out, None, None, writer=writer, metrics=met)


def _run_unbounded(sc, prep, out, sinks, realtime, progress) -> int:
    """``sim.duration = inf`` (with --realtime): until Ctrl-C/SIGTERM; timeseries.csv grows a
    window at a time in the run's output set (twin.outputs.files.RunWriter), memory holds one
    window."""
    import functools

    from twin.faces import live
    from twin.outputs.files import RunWriter
    try:
        writer = RunWriter(out)
    except OSError as e:
        return cannot_write(e, out)
    try:
        return live.cli_run(sc, prep, out, None, None, sinks, realtime, progress,
                            functools.partial(write_outputs, writer=writer), sink=writer.add)
    except OSError as e:       # a window could not be written (a full disk, say)
        writer.abort()
        return cannot_write(e, out)
    except BaseException:
        writer.abort()
        raise


def _tty_progress(name: str, duration: float):
    """A progress line on a terminal (nothing when stderr is a file or a pipe)."""
    if not sys.stderr.isatty() or math.isinf(duration):
        return None
    start = time.perf_counter()

    def show(fraction: float) -> None:
        wall = time.perf_counter() - start
        if wall < 0.5 and fraction < 1.0:   # short runs stay silent
            return
        eta = wall * (1 - fraction) / fraction if fraction > 0 else float("nan")
        end = "\n" if fraction >= 1.0 else ""
        print(f"\r{name}: {fraction * duration:8.2f} / {duration:g} s simulated "
              f"({fraction:4.0%}), ETA {eta:5.1f} s", end=end, file=sys.stderr, flush=True)
    return show


def _check_run(args):
    """Everything a run needs, checked before it starts; a ScenarioError is returned."""
    from twin.core.runner import prepare
    from twin.core.scenario import load_scenario

    try:
        sets = list(args.set) + ([f"sim.duration={args.duration}"]
                                 if args.duration is not None else [])
        sc = load_scenario(args.scenario, sets)
        src = sc.source
        if math.isinf(sc.sim.duration):
            if args.realtime is None:
                raise ScenarioError("sim.duration", "inf (a twin that runs until stopped) "
                                    "needs --realtime", src)
            if args.rrd is not None:
                raise ScenarioError("--rrd", "a recording of an unbounded run would grow "
                                    "without bound: stream it (--connect, --serve) instead",
                                    src)
        controller = None
        if args.controller:
            cls = load_user_controller(args.controller, src)
            controller = _user_controller(cls, args.controller, sc)
        prep = prepare(sc, controller)
        checks.nonempty(args.rrd, "--rrd", src)
        out = checks.out_dir(args.out, Path("runs") / sc.name, RUN_FILES, "--out", src)
        rrd = checks.out_file(args.rrd, "--rrd", src)
        writing_rrd = None
        sinks = _sinks(args, rrd, src)
        if rrd is not None:
            try:  # before the run: a missing recorder must not cost the run
                from twin.outputs.recording import writing_rrd
            except ImportError as e:
                raise ScenarioError("--rrd", f"Rerun recording is not available ({e})",
                                    src) from None
    except ScenarioError as e:
        return e
    return sc, prep, out, rrd, writing_rrd, sinks


def _sinks(args, rrd, src):
    """The live options of ``a-axis run``, checked (twin.faces.live.Sinks); ScenarioError if bad."""
    from twin.faces.live import Sinks
    checks.factor(args.realtime, "--realtime", src)
    url = checks.rerun_url(args.connect, "--connect", src,
                           reachable=not (args.spawn and args.connect == DEFAULT_VIEWER))
    if args.serve is not None:
        checks.port(args.serve, "--serve", src)
        from twin.faces.live import port_in_use
        busy = port_in_use(args.serve)
        if busy:
            raise ScenarioError("--serve", f"cannot listen on port {args.serve} ({busy})", src)
    return Sinks(spawn=bool(args.spawn), connect=url, serve=args.serve, rrd=rrd)


def cmd_serve(args) -> int:
    from twin.faces.serve import main as serve_main
    return serve_main(args)


def cmd_fmu(args) -> int:
    from twin.faces.fmu import main as fmu_main
    return fmu_main(args)


def cmd_identify(args) -> int:
    from twin.studies.identify_report import main as identify_main
    return identify_main(args)


def cmd_excite(args) -> int:
    from twin.studies.excite import main as excite_main
    return excite_main(args)


def cmd_reproduce(args) -> int:
    from twin.studies.reproduce import main as reproduce_main
    return reproduce_main(args)


def cmd_sweep(args) -> int:
    from twin.studies.sweep import main as sweep_main
    return sweep_main(args)


def cmd_tune(args) -> int:
    from twin.studies.tune import main as tune_main
    return tune_main(args)


def cmd_bench(args) -> int:
    from twin.studies.bench import main as bench_main
    return bench_main(args)


def cmd_scenarios(args) -> int:
    from twin.catalog import main as catalog_main
    try:
        return catalog_main(args)
    except OSError as e:   # after the checks (a full disk, say): each file is whole or absent
        return cannot_write(e, args.copy)


class Parser(argparse.ArgumentParser):
    """Command-line mistakes are bad input too: one line, exit 2 (not argparse's usage block).
    The tools' command lines (tools/*.py) use it as well."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"error: {self.prog}: command line: {one_line(message)} "
                                  f"(see {self.prog} --help)\n")


def _sets(p, help="override a scenario value (repeatable)"):
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help=help)


def _add_run(sub) -> None:
    r = sub.add_parser("run", help="run one scenario")
    r.add_argument("scenario", help="scenario TOML file")
    r.add_argument("--out", help="output directory (default runs/<name>/)")
    r.add_argument("--rrd", help="also write a Rerun recording to this file")
    _sets(r)
    r.add_argument("--duration", metavar="SECONDS",
                   help="simulated time (s), as --set sim.duration=...; inf: a twin that runs "
                        "until stopped (Ctrl-C), with --realtime")
    r.add_argument("--controller", metavar="MODULE:CLASS",
                   help="use your own controller class instead of [controller].kind; it is "
                        "built as CLASS(nominal=..., dt=..., **[controller] parameters)")
    lv = r.add_argument_group("live runs (Rerun) and real time")
    lv.add_argument("--spawn", action="store_true",
                    help="start a Rerun viewer and stream the run to it while it goes")
    lv.add_argument("--connect", nargs="?", const=DEFAULT_VIEWER, metavar="URL",
                    help="stream to a running Rerun viewer or server (default "
                         f"{DEFAULT_VIEWER})")
    lv.add_argument("--serve", nargs="?", const=9876, type=int, metavar="PORT",
                    help="host a Rerun gRPC server viewers connect to (default port 9876; "
                         "after the run it keeps serving until Ctrl-C)")
    lv.add_argument("--realtime", nargs="?", const=1.0, type=float, metavar="FACTOR",
                    help="pace simulated time to the wall clock (1 real time, 0.5 half "
                         "speed); metrics.json reports the lateness")
    r.set_defaults(func=cmd_run)


def _add_serve(sub) -> None:
    sv = sub.add_parser("serve", help="serve one scenario's twin over OPC UA")
    sv.add_argument("scenario", help="scenario TOML file")
    sv.add_argument("--endpoint", default="opc.tcp://127.0.0.1:4840/a-axis/",
                    help="opc.tcp://HOST:PORT/PATH to listen on (default %(default)s)")
    sv.add_argument("--realtime", nargs="?", const=1.0, type=float, metavar="FACTOR",
                    help="pace the twin: FACTOR simulated s per wall s (default 1; without "
                         "--realtime: lockstep, clocked by Step(n))")
    sv.add_argument("--out", help="output directory, written when the server stops "
                                  "(default runs/<name>/)")
    sv.add_argument("--rrd", help="also write a Rerun recording to this file")
    _sets(sv)
    sv.add_argument("--user", help="user name clients must log in with")
    sv.add_argument("--password-file", help="file holding the password (default: the "
                                            "A_AXIS_OPCUA_PASSWORD environment variable)")
    sv.add_argument("--require-auth", action="store_true",
                    help="require a login even on a loopback address (always required on "
                         "any other)")
    sv.set_defaults(func=cmd_serve)


def _add_fmu_reproduce_scenarios(sub) -> None:
    fm = sub.add_parser("fmu", help="build an FMI 2.0 co-simulation FMU of a scenario's plant")
    fm.add_argument("scenario", help="scenario TOML file")
    fm.add_argument("-o", "--output", default="AAxis.fmu", help="FMU file (default %(default)s)")
    fm.add_argument("--with-controller", action="store_true",
                    help="embed the scenario's controller: input x_d instead of tau_m")
    _sets(fm)
    fm.set_defaults(func=cmd_fmu)

    rp = sub.add_parser("reproduce", help="run the paper's experiments and compare")
    rp.add_argument("--out", default="runs/reproduce", help="output directory")
    rp.add_argument("--no-rrd", action="store_true", help="skip the Rerun recordings")
    _sets(rp, "override a value in every run, e.g. sim.duration=3 for a quick look")
    rp.set_defaults(func=cmd_reproduce)

    sc = sub.add_parser("scenarios", help="list the shipped scenario files, or copy them out")
    sc.add_argument("--copy", metavar="DIR", help="copy them into DIR (paper/, examples/, "
                                                  "sweeps/) to edit and run")
    sc.add_argument("--force", action="store_true", help="overwrite files already in DIR")
    sc.set_defaults(func=cmd_scenarios)


def _add_sweep(sub) -> None:
    s = sub.add_parser("sweep", help="run many scenarios (Dask)")
    s.add_argument("sweep", help="sweep TOML file")
    s.add_argument("--scheduler", help="address of a running Dask scheduler")
    s.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    s.add_argument("--out", help="output directory (default runs/sweeps/<name>/)")
    s.add_argument("--resume", action="store_true", help="run only the rows not yet in results.csv")
    s.set_defaults(func=cmd_sweep)


def _add_tune(sub) -> None:
    t = sub.add_parser("tune", help="search controller parameters (optuna TPE on Dask)")
    t.add_argument("scenario", help="scenario TOML file")
    t.add_argument("--params", required=True, metavar="NAME[,NAME...]",
                   help="the [controller] parameters to tune, e.g. kp,ki,kd")
    t.add_argument("--range", action="append", default=[], metavar="NAME=LO:HI[:log]",
                   help="search range of a parameter (default: the controller's declaration, "
                        "or decades around its default); repeatable")
    t.add_argument("--robust", metavar="SWEEP.toml",
                   help="score each trial on the sweep's perturbed plants (p95 of max |e|)")
    t.add_argument("--draws", type=int, help="with --robust: use the sweep's first N draws")
    t.add_argument("--trials", type=int, default=60, help="trials in the study (default 60)")
    t.add_argument("--seed", type=int, default=0, help="sampler seed (default 0)")
    t.add_argument("--objective", default="pareto", choices=("pareto", "weighted"),
                   help="pareto: error and chattering (default); weighted: log10(error) + "
                        "WEIGHT*log10(chattering)")
    t.add_argument("--weight", type=float, default=0.1,
                   help="weight of log10(chattering) in the weighted objective (default 0.1)")
    t.add_argument("--max-chattering", type=float, metavar="NM_PER_S",
                   help="pick the best among trials with chattering <= this (Nm/s)")
    t.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    t.add_argument("--scheduler", help="address of a running Dask scheduler")
    t.add_argument("--out", help="output directory (default runs/tune/<name>/)")
    _sets(t)
    t.add_argument("--resume", action="store_true", help="continue the study in --out")
    t.set_defaults(func=cmd_tune)


def _add_bench_identify_excite(sub) -> None:
    b = sub.add_parser("bench", help="print the performance figures")
    b.add_argument("--json", action="store_true", help="one JSON object on stdout")
    b.add_argument("--quick", action="store_true", help="fewer repetitions")
    b.set_defaults(func=cmd_bench)

    i = sub.add_parser("identify", help="fit plant parameters to a machine's log")
    i.add_argument("log", help="CSV with a header: t (s), tau_m (Nm), theta (rad) [, theta_dot]")
    i.add_argument("--fit", metavar="NAMES",
                   help="comma-separated parameters to fit (default mu,J_s,load_mass,viscous)")
    i.add_argument("--base", metavar="SCENARIO.toml",
                   help="scenario whose [plant] gives the values not fitted (default: the model)")
    i.add_argument("--out", help="output directory (default runs/identify/<log name>/)")
    i.add_argument("--window", type=float, metavar="S",
                   help="multiple-shooting window length in s (default 1)")
    i.set_defaults(func=cmd_identify)

    e = sub.add_parser("excite", help="write an identification experiment (open-loop torque)")
    e.add_argument("--duration", type=float, default=20.0, help="s (default 20)")
    e.add_argument("--out", required=True, metavar="FILE.toml", help="scenario file to write")
    e.add_argument("--base", metavar="SCENARIO.toml",
                   help="design with this scenario's [plant] (default: the model)")
    e.set_defaults(func=cmd_excite)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="a-axis", description="Digital twin of the A-axis of a "
                                          "five-axis CNC milling head (Zhao, Shi & Huang 2016).")
    sub = p.add_subparsers(dest="command", required=True)
    for add in (_add_run, _add_serve, _add_fmu_reproduce_scenarios, _add_sweep, _add_tune,
                _add_bench_identify_excite):
        add(sub)
    return p


def _stdout_failed(e: OSError) -> int:
    """stdout could not be written (``> /dev/full``): one line on stderr; what is still
    buffered goes nowhere (else the interpreter would report it again at exit)."""
    print(f"error: <stdout>: cannot write ({one_line(e.strerror or e)})", file=sys.stderr)
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    return EXIT_WRITE


def main(argv=None) -> int:
    """``a-axis``: every command under the one stop policy (twin.stop): SIGINT and SIGTERM
    alike; numpy's overflow warnings silenced (a run that overflows says so in one line,
    ``diverged: ...``)."""
    import numpy as np

    from twin.stop import interrupting
    warnings.formatwarning = _warning_line
    args = build_parser().parse_args(argv)
    with interrupting(), np.errstate(over="ignore", invalid="ignore"):
        try:
            code = args.func(args)
        except ScenarioError as e:
            code = fail(e)
        except KeyboardInterrupt:
            print("interrupted: stopped by SIGINT/SIGTERM before anything was written",
                  file=sys.stderr)
            code = EXIT_INTERRUPTED
        except OSError as e:      # one a command did not expect: still one line
            if _stdout_broken():
                return _stdout_failed(e)
            code = cannot_write(e, args.command)
        try:
            sys.stdout.flush()
        except OSError as e:
            failed = _stdout_failed(e)
            return failed if code == EXIT_OK else code
    return code


def _stdout_broken() -> bool:
    try:
        sys.stdout.flush()
    except OSError:
        return True
    return False


if __name__ == "__main__":
    sys.exit(main())
