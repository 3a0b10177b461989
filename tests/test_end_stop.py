"""The A-axis range [-120°, +30°] as a rigid end stop (plant.joint_limit = true).

The oracle has no end stop, so it serves up to the hit: the twin must follow it exactly, stop
at the oracle's own crossing time exactly at the end, stay there while pushed on it, and
leave it as the oracle started from rest at the end says.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from twin.core.runner import simulate

try:                                   # tests/ as a package or as a plain directory
    from tests import oracle
    from tests.conftest import JOINT_RANGE_DEG
except ImportError:                    # pragma: no cover
    import oracle
    from conftest import JOINT_RANGE_DEG

LO, HI = (math.radians(x) for x in JOINT_RANGE_DEG)


def run(schedule, duration, x0, limit=True):
    return simulate({"name": "end-stop", "sim": {"duration": duration, "x0": list(x0)},
                     "controller": {"kind": "open_loop", "torque": schedule},
                     "sensors": {"encoder_step_deg": 0.0},
                     "plant": {"joint_limit": limit}})


def crossing_time(schedule, x0, level, t_max):
    f = lambda t: float(oracle.exact_solution(schedule, [t], x0=x0)[0][0]) - level  # noqa: E731
    ts = np.linspace(0.0, t_max, 200)
    vals = oracle.exact_solution(schedule, ts, x0=x0)[0] - level
    k = int(np.argmax(vals > 0)) if level > x0[0] else int(np.argmax(vals < 0))
    return brentq(f, ts[k - 1], ts[k], xtol=1e-13)


def test_pushed_into_the_upper_end_the_axis_stops_exactly_there_and_stays():
    sched = [(0.0, 20.0)]
    x0 = (0.3, 0.0)
    r = run([list(p) for p in sched], 2.0, x0)
    t_hit = crossing_time(sched, x0, HI, 2.0)
    assert 0.3 < t_hit < 1.0
    assert r.theta.max() <= HI                              # never past the end
    before = r.t < t_hit
    th, w, _ = oracle.exact_solution(sched, r.t[before], x0=x0)
    assert np.max(np.abs(r.theta[before] - th)) < 1e-9      # the oracle up to the hit
    after = r.t > t_hit
    assert np.all(r.theta[after] == HI) and np.all(r.theta_dot[after] == 0.0)
    assert set(np.array(r.mode_names)[after]) == {"stuck"}


def test_pulled_off_the_end_the_axis_leaves_it_as_from_rest():
    sched = [(0.0, 20.0), (1.5, -20.0)]
    r = run([list(p) for p in sched], 2.0, (0.3, 0.0))
    assert r.theta[r.t <= 1.5].max() == HI
    leave = r.t >= 1.5
    th, _, _ = oracle.exact_solution([(0.0, -20.0)], r.t[leave] - 1.5, x0=(HI, 0.0))
    assert th.min() > LO                                    # (the lower end is not reached)
    assert np.max(np.abs(r.theta[leave] - th)) < 1e-9
    assert r.theta[-1] < HI - 0.1


def test_lowering_into_the_lower_end_stops_at_minus_120_degrees():
    sched = [(0.0, -30.0)]
    x0 = (-1.9, 0.0)
    r = run([list(p) for p in sched], 2.0, x0)
    assert r.theta.min() == LO and np.all(r.theta >= LO)
    t_hit = crossing_time(sched, x0, LO, 2.0)
    i = int(np.searchsorted(r.t, t_hit))
    assert np.all(r.theta[i:] == LO) and set(r.mode_names[i:]) == {"stuck"}


def test_without_the_end_stop_the_axis_passes_30_degrees():
    r = run([[0.0, 20.0]], 1.0, (0.3, 0.0), limit=False)
    assert r.theta.max() > HI
