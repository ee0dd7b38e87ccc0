"""The ``[supports]`` section: breakaway line supports."""

from __future__ import annotations

from dataclasses import dataclass

from planner.config.keys import key

@dataclass(frozen=True)
class Supports:
    """Breakaway line supports (docs/domain.md, "Test geometries")."""

    # Walls or gaps near 0 would fill the area under an overhang with ever more walls.
    wall_mm: float = key(0.4, "thickness of one support wall", 0.01, 10.0,
                         why="line supports have walls of 0.05..1 mm")
    gap_mm: float = key(0.8, "free gap between neighbouring walls", 0.01, 50.0,
                        why="line supports have gaps of 0.2..2 mm")
    overhang_deg: float = key(
        50.0, "faces flatter than this (from the horizontal) get supports", 0.0, 90.0, lo_open=True
    )
    edge_gap_mm: float = key(
        0.4, "gap left where regions under differently oriented faces meet", 0.0, 10.0
    )
