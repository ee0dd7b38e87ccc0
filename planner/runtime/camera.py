"""The thermal camera: geometry, regions of interest, calibration, synthetic frames, reading ILT.

What the runtime needs from a camera (docs/domain.md, "The camera"; docs/camera.md): each part's ILT
is the mean of the calibrated signal over its region of interest (ROI) in a frame taken after
recoating, i.e. through a fresh powder layer.

- Geometry: a homography from the working plane [mm] to pixels of the 512 x 384 quarter frame.
  The platform descends one layer per layer, so every layer's top surface lies in the same
  plane (the powder bed's surface, z = 0 here, x and y in plate coordinates); the homography
  of that plane is exact for every layer, not an approximation that worsens with build height.
- ROIs: each part's top cross-section mapped to pixels, rasterised even-odd at pixel centres,
  eroded by a margin so that edge pixels (part and powder mixed) are not read.
- Calibration: radiant temperature (emissivity 1, what the camera reports) -> true
  temperature, linear least squares, one map for powder-covered and one for bare surfaces.
- Synthetic frames (the virtual machine's camera): radiant temperature, float32 (H, W),
  rendered through the inverse of the powder calibration, so that readers must calibrate.
- Reading: robust to dropped, late, NaN, dead-pixel and saturated frames; a fault is reported
  with its reason, never averaged into a number.

Pixel convention: pixel (row i, column j) has its centre at (u, v) = (j, i) and covers
[j - 1/2, j + 1/2] x [i - 1/2, i + 1/2]; frames are indexed frame[i, j]. Temperatures in K.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from planner.config import _key
from planner.errors import PlannerError

# --- fault codes (Reading.fault) ------------------------------------------------------------
DROPPED = "dropped"  # no frame (None)
BAD_FRAME = "bad_frame"  # not a (H, W) array of real numbers
LATE = "late"  # time stamp older than max_frame_age_s before the request
NONFINITE = "nonfinite"  # too many NaN / inf pixels in the ROI
SATURATED = "saturated"  # too many ROI pixels at the top of the range: true value unknown
DEAD = "dead_pixels"  # too many ROI pixels stuck at the floor or far off the ROI's median
FEW_PIXELS = "few_pixels"  # too few usable pixels left after the exclusions
CONSTANT = "constant"  # every pixel of the frame the same value: a placeholder or frozen image, no scene
IMPLAUSIBLE = "implausible"  # a calibrated ILT no powder bed over a heated plate has
FAULTS = (DROPPED, BAD_FRAME, LATE, NONFINITE, SATURATED, DEAD, FEW_PIXELS, CONSTANT, IMPLAUSIBLE)


MAX_FRAME_PIXELS = 2**24  # 16.8 Mpx: 64 MiB a float32 frame, 13x the largest thermal camera
MAX_NOISE_BANK_BYTES = 2**30  # the synthetic camera's float32 noise: 5 frames of the largest frame fit


class RoiError(PlannerError):
    """A part's region of interest cannot be read (empty, too small, outside the frame)."""


