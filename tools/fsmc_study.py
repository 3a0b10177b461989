"""The FSMC study of docs/fsmc.md: every table of that page, reproduced on this checkout.

    python tools/fsmc_study.py readings        # §2–3: the open readings of the law, one by one and combined
    python tools/fsmc_study.py starts          # §5: the variants against both TSMCs from many x(0)
    python tools/fsmc_study.py far             # §5: far starts (to the A-axis end), 20 s runs
    python tools/fsmc_study.py theta_p         # §5: how large θ_p1(0) must be
    python tools/fsmc_study.py gap             # §7 (docs/paper-gap.md): plant readings vs the paper's numbers
    python tools/fsmc_study.py sweep-file OUT  # §6: write the robustness sweeps for `a-axis sweep`
    python tools/fsmc_study.py sweep-table OUT # §6: their table, once `a-axis sweep` has run them
    python tools/fsmc_study.py all --out DIR   # everything, one markdown file per table

The structural readings of the law (`controllers.fsmc.Reading`) are not scenario parameters:
this script is where they are combined. The runs are single-process (about 10 s for
`readings`, 15 s for `starts`, a few minutes for `gap`). Numbers: max |e| = max |θ − x_d| on
t >= 2 s, in rad; chattering = total variation of τ_m per second on that window, in Nm/s
(twin/core/metrics.py); M = machine conditions (the scenario defaults), I = idealised (ideal
sensors, no torque limit, as `a-axis reproduce` builds them).
"""
from __future__ import annotations

import copy
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from controllers.fsmc import FSMC, LITERAL, VARIANTS, WORM_LAYER, Reading  # noqa: E402
from twin.cli import Parser  # noqa: E402
from twin.outputs.files import write_atomic  # noqa: E402
from twin.core.metrics import compute  # noqa: E402
from twin.core.runner import nominal_plant, prepare, simulate  # noqa: E402
from twin.core.scenario import from_dict, read_toml  # noqa: E402

BASE = ROOT / "scenarios" / "paper" / "sine_tsmc_sat.toml"   # the paper's sine, x(0) = [0.5, 0]
IDEAL = {"sensors": {"velocity": "ideal", "encoder_step_deg": 0.0}, "plant": {"torque_limit": 0.0}}

# §2–3: the readings of the structure, with optional parameter changes (label, reading, params)
R = Reading
READINGS: list[tuple[str, Reading, dict]] = [
    ("literal", LITERAL, {}),
    ("compensate_load", R(compensate_load=True), {}),
    ("pi_inside_layer_only", R(pi_inside_layer_only=True), {}),
    ("integral_inside_layer_only", R(integral_inside_layer_only=True), {}),
    ("fuzzy_inside_layer_only", R(fuzzy_inside_layer_only=True), {}),
    ("u_is_worm_torque", R(u_is_worm_torque=True), {}),
    ("eps = 0.05", LITERAL, {"eps": 0.05}),
    ("D = 20", LITERAL, {"D": 20.0}),
    ("r2 = 0 (diagnostic)", LITERAL, {"r2": 0.0}),
    ("theta_p0 = [80, 0] (literal structure)", LITERAL, {"theta_p0": [80.0, 0.0]}),
    ("compensate_load + pi_inside", R(compensate_load=True, pi_inside_layer_only=True), {}),
    ("u_is_worm_torque + fuzzy_inside", R(u_is_worm_torque=True, fuzzy_inside_layer_only=True), {}),
    ("u_is_worm_torque + integral_inside",
     R(u_is_worm_torque=True, integral_inside_layer_only=True), {}),
    ("fuzzy_inside + integral_inside",
     R(fuzzy_inside_layer_only=True, integral_inside_layer_only=True), {}),
    ("compensate_load + fuzzy_inside + integral_inside",
     R(compensate_load=True, fuzzy_inside_layer_only=True, integral_inside_layer_only=True), {}),
    ("worm_layer (u_is_worm_torque + fuzzy_inside + integral_inside)", WORM_LAYER, {}),
    ("worm_layer + compensate_load",
     R(u_is_worm_torque=True, fuzzy_inside_layer_only=True, integral_inside_layer_only=True,
       compensate_load=True), {}),
    ("worm_layer, r1 = r2 = 0 (no fuzzy learning)", WORM_LAYER, {"r1": 0.0, "r2": 0.0}),
    ("robust = worm_layer + theta_p0 = [80, 0]", VARIANTS["fsmc_robust"].reading,
     dict(VARIANTS["fsmc_robust"].params)),
    ("robust, r1 = r2 = 0 (no fuzzy learning)", WORM_LAYER,
     {"theta_p0": [80.0, 0.0], "r1": 0.0, "r2": 0.0}),
]

