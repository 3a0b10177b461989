"""The compliant belt ([plant] belt_stiffness): the MuJoCo model with the motor's own hinge and
the belt tendon, its accelerations in every mesh mode against the two-DOF equations written
here, and its event-located stepping against the independent oracle (tests/oracle_belt.py)."""
from __future__ import annotations

import functools
import math

import mujoco
import numpy as np
import pytest

from twin.core.runner import simulate
from twin.core.params import PlantParams
from twin.core.plant import Plant
from twin.core.scenario import from_dict
from twin.core.wormgear import BACK, FWD, STUCK
from twin.errors import ScenarioError

try:                                   # tests/ as a package or as a plain directory
    from tests import oracle_belt
    from tests.conftest import A, I_B, I_WG, J_B1, J_B2, J_E, J_G, J_M, J_W0, MGD, mesh_c1, mesh_c2
except ImportError:                    # pragma: no cover
    import oracle_belt
    from conftest import A, I_B, I_WG, J_B1, J_B2, J_E, J_G, J_M, J_W0, MGD, mesh_c1, mesh_c2

N = I_B * I_WG
J_1, A_2 = J_M + J_E + J_B1, (J_W0 + J_B2) * I_WG
C1, C2 = mesh_c1(), mesh_c2()
# lowered, raised, stopped and held in one second (fwd, back, stuck, stops, starts)
SCHEDULE = [(0.0, 5.0), (0.3, -8.0), (0.6, -1.0), (0.8, 3.0)]


def test_rigid_plant_has_no_belt():
    p = Plant(PlantParams())
    assert p.belt is None and p.model.nv == 1 and p.model.ntendon == 0
    assert p.model.actuator_trnid[p.i_motor, 0] == p.model.jnt_dofadr[0]


def test_compliant_model_has_the_motor_hinge_and_the_belt():
    p = Plant(PlantParams(belt_stiffness=1e4, belt_damping=0.3))
    v = p.belt.values
    assert p.model.nv == 2 and p.model.ntendon == 1
    assert v.J_1 == pytest.approx(J_1, rel=1e-12) and v.A_2 == pytest.approx(A_2, rel=1e-12)
    assert (v.k, v.c, v.ratio) == (1e4, 0.3, N)
    assert p.derived.A == pytest.approx(A, rel=1e-6)          # the rigid nominal stays
    f_r, f_a = v.frequencies(C1, J_G, I_B)
    J_2 = (A_2 + C1 * J_G) / (I_B ** 2 * I_WG)
    assert f_a == pytest.approx(math.sqrt(1e4 / J_2) / 2 / math.pi, rel=1e-6)
    assert f_r == pytest.approx(math.sqrt(1e4 * (1 / J_1 + 1 / J_2)) / 2 / math.pi, rel=1e-6)


@pytest.mark.parametrize("mode", [FWD, BACK, STUCK])
def test_accelerations_are_the_two_dof_equations(mode):
    k, c, tau_m, th = 1e4, 0.3, 3.0, 0.2
    p = Plant(PlantParams(belt_stiffness=k, belt_damping=c))
    b, m, d = p.belt, p.model, p.data
    p.reset(th, 0.0)
    w = 0.01 if mode != STUCK else 0.0
    d.qvel[p.dof] = w
    d.qpos[b.qadr] += 1e-3
    d.qvel[b.dof] = N * w + 0.5
    p.set_mode(mode)
    d.ctrl[p.i_motor] = tau_m
    mujoco.mj_forward(m, d)
    tau_s = k * (d.qpos[b.qadr] - N * th) + c * (d.qvel[b.dof] - N * w)
    assert tau_s == pytest.approx(k * 1e-3 + c * 0.5, rel=1e-9)       # 10.15 Nm
    C = {FWD: C1, BACK: C2}.get(mode)
    want = 0.0 if mode == STUCK else (I_B * tau_s + C * MGD * math.cos(th)) / (A_2 + C * J_G)
    assert d.qacc[p.dof] == pytest.approx(want, rel=1e-9, abs=0.0)
    assert d.qacc[b.dof] == pytest.approx((tau_m - tau_s) / J_1, rel=1e-9)


@pytest.mark.parametrize("plant,why", [({"belt_stiffness": 0.0}, "> 0"),
                                       ({"belt_stiffness": -5.0}, "> 0"),
                                       ({"belt_stiffness": math.inf}, "finite"),
                                       ({"belt_stiffness": math.nan}, "finite"),
                                       ({"belt_stiffness": 1e4, "belt_damping": -1.0}, ">= 0")])
def test_bad_belt_values_are_bad_input(plant, why):
    with pytest.raises(ScenarioError) as err:
        from_dict({"name": "x", "plant": plant})
    assert "belt_" in str(err.value)


def scenario(k, c, dt, T=1.0, schedule=SCHEDULE, **extra):
    sc = {"name": "belt", "sim": {"duration": T, "dt_physics": dt},
          "controller": {"kind": "open_loop", "torque": [list(map(float, r)) for r in schedule]},
          "sensors": {"encoder_step_deg": 0},
          "plant": {"belt_stiffness": k, "belt_damping": c}}
    sc.update(extra)
    return sc


@functools.lru_cache(maxsize=None)
def compliant_run(k, c, dt):
    r = simulate(scenario(k, c, dt))
    assert r.status == "ok", r.message
    return r


@pytest.mark.parametrize("k,c,dt,tol", [(1e4, 0.5, 1e-4, 1e-9), (1e4, 0.0, 1e-4, 1e-6),
                                        (1e5, 2 * 0.3 * math.sqrt(1e5 * J_1), 5e-5, 1e-9)])
