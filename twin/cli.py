"""The ``a-axis`` command line (docs/formats.md): the parser, ``a-axis run``, and the other
commands handed to their modules. The exit statuses are twin.outputs.report' (re-exported here)."""

from __future__ import annotations

import contextlib
import importlib
import io
import math
import os
import sys
import time
import warnings
from pathlib import Path

from twin import checks
from twin.arguments import DEFAULT_VIEWER, build_parser
from twin.errors import ScenarioError
from twin.outputs.files import RUN_FILES
from twin.outputs.report import (EXIT_BAD_INPUT, EXIT_CONTROLLER, EXIT_DIVERGED,  # noqa: F401
                          EXIT_EXPECT, EXIT_INTERRUPTED, EXIT_OK, EXIT_WRITE, cannot_write,
                          fail, one_line, write_outputs)
from twin.stop import stopping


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


def cmd_frf(args) -> int:
    from twin.studies.frf import main as frf_main
    return frf_main(args)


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


COMMANDS = {"run": cmd_run, "serve": cmd_serve, "fmu": cmd_fmu, "reproduce": cmd_reproduce,
            "scenarios": cmd_scenarios, "sweep": cmd_sweep, "tune": cmd_tune,
            "bench": cmd_bench, "identify": cmd_identify, "excite": cmd_excite,
            "frf": cmd_frf}


class StdoutFailed(Exception):
    """stdout could not be written (``> /dev/full``, a closed pipe); not an OSError, so that
    no command takes it for one of its outputs."""

    def __init__(self, errno_: int | None, strerror: str | None):
        super().__init__(strerror)
        self.errno, self.strerror = errno_, strerror


class _GuardedStdout:
    """sys.stdout while a command runs: a failing write or flush is a StdoutFailed (told
    apart from the command's own outputs)."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        try:
            return self._stream.write(text)
        except OSError as e:
            raise StdoutFailed(e.errno, e.strerror) from None

    def flush(self):
        try:
            self._stream.flush()
        except OSError as e:
            raise StdoutFailed(e.errno, e.strerror) from None

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _stdout_failed(e: StdoutFailed, stream) -> int:
    """One line on stderr; what is still buffered goes nowhere (else the interpreter would
    report it again, with a traceback, at exit)."""
    print(f"error: <stdout>: cannot write ({one_line(e.strerror or e)})", file=sys.stderr)
    with contextlib.suppress(OSError, ValueError, AttributeError, io.UnsupportedOperation):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, stream.fileno())
        os.close(devnull)
    return EXIT_WRITE


def main(argv=None) -> int:
    """``a-axis``: every command under the one stop policy (twin.stop): SIGINT and SIGTERM
    alike; numpy's overflow warnings silenced (a run that overflows says so in one line,
    ``diverged: ...``); stdout that cannot be written is one line, exit 1."""
    import numpy as np

    from twin.stop import interrupting
    warnings.formatwarning = _warning_line
    args = build_parser().parse_args(argv)
    stream = sys.stdout
    sys.stdout = _GuardedStdout(stream)
    code = None
    try:
        with interrupting(), np.errstate(over="ignore", invalid="ignore"):
            code = _dispatch(args)
            sys.stdout.flush()
    except StdoutFailed as e:
        failed = _stdout_failed(e, stream)
        code = failed if code in (None, EXIT_OK) else code
    finally:
        sys.stdout = stream
    return code


def _dispatch(args) -> int:
    try:
        return COMMANDS[args.command](args)
    except ScenarioError as e:
        return fail(e)
    except KeyboardInterrupt:
        print("interrupted: stopped by SIGINT/SIGTERM before anything was written",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as e:      # one a command did not expect: still one line
        return cannot_write(e, args.command)


if __name__ == "__main__":
    sys.exit(main())
