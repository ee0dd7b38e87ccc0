"""What "within 1 %" means, once for every stage: a layer is within the band when its ILT is
within 1 % of T_ref, |ILT - T_ref| / T_ref <= 0.01, both in kelvin (docs/domain.md, "The paper's
results"). The plan, the run's metrics and the report's figures all count with it."""

from __future__ import annotations

import numpy as np

WITHIN_REL = 0.01


def relative_error(ilt_k, t_ref_k) -> np.ndarray:
    """|ILT - T_ref| / T_ref [1], arrays broadcast (NaN where the ILT is NaN)."""
    t_ref = np.asarray(t_ref_k, dtype=float)
    return np.abs(np.asarray(ilt_k, dtype=float) - t_ref) / t_ref


def within_band(ilt_k, t_ref_k) -> np.ndarray:
    """True where the ILT is known and within 1 % of T_ref (bool array, broadcast)."""
    rel = relative_error(ilt_k, t_ref_k)
    return np.isfinite(rel) & (rel <= WITHIN_REL)
