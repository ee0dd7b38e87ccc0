"""Regions of interest: each part's top cross-section (loops in plate mm, holes of opposite
orientation) mapped through the homography, or a polygon given in pixels, filled even-odd at
pixel centres and eroded by camera.roi_margin_px, so that no pixel mixing part and powder is read.
A Roi also carries the part's share of each pixel (its mask blurred by camera.edge_blur_px) for
rendering synthetic frames. A region outside the frame, behind the camera or too small to read
raises RoiError (docs/camera.md, "Regions of interest").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from planner.config.camera import CameraParams
from planner.errors import PlannerError
from planner.runtime.camera.homography import Homography, mm_to_px


class RoiError(PlannerError):
    """A part's region of interest cannot be read (empty, too small, outside the frame)."""


@dataclass(frozen=True, eq=False)
class Roi:
    """One part's region of interest in the frame.

    index: (n,) int64 flat pixel indices (row * width + column), sorted: the pixels read.
    footprint_px: pixels whose centre lies in the region before erosion; area_px2: the exact
    area of the projected polygon (shoelace). box (r0, r1, c0, c1) and weight (r1 - r0, c1 - c0)
    float32 in [0, 1]: the part's share of each pixel when rendering synthetic frames.
    """

    part: str
    index: np.ndarray
    footprint_px: int
    area_px2: float
    box: tuple[int, int, int, int]
    weight: np.ndarray
    width_px: int
    height_px: int
    # (m,) flat indices of the powder beside the part: RING_GAP_PX + blur + margin to that + RING_WIDTH_PX
    # pixels (Chebyshev) outside its region, inside the frame; what its reading is compared with.
    ring_index: np.ndarray | None = None

    @property
    def n_pixels(self) -> int:
        return int(self.index.size)

    def mask(self) -> np.ndarray:
        """(height, width) bool: the pixels read."""
        m = np.zeros(self.height_px * self.width_px, dtype=bool)
        m[self.index] = True
        return m.reshape(self.height_px, self.width_px)


def _as_loops(loops, part: str, unit: str) -> list[np.ndarray]:
    if isinstance(loops, np.ndarray) and loops.ndim == 2:
        loops = [loops]
    out = []
    for i, loop in enumerate(loops):
        a = np.asarray(loop, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2 or len(a) < 3:
            raise RoiError(f"camera: part {part!r}: loop {i} must be (n, 2) {unit} with n >= 3, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise RoiError(f"camera: part {part!r}: loop {i} has non-finite vertices")
        if np.array_equal(a[0], a[-1]):
            a = a[:-1]  # a closed loop repeating its first vertex
        out.append(a)
    if not out:
        raise RoiError(f"camera: part {part!r}: no cross-section loops, nothing to read")
    return out


def shoelace_area(loops: Sequence[np.ndarray]) -> float:
    """Area of loops with holes of opposite orientation: |sum of signed areas| (units^2)."""
    total = 0.0
    for a in loops:
        x, y = a[:, 0], a[:, 1]
        total += 0.5 * float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]) + x[-1] * y[0] - x[0] * y[-1])
    return abs(total)


def rasterize(loops_px: Sequence[np.ndarray], box: tuple[int, int, int, int]) -> np.ndarray:
    """Even-odd fill of pixel centres: (r1 - r0, c1 - c0) bool for rows r0..r1-1, columns c0..c1-1.

    An edge from v0 to v1 crosses the centre lines of the rows r with min(v0, v1) <= r <
    max(v0, v1) (half open, so a vertex on a line is counted once and horizontal edges never);
    each crossing toggles the parity of every pixel centre strictly to its right, and a
    cumulative sum along the row turns the toggles into crossing counts. O(edges + crossings +
    pixels), no per-pixel point-in-polygon test.
    """
    r0, r1, c0, c1 = box
    n_rows, n_cols = r1 - r0, c1 - c0
    if n_rows <= 0 or n_cols <= 0:
        return np.zeros((max(n_rows, 0), max(n_cols, 0)), dtype=bool)
    p = np.concatenate(loops_px)
    q = np.concatenate([x for a in loops_px for x in (a[1:], a[:1])])
    lo = np.maximum(np.ceil(np.minimum(p[:, 1], q[:, 1])), r0).astype(np.int64)
    hi = np.minimum(np.ceil(np.maximum(p[:, 1], q[:, 1])), r1).astype(np.int64)
    count = np.maximum(hi - lo, 0)
    e = np.repeat(np.arange(len(p)), count)
    rows = lo[e] + np.arange(e.size) - np.repeat(np.cumsum(count) - count, count)
    x = p[e, 0] + (rows - p[e, 1]) * (q[e, 0] - p[e, 0]) / (q[e, 1] - p[e, 1])
    col = np.clip(np.floor(x).astype(np.int64) + 1 - c0, 0, n_cols)
    toggles = np.bincount((rows - r0) * (n_cols + 1) + col, minlength=n_rows * (n_cols + 1))
    counts = np.cumsum(toggles.reshape(n_rows, n_cols + 1)[:, :n_cols], axis=1)
    return (counts & 1).astype(bool)


def _box_count(mask: np.ndarray, radius: int) -> np.ndarray:
    """Pixels set in the (2 radius + 1)^2 window around each pixel (outside counts as unset),
    exact integers from a summed-area table."""
    k = 2 * radius + 1
    n_rows, n_cols = mask.shape
    table = np.zeros((n_rows + k, n_cols + k), dtype=np.int32)
    table[radius + 1:radius + 1 + n_rows, radius + 1:radius + 1 + n_cols] = mask
    np.cumsum(table, axis=0, out=table)
    np.cumsum(table, axis=1, out=table)
    return table[k:, k:] - table[:-k, k:] - table[k:, :-k] + table[:-k, :-k]