# §5: candidates for a law (nearly) continuous at |s| = Δ; the TSMCs by kind
CANDIDATES: list[tuple[str, Any]] = [
    ("tsmc_sign", "tsmc_sign"),
    ("tsmc_sat", "tsmc_sat"),
    ("worm_layer", "fsmc_worm_layer"),
    ("robust [80,0]", "fsmc_robust"),
    ("[79.8,5.2]", (WORM_LAYER, {"theta_p0": [79.8, 5.2]})),
    ("continuous M_p=100 [100,0]", (WORM_LAYER, {"M_p": 100.0, "theta_p0": [100.0, 0.0]})),
    ("continuous M_p=120 [100,10]", (WORM_LAYER, {"M_p": 120.0, "theta_p0": [100.0, 10.0]})),
]
# the A-axis range is [−120°, +30°] = [−2.09, 0.52] rad; the paper starts at [0.5, 0]
STARTS = [(0.5, 0.0), (0.4, 0.0), (0.3, 0.0), (0.2, 0.0), (0.1, 0.0), (0.0, 0.0), (-0.1, 0.0),
          (-0.2, 0.0), (-0.3, 0.0), (-0.3, 0.5), (-0.5, 0.0), (-1.0, 0.0), (-2.0, 0.0),
          (0.0, 1.0), (0.5, -1.0)]


def scenario_raw(x0=(0.5, 0.0), ideal=False, sets: dict | None = None) -> dict:
    raw = read_toml(BASE)
    raw.pop("expect", None)
    raw["name"] = "fsmc_study"
    raw["sim"]["x0"] = [float(x0[0]), float(x0[1])]
    if ideal:
        for sec, vals in IDEAL.items():
            raw.setdefault(sec, {}).update(vals)
    for key, v in (sets or {}).items():
        sec, k = key.split(".")
        raw.setdefault(sec, {})[k] = v
    return raw


def run(ctrl, x0=(0.5, 0.0), ideal=False, sets: dict | None = None) -> dict:
    """Metrics of one run. `ctrl` is a kind (str) or (Reading, params)."""
    raw = scenario_raw(x0, ideal, sets)
    if isinstance(ctrl, str):
        raw["controller"] = {"kind": ctrl}
        r = simulate(from_dict(raw))
    else:
        reading, params = ctrl
        raw["controller"] = {"kind": "fsmc"}
        sc = from_dict(raw)
        prep = prepare(sc)
        ctl = FSMC(params, nominal=nominal_plant(prep.plant), dt=sc.sim.dt_control,
                   reading=reading)
        r = simulate(prepare(sc, controller=ctl))
    m = compute(r)
    m["status"] = r.status
    return m


def _e(v: float) -> str:
    return f"{v:.2e}"


