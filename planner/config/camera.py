"""The ``[camera]`` section: the thermal camera's geometry, regions of interest, calibration,
fault thresholds and the virtual machine's synthetic camera (docs/camera.md, "Parameters");
the camera itself is :mod:`planner.runtime.camera`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.config.keys import key
from planner.errors import PlannerError

MAX_FRAME_PIXELS = 2**24  # 16.8 Mpx: 64 MiB a float32 frame, 13x the largest thermal camera
MAX_NOISE_BANK_BYTES = 2**30  # the synthetic camera's float32 noise: 5 frames of the largest frame fit


@dataclass(frozen=True)
class CameraParams:
    """The thermal camera (InfraTec HD800, quarter frame; docs/domain.md, "The camera"), its ROIs,
    calibration, fault thresholds, and the synthetic camera of the virtual machine."""

    # --- geometry (Kavas et al.: 74 deg to the plate, lens 42 cm from the plate centre) ------
    width_px: int = key(512, "frame width (HD800 quarter frame)", 1, 16384,
                        why="thermal cameras have at most a few thousand pixels a side")
    height_px: int = key(384, "frame height (HD800 quarter frame)", 1, 16384,
                         why="thermal cameras have at most a few thousand pixels a side")
    inclination_deg: float = key(
        74.0, "angle between the optical axis and the working plane", 0.0, 90.0, lo_open=True, hi_open=True
    )
    distance_mm: float = key(420.0, "lens centre to the aim point on the working plane", 0.0, None, lo_open=True)
    azimuth_deg: float = key(
        270.0, "direction from the aim point to the camera, counter-clockwise from +x (270: camera at -y)",
        -360.0, 360.0,
    )
    aim_x_mm: float = key(0.0, "aim point of the optical axis on the plate, x (plate centred on 0)")
    aim_y_mm: float = key(0.0, "aim point of the optical axis on the plate, y")
    fov_half_mm: float = key(
        60.0, "half side of the square around the aim point that the frame just contains", 0.0, None, lo_open=True
    )
    homography: tuple = key(
        (), "explicit plate mm -> pixel homography, 9 numbers row-major; empty: the pinhole model above"
    )
    # --- regions of interest ---------------------------------------------------------------------
    roi_margin_px: int = key(2, "ROI erosion at its edges (mixed part/powder pixels)", 0, 1000)
    roi_min_pixels: int = key(9, "refuse a part whose eroded ROI has fewer pixels", 1, None)
    # --- calibration radiant -> true: T_true = gain * T_radiant + offset --------------------------
    powder_gain: float = key(1.823, "gain of the powder-covered calibration (used for ILT)", 0.0, None, lo_open=True)
    powder_offset_k: float = key(-234.4, "offset of the powder-covered calibration")
    bare_gain: float = key(2.214, "gain of the bare-surface calibration", 0.0, None, lo_open=True)
    bare_offset_k: float = key(-346.0, "offset of the bare-surface calibration")
    # --- sensor range (aperture setting 0..500 C, radiant) -------------------------------------
    range_min_k: float = key(273.15, "bottom of the camera's range (radiant)", 0.0, None)
    range_max_k: float = key(773.15, "top of the camera's range (radiant)", 0.0, None, lo_open=True)
    range_tolerance_k: float = key(0.01, "a pixel this close to a range limit counts as at it", 0.0, None)
    # --- reading and faults -------------------------------------------------------------------------
    max_frame_age_s: float = key(
        0.4, "a frame older than this before its request is late (half the 0.8 s cycle)", 0.0, None
    )
    # A frame file is read in ~1 ms; one that takes seconds is on a hung network share.
    frame_read_timeout_s: float = key(2.0, "a frame file not read within this is dropped (a hung share)", 0.01, 60.0)
    nonfinite_fraction_max: float = key(0.05, "NaN/inf ROI pixels ignored up to this share", 0.0, 1.0)
    dead_fraction_max: float = key(0.05, "dead ROI pixels ignored up to this share", 0.0, 1.0)
    saturated_fraction_max: float = key(0.01, "ROI pixels at the range top ignored up to this share", 0.0, 1.0)
    dead_outlier_sigmas: float = key(
        8.0, "a pixel this many robust sigmas off the ROI median is dead", 0.0, None, lo_open=True
    )
    dead_sigma_floor_k: float = key(0.25, "lower bound on the robust sigma (radiant)", 0.0, None, lo_open=True)
    # The bed lies over a heated plate in a chamber above 0 C: a colder reading is a wrong
    # calibration or a frame in other units, not a temperature.
    plausible_min_k: float = key(273.15, "an ILT reading below this (true) is implausible, a fault", 0.0, None)
    # --- synthetic camera (virtual machine only) -------------------------------------------------
    noise_k: float = key(0.75, "per-pixel Gaussian noise, radiant (half the +-1.5 K accuracy)", 0.0, None)
    powder_gradient_k_per_mm: float = key(0.05, "powder temperature gradient along +x (true)")
    powder_edge_drop_k: float = key(8.0, "powder cooler by this at fov_half_mm from the aim point (true)")
    edge_blur_px: int = key(1, "half width of the box blur that mixes part and powder at edges", 0, 50)
    noise_bank_frames: int = key(4, "frames of Gaussian noise kept in the bank", 1, 64)
    noise_refresh_frames: int = key(128, "frames after which the noise bank is entirely renewed", 1, None)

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
