"""Per-call cost of the FSMC controllers (µs per control step), measured with timeit.

    python tools/fsmc_percall.py [--reps 7] [--clock wall|cpu]

Records the 1000 measurements a controller sees in the 10 s paper sine run
(scenarios/paper/sine_fsmc.toml, machine conditions), then times reset() + those 1000 calls
for each kind (best of --reps) and the fuzzy basis alone. Not a test: timings depend on the
machine and its load.
"""
from __future__ import annotations

import argparse
import sys
import time
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import controllers  # noqa: E402
from twin.runner import nominal_plant, prepare, simulate  # noqa: E402
from twin.scenario import from_dict, read_toml  # noqa: E402

KINDS = [k for k in ("fsmc", "fsmc_worm_layer", "fsmc_robust", "tsmc_sat") if k in controllers.KINDS]


class Recorder:
    """Wraps a controller and keeps every (t, measurement) it is called with."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.signals, self.units = inner.signals, inner.units

    def reset(self):
        self.inner.reset()

    def __call__(self, t, m):
        self.calls.append((t, m))
        return self.inner(t, m)

    def internals(self):
        return self.inner.internals()


def calls_of(kind: str):
    raw = read_toml(ROOT / "scenarios" / "paper" / "sine_fsmc.toml")
    raw["controller"] = {"kind": kind}
    raw.pop("expect", None)
    prep = prepare(from_dict(raw))
    rec = Recorder(prep.controller)
    simulate(prepare(from_dict(raw), controller=rec))
    return prep.controller, rec.calls


class _Parser(argparse.ArgumentParser):
    """Bad arguments: one line ``error: ...`` and exit status 2, as the a-axis command does."""

    def error(self, message):  # noqa: D102
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def main() -> int:
    ap = _Parser()
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall time (perf_counter) or this process's CPU time (process_time: "
                         "steadier on a shared, loaded machine)")
    a = ap.parse_args()
    if a.reps < 1:
        print(f"error: --reps must be >= 1, got {a.reps}", file=sys.stderr)
        return 2
    timer = time.perf_counter if a.clock == "wall" else time.process_time
    for kind in KINDS:
        ctl, calls = calls_of(kind)

        def once():
            ctl.reset()
            for t, m in calls:
                ctl(t, m)
        best = min(timeit.repeat(once, number=1, repeat=a.reps, timer=timer))
        print(f"{kind:16s} {1e6 * best / len(calls):7.2f} µs per call ({len(calls)} calls, best of {a.reps})")
    ctl, calls = calls_of("fsmc")
    basis = ctl.basis
    pts = [(m.theta, m.theta_dot) for _, m in calls]

    def fuzz():
        for x1, x2 in pts:
            basis.memberships(x1, x2)
    best = min(timeit.repeat(fuzz, number=1, repeat=a.reps, timer=timer))
    print(f"{'basis.memberships':16s} {1e6 * best / len(pts):7.2f} µs per call")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
