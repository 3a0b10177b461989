"""How late ``a-axis serve --realtime`` runs its periods with a subscribing client.

Starts ``a-axis serve SCENARIO --realtime`` on a free loopback port, connects one asyncua
client that subscribes (10 ms publishing interval) to the axis's outputs, calls ``Start()``,
waits for ``Status = done``, stops the server (SIGTERM) and prints the pacing figures of its
metrics.json with the server's CPU time and the machine's load.

    python tools/opcua_lateness.py [--duration S] [--no-subscription] [--fifo]

``--fifo`` puts the server under SCHED_FIFO priority 10 (as ``chrt -f 10 a-axis serve ...``
would; needs root or CAP_SYS_NICE).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from asyncua import Client

ROOT = Path(__file__).resolve().parents[1]
OUTPUTS = ("ActualPosition", "ActualVelocity", "AppliedTorque", "SimTime", "Setpoint", "Status",
           "Mode")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def client(url: str, subscribe: bool) -> int:
    got = {"n": 0}

    class Handler:
        def datachange_notification(self, node, val, data):
            got["n"] += 1

    async with Client(url, timeout=20) as c:
        idx = await c.get_namespace_index("urn:a-axis-twin")
        axis = await c.nodes.objects.get_child(f"{idx}:AAxis")
        nodes = {name: await axis.get_child(f"{idx}:{name}") for name in OUTPUTS}
        if subscribe:
            sub = await c.create_subscription(10, Handler())
            await sub.subscribe_data_change(list(nodes.values()))
        await axis.call_method(f"{idx}:Start")
        for _ in range(100_000):
            if await nodes["Status"].read_value() != "running":
                break
            await asyncio.sleep(0.05)
    return got["n"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper" / "sine_pid.toml"))
    ap.add_argument("--duration", type=float, default=5.0, help="simulated s (default 5)")
    ap.add_argument("--no-subscription", action="store_true")
    ap.add_argument("--fifo", action="store_true", help="serve under SCHED_FIFO priority 10")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "twin.cli", "serve", a.scenario, "--realtime",
               "--endpoint", "opc.tcp://127.0.0.1:0/a-axis/", "--out", f"{tmp}/out",
               "--cert-dir", f"{tmp}/pki", "--set", f"sim.duration={a.duration}",
               "--set", "metrics.settle_time=0"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            line = proc.stdout.readline()
            url = re.search(r"serving (opc\.tcp://\S+)", line).group(1)
            if a.fifo:
                os.sched_setscheduler(proc.pid, os.SCHED_FIFO, os.sched_param(10))
            c0, t0 = cpu_s(proc.pid), time.monotonic()
            notified = asyncio.run(client(url, not a.no_subscription))
            cpu, wall = cpu_s(proc.pid) - c0, time.monotonic() - t0
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=60)
        met = json.loads(Path(f"{tmp}/out/metrics.json").read_text())
    keys = ("paced_periods", "lateness_p99_s", "lateness_max_s", "overruns", "real_time_factor")
    print(json.dumps({**{k: met[k] for k in keys}, "notifications": notified,
                      "server_cpu_s": round(cpu, 2), "wall_s": round(wall, 2),
                      "load_1min": os.getloadavg()[0], "fifo": a.fifo}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
