"""a-axis frf (twin/studies/frf.py): the measured response against the two-mass formula of
docs/model.md, computed here, and the rigid drive's integrator; the command's files and its
bad input."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from twin.cli import main
from twin.studies import frf, frf_loop

try:                                   # tests/ as a package or as a plain directory
    from tests.conftest import A, I_B, I_WG, J_B1, J_B2, J_E, J_G, J_M, J_W0, mesh_c1
except ImportError:                    # pragma: no cover
    from conftest import A, I_B, I_WG, J_B1, J_B2, J_E, J_G, J_M, J_W0, mesh_c1

J_1, A_2, C1 = J_M + J_E + J_B1, (J_W0 + J_B2) * I_WG, mesh_c1()


def formula(k):
    J_2 = (A_2 + C1 * J_G) / (I_B ** 2 * I_WG)          # the fwd mode's reflected gear side
    return (math.sqrt(k * (1 / J_1 + 1 / J_2)) / (2 * math.pi),
            math.sqrt(k / J_2) / (2 * math.pi), J_2)


@pytest.fixture(scope="module")
def compliant():
    raw = {"name": "belt", "sim": {"dt_physics": 1e-4},
           "plant": {"belt_stiffness": 1e4, "belt_damping": 0.2}}
    return frf.measure(raw, frf.Experiment(0.2, 1.0, 0.5, 3, None))


def test_resonances_match_the_two_mass_formula(compliant):
    m = compliant
    f_r, f_a, _ = formula(1e4)
    assert m["mode"] == "fwd" and m["mode_fraction"] == 1.0
    assert abs(m["resonance_hz"] - f_r) <= 0.003 * f_r, (m["resonance_hz"], f_r)   # 0.15 %
    assert abs(m["antiresonance_hz"] - f_a) <= 0.002 * f_a, (m["antiresonance_hz"], f_a)
    assert m["belt"]["resonance_formula_hz"] == pytest.approx(f_r, rel=1e-6)


def test_gain_and_coherence_away_from_the_notch(compliant):
    m = compliant
    f, G = m["f"], m["G"]
    f_r, f_a, J_2 = formula(1e4)
    s = 2j * np.pi * f
    k, c = 1e4, 0.2
    want = (J_2 * s ** 2 + c * s + k) / (s * (J_1 * J_2 * s ** 2 + c * (J_1 + J_2) * s +
                                             k * (J_1 + J_2)))
    sel = (f >= 20) & (f <= 120)
    np.testing.assert_allclose(np.abs(G[sel]), np.abs(want[sel]), rtol=0.003)   # 0.07 %
    assert np.all(m["coherence"][f >= 10] > 0.999)


def test_rigid_drive_is_an_integrator_without_resonance():
    raw = {"name": "rigid", "sim": {"dt_physics": 1e-3}}
    m = frf.measure(raw, frf.Experiment(0.2, 1.0, 0.5, 3, 200.0))
    assert m["resonance_hz"] is None and m["antiresonance_hz"] is None and m["belt"] is None
    J = (A + C1 * J_G) / (I_B ** 2 * I_WG)                # the whole drive on the motor shaft
    sel = (m["f"] >= 20) & (m["f"] <= 100)
    f, dt = m["f"][sel], 1e-3
    # the integrator 1/(J s) sampled with the torque held a step: dt / (J · 2 sin(π f dt))
    np.testing.assert_allclose(np.abs(m["G"][sel]), dt / (J * 2 * np.sin(np.pi * f * dt)),
                               rtol=0.003)


def test_command_writes_the_three_files(tmp_path):
    sc = tmp_path / "rigid.toml"
    sc.write_text('name = "rigid"\n[sim]\ndt_physics = 0.001\n')
    out = tmp_path / "out"
    rc = main(["frf", str(sc), "--out", str(out), "--period", "0.5", "--periods", "2",
               "--fmax", "100"])
    assert rc == 0
    rows = list(csv.reader((out / "frf.csv").open()))
    assert rows[0] == ["frequency_hz", "gain_db", "phase_deg", "coherence"]
    assert len(rows) == 1 + 50 - 0                       # lines 2, 4, ..., 100 Hz
    assert float(rows[1][0]) == 2.0
    info = json.loads((out / "frf.json").read_text())
    assert info["mode"] == "fwd" and info["resonance_hz"] is None
    assert (out / "frf.png").stat().st_size > 1000
    assert "open_loop" not in info and not (out / "open_loop.csv").exists()   # no controller


@pytest.mark.parametrize("args,what", [(["--speed", "0"], "--speed"),
                                       (["--periods", "1"], "--periods"),
                                       (["--fmax", "600"], "--fmax"),
                                       (["--period", "0.0015"], "--period"),
                                       (["--period", "0.015"], "--period")])
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, args, what):
    # 0.0015 s is not a whole number of the 1 ms physics steps, 0.015 s not of the PD's
    # 10 ms control periods (its open loop is measured too)
    sc = tmp_path / "rigid.toml"
    sc.write_text('name = "rigid"\n[sim]\ndt_physics = 0.001\ndt_control = 0.01\n'
                  '[controller]\nkind = "pd"\nkp = 100.0\nkd = 10.0\n')
    rc = main(["frf", str(sc), "--out", str(tmp_path / "o")] + args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and what in err[0]
    assert not (tmp_path / "o" / "frf.json").exists()


# -- the open loop of a controller (twin/studies/frf_loop.py) -----------------------------------
# The analytic loop, computed here: the rigid plant in fwd on the gear side,
# (A + C1 J_g) θ̈ = i_b τ − C1 b θ̇ (eq. 1 linearised; the load's m g d cos θ is the operating
# point's), its zero-order-hold equivalent at the control period T (exact, by the matrix
# exponential): τ_k held on [t_k, t_k+1), θ and θ̇ sampled at t_k+1 (the one-period delay),
# and the controllers' discrete laws (controllers/pid.py, controllers/cascade.py): integral
# I_k = T Σ_{j<k} e_j = T/(z − 1) e, velocity estimate (1 − 1/z)/T θ or the true θ̇.
def plant_z(f, T, b=0.0, velocity="ideal"):
    from scipy.linalg import expm
    Jg = A + C1 * J_G
    M = np.zeros((3, 3))
    M[0, 1], M[1, 1], M[1, 2] = T, -C1 * b / Jg * T, I_B / Jg * T
    E = expm(M)
    Phi, Gam = E[:2, :2], E[:2, 2]
    z = np.exp(2j * np.pi * np.atleast_1d(f) * T)
    P = np.array([np.linalg.solve(zz * np.eye(2) - Phi, Gam) for zz in z])
    P_th, P_w = P[:, 0], P[:, 1]
    if velocity == "estimate":
        P_w = P_th * (1 - 1 / z) / T
    return z, P_th, P_w


def pid_loop(f, T, kp, ki, kd, b, velocity):
    z, P_th, P_w = plant_z(f, T, b, velocity)
    return (kp + ki * T / (z - 1)) * P_th + kd * P_w


def cascade_loops(f, T, kv, kp, ti, velocity):
    """(plant input, speed, position): L = C_PI N (kv P_θ + P_ω), L_ω = C_PI N P_ω,
    L_x = C_PI N kv P_θ / (1 + L_ω)."""
    z, P_th, P_w = plant_z(f, T, 0.0, velocity)
    N = I_B * I_WG
    C = kp * (1 + T / (ti * (z - 1)))
    L_w = C * N * P_w
    return C * N * (kv * P_th + P_w), L_w, C * N * kv * P_th / (1 + L_w)


def analytic_margins(loop, m):
    """The analytic loop's crossovers by root finding near the measured ones (brentq)."""
    from scipy.optimize import brentq
    gf, pf = m["gain_crossover_hz"], m["phase_crossover_hz"]
    fg = brentq(lambda x: abs(loop(x)[0]) - 1.0, 0.8 * gf, 1.2 * gf, xtol=1e-10)
    pm = 180.0 + math.degrees(np.angle(-loop(fg)[0])) - 180.0     # 180 + ∠L, in (−180, 180]
    out = {"gain_crossover_hz": fg, "phase_margin_deg": pm}
    if pf is not None:
        fp = brentq(lambda x: np.angle(-loop(x)[0]), 0.9 * pf, 1.1 * pf, xtol=1e-10)
        out.update(phase_crossover_hz=fp, gain_margin_db=-20 * math.log10(abs(loop(fp)[0])))
    return out


