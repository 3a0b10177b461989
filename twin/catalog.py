"""``a-axis scenarios``: the scenario files shipped with the twin, listed or copied out to edit.

The copy keeps the folders (``paper/``, ``examples/``, ``sweeps/``), so a sweep's
``base = "../paper/..."`` still finds its base scenario, and it never overwrites a file unless
asked to (``--force``).
"""

from __future__ import annotations

import tempfile
import tomllib
from pathlib import Path

from twin.errors import ScenarioError
from twin.outputs.files import write_atomic
from twin.resources import SCENARIO_GROUPS, scenario_files

DESCRIPTION_WIDTH = 90    # characters of the description shown in the listing


def entries() -> list[dict]:
    """One entry per shipped file: ``name`` (its ``name`` key), ``file`` (e.g.
    ``paper/step_pid.toml``), ``group``, ``description`` (one line, shortened) and ``path``."""
    out = []
    for rel, path in scenario_files():
        try:
            raw = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raw = {"description": f"(unreadable: {type(e).__name__})"}
        out.append({"name": str(raw.get("name", path.stem)), "file": rel,
                    "group": rel.split("/", 1)[0],
                    "description": one_line(str(raw.get("description", ""))), "path": path})
    return out


def one_line(text: str, width: int = DESCRIPTION_WIDTH) -> str:
    """``text`` on one line, cut to ``width`` characters (ending in … when cut)."""
    text = " ".join(text.split())
    return text if len(text) <= width else text[:width - 1].rstrip() + "…"


def listing(items: list[dict]) -> str:
    w_name = max(len(e["name"]) for e in items)
    w_file = max(len(e["file"]) for e in items)
    lines = [f"{'name':{w_name}s}  {'file':{w_file}s}  description"]
    for group in SCENARIO_GROUPS:
        lines += [f"{e['name']:{w_name}s}  {e['file']:{w_file}s}  {e['description']}"
                  for e in items if e["group"] == group]
    return "\n".join(lines)


def _check_destination(dest: Path) -> None:
    """ScenarioError unless ``dest`` is, or can be made as, a writable directory."""
    probe = dest
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise ScenarioError("--copy", f"{probe} is not a directory", str(dest))
    # os.access says yes to root everywhere: try for real, leaving nothing behind
    try:
        with tempfile.TemporaryDirectory(dir=probe):
            pass
    except OSError as e:
        raise ScenarioError("--copy", f"cannot write in {probe} ({e.strerror})",
                            str(dest)) from None


def copy_out(dest: Path, items: list[dict], force: bool = False) -> list[Path]:
    """Copy the files into ``dest`` keeping their folders; ScenarioError (nothing copied) if
    ``dest`` cannot be written or a file is already there and ``force`` is not set."""
    _check_destination(dest)
    targets = [(dest / e["file"], e["path"]) for e in items]
    in_the_way = [t for t, _ in targets if t.is_dir() or t.parent.is_file()]
    if in_the_way:
        raise ScenarioError("--copy", f"{in_the_way[0]} is in the way (a directory where a file "
                                      f"goes, or a file where a folder goes)", str(dest))
    existing = [t for t, _ in targets if t.exists()]
    if existing and not force:
        raise ScenarioError("--copy", f"{len(existing)} of the {len(targets)} files exist "
                                      f"already (e.g. {existing[0]}); nothing copied "
                                      f"(--force overwrites them)", str(dest))
    for target, src in targets:
        write_atomic(target, src.read_bytes())
    return [t for t, _ in targets]


def main(args) -> int:
    items = entries()
    if not items:
        raise ScenarioError("scenarios", "no scenario files are installed with the twin",
                            "a-axis scenarios")
    if args.copy is None:
        print(listing(items))
        return 0
    dest = Path(args.copy)
    copied = copy_out(dest, items, force=args.force)   # OSError: the command line's exit 1
    print(f"copied {len(copied)} scenario files to {dest}/ "
          f"({', '.join(g + '/' for g in SCENARIO_GROUPS)}); "
          f"e.g. a-axis run {dest / items[0]['file']}")
    return 0
