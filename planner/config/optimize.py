"""The ``[optimize]`` section: the feed-forward plan's objective and solver limits."""

from __future__ import annotations

from dataclasses import dataclass

from planner.config.bounds import BUILD_T_MAX_K, BUILD_T_MIN_K, BUILD_T_WHY
from planner.config.keys import key

@dataclass(frozen=True)
class Optimize:
    """The feed-forward plan (planner optimize): objective weights and solver limits."""

    t_ref_k: float = key(923.15, "reference ILT (650 C, the totem's); --t-ref overrides", BUILD_T_MIN_K, BUILD_T_MAX_K,
                         why=BUILD_T_WHY)
    buffer_layers: int = key(100, "first layers at nominal power, no dwell, not tracked", 0, 100000)
    weight_track: float = key(1.0, "weight of (ILT error / 1 %)^2 per tracked layer", 0.0, None)
    weight_idt_per_s: float = key(1e-2, "weight of each second of dwell", 0.0, None)
    weight_energy_per_kj: float = key(1e-3, "weight of each kJ of laser energy", 0.0, None)
    weight_dpower: float = key(1e-4, "weight of (power change between layers / 10 W)^2", 0.0, None)
    max_iter: int = key(300, "IPOPT iteration limit", 1, 100000)
    time_limit_s: float = key(120.0, "wall-clock limit of one solve", 0.0, None, lo_open=True)
