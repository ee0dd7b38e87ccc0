"""The layer table: the slicing stage's artefact (``layers.csv`` + ``layers.json``).

One row per part and layer. Layer k (1-based) spans ((k-1) t, k t] above the plate and is
sliced at its mid-plane z = (k - 1/2) t. Geometry columns are in mm (the unit the columns
name); times in s, energies in J.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from planner.artefacts.table import CsvTable, parse_columns
from planner.errors import PlannerError

# name -> (unit, meaning); the order is the CSV's column order.
COLUMNS: dict[str, tuple[str, str]] = {
    "part": ("", "part id (unique on the plate)"),
    "layer": ("", "layer number k, 1-based"),
    "z_mm": ("mm", "slicing height (mid-plane of the layer)"),
    "area_mm2": ("mm^2", "exposed cross-section area of the part"),
    "contour_mm": ("mm", "perimeter of all loops of the part's section"),
    "contours": ("", "number of loops"),
    "hatch_mm": ("mm", "total length of the part's hatch vectors"),
    "hatch_vectors": ("", "number of hatch vectors"),
    "hatch_angle_deg": ("deg", "hatch direction of this layer"),
    "exposure_s": ("s", "time to scan the part: (hatch + contour) / v + per-vector delay"),
    "energy_j": ("J", "laser energy on the part at nominal power: P / v * L"),
    "support_area_mm2": ("mm^2", "cross-section area of the part's supports"),
    "support_contour_mm": ("mm", "perimeter of the supports' section"),
    "support_hatch_mm": ("mm", "hatch length in the supports"),
    "support_hatch_vectors": ("", "number of hatch vectors in the supports"),
    "support_exposure_s": ("s", "time to scan the supports"),
    "support_energy_j": ("J", "laser energy on the supports at the fixed support power"),
}

_INT = {"layer", "contours", "hatch_vectors", "support_hatch_vectors"}


@dataclass(frozen=True)
class LayerTable(CsvTable):
    """Per-layer geometry and scan figures, all arrays of shape (n_rows,)."""

    COLUMNS = COLUMNS
    FORMATS = {**{n: ".6f" for n in COLUMNS if n not in _INT and n != "part"}, "z_mm": ".4f", "hatch_angle_deg": ".3f"}

    part: np.ndarray
    layer: np.ndarray
    z_mm: np.ndarray
    area_mm2: np.ndarray
    contour_mm: np.ndarray
    contours: np.ndarray
    hatch_mm: np.ndarray
    hatch_vectors: np.ndarray
    hatch_angle_deg: np.ndarray
    exposure_s: np.ndarray
    energy_j: np.ndarray
    support_area_mm2: np.ndarray
    support_contour_mm: np.ndarray
    support_hatch_mm: np.ndarray
    support_hatch_vectors: np.ndarray
    support_exposure_s: np.ndarray
    support_energy_j: np.ndarray

    @cached_property
    def _parts(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(str(p) for p in self.part))

    @property
    def parts(self) -> list[str]:
        """Part ids in the order they first appear."""
        return list(self._parts)

    def of_part(self, part: str) -> "LayerTable":
        mask = self.part == part
        if not mask.any():
            raise PlannerError(f"layer table has no part {part!r} (parts: {', '.join(self.parts)})")
        return self.select(mask)

    @property
    def area_m2(self) -> np.ndarray:
        return self.area_mm2 * 1e-6

    @property
    def total_exposure_s(self) -> np.ndarray:
        """Time the laser spends on the layer: part plus its supports."""
        return self.exposure_s + self.support_exposure_s

    @staticmethod
    def concat(tables: list["LayerTable"]) -> "LayerTable":
        return LayerTable(**{name: np.concatenate([getattr(t, name) for t in tables]) for name in COLUMNS})

    @staticmethod
    def from_csv(path: Path) -> "LayerTable":
        from planner.workspace import read_csv_rows

        header, body = read_csv_rows(path, COLUMNS, "layer table", "planner slice PART.stl", "planner slice")
        # A spreadsheet's padding is not part of a value (part ids cannot start or end with a space).
        header = [c.strip() for c in header]
        body = [[v.strip() for v in r] for r in body]

        def check(name, values, arr):
            bad = np.flatnonzero(~np.isfinite(arr) | ((arr < 0) if name != "hatch_angle_deg" else False))
            if bad.size:
                raise PlannerError(f"{path}: line {bad[0] + 2}: {name} = {values[bad[0]]}: expected a finite number >= 0 "
                                   "(damaged; rerun `planner slice`)")

        return LayerTable(**parse_columns(path, header, body, COLUMNS, _INT, "planner slice", check))._in_order(path)

    def _in_order(self, path: Path) -> "LayerTable":
        """The rows by part (in the order the parts first appear) and layer, whatever order the file
        has them in; each part's layers must be 1..N, no gap, no duplicate (a line of the file
        named otherwise): readers index layer k at row k - 1 of its part."""
        parts = self.parts
        rank = np.array([parts.index(str(p)) for p in self.part])
        for p in parts:
            rows = np.flatnonzero(rank == parts.index(p))
            layers = self.layer[rows]
            n = rows.size
            seen: set[int] = set()
            for row, k in zip(rows.tolist(), layers.tolist()):
                if not 1 <= k <= n:
                    raise PlannerError(f"{path}: line {row + 2}: part {p}, layer {k}: expected layers 1..{n} (no gap; "
                                       "damaged or edited, rerun `planner slice`)")
                if k in seen:
                    raise PlannerError(f"{path}: line {row + 2}: part {p}, layer {k} again (a duplicate row; damaged or "
                                       "edited, rerun `planner slice`)")
                seen.add(k)
        order = np.lexsort((self.layer, rank))
        if np.array_equal(order, np.arange(len(order))):
            return self
        return self.select(order)
