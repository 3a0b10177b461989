"""The task's profiles, one class per kind (twin/core/references.py, twin/core/disturbances.py), against
their formulas in docs/formats.md written out again here; and the field metadata the scenario
reader is driven by."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from twin.core import scenario
from twin.core.disturbances import (DISTURBANCES, NoDisturbance, RandomDisturbance, SineDisturbance,
                               StepsDisturbance)
from twin.core.params import PlantParams
from twin.core.references import REFERENCES, HoldReference, SineReference, StepReference
from twin.core.scenario import from_dict
from twin.core.task import Task

T = np.arange(0, 2001) * 0.005          # 10 s at the default physics step


def test_sine_reference_and_its_derivatives():
    ref = SineReference(amplitude=0.5, omega=math.pi, phase=0.3, theta0=0.2)
    x, xd, xdd = ref(T)
    np.testing.assert_allclose(x, 0.5 * np.sin(math.pi * T + 0.3), rtol=0, atol=1e-15)
    # the derivatives are those of x: central differences of the analytic values
    h = 1e-6
    for f, df in ((lambda t: ref(t)[0], xd), (lambda t: ref(t)[1], xdd)):
        np.testing.assert_allclose((f(T + h) - f(T - h)) / (2 * h), df, atol=1e-7)


def test_step_reference_holds_theta0_before_at():
    x, xd, xdd = StepReference(value=0.3, at=1.0, theta0=-0.2)(np.array([0.0, 0.995, 1.0, 5.0]))
    assert x.tolist() == [-0.2, -0.2, 0.3, 0.3]
    assert not xd.any() and not xdd.any()


def test_hold_reference_is_theta0():
    x, xd, xdd = HoldReference(theta0=0.7)(T)
    assert (x == 0.7).all() and not xd.any() and not xdd.any() and x.shape == T.shape


def test_steps_disturbance_holds_each_value_from_its_time_on():
    d = StepsDisturbance(torque=((0.5, 10.0), (1.0, -4.0)))
    tau = d.cutting_torque(np.array([0.0, 0.495, 0.5, 0.995, 1.0, 9.0]))
    assert tau.tolist() == [0.0, 0.0, 10.0, 10.0, -4.0, -4.0]


def test_sine_disturbance_starts_at_start():
    d = SineDisturbance(amplitude=20.0, omega=6.0, offset=3.0, start=1.0)
    tau = d.cutting_torque(T)
    on = T >= 1.0
    assert not tau[~on].any()
    np.testing.assert_allclose(tau[on], 3.0 + 20.0 * np.sin(6.0 * (T[on] - 1.0)), atol=1e-12)


def test_random_disturbance_draws_depend_only_on_seed_and_interval():
    d = RandomDisturbance(std=5.0, offset=1.0, hold=0.05, start=0.5)
    a, b = d.cutting_torque(T, seed=3), d.cutting_torque(T, seed=3)
    assert (a == b).all() and not (a == d.cutting_torque(T, seed=4)).all()
    assert not a[T < 0.5].any()
    # held for `hold` s: 0.05 s / 0.005 s = 10 physics steps per draw
    on = a[T >= 0.5 - 1e-12]
    steps = on[:len(on) // 10 * 10].reshape(-1, 10)
    assert (steps == steps[:, :1]).all() and len(np.unique(steps[:, 0])) == len(steps)
    # the same draws on another time grid: draw j does not depend on the step
    coarse = np.arange(0, 1001) * 0.01
    np.testing.assert_array_equal(d.cutting_torque(coarse, seed=3), a[::2])
    # normal around offset with std: 10⁴ draws
    many = RandomDisturbance(std=5.0, offset=1.0, hold=1.0).cutting_torque(
        np.arange(10_000) + 0.5, seed=1)
    assert abs(many.mean() - 1.0) < 5 * 5.0 / 100 and abs(many.std() - 5.0) < 0.2


def test_task_passes_the_seed_to_the_disturbance():
    d = RandomDisturbance(std=2.0)
    task = Task(HoldReference(), d, seed=11)
    assert (task.cutting_torque(T) == d.cutting_torque(T, 11)).all()
    assert not Task(HoldReference(), NoDisturbance()).cutting_torque(T).any()


# ---- the metadata the reader is driven by -------------------------------------------------

READ_KINDS = {"number", "integer", "string", "bool", "schedule", "pair", "section", "tagged",
              "expect", "rest"}
CLASSES = [scenario.Scenario, scenario.SimConfig, scenario.ControllerConfig,
           scenario.SensorConfig, scenario.MetricsConfig, PlantParams,
           *REFERENCES.values(), *DISTURBANCES.values()]


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_scenario_key_declares_its_kind_and_unit(cls):
    for f in dataclasses.fields(cls):
        if f.metadata.get("file", True):
            assert f.metadata.get("kind") in READ_KINDS, (cls.__name__, f.name)
            assert "unit" in f.metadata, (cls.__name__, f.name)


def test_the_kinds_are_the_documented_ones():
    assert list(REFERENCES) == ["sine", "step", "hold"]
    assert list(DISTURBANCES) == ["none", "steps", "sine", "random"]
    assert scenario.SECTIONS == ("name", "description", "sim", "reference", "controller",
                                 "plant", "sensors", "metrics", "disturbance", "expect")


@pytest.mark.parametrize("ref", [{"kind": "sine", "amplitude": 0.5, "omega": 2.0, "phase": 1.0},
                                 {"kind": "step", "value": -0.3, "at": 1.5}, {"kind": "hold"}])
@pytest.mark.parametrize("dist", [{"kind": "none"}, {"kind": "steps", "torque": [[0.0, 1.0]]},
                                  {"kind": "sine", "amplitude": 2.0, "omega": 1.0, "offset": 0.5,
                                   "start": 0.1},
                                  {"kind": "random", "std": 1.0, "offset": 0.0, "hold": 0.02,
                                   "start": 0.0}])
def test_each_kind_loads_into_its_class_and_writes_back(ref, dist):
    sc = from_dict({"name": "k", "sim": {"x0": [0.25, 0.0]}, "reference": ref,
                    "disturbance": dist})
    assert type(sc.reference) is REFERENCES[ref["kind"]] and sc.reference.theta0 == 0.25
    assert type(sc.disturbance) is DISTURBANCES[dist["kind"]]
    d = sc.to_dict()
    assert d["reference"] == ref and d["disturbance"] == dist
    assert from_dict(d) == sc
