"""The laser's time away from a part between two of its exposures, from the plate's scan order.

A plate layer is scanned part by part in plate order, each part followed by its supports. After
part p's exposure in layer k come its supports and the later parts of layer k, then (after the
recoat and the dwell) the earlier parts of layer k + 1: that time, the part's ``other laser
time``, is when it cools with the laser elsewhere. The planning NLP, the MPC, predict and the fit
of a build log all take it from here.
"""

from __future__ import annotations

import numpy as np


def other_laser_s(exposure_s, support_exposure_s, active) -> np.ndarray:
    """Each part's laser time elsewhere after each of its layers [s], (P, N), less recoat and
    dwell. exposure_s, support_exposure_s (P, N) [s] and active (P, N) bool: the plate's parts
    in scan order, plate layers along axis 1."""
    active = np.asarray(active, dtype=bool)
    support = np.asarray(support_exposure_s, dtype=float)
    scan = np.where(active, np.asarray(exposure_s, dtype=float), 0.0) + support
    n_p, n_l = scan.shape
    out = np.zeros((n_p, n_l))
    for p in range(n_p):
        after = support[p] + scan[p + 1:].sum(axis=0)
        before_next = np.zeros(n_l)
        before_next[:-1] = scan[:p, 1:].sum(axis=0)
        out[p] = after + before_next
    return out


def table_other_laser_s(table) -> np.ndarray:
    """Each row's laser time elsewhere [s] of a ``LayerTable`` (n_rows,), the parts scanned in
    the table's order (as ``planner optimize`` arranges them without --order)."""
    parts = list(table.parts)
    p_idx = np.array([parts.index(str(p)) for p in table.part], dtype=np.int64)
    k_idx = np.asarray(table.layer, dtype=np.int64) - 1
    shape = (len(parts), int(k_idx.max()) + 1)
    exposure, support = np.zeros(shape), np.zeros(shape)
    active = np.zeros(shape, dtype=bool)
    own = np.asarray(table.exposure_s, dtype=float)
    exposure[p_idx, k_idx] = own
    support[p_idx, k_idx] = np.asarray(table.total_exposure_s, dtype=float) - own
    active[p_idx, k_idx] = np.asarray(table.area_mm2, dtype=float) > 0
    return other_laser_s(exposure, support, active)[p_idx, k_idx]
