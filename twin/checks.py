"""The command line's input checks, one function per kind of value, shared by every command.

Each returns the checked value (converted where that helps) or raises
:class:`twin.errors.ScenarioError` (``flag`` names the option, ``src`` the file the command
reads): one line, exit 2, before anything runs or is written.
"""

from __future__ import annotations

import math
import os
import socket
import stat
from pathlib import Path

from twin.errors import ScenarioError

SEED_MAX = 2**32 - 1          # numpy's and optuna's seeds are 32-bit
PASSWORD_MAX_BYTES = 4096
CONNECT_TIMEOUT_S = 0.5       # s: how long --connect's viewer may take to accept


def max_workers() -> int:
    """The most local worker processes a command starts: 4 per core (more only thrash, and
    a cluster of 100 000 processes never comes up)."""
    return 4 * (os.cpu_count() or 1)


def nonempty(value: str | None, flag: str, src) -> str | None:
    """None (not given) passes; an empty or blank path is refused."""
    if value is not None and not str(value).strip():
        raise ScenarioError(flag, "empty path", src)
    return value


def out_dir(value: str | None, default: Path, names, flag: str, src) -> Path:
    """An output folder (``default`` when not given) in which the files ``names`` can be
    written: '' refused, a folder that is a file refused, unwritable refused."""
    from twin.outputs.files import check_writable
    nonempty(value, flag, src)
    out = Path(value) if value is not None else Path(default)
    if out.exists() and not out.is_dir():
        raise ScenarioError(flag, f"cannot write {out} (it exists and is not a directory)", src)
    for name in names:
        check_writable(out / name, flag, src)
    return out


def out_file(value: str | None, flag: str, src) -> Path | None:
    """An output file (None: not given): '' refused, a directory or a device refused."""
    from twin.outputs.files import check_writable
    if value is None:
        return None
    nonempty(value, flag, src)
    path = Path(value)
    if path.is_dir():
        raise ScenarioError(flag, f"{path} is a directory", src)
    check_writable(path, flag, src)
    return path


def input_file(value, flag: str, src) -> Path:
    """A file to read: it exists and is a regular file (a FIFO with no writer, a device or a
    directory would block or never end)."""
    nonempty(value, flag, src)
    path = Path(value)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ScenarioError(flag, f"{path}: not found", src) from None
    except OSError as e:
        raise ScenarioError(flag, f"{path}: cannot be read ({e.strerror})", src) from None
    if not stat.S_ISREG(st.st_mode):
        raise ScenarioError(flag, f"{path} is not a regular file", src)
    return path


def integer(value, flag: str, src, lo: int, hi: int | None = None, what: str = "") -> int:
    """An int in [lo, hi] (a bool is not one)."""
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= lo and \
        (hi is None or value <= hi)
    if not ok:
        bound = f">= {lo}" + (f" and <= {hi}" if hi is not None else "")
        raise ScenarioError(flag, f"must be an integer {bound}{what}, got {value!r}", src)
    return value


def seed(value, flag: str, src) -> int:
    return integer(value, flag, src, 0, SEED_MAX)


def workers(value, flag: str, src) -> int | None:
    """A local worker count (None: one per core)."""
    if value is None:
        return None
    n = max_workers()
    return integer(value, flag, src, 1, n, f" (4 per core on this machine: {n})")