def roi_from_pixels(part: str, loops_px, params: CameraParams = CameraParams()) -> Roi:
    """A part's ROI from its region in pixel coordinates ((n, 2) u, v loops, even-odd)."""
    loops = _as_loops(loops_px, part, "px")
    w_px, h_px = params.width_px, params.height_px
    allv = np.concatenate(loops)
    umin, vmin = allv.min(axis=0)
    umax, vmax = allv.max(axis=0)
    if umin < -0.5 or vmin < -0.5 or umax > w_px - 0.5 or vmax > h_px - 0.5:
        raise RoiError(
            f"camera: part {part!r}: its region spans pixels u {umin:.1f}..{umax:.1f}, v {vmin:.1f}..{vmax:.1f}, "
            f"not inside the {w_px} x {h_px} frame (check the part's position and camera.fov_half_mm / camera.homography)"
        )
    blur, margin = params.edge_blur_px, params.roi_margin_px
    # The box holds every pixel centre inside the region plus the blur's reach, clipped to the frame.
    r0 = max(0, math.ceil(vmin) - blur)
    r1 = min(h_px, math.floor(vmax) + 1 + blur)
    c0 = max(0, math.ceil(umin) - blur)
    c1 = min(w_px, math.floor(umax) + 1 + blur)
    inside = rasterize(loops, (r0, r1, c0, c1))
    footprint = int(inside.sum())
    # Chebyshev erosion: a pixel is read only if every pixel within `margin` of it is inside,
    # so with margin >= edge_blur_px no read pixel is mixed with powder in a synthetic frame.
    core = _box_count(inside, margin) == (2 * margin + 1) ** 2 if margin > 0 else inside
    rows, cols = np.nonzero(core)
    index = np.sort((rows + r0) * w_px + (cols + c0)).astype(np.int64)
    area_px2 = shoelace_area(loops)
    if index.size < params.roi_min_pixels:
        raise RoiError(
            f"camera: part {part!r}: region of interest has {index.size} pixels after eroding "
            f"{margin} px at its edges ({footprint} px before, {area_px2:.1f} px^2 projected); need at least "
            f"camera.roi_min_pixels = {params.roi_min_pixels}"
        )
    # The part's share of each pixel for rendering: a (2 blur + 1)^2 box average of the mask
    # (the optics' blur and pixels that straddle the edge); exactly 1 where fully inside.
    weight = (_box_count(inside, blur) / np.float32((2 * blur + 1) ** 2)).astype(np.float32)
    index.setflags(write=False)
    weight.setflags(write=False)
    ring = _ring(loops, blur + margin + RING_GAP_PX, RING_WIDTH_PX, vmin, vmax, umin, umax, w_px, h_px)
    return Roi(part, index, footprint, area_px2, (r0, r1, c0, c1), weight, w_px, h_px, ring)


# The ring of powder a reading is compared with: from this many pixels beyond the blur and the
# ROI's margin, this many wide (Chebyshev distance from the part's pixels).
RING_GAP_PX, RING_WIDTH_PX = 2, 3


def _ring(loops, gap: int, width: int, vmin, vmax, umin, umax, w_px: int, h_px: int) -> np.ndarray:
    """Flat indices of the pixels more than ``gap`` and at most ``gap + width`` pixels
    (Chebyshev) from the region's pixel centres, clipped to the frame."""
    reach = gap + width
    r0, r1 = max(0, math.ceil(vmin) - reach), min(h_px, math.floor(vmax) + 1 + reach)
    c0, c1 = max(0, math.ceil(umin) - reach), min(w_px, math.floor(umax) + 1 + reach)
    inside = rasterize(loops, (r0, r1, c0, c1))
    ring = (_box_count(inside, reach) > 0) & ~(_box_count(inside, gap) > 0)
    rows, cols = np.nonzero(ring)
    out = np.sort((rows + r0) * w_px + (cols + c0)).astype(np.int64)
    out.setflags(write=False)
    return out


def roi_from_section(part: str, loops_mm, hom: Homography, params: CameraParams = CameraParams()) -> Roi:
    """A part's ROI from its top cross-section: (n, 2) plate x, y [mm] loops (holes of the
    opposite orientation, filled even-odd), mapped through the homography. Straight edges stay
    straight under a homography, so mapping the vertices maps the polygon exactly."""
    loops = _as_loops(loops_mm, part, "mm")
    px = [mm_to_px(hom, a) for a in loops]
    if any(np.isnan(a).any() for a in px):
        raise RoiError(f"camera: part {part!r}: its section lies (partly) behind the camera; check camera.homography")
    return roi_from_pixels(part, px, params)


def rois_from_sections(sections: Mapping[str, Sequence[np.ndarray]], hom: Homography,
                       params: CameraParams = CameraParams(),
                       pixel_polygons: Mapping[str, Sequence[np.ndarray]] | None = None) -> tuple[Roi, ...]:
    """ROIs of several parts, {part: loops in mm}; a part in ``pixel_polygons`` ({part: loops
    in px}, from the config) uses that region instead of its section."""
    pixel_polygons = pixel_polygons or {}
    return tuple(
        roi_from_pixels(part, pixel_polygons[part], params) if part in pixel_polygons
        else roi_from_section(part, loops, hom, params)
        for part, loops in sections.items()
    )
