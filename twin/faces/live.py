"""Live runs: a running twin streamed to Rerun (a spawned viewer, a running viewer or server, a
server of its own, a file, any of them at once), paced to the wall clock, stopped cleanly.

``LiveRun`` is the observer ``twin.core.runner.run`` calls after every control period (it is only
built for a live run: a plain run has none, so it does no logging work at all). It keeps the
period's rows and sends them in batches, when at least ``BATCH_S`` of wall time has passed
since the last batch (and once at the end): whole columns per entity through
``twin.outputs.recording.Recorder``, never a log call per physics step. With a ``Pacer`` it waits for
each period's wall-clock deadline; a stop request (``stop()``, the CLI's SIGINT/SIGTERM
handler) ends the run after the current period.

The rows of a period are the twin's physics rows of its last step (``Twin.rows``) and what
goes with them, computed here the way the run's Result has them: the reference and its rate
at the rows' times, the encoder value the controller saw (held over the period), the load
torque τ_lt = m g d cos θ + τ_cut − b θ̇ and the mesh loss power. The Result's final row (the
state at the end, the last input repeated) is sent from the Result when the run is over
(``finish``), so the stream holds exactly the Result's rows.
"""

from __future__ import annotations

import contextlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.stop import Stop, stopping  # noqa: F401  (Stop: the one stop policy, re-exported)

BATCH_S = 0.04          # s of wall time between batches at least (one control period at least)
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"   # rerun's local viewer / server
SPAWN_PORT = 9876


@dataclass
class Sinks:
    """Where a live run goes: ``spawn`` a local viewer; ``connect`` to a running viewer or
    server at this URL; ``serve`` a gRPC server of its own on this port; ``rrd`` a file."""

    spawn: bool = False
    connect: str | None = None
    serve: int | None = None
    rrd: Path | None = None

    @property
    def live(self) -> bool:
        return bool(self.spawn or self.connect or self.serve is not None)


def port_in_use(port: int) -> str | None:
    """Why a gRPC server could not listen on ``port`` (every interface), or None if it can:
    rerun's server sink does not report it (it only logs), so ``--serve`` asks first."""
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # as servers do: not
        try:                                                       # fooled by TIME_WAIT
            s.bind(("0.0.0.0", int(port)))
        except OSError as e:
            return e.strerror or str(e)
    return None


