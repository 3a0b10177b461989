"""The ``a-axis`` command line's grammar (docs/formats.md): one ``Parser`` (a mistake is one
line, exit 2; the tools' command lines use it too) and one function per command adding its
options. What each command does is twin/cli.py's ``COMMANDS``."""

from __future__ import annotations

import argparse

from twin.outputs.report import EXIT_BAD_INPUT, one_line

DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"   # rerun's local viewer / server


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
    sv.add_argument("--cert-dir",
                    help="where the server's certificate and key are kept (made there on the "
                         "first start; default runs/opcua-pki)")
    sv.add_argument("--cert", help="the server's certificate (DER or PEM) instead, with --key")
    sv.add_argument("--key", help="the private key (PEM or DER) of --cert")
    sv.add_argument("--allow-none", action="store_true",
                    help="offer security policy None on a non-loopback endpoint too")


def _add_fmu_reproduce_scenarios(sub) -> None:
    fm = sub.add_parser("fmu", help="build an FMI 2.0 co-simulation FMU of a scenario's plant")
    fm.add_argument("scenario", help="scenario TOML file")
    fm.add_argument("-o", "--output", default="AAxis.fmu", help="FMU file (default %(default)s)")
    fm.add_argument("--with-controller", action="store_true",
                    help="embed the scenario's controller: input x_d instead of tau_m")
    _sets(fm)
    rp = sub.add_parser("reproduce", help="run the paper's experiments and compare")
    rp.add_argument("--out", default="runs/reproduce", help="output directory")
    rp.add_argument("--no-rrd", action="store_true", help="skip the Rerun recordings")
    _sets(rp, "override a value in every run, e.g. sim.duration=3 for a quick look")
    sc = sub.add_parser("scenarios", help="list the shipped scenario files, or copy them out")
    sc.add_argument("--copy", metavar="DIR", help="copy them into DIR (paper/, examples/, "
                                                  "sweeps/) to edit and run")
    sc.add_argument("--force", action="store_true", help="overwrite files already in DIR")

def _add_sweep(sub) -> None:
    s = sub.add_parser("sweep", help="run many scenarios (Dask)")
    s.add_argument("sweep", help="sweep TOML file")
    s.add_argument("--scheduler", help="address of a running Dask scheduler")
    s.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    s.add_argument("--out", help="output directory (default runs/sweeps/<name>/)")
    s.add_argument("--no-figures", action="store_true",
                   help="summary.md without figures/ (drawing them takes ~1 s, more than a "
                        "small sweep's runs)")
    s.add_argument("--resume", action="store_true", help="run only the rows not yet in results.csv")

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

def _add_bench_identify_excite(sub) -> None:
    b = sub.add_parser("bench", help="print the performance figures")
    b.add_argument("--json", action="store_true", help="one JSON object on stdout")
    b.add_argument("--quick", action="store_true", help="fewer repetitions")
    i = sub.add_parser("identify", help="fit plant parameters to a machine's log")
    i.add_argument("log", help="CSV with a header: t (s), tau_m (Nm), theta (rad) [, theta_dot]")
    i.add_argument("--fit", metavar="NAMES",
                   help="comma-separated parameters to fit (default mu,J_s,load_mass,viscous)")
    i.add_argument("--base", metavar="SCENARIO.toml",
                   help="scenario whose [plant] gives the values not fitted (default: the model)")
    i.add_argument("--out", help="output directory (default runs/identify/<log name>/)")
    i.add_argument("--window", type=float, metavar="S",
                   help="multiple-shooting window length in s (default 1)")
    i.add_argument("--workers", type=int,
                   help="processes replaying the Jacobian's columns at once, this one "
                        "included (default: one per core, at most one per core used; 1: "
                        "serial; a short log is always fitted serially)")
    e = sub.add_parser("excite", help="write an identification experiment (open-loop torque)")
    e.add_argument("--duration", type=float, default=20.0, help="s (default 20)")
    e.add_argument("--out", required=True, metavar="FILE.toml", help="scenario file to write")
    e.add_argument("--base", metavar="SCENARIO.toml",
                   help="design with this scenario's [plant] (default: the model)")

def _add_frf(sub) -> None:
    f = sub.add_parser("frf", help="frequency response, motor torque to motor velocity, and "
                       "the open loop of the scenario's controller (docs/model.md, 'Frequency "
                       "response')")
    f.add_argument("scenario", metavar="SCENARIO.toml",
                   help="its [plant], [controller], [sensors] and [sim] periods")
    f.add_argument("--out", required=True, metavar="DIR",
                   help="frf.csv, frf.json, frf.png (with a controller: open_loop.csv)")
    _sets(f)
    f.add_argument("--speed", type=float, default=0.2,
                   help="rad/s, |θ̇| of the operating point (mode fwd; default 0.2)")
    f.add_argument("--amplitude", type=float, default=1.0,
                   help="Nm, RMS of the multisine (default 1)")
    f.add_argument("--period", type=float, default=1.0,
                   help="s, multisine period = 1/line spacing (default 1)")
    f.add_argument("--periods", type=int, default=4,
                   help="periods run, the first dropped (default 4)")
    f.add_argument("--fmax", type=float, default=None,
                   help="Hz, highest line (default 3 f_r of the belt, or 500 Hz; < 1/(4 dt))")
    f.add_argument("--plant-only", action="store_true",
                   help="the plant alone: without the open loop of the scenario's controller")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="a-axis", description="Digital twin of the A-axis of a "
                                          "five-axis CNC milling head (Zhao, Shi & Huang 2016).")
    sub = p.add_subparsers(dest="command", required=True)
    for add in (_add_run, _add_serve, _add_fmu_reproduce_scenarios, _add_sweep, _add_tune,
                _add_bench_identify_excite, _add_frf):
        add(sub)
    return p