def readings() -> str:
    out = ["| reading | M max\\|e\\| | M rms e | M max\\|ė\\| | M chat | I max\\|e\\| | I rms e | "
           "I max\\|ė\\| | I chat |", "|---|---|---|---|---|---|---|---|---|"]
    for label, reading, params in [("TSMC sign", None, "tsmc_sign"), ("TSMC sat", None, "tsmc_sat")] \
            + READINGS:
        ctrl = params if reading is None else (reading, params)
        cells = []
        for ideal in (False, True):
            m = run(ctrl, ideal=ideal)
            cells += [_e(m["max_abs_error"]), _e(m["rms_error"]), _e(m["max_abs_speed_error"]),
                      f"{m['chattering']:.0f}"]
        out.append(f"| {label} | " + " | ".join(cells) + " |")
        print(out[-1], file=sys.stderr, flush=True)
    return "\n".join(out) + "\n"


def starts(settle: float = 2.0) -> str:
    names = [n for n, _ in CANDIDATES]
    out = []
    for ideal in (False, True):
        out.append(f"\n{'Idealised' if ideal else 'Machine'} conditions, max |e| (rad) / "
                   f"chattering (Nm/s) on t >= {settle:g} s; OK = below both TSMCs in max |e| "
                   "and below TSMC-sign in chattering\n")
        out.append("| x(0) | " + " | ".join(names) + " |")
        out.append("|---" * (len(names) + 1) + "|")
        for x0 in STARTS:
            ms = {n: run(c, x0, ideal, {"metrics.settle_time": settle}) for n, c in CANDIDATES}
            ref = min(ms["tsmc_sign"]["max_abs_error"], ms["tsmc_sat"]["max_abs_error"])
            cells = []
            for n in names:
                m = ms[n]
                ok = "" if n.startswith("tsmc") else (
                    " OK" if m["max_abs_error"] < ref and m["chattering"] < ms["tsmc_sign"]["chattering"]
                    else " **no**")
                cells.append(f"{_e(m['max_abs_error'])} / {m['chattering']:.0f}{ok}")
            out.append(f"| [{x0[0]:g}, {x0[1]:g}] | " + " | ".join(cells) + " |")
            print(out[-1], file=sys.stderr, flush=True)
    return "\n".join(out) + "\n"


def far() -> str:
    """The starts far from the reference (down to the A-axis end at −2.09 rad), where every
    controller is still reaching at t = 2 s: 20 s runs, errors on t >= 10 s."""
    kinds = ("tsmc_sign", "tsmc_sat", "fsmc_worm_layer", "fsmc_robust")
    out = ["| x(0) | cond. | " + " | ".join(kinds) + " |", "|---" * (len(kinds) + 2) + "|"]
    for x0 in ((-0.5, 0.0), (-1.0, 0.0), (-2.0, 0.0)):
        for ideal in (False, True):
            ms = [run(k, x0, ideal, {"sim.duration": 20.0, "metrics.settle_time": 10.0})
                  for k in kinds]
            out.append(f"| [{x0[0]:g}, {x0[1]:g}] | {'I' if ideal else 'M'} | "
                       + " | ".join(f"{_e(m['max_abs_error'])} / {m['chattering']:.0f}" for m in ms)
                       + " |")
            print(out[-1], file=sys.stderr, flush=True)
    return "\n".join(out) + "\n"


def theta_p() -> str:
    """max |e| of worm_layer with θ_p(0) = [θ_p1, 0] (M_p = 80) from the starts where the
    printed [4, 10] fails."""
    x0s = [(0.0, 0.0), (0.2, 0.0), (0.5, 0.0)]
    out = ["| θ_p(0) | " + " | ".join(f"M x(0)=[{a:g},{b:g}] | I x(0)=[{a:g},{b:g}]" for a, b in x0s)
           + " |", "|---" * (2 * len(x0s) + 1) + "|"]
    rows = [("[4, 10] (printed)", [4.0, 10.0])] + [(f"[{p:g}, 0]", [p, 0.0])
                                                   for p in (10, 20, 40, 60, 70, 80)]
    for label, p0 in rows:
        cells = []
        for x0 in x0s:
            for ideal in (False, True):
                m = run((WORM_LAYER, {"theta_p0": p0}), x0, ideal)
                cells.append(f"{_e(m['max_abs_error'])} / {m['chattering']:.0f}")
        out.append(f"| {label} | " + " | ".join(cells) + " |")
        print(out[-1], file=sys.stderr, flush=True)
    return "\n".join(out) + "\n"


