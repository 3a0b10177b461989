"""MuJoCo's warnings heard by the twin (not written to MUJOCO_LOG.TXT) and said in one line
when they end a run."""

from __future__ import annotations

import mujoco
import numpy as np

_SAID: list[str] = []   # MuJoCo's last warnings (its handler; see hear)


def hear() -> None:
    """Route MuJoCo's warnings here instead of its default handler, which writes
    MUJOCO_LOG.TXT into the current directory, unless the host program set its own."""
    if mujoco.get_mju_user_warning() is None:
        def heard(message: str) -> None:
            _SAID.append(message)
            del _SAID[:-4]
        mujoco.set_mju_user_warning(heard)


def complaint(counts: np.ndarray, t: float) -> str:
    """The line of a run that MuJoCo's warnings ended (``counts``, MjData.warning.number)."""
    names = [mujoco.mjtWarning(j).name for j in np.flatnonzero(counts)]
    said = f": {_SAID[-1]}" if _SAID else ""
    return f"MuJoCo warned ({', '.join(names)}) in the step ending at t = {t:.4f} s{said}"
