"""The plan: the optimize stage's artefact (``plan.csv`` + ``plan.json``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.errors import PlannerError

COLUMNS: dict[str, tuple[str, str]] = {
    "part": ("", "part id"),
    "layer": ("", "layer number, 1-based"),
    "power_w": ("W", "planned laser power on the part"),
    "idt_s": ("s", "planned dwell after this layer's recoat (shared by the plate)"),
    "ilt_pred_k": ("K", "predicted ILT just before this layer's exposure"),
    "exposure_s": ("s", "the part's own scan time (supports excluded)"),
    "layer_time_s": ("s", "plate layer time: every part's and support's scan + recoat + dwell"),
    "energy_j": ("J", "laser energy on the part at the planned power plus its supports at their fixed power"),
    "pre_idt_pred_k": ("K", "predicted temperature after the recoat, before the dwell"),
}


@dataclass(frozen=True)
class Plan:
    """Per part and layer, arrays of shape (n_rows,), in layer-table order."""

    part: np.ndarray
    layer: np.ndarray
    power_w: np.ndarray
    idt_s: np.ndarray
    ilt_pred_k: np.ndarray
    exposure_s: np.ndarray
    layer_time_s: np.ndarray
    energy_j: np.ndarray
    pre_idt_pred_k: np.ndarray

    def __len__(self) -> int:
        return len(self.layer)

    def to_csv_text(self) -> str:
        from planner.workspace import csv_text

        cols = {name: ([str(v) for v in self.part] if name == "part" else getattr(self, name).tolist()) for name in COLUMNS}
        formats = {"power_w": ".4f", "idt_s": ".4f", "ilt_pred_k": ".4f", "exposure_s": ".6f",
                   "layer_time_s": ".4f", "energy_j": ".4f", "pre_idt_pred_k": ".4f"}
        return csv_text(cols, formats)

    @staticmethod
    def from_csv(path: Path) -> "Plan":
        from planner.workspace import read_csv_rows, whole_numbers

        header, body = read_csv_rows(path, COLUMNS, "plan", "planner optimize", "planner optimize")
        data = {}
        for name in COLUMNS:
            j = header.index(name)
            values = [r[j] for r in body]
            if name == "part":
                data[name] = np.array(values, dtype=object)
                continue
            try:
                arr = np.array(values, dtype=float)
            except ValueError:
                raise PlannerError(f"{path}: column {name} has a non-numeric value") from None
            if not np.all(np.isfinite(arr)):
                raise PlannerError(f"{path}: column {name} has a missing or infinite value")
            data[name] = whole_numbers(path, name, values, arr, "planner optimize") if name == "layer" else arr
        return Plan(**data)

    def of_part(self, part: str) -> "Plan":
        mask = self.part == part
        return Plan(**{name: getattr(self, name)[mask] for name in COLUMNS})

    @staticmethod
    def units() -> dict[str, str]:
        return {name: unit for name, (unit, _) in COLUMNS.items() if unit}
