"""The config's fields: each key with its documentation, its allowed range and why, and the
checks a value of a key passes (every section's class, the runtime's too, builds its keys here)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import Any

from planner.errors import PlannerError


def key(default, doc: str, lo=None, hi=None, lo_open=False, hi_open=False, choices=None, why=None):
    """A config field with its documentation and allowed range (inclusive unless *_open);
    ``why`` says what a value outside the range would mean (it ends the error message)."""
    return field(
        default=default,
        metadata=dict(doc=doc, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, choices=choices, why=why),
    )


def check_value(source: str, section: str, f: dataclasses.Field, value: Any) -> Any:
    """``value`` of field ``f`` of ``section`` as the field's type, checked against its range and
    choices; else a PlannerError naming ``source``, the key and the value."""
    name = f"{section}.{f.name}"
    meta = f.metadata
    if f.type in ("int", int):
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise PlannerError(f"{source}: {name} = {value!r}: expected a whole number")
    elif f.type in ("float", float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise PlannerError(f"{source}: {name} = {value!r}: expected a number")
        value = float(value)
        if not math.isfinite(value):
            raise PlannerError(f"{source}: {name} = {value!r}: expected a finite number")
    elif f.type in ("str", str):
        if not isinstance(value, str):
            raise PlannerError(f"{source}: {name} = {value!r}: expected a string")
    if meta.get("choices") and value not in meta["choices"]:
        raise PlannerError(f"{source}: {name} = {value!r}: expected one of {', '.join(meta['choices'])}")
    outside = out_of_range(meta, value)
    if outside:
        raise PlannerError(f"{source}: {name} = {value!r} {outside}")
    return value


def out_of_range(meta, value) -> str | None:
    """'is outside the allowed range ...: why' if ``value`` breaks the range in a config field's
    metadata (see key), else None. model.json's constants are held to the same ranges."""
    lo, hi = meta.get("lo"), meta.get("hi")
    too_low = lo is not None and (value <= lo if meta["lo_open"] else value < lo)
    too_high = hi is not None and (value >= hi if meta["hi_open"] else value > hi)
    if not (too_low or too_high):
        return None
    why = f": {meta['why']}" if meta.get("why") else ""
    return f"is outside the allowed range {range_text(meta)}{why}"


def range_text(meta) -> str:
    """A field's allowed range as text: '[lo, hi]', '(lo, hi)', '>= lo', ..."""
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta["lo_open"] else "["
    right = ")" if meta["hi_open"] else "]"
    if hi is None:
        return f"> {lo}" if meta["lo_open"] else f">= {lo}"
    if lo is None:
        return f"< {hi}" if meta["hi_open"] else f"<= {hi}"
    return f"{left}{lo}, {hi}{right}"
