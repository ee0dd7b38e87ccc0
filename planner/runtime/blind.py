"""Camera loss: what a run does when the camera stops reading the parts (issue 18, row 4).

A warning per layer is not enough when the camera is gone for good: the controller acts on
nothing and the build goes on blind. After ``camera_loss_layers`` layers in a row in which a
part the camera can see (its region of interest is readable) got no usable reading, the run
either stops (``stop``: the journal is intact and ``--resume`` continues once the camera reads
again) or goes on with the plan (``plan``): each part the plan's power, the plate the plan's
dwell, until a layer is read again and the controller takes over. Parts whose region of
interest is too small to read at all are a known blind spot (a warning at the end), not a loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planner.errors import PlannerError

ACTIONS = ("stop", "plan")
BLIND = "blind"  # the mode journaled for a layer built on the plan because the camera was lost


class CameraLost(Exception):
    """The camera read none of ``parts`` in the last ``layers`` layers; the run stops."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


@dataclass
class CameraLoss:
    """The count of layers in a row without a reading, and the action after ``limit`` of them.

    ``plan``: per part the power [W] of every plate layer and the plate's dwell [s] per layer,
    built in the layers the camera is lost (None for the open-loop schedules, which are their
    own plan: their decisions are kept).
    """

    limit: int = 5
    action: str = "stop"
    plan: tuple[dict[str, np.ndarray], np.ndarray] | None = None
    streak: int = 0
    first_blind: int | None = field(default=None)

    def __post_init__(self):
        if self.action not in ACTIONS:
            raise PlannerError(f"--on-camera-loss {self.action}: expected one of {', '.join(ACTIONS)}")

    @property
    def lost(self) -> bool:
        return self.streak >= self.limit

    def decide(self, layer: int, decision):
        """The policy's decision, or with the camera lost and a plan to follow, the plan's."""
        if not self.lost or self.action != "plan" or self.plan is None:
            return decision
        power, idt = self.plan
        row = min(layer, len(idt)) - 1
        decision.power_w = {p: float(v[min(layer, len(v)) - 1]) for p, v in power.items()}
        decision.mode = {p: BLIND for p in decision.mode}
        decision.wait_for_t_ref = False
        decision.idt_s = float(idt[row])
        decision.notes.append(f"camera lost for {self.streak} layers: the plan's power and dwell "
                              f"({decision.idt_s:.1f} s), not the controller's")
        return decision

    def after_layer(self, layer: int, rec, seen: list[str]) -> str | None:
        """Count layer ``layer`` (its journal record ``rec``) for the parts ``seen`` (those whose
        region of interest can be read). Returns why the run stops, with ``stop`` once the limit
        is reached (after the layer is committed), else None."""
        blind = [p for p in seen if not any(part == p and ilt is not None and not fault
                                            for _, part, _, ilt, fault in rec.snapshots)]
        if not blind:
            if self.lost:
                rec.warn(rec.t_end_s, f"the camera reads again after {self.streak} blind layers: the controller "
                                      "takes over")
            self.streak = 0
            self.first_blind = None
            return None
        if self.streak == 0:
            self.first_blind = layer
        self.streak += 1
        if self.streak != self.limit:
            return None
        faults = sorted({fault for _, part, _, _, fault in rec.snapshots if part in blind and fault})
        what = (f"the camera read no ILT of {', '.join(blind)} in {self.limit} layers in a row "
                f"({self.first_blind}..{layer}: {', '.join(faults) or 'no reading'})")
        if rec.camera_fault:  # the reading's own words: why the frame was dropped, which pixels failed
            what += f"; last reading: {rec.camera_fault}"
        if self.action == "stop":
            rec.events.append((rec.t_end_s, "error", f"{what}: run stopped (--on-camera-loss stop)"))
            return what
        rec.warn(rec.t_end_s, f"{what}: building on the plan (--on-camera-loss plan) until it reads again")
        return None

    def state(self) -> dict:
        return {"camera_loss": {"streak": self.streak, "first_blind": self.first_blind}}

    def restore(self, state: dict) -> None:
        got = state.get("camera_loss") or {}
        self.streak = int(got.get("streak", 0))
        self.first_blind = got.get("first_blind")
        if self.action == "stop" and self.lost:  # the resume after that stop: the camera gets its layers again
            self.streak, self.first_blind = 0, None
