"""Run outputs, written atomically: a run's set (timeseries.csv, metrics.json, scenario.toml)
through twin.outputs.output_set.OutputSet, a single file through a temporary name beside it
and a rename, so a reader never sees half a file and an interrupted write loses nothing that
was there before; and the check, before a run, that an output can be written."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from twin.errors import ScenarioError
from twin.outputs.output_set import FILE_MODE, OutputSet, clean_stale, temporary_name  # noqa: F401
from twin.core.result import COLUMNS, EXTRA_COLUMNS
from twin.core.wormgear import MODE_NAMES


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path`` for a writer to fill (e.g. a library that wants
    a file name); on success it is fsynced, given FILE_MODE and renamed to ``path``; on any
    failure it is removed and the previous file is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(path.parent, (path.name,))     # what a killed earlier write left
    tmp = temporary_name(path)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fchmod(f.fileno(), FILE_MODE)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def check_writable(path: Path, what: str, source: str) -> None:
    """Raise ScenarioError unless ``path`` (a file to create) could be written."""
    parent = path.parent if str(path.parent) else Path(".")
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise ScenarioError(what, f"cannot write {path} ({probe} is not a writable directory)",
                            source)
    # os.access says yes to root everywhere (even /proc): try for real, leaving nothing
    # (a file where it will be written, or a folder where folders must be made)
    try:
        with (tempfile.TemporaryFile(dir=probe) if probe == parent
              else tempfile.TemporaryDirectory(dir=probe)):
            pass
    except OSError as e:
        raise ScenarioError(what, f"cannot write {path} ({probe}: {e.strerror})",
                            source) from None
    if path.exists() and not path.is_file():   # a device node or a FIFO is never replaced
        raise ScenarioError(what, f"cannot write {path} (not a regular file)", source)
    if path.exists() and not os.access(path, os.W_OK):
        raise ScenarioError(what, f"cannot write {path}", source)


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file beside it and a rename: on any
    failure the previous file is left as it was and the temporary file is removed."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)


def timeseries_csv(result) -> str:
    """timeseries.csv: the contract's columns, then tau_load, p_loss, then controller signals
    (at the last control instant, held, as the zero-order hold sees them)."""
    cols = [result.t, result.theta, result.theta_dot, result.theta_ref, result.theta_ref_dot,
            result.theta_meas, result.tau_m]
    extra = [result.tau_load, result.p_loss]
    names = list(COLUMNS) + list(EXTRA_COLUMNS)
    if result.signals and len(result.t_control) and all(len(v) for v in result.signals.values()):
        idx = np.minimum(np.searchsorted(result.t_control, result.t + 1e-12, side="right") - 1,
                         len(result.t_control) - 1)
        idx = np.maximum(idx, 0)
        for k, v in result.signals.items():
            names.append(f"ctrl_{k}")
            extra.append(v[idx])
    buf = io.StringIO()
    buf.write(",".join(names) + "\n")
    num_a = np.column_stack(cols)
    num_b = np.column_stack(extra)
    modes = np.array(MODE_NAMES, dtype=object)[result.mode]
    # repr-precise floats; ~17 digits keep the file a faithful copy of the run
    for a, mname, b in zip(num_a.tolist(), modes, num_b.tolist()):
        buf.write(",".join(map(repr, a)))
        buf.write("," + mname + ",")
        buf.write(",".join(map(repr, b)))
        buf.write("\n")
    return buf.getvalue()


def _json_safe(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def json_text(obj) -> str:
    """``obj`` as the outputs' JSON (non-finite numbers as null, numpy scalars as numbers)."""
    return json.dumps(_json_safe(obj), indent=2) + "\n"


def write_json(path, obj) -> Path:
    return write_atomic(path, json_text(obj))


RUN_FILES = ("timeseries.csv", "metrics.json", "scenario.toml")


class RunWriter:
    """The outputs of an unbounded run, written as it goes: timeseries.csv grows a window
    of rows at a time in the run's output set's staging folder (``add``, runner.run's
    ``sink``); ``finish`` adds the last window, writes metrics.json and scenario.toml beside
    it and replaces the folder's set with the three; ``abort`` drops them. Memory holds one
    window, however long the run; a killed run's staging folder is removed by the next run
    into the folder."""

    def __init__(self, out_dir: str | Path):
        self.out = Path(out_dir)
        self.outputs = OutputSet(self.out, RUN_FILES).__enter__()
        try:
            self.f = self.outputs.open("timeseries.csv", "w", encoding="utf-8", newline="")
        except BaseException:
            self.outputs.discard()
            raise
        self.header = None
        self.held = None      # the last row of the last window: the next window's first

    def add(self, result, last: bool = False) -> None:
        header, _, body = timeseries_csv(result).partition("\n")
        lines = body.splitlines(keepends=True)
        if self.header is None:
            self.header = header
            self.f.write(header + "\n")
        if last and len(lines) < 2 and self.held is not None:
            self.f.write(self.held)      # nothing ran since the last window: its end row
            return
        if header != self.header:
            raise ValueError(f"timeseries.csv: the columns changed within the run ({header})")
        self.f.writelines(lines if last else lines[:-1])
        self.held = None if last else lines[-1]

    def finish(self, result, metrics: dict) -> dict[str, Path]:
        try:
            self.add(result, last=True)
            self.f.close()
            for name, text in run_files(result, metrics).items():
                if name != "timeseries.csv":
                    self.outputs.write(name, text)
            written = self.outputs.commit()
        except BaseException:
            self.abort()
            raise
        return _run_paths(written)

    def abort(self) -> None:
        with contextlib.suppress(OSError):
            self.f.close()
        self.outputs.discard()


def run_files(result, metrics: dict) -> dict[str, str]:
    """The three outputs of a run: {name: text}."""
    from twin.core.scenario import to_toml
    sc = result.scenario
    plant_values = dict(result.plant.values) if result.plant is not None else None
    if plant_values is not None:
        plant_values.update({k: getattr(sc.plant, k) for k in
                             ("viscous", "mesh", "load_inertia", "joint_limit")})
    return {
        "timeseries.csv": timeseries_csv(result),
        "metrics.json": json_text(metrics),
        "scenario.toml": to_toml(sc.to_dict(plant_values, result.controller_params)),
    }


def _run_paths(written: dict) -> dict[str, Path]:
    return {"timeseries": written["timeseries.csv"], "metrics": written["metrics.json"],
            "scenario": written["scenario.toml"]}


def write_run(result, metrics: dict, out, prefix: str = "") -> dict[str, Path]:
    """timeseries.csv, metrics.json, scenario.toml: in the folder ``out``, replacing its run
    as a set; or, ``out`` an open OutputSet, staged in it (under ``prefix``, e.g.
    ``runs/<name>/``) to be committed with the rest of that set."""
    if isinstance(out, OutputSet):
        return {name: out.write(prefix + name, text)
                for name, text in run_files(result, metrics).items()}
    with OutputSet(out, RUN_FILES) as outputs:
        for name, text in run_files(result, metrics).items():
            outputs.write(name, text)
        return _run_paths(outputs.commit())