@dataclass(frozen=True)
class CameraParams:
    """The thermal camera (InfraTec HD800, quarter frame; docs/domain.md, "The camera"), its ROIs,
    calibration, fault thresholds, and the synthetic camera of the virtual machine."""

    # --- geometry (Kavas et al.: 74 deg to the plate, lens 42 cm from the plate centre) ------
    width_px: int = _key(512, "frame width (HD800 quarter frame)", 1, 16384,
                         why="thermal cameras have at most a few thousand pixels a side")
    height_px: int = _key(384, "frame height (HD800 quarter frame)", 1, 16384,
                          why="thermal cameras have at most a few thousand pixels a side")
    inclination_deg: float = _key(
        74.0, "angle between the optical axis and the working plane", 0.0, 90.0, lo_open=True, hi_open=True
    )
    distance_mm: float = _key(420.0, "lens centre to the aim point on the working plane", 0.0, None, lo_open=True)
    azimuth_deg: float = _key(
        270.0, "direction from the aim point to the camera, counter-clockwise from +x (270: camera at -y)",
        -360.0, 360.0,
    )
    aim_x_mm: float = _key(0.0, "aim point of the optical axis on the plate, x (plate centred on 0)")
    aim_y_mm: float = _key(0.0, "aim point of the optical axis on the plate, y")
    fov_half_mm: float = _key(
        60.0, "half side of the square around the aim point that the frame just contains", 0.0, None, lo_open=True
    )
    homography: tuple = _key(
        (), "explicit plate mm -> pixel homography, 9 numbers row-major; empty: the pinhole model above"
    )
    # --- regions of interest ---------------------------------------------------------------------
    roi_margin_px: int = _key(2, "ROI erosion at its edges (mixed part/powder pixels)", 0, 1000)
    roi_min_pixels: int = _key(9, "refuse a part whose eroded ROI has fewer pixels", 1, None)
    # --- calibration radiant -> true: T_true = gain * T_radiant + offset --------------------------
    powder_gain: float = _key(1.823, "gain of the powder-covered calibration (used for ILT)", 0.0, None, lo_open=True)
    powder_offset_k: float = _key(-234.4, "offset of the powder-covered calibration")
    bare_gain: float = _key(2.214, "gain of the bare-surface calibration", 0.0, None, lo_open=True)
    bare_offset_k: float = _key(-346.0, "offset of the bare-surface calibration")
    # --- sensor range (aperture setting 0..500 C, radiant) -------------------------------------
    range_min_k: float = _key(273.15, "bottom of the camera's range (radiant)", 0.0, None)
    range_max_k: float = _key(773.15, "top of the camera's range (radiant)", 0.0, None, lo_open=True)
    range_tolerance_k: float = _key(0.01, "a pixel this close to a range limit counts as at it", 0.0, None)
    # --- reading and faults -------------------------------------------------------------------------
    max_frame_age_s: float = _key(
        0.4, "a frame older than this before its request is late (half the 0.8 s cycle)", 0.0, None
    )
    # A frame file is read in ~1 ms; one that takes seconds is on a hung network share.
    frame_read_timeout_s: float = _key(2.0, "a frame file not read within this is dropped (a hung share)", 0.01, 60.0)
    nonfinite_fraction_max: float = _key(0.05, "NaN/inf ROI pixels ignored up to this share", 0.0, 1.0)
    dead_fraction_max: float = _key(0.05, "dead ROI pixels ignored up to this share", 0.0, 1.0)
    saturated_fraction_max: float = _key(0.01, "ROI pixels at the range top ignored up to this share", 0.0, 1.0)
    dead_outlier_sigmas: float = _key(
        8.0, "a pixel this many robust sigmas off the ROI median is dead", 0.0, None, lo_open=True
    )
    dead_sigma_floor_k: float = _key(0.25, "lower bound on the robust sigma (radiant)", 0.0, None, lo_open=True)
    # The bed lies over a heated plate in a chamber above 0 C: a colder reading is a wrong
    # calibration or a frame in other units, not a temperature.
    plausible_min_k: float = _key(273.15, "an ILT reading below this (true) is implausible, a fault", 0.0, None)
    # --- synthetic camera (virtual machine only) -------------------------------------------------
    noise_k: float = _key(0.75, "per-pixel Gaussian noise, radiant (half the +-1.5 K accuracy)", 0.0, None)
    powder_gradient_k_per_mm: float = _key(0.05, "powder temperature gradient along +x (true)")
    powder_edge_drop_k: float = _key(8.0, "powder cooler by this at fov_half_mm from the aim point (true)")
    edge_blur_px: int = _key(1, "half width of the box blur that mixes part and powder at edges", 0, 50)
    noise_bank_frames: int = _key(4, "frames of Gaussian noise kept in the bank", 1, 64)
    noise_refresh_frames: int = _key(128, "frames after which the noise bank is entirely renewed", 1, None)

    def __post_init__(self):
        h = self.homography
        if isinstance(h, np.ndarray):
            h = h.ravel().tolist()
        if not isinstance(h, (list, tuple)):
            raise PlannerError(f"camera.homography = {h!r}: expected a list of 9 numbers (row-major 3 x 3)")
        if len(h) == 3 and all(isinstance(row, (list, tuple)) for row in h):
            h = [x for row in h for x in row]  # [[...], [...], [...]] is accepted too
        if len(h) not in (0, 9) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in h
        ):
            raise PlannerError(
                f"camera.homography = {self.homography!r}: expected 9 finite numbers (row-major 3 x 3) or []"
            )
        object.__setattr__(self, "homography", tuple(float(x) for x in h))
        if self.width_px * self.height_px > MAX_FRAME_PIXELS:
            # Every frame is held as float32 and rendered with float64 scratch arrays: a 100000 px
            # square asked for 149 GiB (issue 18).
            raise PlannerError(
                f"camera.width_px x camera.height_px = {self.width_px} x {self.height_px}: "
                f"{self.width_px * self.height_px * 4 / 2**20:.0f} MiB a frame; at most {MAX_FRAME_PIXELS} pixels "
                "(thermal cameras have at most ~1.3 million)"
            )
        bank = 4 * self.width_px * self.height_px * (self.noise_bank_frames + 1)
        if bank > MAX_NOISE_BANK_BYTES:
            # The synthetic camera keeps its noise for noise_bank_frames + 1 frames (NoiseBank):
            # 64 frames of the largest allowed frame asked for 4.3 GiB (issue 18 row 6).
            raise PlannerError(
                f"camera.noise_bank_frames = {self.noise_bank_frames} with {self.width_px} x {self.height_px} px "
                f"frames: the virtual machine's noise bank would take {bank / 2**30:.1f} GiB (at most "
                f"{MAX_NOISE_BANK_BYTES / 2**30:g} GiB); lower camera.noise_bank_frames or the frame size"
            )
        if self.range_min_k >= self.range_max_k:
            raise PlannerError(
                f"camera.range_min_k = {self.range_min_k:g} is not below camera.range_max_k = {self.range_max_k:g}"
            )


