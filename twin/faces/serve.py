"""``a-axis serve``: the command line checked, the OPC UA server (twin.faces.opcua) run until
SIGINT/SIGTERM, and the run's outputs written as a run's."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from twin import checks
from twin.errors import ScenarioError
from twin.outputs.files import RUN_FILES
from twin.outputs.report import EXIT_BAD_INPUT, fail, one_line, write_outputs

PASSWORD_ENV = "A_AXIS_OPCUA_PASSWORD"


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
        host, _ = checks.endpoint(args.endpoint, "--endpoint", src)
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
        server = opcua.AxisServer(prep, args.endpoint, realtime=args.realtime, auth=auth)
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

    def ready():
        print(f"{sc.name}: serving {args.endpoint} ({clock}{auth}; namespace "
              f"{opcua.NAMESPACE_URI}); stop with Ctrl-C", flush=True)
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
