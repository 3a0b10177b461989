"""Where the twin's shipped data are: the MJCF model and the scenario files.

The top-level ``models/`` and ``scenarios/`` folders of the source tree are the one copy of
these files. An installed twin (a wheel, ``pip install .``) carries them inside the package, as
``twin/models/`` and ``twin/scenarios/`` (pyproject.toml maps the folders there), and reads
them with :mod:`importlib.resources`. Run from a source tree (``pip install -e .``
or ``PYTHONPATH=.``), the twin reads the folders next to its own ``twin/`` directly: that is
the same file for an editable install, and in a second checkout on the path it keeps that
checkout's files rather than those of whichever checkout is installed.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

from twin.errors import ModelError

SCENARIO_GROUPS = ("paper", "examples", "sweeps")   # subfolders of scenarios/, in listing order

_SOURCE_TREE = Path(__file__).resolve().parent.parent


def _in_source_tree(folder: str) -> Path | None:
    root = _SOURCE_TREE
    if (root / "pyproject.toml").is_file() and (root / folder).is_dir():
        return root / folder
    return None


def _installed(*parts: str) -> Path:
    """A data folder inside the installed ``twin`` package, as a file-system path."""
    res = importlib.resources.files("twin").joinpath(*parts)
    # MuJoCo and the scenario loader read files by path: the data must be files on disk
    # (pip installs wheels unpacked; a zip import would give another kind of Traversable)
    if not isinstance(res, Path):
        raise ModelError(f"the twin's data folder twin/{'/'.join(parts)} is not on disk "
                         f"({res!r}): install a-axis-twin unpacked")
    return res


def model_dir() -> Path:
    """The folder of the MJCF model (``models/a_axis``: a_axis.xml, scene.xml, README.md)."""
    src = _in_source_tree("models")
    return src / "a_axis" if src is not None else _installed("models", "a_axis")


def scenario_dir(group: str) -> Path:
    """The folder of one group of shipped scenarios (``paper``, ``examples`` or ``sweeps``)."""
    if group not in SCENARIO_GROUPS:
        raise ValueError(f"no scenario group {group!r} (one of {', '.join(SCENARIO_GROUPS)})")
    src = _in_source_tree("scenarios")
    return src / group if src is not None else _installed("scenarios", group)


def scenario_files(group: str | None = None) -> list[tuple[str, Path]]:
    """``(relative name, path)`` of the shipped scenario files, e.g. ``("paper/step_pid.toml",
    .../step_pid.toml)``, sorted within each group; all groups when ``group`` is None."""
    groups = SCENARIO_GROUPS if group is None else (group,)
    return [(f"{g}/{p.name}", p) for g in groups for p in sorted(scenario_dir(g).glob("*.toml"))]