T_LOOP = 2e-3
LOOP_SIM = {"dt_physics": 1e-3, "dt_control": T_LOOP}      # two physics steps a period


@pytest.fixture(scope="module")
def cascade_loop():
    raw = {"name": "cascade", "sim": LOOP_SIM,
           "sensors": {"encoder_step_deg": 0.0, "velocity": "estimate"},
           "controller": {"kind": "cascade", "kv": 30.7, "kp": 1.45, "ti": 0.569}}
    return frf_loop.measure_loop(raw, frf.Experiment(0.2, 1.0, 0.5, 3, None))


def assert_matches(f, L, want, coherence, db, deg):
    sel = coherence >= frf_loop.COHERENCE_MIN          # the lines the margins use
    assert sel.sum() >= 0.95 * len(f)
    err = L[sel] / want[sel]
    assert np.max(np.abs(20 * np.log10(np.abs(err)))) <= db
    assert np.max(np.abs(np.degrees(np.angle(err)))) <= deg


def test_cascade_open_loop_matches_the_discrete_analytic_loop(cascade_loop):
    m = cascade_loop
    assert m["mode_fraction"] == 1.0 and m["saturated_fraction"] == 0.0
    f = m["f"]
    assert f[0] == 2.0 and f[-1] == 248.0                  # 2 Hz lines below 1/(2 T)
    L, L_w, L_x = cascade_loops(f, T_LOOP, 30.7, 1.45, 0.569, "estimate")
    # measured: ≤ 0.0003 dB and 0.004° on every line (coherence ≥ 0.9999997)
    assert_matches(f, m["loops"]["plant_input"], L, m["coherence"], 0.001, 0.01)
    info = frf_loop.summary(m)["loops"]
    got = info["plant_input"]
    want = analytic_margins(lambda x: cascade_loops(x, T_LOOP, 30.7, 1.45, 0.569,
                                                    "estimate")[0], got)
    # measured (interpolated between the 2 Hz lines) against the root of the analytic loop:
    # PM 54.71 against 54.79 deg at 9.41 Hz, GM 25.2614 against 25.2614 dB at 122.40 Hz
    assert got["phase_margin_deg"] == pytest.approx(want["phase_margin_deg"], abs=0.3)
    assert got["gain_crossover_hz"] == pytest.approx(want["gain_crossover_hz"], rel=2e-3)
    assert got["gain_margin_db"] == pytest.approx(want["gain_margin_db"], abs=0.02)
    assert got["phase_crossover_hz"] == pytest.approx(want["phase_crossover_hz"], rel=1e-3)
    assert info["plant_input"]["derived"] is False and info["speed"]["derived"] is True