# ================================================================================================
# Geometry
# ================================================================================================


@dataclass(frozen=True, eq=False)
class Homography:
    """Working plane [mm] -> pixels: w (u, v, 1) = matrix @ (x, y, 1), w > 0 in front of the camera."""

    matrix: np.ndarray  # (3, 3)
    inverse: np.ndarray  # (3, 3)
    width_px: int
    height_px: int

    @staticmethod
    def from_matrix(matrix, width_px: int = 512, height_px: int = 384) -> "Homography":
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape == (9,):
            m = m.reshape(3, 3)
        if m.shape != (3, 3) or not np.all(np.isfinite(m)):
            raise PlannerError(f"camera.homography: expected a finite 3 x 3 matrix, got shape {m.shape}")
        if np.linalg.cond(m) > 1e12:
            raise PlannerError("camera.homography: the matrix is singular (not invertible)")
        inv = np.linalg.inv(m)
        # Scale so that w > 0 at the plate point seen in the frame's centre: a homography is
        # only defined up to scale, and the sign tells in front of the camera from behind it.
        centre = inv @ np.array([(width_px - 1) / 2, (height_px - 1) / 2, 1.0])
        if centre[2] == 0.0:
            raise PlannerError("camera.homography: the frame's centre sees the horizon, not the plate")
        w = (m @ (centre / centre[2]))[2]
        m = m / w
        m.setflags(write=False)
        inv = np.linalg.inv(m)
        inv.setflags(write=False)
        return Homography(m, inv, int(width_px), int(height_px))

    def px_per_mm(self, x_mm: float, y_mm: float) -> float:
        """Linear scale [px/mm] at a plate point: sqrt of the local Jacobian's determinant."""
        eps = 1e-3
        p = mm_to_px(self, np.array([[x_mm, y_mm], [x_mm + eps, y_mm], [x_mm, y_mm + eps]]))
        jac = np.column_stack([p[1] - p[0], p[2] - p[0]]) / eps
        return float(math.sqrt(abs(np.linalg.det(jac))))