def positive(value, flag: str, src, unit: str = "", allow_inf: bool = False) -> float:
    """A number > 0, finite unless ``allow_inf``."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0 and \
        (math.isfinite(value) or (allow_inf and value == math.inf))
    if not ok:
        raise ScenarioError(flag, f"must be a {'' if allow_inf else 'finite '}number > 0"
                            f"{' ' + unit if unit else ''}, got {value!r}", src)
    return float(value)


def duration(value, flag: str, src, allow_inf: bool = False) -> float:
    """A simulated duration in s."""
    if not allow_inf and isinstance(value, float) and math.isinf(value):
        raise ScenarioError(flag, "inf (a twin that runs until stopped) is not possible here: "
                            "give a finite duration (s)", src)
    return positive(value, flag, src, "s", allow_inf)


def factor(value, flag: str, src) -> float | None:
    """A real-time factor (simulated s per wall s); None: not given."""
    if value is None:
        return None
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ScenarioError(flag, f"must be a positive factor (simulated s per wall s), got "
                            f"{value:g}", src)
    return float(value)


def port(value, flag: str, src) -> int:
    """A TCP port to listen on or connect to, 1-65535 (0 would be a random one)."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value < 65536:
        raise ScenarioError(flag, f"port must be 1-65535, got {value}", src)
    return value


def endpoint(url: str, flag: str, src, scheme: str = "opc.tcp") -> tuple[str, int]:
    """``scheme://HOST:PORT/PATH`` → (host, port)."""
    from urllib.parse import urlsplit
    expected = f"expected {scheme}://HOST:PORT/PATH, got {url!r}"
    try:
        parts = urlsplit(str(url))
        host, p = parts.hostname, parts.port
    except ValueError:            # e.g. "[::1:48412" (an unclosed IPv6 bracket), a bad port
        raise ScenarioError(flag, expected, src) from None
    if parts.scheme != scheme or not host or p is None:
        raise ScenarioError(flag, expected, src)
    return host, port(p, flag, src)


def rerun_url(url: str | None, flag: str, src, reachable: bool = True) -> str | None:
    """A Rerun viewer's or server's gRPC URL (rerun+http://HOST:PORT/proxy, rerun://,
    rerun+https://); with ``reachable``, something must accept a connection there now
    (rerun itself would only log warnings and the run would stream to nowhere)."""
    if url is None:
        return None
    expected = (f"expected rerun+http://HOST:PORT/proxy (or rerun://, rerun+https://), got "
                f"{url!r}")
    if not (url.startswith(("rerun://", "rerun+http://", "rerun+https://"))
            and url.rstrip("/").endswith("/proxy")):
        raise ScenarioError(flag, expected, src)
    from urllib.parse import urlsplit
    try:
        parts = urlsplit(url)
        host, p = parts.hostname, parts.port
    except ValueError:
        raise ScenarioError(flag, expected, src) from None
    if not host:
        raise ScenarioError(flag, expected, src)
    if p is None:
        p = 443 if parts.scheme == "rerun+https" else 9876
    if reachable:
        try:
            with socket.create_connection((host, p), timeout=CONNECT_TIMEOUT_S):
                pass
        except OSError as e:
            why = e.strerror or type(e).__name__
            raise ScenarioError(flag, f"no viewer or server at {url} ({why})", src) from None
    return url


def password_file(value, flag: str, src) -> str:
    """The password in a file: a regular file of one line of UTF-8 text (the line end
    dropped), not empty, at most PASSWORD_MAX_BYTES."""
    path = input_file(value, flag, src)
    try:
        with open(path, "rb") as f:
            data = f.read(PASSWORD_MAX_BYTES + 1)
    except OSError as e:
        raise ScenarioError(flag, f"cannot read {path} ({e.strerror})", src) from None
    if len(data) > PASSWORD_MAX_BYTES:
        raise ScenarioError(flag, f"{path} is longer than {PASSWORD_MAX_BYTES} bytes: not a "
                            "password file", src)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ScenarioError(flag, f"{path} is not UTF-8 text", src) from None
    text = text[:-1] if text.endswith("\n") else text
    text = text[:-1] if text.endswith("\r") else text
    if any(c in text for c in "\r\n") or any(ord(c) < 32 and c != "\t" for c in text):
        raise ScenarioError(flag, f"{path} must hold one line of text (the password)", src)
    if not text:
        raise ScenarioError(flag, f"{path} is empty", src)
    return text
