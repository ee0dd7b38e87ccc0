"""The layer map in coefficient form, for optimisers and controllers.

For fixed geometry and conductance, :func:`planner.thermal.model.layer_map` is affine in the
start temperature and the power up to the end of the recoat, and the dwell then follows the
off phase toward its asymptote::

    T_pre  = slope * ILT_k + offset + gain * P                (exposure, other laser time, recoat)
    ILT_k+1 = T_inf + (T_pre - T_inf) exp(-tau_idt / tau)     (dwell)

The coefficients are computed here from the model's own kernels (numpy), so this is the
same physics, not a second copy; :func:`next_ilt` evaluates it on numpy arrays or CasADi
symbols with a handful of operations per layer (the NLP's cost is proportional to that).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.thermal.constants import ThermalConstants
from planner.thermal.model import _dwell_core, layer_map, layer_slope, off_asymptote_k, off_phase_k


@dataclass(frozen=True)
class LayerCoefficients:
    """Arrays of one shape (e.g. parts x layers): see the module docstring. tau_s in s."""

    slope: np.ndarray
    offset_k: np.ndarray
    gain_k_per_w: np.ndarray
    t_inf_k: np.ndarray
    tau_s: np.ndarray

    def arrays(self) -> tuple:
        """(slope, offset_k, gain_k_per_w, t_inf_k, tau_s), the arrays themselves (no copies)."""
        return self.slope, self.offset_k, self.gain_k_per_w, self.t_inf_k, self.tau_s

    def map(self, fn) -> "LayerCoefficients":
        """The coefficients with ``fn`` applied to each array (e.g. a slice)."""
        return LayerCoefficients(*(fn(v) for v in self.arrays()))


def layer_coefficients(a_m2, exposure_s, other_laser_s, g_w_per_k, mat: ThermalConstants) -> LayerCoefficients:
    """Coefficients of the layer map for areas [m^2], own exposure [s], other laser time [s], G [W/K]."""
    a, te, other, g = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (a_m2, exposure_s, other_laser_s, g_w_per_k)))
    pre_time = other + mat.recoat_s
    slope = layer_slope(a, te, pre_time, g, mat)
    # The map is affine in power: from a 0 K start, its offset is the response at 0 W and its
    # gain the response to 1 W minus that (both in one call of the kernel, on a stacked axis).
    power = np.array([0.0, 1.0]).reshape((2,) + (1,) * a.ndim)
    offset, at_1w = layer_map(0.0, a, power, te, pre_time, g, mat)
    gain = at_1w - offset
    t_inf = off_asymptote_k(a, g, mat)
    tau = mat.heat_capacity_j_per_m2_k * a / (g + mat.convection_w_per_m2_k * a)
    return LayerCoefficients(slope, offset, gain, np.asarray(t_inf, float), tau)


def next_ilt(c: LayerCoefficients | tuple, ilt_k, power_w, idt_s):
    """ILT_{k+1} [K] from ILT_k [K], power [W] and dwell [s]; numpy arrays or CasADi symbols.

    ``c`` is a :class:`LayerCoefficients` or a tuple (slope, offset_k, gain_k_per_w, t_inf_k,
    tau_s) of arrays or symbols of matching shape.
    """
    slope, offset, gain, t_inf, tau = c.arrays() if isinstance(c, LayerCoefficients) else c
    pre = slope * ilt_k + offset + gain * power_w
    return off_phase_k(pre, t_inf, tau, idt_s)


def pre_dwell(c: LayerCoefficients, ilt_k, power_w):
    """Temperature [K] after exposure, other laser time and recoat (before the dwell)."""
    return c.slope * ilt_k + c.offset_k + c.gain_k_per_w * power_w


def dwell_to_reach(c: LayerCoefficients, t_pre_k, t_target_k) -> np.ndarray:
    """Dwell [s] that takes the pre-dwell temperature to t_target_k: the inverse of :func:`next_ilt`
    in the dwell. 0 where already at or below the target; inf where the target is at or below
    the off-phase asymptote (never reached)."""
    t_pre, t_target, t_inf, tau = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (t_pre_k, t_target_k, c.t_inf_k, c.tau_s)))
    return _dwell_core(t_pre, t_target, t_inf, tau)


def power_to_reach(c: LayerCoefficients, ilt_k, t_target_k) -> np.ndarray:
    """Power [W] that lands the next ILT on t_target_k without dwell (unclipped; inf/NaN where
    the power has no effect, i.e. cells without a layer)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return (np.asarray(t_target_k, float) - c.slope * np.asarray(ilt_k, float) - c.offset_k) / c.gain_k_per_w
