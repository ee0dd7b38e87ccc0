"""Open-loop builds on the virtual plate: given powers and dwells, what ILT does each layer see?

The same :class:`VirtualPlate` a runtime drives, driven here by a fixed schedule (no second copy
of the physics). Per layer k: read every part's surface (the camera's ILT before the layer),
expose each part's layer k in order at its power, recoat, read the pre-dwell temperature, dwell
idt_s[k] (optionally in snapshot cycles), pause if a power changed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from planner.artefacts.layers import LayerTable
from planner.config.virtual import VirtualParams
from planner.errors import PlannerError
from planner.runtime.virtual.plate import VirtualPlate


@dataclass(frozen=True)
class OpenLoopRun:
    """Per part, arrays over that part's layers 1..n (K, s, W).

    ilt_k[k-1]: surface temperature just before layer k starts (the camera's ILT; for the part
    exposed first it is also the temperature just before its own exposure). pre_idt_k[k-1]:
    after layer k's recoat, before its dwell. time_s[k-1]: when ilt_k was read (layer start).
    ilt_end_k: the reading after the last layer's dwell (the ILT a layer n+1 would see).
    """

    layer: dict[str, np.ndarray]
    ilt_k: dict[str, np.ndarray]
    pre_idt_k: dict[str, np.ndarray]
    time_s: dict[str, np.ndarray]
    power_w: dict[str, np.ndarray]
    idt_s: np.ndarray
    ilt_end_k: dict[str, float]
    build_time_s: float


def _per_layer(value, n: int, what: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy() if np.ndim(value) == 0 else np.asarray(value, float)
    if arr.shape != (n,):
        raise PlannerError(f"simulate_open_loop: {what} has {arr.size} values for {n} layers")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise PlannerError(f"simulate_open_loop: {what} must be finite and >= 0")
    return arr


def simulate_open_loop(
    table: LayerTable,
    params: VirtualParams | None = None,
    power_w: Mapping[str, Sequence[float]] | float = 150.0,
    idt_s: Sequence[float] | float = 0.0,
    seed: int = 0,
    *,
    order: Sequence[str] | None = None,
    support_power_w: float = 150.0,
    snapshot_s: float | None = None,
    pause_s: float = 0.0,
    plate: VirtualPlate | None = None,
) -> OpenLoopRun:
    """Build every part of ``table`` with a fixed schedule on a fresh :class:`VirtualPlate`.

    power_w: per part an array over its layers [W] (or one number for all). idt_s: dwell after
    each plate layer's recoat [s], shape (n_plate_layers,) or a number. snapshot_s: split each
    dwell into waits of this length (as the cooling mode's snapshot cycles do; the result is the
    same up to time stepping). pause_s: added after the recoat of any layer whose next power
    differs from this one's (the machine's controller pause). ``plate``: continue on this plate
    instead of a fresh one (it must be at the start of a layer).
    """
    params = params or VirtualParams()
    vp = plate if plate is not None else VirtualPlate(table, params, seed)
    parts = list(order) if order is not None else vp.parts
    n_of = {q: vp.n_layers(q) for q in vp.parts}
    n_plate = max(n_of.values())
    powers = {}
    for q in vp.parts:
        given = power_w if isinstance(power_w, (int, float)) else power_w.get(q)
        if given is None:
            raise PlannerError(f"simulate_open_loop: no power for part {q}")
        powers[q] = _per_layer(given, n_of[q], f"power_w[{q}]")
    idt = _per_layer(idt_s, n_plate, "idt_s")
    if snapshot_s is not None and not snapshot_s > 0.0:
        raise PlannerError("simulate_open_loop: snapshot_s must be > 0")
    ilt = {q: np.full(n_of[q], np.nan) for q in vp.parts}
    pre = {q: np.full(n_of[q], np.nan) for q in vp.parts}
    stamp = {q: np.full(n_of[q], np.nan) for q in vp.parts}
    start = vp.time_s
    first = min(vp.layers_done(q) for q in vp.parts)
    for k in range(first, n_plate):  # 0-based plate layer
        active = [q for q in parts if k < n_of[q]]
        for q in active:
            ilt[q][k] = vp.surface_k(q)
            stamp[q][k] = vp.time_s
        for q in active:
            vp.expose(q, float(powers[q][k]), support_power_w)
        after = vp.recoat()
        for q in active:
            pre[q][k] = after[q]
        if pause_s > 0.0 and any(k + 1 < n_of[q] and powers[q][k + 1] != powers[q][k] for q in active):
            vp.wait(pause_s)
        dwell = float(idt[k])
        if snapshot_s is None:
            vp.wait(dwell)
        else:
            cycles = int(dwell // snapshot_s)
            for _ in range(cycles):
                vp.wait(snapshot_s)
                vp.surface_k()
            vp.wait(dwell - cycles * snapshot_s)
    end = {q: vp.surface_k(q) for q in vp.parts}
    return OpenLoopRun(
        layer={q: np.arange(1, n_of[q] + 1) for q in vp.parts},
        ilt_k=ilt,
        pre_idt_k=pre,
        time_s=stamp,
        power_w=powers,
        idt_s=idt,
        ilt_end_k=end,
        build_time_s=vp.time_s - start,
    )
