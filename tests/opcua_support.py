"""What the OPC UA tests share: a server on a free loopback port in the test's event loop, the
AAxis nodes of a client, and ``a-axis serve`` as a subprocess (started, waited for, stopped by
a signal). Every wait has a timeout. The server's certificate goes to a temporary folder."""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from asyncua import ua

from twin.core.runner import prepare
from twin.faces.opcua import AxisServer, Security, serve_until

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 20.0      # s, for any one wait on the server
START_TIMEOUT = 120.0   # s, for a server to listen: asyncua builds its standard address space
                        # on each start (~1 s of CPU; tens of s on this machine under load)
LIMIT = 50.0        # Nm, the default plant's torque limit
SINE = {"name": "opcua-check", "sim": {"duration": 2.0, "x0": [0.5, 0.0]},
        "reference": {"kind": "sine", "amplitude": 0.5, "omega": 3.141592653589793},
        "controller": {"kind": "pid"}}
_PKI = tempfile.TemporaryDirectory(prefix="a-axis-test-pki-")
PKI = Path(_PKI.name)          # one certificate for the tests' servers (removed at exit)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint() -> str:
    return f"opc.tcp://127.0.0.1:{free_port()}/a-axis/"


@contextlib.asynccontextmanager
async def running(scenario, auth=None, url=None, security=None, realtime=None):
    """An AxisServer on a free loopback port, served in this event loop, closed after."""
    url = url or "opc.tcp://127.0.0.1:0/a-axis/"
    server = AxisServer(prepare(scenario), url, auth=auth, realtime=realtime,
                        security=security or Security(PKI))
    stop = asyncio.Event()
    ready = asyncio.Event()
    task = asyncio.create_task(serve_until(server, stop, ready.set))
    waiter = asyncio.create_task(ready.wait())
    await asyncio.wait({task, waiter}, timeout=START_TIMEOUT,
                       return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        task.result()                 # raises what went wrong
    assert ready.is_set(), "server did not start"
    try:
        yield server, server.url
    finally:
        stop.set()
        await asyncio.wait_for(task, TIMEOUT)


class Axis:
    """The AAxis nodes of a connected client, by name."""

    def __init__(self, client, idx, obj, children):
        self.client, self.idx, self.obj = client, idx, obj
        self.n = children

    @classmethod
    async def of(cls, client):
        idx = await client.get_namespace_index("urn:a-axis-twin")
        obj = await client.nodes.objects.get_child(f"{idx}:AAxis")
        children = {}
        for node in await obj.get_children():
            children[(await node.read_browse_name()).Name] = node
        return cls(client, idx, obj, children)

    async def step(self, n=1):
        return await self.obj.call_method(f"{self.idx}:Step", ua.Variant(n, ua.VariantType.UInt32))

    async def call(self, name, *args):
        return await self.obj.call_method(f"{self.idx}:{name}", *args)


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, START_TIMEOUT + 120.0))


# -- the command line (a subprocess) -----------------------------------------------------------
def cli_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k != "A_AXIS_OPCUA_PASSWORD"}
    env["PYTHONPATH"] = str(ROOT)
    return env


def serve_args(*args) -> list[str]:
    """``a-axis serve ARGS`` with the tests' certificate folder (unless one is given)."""
    extra = [] if any(a in ("--cert-dir", "--cert") for a in args) else ["--cert-dir", str(PKI)]
    return [sys.executable, "-m", "twin.cli", "serve", *args, *extra]


def serve(*args, cwd=None):
    return subprocess.Popen(serve_args(*args), cwd=cwd, env=cli_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def serve_refused(*args, timeout=START_TIMEOUT):
    """``a-axis serve ARGS`` run to its end (a refusal): (exit status, stderr lines)."""
    r = subprocess.run(serve_args(*args), capture_output=True, text=True, env=cli_env(),
                       timeout=timeout)
    return r.returncode, r.stderr.strip().splitlines()


def wait_ready(proc) -> str:
    """Wait for the 'serving' line (the server is up) or the process's end; the line."""
    line = ""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    if sel.select(timeout=START_TIMEOUT):
        line = proc.stdout.readline()
    if "serving" not in line:
        proc.kill()
        out, err = proc.communicate(timeout=TIMEOUT)
        pytest.fail(f"server did not start: {line}{out}{err}")
    return line


def url_of(line: str) -> str:
    """The endpoint a 'serving' line names."""
    return re.search(r"serving (opc\.tcp://\S+)", line).group(1)


def stop(proc, sig=signal.SIGTERM):
    """Signal the server and wait for its end: (exit status, stdout, stderr, seconds)."""
    t0 = time.monotonic()
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=TIMEOUT)
        pytest.fail("server did not stop on a signal")
    return proc.returncode, out, err, time.monotonic() - t0
