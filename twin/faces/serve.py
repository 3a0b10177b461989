"""``a-axis serve``: the command line checked, the OPC UA server (twin.faces.opcua) run until
SIGINT/SIGTERM, and the run's outputs written as a run's. A run longer than one window of
the twin streams its rows into the output set's staging folder a window at a time
(twin.outputs.files.RunWriter, as an unbounded ``a-axis run``): memory holds one window."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from twin import checks
from twin.errors import ScenarioError
from twin.outputs.files import RUN_FILES
from twin.outputs.report import EXIT_BAD_INPUT, cannot_write, fail, one_line, write_outputs

PASSWORD_ENV = "A_AXIS_OPCUA_PASSWORD"


def _path(value, flag: str, src) -> Path | None:
    return Path(checks.input_file(value, flag, src)) if value is not None else None


class Windows:
    """The full windows of a served run, streamed into ``out``'s staging folder (a RunWriter,
    made at the first window) and into the run's metrics (twin.core.metrics.Stream); a Reset
    drops them (the run written is the one since)."""

    def __init__(self, out: Path, scenario):
        self.out, self.scenario = out, scenario
        self.writer = self.stream = None

    def add(self, part) -> None:
        from twin.core.metrics import Stream
        from twin.outputs.files import RunWriter
        if self.writer is None:
            self.writer, self.stream = RunWriter(self.out), Stream(self.scenario)
        self.stream.add(part)
        self.writer.add(part)

    def metrics(self, last) -> dict | None:
        """The whole run's metrics (``last`` its last window), None if it fit one window."""
        return self.stream.finish(last) if self.stream is not None else None

    def reset(self) -> None:
        if self.writer is not None:
            self.writer.abort()
        self.writer = self.stream = None


def check(args):
    """The scenario, server and outputs of ``a-axis serve``, checked; a ScenarioError returned."""
    from twin.core.runner import prepare
    from twin.core.scenario import load_scenario
    try:
        sc = load_scenario(args.scenario, args.set)
        src = sc.source
        try:
            from twin.faces import opcua
        except ImportError as e:
            raise ScenarioError("serve", f"the OPC UA server needs asyncua ({e}): "
                                "pip install 'a-axis-twin[opcua]'", src) from None
        host, _ = checks.endpoint(args.endpoint, "--endpoint", src, random_port=True)
        checks.factor(args.realtime, "--realtime", src)
        auth = None
        if args.user:
            if args.password_file:
                password = checks.password_file(args.password_file, "--password-file", src)
            else:
                password = os.environ.get(PASSWORD_ENV, "")
            if not password:
                raise ScenarioError("--user", f"no password: give --password-file or set "
                                    f"{PASSWORD_ENV}", src)
            auth = opcua.Auth(args.user, password)
        elif args.password_file:
            raise ScenarioError("--password-file", "needs --user", src)
        if auth is None and (args.require_auth or not opcua.is_loopback(args.endpoint)):
            why = "--require-auth" if args.require_auth else \
                f"{host} is not a loopback address"
            raise ScenarioError("--user", f"authentication is required ({why}): give --user "
                                f"and --password-file (or {PASSWORD_ENV})", src)
        checks.duration(sc.sim.duration, "sim.duration", src)
        prep = prepare(sc)
        out = checks.out_dir(args.out, Path("runs") / sc.name, RUN_FILES, "--out", src)
        rrd = checks.out_file(args.rrd, "--rrd", src)
        writing_rrd = None
        if rrd is not None:
            try:
                from twin.outputs.recording import writing_rrd
            except ImportError as e:
                raise ScenarioError("--rrd", f"Rerun recording is not available ({e})",
                                    src) from None
        checks.nonempty(args.cert_dir, "--cert-dir", src)
        security = opcua.Security(cert=_path(args.cert, "--cert", src),
                                  key=_path(args.key, "--key", src), allow_none=args.allow_none)
        if args.cert_dir is not None:
            security.cert_dir = Path(args.cert_dir)
        try:
            server = opcua.AxisServer(prep, args.endpoint, realtime=args.realtime, auth=auth,
                                      security=security)
        except opcua.SecurityError as e:
            raise ScenarioError(e.option, e.why, src) from None
        if rrd is not None and server.twin.windowed:
            raise ScenarioError("--rrd", "a served run longer than one window of the twin "
                                f"({server.twin.window_periods} control periods) is written a "
                                "window at a time: no recording of it (a shorter "
                                "sim.duration, or a-axis run)", src)
    except ScenarioError as e:
        return e
    return sc, server, out, rrd, writing_rrd


def main(args) -> int:
    import logging

    from twin.faces import opcua
    checked = check(args)
    if isinstance(checked, ScenarioError):
        return fail(checked)
    sc, server, out, rrd, writing_rrd = checked
    from dataclasses import replace
    sc = replace(sc, expect={})   # [expect] bounds describe the scenario's own run, not a client's
    windows = Windows(out, sc)
    server.sink, server.on_reset = windows.add, windows.reset
    logging.getLogger("asyncua").setLevel(logging.CRITICAL)   # refusals are reported below
    clock = (f"real time x{args.realtime:g}" if args.realtime is not None
             else "lockstep: call Step(n)")
    auth = f", user {args.user}" if args.user else ""

    ident = server.identity

    def ready():
        offered = ", ".join(p.name for p in opcua.policies(args.endpoint, args.allow_none))
        print(f"{sc.name}: serving {server.url} ({clock}{auth}; namespace "
              f"{opcua.NAMESPACE_URI}; policies {offered}; certificate {ident.cert} "
              f"sha1 {ident.thumbprint}{' (new)' if ident.made else ''}); stop with Ctrl-C",
              flush=True)
    try:
        opcua.run_server(server, ready)
    except OSError as e:
        windows.reset()
        print(f"error: --endpoint: cannot serve {args.endpoint} ({one_line(e.strerror or e)})",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except BaseException:
        windows.reset()
        raise
    if server.write_error is not None:
        windows.reset()
        return cannot_write(server.write_error, out)
    for why in server.refused[-5:]:
        print(f"refused write: {why}", file=sys.stderr)
    if len(server.refused) > 5:
        print(f"({len(server.refused)} writes refused in all)", file=sys.stderr)
    result = server.result()
    return write_outputs(sc, result, out, rrd, writing_rrd, server.timing(),
                         writer=windows.writer, metrics=windows.metrics(result))
