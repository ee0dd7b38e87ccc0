"""The ``[slicing]`` section: the slicer's limits."""

from __future__ import annotations

from dataclasses import dataclass

from planner.config.keys import key

@dataclass(frozen=True)
class Slicing:
    """Limits of the slicer."""

    max_memory_fraction: float = key(
        0.5, "refuse meshes expected to need more than this share of free memory", 0.0, 1.0, lo_open=True
    )