def open_recording(sinks: Sinks, blueprint, recording_id=None):
    """A RecordingStream sending to every sink of ``sinks`` (``blueprint`` the default
    layout); (stream, RrdFile or None, URI of the own server or None)."""
    import rerun as rr

    from twin.outputs.recording import RrdFile, new_recording

    rec = new_recording(recording_id)
    out = []
    uri = None
    if sinks.spawn:
        rec.spawn(port=SPAWN_PORT, connect=False)      # starts a viewer unless one listens
        out.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"))
    if sinks.connect:
        url = sinks.connect
        if not (sinks.spawn and url == f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"):
            out.append(rr.GrpcSink(url))
    if sinks.serve is not None:
        server = rr.GrpcServerSink(port=int(sinks.serve))     # every interface, as rerun's
        uri = server.uri.replace("//0.0.0.0:", "//127.0.0.1:")   # (the address to give)
        out.append(server)
    rrd = None
    if sinks.rrd is not None:
        stream = rec.binary_stream()
        rrd = RrdFile(sinks.rrd, stream)
        out.append(stream)
    try:
        rec.set_sinks(*out)
        rec.send_blueprint(blueprint, make_active=False, make_default=True)
    except BaseException:
        if rrd is not None:
            rrd.discard()
        raise
    return rec, rrd, uri


class LiveRun:
    """The observer of one live run (see the module docstring): ``rec`` the RecordingStream
    (or None: pacing only), ``pacer`` a ``twin.faces.realtime.Pacer`` (or None), ``rrd`` the
    RrdFile the stream also fills (finished by the caller)."""

    def __init__(self, prep, rec=None, pacer=None, rrd=None, batch_s: float = BATCH_S):
        self.prep, self.rec, self.pacer, self.rrd = prep, rec, pacer, rrd
        self.batch_s = batch_s
        self.stop_requested = False
        self.recorder = None
        if rec is not None:
            from twin.outputs.recording import Recorder
            ctrl = prep.controller
            names = tuple(getattr(ctrl, "signals", ()) or ())
            units = dict(zip(names, getattr(ctrl, "units", ()) or ()))
            self.sig_names = names
            self.ctrl_plots = plots_of(prep)
            der = prep.plant.derived
            self.recorder = Recorder(rec, prep.plant.full_model, der.i_b, der.i_wg,
                                     self.ctrl_plots, units)
            self.recorder.start(prep.scenario.name)
        self._reset_batch()
        self.last_send = None
        self.started = False

    def _reset_batch(self):
        self.rows, self.tc, self.thm, self.cmd, self.sig = [], [], [], [], []

    def stop(self, *_):
        """Ask the run to end after the current control period (a signal handler)."""
        self.stop_requested = True

    # -- the observer ---------------------------------------------------------------------
    def __call__(self, twin, obs, tau_cmd: float, sig) -> bool:
        """After a control period (``obs``: what the controller saw, ``tau_cmd`` its output,
        ``sig`` its internal signals or None); True asks the run to stop."""
        if not self.started:
            self.started = True
            self.twin = twin
            self.last_send = time.perf_counter()
            if self.pacer is not None:
                self.pacer.start(obs.t)
        if self.recorder is not None:
            self.rows.append(twin.rows())
            self.tc.append(obs.t)
            self.thm.append(obs.measurement.theta)
            self.cmd.append(tau_cmd)
            self.sig.append(sig)
            if time.perf_counter() - self.last_send >= self.batch_s:
                self.flush()
        if self.pacer is not None:
            self.pacer.wait(twin.time, lambda: self.stop_requested)
        return self.stop_requested

    def flush(self) -> None:
        """Send the rows kept since the last batch."""
        self.last_send = time.perf_counter()
        if not self.tc:
            return
        rows = self.rows
        n_per = [len(r["t"]) for r in rows]
        cols = {k: np.concatenate([r[k] for r in rows]) for k in
                ("t", "theta", "theta_dot", "tau_m", "mode")}
        cols["theta_meas"] = np.repeat(np.asarray(self.thm, dtype=float), n_per)
        self._derive(cols)
        self.recorder.plant(cols)
        values = {"tau_cmd": np.asarray(self.cmd, dtype=float)}
        if self.sig_names and self.sig[0] is not None:
            S = np.asarray(self.sig, dtype=float).reshape(len(self.sig), len(self.sig_names))
            values.update({nm: S[:, j] for j, nm in enumerate(self.sig_names)})
        self.recorder.control(np.asarray(self.tc), values)
        self._reset_batch()

    def _derive(self, cols: dict) -> None:
        """The reference, load torque and mesh loss of the rows, as the Result has them."""
        tw = self.twin
        plant = tw.plant
        der, gear = plant.derived, plant.gear
        t, th, w = cols["t"], cols["theta"], cols["theta_dot"]
        ref, ref_dot, _ = tw.task.setpoint(t)
        cols["theta_ref"], cols["theta_ref_dot"] = ref, ref_dot
        # the cutting torque by time, not by row index: a batch may span a live twin's windows
        tlt = tw.load_torque(th, w, tw.task.cutting_torque(t))
        cols["tau_load"] = tlt
        cols["p_loss"] = gear.loss_power(cols["mode"], w, der.i_b * cols["tau_m"], tlt)

    def finish(self, result) -> None:
        """The last batch and the Result's final row (the state at the end)."""
        if self.recorder is None:
            return
        self.flush()
        if len(result.t):
            last = {k: np.asarray(getattr(result, k))[-1:] for k in
                    ("t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "theta_meas",
                     "tau_m", "mode", "tau_load", "p_loss")}
            self.recorder.plant(last)


# --------------------------------------------------------------------------- the command

def _serve_until_stopped(uri: str) -> None:
    """Keep the run's own server up (viewers may still connect) until SIGINT or SIGTERM."""
    print(f"still serving the run at {uri}: Ctrl-C to stop", file=sys.stderr, flush=True)
    with stopping() as stop:
        while not stop.wait(3600.0):
            pass


@contextlib.contextmanager
def _closing(rrd, rec, before=None, path=None):
    """``writing_rrd``'s contract for a file filled while the run went: finished and renamed
    to ``path`` (the output set's staged file; default its own) on leaving the block (after
    ``before()``), removed if the block fails."""
    if path is not None:
        rrd.path = Path(path)
    try:
        yield rrd.path
        if before is not None:
            before()
    except BaseException:
        rrd.discard()
        rec.disconnect()
        raise
    rrd.close(rec)


def plots_of(prep):
    """The controller's plots (``twin.outputs.recording.plots``) of a prepared run."""
    from twin.outputs.recording import plots
    ctrl = prep.controller
    names = tuple(getattr(ctrl, "signals", ()) or ())
    units = dict(zip(names, getattr(ctrl, "units", ()) or ()))
    return plots(names, units, True)


def cli_run(sc, prep, out, rrd, writing_rrd, sinks: Sinks, realtime, progress,
            write_outputs, sink=None) -> int:
    """``a-axis run`` with live sinks and/or ``--realtime``: the run streamed and paced, its
    outputs written by ``write_outputs`` (the CLI's), with the lateness in metrics.json."""
    from twin.faces.realtime import Pacer
    from twin.core.runner import run

    pacer = Pacer(realtime) if realtime is not None else None
    rec = rrd_file = uri = None
    if sinks.live:
        from twin.outputs.recording import blueprint, layout
        try:
            rec, rrd_file, uri = open_recording(sinks, blueprint(layout(plots_of(prep))))
        except (RuntimeError, ValueError, OSError) as e:   # e.g. the port is taken
            what = "--serve" if sinks.serve is not None else (
                "--spawn" if sinks.spawn else "--connect")
            print(f"error: {what}: cannot stream ({' '.join(str(e).split())})",
                  file=sys.stderr)
            return 2
        if uri:
            print(f"serving the run at {uri}", file=sys.stderr, flush=True)
    observer = LiveRun(prep, rec, pacer, rrd_file)
    with stopping(observer.stop):      # the banner once Ctrl-C does what it says
        if pacer is not None:
            print(f"{sc.name}: running at {pacer.factor:g} × real time "
                  f"({sc.sim.duration:g} s simulated); Ctrl-C stops it", file=sys.stderr,
                  flush=True)
        result = run(prep, progress=progress, observer=observer, sink=sink)
    observer.finish(result)
    extra = pacer.metrics() if pacer is not None else {}
    serve = (lambda: _serve_until_stopped(uri)) if uri and not observer.stop_requested \
        else None
    if rrd_file is not None:   # finished once the other outputs are written (and served)
        return write_outputs(sc, result, out, rrd,
                             lambda r, p: _closing(rrd_file, rec, serve, p), extra)
    code = write_outputs(sc, result, out, rrd, writing_rrd, extra)
    if rec is not None:
        from twin.outputs.recording import FLUSH_TIMEOUT_S, disconnect
        with contextlib.suppress(Exception):   # an unreachable viewer: nothing to do
            rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        if serve is not None:
            serve()
        disconnect(rec, FLUSH_TIMEOUT_S)
    return code


def live_run(scenario, controller=None, *, spawn: bool = False, connect: str | None = None,
             serve: int | None = None, rrd=None, realtime: float | None = None,
             recording_id=None):
    """Run a scenario (a Scenario, a dict or a path) streamed live and/or paced, from Python:
    ``spawn`` a viewer, ``connect`` to a viewer or server (``True``: rerun's local address),
    ``serve`` a gRPC server on this port (it stops when the run ends), ``rrd`` also write
    the stream to this file; ``realtime`` the pacing factor. SIGINT/SIGTERM (in the main
    thread) end it after the current control period (status "interrupted").

    Returns (Result, lateness metrics of the pacing or None).
    """
    from twin.faces.realtime import Pacer
    from twin.outputs.recording import blueprint, layout
    from twin.core.runner import prepare, run

    prep = prepare(scenario, controller)
    sinks = Sinks(spawn=spawn, connect=DEFAULT_URL if connect is True else connect,
                  serve=serve, rrd=Path(rrd) if rrd is not None else None)
    pacer = Pacer(realtime) if realtime is not None else None
    rec = rrd_file = None
    if sinks.live:
        rec, rrd_file, _ = open_recording(sinks, blueprint(layout(plots_of(prep))),
                                          recording_id)
    observer = LiveRun(prep, rec, pacer, rrd_file)
    try:
        with stopping(observer.stop):
            result = run(prep, observer=observer)
        observer.finish(result)
    except BaseException:
        if rrd_file is not None:
            rrd_file.discard()
        raise
    if rec is not None:
        if rrd_file is not None:
            rrd_file.close(rec)
        else:
            from twin.outputs.recording import FLUSH_TIMEOUT_S, disconnect
            with contextlib.suppress(Exception):
                rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            disconnect(rec, FLUSH_TIMEOUT_S)
    elif sinks.rrd is not None:
        from twin.outputs.recording import write_rrd
        write_rrd(result, sinks.rrd, recording_id=recording_id)
    return result, (pacer.metrics() if pacer is not None else None)