GAP_CONTROLLERS = ("tsmc_sign", "tsmc_sat", "fsmc", "fsmc_worm_layer", "fsmc_robust")
PAPER_SIM = {"tsmc_sign": 8.930e-5, "tsmc_sat": 1.160e-4, "fsmc": 6.757e-5,
             "fsmc_worm_layer": 6.757e-5, "fsmc_robust": 6.757e-5}


def gap() -> str:
    """mesh {paper, consistent} × sensors {machine, ideal + no torque limit} × control period
    {0.01, 0.001, 0.0001 s ≈ a continuous-time law}: 12 runs per controller."""
    periods = [(0.01, 0.005), (0.001, 0.0005), (0.0001, 0.0001)]   # (dt_control, dt_physics)
    cols = [(mesh, ideal, dtc, dtp) for mesh in ("paper", "consistent") for ideal in (False, True)
            for dtc, dtp in periods]
    out = ["| mesh | sensors | dt_control (s) | " + " | ".join(GAP_CONTROLLERS) + " |",
           "|---" * (3 + len(GAP_CONTROLLERS)) + "|",
           "| | | paper Sec. 4 | " + " | ".join(_e(PAPER_SIM[c]) for c in GAP_CONTROLLERS) + " |"]
    for mesh, ideal, dtc, dtp in cols:
        sets = {"plant.mesh": mesh, "sim.dt_control": dtc, "sim.dt_physics": dtp}
        cells = []
        for c in GAP_CONTROLLERS:
            m = run(c, ideal=ideal, sets=sets)
            cells.append(f"{_e(m['max_abs_error'])} / {m['chattering']:.0f}"
                         + ("" if m["status"] == "ok" else f" ({m['status']})"))
        out.append(f"| {mesh} | {'ideal' if ideal else 'machine'} | {dtc:g} | " + " | ".join(cells) + " |")
        print(out[-1], file=sys.stderr, flush=True)
    return "\n".join(out) + "\n"


def sweep_files(out: Path, runs: int = 30) -> list[Path]:
    """The robustness sweep (scenarios/sweeps/robustness.toml) for the two TSMCs and the FSMC
    variants, `runs` draws per controller, from the paper's x(0) = [0.5, 0] and from rest at
    [0, 0], under machine and idealised conditions: four sweep files, each on a copy of the
    sweep's base scenario with that start and those conditions (written beside it), named
    OUT/robustness_fsmc_x0_{05,0}[_ideal].toml."""
    import tomli_w
    src = ROOT / "scenarios" / "sweeps" / "robustness.toml"
    raw = read_toml(src)
    base_raw = read_toml((src.parent / raw["base"]).resolve())
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for tag, x0 in (("05", [0.5, 0.0]), ("0", [0.0, 0.0])):
        for ideal in (False, True):
            name = f"robustness_fsmc_x0_{tag}" + ("_ideal" if ideal else "")
            base = copy.deepcopy(base_raw)
            base["name"] = f"{base_raw['name']}_{name}"
            base["sim"]["x0"] = x0
            base.pop("expect", None)
            if ideal:
                for sec, vals in IDEAL.items():
                    base.setdefault(sec, {}).update(vals)
            base_path = out / f"base_{name}.toml"
            write_atomic(base_path, tomli_w.dumps(base))
            sw = copy.deepcopy(raw)
            sw["name"] = name
            sw["base"] = str(base_path.resolve())
            sw["runs"] = runs
            sw["vary"]["controller.kind"] = ["tsmc_sign", "tsmc_sat", "fsmc_worm_layer",
                                             "fsmc_robust"]
            sw.pop("controller_params", None)              # only the PID had some
            cond = "idealised (ideal sensors, no torque limit)" if ideal else "machine"
            sw["description"] = (f"{raw['description']} Here: the two TSMCs and the FSMC "
                                 f"variants only, x(0) = {x0}, {cond} conditions, {runs} draws "
                                 "each (tools/fsmc_study.py sweep-file).")
            path = out / f"{name}.toml"
            write_atomic(path, tomli_w.dumps(sw))
            paths.append(path)
    return paths


