"""Interoperability: node-opcua, an OPC UA stack nobody here wrote, against ``a-axis serve``
over the loopback. tests/interop/client.js trusts the server's certificate, connects with
Basic256Sha256 SignAndEncrypt and a login, browses, reads, writes three items at once (one out
of range), calls Step(10) and reads the axis; the angle it reads is the twin's bit for bit.
node-opcua comes from tests/interop/package-lock.json (``npm ci`` there; .ci/run does it)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess

import pytest

pytest.importorskip("asyncua")
from opcua_support import ROOT, START_TIMEOUT, serve, stop, url_of, wait_ready   # noqa: E402
from twin.core.loop import ClosedLoop                            # noqa: E402
from twin.core.twin import Twin                                  # noqa: E402

INTEROP = ROOT / "tests" / "interop"
SINE_PID = ROOT / "scenarios" / "paper" / "sine_pid.toml"
NODE = shutil.which("node")


@pytest.mark.skipif(NODE is None, reason="node (Node.js) is not installed: the node-opcua "
                                         "interoperability test needs it (CI has it)")
def test_node_opcua_browses_reads_writes_and_steps_the_twin(tmp_path):
    installed = (INTEROP / "node_modules" / "node-opcua-client").is_dir()
    if not installed and not os.environ.get("CI"):   # CI installs it (.ci/run): there, a failure
        pytest.skip("node-opcua is not installed: `npm ci --prefix tests/interop` installs it")
    assert installed, "node-opcua is not installed: run `npm ci` in tests/interop (.ci/run does)"
    (tmp_path / "pw").write_text("s3cret-ä\n", encoding="utf-8")
    proc = serve(str(SINE_PID), "--endpoint", "opc.tcp://127.0.0.1:0/a-axis/", "--out",
                 str(tmp_path / "out"), "--cert-dir", str(tmp_path / "pki"), "--user", "op",
                 "--password-file", str(tmp_path / "pw"))
    try:
        url = url_of(wait_ready(proc))
        r = subprocess.run([NODE, "client.js", url, str(tmp_path / "pki" / "server-cert.der"),
                            str(tmp_path / "node-pki"), "op", "s3cret-ä"], cwd=INTEROP,
                           capture_output=True, text=True, timeout=START_TIMEOUT)
    finally:
        rc, _, err, _ = stop(proc, signal.SIGTERM)
    assert r.returncode == 0, r.stderr
    # node-opcua logs on stdout too: the result is the script's JSON line
    got = json.loads([line for line in r.stdout.splitlines() if line.startswith("{")][-1])
    assert rc == 0, err
    assert sorted(map(tuple, got["endpoints"])) == [
        ("Basic256Sha256", "Sign"), ("Basic256Sha256", "SignAndEncrypt"), ("None", "None")]
    assert {"ActualPosition", "Setpoint", "TorqueCommand", "Step", "Reset",
            "Start"} <= set(got["children"])
    assert got["buildInfo"]["ProductName"] == "A-axis digital twin"
    assert got["unit"] == "rad"
    # each item of the write has its own status: the out-of-range one refused, the others applied
    assert got["writeCodes"] == ["Good", "BadOutOfRange", "Good"]
    assert (got["stepStatus"], got["advanced"], got["badStepStatus"]) == \
        ("Good", 10, "BadInvalidArgument")
    assert got["ControlSource"] == "external" and got["AppliedTorque"] == 5.0
    assert got["SimTime"] == pytest.approx(0.1, abs=1e-12)
    # the same ten periods of 5 Nm on the loop, by hand: the encoder angle bit for bit
    loop = ClosedLoop(Twin(SINE_PID))
    loop.reset()
    for _ in range(10):
        loop.step(5.0)
    theta = loop.obs.measurement.theta
    assert got["ActualPositionHex"] == struct.pack(">d", theta).hex()
    assert theta > 0.0           # it moved
