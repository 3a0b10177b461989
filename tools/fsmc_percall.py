"""Per-call cost of the FSMC controllers (µs per control step), measured with timeit.

    python tools/fsmc_percall.py [--reps 7] [--clock wall|cpu] [--whole]

Records the 1000 measurements a controller sees in the 10 s paper sine run
(scenarios/paper/sine_fsmc.toml, machine conditions), then times reset() + those 1000 calls
for each kind (best of --reps) and the fuzzy basis alone; with --whole also whole runs of
the paper sine scenarios against bare MuJoCo stepping. Not a test: timings depend on the
machine and its load.
"""
from __future__ import annotations

import sys
import time
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import controllers  # noqa: E402
from twin.cli import Parser  # noqa: E402
from twin.core.runner import prepare, simulate  # noqa: E402
from twin.core.scenario import from_dict, read_toml  # noqa: E402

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


def main() -> int:
    ap = Parser(prog="fsmc_percall.py")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall time (perf_counter) or this process's CPU time (process_time: "
                         "steadier on a shared, loaded machine)")
    ap.add_argument("--whole", action="store_true",
                    help="also time whole 10 s runs against bare mj_step of the same model")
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
    if a.whole:
        whole_runs(a.reps, timer)
    return 0


def whole_runs(reps: int, timer) -> None:
    """runner.run of each paper sine scenario against bare mj_step of the same compiled model
    (same integrator, step and step count), best of `reps`, with `timer`: the figure of
    `a-axis bench`'s "per controller" lines, on the chosen clock."""
    from twin.studies.bench import bare_stepping
    from twin.core.runner import run
    from twin.core.scenario import load_scenario
    for name in ("sine_tsmc_sat", "sine_fsmc", "sine_fsmc_worm_layer", "sine_fsmc_robust"):
        path = ROOT / "scenarios" / "paper" / f"{name}.toml"
        if not path.exists():
            continue
        prep = prepare(load_scenario(path))
        sim = prep.scenario.sim
        run(prep)
        wall = min(timeit.repeat(lambda: run(prep), number=1, repeat=reps, timer=timer))
        bare = bare_stepping(prep)
        bare()
        b = min(timeit.repeat(bare, number=1, repeat=reps, timer=timer))
        print(f"{name:22s} run {1e3 * wall:6.2f} ms, bare mj_step {1e3 * b:6.2f} ms: "
              f"{wall / b:4.2f} × bare, real-time factor {sim.duration / wall:4.0f}")


if __name__ == "__main__":
    raise SystemExit(main())