def sweep_table(root: Path) -> str:
    """The table of docs/fsmc.md §6 from the sweeps' results (ROOT/robustness_fsmc_*/results.csv,
    as `a-axis sweep FILE --out ROOT/<name>` writes them): per sweep and controller the median,
    p95 and max of max |e| (rad), the median chattering (Nm/s), and in how many draws each FSMC
    variant beats both TSMCs in max |e| and TSMC-sign in chattering on the same plant."""
    import csv

    import numpy as np
    kinds = ("tsmc_sign", "tsmc_sat", "fsmc_worm_layer", "fsmc_robust")
    out = ["| sweep | controller | max\\|e\\| median (rad) | p95 | max | chattering median (Nm/s) "
           "| draws won |", "|---|---|---|---|---|---|---|"]
    for res in sorted(root.glob("robustness_fsmc_*/results.csv")):
        rows = [r for r in csv.DictReader(res.open()) if r["status"] == "ok"]
        plant = ("plant.mu", "plant.load_mass", "plant.J_s")
        by: dict = {}
        for r in rows:
            by.setdefault(tuple(r[k] for k in plant), {})[r["controller.kind"]] = (
                float(r["max_abs_error"]), float(r["chattering"]))
        for k in kinds:
            e = np.array([d[k][0] for d in by.values() if k in d])
            ch = np.array([d[k][1] for d in by.values() if k in d])
            if not e.size:
                continue
            won = "–"
            if k.startswith("fsmc"):
                full = [d for d in by.values() if all(q in d for q in kinds)]
                n = sum(d[k][0] < min(d["tsmc_sign"][0], d["tsmc_sat"][0])
                        and d[k][1] < d["tsmc_sign"][1] for d in full)
                won = f"{n} / {len(full)}"
            out.append(f"| {res.parent.name} | {k} | {_e(float(np.median(e)))} | "
                       f"{_e(float(np.percentile(e, 95)))} | {_e(float(e.max()))} | "
                       f"{float(np.median(ch)):.1f} | {won} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = Parser(prog="fsmc_study.py", description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("readings", "starts", "far", "theta_p", "gap", "sweep-file",
                                     "sweep-table", "all"))
    ap.add_argument("dir", nargs="?", help="output directory of sweep-file; the folder of the "
                                           "sweeps' outputs for sweep-table")
    ap.add_argument("--out", help="also write each table to OUT/<what>.md")
    ap.add_argument("--runs", type=int, default=30, help="draws per controller (sweep-file)")
    a = ap.parse_args(argv)
    if a.what in ("sweep-file", "sweep-table") and not a.dir:
        print(f"error: {a.what} needs a directory", file=sys.stderr)
        return 2
    if a.what == "sweep-table":
        if not any(Path(a.dir).glob("robustness_fsmc_*/results.csv")):
            print(f"error: {a.dir}: no robustness_fsmc_*/results.csv (run the sweeps first)",
                  file=sys.stderr)
            return 2
        print(sweep_table(Path(a.dir)))
        return 0
    if a.what == "sweep-file":
        if a.runs < 1:
            print(f"error: --runs must be >= 1, got {a.runs}", file=sys.stderr)
            return 2
        for p in sweep_files(Path(a.dir), a.runs):
            print(p)
        return 0
    jobs = {"readings": readings, "starts": starts, "far": far, "theta_p": theta_p, "gap": gap}
    todo = list(jobs) if a.what == "all" else [a.what]
    for name in todo:
        text = jobs[name]()
        print(f"## {name}\n\n{text}")
        if a.out:
            Path(a.out).mkdir(parents=True, exist_ok=True)
            write_atomic(Path(a.out) / f"{name}.md", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
