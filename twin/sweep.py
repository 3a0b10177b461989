"""Sweeps: many runs of one base scenario, on local processes or a Dask cluster.

A sweep file (docs/sweeps.md) names a base scenario and a ``[vary]`` table. List-valued keys
span a grid (their cartesian product, in file order, the first key varying slowest); each grid
point is run ``runs`` times, and run ``r`` is point ``r // runs`` with draw ``i = r % runs`` of
the random keys (``{dist = "uniform", low, high}`` or ``{dist = "normal", mean, std}``). Draw i
of a key comes from ``numpy.random.default_rng([seed, i, crc32(key)])``: it depends on nothing
but (seed, i) and the key's name, so the results are the same for any number of workers or
any order of completion, every grid point sees the same draws (paired comparisons), and adding
a random key leaves the others' draws as they were.

Controller parameters: when ``controller.kind`` is varied, the base's ``[controller]``
parameters (written for the base's kind) are dropped and every kind runs with its paper
defaults, then the sweep's ``[controller_params.<kind>]`` table, then any ``controller.*`` keys
of ``[vary]``. When the kind is not varied the base's parameters are kept.

``results.csv`` grows as runs finish, one complete line per ``write()`` (``O_APPEND``) then
``fsync``: a killed sweep never leaves half a row, at O(1) cost per row (rewriting the file
through a temporary for each row would cost O(n²) bytes). A power cut could still cut the last
line; ``--resume`` drops a last line without its newline. At the end the file is rewritten,
sorted by run, atomically. ``sweep.json`` beside it holds the hash of the resolved sweep (the
sweep file and the base scenario as parsed), so ``--resume`` refuses a changed sweep.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import hashlib
import io
import itertools
import json
import logging
import math
import os
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twin.errors import ScenarioError
from twin.io import write_atomic
from twin.metrics import METRIC_NAMES
from twin.scenario import NAME_RE, SECTIONS, apply_override, from_dict, read_toml

SWEEP_KEYS = ("name", "description", "base", "runs", "seed", "vary", "controller_params")
DISTS = {"uniform": ("low", "high"), "normal": ("mean", "std")}
TABLE_SECTIONS = tuple(s for s in SECTIONS if s not in ("name", "description"))
MAIN_METRICS = ("max_abs_error", "rms_error", "max_abs_speed_error", "chattering")
FORMAT = 1   # of sweep.json; part of the hash


# -- the sweep file -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Dist:
    """A random [vary] key: uniform(low, high) or normal(mean, std)."""
    kind: str
    a: float
    b: float

    def draw(self, seed: int, i: int, key: str) -> float:
        rng = np.random.default_rng([seed, i, zlib.crc32(key.encode("utf-8"))])
        if self.kind == "uniform":
            return float(rng.uniform(self.a, self.b))
        return float(rng.normal(self.a, self.b))


@dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    source: str                 # the sweep file
    base_path: Path
    base_raw: dict              # the base scenario as parsed
    runs: int                   # draws per grid point
    seed: int
    keys: tuple[str, ...]       # [vary] keys in file order (the results.csv columns)
    grid: dict = field(default_factory=dict)        # key -> tuple of values
    random: dict = field(default_factory=dict)      # key -> Dist
    controller_params: dict = field(default_factory=dict)   # kind -> {param: value}
    digest: str = ""

    @property
    def points(self) -> list[dict]:
        gk = [k for k in self.keys if k in self.grid]
        return [dict(zip(gk, combo)) for combo in itertools.product(*(self.grid[k] for k in gk))]

    @property
    def n_runs(self) -> int:
        return len(self.points) * self.runs

    @property
    def varies_kind(self) -> bool:
        return "controller.kind" in self.keys

    @property
    def base_kind(self) -> str:
        return self.base_raw.get("controller", {}).get("kind", "open_loop")

    def draws(self, i: int) -> dict:
        """Draw i of every random key: a function of (seed, i) only."""
        return {k: d.draw(self.seed, i, k) for k, d in self.random.items()}

    def values(self, run: int, points: list[dict] | None = None) -> dict:
        """The [vary] values of run ``run``, in file order."""
        pts = points if points is not None else self.points
        if not 0 <= run < len(pts) * self.runs:
            raise IndexError(f"run {run} outside 0..{len(pts) * self.runs - 1}")
        got = {**pts[run // self.runs], **self.draws(run % self.runs)}
        return {k: got[k] for k in self.keys}

    def kind_of(self, values: dict) -> str:
        return values.get("controller.kind", self.base_kind) if self.varies_kind else self.base_kind

    def scenario_raw(self, values: dict) -> dict:
        """The base scenario with the controller rule and ``values`` applied (not validated)."""
        raw = copy.deepcopy(self.base_raw)
        kind = self.kind_of(values)
        ctrl = raw.get("controller", {})
        if self.varies_kind and isinstance(ctrl, dict):
            # the base's parameters belong to the base's kind: each kind starts from its defaults
            raw["controller"] = {k: v for k, v in ctrl.items() if k == "nominal"}
        if isinstance(kind, str) and kind in self.controller_params:
            raw.setdefault("controller", {}).update(copy.deepcopy(self.controller_params[kind]))
        for k, v in values.items():
            apply_override(raw, k, v)
        return raw


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file; ScenarioError (naming the file) on any bad input."""
    src = str(path)
    raw = read_toml(path)

    def bad(where, why):
        return ScenarioError(where, why, src)

    for k in raw:
        if k not in SWEEP_KEYS:
            raise bad(k, f"unknown key (allowed: {', '.join(SWEEP_KEYS)})")
    if "name" not in raw:
        raise bad("name", "required key missing")
    name = raw["name"]
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise bad("name", f"must be a string matching [A-Za-z0-9_-]+, got {name!r}")
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        raise bad("description", f"expected a string, got {desc!r}")
    runs = raw.get("runs", 1)
    if isinstance(runs, bool) or not isinstance(runs, int):
        raise bad("runs", f"expected an integer, got {runs!r}")
    if runs < 1:
        raise bad("runs", f"must be >= 1, got {runs}")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise bad("seed", f"expected an integer >= 0, got {seed!r}")

    if "base" not in raw:
        raise bad("base", "required key missing (the base scenario file, relative to this file)")
    if not isinstance(raw["base"], str):
        raise bad("base", f"expected a file name, got {raw['base']!r}")
    base_path = (Path(src).parent / raw["base"]).resolve()
    if not base_path.is_file():
        raise bad("base", f"{raw['base']!r}: no such file ({base_path})")
    base_raw = read_toml(base_path)
    base = from_dict(copy.deepcopy(base_raw), str(base_path))   # a bad base names the base file

    vary = raw.get("vary", {})
    if not isinstance(vary, dict):
        raise bad("vary", "expected a table of \"section.key\" = list or {dist = ...}")
    grid, random = {}, {}
    for key, spec in vary.items():
        w = f'vary."{key}"'
        parts = key.split(".")
        if len(parts) != 2 or not all(parts):
            raise bad(w, "expected \"section.key\" of the base scenario")
        if parts[0] not in TABLE_SECTIONS:
            raise bad(w, f"unknown section {parts[0]!r} (known: {', '.join(TABLE_SECTIONS)})")
        if isinstance(spec, list):
            if not spec:
                raise bad(w, "empty list: a grid key needs at least one value")
            grid[key] = tuple(spec)
        elif isinstance(spec, dict):
            random[key] = _dist(spec, w, bad)
        else:
            raise bad(w, f"expected a list (grid) or {{dist = \"uniform\" | \"normal\", ...}}, "
                      f"got {spec!r}")

    cp = raw.get("controller_params", {})
    if not isinstance(cp, dict):
        raise bad("controller_params", "expected tables [controller_params.<kind>]")
    import controllers
    run_kinds = set(grid.get("controller.kind", ())) if "controller.kind" in grid else \
        {base.controller.kind}
    for kind, params in cp.items():
        w = f"controller_params.{kind}"
        if kind not in controllers.KINDS:
            raise bad(w, f"unknown controller kind (known: {', '.join(controllers.KINDS)})")
        if kind not in run_kinds:
            raise bad(w, f"this sweep runs no {kind!r} controller "
                      f"(it runs {', '.join(sorted(map(str, run_kinds)))})")
        if not isinstance(params, dict):
            raise bad(w, "expected a table of parameters")

    resolved = {"format": FORMAT, "sweep": raw, "base": base_raw}
    digest = hashlib.sha256(json.dumps(resolved, sort_keys=True, default=str).encode()).hexdigest()
    sw = Sweep(name, desc, src, base_path, base_raw, runs, seed, tuple(vary), grid, random,
               {k: dict(v) for k, v in cp.items()}, digest)
    _check_runs(sw, bad)
    return sw


