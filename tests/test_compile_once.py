"""Compile once (twin/core/plant.py): a plant whose parameters are set on the once-compiled
model is the plant a fresh compile of its MJCF gives, field for field, and a run on it is the
same run, bit for bit, over plants perturbed in every kind of parameter (friction, ratios,
motor-side and gear-side inertias, the block's mass, arm and own inertia, gravity, the torque
limit), built in an order that would expose a cached model being modified. (The first plant
of a structure is compiled for it; the tests compare the ones after it.)"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from twin.core.params import PlantParams
from twin.core.plant import Plant
from twin.core.runner import Prepared, prepare, run
from twin.core.scenario import from_dict, read_toml
from twin.resources import scenario_dir

PLANTS = [
    {},
    {"mu": 0.12, "load_mass": 27.0, "J_s": 6.1},
    {"J_m": 0.02, "J_w0": 0.011, "i_b": 2.3, "viscous": 0.4},
    {"load_inertia": True, "load_mass": 14.0, "load_arm": 0.42, "J_f": 0.2},
    {"gravity": 9.7, "torque_limit": 0.0, "J_g0": 0.09, "J_c": 0.6},
    {"torque_limit": 12.0, "load_arm": 0.61, "mesh": "consistent", "mu": 0.18},
    {"mu": 0.12, "load_mass": 27.0, "J_s": 6.1},          # again, after the others
]


def _arrays(obj) -> dict:
    out = {}
    for name in dir(obj):
        if name.startswith("_"):
            continue
        try:
            v = getattr(obj, name)
        except Exception:            # pragma: no cover - attributes the bindings refuse
            continue
        if isinstance(v, (np.ndarray, float, int)) and not isinstance(v, bool):
            out[name] = np.asarray(v)
    return out


def assert_same_model(a: mujoco.MjModel, b: mujoco.MjModel) -> None:
    for part in (None, "opt", "stat"):
        x, y = (_arrays(a), _arrays(b)) if part is None else \
            (_arrays(getattr(a, part)), _arrays(getattr(b, part)))
        assert x.keys() == y.keys()
        bad = [k for k in x if x[k].shape != y[k].shape
               or not np.array_equal(x[k], y[k], equal_nan=True)]
        assert not bad, f"{part or 'model'} fields differ: {bad}"


@pytest.mark.parametrize("overrides", PLANTS, ids=range(len(PLANTS)))
def test_a_reparameterised_plant_is_a_fresh_compile(overrides):
    params = PlantParams(**overrides)
    Plant(params)                    # the first plant of a structure is compiled for it
    new, fresh = Plant(params), Plant(params, fresh=True)
    assert_same_model(new.model, fresh.model)
    assert_same_model(new.full_model, fresh.full_model)
    assert new.derived == fresh.derived
    assert new.M == fresh.M and new.mode_gains == fresh.mode_gains


def _raw(plant: dict, kind: str) -> dict:
    raw = read_toml(scenario_dir("paper") / "sine_tsmc_sat.toml")
    raw.pop("expect", None)
    raw["sim"]["duration"] = 1.5
    raw["metrics"] = {"settle_time": 0.5}
    raw["controller"] = {"kind": kind}
    raw["plant"] = dict(plant)
    return raw


@pytest.mark.parametrize("kind", ["tsmc_sat", "fsmc"])
def test_runs_on_a_reparameterised_plant_equal_runs_on_a_fresh_compile(kind):
    results = []
    for overrides in PLANTS:
        sc = from_dict(_raw(overrides, kind))
        Plant(sc.plant)                # the structure met once: prepare's plant reuses it
        new = prepare(sc)
        again = prepare(sc)            # a controller of its own, on a freshly compiled plant
        fresh = Prepared(sc, Plant(sc.plant, fresh=True), again.controller,
                         again.controller_params)
        results.append((run(new), run(fresh)))
    for a, b in results:
        assert a.status == b.status
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if isinstance(x, np.ndarray):
                assert np.array_equal(x, y), f.name
        assert a.signals.keys() == b.signals.keys()
        for name in a.signals:
            assert np.array_equal(a.signals[name], b.signals[name]), name
        assert a.derived == b.derived


def test_gear_side_inertias_need_no_compile(monkeypatch):
    """A sweep or a fit moving J_s (or J_g0, J_c, J_f) reuses one compiled structure: the
    stepped model keeps the gear-side parts as written and the joint's armature carries the
    change. Its joint-space inertia is still M = J_g + A/C0, J_g the sum of the parts' axis
    inertias (Table 4: 0.07908 + J_s + 0.525368 + 0.189 kg m², every part centred on the axis)."""
    import twin.core.compiled as compiled
    Plant(PlantParams(J_s=6.1))            # the structure met once, then its compiled base
    Plant(PlantParams(J_s=6.2))
    compiles = []
    real = compiled.compile_fresh
    monkeypatch.setattr(compiled, "compile_fresh",
                        lambda *a, **k: compiles.append(a) or real(*a, **k))
    plants = {J_s: Plant(PlantParams(J_s=J_s, J_c=J_c, mu=0.1))
              for J_s, J_c in ((2.0, 0.525368), (6.6, 0.525368), (9.5, 0.525368), (4.0, 0.8))}
    assert compiles == []
    for J_s, p in plants.items():
        J_c = 0.8 if J_s == 4.0 else 0.525368
        d = mujoco.MjData(p.model)
        d.qpos[p.qadr] = 0.3
        mujoco.mj_forward(p.model, d)
        qM = np.zeros((1, 1))
        mujoco.mj_fullM(p.model, d, qM)
        J_g = 0.07908 + J_s + J_c + 0.189
        assert p.derived.J_g == pytest.approx(J_g, rel=1e-14)
        assert qM[0, 0] == pytest.approx(J_g + p.gear.A / p.derived.C0, rel=1e-14)
        assert qM[0, 0] == pytest.approx(p.M, rel=1e-15)


def _assert_same_run(a, b) -> None:
    assert (a.status, a.message) == (b.status, b.message)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert np.array_equal(x, y), f.name
    for name in a.signals:
        assert np.array_equal(a.signals[name], b.signals[name]), name
    assert a.derived == b.derived


def test_a_plant_on_a_spent_plants_model_is_a_new_plant():
    """A sweep's runs hand their plant on (prepare(reuse=...)): after a whole run (mode
    changes, event sub-steps, the end stop), the next plant on that model and data is field
    for field the model a new plant gets, and its run is the same run bit for bit; across
    structures (a block with mass, a massless block moved) nothing is handed over."""
    # structures: the massless block in place (s), moved (m), a block with mass apart (a)
    seq = [(PLANTS[1], "s"), (PLANTS[2], "s"), (PLANTS[4], "s"), (PLANTS[6], "s"),
           (PLANTS[3], "a"), ({"load_inertia": True, "load_mass": 30.0}, "a"), (PLANTS[5], "m"),
           ({"torque_limit": 10.0, "load_arm": 0.61}, "m"), ({"J_s": 3.0}, "s")]
    spare, last, handed = None, None, []
    for overrides, structure in seq:
        raw = _raw(overrides, "tsmc_sat")
        raw["plant"]["joint_limit"] = True
        if overrides is PLANTS[2]:
            raw["sim"]["dt_physics"] = 0.0025      # a run that leaves its step size behind
        sc = from_dict(raw)
        before = spare.model if spare is not None else None
        prep = prepare(sc, reuse=spare)
        handed.append(before is not None and prep.plant.model is before)
        assert handed[-1] == (structure == last)
        if handed[-1]:
            assert spare.model is None and spare.data is None       # spent
        Plant(sc.plant)
        new = Plant(sc.plant)                 # a new plant of the structure, off its compile
        assert_same_model(prep.plant.model, new.model)
        assert new.M == prep.plant.M and new.mode_gains == prep.plant.mode_gains
        _assert_same_run(run(prep), run(prepare(sc)))
        spare, last = prep.plant, structure
    assert sum(handed) == 5
