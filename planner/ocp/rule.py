"""The model's ideal switched rule: the yardstick a plan's dwell is held against.

From the state at the end of the buffer, each layer: the power that lands the next ILT on
T_ref, clipped to the window; where that power would be below P_low, P_low and the dwell
that cools the layer to T_ref. With several parts the plate waits for the slowest one.
It is the paper's Algorithm 1 with a perfect one-step model instead of feedback.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.thermal.affine import LayerCoefficients, dwell_to_reach, next_ilt, power_to_reach, pre_dwell


@dataclass(frozen=True)
class RuleResult:
    power_w: np.ndarray  # (n_parts, n_layers)
    idt_s: np.ndarray  # (n_layers,)
    ilt_k: np.ndarray  # (n_parts, n_layers): before each layer's exposure


def switched_rule(c: LayerCoefficients, active: np.ndarray, ilt0_k: np.ndarray, t_ref_k: np.ndarray,
                  buffer_layers: int, power_min_w: float, power_max_w: float, power_nominal_w: float,
                  max_idt_s: float, fix_power: bool = False, no_dwell: bool = False) -> RuleResult:
    """Arrays (n_parts, n_layers) in ``c`` and ``active``; ilt0_k, t_ref_k (n_parts,).

    The process is sequential, so this runs layer by layer, each layer over the plate's parts:
    the power is :func:`planner.thermal.affine.power_to_reach` clipped to the window, the dwell
    :func:`planner.thermal.affine.dwell_to_reach`, and the next ILT
    :func:`planner.thermal.affine.next_ilt` (the layer map itself).
    """
    act = np.asarray(active, dtype=bool)
    n_p, n_l = act.shape
    b = buffer_layers
    max_idt = 0.0 if no_dwell else max_idt_s
    t_ref = np.asarray(t_ref_k, dtype=float)
    t = np.asarray(ilt0_k, dtype=float).copy()
    ilt, power, idt = np.empty((n_p, n_l)), np.full((n_p, n_l), float(power_nominal_w)), np.zeros(n_l)
    for k in range(n_l):
        ilt[:, k] = t
        ck = c.map(lambda v: v[:, k])
        on = act[:, k]
        if k >= b and not fix_power:
            with np.errstate(divide="ignore", invalid="ignore"):
                free = np.clip(power_to_reach(ck, t, t_ref), power_min_w, power_max_w)
            power[:, k] = np.where(on & (ck.gain_k_per_w > 0.0), free, power_nominal_w)
        pre = pre_dwell(ck, t, power[:, k])
        if k >= b - 1 and max_idt > 0.0:
            need = np.where(on & (pre > t_ref), dwell_to_reach(ck, pre, t_ref), 0.0)
            idt[k] = min(float(need.max(initial=0.0)), max_idt)
        t = np.where(on, next_ilt(ck, t, power[:, k], idt[k]), t)
    return RuleResult(power, idt, ilt)
