"""The machine's own timing against what the planning model counts.

The model, its fit and the plan take a layer's laser time from the layer table (each part's
exposure and its supports', from the slicer's scan speed and vector delay), the recoat from
``machine.recoat_s`` and the pause before a layer whose power changes from
``machine.controller_pause_s``. A machine whose own times differ (another recoater, jump times
and sky-writing the layer table does not count) runs a build the model mispredicts with no other
sign; the journal's times of every layer (``t_start_s``, ``t_exposed_s``, ``t_recoated_s``,
``t_end_s``, as the machine reports them) show it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Layers a session needs before its medians are compared.
MIN_LAYERS = 5
# How far the machine's median may be from the config's before the run says so: the recoat by
# this share or RECOAT_TOL_S, whichever is larger; the laser time by this share of the layer
# table's; the power-change pause by PAUSE_TOL_REL or PAUSE_TOL_S.
RECOAT_TOL_REL, RECOAT_TOL_S = 0.05, 0.5
LASER_TOL_REL = 0.05
PAUSE_TOL_REL, PAUSE_TOL_S = 0.25, 0.5
# Layers whose table laser time is shorter than this [s] are left out of the laser-time ratio.
LASER_MIN_S = 0.1


@dataclass(frozen=True)
class MachineTiming:
    """Medians over a session's layers: ``recoat_s`` (t_recoated - t_exposed) [s],
    ``laser_ratio`` (t_exposed - t_start over the layer table's laser time) [1], ``pause_s``
    (the gap between a layer's end and the next one's start before a power change, less the
    gap before the others) [s] or None without power changes."""

    layers: int
    recoat_s: float
    laser_ratio: float | None
    pause_s: float | None
    pause_layers: int


def table_laser_s(exposure_s: dict[str, np.ndarray], support_exposure_s: dict[str, np.ndarray],
                  n_plate_layers: int) -> np.ndarray:
    """Laser time of each plate layer by the layer table [s], (n_plate_layers,): every part's
    exposure and its supports' in the layers it has."""
    total = np.zeros(n_plate_layers)
    for p, te in exposure_s.items():
        n = min(len(te), n_plate_layers)
        total[:n] += np.asarray(te[:n], float) + np.asarray(support_exposure_s.get(p, np.zeros(n))[:n], float)
    return total


def machine_timing(layers: dict[str, np.ndarray], laser_s: np.ndarray, first: int = 1, changed=None,
                   resumed_after=()) -> MachineTiming | None:
    """The machine's timing over the journal's plate layers from ``first`` (``layers``: the
    journal's ``layers`` table as columns), against the layer table's laser time ``laser_s``
    (n_plate_layers,) [s]; None with fewer than MIN_LAYERS layers. ``changed`` (n,) bool: the
    layers whose power changed (default: the journal's ``power_changed``, the machine's report);
    ``resumed_after``: layers after which a session ended, whose gap to the next is not a pause."""
    k = np.asarray(layers["layer"], int)
    t0, t1, t2, t3 = (np.asarray(layers[c], float) for c in ("t_start_s", "t_exposed_s", "t_recoated_s", "t_end_s"))
    mine = (k >= first) & np.isfinite(t0) & np.isfinite(t1) & np.isfinite(t2)
    if mine.sum() < MIN_LAYERS:
        return None
    expected = laser_s[np.clip(k - 1, 0, len(laser_s) - 1)]
    long_enough = mine & (expected >= LASER_MIN_S) & (k <= len(laser_s))
    ratio = float(np.median((t1 - t0)[long_enough] / expected[long_enough])) if long_enough.any() else None
    # The gap before layer k: from layer k - 1's end to layer k's start, both of this session.
    gap = np.full(len(k), np.nan)
    gap[1:] = t0[1:] - t3[:-1]
    gap[1:][(k[1:] != k[:-1] + 1) | (k[:-1] < first) | np.isin(k[:-1], list(resumed_after))] = np.nan
    power_changed = np.asarray(layers["power_changed"] if changed is None else changed, bool)
    changed = power_changed & mine & np.isfinite(gap)
    steady = ~power_changed & mine & np.isfinite(gap)
    pause = None
    if changed.any():
        pause = float(np.median(gap[changed]) - (np.median(gap[steady]) if steady.any() else 0.0))
    return MachineTiming(int(mine.sum()), float(np.median((t2 - t1)[mine])), ratio, pause, int(changed.sum()))


def timing_warnings(t: MachineTiming, recoat_s: float, controller_pause_s: float) -> list[str]:
    """One line for each of the machine's times that the config's (what the model counts) misses."""
    out = []
    if abs(t.recoat_s - recoat_s) > max(RECOAT_TOL_S, RECOAT_TOL_REL * recoat_s):
        out.append(f"the machine's recoat took {t.recoat_s:.2f} s (median of {t.layers} layers) where "
                   f"machine.recoat_s is {recoat_s:g} s: the planning model, its fit and the plan count the "
                   "config's; set machine.recoat_s to the machine's and fit again")
    if t.laser_ratio is not None and abs(t.laser_ratio - 1.0) > LASER_TOL_REL:
        out.append(f"the machine's exposure of a layer took x{t.laser_ratio:.3f} the layer table's laser time "
                   f"(median of {t.layers} layers): the model counts the table's; slice again with the machine's "
                   "process.scan_speed_mm_per_s and process.vector_delay_s")
    if t.pause_s is not None and abs(t.pause_s - controller_pause_s) > max(PAUSE_TOL_S, PAUSE_TOL_REL * controller_pause_s):
        out.append(f"the machine paused {t.pause_s:.2f} s before a layer whose power changed (median of "
                   f"{t.pause_layers} layers) where machine.controller_pause_s is {controller_pause_s:g} s: the "
                   "plan and the model count the config's; set it to the machine's")
    return out
