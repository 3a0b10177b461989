"""Run outputs, written atomically: each file goes to a temporary name beside it and is
renamed into place, so a reader never sees half a file and an interrupted write loses
nothing that was there before; and the check, before a run, that an output can be written."""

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
from twin.core.result import COLUMNS, EXTRA_COLUMNS, MOTOR_COLUMNS
from twin.core.wormgear import MODE_NAMES


def _umask() -> int:
    mask = os.umask(0o022)   # the only way to read it is to set it
    os.umask(mask)
    return mask


# mkstemp creates its file 0600; the outputs get the mode an ordinary open() would give them
# (a rename keeps the temporary file's mode), so others may still read a run.
FILE_MODE = 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path`` for a writer to fill (e.g. a library that wants
    a file name); on success it is fsynced, given FILE_MODE and renamed to ``path``; on any
    failure it is removed and the previous file is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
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


def write_all_atomic(files: dict, written: dict | None = None) -> dict[str, Path]:
    """Write several files as one: every one goes to a temporary name beside it and is
    fsynced; only when all are written are they renamed into place. A failure while writing
    (a full disk, say) leaves every previous file as it was and no temporary file.
    ``written``: {path: temporary file} already written and fsynced, renamed with the rest."""
    done: list[tuple[str, Path]] = [(str(tmp), Path(p)) for p, tmp in (written or {}).items()]
    try:
        for path, data in files.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            done.append((tmp, path))
            with os.fdopen(fd, "wb") as f:
                f.write(data.encode("utf-8") if isinstance(data, str) else data)
                f.flush()
                os.fchmod(f.fileno(), FILE_MODE)
                os.fsync(f.fileno())
    except BaseException:
        for tmp, _ in done:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise
    for j, (tmp, path) in enumerate(done):   # renames: metadata only, no space needed
        try:
            os.replace(tmp, path)
        except BaseException:
            for rest, _ in done[j:]:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(rest)
            raise
    return {path.name: path for _, path in done}


def timeseries_csv(result) -> str:
    """timeseries.csv: the contract's columns, then tau_load, p_loss, on a compliant plant
    motor_angle, motor_velocity, then controller signals (at the last control instant, held,
    as the zero-order hold sees them)."""
    cols = [result.t, result.theta, result.theta_dot, result.theta_ref, result.theta_ref_dot,
            result.theta_meas, result.tau_m]
    extra = [result.tau_load, result.p_loss]
    names = list(COLUMNS) + list(EXTRA_COLUMNS)
    if result.motor_angle is not None:
        names += MOTOR_COLUMNS
        extra += [result.motor_angle, result.motor_velocity]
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


def write_json(path, obj) -> Path:
    return write_atomic(path, json.dumps(_json_safe(obj), indent=2) + "\n")


class RunWriter:
    """The outputs of an unbounded run, written as it goes: timeseries.csv grows a window
    of rows at a time under a temporary name (``add``, runner.run's ``sink``); ``finish``
    adds the last window and renames it into place together with metrics.json and
    scenario.toml; ``abort`` removes it. Memory holds one window, however long the run."""

    def __init__(self, out_dir: str | Path):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        fd, self.tmp = tempfile.mkstemp(prefix=".timeseries.csv.", suffix=".tmp", dir=self.out)
        self.f = os.fdopen(fd, "w", encoding="utf-8", newline="")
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
        self.add(result, last=True)
        self.f.flush()
        os.fchmod(self.f.fileno(), FILE_MODE)
        os.fsync(self.f.fileno())
        self.f.close()
        files = _run_files(result, metrics, self.out)
        del files[self.out / "timeseries.csv"]
        return write_all_atomic(files, {self.out / "timeseries.csv": self.tmp})

    def abort(self) -> None:
        with contextlib.suppress(OSError):
            self.f.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.tmp)


def _run_files(result, metrics: dict, out: Path) -> dict:
    """The three outputs of a run: {path: text}."""
    from twin.core.scenario import to_toml
    sc = result.scenario
    plant_values = dict(result.plant.values) if result.plant is not None else None
    if plant_values is not None:
        plant_values.update({k: getattr(sc.plant, k) for k in
                             ("viscous", "mesh", "load_inertia", "joint_limit")})
    return {
        out / "timeseries.csv": timeseries_csv(result),
        out / "metrics.json": json.dumps(_json_safe(metrics), indent=2) + "\n",
        out / "scenario.toml": to_toml(sc.to_dict(plant_values, result.controller_params)),
    }


def write_run(result, metrics: dict, out_dir: str | Path) -> dict[str, Path]:
    """timeseries.csv, metrics.json, scenario.toml in out_dir, replaced as a set."""
    # the three files are one run: replaced together or not at all
    paths = write_all_atomic(_run_files(result, metrics, Path(out_dir)))
    return {"timeseries": paths["timeseries.csv"], "metrics": paths["metrics.json"],
            "scenario": paths["scenario.toml"]}