def test_cascade_speed_and_position_loops_from_its_signals(cascade_loop):
    m = cascade_loop
    f = m["f"]
    _, L_w, L_x = cascade_loops(f, T_LOOP, 30.7, 1.45, 0.569, "estimate")
    # measured: speed ≤ 0.013 dB, 0.15° to 150 Hz; position ≤ 0.085 dB, 0.55° to 60 Hz
    # (w_ref alone drifts more than u: its leakage does not cancel; and L − L_ω is a small
    # difference above the band, where it is not checked)
    for name, want, top, db, deg in (("speed", L_w, 150, 0.03, 0.3),
                                     ("position", L_x, 60, 0.15, 1.0)):
        sel = f <= top
        err = m["loops"][name][sel] / want[sel]
        assert np.max(np.abs(20 * np.log10(np.abs(err)))) <= db, name
        assert np.max(np.abs(np.degrees(np.angle(err)))) <= deg, name
    info = frf_loop.summary(m)["loops"]
    # measured against analytic: speed PM 82.17 / 82.16 deg, GM 25.796 / 25.796 dB;
    # position PM 61.03 / 61.22 deg, GM 29.15 / 29.06 dB (interpolated between lines)
    for name, j, deg, db in (("speed", 1, 0.1, 0.02), ("position", 2, 0.3, 0.15)):
        got = info[name]
        want = analytic_margins(lambda x: cascade_loops(x, T_LOOP, 30.7, 1.45, 0.569,
                                                        "estimate")[j], got)
        assert got["phase_margin_deg"] == pytest.approx(want["phase_margin_deg"], abs=deg)
        assert got["gain_margin_db"] == pytest.approx(want["gain_margin_db"], abs=db)


