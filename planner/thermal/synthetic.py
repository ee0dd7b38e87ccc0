"""A closed-form stand-in for the converging/diverging "totem" (docs/domain.md, "Test geometries").

Used by the tests, the benchmark and the provisional default model until the sliced STL of
``examples/stl`` and the virtual machine exist. It is NOT the paper's part: the paper gives the
overhang angles (52, 50, 48 deg diverging; 130, 120 deg converging), the height (30 mm, 1000
layers at 30 um), the 0.4 mm bottom connection and >= 10 mm^2 within 100 layers, but not the
heights of the sections; those below are our choice, made so that the largest sections take
3..5 s to expose at the paper's scan parameters, as the paper reports (docs/domain.md, "The
switched controller").

A square section of side s(z) [mm]; an overhang angle theta (from the plate, measured inside
the part: < 90 deg diverging, > 90 deg converging) moves each face by 1/tan(theta) per mm of
height, so ds/dz = 2 / tan(theta).
"""

from __future__ import annotations

import math

import numpy as np

from planner.artefacts.layers import LayerTable

# (z_from_mm, z_to_mm, overhang angle deg)
TOTEM_SECTIONS: tuple[tuple[float, float, float], ...] = (
    (0.0, 10.0, 52.0),
    (10.0, 15.0, 130.0),
    (15.0, 20.0, 50.0),
    (20.0, 25.0, 120.0),
    (25.0, 30.0, 48.0),
)
TOTEM_BOTTOM_SIDE_MM = 0.4


def totem_side_mm(z_mm) -> np.ndarray:
    """Side of the square section [mm] at heights z_mm [mm] (array), piecewise linear."""
    z = np.asarray(z_mm, dtype=float)
    side = np.full(z.shape, TOTEM_BOTTOM_SIDE_MM)
    for z0, z1, theta in TOTEM_SECTIONS:
        rate = 2.0 / math.tan(math.radians(theta))
        side = side + rate * np.clip(z - z0, 0.0, z1 - z0)
    return side


def totem_area_mm2(n_layers: int = 1000, layer_mm: float = 0.03) -> np.ndarray:
    """Section area [mm^2] of layers 1..n_layers, sliced at mid-layer z = (k - 1/2) t."""
    z = (np.arange(1, n_layers + 1) - 0.5) * layer_mm
    return totem_side_mm(z) ** 2


def square_layer_table(
    area_mm2,
    part: str = "totem",
    layer_mm: float = 0.03,
    hatch_spacing_mm: float = 0.1,
    scan_speed_mm_per_s: float = 800.0,
    power_w: float = 150.0,
) -> LayerTable:
    """A layer table for square sections of the given areas [mm^2] (one contour, straight hatch).

    Exposure = (area / hatch spacing + perimeter) / v: the slicer's definition without vector
    delays. Supports are absent (zero columns).
    """
    area = np.asarray(area_mm2, dtype=float)
    n = area.size
    side = np.sqrt(area)
    contour = 4.0 * side
    hatch = area / hatch_spacing_mm
    length = hatch + contour
    zeros = np.zeros(n)
    return LayerTable(
        part=np.array([part] * n, dtype=object),
        layer=np.arange(1, n + 1, dtype=np.int64),
        z_mm=(np.arange(1, n + 1) - 0.5) * layer_mm,
        area_mm2=area,
        contour_mm=contour,
        contours=np.ones(n, dtype=np.int64),
        hatch_mm=hatch,
        hatch_vectors=np.maximum(1, np.round(side / hatch_spacing_mm)).astype(np.int64),
        hatch_angle_deg=(90.0 * np.arange(n)) % 180.0,
        exposure_s=length / scan_speed_mm_per_s,
        energy_j=power_w / scan_speed_mm_per_s * length,
        support_area_mm2=zeros.copy(),
        support_contour_mm=zeros.copy(),
        support_hatch_mm=zeros.copy(),
        support_hatch_vectors=np.zeros(n, dtype=np.int64),
        support_exposure_s=zeros.copy(),
        support_energy_j=zeros.copy(),
    )


def totem_table(n_layers: int = 1000, part: str = "totem") -> LayerTable:
    """The synthetic totem's layer table at the paper's scan parameters."""
    return square_layer_table(totem_area_mm2(n_layers), part=part)
