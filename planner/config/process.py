"""The ``[process]`` section: the scan strategy and the process window."""

from __future__ import annotations

from dataclasses import dataclass

from planner.config.keys import key

MAX_POWER_W = 20000.0  # one LPBF laser delivers up to a few kW
_POWER_WHY = "an LPBF laser delivers up to a few kW"


@dataclass(frozen=True)
class Process:
    """Scan strategy and process window (docs/domain.md, "Process parameters")."""

    layer_thickness_mm: float = key(0.03, "powder layer thickness", 0.0, 1.0, lo_open=True)
    hatch_spacing_mm: float = key(0.1, "distance between hatch vectors", 0.001, 10.0,
                                  why="LPBF hatches are 0.02..0.5 mm apart (a spacing near 0 fills a layer with vectors)")
    hatch_angle_deg: float = key(0.0, "hatch angle of layer 1", -360.0, 360.0)
    hatch_rotation_deg: float = key(90.0, "hatch angle added each layer", -360.0, 360.0)
    # Every exposure time is a length over this speed: 1e-300 made a layer of 1e300 s (a run at full
    # CPU for an hour), 1e300 one of no time and no energy (issue 18).
    scan_speed_mm_per_s: float = key(800.0, "scan speed v (hatch and contour)", 1.0, 20000.0,
                                     why="LPBF scanners move the spot at 10..15000 mm/s")
    contour_passes: int = key(1, "contour scans around each loop per layer", 0, 10)
    vector_delay_s: float = key(0.0, "extra time per vector (jump, skywriting)", 0.0, 1.0)
    power_nominal_w: float = key(150.0, "nominal laser power", 0.0, MAX_POWER_W, lo_open=True, why=_POWER_WHY)
    power_min_w: float = key(140.0, "process window, lower bound P_low", 0.0, MAX_POWER_W, lo_open=True, why=_POWER_WHY)
    power_max_w: float = key(200.0, "process window, upper bound P_high", 0.0, MAX_POWER_W, lo_open=True, why=_POWER_WHY)
    support_power_w: float = key(150.0, "fixed laser power on supports", 0.0, MAX_POWER_W, lo_open=True, why=_POWER_WHY)
