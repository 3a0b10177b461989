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
from twin.studies import frf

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


@pytest.mark.parametrize("args,what", [(["--speed", "0"], "--speed"),
                                       (["--periods", "1"], "--periods"),
                                       (["--fmax", "600"], "--fmax")])
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, args, what):
    sc = tmp_path / "rigid.toml"
    sc.write_text('name = "rigid"\n[sim]\ndt_physics = 0.001\n')
    rc = main(["frf", str(sc), "--out", str(tmp_path / "o")] + args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and what in err[0]
    assert not (tmp_path / "o" / "frf.json").exists()
