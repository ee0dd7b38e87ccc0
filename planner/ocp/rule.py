"""The model's ideal switched rule: the yardstick a plan's dwell is held against.

From the state at the end of the buffer, each layer: the power that lands the next ILT on
T_ref, clipped to the window; where that power would be below P_low, P_low and the dwell
that cools the layer to T_ref. With several parts the plate waits for the slowest one.
It is the paper's Algorithm 1 with a perfect one-step model instead of feedback.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np

from planner.thermal.affine import LayerCoefficients


@dataclass(frozen=True)
class RuleResult:
    power_w: np.ndarray  # (n_parts, n_layers)
    idt_s: np.ndarray  # (n_layers,)
    ilt_k: np.ndarray  # (n_parts, n_layers): before each layer's exposure


def switched_rule(c: LayerCoefficients, active: np.ndarray, ilt0_k: np.ndarray, t_ref_k: np.ndarray,
                  buffer_layers: int, power_min_w: float, power_max_w: float, power_nominal_w: float,
                  max_idt_s: float, fix_power: bool = False, no_dwell: bool = False) -> RuleResult:
    """Arrays (n_parts, n_layers) in ``c`` and ``active``; ilt0_k, t_ref_k (n_parts,).

    The process is sequential, so this runs layer by layer, over Python floats: a few parts per
    plate make numpy's per-call overhead dominate (85 ms vs ~10 ms for the totem). The power
    is :func:`planner.thermal.affine.power_to_reach` clipped to the window, the dwell
    :func:`planner.thermal.affine.dwell_to_reach` (both inverse the layer map; tests compare).
    """
    n_p, n_l = np.asarray(active).shape
    b = buffer_layers
    lo, hi, nominal = power_min_w, power_max_w, power_nominal_w
    max_idt = 0.0 if no_dwell else max_idt_s
    exp, log, inf = math.exp, math.log, math.inf
    rows = zip(*(np.asarray(v).T.tolist() for v in (*c.arrays(), np.asarray(active, bool))))
    tref = [float(v) for v in np.asarray(t_ref_k)]
    t = [float(v) for v in np.asarray(ilt0_k)]
    ilt, power, idt = [], [], []
    for k, (sl, of, ga, ti, ta, on) in enumerate(rows):
        ilt.append(t)
        if k >= b and not fix_power:
            pw = [min(max((r - a * x - o) / g, lo), hi) if q and g > 0.0 else nominal
                  for r, a, x, o, g, q in zip(tref, sl, t, of, ga, on)]
        else:
            pw = [nominal] * n_p
        pre = [a * x + o + g * w for a, x, o, g, w in zip(sl, t, of, ga, pw)]
        wait = 0.0
        if k >= b - 1 and max_idt > 0.0:
            for q, y, r, i, tc in zip(on, pre, tref, ti, ta):
                if q and y > r:
                    wait = max(wait, inf if r <= i else tc * log((y - i) / (r - i)))
            wait = min(wait, max_idt)
        t = [i + (y - i) * exp(-wait / tc) if q else x for q, y, i, tc, x in zip(on, pre, ti, ta, t)]
        power.append(pw)
        idt.append(wait)
    return RuleResult(np.array(power).T, np.array(idt), np.array(ilt).T)
