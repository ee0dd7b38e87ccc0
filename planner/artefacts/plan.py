"""The plan: the optimize stage's artefact (``plan.csv`` + ``plan.json``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.artefacts.table import CsvTable, parse_columns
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
class Plan(CsvTable):
    """Per part and layer, arrays of shape (n_rows,), in layer-table order."""

    COLUMNS = COLUMNS
    FORMATS = {"power_w": ".4f", "idt_s": ".4f", "ilt_pred_k": ".4f", "exposure_s": ".6f",
               "layer_time_s": ".4f", "energy_j": ".4f", "pre_idt_pred_k": ".4f"}

    part: np.ndarray
    layer: np.ndarray
    power_w: np.ndarray
    idt_s: np.ndarray
    ilt_pred_k: np.ndarray
    exposure_s: np.ndarray
    layer_time_s: np.ndarray
    energy_j: np.ndarray
    pre_idt_pred_k: np.ndarray

    @staticmethod
    def from_csv(path: Path) -> "Plan":
        from planner.workspace import read_csv_rows

        header, body = read_csv_rows(path, COLUMNS, "plan", "planner optimize", "planner optimize")

        def check(name, values, arr):
            if not np.all(np.isfinite(arr)):
                raise PlannerError(f"{path}: column {name} has a missing or infinite value")

        return Plan(**parse_columns(path, header, body, COLUMNS, {"layer"}, "planner optimize", check))

    def of_part(self, part: str) -> "Plan":
        return self.select(self.part == part)