def test_twin_matches_the_oracle_with_stick_and_slip(k, c, dt, tol):
    r = compliant_run(k, c, dt)
    sol = oracle_belt.solve(SCHEDULE, 1.0, k=k, c=c)
    o = sol(r.t)
    assert {"start", "stop"} <= {kind for _, kind in sol.events}
    assert set(np.unique(r.mode)) == {STUCK, FWD, BACK}
    assert np.max(np.abs(r.theta - o["theta"])) <= tol
    assert np.max(np.abs(r.motor_angle - o["motor_angle"])) <= 200 * tol
    assert np.all(r.p_loss >= 0.0)


def test_stuck_rows_hold_theta_exactly_while_the_motor_winds_the_belt():
    r = compliant_run(1e4, 0.5, 1e-4)
    stuck = r.mode == STUCK
    first = np.flatnonzero(~stuck)[0]             # the first start, after the belt wound up
    assert first > 0 and np.all(r.theta[:first] == 0.0) and r.theta[first] > 0.0
    assert r.motor_angle[first] > 0.0 and np.all(np.diff(r.motor_angle[:first + 1]) >= 0)
    # the start is where i_b τ_s reaches the band's lowering edge −C2 τ_l (to one step)
    tau_s = 1e4 * (r.motor_angle - N * r.theta) + 0.5 * (r.motor_velocity - N * r.theta_dot)
    edge = -C2 * MGD / I_B
    assert tau_s[first - 1] <= edge <= tau_s[first] + 1e-9


def test_timeseries_has_the_motor_columns_only_when_compliant(tmp_path):
    from twin.outputs.files import timeseries_csv
    r = compliant_run(1e4, 0.5, 1e-4)
    head = timeseries_csv(r).splitlines()[0].split(",")
    assert head[10:12] == ["motor_angle", "motor_velocity"]
    rigid = simulate(scenario(1e4, 0.0, 1e-3, T=0.05, plant={}))
    assert rigid.motor_angle is None and "motor_angle" not in timeseries_csv(rigid)


def test_controller_sees_the_motor_velocity():
    seen = []

    class Spy:
        def reset(self):
            pass

        def __call__(self, t, m):
            seen.append(m.motor_velocity)
            return 5.0
    r = simulate(scenario(1e4, 0.5, 1e-4, T=0.1), controller=Spy())
    k = np.searchsorted(r.t, 0.05)
    assert seen[5] == r.motor_velocity[k] and seen[5] > 0
    rigid = simulate(scenario(1e4, 0.0, 1e-3, T=0.05, plant={}), controller=Spy())
    assert rigid.status == "ok" and seen[-1] is None


def test_a_physics_step_too_long_for_the_belt_is_bad_input():
    with pytest.raises(ScenarioError) as err:
        simulate(scenario(1e4, 0.0, 0.005))
    assert err.value.where == "sim.dt_physics" and "belt" in str(err.value)


def test_cutting_torque_and_viscous_friction_match_the_oracle():
    """A constant cutting torque (steps from t = 0) and bearing friction behind the belt."""
    sc = scenario(1e4, 0.5, 1e-4, plant={"belt_stiffness": 1e4, "belt_damping": 0.5,
                                         "viscous": 30.0},
                  disturbance={"kind": "steps", "torque": [[0.0, -20.0]]})
    r = simulate(sc)
    assert r.status == "ok", r.message
    o = oracle_belt.solve(SCHEDULE, 1.0, k=1e4, c=0.5, b=30.0, tau_cut=-20.0)(r.t)
    assert set(np.unique(r.mode)) >= {STUCK, FWD}
    assert np.max(np.abs(r.theta - o["theta"])) <= 1e-9


def test_end_stop_holds_a_compliant_axis():
    """Lowered onto the +30° end (plant.joint_limit): θ stops there (θ̇ := 0) while the motor
    runs on into the belt; the wound belt throws the axis back off the end a few times (the
    spring's energy, damped) until it rests on it, pushed."""
    hi = math.radians(30.0)
    sc = scenario(1e4, 0.5, 1e-4, T=1.0, schedule=[(0.0, 10.0)],
                  plant={"belt_stiffness": 1e4, "belt_damping": 0.5, "joint_limit": True})
    sc["sim"]["x0"] = [0.45, 0.0]
    r = simulate(sc)
    assert r.status == "ok", r.message
    assert np.max(r.theta) <= hi
    at = np.flatnonzero(r.theta == hi)
    assert len(at) and r.theta_dot[at[0]] == 0.0
    assert 0.0 < hi - np.min(r.theta[at[0]:]) < 0.02          # bounces back, a little
    last = r.t >= 0.8
    assert np.all(r.theta[last] == hi) and np.all(r.theta_dot[last] == 0.0)
    assert np.all(r.mode[last] == STUCK)


# full torque both ways: the ringing belt carries φ = J_g τ_b − A_2 τ_lt through zero while
# moving, fwd <-> back switches by the dozen (hundreds undamped)
FULL_TORQUE = [(0.0, 50.0), (0.2, 0.0), (0.4, -50.0), (0.6, 0.0)]


@pytest.mark.parametrize("c,dt,tol", [(0.5, 1e-4, 2e-9), (0.0, 5e-5, 1e-6)])
def test_switches_while_moving_match_the_oracle(c, dt, tol):
    sol = oracle_belt.solve(FULL_TORQUE, 1.0, k=1e4, c=c)
    assert sum(kind == "switch" for _, kind in sol.events) >= 10
    r = simulate(scenario(1e4, c, dt, schedule=FULL_TORQUE))
    assert r.status == "ok", r.message
    assert np.max(np.abs(r.theta - sol(r.t)["theta"])) <= tol
