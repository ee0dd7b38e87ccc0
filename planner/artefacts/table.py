"""The CSV table that layers.csv and plan.csv share: a frozen dataclass of per-row arrays, one
field per column of its schema ``COLUMNS`` (name -> (unit, meaning), in the file's order)."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Callable

import numpy as np

from planner.errors import PlannerError


class CsvTable:
    """What a table of ``COLUMNS`` does with its rows; a subclass is a frozen dataclass whose
    fields are the columns (``part``: object, the others numbers) and sets ``COLUMNS`` and
    ``FORMATS`` (column -> format spec for writing)."""

    COLUMNS: dict[str, tuple[str, str]] = {}
    FORMATS: dict[str, str] = {}

    def __len__(self) -> int:
        return len(self.layer)

    def select(self, mask):
        """The rows where ``mask`` (bool or index array, per row) selects, as a table of the same type."""
        return type(self)(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})

    def columns(self) -> dict[str, list]:
        """The columns as lists, in the file's order (part ids as text)."""
        out = {}
        for name in self.COLUMNS:
            arr = getattr(self, name)
            out[name] = [str(v) for v in arr] if name == "part" else arr.tolist()
        return out

    def to_csv_text(self) -> str:
        from planner.workspace import csv_text

        return csv_text(self.columns(), self.FORMATS)

    @classmethod
    def units(cls) -> dict[str, str]:
        """Column -> unit, for the columns that have one (the sidecar's ``units``)."""
        return {name: unit for name, (unit, _) in cls.COLUMNS.items() if unit}


def parse_columns(path: Path, header: list[str], body: list[list[str]], columns, integers, rerun: str,
                  check: Callable[[str, list[str], np.ndarray], None]) -> dict[str, np.ndarray]:
    """The ``columns`` of a read CSV (``header`` and ``body`` as :func:`planner.workspace.read_csv_rows`
    returns them) as arrays: ``part`` as text, ``integers`` as int64, the others as floats that
    ``check(name, values, arr)`` accepts (it raises the file's PlannerError); ``rerun`` is the
    command that writes the file again."""
    from planner.workspace import whole_numbers

    data = {}
    for name in columns:
        j = header.index(name)
        values = [r[j] for r in body]
        if name == "part":
            data[name] = np.array(values, dtype=object)
            continue
        try:
            arr = np.array(values, dtype=float)
        except ValueError:
            raise PlannerError(f"{path}: column {name} has a non-numeric value") from None
        check(name, values, arr)
        data[name] = whole_numbers(path, name, values, arr, rerun) if name in integers else arr
    return data
