"""The twin's exceptions: a small family built on the builtins.

Every error a user can cause by what they wrote (a scenario, a sweep file, a command-line
override) is a :class:`ScenarioError`: it knows the file, the place in it and what was wrong,
so the command line can print one line ``error: <file>: <where>: <why>`` and exit 2.
"""

from __future__ import annotations


class TwinError(Exception):
    """Base of the twin's own exceptions."""


class ScenarioError(TwinError, ValueError):
    """Bad input in a scenario or sweep file (exit status 2)."""

    def __init__(self, where, why: str | None = None, file: str | None = None):
        if why is None and isinstance(where, ScenarioError):
            # re-raised from an instance (gymnasium's AsyncVectorEnv raises ``type(e)(e)``)
            where, why, file = where.where, where.why, where.file
        self.file = file
        self.where = where
        self.why = why
        super().__init__(self.line())

    def __reduce__(self):      # pickles whole (a worker process's error reaches its parent)
        return type(self), (self.where, self.why, self.file)

    def line(self) -> str:
        return f"{self.file or '<input>'}: {self.where}: {self.why}"

    def in_file(self, file: str) -> "ScenarioError":
        """The same error, attributed to ``file`` (if it had none)."""
        return ScenarioError(self.where, self.why, self.file or file)


class ModelError(TwinError, ValueError):
    """The MJCF lacks something the twin needs, or its values are inconsistent."""


class PlantError(TwinError, ValueError):
    """Plant parameters that each pass their checks but together break eq. 1 (bad input).

    ``key`` names the parameters to blame (``plant.mu``, or several, comma-separated)."""

    def __init__(self, key: str, why: str):
        self.key = key
        self.why = why
        super().__init__(why)

    def __reduce__(self):
        return type(self), (self.key, self.why)
