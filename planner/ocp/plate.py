"""A layer table arranged as the plate the optimize stage and the MPC plan over: (part, layer)
grids in scan order (:class:`Plate`, :func:`arrange`), and the laser time of the other parts
between two of a part's exposures (:func:`other_laser_s`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planner.artefacts.layers import LayerTable
from planner.errors import PlannerError
from planner.thermal import scan_order

WINDOW_TOL_W = 1e-3  # a power within this of a bound counts as at the bound


@dataclass(frozen=True)
class Plate:
    """A layer table arranged as (part, layer) grids in exposure order."""

    parts: list[str]
    n_layers: np.ndarray  # (n_parts,)
    area_m2: np.ndarray
    exposure_s: np.ndarray
    support_exposure_s: np.ndarray
    support_energy_j: np.ndarray
    active: np.ndarray
    rows: list[np.ndarray] = field(default_factory=list)  # table row index of each part's layers

    @property
    def shape(self):
        return self.area_m2.shape


def arrange(table: LayerTable, order: tuple[str, ...] | None = None) -> Plate:
    parts = list(order) if order else table.parts
    unknown = [p for p in parts if p not in table.parts]
    if unknown or (order and sorted(parts) != sorted(table.parts)):
        raise PlannerError(
            f"--order {','.join(parts)}: must name every part of the layer table once ({', '.join(table.parts)})"
        )
    rows = [np.nonzero(table.part == p)[0] for p in parts]
    n = np.array([len(r) for r in rows])
    n_l = int(n.max())
    grids = {name: np.zeros((len(parts), n_l)) for name in ("area", "te", "ste", "sej")}
    active = np.zeros((len(parts), n_l), dtype=bool)
    for i, r in enumerate(rows):
        layer = table.layer[r] - 1
        grids["area"][i, layer] = table.area_m2[r]
        grids["te"][i, layer] = table.exposure_s[r]
        grids["ste"][i, layer] = table.support_exposure_s[r]
        grids["sej"][i, layer] = table.support_energy_j[r]
        active[i, layer] = table.area_mm2[r] > 0
    return Plate(parts, n, grids["area"], grids["te"], grids["ste"], grids["sej"], active, rows)


def other_laser_s(plate: Plate) -> np.ndarray:
    """Laser time between a part's exposure and its next one, less recoat and dwell [s], (P, N):
    :func:`planner.thermal.scan_order.other_laser_s` of the plate's grids."""
    return scan_order.other_laser_s(plate.exposure_s, plate.support_exposure_s, plate.active)
