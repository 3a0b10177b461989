"""``a-axis serve``: the command line checked, the OPC UA server (twin.faces.opcua) run until
SIGINT/SIGTERM, and the run's outputs written as a run's."""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

from twin.errors import ScenarioError
from twin.outputs.files import check_writable
from twin.outputs.report import EXIT_BAD_INPUT, fail, one_line, write_outputs

PASSWORD_ENV = "A_AXIS_OPCUA_PASSWORD"


def _endpoint(text: str, src: str):
    """The parsed ``--endpoint`` (opc.tcp://HOST:PORT/PATH), else a ScenarioError."""
    from urllib.parse import urlparse
    try:
        url = urlparse(text)
        port = url.port
    except ValueError:          # an unclosed [ of an IPv6 host, a port not a number
        url, port = None, None
    if url is None or url.scheme != "opc.tcp" or not url.hostname or port is None:
        raise ScenarioError("--endpoint", f"expected opc.tcp://HOST:PORT/PATH, got "
                            f"{text!r}", src)
    return url


def _password(path: str, src: str) -> str:
    """The password held in ``path`` (UTF-8 text, a trailing newline dropped)."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ScenarioError("--password-file", f"cannot read {path} ({e.strerror})",
                            src) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ScenarioError("--password-file", f"{path} is not UTF-8 text", src) from None
    text = text.rstrip("\r\n")
    if any(ch in text for ch in "\0\r\n"):
        raise ScenarioError("--password-file", f"{path} holds more than one line (or a NUL)",
                            src)
    return text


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
        url = _endpoint(args.endpoint, src)
        rt = args.realtime
        if rt is not None and not (math.isfinite(rt) and rt > 0):
            raise ScenarioError("--realtime", f"must be a positive factor (simulated s per "
                                f"wall s), got {rt:g}", src)
        auth = None
        if args.user:
            if args.password_file:
                password = _password(args.password_file, src)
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
                f"{url.hostname} is not a loopback address"
            raise ScenarioError("--user", f"authentication is required ({why}): give --user "
                                f"and --password-file (or {PASSWORD_ENV})", src)
        if math.isinf(sc.sim.duration):
            raise ScenarioError("sim.duration", "a-axis serve needs a finite duration (s), "
                                "not inf", src)
        if args.out is not None and not args.out.strip():
            raise ScenarioError("--out", "must name a directory, got ''", src)
        prep = prepare(sc)
        out = Path(args.out) if args.out else Path("runs") / sc.name
        for name in ("timeseries.csv", "metrics.json", "scenario.toml"):
            check_writable(out / name, "--out", src)
        rrd = Path(args.rrd) if args.rrd else None
        writing_rrd = None
        if rrd is not None:
            check_writable(rrd, "--rrd", src)
            try:
                from twin.outputs.recording import writing_rrd
            except ImportError as e:
                raise ScenarioError("--rrd", f"Rerun recording is not available ({e})",
                                    src) from None
        security = opcua.Security(Path(args.cert_dir), Path(args.cert) if args.cert else None,
                                  Path(args.key) if args.key else None, args.allow_none)
        try:
            server = opcua.AxisServer(prep, args.endpoint, realtime=args.realtime, auth=auth,
                                      security=security)
        except opcua.SecurityError as e:
            raise ScenarioError(e.option, e.why, src) from None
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
        print(f"error: --endpoint: cannot serve {args.endpoint} ({one_line(e.strerror or e)})",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    for why in server.refused[-5:]:
        print(f"refused write: {why}", file=sys.stderr)
    if len(server.refused) > 5:
        print(f"({len(server.refused)} writes refused in all)", file=sys.stderr)
    # [expect] bounds describe the scenario's own run: a served run is the client's
    from dataclasses import replace
    return write_outputs(replace(sc, expect={}), server.result(), out, rrd, writing_rrd,
                          server.timing())
