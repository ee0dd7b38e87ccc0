"""A build log's rows located in the layer table: the area and the timing each row's layer had."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.artefacts.buildlog import BuildLog
from planner.errors import PlannerError


@dataclass(frozen=True)
class LogGeometry:
    """Per-row inputs of a log that come from the layer table, arrays of shape (n_rows,).

    area_m2: the part's exposed area; exposure_s: the log's exposure_s if it has the column,
    else the table's; other_laser_s: the laser's time elsewhere between this layer's exposure
    and the part's next (its supports, the later parts of this layer and the earlier parts of the
    next, in the table's order: :mod:`planner.thermal.scan_order`), during which the part cools.
    """

    area_m2: np.ndarray
    exposure_s: np.ndarray
    other_laser_s: np.ndarray


def log_geometry(log: BuildLog, table) -> LogGeometry:
    """Look up each log row's part and layer in the layer table (a ``LayerTable``)."""
    from planner.thermal.scan_order import table_other_laser_s

    index = {(str(p), int(k)): i for i, (p, k) in enumerate(zip(table.part, table.layer))}
    rows = np.empty(len(log), dtype=np.int64)
    for j, (p, k) in enumerate(zip(log.part, log.layer)):
        i = index.get((str(p), int(k)))
        if i is None:
            if str(p) not in table.parts:
                raise PlannerError(
                    f"{log.source}: part {p} is not in the layer table (parts: {', '.join(table.parts)}); "
                    f"slice the same parts the log was built from"
                )
            lay = table.layer[table.part == p]
            raise PlannerError(
                f"{log.source}: part {p}, layer {k} is not in the layer table (it has layers {lay.min()}..{lay.max()})"
            )
        rows[j] = i
    other = table_other_laser_s(table)[rows]
    own = np.asarray(table.exposure_s, dtype=float)[rows]
    exposure = log.exposure_s if log.exposure_s is not None else own
    area = np.asarray(table.area_mm2, dtype=float)[rows] * 1e-6
    bad = np.nonzero(~(area > 0))[0]
    if bad.size:
        j = bad[0]
        raise PlannerError(
            f"{log.source}: part {log.part[j]}, layer {log.layer[j]}: the layer table gives area {area[j] * 1e6:g} mm^2; "
            f"a logged layer needs a positive area"
        )
    return LogGeometry(area_m2=area, exposure_s=np.asarray(exposure, dtype=float), other_laser_s=np.maximum(other, 0.0))
