"""Camera faults injected into the virtual machine's frames, for tests and for `planner machine
serve --camera-fault`: chosen snapshots of a build become dropped, NaN, inf, dead-pixel,
saturated or late frames, deterministically for a seed and on a copy, so that the reader's fault
handling (planner.runtime.camera.reading) is tried on the frames a faulty camera would send
(docs/camera.md, "Reading ILT and faults").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

FAULT_KINDS = ("dropped", "nan", "inf", "dead", "saturated", "late")


@dataclass(frozen=True)
class FaultInjector:
    """Turns chosen snapshots into faulty frames, deterministically.

    faults: {snapshot index: kind}, kinds in FAULT_KINDS; the index is the caller's running
    count of snapshots in the build. "nan" / "inf" set ``bad_fraction`` of the pixels to NaN /
    +-inf; "dead" sticks ``bad_fraction`` of them, half at 0 and half at ``stuck_k``;
    "saturated" sets the whole frame to ``range_max_k`` (a reflection, a wrong aperture);
    "late" moves the time stamp back by ``late_by_s``; "dropped" returns no frame.
    """

    faults: Mapping[int, str]
    seed: int = 0
    bad_fraction: float = 0.2
    stuck_k: float = 323.15
    late_by_s: float = 5.0
    range_max_k: float = 773.15

    def __post_init__(self):
        bad = {i: k for i, k in self.faults.items() if k not in FAULT_KINDS}
        if bad:
            raise ValueError(f"unknown fault kinds {bad}; known: {', '.join(FAULT_KINDS)}")

    def apply(self, index: int, frame: np.ndarray | None, time_s: float) -> tuple[np.ndarray | None, float]:
        """The frame and time stamp of snapshot ``index`` after its fault (a copy if changed)."""
        kind = self.faults.get(index)
        if kind is None or frame is None:
            return frame, time_s
        if kind == "dropped":
            return None, time_s
        if kind == "late":
            return frame, time_s - self.late_by_s
        frame = np.array(frame, dtype=np.float32, copy=True)
        if kind == "saturated":
            frame.fill(self.range_max_k)
            return frame, time_s
        rng = np.random.default_rng([self.seed, index])
        flat = frame.reshape(-1)
        pick = rng.random(flat.size) < self.bad_fraction
        if kind == "nan":
            flat[pick] = np.nan
        elif kind == "inf":
            flat[pick] = np.where(rng.random(int(pick.sum())) < 0.5, np.inf, -np.inf)
        else:  # dead
            flat[pick] = np.where(rng.random(int(pick.sum())) < 0.5, 0.0, self.stuck_k)
        return frame, time_s
