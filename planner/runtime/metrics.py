"""Run metrics in the paper's form (docs/domain.md, "The paper's results").

A layer is "within 1 %" when |ILT - T_ref| / T_ref <= 0.01 with temperatures in kelvin;
the rise time is the first layer that is within 1 %. Layers count from 1.
"""

from __future__ import annotations

import numpy as np

from planner.runtime.journal import Journal
from planner.runtime.policy import COOLING, HEATING
from planner.tracking import WITHIN_REL, within_band

WITHIN = WITHIN_REL


def part_metrics(layer: np.ndarray, ilt_k: np.ndarray, t_ref_k: float, mode: np.ndarray, power_w: np.ndarray,
                 power_max_w: float) -> dict:
    """Metrics of one part from its journal columns (arrays over its layers, in order)."""
    within = within_band(ilt_k, t_ref_k)
    rise = int(layer[np.argmax(within)]) if within.any() else None
    after = layer >= rise if rise is not None else np.zeros(len(layer), bool)
    # After the rise, layers the window cannot hold up: the layer before was already at P_high.
    prev_high = np.zeros(len(layer), bool)
    prev_high[1:] = power_w[:-1] >= power_max_w - 1e-6
    unsaturated = after & ~prev_high
    return {
        "layers_within_1pct": int(within.sum()),
        "rise_time_layers": rise,
        "heating_layers": int(np.sum(mode == HEATING)),
        "cooling_layers": int(np.sum(mode == COOLING)),
        "max_ilt_k": float(np.nanmax(ilt_k)) if np.isfinite(ilt_k).any() else None,
        "max_overshoot_pct": float(100 * np.nanmax((ilt_k - t_ref_k) / t_ref_k)) if np.isfinite(ilt_k).any() else None,
        "unsaturated_after_rise": int(unsaturated.sum()),
        "unsaturated_within_1pct_pct": float(100 * np.mean(within[unsaturated])) if unsaturated.any() else None,
    }


def run_metrics(journal: Journal) -> dict:
    meta = journal.meta()
    layers = journal.layers()
    out_parts = {}
    energy = 0.0
    read = _read_layers(journal)
    for part in meta["parts"]:
        pl = journal.part_layers(part)
        if len(pl.get("layer", [])) == 0:
            continue
        m = part_metrics(pl["layer"].astype(int), pl["ilt_k"], meta["t_ref_k"][part], pl["mode"], pl["power_w"],
                         meta["power_max_w"])
        m["energy_kj"] = float(np.sum(pl["energy_j"]) / 1000)
        # Blind: no usable camera reading of the part after the layer's recoat (a fault on every try).
        m["blind_layers"] = int(sum(1 for k in pl["layer"].astype(int) if (int(k), part) not in read))
        m["camera_lost_layers"] = int(np.sum(pl["mode"] == "blind"))
        energy += m["energy_kj"]
        out_parts[part] = m
    n = len(layers.get("layer", []))
    total_idt = float(np.sum(layers["idt_s"])) if n else 0.0
    build_s = float(layers["t_end_s"][-1]) if n else 0.0
    # Between one layer's end (its dwell included) and the next layer's exposure the part waits
    # as in a dwell: the machine's power-change pauses (and any call latency).
    pause_s = float(np.sum(np.maximum(layers["t_start_s"][1:] - layers["t_end_s"][:-1], 0.0))) if n > 1 else 0.0
    first = next(iter(out_parts.values()), {})
    summary = {
        "layers": n,
        "total_idt_min": total_idt / 60,
        "pause_min": pause_s / 60,
        "power_changes": int(np.sum(layers["power_changed"])) if n else 0,
        "energy_kj": energy,
        "build_time_h": build_s / 3600,
        "heating_layers": int(np.sum(layers["mode"] == HEATING)) if n else 0,
        "cooling_layers": int(np.sum(layers["mode"] == COOLING)) if n else 0,
        "within_1pct_unit": "relative error of the ILT in kelvin: |T - T_ref| / T_ref <= 0.01",
    }
    # The single-part headline figures, as the paper's table (the plate's worst part if several).
    if out_parts:
        summary["layers_within_1pct"] = min(p["layers_within_1pct"] for p in out_parts.values())
        rises = [p["rise_time_layers"] for p in out_parts.values()]
        summary["rise_time_layers"] = None if any(r is None for r in rises) else max(rises)
        seen = [p["max_ilt_k"] for p in out_parts.values() if p["max_ilt_k"] is not None]
        summary["max_ilt_k"] = max(seen) if seen else None  # None: the camera never read a part
        summary["blind_layers"] = max(p["blind_layers"] for p in out_parts.values())
        summary["camera_lost_layers"] = max(p["camera_lost_layers"] for p in out_parts.values())
    summary["parts"] = out_parts
    del first
    return summary


def _read_layers(journal: Journal) -> set[tuple[int, str]]:
    """(layer, part) of every layer in which the camera read the part (a reading without fault)."""
    snaps = journal.snapshots()
    if len(snaps.get("layer", [])) == 0:
        return set()
    ok = np.array([not f for f in snaps["fault"]]) & np.array([v is not None and np.isfinite(v) for v in snaps["ilt_k"]])
    return {(int(k), str(p)) for k, p in zip(snaps["layer"][ok], snaps["part"][ok])}


def mpc_law_layers(journal: Journal) -> dict[str, tuple[int, int]]:
    """Per part of an MPC run: (heating layers the feedback law heated because the model's
    offset was above --mpc-max-offset, all its heating layers), from the policy records' ``law``."""
    records = journal.policy_layers()
    out = {}
    for part in journal.meta()["parts"]:
        pl = journal.part_layers(part)
        heating = [int(k) for k, m in zip(pl["layer"], pl["mode"]) if m == HEATING]
        out[part] = (sum(part in records.get(k, {}).get("law", ()) for k in heating), len(heating))
    return out