def test_pid_open_loop_with_viscous_friction_matches_the_analytic_loop():
    kp, ki, kd, b = 3000.0, 3000.0, 150.0, 500.0
    raw = {"name": "pid", "sim": LOOP_SIM, "plant": {"viscous": b},
           "sensors": {"encoder_step_deg": 0.0, "velocity": "ideal"},
           "controller": {"kind": "pid", "kp": kp, "ki": ki, "kd": kd}}
    m = frf_loop.measure_loop(raw, frf.Experiment(0.2, 1.0, 0.5, 3, None))
    assert m["mode_fraction"] == 1.0
    f = m["f"]
    want = pid_loop(f, T_LOOP, kp, ki, kd, b, "ideal")
    # measured: ≤ 0.011 dB, 0.16° (the PID's integral settles slowly: the start transient,
    # not a parabola, is what the drift removal leaves)
    assert_matches(f, m["loops"]["plant_input"], want, m["coherence"], 0.02, 0.25)
    got = frf_loop.summary(m)["loops"]["plant_input"]
    want = analytic_margins(lambda x: pid_loop(x, T_LOOP, kp, ki, kd, b, "ideal"), got)
    # measured: 61.52 against 61.62 deg at 5.4 Hz: the phase interpolated between the lines
    # at 4 and 6 Hz
    assert got["phase_margin_deg"] == pytest.approx(want["phase_margin_deg"], abs=0.3)
    assert got["gain_crossover_hz"] == pytest.approx(want["gain_crossover_hz"], rel=0.01)
    # a PD on a double integrator with the true velocity: the phase stays above -180 deg
    assert got["gain_margin_db"] is None and "no phase crossover" in got["notes"][-1]


def test_a_belt_cuts_the_gain_margin_at_its_resonance():
    # a PID of high gain on the A-axis angle (not collocated with the motor), at 0.5 ms with
    # the velocity estimate: on the rigid plant the phase reaches -180 deg only near the
    # Nyquist frequency; behind the belt it does at the resonance, where the gain peaks
    kd = 150.0
    ctrl = {"kind": "pid", "kp": 20 * kd, "ki": 20 * kd, "kd": kd}
    out = {}
    for name, plant in (("rigid", {}), ("belt", {"belt_stiffness": 1e4, "belt_damping": 0.2})):
        raw = {"name": name, "sim": {"dt_physics": 1e-4, "dt_control": 5e-4}, "plant": plant,
               "sensors": {"encoder_step_deg": 0.0, "velocity": "estimate"},
               "controller": ctrl}
        m = frf_loop.measure_loop(raw, frf.Experiment(0.2, 1.0, 0.25, 3, None))
        assert m["mode_fraction"] == 1.0 and m["saturated_fraction"] == 0.0
        out[name] = frf_loop.summary(m)["loops"]["plant_input"]
    f_r = formula(1e4)[0]
    rigid, belt = out["rigid"], out["belt"]
    # measured: rigid 42.5 dB at 498 Hz; belt 3.7 dB at 204.7 Hz (f_r 206.9 Hz)
    assert rigid["gain_margin_db"] > 40 and rigid["phase_crossover_hz"] > 450
    assert belt["gain_margin_db"] < rigid["gain_margin_db"] - 30
    assert 0 < belt["gain_margin_db"] < 6
    assert abs(belt["phase_crossover_hz"] - f_r) < 0.03 * f_r
    # the band below is the same loop: the crossover and the phase margin hardly move
    assert belt["gain_crossover_hz"] == pytest.approx(rigid["gain_crossover_hz"], rel=0.02)


