"""The machine interface the run loop drives (one layer at a time, as an Aconity-class machine
is driven: pause -> change parameters -> resume, a layer counter, paused/finished states)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np


class LayerInterrupted(Exception):
    """A stop request arrived while the machine computed a layer: the layer was not finished, and
    the machine resumes from the state before it."""


class MachineError(Exception):
    """The machine reported an error, hung or vanished; the run stops cleanly."""


@dataclass(frozen=True)
class Capabilities:
    parts: tuple[str, ...]
    power_min_w: float
    power_max_w: float
    layers: dict[str, int] = field(default_factory=dict)
    name: str = "machine"
    version: str = "1"
    # True: the state blob of the journal restores the machine exactly (a simulation), so a layer
    # interrupted in its dwell can be built again on resume; False: the machine resumes by layer
    # number (a real one: a layer it has built stays built).
    resumes_from_state: bool = True


@dataclass(frozen=True)
class LayerDone:
    """Times [s since the job's start] of one layer: start, end of exposure, end of recoat."""

    layer: int
    t_start_s: float
    t_exposed_s: float
    t_recoated_s: float


@dataclass(frozen=True)
class Snapshot:
    """One camera frame: radiant temperatures (H, W) float32, or None when the frame was dropped
    (``dropped_why``: why, where the planner refused the machine's file)."""

    frame: np.ndarray | None
    time_s: float
    seq: int
    dropped_why: str | None = None


class Machine(Protocol):
    def capabilities(self) -> Capabilities: ...

    def start_job(self, first_layer: int = 1) -> None: ...

    def set_power(self, power_w: dict[str, float]) -> float:
        """Parameters for the next layer; returns the time [s] the change cost (pause/resume)."""

    def run_layer(self, interrupt: Callable[[], bool] | None = None) -> LayerDone:
        """Expose every unfinished part, recoat. A machine that computes its layer (the virtual
        one) asks ``interrupt()`` as it goes and raises :class:`LayerInterrupted` once it is
        true, the layer left unfinished; a machine that builds a real layer finishes it."""

    def hold(self, seconds: float, interrupt: Callable[[], bool] | None = None) -> bool:
        """Dwell ``seconds``; False (the dwell not held, or cut short) once ``interrupt()`` is true."""

    def snapshot(self) -> Snapshot: ...

    def now_s(self) -> float: ...

    def state(self) -> bytes | None:
        """Opaque state to resume from (None if the machine resumes by layer number itself)."""

    def restore(self, state: bytes | None, layer: int) -> None: ...

    def continue_clock(self, after_s: float) -> float:
        """After :meth:`restore`: the run's clock stood at ``after_s`` [s] (the journal's last
        layer end); a machine whose own clock starts again below it reports its times from there.
        Returns the seconds added to the machine's times (0 where its clock went on)."""

    def stop(self) -> None:
        """Laser off, job stopped; safe to call twice."""

    def laser_off_confirmed(self) -> bool:
        """After :meth:`stop`: whether the machine confirmed it (an external machine that exited,
        or did not answer ``stop``, has not: what its laser does is not known here)."""
