"""Open-loop policies: a fixed schedule of power and dwell per layer."""

from __future__ import annotations

import numpy as np

from planner.runtime.policy import Decision, Policy


class Schedule(Policy):
    """``uncontrolled`` (nominal power, no dwell), ``static-idt`` (nominal power, a fixed dwell),
    ``open-loop`` (the plan as it is), ``excite`` (a PRBS of the power in the window)."""

    def __init__(self, name: str, parts: list[str], power_w: dict[str, np.ndarray], idt_s: np.ndarray):
        self.name = name
        self.parts = parts
        self.power_w = power_w  # per part, (n_plate_layers,)
        self.idt_s = idt_s  # (n_plate_layers,)

    def decide(self, layer: int, ilt_k) -> Decision:
        k = layer - 1
        return Decision(
            power_w={p: float(self.power_w[p][k]) for p in self.parts},
            mode={p: self.name for p in self.parts},
            idt_s=float(self.idt_s[k]),
        )

    def scheduled_power_w(self) -> dict[str, np.ndarray]:
        return self.power_w


def prbs(n_layers: int, seed: int, low_w: float, high_w: float, min_hold: int = 3, max_hold: int = 12,
         start: int = 1) -> np.ndarray:
    """A pseudo-random binary sequence between two powers, held 3..12 layers at a time (the
    hold lengths excite the layer-to-layer dynamics, whose time constant is a few layers)."""
    rng = np.random.default_rng([seed, 0xE1C])
    out = np.empty(n_layers)
    out[:start] = 0.5 * (low_w + high_w)
    k, level = start, bool(rng.integers(2))
    while k < n_layers:
        hold = int(rng.integers(min_hold, max_hold + 1))
        out[k:k + hold] = high_w if level else low_w
        level = not level
        k += hold
    return out