def test_margins_of_a_known_loop_and_none_without_a_crossing():
    f = np.arange(1.0, 200.0, 1.0)
    s = 2j * np.pi * f
    L = 100.0 / s * np.exp(-s * 2e-3)          # crossover at 100/2π Hz, phase -90 - 0.72 f deg
    m = frf_loop.margins(f, L)
    fc = 100 / (2 * np.pi)
    assert m["gain_crossover_hz"] == pytest.approx(fc, rel=1e-3)
    assert m["phase_margin_deg"] == pytest.approx(90 - 360 * fc * 2e-3, abs=0.01)
    fp = 0.25 / 2e-3                            # -180 deg at 125 Hz
    assert m["phase_crossover_hz"] == pytest.approx(fp, rel=1e-3)
    assert m["gain_margin_db"] == pytest.approx(20 * np.log10(2 * np.pi * fp / 100), abs=0.01)
    low = frf_loop.margins(f, 0.01 / s)
    assert low["phase_margin_deg"] is None and low["gain_margin_db"] is None
    assert len(low["notes"]) == 2 and "no gain crossover" in low["notes"][0]
    coh = np.ones_like(f)
    coh[:3] = 0.5
    assert "3 of 199 lines left out" in frf_loop.margins(f, L, coh)["notes"][0]


def test_command_with_a_controller_writes_the_open_loop(tmp_path):
    sc = tmp_path / "cascade.toml"
    # the encoder not quantised: at 2 ms its 0.0001 deg step would be a velocity estimate
    # of 0.16 rad/s steps on the motor, above what the 1 Nm multisine moves at 100 Hz
    sc.write_text('name = "cascade"\n[sim]\ndt_physics = 0.001\ndt_control = 0.002\n'
                  '[sensors]\nencoder_step_deg = 0.0\n'
                  '[controller]\nkind = "cascade"\nkv = 30.7\nkp = 1.45\nti = 0.569\n')
    out = tmp_path / "out"
    args = ["frf", str(sc), "--out", str(out), "--period", "0.5", "--periods", "3",
            "--fmax", "200"]
    assert main(args) == 0
    info = json.loads((out / "frf.json").read_text())
    ol = info["open_loop"]
    assert ol["loop"] == "plant_input" and ol["controller"] == "cascade"
    assert set(ol["loops"]) == {"plant_input", "speed", "position"}
    assert ol["loops"]["plant_input"]["gain_margin_db"] == pytest.approx(25.26, abs=0.02)
    rows = list(csv.reader((out / "open_loop.csv").open()))
    assert rows[0][:3] == ["frequency_hz", "plant_input_gain_db", "plant_input_phase_deg"]
    assert rows[0][-1] == "coherence" and len(rows) == 1 + 100   # 2, 4, ..., 200 Hz
    plant = list(csv.reader((out / "frf.csv").open()))
    assert plant[0] == ["frequency_hz", "gain_db", "phase_deg", "coherence"]
    assert len(plant) == 1 + 100
    # the plant alone into the same folder: the set is replaced whole (no open_loop.csv of
    # the run before left beside the new files)
    assert main(args + ["--plant-only"]) == 0
    assert "open_loop" not in json.loads((out / "frf.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == ["frf.csv", "frf.json", "frf.png"]
