"""A sweep's results.csv and sweep.json: the columns, one complete fsync'ed line appended per
finished run, the checks that let ``--resume`` trust an existing file, and the final rewrite
sorted by run.

``results.csv`` grows as runs finish, one complete line per ``write()`` (``O_APPEND``) then
``fsync``: a killed sweep never leaves half a row, at O(1) cost per row (rewriting the file
through a temporary for each row would cost O(n²) bytes). A write that fails (a full disk)
is cut back to the last complete line before the error goes on. A power cut could still cut
the last line; ``--resume`` drops a last line without its newline, and refuses (bad input,
naming the line) any other line it cannot take for one of this sweep's runs. At the end the
file is rewritten, sorted by run, atomically. ``sweep.json`` beside it holds the hash of the
resolved sweep (the sweep file and the base scenario as parsed), so ``--resume`` refuses a
changed sweep. While it runs, only the numbers of the finished runs are kept in memory, not
their rows (the final sort reads the file once).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
from pathlib import Path

from twin.errors import ScenarioError
from twin.outputs.files import write_atomic
from twin.core.metrics import METRIC_NAMES
from twin.core.loop import CONTROLLER_FAILED
from twin.studies.sweep_file import Sweep

STATUSES = ("ok", "diverged", CONTROLLER_FAILED, "error")   # a run's, then a failed run's
# Messages of error rows that earlier versions wrote when the cluster, not the run, failed
# (distributed's exceptions, as "<type>: <message>"): not results, so --resume reruns them.
CLUSTER_ERRORS = ("FutureCancelledError:", "CancelledError:", "KilledWorker:",
                  "CommClosedError:")
write_fd = os.write   # the one call that appends a row (a test makes it fail like a full disk)


def columns(sw: Sweep) -> list[str]:
    return ["run", *sw.keys, "status", "error", *METRIC_NAMES]


def cell(v) -> str:
    """A value as written in results.csv (the sweep's values compare in this form)."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return " ".join(str(v).split())   # one line: a row is one line of the file


def make_row(sw: Sweep, run: int, values: dict, met: dict) -> list[str]:
    return [str(run), *(cell(values[k]) for k in sw.keys), cell(met.get("status", "error")),
            cell(met.get("error", "")), *(cell(met.get(k)) for k in METRIC_NAMES)]


def line(row: list[str]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(row)
    return buf.getvalue()


class ResultsFile:
    """results.csv of one sweep: checked on resume, appended to, rewritten sorted at the end."""

    def __init__(self, sw: Sweep, path: Path):
        self.sw, self.path = sw, Path(path)
        self.header = columns(sw)
        self.done: set[int] = set()   # the runs with a row in the file
        self.stale: list[int] = []    # line numbers of rows that record a cluster failure
        self._keep = 0                # bytes of the file that are complete, checked lines
        self._fd: int | None = None
        self._size = 0

    def load(self) -> None:
        """Check an existing file line by line for --resume and note its runs; a last line
        without its newline (cut by a crash) is dropped. ScenarioError for anything else that
        is not a row of this sweep, naming the line."""
        if not self.path.exists():
            return
        with open(self.path, "rb") as f:
            first = f.readline()
            try:
                header = next(csv.reader([first.decode("utf-8")], strict=True))
            except (UnicodeDecodeError, csv.Error, StopIteration):
                header = None
            if not first.endswith(b"\n") or header != self.header:
                raise ScenarioError("--resume", f"{self.path} does not have this sweep's "
                                    "columns; rerun without --resume to start over", self.sw.source)
            keep = len(first)
            for n, raw in enumerate(f, start=2):
                if not raw.endswith(b"\n"):
                    break                           # the line a crash cut: rerun that run
                r, row = self._check(raw, n)
                if row[1 + len(self.sw.keys)] == "error" and \
                        row[2 + len(self.sw.keys)].startswith(CLUSTER_ERRORS):
                    self.stale.append(n)
                else:
                    self.done.add(r)
                keep += len(raw)
        self._keep = keep

    def _check(self, raw: bytes, n: int) -> tuple[int, list[str]]:
        def bad(why):
            return ScenarioError(f"line {n}", f"{why}; fix or delete the line, or rerun without "
                                 "--resume to start over", str(self.path))
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise bad(f"not UTF-8 (byte 0x{raw[e.start]:02x} at column {e.start + 1})") from None
        try:
            rows = list(csv.reader([text], strict=True))
        except csv.Error as e:
            raise bad(f"not a CSV row ({e})") from None
        row = rows[0] if rows else []
        if len(row) != len(self.header):
            raise bad(f"{len(row)} fields, expected {len(self.header)}")
        run = row[0]
        if not (run.isascii() and run.isdigit() and str(int(run)) == run):
            raise bad(f"run {run!r} is not a run number")
        r = int(run)
        if r >= self.sw.n_runs:
            raise bad(f"run {r}: this sweep has runs 0 to {self.sw.n_runs - 1}")
        if r in self.done:
            raise bad(f"a second row for run {r}")
        values = self.sw.values(r)
        for k, got in zip(self.sw.keys, row[1:]):
            if got != cell(values[k]):
                raise bad(f"run {r} has {k} = {got}, this sweep's run {r} has {cell(values[k])}")
        status = row[1 + len(self.sw.keys)]
        if status not in STATUSES:
            raise bad(f"status {status!r} (expected one of {', '.join(STATUSES)})")
        return r, row

    def start(self, resume: bool) -> None:
        """Keep the checked rows (with ``resume``) or start a new file with the header, then
        keep it open for appending."""
        if resume and self.path.exists() and self.stale:
            with open(self.path, "rb") as f:
                lines = [b + b"\n" for b in f.read(self._keep).split(b"\n")[:-1]]
            drop = set(self.stale)
            write_atomic(self.path, b"".join(b for n, b in enumerate(lines, start=1)
                                             if n not in drop))
        elif resume and self.path.exists():
            if os.path.getsize(self.path) != self._keep:
                os.truncate(self.path, self._keep)   # the torn last line
        else:
            write_atomic(self.path, line(self.header))
            self.done.clear()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        self._size = os.fstat(self._fd).st_size

    def append(self, row: list[str]) -> None:
        """One complete line, fsync'ed; on any failure the file is cut back to the lines before
        it and the error goes on."""
        data = line(row).encode("utf-8")
        view = memoryview(data)
        try:
            while view:                       # one write() for a whole line in practice
                view = view[write_fd(self._fd, view):]
            os.fsync(self._fd)
        except OSError as e:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._size)
            raise OSError(e.errno, e.strerror, str(self.path)) from e
        self._size += len(data)
        self.done.add(int(row[0]))

    def finish(self) -> None:
        """Close, and rewrite the file sorted by run (atomically) if it is not already."""
        self.close()
        with open(self.path, "rb") as f:
            header = f.readline()
            lines = f.readlines()
        runs = [int(b[:b.index(b",")]) for b in lines]
        if all(a < b for a, b in zip(runs, runs[1:])):
            return
        order = sorted(range(len(lines)), key=runs.__getitem__)
        write_atomic(self.path, header + b"".join(lines[i] for i in order))

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def iter_rows(path: Path):
    """The rows of results.csv as dicts, one at a time."""
    with open(path, newline="", encoding="utf-8") as f:
        yield from csv.DictReader(f)


def write_meta(sw: Sweep, path: Path) -> Path:
    return write_atomic(path, json.dumps({
        "name": sw.name, "sweep_file": str(Path(sw.source).resolve()),
        "base": str(sw.base_path), "hash": sw.digest, "runs_total": sw.n_runs,
        "columns": columns(sw)}, indent=2) + "\n")


def check_same_sweep(sw: Sweep, meta_path: Path, csv_path: Path) -> None:
    """ScenarioError unless sweep.json says results.csv was started by this very sweep."""
    if not meta_path.exists():
        raise ScenarioError("--resume", f"{meta_path} is missing: cannot tell whether "
                            f"{csv_path} belongs to this sweep", sw.source)
    try:
        old = json.loads(meta_path.read_text(encoding="utf-8")).get("hash")
    except (OSError, ValueError, AttributeError) as e:
        raise ScenarioError("--resume", f"{meta_path} is unreadable ({e})", sw.source) from None
    if old != sw.digest:
        raise ScenarioError("--resume", f"the sweep (or its base scenario) changed since "
                            f"{csv_path} was started; rerun without --resume to start over",
                            sw.source)
