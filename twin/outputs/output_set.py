"""The one writer of a command's set of outputs: the set is replaced whole or not at all.

``OutputSet(out, members)``: ``members`` are every name (file or folder) the command may write
in the folder ``out`` (identify: identify.json, plant.toml, fit.png, report.md). The command
writes its outputs into a hidden staging folder inside ``out``
(``.a-axis-staging.<pid>.<random>``, through ``path``, ``write`` or ``open``, streamed files
too), then ``commit`` fsyncs them and renames each member into place; a member of the old
set the new one does not have is removed, so no file of another run stays beside the new
ones. Files outside ``out`` that belong to the set (``a-axis run --rrd FILE``) are staged
beside their target (``external``) and renamed with the rest. Leaving the ``with`` block
without a commit (a full disk, ``ulimit -f``, an exception, a stop before anything is worth
keeping) removes the staging folder: the old set is left as it was.

The renames are metadata only (no space needed) and run with SIGINT/SIGTERM held
(``twin.stop.deferred``). A killed command (SIGKILL, a power cut) leaves its staging folder or
temporary files; the next command writing into that folder removes those whose process is
gone (``clean_stale``).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from pathlib import Path

def _umask() -> int:
    mask = os.umask(0o022)   # the only way to read it is to set it
    os.umask(mask)
    return mask


# mkstemp creates its file 0600; the outputs get the mode an ordinary open() would give them
# (a rename keeps the temporary file's mode), so others may still read a run.
FILE_MODE = 0o666 & ~_umask()
STAGING_PREFIX = ".a-axis-staging."
_STAGING = re.compile(r"^\.a-axis-staging\.(\d+)\.")
# a temporary file of one output: ".<name>.<pid>.<random>.tmp" (and, from versions before the
# pid was in the name, ".<name>.<random>.tmp")
_TMP = re.compile(r"^\.(?P<name>.+?)\.(?:(?P<pid>\d+)\.)?[A-Za-z0-9_]{6,}\.tmp$")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:        # another user's process
        return True
    return True


def clean_stale(folder: str | Path, names=None) -> list[Path]:
    """Remove what killed commands left in ``folder``: staging folders and temporary files
    (of the outputs ``names``, or of any name) whose process is gone. Returns them."""
    folder = Path(folder)
    gone = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return gone
    for e in entries:
        m = _STAGING.match(e.name)
        if m and not _alive(int(m.group(1))):
            shutil.rmtree(e.path, ignore_errors=True)
            gone.append(Path(e.path))
            continue
        m = _TMP.match(e.name)
        if m and (names is None or m.group("name") in names) and e.is_file(follow_symlinks=False):
            pid = m.group("pid")
            if pid is None or not _alive(int(pid)):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(e.path)
                gone.append(Path(e.path))
    return gone


def temporary_name(path: Path) -> Path:
    """A new temporary file beside ``path`` (created empty): .<name>.<pid>.<random>.tmp."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp",
                               dir=path.parent)
    os.close(fd)
    return Path(tmp)


def _fsync_tree(root: Path, mode: int) -> None:
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = os.path.join(dirpath, f)
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fchmod(fd, mode)
                os.fsync(fd)
            finally:
                os.close(fd)


class OutputSet:
    """A set of outputs written into a staging folder and renamed into place as one (see
    the module docstring). Use as a context manager; ``commit`` inside the block."""

    def __init__(self, out: str | Path, members):
        self.out = Path(out)
        self.members = tuple(members)
        self.staging: Path | None = None
        self.externals: dict[Path, Path] = {}     # target -> its staged file
        self.committed = False
        self._made_out = False

    def __enter__(self) -> "OutputSet":
        self._made_out = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        clean_stale(self.out, self.members)
        self.staging = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}.",
                                             dir=self.out))
        return self

    def __exit__(self, *exc) -> None:
        if not self.committed:
            self.discard()

    def _check(self, name: str) -> str:
        top = Path(name).parts[0] if Path(name).parts else ""
        if top not in self.members:
            raise ValueError(f"{name!r} is not a member of this output set {self.members}")
        return name

    def path(self, name: str) -> Path:
        """Where to write member ``name`` (or a file inside a member folder, ``figures/a.png``)
        now: in the staging folder (its parent folders made)."""
        p = self.staging / self._check(name)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write(self, name: str, data: str | bytes) -> Path:
        with open(self.path(name), "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
        return self.out / name

    def open(self, name: str, mode: str = "w", **kw):
        """A member opened for streaming (timeseries.csv of an unbounded run)."""
        return open(self.path(name), mode, **kw)

    def external(self, target: str | Path) -> Path:
        """A file of the set outside ``out`` (e.g. --rrd FILE): where to write it now, in a
        staging folder of its own beside ``target`` (the same file system: a rename)."""
        target = Path(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        clean_stale(target.parent, (target.name,))
        folder = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}.",
                                       dir=target.parent))
        self.externals[target] = folder / target.name
        return folder / target.name

    def commit(self) -> dict[str, Path]:
        """Rename the staged members into place (a member not staged: the old one removed);
        {name: path} of the members written."""
        from twin.stop import deferred
        _fsync_tree(self.staging, FILE_MODE)
        for tmp in self.externals.values():
            if not tmp.is_file():
                raise FileNotFoundError(2, "was not written", str(tmp))
            _fsync_tree_file(tmp, FILE_MODE)
        trash = self.staging / ".old"
        written = {}
        with deferred():
            trash.mkdir()
            for name in self.members:
                new, target = self.staging / name, self.out / name
                if new.is_dir() or target.is_dir() and not target.is_symlink():
                    if target.exists() or target.is_symlink():
                        os.replace(target, trash / name)
                    if new.exists():
                        os.replace(new, target)
                elif new.exists():
                    os.replace(new, target)
                elif target.exists() or target.is_symlink():
                    os.replace(target, trash / name)
                if target.exists():
                    written[name] = target
            for target, tmp in self.externals.items():
                os.replace(tmp, target)
                written[target.name] = target
            self.committed = True
        shutil.rmtree(self.staging, ignore_errors=True)
        for tmp in self.externals.values():
            shutil.rmtree(tmp.parent, ignore_errors=True)
        return written

    def discard(self) -> None:
        """Remove the staged files: the old set stays as it was."""
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
        for tmp in self.externals.values():
            shutil.rmtree(tmp.parent, ignore_errors=True)
        if self._made_out:                 # a folder this set made and nothing went into
            with contextlib.suppress(OSError):
                self.out.rmdir()

    def retire(self, names) -> None:
        """Remove the old set's members ``names`` now (e.g. a sweep's summary, which stops
        describing results.csv as soon as the sweep appends to it)."""
        for name in names:
            target = self.out / self._check(name)
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            elif target.exists() or target.is_symlink():
                target.unlink()


def _fsync_tree_file(path: Path, mode: int) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fchmod(fd, mode)
        os.fsync(fd)
    finally:
        os.close(fd)