def _dist(spec: dict, w: str, bad) -> Dist:
    kind = spec.get("dist")
    if kind is None:
        raise bad(w, "a random key needs dist = \"uniform\" (low, high) or \"normal\" (mean, std)")
    if kind not in DISTS:
        raise bad(f"{w}.dist", f"unknown distribution {kind!r} (known: {', '.join(DISTS)})")
    names = DISTS[kind]
    for k in spec:
        if k != "dist" and k not in names:
            raise bad(f"{w}.{k}", f"unknown key for dist = {kind!r} (allowed: dist, "
                      f"{', '.join(names)})")
    vals = []
    for k in names:
        if k not in spec:
            raise bad(f"{w}.{k}", f"required for dist = {kind!r}")
        v = spec[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise bad(f"{w}.{k}", f"expected a finite number, got {v!r}")
        vals.append(float(v))
    a, b = vals
    if kind == "uniform" and a > b:
        raise bad(w, f"low > high ({a:g} > {b:g})")
    if kind == "normal" and b < 0:
        raise bad(f"{w}.std", f"must be >= 0, got {b:g}")
    return Dist(kind, a, b)


def _check_runs(sw: Sweep, bad) -> None:
    """Apply draw 0 at every grid point to the base and validate (from_dict), and build each
    distinct controller once (prepare): a wrong key or value is bad input before anything runs.
    Later draws that fall out of a parameter's range are error rows, not bad input."""
    from twin.runner import prepare
    seen = set()
    for p, point in enumerate(sw.points):
        run = p * sw.runs
        values = sw.values(run)
        try:
            sc = from_dict(sw.scenario_raw(values))
            ckey = json.dumps([sc.controller.kind, sc.controller.params, sc.controller.nominal],
                              sort_keys=True, default=str)
            if ckey not in seen:
                seen.add(ckey)
                prepare(sc)
        except ScenarioError as e:
            raise bad(_blame(sw, e.where, values), e.why) from None


def _blame(sw: Sweep, where: str, values: dict) -> str:
    """The place in the sweep file behind an error at scenario key ``where``."""
    for k in sw.keys:
        if where == k or where.startswith(k + "[") or where.startswith(k + "."):
            return f'vary."{k}"'
    kind = sw.kind_of(values)
    sec, _, key = where.partition(".")
    if sec == "controller" and key in sw.controller_params.get(kind, {}):
        return f"controller_params.{kind}.{key}"
    return where


# -- one run (on a worker) ----------------------------------------------------------------------
def run_one(raw: dict) -> dict:
    """Validate, run and measure one scenario; never raises: failures are a status."""
    from twin import metrics
    from twin.errors import SimulationDiverged
    from twin.runner import prepare, run
    try:
        result = run(prepare(from_dict(raw)))
        met = metrics.compute(result)
        if met.get("status") != "ok":
            met["error"] = met.get("message") or result.message or "diverged"
        return met
    except ScenarioError as e:
        return {"status": "error", "error": f"{e.where}: {e.why}"}
    except SimulationDiverged as e:
        return {"status": "diverged", "error": str(e) or "diverged"}
    except Exception as e:  # a bug or a numerical failure in one run must not stop the sweep
        return {"status": "error", "error": f"{type(e).__name__}: {e}"}


# -- results.csv --------------------------------------------------------------------------------
def columns(sw: Sweep) -> list[str]:
    return ["run", *sw.keys, "status", "error", *METRIC_NAMES]


def _cell(v) -> str:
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
    return [str(run), *(_cell(values[k]) for k in sw.keys), _cell(met.get("status", "error")),
            _cell(met.get("error", "")), *(_cell(met.get(k)) for k in METRIC_NAMES)]


def _line(row: list[str]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(row)
    return buf.getvalue()


class ResultsFile:
    """results.csv, appended one fsync'ed line per row, rewritten sorted at the end."""

    def __init__(self, path: Path, header: list[str]):
        self.path, self.header = path, header
        self.rows: dict[int, list[str]] = {}
        self._fd: int | None = None

    def load(self, resume: bool) -> None:
        """With ``resume``, read the finished rows (a last line without newline is dropped)."""
        if not (resume and self.path.exists()):
            return
        text = self.path.read_text(encoding="utf-8")
        if text and not text.endswith("\n"):   # a line cut by a crash: drop it
            text = text[:text.rfind("\n") + 1]
        lines = list(csv.reader(io.StringIO(text)))
        if not lines or lines[0] != self.header:
            raise ScenarioError("--resume", f"{self.path} does not have this sweep's columns; "
                                "rerun without --resume to start over")
        for row in lines[1:]:
            if len(row) == len(self.header) and row[0].isdigit():
                self.rows[int(row[0])] = row

    def start(self) -> None:
        """(Re)write the file with the rows kept, then keep it open for appending."""
        write_atomic(self.path, _line(self.header) + "".join(
            _line(self.rows[r]) for r in sorted(self.rows)))
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)

    def append(self, row: list[str]) -> None:
        data = _line(row).encode("utf-8")
        view = memoryview(data)
        while view:                       # one write() for a whole line in practice
            view = view[os.write(self._fd, view):]
        os.fsync(self._fd)
        self.rows[int(row[0])] = row

    def finish(self) -> None:
        self.close()
        write_atomic(self.path, _line(self.header) + "".join(
            _line(self.rows[r]) for r in sorted(self.rows)))

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_results(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


# -- progress -----------------------------------------------------------------------------------
class Progress:
    """Runs done, failures, ETA on stderr: in place (\\r) on a TTY, a line every ~10 % else."""

    def __init__(self, total: int, done: int = 0, stream=None):
        self.total, self.done0, self.done, self.failed = total, done, done, 0
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._next_decile = (10 * done // max(total, 1) + 1)
        self._last = 0.0
        self._closed = False

    def start(self) -> None:
        """The clock of the ETA starts when the runs are submitted (after the cluster is up)."""
        self.t0 = time.perf_counter()

    def text(self) -> str:
        el = time.perf_counter() - self.t0
        new = self.done - self.done0
        left = self.total - self.done
        eta = f"{left * el / new:.0f} s" if new else "?"
        pct = 100.0 * self.done / max(self.total, 1)
        return (f"sweep: {self.done}/{self.total} runs ({pct:.0f} %), {self.failed} failed, "
                f"{el:.1f} s elapsed, ETA {eta}")

    def update(self, failed: bool) -> None:
        self.done += 1
        self.failed += int(failed)
        now = time.perf_counter()
        if self.tty:
            if now - self._last > 0.1 or self.done == self.total:
                self._last = now
                self.stream.write("\r" + self.text() + "\x1b[K")
                self.stream.flush()
        elif 10 * self.done >= self._next_decile * self.total:
            self._next_decile = 10 * self.done // self.total + 1
            self.stream.write(self.text() + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.tty and self.done > self.done0 and not self._closed:
            self.stream.write("\n")
            self.stream.flush()
        self._closed = True


# -- execution ----------------------------------------------------------------------------------
@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None,
                source: str | None = None):
    """A distributed.Client: on a LocalCluster of worker processes, or at ``scheduler``."""
    from distributed import Client, LocalCluster
    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as e:
            raise ScenarioError("--scheduler", f"cannot connect to {scheduler}: {e}",
                                source) from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    # Ctrl-C reaches the whole process group: the workers start with SIGINT ignored (an ignored
    # signal stays ignored across exec, and Python then installs no KeyboardInterrupt handler),
    # so only this process handles it, keeps the finished rows and closes the cluster.
    old = _ignore_sigint()
    try:
        cluster = LocalCluster(n_workers=n, processes=True, threads_per_worker=1,
                               dashboard_address=None, silence_logs=logging.ERROR)
    finally:
        _restore_sigint(old)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def _ignore_sigint():
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, signal.SIG_IGN)


def _restore_sigint(old) -> None:
    import signal
    if old is not None:
        signal.signal(signal.SIGINT, old)


def execute(client, tasks: dict[int, dict], on_result, on_start=None) -> None:
    """Run ``tasks`` (run -> scenario dict) on ``client``; ``on_result(run, metrics)`` in the
    order they finish."""
    from distributed import as_completed
    if on_start is not None:
        on_start()
    futures = {}
    for r, raw in tasks.items():
        futures[client.submit(run_one, raw, pure=False, key=f"a-axis-run-{r}-{os.urandom(4).hex()}")] = r
    try:
        for fut in as_completed(futures):
            r = futures[fut]
            try:
                met = fut.result()
            except Exception as e:   # the worker died (crash, KilledWorker): a row, go on
                met = {"status": "error", "error": f"{type(e).__name__}: {e}"}
            on_result(r, met)
    finally:
        for fut in futures:
            fut.release()


def run_sweep(sw: Sweep, out: Path, *, workers=None, scheduler=None, resume=False,
              progress_stream=None, client=None) -> dict:
    """Run (the rest of) a sweep into ``out``; returns counts. ScenarioError on bad input,
    raised before anything is written."""
    out = Path(out)
    meta_path, csv_path = out / "sweep.json", out / "results.csv"
    if resume and csv_path.exists():
        _check_same_sweep(sw, meta_path, csv_path)
    results = ResultsFile(csv_path, columns(sw))
    try:
        results.load(resume)
    except ScenarioError as e:
        raise e.in_file(sw.source) from None
    points = sw.points
    pending = [r for r in range(sw.n_runs) if r not in results.rows]
    values = {r: sw.values(r, points) for r in pending}
    with contextlib.ExitStack() as stack:
        if pending and client is None:      # connect first: a bad --scheduler writes nothing
            client = stack.enter_context(dask_client(scheduler, workers, sw.source))
        results.start()
        write_atomic(meta_path, json.dumps({
            "name": sw.name, "sweep_file": str(Path(sw.source).resolve()),
            "base": str(sw.base_path), "hash": sw.digest, "runs_total": sw.n_runs,
            "columns": columns(sw)}, indent=2) + "\n")
        prog = Progress(sw.n_runs, sw.n_runs - len(pending), progress_stream)
        t0 = time.perf_counter()

        def on_result(r, met):
            results.append(make_row(sw, r, values[r], met))
            prog.update(met.get("status") != "ok")

        try:
            if pending:
                tasks = {r: sw.scenario_raw(values[r]) for r in pending}
                execute(client, tasks, on_result, prog.start)
            results.finish()
        except KeyboardInterrupt:
            prog.close()
            print(f"sweep interrupted: {len(results.rows)} of {sw.n_runs} rows kept in "
                  f"{csv_path}; rerun with --resume to run the rest", file=sys.stderr)
            raise
        finally:
            results.close()
            prog.close()
        wall = time.perf_counter() - t0
    rows = read_results(csv_path)
    write_summary(sw, rows, out, wall_time_s=wall, ran=len(pending))
    failed = sum(r["status"] != "ok" for r in rows)
    return {"runs": len(rows), "ran": len(pending), "failed": failed, "wall_time_s": wall}


def _check_same_sweep(sw: Sweep, meta_path: Path, csv_path: Path) -> None:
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


def main(args) -> int:
    sw = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("runs") / "sweeps" / sw.name
    from twin.cli import check_writable
    check_writable(out / "results.csv", "--out", sw.source)
    if args.workers is not None and args.workers < 1:
        raise ScenarioError("--workers", f"must be >= 1, got {args.workers}", sw.source)
    if not args.resume and (out / "results.csv").exists():
        print(f"note: replacing {out / 'results.csv'} (use --resume to keep its rows)",
              file=sys.stderr)
    res = run_sweep(sw, out, workers=args.workers, scheduler=args.scheduler, resume=args.resume)
    print(f"{sw.name}: {res['runs']} runs ({res['ran']} run now, {res['failed']} failed or "
          f"diverged) in {res['wall_time_s']:.1f} s; results in {out}/results.csv, "
          f"summary in {out}/summary.md")
    return 0


# -- summary ------------------------------------------------------------------------------------
def _num(s: str) -> float:
    try:
        return float(s) if s != "" else math.nan
    except ValueError:
        return math.nan


def _groups(sw: Sweep, rows: list[dict]) -> dict[str, list[dict]]:
    key = "controller.kind" if sw.varies_kind else None
    out: dict[str, list[dict]] = {}
    order = list(sw.grid.get("controller.kind", ())) if key else [sw.base_kind]
    for k in order:
        out.setdefault(str(k), [])
    for r in rows:
        out.setdefault(r[key] if key else sw.base_kind, []).append(r)
    return out


def _stats(rows: list[dict], metric: str) -> dict:
    v = np.array([_num(r[metric]) for r in rows if r["status"] == "ok"], dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return {"median": math.nan, "p95": math.nan, "max": math.nan, "min": math.nan, "n": 0}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(np.max(v)), "min": float(np.min(v)), "n": len(v)}


def _g(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.4g}"


def write_summary(sw: Sweep, rows: list[dict], out: Path, wall_time_s: float | None = None,
                  ran: int | None = None) -> Path:
    """summary.md and figures/*.png from the rows of results.csv."""
    from twin.metrics import UNITS
    groups = _groups(sw, rows)
    figs = _figures(sw, groups, out / "figures")
    L = [f"# Sweep {sw.name}", ""]
    if sw.description:
        L += [sw.description, ""]
    L += [f"- sweep file: `{sw.source}`; base scenario: `{sw.base_path.name}`",
          f"- {len(rows)} runs: {len(sw.points)} grid point(s) × {sw.runs} draw(s), seed {sw.seed}"
          + (f"; {ran} run in this invocation in {wall_time_s:.1f} s" if wall_time_s is not None
             and ran is not None else ""),
          "- varied: " + (", ".join(f"`{k}` = {_describe(sw, k)}" for k in sw.keys) or "nothing"),
          f"- statistics over the runs with status ok; errors on t >= settle_time "
          f"({_settle(sw)} s); max_abs_error is the largest |θ − x_d| there", ""]
    L += ["## Controller parameters", "", _params_rule(sw), ""]
    for name, g in groups.items():
        fails = [r for r in g if r["status"] != "ok"]
        n_div = sum(r["status"] == "diverged" for r in fails)
        L += [f"## {name}", "", f"{len(g)} runs, {len(fails)} failures ({n_div} diverged, "
              f"{len(fails) - n_div} errors)", "",
              "| metric | unit | median | p95 | max | failures |", "|---|---|---|---|---|---|"]
        for m in MAIN_METRICS + ("max_abs_torque",):
            s = _stats(g, m)
            L.append(f"| {m} | {UNITS.get(m, '')} | {_g(s['median'])} | {_g(s['p95'])} | "
                     f"{_g(s['max'])} | {len(fails)} |")
        if fails:
            msgs = sorted({r["error"] for r in fails})
            L += ["", "Failures: " + "; ".join(f"`{m}`" for m in msgs[:5])
                  + (f" (and {len(msgs) - 5} more kinds)" if len(msgs) > 5 else "")]
        L.append("")
    claim = _claim(sw, groups)
    if claim:
        L += claim
    L += ["## Figures", ""]
    for title, rel in figs:
        L += [f"### {title}", "", f"![{title}]({rel})", ""]
    path = write_atomic(out / "summary.md", "\n".join(L).rstrip() + "\n")
    return path


def _settle(sw: Sweep) -> str:
    return f"{sw.base_raw.get('metrics', {}).get('settle_time', 0.0):g}"


def _describe(sw: Sweep, k: str) -> str:
    if k in sw.random:
        d = sw.random[k]
        return (f"uniform({d.a:g}, {d.b:g})" if d.kind == "uniform"
                else f"normal(mean {d.a:g}, std {d.b:g})")
    return "[" + ", ".join(str(v) for v in sw.grid[k]) + "]"


def _params_rule(sw: Sweep) -> str:
    if sw.varies_kind:
        txt = ("`controller.kind` is varied, so the base scenario's `[controller]` parameters "
               "(written for its own kind) are dropped: each kind runs with its paper defaults, "
               "overridden by the sweep's `[controller_params.<kind>]` table and then by any "
               "`controller.*` key of `[vary]`.")
    else:
        txt = "The base scenario's `[controller]` parameters are used as written."
    for kind, p in sw.controller_params.items():
        txt += f" `{kind}`: " + ", ".join(f"{k} = {v}" for k, v in p.items()) + "."
    return txt


def _claim(sw: Sweep, groups: dict) -> list[str]:
    """The paper's claim (FSMC robust to parameter perturbation, more precise than both TSMCs,
    less chattering), checked on this sweep's numbers for every FSMC kind it runs (the literal
    ``fsmc`` and named variants such as ``fsmc_worm_layer``)."""
    fsmcs = [k for k in groups if k.startswith("fsmc")]
    tsmcs = [k for k in ("tsmc_sign", "tsmc_sat") if k in groups]
    if not fsmcs or not tsmcs:
        return []
    st = {k: {m: _stats(g, m) for m in MAIN_METRICS} for k, g in groups.items()}
    fails = {k: sum(r["status"] != "ok" for r in g) for k, g in groups.items()}
    L = ["## The paper's robustness claim on the twin", "",
         "The paper (Sec. 4-5) claims the FSMC with PI control is robust to the uncertain load "
         "and parameter perturbation, tracks better than both TSMCs (simulation: 6.76e-5 rad "
         "against 8.93e-5 and 1.16e-4 rad) and chatters less (Table 5: FSMC \"smaller\", "
         "TSMC-sat \"moderate\", TSMC-sign \"larger\"). Over these draws (precision compared "
         "on the p95 of max_abs_error, chattering on the median):", ""]
    L += ["| controller | max_abs_error median (rad) | p95 | max | chattering median (Nm/s) | "
          "failures |", "|---|---|---|---|---|---|"]
    for k in groups:
        s = st[k]
        L.append(f"| {k} | {_g(s['max_abs_error']['median'])} | {_g(s['max_abs_error']['p95'])} |"
                 f" {_g(s['max_abs_error']['max'])} | {_g(s['chattering']['median'])} | "
                 f"{fails[k]} |")
    L.append("")
    best_p95 = min(groups, key=lambda k: st[k]["max_abs_error"]["p95"]
                   if math.isfinite(st[k]["max_abs_error"]["p95"]) else math.inf)
    L.append(f"- The most precise controller over the draws is {best_p95}.")
    for k in groups:
        s = st[k]["max_abs_error"]
        if s["n"]:
            L.append(f"- Spread of max_abs_error over the draws, {k}: {_g(s['min'])} to "
                     f"{_g(s['max'])} rad (max/median {s['max'] / s['median']:.3g}).")
    L.append("")
    for k in fsmcs:
        f = st[k]
        better = all(f["max_abs_error"]["p95"] < st[t]["max_abs_error"]["p95"] for t in tsmcs)
        calmer = {t: f["chattering"]["median"] < st[t]["chattering"]["median"] for t in tsmcs}
        what = "the literal reading of the paper's parameters" if k == "fsmc" else \
            "a named variant, docs/fsmc.md"
        parts = [f"{'more' if better else 'not more'} precise than both TSMCs (p95 "
                 f"{_g(f['max_abs_error']['p95'])} rad against "
                 + ", ".join(f"{t} {_g(st[t]['max_abs_error']['p95'])}" for t in tsmcs) + ")"]
        parts += [f"{'less' if calmer[t] else 'not less'} chattering than {t} "
                  f"({_g(f['chattering']['median'])} against {_g(st[t]['chattering']['median'])}"
                  " Nm/s)" for t in tsmcs]
        if fails[k]:
            parts.append(f"{fails[k]} runs failed")
        holds = better and all(calmer.values()) and not fails[k]
        ranking = better and calmer.get("tsmc_sign", True) and not fails[k]
        verdict = ("holds" if holds else
                   "holds in part (the ranking: more precise than both TSMCs, less chattering "
                   "than TSMC-sign)" if ranking else "does not hold")
        L.append(f"**{k}** ({what}): the claim **{verdict}** on the twin: " + "; ".join(parts)
                 + ".")
        L.append("")
    return L


def _figures(sw: Sweep, groups: dict, fig_dir: Path) -> list[tuple[str, str]]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from twin.metrics import UNITS

    fig_dir.mkdir(parents=True, exist_ok=True)
    names = list(groups)
    colors = {k: plt.cm.tab10(i % 10) for i, k in enumerate(names)}
    made = []

    def vals(g, m):
        v = np.array([_num(r[m]) for r in g if r["status"] == "ok"], dtype=float)
        return v[np.isfinite(v)]

    def logscale(ax, arrays):
        allv = np.concatenate([a for a in arrays if len(a)] or [np.zeros(0)])
        if len(allv) and np.all(allv > 0) and allv.max() / allv.min() > 30:
            ax.set_yscale("log")

    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    for ax, m in zip(axes.flat, MAIN_METRICS):
        data = [vals(groups[k], m) for k in names]
        keep = [i for i, d in enumerate(data) if len(d)]
        if keep:
            bp = ax.boxplot([data[i] for i in keep], patch_artist=True)
            ax.set_xticks(range(1, len(keep) + 1), [names[i] for i in keep])
            for patch, i in zip(bp["boxes"], keep):
                patch.set_facecolor(colors[names[i]])
                patch.set_alpha(0.6)
            logscale(ax, data)
        ax.set_title(m)
        ax.set_ylabel(f"{m} ({UNITS.get(m, '')})")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"{sw.name}: distribution per controller (runs with status ok)")
    fig.tight_layout()
    fig.savefig(fig_dir / "box_metrics.png", dpi=90)
    plt.close(fig)
    made.append(("Distribution of each metric per controller", "figures/box_metrics.png"))

    params = [k for k in sw.keys if k != "controller.kind" and
              (k in sw.random or (len(set(sw.grid[k])) > 1 and all(
                  isinstance(v, (int, float)) and not isinstance(v, bool) for v in sw.grid[k])))]
    for p in params:
        fig, axes = plt.subplots(2, 2, figsize=(11, 8))
        for ax, m in zip(axes.flat, MAIN_METRICS):
            arrays = []
            for k in names:
                g = [r for r in groups[k] if r["status"] == "ok"]
                x = np.array([_num(r[p]) for r in g])
                y = np.array([_num(r[m]) for r in g])
                ok = np.isfinite(x) & np.isfinite(y)
                if ok.any():
                    ax.scatter(x[ok], y[ok], s=10, color=colors[k], label=k, alpha=0.7)
                    arrays.append(y[ok])
            logscale(ax, arrays)
            ax.set_xlabel(p)
            ax.set_ylabel(f"{m} ({UNITS.get(m, '')})")
            ax.grid(True, which="both", alpha=0.3)
        handles, labels = axes.flat[0].get_legend_handles_labels()
        if handles:
            fig.legend(handles, labels, loc="lower center", ncol=len(labels), frameon=False)
        fig.suptitle(f"{sw.name}: metrics against {p} (runs with status ok)")
        fig.tight_layout(rect=(0, 0.04, 1, 1))
        fname = "scatter_" + "".join(c if c.isalnum() or c in "_-" else "_" for c in p) + ".png"
        fig.savefig(fig_dir / fname, dpi=90)
        plt.close(fig)
        made.append((f"Metrics against {p}", f"figures/{fname}"))
    return made
