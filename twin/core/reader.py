"""Reading one table of a scenario file into its dataclass, each value checked by its field's
metadata (:func:`twin.core.params.param`: kind of value, unit, bounds, choices; a field
without a default is required). :func:`read_table` is the one reader of every section."""

from __future__ import annotations

import math
from dataclasses import MISSING, fields
from typing import Any

from twin.errors import ScenarioError

EXPECT_OPS = ("lt", "le", "gt", "ge")
EXPECT_STATUS = ("ok", "diverged", "controller_failed")
INT64 = (-2**63, 2**63 - 1)  # TOML integers are 64-bit; larger ones do not convert to float


def _number(v, where, *, integer=False, gt=None, ge=None, lt=None, le=None, inf=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(where, f"expected a number, got {type(v).__name__} {v!r}")
    if integer and not isinstance(v, int):
        raise ScenarioError(where, f"expected an integer, got {v!r}")
    if isinstance(v, int) and not INT64[0] <= v <= INT64[1]:
        raise ScenarioError(where, f"out of range (a 64-bit integer), got {v!r}")
    if not math.isfinite(v) and not (inf and v == math.inf):
        raise ScenarioError(where, f"must be finite{' or inf' if inf else ''}, got {v!r}")
    for bound, ok, text in ((gt, lambda: v > gt, ">"), (ge, lambda: v >= ge, ">="),
                            (lt, lambda: v < lt, "<"), (le, lambda: v <= le, "<=")):
        if bound is not None and not ok():
            raise ScenarioError(where, f"must be {text} {bound:g}, got {v!r}")
    return int(v) if integer else float(v)


def _string(v, where, choices=None):
    if not isinstance(v, str):
        raise ScenarioError(where, f"expected a string, got {type(v).__name__} {v!r}")
    if choices is not None and v not in choices:
        raise ScenarioError(where, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
    return v


def _bool(v, where):
    if not isinstance(v, bool):
        raise ScenarioError(where, f"expected true or false, got {v!r}")
    return v


def _table(v, where) -> dict:
    if not isinstance(v, dict):
        raise ScenarioError(where, f"expected a table, got {type(v).__name__}")
    return v


def _check_keys(table: dict, allowed, where: str) -> None:
    for k in table:
        if k not in allowed:
            what = "key" if where else "section or key"
            raise ScenarioError(f"{where}.{k}" if where else str(k),
                                f"unknown {what} (allowed: {', '.join(sorted(allowed))})")


def schedule(v, where) -> tuple[tuple[float, float], ...]:
    """[[t0, v0], [t1, v1], ...] with 0 <= t0 < t1 < ...: a piecewise-constant profile."""
    if not isinstance(v, list):
        raise ScenarioError(where, "expected a list of [time s, value] pairs")
    out, last = [], -math.inf
    for i, row in enumerate(v):
        w = f"{where}[{i}]"
        if not isinstance(row, list) or len(row) != 2:
            raise ScenarioError(w, f"expected [time, value], got {row!r}")
        t = _number(row[0], w + "[0]", ge=0.0)
        val = _number(row[1], w + "[1]")
        if t <= last:
            raise ScenarioError(w, f"times must increase strictly ({t:g} after {last:g})")
        out.append((t, val))
        last = t
    return tuple(out)


def _pair(v, where, meta) -> tuple[float, float]:
    """[a, b]: two numbers, in the units of the field."""
    names = [f"{n} {u}" for n, u in zip(meta["names"], meta["unit"].strip("[]").split(", "))]
    if not isinstance(v, list) or len(v) != 2:
        raise ScenarioError(where, f"expected [{', '.join(names)}], got {v!r}")
    return (_number(v[0], where + "[0]"), _number(v[1], where + "[1]"))


def _any_value(v, where):
    """A controller parameter: any TOML value (the controller checks its meaning), finite."""
    if not isinstance(v, (bool, int, float, str, list, dict)):
        raise ScenarioError(where, f"expected a TOML value, got {type(v).__name__} {v!r}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ScenarioError(where, f"must be finite, got {v!r}")
    if isinstance(v, int) and not isinstance(v, bool) and not INT64[0] <= v <= INT64[1]:
        raise ScenarioError(where, f"out of range (a 64-bit integer), got {v!r}")
    if isinstance(v, list):
        for i, x in enumerate(v):
            _any_value(x, f"{where}[{i}]")
    if isinstance(v, dict):
        for k, x in v.items():
            _any_value(x, f"{where}.{k}")
    return v


def _expect(v, where) -> dict:
    """{status = "ok", <metric> = {lt = ..., ...}, ...}: checks on metrics.json."""
    from twin.core.metrics import METRIC_NAMES  # late: metrics imports numpy only
    expect = {}
    for k, bounds in _table(v, where).items():
        w = f"{where}.{k}"
        if k == "status":
            expect[k] = _string(bounds, w, EXPECT_STATUS)
            continue
        if k not in METRIC_NAMES:
            raise ScenarioError(w, f"unknown metric (known: {', '.join(METRIC_NAMES)})")
        bounds = _table(bounds, w)
        if not bounds:
            raise ScenarioError(w, "expected a bound like {lt = 1e-3}")
        for op, bound in bounds.items():
            if op not in EXPECT_OPS:
                raise ScenarioError(f"{w}.{op}", f"unknown comparison (use {', '.join(EXPECT_OPS)})")
            _number(bound, f"{w}.{op}")
        expect[k] = dict(bounds)
    return expect


def _tagged(v, where, kinds: dict, default: str):
    """A section with a ``kind`` key: the class of that kind, read from the other keys."""
    t = dict(_table(v, where))
    kind = _string(t.pop("kind", default), f"{where}.kind", tuple(kinds))
    return read_table(kinds[kind], t, where, tag=kind)


def _value(f, v, where):
    """One key's value, checked by its field's metadata."""
    m = f.metadata
    kind = m["kind"]
    if kind == "number" or kind == "integer":
        return _number(v, where, integer=kind == "integer", gt=m.get("gt"), ge=m.get("ge"),
                       lt=m.get("lt"), le=m.get("le"), inf=m.get("inf", False))
    if kind == "string":
        s = _string(v, where, m.get("choices"))
        pattern = m.get("pattern")
        if pattern is not None and not pattern.fullmatch(s):
            raise ScenarioError(where, f"must match {pattern.pattern[2:-2]}, got {s!r}")
        return s
    if kind == "bool":
        return _bool(v, where)
    if kind == "schedule":
        return schedule(v, where)
    if kind == "pair":
        return _pair(v, where, m)
    if kind == "section":
        return read_table(m["cls"], _table(v, where), where)
    if kind == "tagged":
        return _tagged(v, where, m["kinds"], f.default_factory().kind)
    if kind == "expect":
        return _expect(v, where)
    raise TypeError(f"{where}: no reader for kind {kind!r}")   # a field declared wrong


def read_table(cls, table: dict, where: str, tag: str | None = None, relations=None):
    """An instance of the dataclass ``cls`` from a TOML table, by its fields' metadata.

    A missing key takes the field's default (a missing section: read from an empty table, so
    that its checks run); a field without a default is required. ``relations`` (name -> check
    of the values read so far) run after that field is read."""
    keyed = [f for f in fields(cls) if f.metadata.get("file", True)]
    rest = next((f for f in keyed if f.metadata["kind"] == "rest"), None)
    named = [f.name for f in keyed if f is not rest]
    if rest is None:
        _check_keys(table, named + ["kind"] if tag else named, where)
    values: dict[str, Any] = {}
    for f in keyed:
        w = f"{where}.{f.name}" if where else f.name
        if f is rest:
            values[f.name] = {k: _any_value(v, f"{where}.{k}") for k, v in table.items()
                              if k not in named}
        elif f.name in table:
            values[f.name] = _value(f, table[f.name], w)
        elif f.metadata["kind"] in ("section", "tagged"):
            values[f.name] = _value(f, {}, w)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise ScenarioError(w, f'required for kind = "{tag}"' if tag else
                                "required key missing")
        if relations and f.name in relations:
            relations[f.name](values)
    return cls(**values)
