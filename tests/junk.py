"""Helpers shared by the junk-input property tests (tests/test_scenario.py, tests/test_cli.py)."""

from __future__ import annotations


def insert_junk(raw: dict, path: tuple, value) -> None:
    """Put ``value`` at the dotted ``path`` of the nested dict ``raw``, replacing whatever is
    on the way that is not a table by one."""
    t = raw
    for k in path[:-1]:
        if not isinstance(t.get(k), dict):
            t[k] = {}
        t = t[k]
    t[path[-1]] = value
