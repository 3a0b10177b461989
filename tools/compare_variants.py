#!/usr/bin/env python
"""Prove that a refactor keeps the twin's results bit for bit.

    python compare_variants.py save  OUT.npz   # run every variant, store every result array
    python compare_variants.py check OUT.npz   # re-run, compare with what OUT.npz holds
    python compare_variants.py list            # only print the variants (no run)

Whatever ``twin`` is importable is the code under test (set PYTHONPATH to choose a tree);
nothing here names a checkout. The variants are built from the scenario TOML files of that
tree (``<tree>/scenarios/{paper,examples}/*.toml``, the tree being the folder above the
``twin`` package; ``--scenarios DIR`` to give another folder), parsed with tomllib and
modified as plain dicts, then run through the public API only: ``twin.simulate(dict)``.

``save`` also stores each variant's exact input dict (JSON) in OUT.npz. ``check`` re-runs
those stored inputs by default, so it compares the code alone even if the refactor moves or
edits the scenario files; ``check --from-tree`` rebuilds the variants from the tree's files
instead and reports any variant whose input dict differs from the stored one.

Compared per variant: every array field of the Result (t, theta, theta_dot, theta_ref,
theta_ref_dot, theta_meas, tau_m, mode, tau_load, p_loss, t_control, tau_cmd, and every
entry of signals), as equal dtype, equal shape, np.array_equal and equal bytes (so -0.0 vs
0.0 and NaN payloads count too); status and message; and (unless --no-meta) the public
non-array fields derived, signal_units and controller_params. Exit 1 on any difference.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

import twin

ARRAYS = ("t", "theta", "theta_dot", "theta_ref", "theta_ref_dot", "theta_meas", "tau_m", "mode",
          "tau_load", "p_loss", "t_control", "tau_cmd")
META = ("derived", "signal_units", "controller_params")
SEP = "::"                      # npz key: "<variant>::<array>" ("signals.<name>" for signals)
MANIFEST = "__manifest__"
FORMAT = 1
SCENARIO_GROUPS = ("paper", "examples")


# -- the variants -------------------------------------------------------------------------------
def _set(d: dict, dotted: str, value) -> None:
    """``section.key = value`` in a raw scenario dict (as ``--set`` does)."""
    sec, key = dotted.split(".")
    d.setdefault(sec, {})[key] = value


def mod_none(d):
    return d


def mod_joint_limit(d):
    _set(d, "plant.joint_limit", True)      # rigid end stop at the MJCF joint range
    return d


def mod_viscous(d):
    _set(d, "plant.viscous", 10.0)          # Nm·s/rad on the gear (default 0)
    return d


def mod_load_inertia(d):
    _set(d, "plant.load_inertia", True)     # J_g += m·d²
    return d


def mod_velocity_ideal(d):
    if d.get("sensors", {}).get("velocity") == "ideal":
        return None                         # already ideal: a duplicate of "none"
    _set(d, "sensors.velocity", "ideal")
    return d


def mod_no_torque_limit(d):
    _set(d, "plant.torque_limit", 0.0)      # PlantParams: 0 = unlimited
    return d


def mod_dt1ms_partial(d):
    """dt_physics = 1 ms with the scenario's control period (10 ms = 10 physics steps), and a
    duration 7 ms short of a whole control period: the last period has 3 of its 10 steps."""
    sim = d.setdefault("sim", {})
    dtc = sim.get("dt_control", 0.01)
    _set(d, "sim.dt_physics", 0.001)
    _set(d, "sim.dt_control", dtc)
    dur = sim.get("duration", 10.0)
    new = round(dur - 0.007, 9)             # e.g. 10.0 -> 9.993 s = 9993 steps, 1000 periods
    _set(d, "sim.duration", new)
    settle = d.get("metrics", {}).get("settle_time")
    if settle is not None and settle >= new:
        _set(d, "metrics.settle_time", 0.5 * new)
    return d


MODS = {
    "none": mod_none,
    "joint_limit": mod_joint_limit,
    "viscous": mod_viscous,
    "load_inertia": mod_load_inertia,
    "velocity_ideal": mod_velocity_ideal,
    "no_torque_limit": mod_no_torque_limit,
    "dt1ms_partial": mod_dt1ms_partial,
}
MAX_DURATION = 10.0   # s: a cap on every variant's sim.duration (the files have <= 10 s)


def scenario_files(root: Path) -> list[Path]:
    files = [p for g in SCENARIO_GROUPS for p in sorted((root / g).glob("*.toml"))]
    if not files:
        sys.exit(f"no scenario files under {root}/{{{','.join(SCENARIO_GROUPS)}}}")
    return files


def build_variants(root: Path) -> tuple[dict[str, dict], list[str]]:
    """name -> raw scenario dict, and the list of skipped combinations (with why)."""
    variants, skipped = {}, []
    for path in scenario_files(root):
        with open(path, "rb") as f:
            raw = tomllib.load(f)
        sim = raw.setdefault("sim", {})
        if sim.get("duration", 10.0) > MAX_DURATION:
            sim["duration"] = MAX_DURATION
            st = raw.get("metrics", {}).get("settle_time")
            if st is not None and st >= MAX_DURATION:
                raw["metrics"]["settle_time"] = 0.5 * MAX_DURATION
        for mod, fn in MODS.items():
            name = f"{path.parent.name}/{path.stem}/{mod}"
            d = fn(copy.deepcopy(raw))
            if d is None:
                skipped.append(f"{name}: no-op (same input as {path.stem}/none)")
                continue
            variants[name] = d
    return variants, skipped


def default_root() -> Path:
    return Path(twin.__file__).resolve().parent.parent / "scenarios"


# -- running ------------------------------------------------------------------------------------
def run_one(d: dict):
    """(arrays dict, none-list, status, message, meta) of one variant; None if refused."""
    try:
        r = twin.simulate(copy.deepcopy(d))
    except twin.ScenarioError as e:
        return None, str(e)
    except Exception as e:   # not bad input: record it, so a check sees it as a difference
        return {"arrays": {}, "none": [], "status": f"exception:{type(e).__name__}",
                "message": str(e), "meta": {}}, None
    arrays, none = {}, []
    for a in ARRAYS:
        v = getattr(r, a)
        if v is None:
            none.append(a)
        else:
            arrays[a] = np.array(v, copy=True)
    for k, v in r.signals.items():
        arrays[f"signals.{k}"] = np.array(v, copy=True)
    meta = {m: _jsonable(getattr(r, m)) for m in META}
    return {"arrays": arrays, "none": none, "status": r.status, "message": r.message,
            "meta": meta}, None


def _jsonable(v):
    """A JSON-exact view of a public non-array field (floats by repr, tuples as lists)."""
    return json.loads(json.dumps(v, default=lambda o: o.tolist() if hasattr(o, "tolist")
                                 else repr(o)))


def run_all(variants: dict[str, dict]):
    out, refused = {}, []
    for name, d in variants.items():
        res, why = run_one(d)
        if res is None:
            refused.append(f"{name}: refused as bad input: {why}")
        else:
            out[name] = res
    return out, refused


def summary_of_variants(variants, skipped, refused, ran):
    files = sorted({n.rsplit("/", 1)[0] for n in variants})
    print(f"twin under test: {twin.__file__}")
    print(f"{len(files)} scenario files x {len(MODS)} modifications "
          f"({', '.join(MODS)}): {len(ran)} variants run")
    for s in skipped + refused:
        print(f"  skipped {s}")


# -- save / check -------------------------------------------------------------------------------
def cmd_save(args) -> int:
    root = Path(args.scenarios) if args.scenarios else default_root()
    variants, skipped = build_variants(root)
    t0 = time.perf_counter()
    ran, refused = run_all(variants)
    wall = time.perf_counter() - t0
    summary_of_variants(variants, skipped, refused, ran)
    store, manifest = {}, {"format": FORMAT, "twin": twin.__file__, "root": str(root),
                           "skipped": skipped + refused, "variants": {}}
    for name, res in ran.items():
        for a, v in res["arrays"].items():
            store[f"{name}{SEP}{a}"] = v
        manifest["variants"][name] = {
            "input": variants[name], "arrays": sorted(res["arrays"]), "none": res["none"],
            "status": res["status"], "message": res["message"], "meta": res["meta"]}
    store[MANIFEST] = np.array(json.dumps(manifest))
    np.savez(args.out, **store)
    n_arr = sum(len(r["arrays"]) for r in ran.values())
    bad = {n: r["status"] for n, r in ran.items() if r["status"] != "ok"}
    print(f"saved {len(ran)} variants, {n_arr} arrays to {args.out} (runs took {wall:.1f} s)")
    if bad:
        print(f"  statuses other than ok: {bad}")
    return 0


def _diff(a: np.ndarray, b: np.ndarray) -> str | None:
    """None if bit for bit equal (dtype, shape, values and bytes), else why not."""
    if a.shape != b.shape:
        dt = f", dtype {a.dtype} -> {b.dtype}" if a.dtype != b.dtype else ""
        return f"shape {a.shape} -> {b.shape}{dt}"
    floating = np.issubdtype(a.dtype, np.inexact) and np.issubdtype(b.dtype, np.inexact)
    equal = np.array_equal(a, b, equal_nan=floating)
    if a.dtype != b.dtype:
        return f"dtype {a.dtype} -> {b.dtype}" + (", values equal" if equal else
                                                  ", and " + _value_diff(a, b))
    if not equal:
        return _value_diff(a, b)
    if a.tobytes() == b.tobytes():
        return None
    w = a.dtype.itemsize
    nbits = int(np.count_nonzero((np.frombuffer(a.tobytes(), np.uint8).reshape(-1, w) !=
                                  np.frombuffer(b.tobytes(), np.uint8).reshape(-1, w)).any(1)))
    return (f"bits only: values equal (max abs diff 0) but {nbits} of {a.size} elements "
            "differ in their bytes (-0.0 vs 0.0, or a NaN payload)")


def _value_diff(a: np.ndarray, b: np.ndarray) -> str:
    try:
        fa, fb = a.astype(float), b.astype(float)
    except (TypeError, ValueError):
        return "values differ (not numeric)"
    nan_a, nan_b = np.isnan(fa), np.isnan(fb)
    same = (fa == fb) | (nan_a & nan_b)
    d = np.abs(fa - fb)[~same & ~nan_a & ~nan_b]
    nan = int(np.count_nonzero(nan_a != nan_b))
    return (f"values: max abs diff {d.max() if d.size else 0.0:.3e}, "
            f"{int(np.count_nonzero(~same))} of {a.size} elements differ"
            + (f" ({nan} NaN in one only)" if nan else ""))


def cmd_check(args) -> int:
    with np.load(args.out, allow_pickle=False) as z:
        manifest = json.loads(str(z[MANIFEST][()]))
        saved = {k: z[k] for k in z.files if k != MANIFEST}
    if manifest.get("format") != FORMAT:
        sys.exit(f"{args.out}: format {manifest.get('format')}, expected {FORMAT}")
    stored = manifest["variants"]
    problems = []           # (variant, what, detail)
    if args.from_tree:
        root = Path(args.scenarios) if args.scenarios else default_root()
        variants, skipped = build_variants(root)
        for n in sorted(set(stored) - set(variants)):
            problems.append((n, "variant", "saved but not built from the tree"))
        for n, d in variants.items():
            if n in stored and stored[n]["input"] != json.loads(json.dumps(d)):
                problems.append((n, "input", "the tree's scenario dict differs from the saved "
                                 "one (the comparison below runs the tree's)"))
        variants = {n: d for n, d in variants.items() if n in stored}
    else:
        variants = {n: v["input"] for n, v in stored.items()}
        skipped = []
    t0 = time.perf_counter()
    ran, refused = run_all(variants)
    wall = time.perf_counter() - t0
    summary_of_variants(variants, skipped, refused, ran)
    for s in refused:
        problems.append((s.split(":", 1)[0], "refused", s.split(":", 1)[1].strip()))
    n_arr = 0
    for name, res in ran.items():
        ref = stored[name]
        if res["status"] != ref["status"]:
            problems.append((name, "status", f"{ref['status']!r} -> {res['status']!r}"))
        if res["message"] != ref["message"]:
            problems.append((name, "message", f"{ref['message']!r} -> {res['message']!r}"))
        if sorted(res["none"]) != sorted(ref["none"]):
            problems.append((name, "None fields", f"{ref['none']} -> {res['none']}"))
        names_now, names_then = set(res["arrays"]), set(ref["arrays"])
        for a in sorted(names_then - names_now):
            problems.append((name, a, "missing now"))
        for a in sorted(names_now - names_then):
            problems.append((name, a, "new array (not in the saved file)"))
        for a in sorted(names_now & names_then):
            n_arr += 1
            key = f"{name}{SEP}{a}"
            if key not in saved:
                problems.append((name, a, f"listed in {args.out}'s manifest but not stored"))
                continue
            why = _diff(saved[key], res["arrays"][a])
            if why is not None:
                problems.append((name, a, why))
        if not args.no_meta:
            for m in META:
                if res["meta"].get(m) != ref["meta"].get(m):
                    problems.append((name, m, _meta_diff(ref["meta"].get(m),
                                                          res["meta"].get(m))))
    if problems:
        print(f"{len(ran)} variants, {n_arr} arrays compared: {len(problems)} differences "
              f"(runs took {wall:.1f} s)")
        for v, what, detail in problems:
            print(f"  {v}  {what}  {detail}")
        return 1
    print(f"{len(ran)} variants, {n_arr} arrays, all bit for bit equal "
          f"(status, message{'' if args.no_meta else ', ' + ', '.join(META)} too; "
          f"runs took {wall:.1f} s)")
    return 0


def _meta_diff(a, b) -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        keys = sorted(set(a) | set(b))
        parts = [f"{k}: {a.get(k, '<absent>')!r} -> {b.get(k, '<absent>')!r}"
                 for k in keys if a.get(k, math.nan) != b.get(k, math.nan)]
        return "; ".join(parts)
    return f"{a!r} -> {b!r}"


def cmd_list(args) -> int:
    root = Path(args.scenarios) if args.scenarios else default_root()
    variants, skipped = build_variants(root)
    print(f"{len(variants)} variants from {root}")
    for n in variants:
        print(f"  {n}")
    for s in skipped:
        print(f"  skipped {s}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for c in ("save", "check"):
        s = sub.add_parser(c)
        s.add_argument("out", metavar="OUT.npz")
        s.add_argument("--scenarios", help="the scenarios folder (default: the tree's)")
    sub.choices["check"].add_argument("--from-tree", action="store_true",
                                      help="rebuild the variants from the tree's TOML files "
                                      "instead of the inputs stored in OUT.npz")
    sub.choices["check"].add_argument("--no-meta", action="store_true",
                                      help="compare arrays, status and message only")
    s = sub.add_parser("list")
    s.add_argument("--scenarios")
    args = p.parse_args(argv)
    return {"save": cmd_save, "check": cmd_check, "list": cmd_list}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