def _apply(matrix: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be (n, 2), got {pts.shape}")
    hom = pts @ matrix[:, :2].T + matrix[:, 2]
    return hom[:, :2], hom[:, 2]


def mm_to_px(hom: Homography, xy_mm) -> np.ndarray:
    """(n, 2) plate x, y [mm] -> (n, 2) pixel u (column), v (row); NaN behind the camera."""
    uv, w = _apply(hom.matrix, xy_mm)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = uv / w[:, None]
    out[w <= 0] = np.nan
    return out


def px_to_mm(hom: Homography, uv_px) -> np.ndarray:
    """(n, 2) pixel u, v -> (n, 2) plate x, y [mm]; NaN for rays that miss the plate."""
    xy, w = _apply(hom.inverse, uv_px)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = xy / w[:, None]
    # A ray above the horizon meets the plane behind the camera: the forward map's w < 0 there.
    _, w_back = _apply(hom.matrix, np.nan_to_num(out))
    out[(w == 0) | (w_back <= 0)] = np.nan
    return out


def pinhole_homography(params: CameraParams) -> Homography:
    """The homography of an ideal pinhole camera aimed at (aim_x_mm, aim_y_mm) from
    distance_mm at inclination_deg to the plate, its focal length chosen so that the frame just
    contains the square of half side fov_half_mm around the aim point; square pixels, the
    principal point at the frame's centre, no lens distortion."""
    th = math.radians(params.inclination_deg)
    ph = math.radians(params.azimuth_deg)
    aim = np.array([params.aim_x_mm, params.aim_y_mm, 0.0])
    cam = aim + params.distance_mm * np.array([math.cos(th) * math.cos(ph), math.cos(th) * math.sin(ph), math.sin(th)])
    forward = (aim - cam) / params.distance_mm
    right = np.array([-math.sin(ph), math.cos(ph), 0.0])  # horizontal, = forward x up, normalised
    down = np.cross(forward, right)  # image rows grow towards the camera's side of the plate
    rot = np.vstack([right, down, forward])
    # Camera coordinates of plate point (x, y, 0): rot @ ((x, y, 0) - cam) = (rot @ to_cam) @ (x, y, 1).
    to_cam = np.array([[1.0, 0.0, -cam[0]], [0.0, 1.0, -cam[1]], [0.0, 0.0, -cam[2]]])
    proj = rot @ to_cam
    a = params.fov_half_mm
    corners = np.array([[-a, -a], [a, -a], [a, a], [-a, a]]) + aim[:2]
    c = corners @ proj[:, :2].T + proj[:, 2]
    if np.any(c[:, 2] <= 0):
        raise PlannerError(
            f"camera.fov_half_mm = {a:g}: the square reaches behind the camera "
            f"(camera.distance_mm = {params.distance_mm:g}, camera.inclination_deg = {params.inclination_deg:g})"
        )
    un = np.abs(c[:, 0] / c[:, 2]).max()
    vn = np.abs(c[:, 1] / c[:, 2]).max()
    focal_px = min(params.width_px / 2 / un, params.height_px / 2 / vn)
    k = np.array([[focal_px, 0.0, (params.width_px - 1) / 2], [0.0, focal_px, (params.height_px - 1) / 2], [0, 0, 1.0]])
    return Homography.from_matrix(k @ proj, params.width_px, params.height_px)


def camera_homography(params: CameraParams) -> Homography:
    """camera.homography if given, else the pinhole model of the other geometry keys."""
    if params.homography:
        return Homography.from_matrix(params.homography, params.width_px, params.height_px)
    return pinhole_homography(params)


# ================================================================================================
# Regions of interest
# ================================================================================================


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
    return Roi(part, index, footprint, area_px2, (r0, r1, c0, c1), weight, w_px, h_px)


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


# ================================================================================================
# Calibration
# ================================================================================================


@dataclass(frozen=True)
class Calibration:
    """T_true = gain * T_radiant + offset_k [K]; rms_k: residual of the fit that made it."""

    gain: float
    offset_k: float
    rms_k: float = 0.0

    def true_k(self, radiant_k):
        return self.gain * radiant_k + self.offset_k

    def radiant_k(self, true_k):
        """The inverse: what a camera at emissivity 1 reports for a true temperature."""
        return (true_k - self.offset_k) / self.gain


def calibration(params: CameraParams = CameraParams(), surface: str = "powder") -> Calibration:
    """The configured calibration of a powder-covered (ILT, after recoating) or bare surface."""
    if surface == "powder":
        return Calibration(params.powder_gain, params.powder_offset_k)
    if surface == "bare":
        return Calibration(params.bare_gain, params.bare_offset_k)
    raise ValueError(f"surface must be 'powder' or 'bare', not {surface!r}")


def fit_calibration(radiant_k, true_k) -> Calibration:
    """Linear least squares T_true = gain T_radiant + offset over (n,) pairs [K] (np.linalg.lstsq)."""
    x = np.asarray(radiant_k, dtype=np.float64).ravel()
    y = np.asarray(true_k, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise PlannerError(f"calibration: {x.size} radiant temperatures but {y.size} true ones")
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size < 2 or np.ptp(x) == 0.0:
        raise PlannerError("calibration: need at least two distinct radiant temperatures to fit a line")
    a = np.column_stack([x, np.ones_like(x)])
    (gain, offset), *_ = np.linalg.lstsq(a, y, rcond=None)
    if not gain > 0:
        raise PlannerError(f"calibration: fitted gain {gain:.4g} is not positive (radiant must rise with true)")
    rms = float(np.sqrt(np.mean((a @ np.array([gain, offset]) - y) ** 2)))
    return Calibration(float(gain), float(offset), rms)


# Band-integrated Planck radiance: how the default calibrations were chosen (docs/camera.md).
_C1 = 2 * 6.62607015e-34 * 299792458.0**2  # 2 h c^2 [W m^2 / sr]
_C2 = 6.62607015e-34 * 299792458.0 / 1.380649e-23  # h c / k_B [m K]


def _band_radiance(t_k: np.ndarray, band_um: tuple[float, float]) -> np.ndarray:
    lam = np.linspace(band_um[0], band_um[1], 401)[:, None] * 1e-6
    spectral = _C1 / lam**5 / np.expm1(_C2 / (lam * np.asarray(t_k, dtype=np.float64)[None, :]))
    return np.trapezoid(spectral, lam, axis=0)


def band_radiant_k(true_k, emissivity: float, surroundings_k: float = 293.15,
                   band_um: tuple[float, float] = (7.5, 14.0)) -> np.ndarray:
    """Radiant temperature (emissivity 1) a camera in ``band_um`` reports for a grey surface at
    ``true_k`` reflecting surroundings at ``surroundings_k``; (n,) K, by bisection."""
    t = np.atleast_1d(np.asarray(true_k, dtype=np.float64))
    target = emissivity * _band_radiance(t, band_um) + (1 - emissivity) * _band_radiance(
        np.full(1, surroundings_k), band_um)
    lo, hi = np.full_like(t, 1.0), np.full_like(t, 5000.0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = _band_radiance(mid, band_um) < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


# The paper's calibration points: room temperature, then 50..400 C in steps of 50 C.
CALIBRATION_POINTS_K = np.array([293.15] + [273.15 + c for c in range(50, 401, 50)])


def planck_calibration(emissivity: float, surroundings_k: float = 293.15) -> Calibration:
    """The linear calibration the paper's procedure would fit to a grey surface of this
    emissivity: the shipped defaults are planck_calibration(0.4) (powder) and (0.3) (bare)."""
    return fit_calibration(band_radiant_k(CALIBRATION_POINTS_K, emissivity, surroundings_k), CALIBRATION_POINTS_K)


# ================================================================================================
# Synthetic frames
# ================================================================================================


@dataclass(frozen=True, eq=False)
class Background:
    """The static part of a build's synthetic frames: the powder's deviation from its mean
    temperature, in radiant K (already divided by the powder calibration's gain), (H, W) float32."""

    deviation_radiant_k: np.ndarray


def make_background(hom: Homography, calib: Calibration, params: CameraParams = CameraParams()) -> Background:
    """Powder deviation [true K] = gradient * (x - aim_x) - drop * (r / fov_half)^2: a linear
    gradient across the plate (recoating direction) and a bed cooler away from the heated
    centre; computed once per build."""
    v, u = np.mgrid[0:params.height_px, 0:params.width_px]
    xy = px_to_mm(hom, np.column_stack([u.ravel(), v.ravel()]).astype(np.float64))
    dx = xy[:, 0] - params.aim_x_mm
    dy = xy[:, 1] - params.aim_y_mm
    dev = params.powder_gradient_k_per_mm * dx - params.powder_edge_drop_k * (dx**2 + dy**2) / params.fov_half_mm**2
    dev = np.nan_to_num(dev, nan=0.0) / calib.gain
    out = dev.reshape(params.height_px, params.width_px).astype(np.float32)
    out.setflags(write=False)
    return Background(out)


class NoiseBank:
    """Standard normal float32 noise for synthetic frames, cheap per frame.

    Drawing 196 608 fresh normals costs ~2.4 ms, five times a frame's budget. The bank keeps
    ``noise_bank_frames`` frames of normals; each draw renews the next slice of it (the whole
    bank every ``noise_refresh_frames`` draws) and returns a window at a random offset. Within a
    frame the pixels are independent; two frames share values only where their offsets and the
    renewal happen to align. Mutable state: one bank per build, deterministic for its rng.
    """

    def __init__(self, rng: np.random.Generator, n_pixels: int, params: CameraParams = CameraParams()):
        self.n_pixels = int(n_pixels)
        size = self.n_pixels * (params.noise_bank_frames + 1)
        self.values = rng.standard_normal(size, dtype=np.float32)
        self.chunk = max(1, size // params.noise_refresh_frames)
        self.cursor = 0
        self.scratch = np.empty(self.n_pixels, dtype=np.float32)

    def draw(self, rng: np.random.Generator, sigma: float = 1.0) -> np.ndarray:
        """(n_pixels,) float32 normals times ``sigma``, in a buffer reused by the next draw."""
        end = min(self.cursor + self.chunk, self.values.size)
        rng.standard_normal(out=self.values[self.cursor:end], dtype=np.float32)
        self.cursor = 0 if end == self.values.size else end
        start = int(rng.integers(0, self.values.size - self.n_pixels + 1))
        return np.multiply(self.values[start:start + self.n_pixels], np.float32(sigma), out=self.scratch)


def render_frame(rois: Sequence[Roi], surface_true_k: Mapping[str, float], powder_true_k: float,
                 calib: Calibration, rng: np.random.Generator, noise_k: float = 0.75, *,
                 background: Background | None = None, noise: NoiseBank | None = None,
                 out: np.ndarray | None = None, params: CameraParams = CameraParams()) -> np.ndarray:
    """A synthetic frame: (H, W) float32 radiant temperature [K].

    The powder bed at ``powder_true_k`` plus the build's ``background`` (flat if None), each
    part's region at ``surface_true_k[part]`` (mixed with powder at its edge by the ROI's
    weights), everything seen through powder, i.e. mapped by ``calib.radiant_k`` (the inverse of
    the powder calibration), then Gaussian noise of ``noise_k`` radiant K per pixel, clipped to
    [range_min_k, range_max_k] (saturation). Fast path: pass a ``background`` and a
    ``noise`` bank made once per build (fresh normals from ``rng`` otherwise, ~2.4 ms) and an
    ``out`` buffer to reuse; the returned array is ``out`` (copy it to keep it).
    """
    shape = (params.height_px, params.width_px)
    if out is None:
        out = np.empty(shape, dtype=np.float32)
    elif out.shape != shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous float32 {shape} array, got {out.dtype} {out.shape}")
    powder_rad = np.float32(calib.radiant_k(float(powder_true_k)))
    if background is None:
        out.fill(powder_rad)
    else:
        np.add(background.deviation_radiant_k, powder_rad, out=out)
    for roi in rois:
        try:
            t = float(surface_true_k[roi.part])
        except KeyError:
            raise ValueError(f"no surface temperature for part {roi.part!r}") from None
        if not math.isfinite(t):
            raise ValueError(f"surface temperature of part {roi.part!r} is {t}")
        r0, r1, c0, c1 = roi.box
        patch = out[r0:r1, c0:c1]
        # patch += w (T_part - patch): the part where w = 1, mixed with the powder at its edge.
        diff = np.float32(calib.radiant_k(t)) - patch
        diff *= roi.weight
        patch += diff
    if noise_k > 0:
        if noise is None:
            z = rng.standard_normal(out.size, dtype=np.float32)
            z *= np.float32(noise_k)
        else:
            z = noise.draw(rng, noise_k)
        out.reshape(-1)[:] += z
    np.clip(out, np.float32(params.range_min_k), np.float32(params.range_max_k), out=out)
    return out


# ================================================================================================
# Reading ILT
# ================================================================================================


@dataclass(frozen=True)
class Reading:
    """One part's reading of one frame.

    ilt_k: mean calibrated temperature [K] over the usable ROI pixels, None when ``fault`` is
    set (one of FAULTS; ``reason`` says why in words). spread_k: standard deviation of the
    calibrated usable pixels [K]. n_pixels: pixels averaged; n_roi: pixels in the ROI; the
    others were NaN/inf (n_nonfinite), dead (n_dead) or at the range top (n_saturated).
    """

    part: str
    ilt_k: float | None
    n_pixels: int
    n_roi: int
    spread_k: float | None = None
    n_nonfinite: int = 0
    n_dead: int = 0
    n_saturated: int = 0
    fault: str | None = None
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.fault is None


def _all_fault(rois: Sequence[Roi], fault: str, reason: str) -> dict[str, Reading]:
    return {r.part: Reading(r.part, None, 0, r.n_pixels, fault=fault, reason=reason) for r in rois}


def _pct(n: int, total: int) -> str:
    return f"{100.0 * n / max(total, 1):.1f} %"


def read_roi(flat: np.ndarray, roi: Roi, calib: Calibration, params: CameraParams = CameraParams()) -> Reading:
    """Read one ROI of a frame (flattened, radiant K): exclude NaN/inf, saturated and dead
    pixels, fault if any kind exceeds its share, else average the rest and calibrate."""
    n = roi.n_pixels
    vals = flat[roi.index].astype(np.float64)
    finite = np.isfinite(vals)
    n_nonfinite = n - int(np.count_nonzero(finite))
    v = vals[finite] if n_nonfinite else vals
    tol = params.range_tolerance_k
    sat = v >= params.range_max_k - tol
    n_sat = int(np.count_nonzero(sat))
    # Stuck at 0 or at the range floor: the bed sits on a 200 C plate, far above the floor.
    low = v <= params.range_min_k + tol
    keep = ~(sat | low)
    rest = v[keep]
    n_dead = int(np.count_nonzero(low))
    if rest.size:
        # A pixel stuck at a constant is far from its neighbours' median once the scene moves;
        # the median and MAD are not pulled by up to half of such pixels. (np.partition: the
        # lower median is robust enough and 5x faster than np.median.)
        k = (rest.size - 1) // 2
        med = float(np.partition(rest, k)[k])
        dev = np.abs(rest - med)
        sigma = max(1.4826 * float(np.partition(dev, k)[k]), params.dead_sigma_floor_k)
        good = dev <= params.dead_outlier_sigmas * sigma
        n_out = rest.size - int(np.count_nonzero(good))
        if n_out:
            rest = rest[good]
            n_dead += n_out
    counts = dict(n_nonfinite=n_nonfinite, n_dead=n_dead, n_saturated=n_sat)

    def fault(code: str, reason: str) -> Reading:
        return Reading(roi.part, None, 0, n, fault=code, reason=reason, **counts)

    if n_nonfinite > params.nonfinite_fraction_max * n:
        return fault(NONFINITE, f"{_pct(n_nonfinite, n)} of the {n} ROI pixels are NaN or inf "
                                f"(camera.nonfinite_fraction_max = {params.nonfinite_fraction_max:g})")
    if n_sat > params.saturated_fraction_max * n:
        return fault(SATURATED, f"{_pct(n_sat, n)} of the {n} ROI pixels are at the top of the range "
                                f"({params.range_max_k:g} K radiant, camera.saturated_fraction_max = "
                                f"{params.saturated_fraction_max:g}): the true temperature is unknown")
    if n_dead > params.dead_fraction_max * n:
        return fault(DEAD, f"{_pct(n_dead, n)} of the {n} ROI pixels are dead (at the range floor or more than "
                           f"{params.dead_outlier_sigmas:g} robust sigmas off the ROI median; "
                           f"camera.dead_fraction_max = {params.dead_fraction_max:g})")
    if rest.size < params.roi_min_pixels:
        return fault(FEW_PIXELS, f"{rest.size} usable ROI pixels left, fewer than camera.roi_min_pixels = "
                                 f"{params.roi_min_pixels}")
    mean_rad = float(rest.mean())
    d = rest - mean_rad
    spread = math.sqrt(float(np.dot(d, d)) / rest.size) * calib.gain
    return Reading(roi.part, float(calib.true_k(mean_rad)), int(rest.size), n, spread, **counts)


def read_ilt(frame, rois: Sequence[Roi], calib: Calibration, *, params: CameraParams = CameraParams(),
             frame_time_s: float | None = None, request_time_s: float | None = None) -> dict[str, Reading]:
    """Each part's ILT from a frame of radiant temperature [K] ((H, W), or None if dropped).

    ``calib`` is the powder calibration (frames are taken after recoating). With both time
    stamps given [s, same clock], a frame more than max_frame_age_s older than its request is
    late. Faults are per part; a frame-wide fault (dropped, bad, late) faults every part.
    """
    if frame is None:
        return _all_fault(rois, DROPPED, "no frame from the camera (dropped)")
    shape = (params.height_px, params.width_px)
    if not isinstance(frame, np.ndarray) or frame.shape != shape or frame.dtype.kind not in "fiu":
        what = f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__
        return _all_fault(rois, BAD_FRAME, f"frame is {what}, expected a {shape[0]} x {shape[1]} array of temperatures")
    if frame_time_s is not None and request_time_s is not None:
        age = request_time_s - frame_time_s
        if age < -params.max_frame_age_s:
            # Taken after it was asked for: the machine's clock and its camera's disagree, so
            # the frame may be from any time (the next layer's, before the recoat).
            return _all_fault(rois, LATE, f"frame time is {-age:.2f} s after the request (the machine's "
                                          "camera clock runs ahead of its own; frame not used)")
        if not age <= params.max_frame_age_s:  # also catches a NaN time stamp
            return _all_fault(rois, LATE, f"frame is {age:.2f} s older than its request "
                                          f"(camera.max_frame_age_s = {params.max_frame_age_s:g})")
    flat = frame.reshape(-1)
    lo, hi = flat.min(), flat.max()
    tol = params.range_tolerance_k
    # A camera's noise alone makes two pixels differ (a NaN makes both NaN; a frame at a range limit
    # is saturated or dead: read_roi says so).
    if lo == hi and params.range_min_k + tol < lo < params.range_max_k - tol:
        return _all_fault(rois, CONSTANT, f"every pixel of the frame is {float(lo):g} K: a placeholder or frozen "
                                          "image, not a view of the plate")
    out = {roi.part: read_roi(flat, roi, calib, params) for roi in rois}
    for part, r in out.items():
        if r.ok and r.ilt_k < params.plausible_min_k:
            out[part] = replace(r, ilt_k=None, fault=IMPLAUSIBLE,
                                reason=f"ILT {r.ilt_k:.1f} K is below camera.plausible_min_k = "
                                       f"{params.plausible_min_k:g} K: a wrong calibration or a frame in other units")
    return out


# ================================================================================================
# Fault injection (tests, virtual machine)
# ================================================================================================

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


# ================================================================================================
# Frames on disk (the machine protocol passes frame file paths)
# ================================================================================================


def save_frame(path, frame: np.ndarray) -> Path:
    """Write a (H, W) frame as float32 .npy, atomically (temporary file, fsync, rename)."""
    path = Path(path)
    arr = np.asarray(frame)
    if arr.ndim != 2 or arr.dtype.kind not in "fiu":
        raise PlannerError(f"{path}: a frame must be a 2-D array of temperatures, got {arr.dtype} {arr.shape}")
    if path.suffix.lower() != ".npy":
        raise PlannerError(f"{path}: frames are saved as .npy")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.save(fh, arr.astype(np.float32, copy=False), allow_pickle=False)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def _read_frame_bytes(path: Path, timeout_s: float) -> bytes:
    """The bytes of a frame file, or a PlannerError: not a regular file (a FIFO, a device, a folder:
    opened without blocking and refused at once), or not read within ``timeout_s`` [s]."""
    import stat
    import threading

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise PlannerError(f"{path}: frame file not found") from None
    except OSError as exc:
        raise PlannerError(f"{path}: cannot open the frame ({exc.strerror or exc.__class__.__name__})") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a regular file"
            raise PlannerError(f"{path}: is {kind}, not a frame file")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    got: list = []
    # The read runs in a thread (which closes the file) so that a hung one costs the timeout, not the run.
    reader = threading.Thread(target=_read_all, args=(fd, got), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if reader.is_alive() or not got:
        raise PlannerError(f"{path}: frame not read within camera.frame_read_timeout_s = {timeout_s:g} s")
    if isinstance(got[0], OSError):
        raise PlannerError(f"{path}: cannot read the frame ({got[0].strerror or got[0].__class__.__name__})")
    return got[0]


def _read_all(fd: int, out: list) -> None:
    try:
        chunks = []
        while chunk := os.read(fd, 1 << 20):
            chunks.append(chunk)
        out.append(b"".join(chunks))
    except OSError as exc:
        out.append(exc)
    finally:
        os.close(fd)


def load_frame(path, params: CameraParams = CameraParams(), dtype: str | None = None) -> np.ndarray:
    """A frame file (.npy; .tif/.tiff with tifffile) -> (H, W) float32 radiant temperature [K].

    ``dtype``: what the file must hold (the machine's handshake says it, float32 by default): an
    int16 or uint8 frame is counts or a colour map, not kelvin, and was read as kelvin."""
    import io

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".tif", ".tiff"):
        raise PlannerError(f"{path}: unsupported frame format {suffix or '(none)'}; expected .npy or .tiff")
    data = _read_frame_bytes(path, params.frame_read_timeout_s)
    try:
        if suffix == ".npy":
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        else:
            try:
                import tifffile
            except ImportError:
                raise PlannerError(f"{path}: reading .tiff frames needs the tifffile package") from None
            arr = tifffile.imread(io.BytesIO(data))
    except PlannerError:
        raise
    except Exception as exc:  # corrupt or truncated file, pickled object, unreadable
        raise PlannerError(f"{path}: not a readable {suffix} frame ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise PlannerError(f"{path}: frame holds {getattr(arr, 'dtype', type(arr).__name__)}, expected temperatures")
    if dtype is not None and arr.dtype != np.dtype(dtype):
        raise PlannerError(f"{path}: frame holds {arr.dtype}, the machine's handshake says {dtype} (radiant K); "
                           "not read as kelvin")
    shape = (params.height_px, params.width_px)
    if arr.shape != shape:
        raise PlannerError(
            f"{path}: frame is {' x '.join(map(str, arr.shape))} px, expected {shape[0]} x {shape[1]} "
            f"(camera.height_px x camera.width_px)"
        )
    return arr.astype(np.float32, copy=False)
