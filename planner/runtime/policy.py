"""What the run loop asks of a policy: :class:`Policy`, its :class:`Decision` for a layer, and the
names of the modes a layer is journaled with.

A policy decides each layer's power and dwell (:meth:`Policy.decide`) and is told what the
layer did (:meth:`Policy.observe`); the other hooks are optional, and the base class's do
nothing, so the loop (:mod:`planner.runtime.run`) calls every one of them on any policy. The
policies: :class:`planner.runtime.policies.Schedule` (the open-loop modes) and
:class:`planner.runtime.controller.SwitchedController` (the closed-loop ones, with the
feedback law or an MPC as its heating law).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The switched controller's modes (docs/domain.md, "The switched controller"); a schedule's
# layers are journaled with its own name ("open-loop", "static-idt", ...).
BUFFER, HEATING, COOLING = "buffer", "heating", "cooling"
MIXED = "mixed"  # a plate layer whose parts were in different modes


@dataclass
class Decision:
    """A policy's decision for one plate layer, per part: the power [W] and the mode."""

    power_w: dict[str, float]
    mode: dict[str, str]  # per part: a schedule's name, BUFFER, HEATING, COOLING, ...
    wait_for_t_ref: bool = False  # cooling: hold in snapshot cycles until every cooling part <= T_ref
    idt_s: float = 0.0  # a fixed dwell to hold (open loop); 0 for the controller
    expected_idt_s: float = 0.0  # what the plan expects (closed loop): the fallback on camera faults
    fallback: dict[str, bool] = field(default_factory=dict)
    record: dict | None = None  # the policy's record of the layer, journaled in policy_layers
    notes: list[str] = field(default_factory=list)  # warnings of the policy about the layer


class Policy:
    """The power and dwell of every layer. ``decide`` is a policy's own; every other hook has a
    default here that does nothing, for the policies that need no more."""

    name: str = ""
    # the MPC window's model ("lumped", "stack"), journaled in the meta's "mpc"; None: no window
    window: str | None = None

    def decide(self, layer: int, ilt_k: dict[str, float | None]) -> Decision:
        """Layer ``layer``'s decision from each active part's ILT before it [K] (None: unread)."""
        raise NotImplementedError

    def observe(self, layer: int, decision: Decision, snapshots: dict[str, int]) -> None:
        """After the layer: per part, the snapshots N_l until it was at or below T_ref."""

    def observe_curve(self, layer: int, readings: dict[str, tuple[list[float], list[float]]]) -> None:
        """After the layer: per part, the camera's readings after its recoat, (times [s], ILT [K])."""

    def warn_dwell(self, layer: int, idt_s: float) -> str | None:
        """After a layer that waited for T_ref, its dwell [s]: a warning about it, or None."""
        return None

    def scheduled_power_w(self) -> dict[str, np.ndarray] | None:
        """Every power the policy may ask, per part and plate layer [W] (a schedule's own), or
        None: any power in the process window (a controller)."""
        return None

    def plan(self) -> tuple[dict[str, np.ndarray], np.ndarray] | None:
        """The plan the policy builds on: the power per part and plate layer [W] and the dwell
        per plate layer [s]; None without a plan."""
        return None

    def state(self) -> dict:
        """What :meth:`restore` needs to go on after a kill (plain JSON)."""
        return {}

    def restore(self, state: dict) -> None:
        """Back to the state :meth:`state` gave."""
