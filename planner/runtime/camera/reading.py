"""Reading a frame: each part's ILT, the mean calibrated temperature over its ROI, in a Reading
with the pixel counts behind it. A frame's faults (dropped, bad, late, constant) and an ROI's
(too many NaN or inf, saturated or dead pixels, too few left, an implausible ILT) are detected in
that order and reported with their reason, the ILT then None, never a number; pixels of a kind
below its share are left out instead of averaged (docs/camera.md, "Reading ILT and faults").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from planner.config.camera import CameraParams
from planner.runtime.camera.radiometry import Calibration
from planner.runtime.camera.roi import Roi

# The fault codes (Reading.fault).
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
             frame_time_s: float | None = None, request_time_s: float | None = None,
             dropped_why: str | None = None) -> dict[str, Reading]:
    """Each part's ILT from a frame of radiant temperature [K] ((H, W), or None if dropped;
    ``dropped_why``: why, if known, for the readings' reason).

    ``calib`` is the powder calibration (frames are taken after recoating). With both time
    stamps given [s, same clock], a frame more than max_frame_age_s older than its request is
    late. Faults are per part; a frame-wide fault (dropped, bad, late) faults every part.
    """
    if frame is None:
        return _all_fault(rois, DROPPED, "no frame from the camera (dropped" + (f": {dropped_why})" if dropped_why else ")"))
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


def powder_beside_k(frame, roi: Roi, others: Sequence[tuple[int, int, int, int]], calib: Calibration,
                    params: CameraParams = CameraParams()) -> float | None:
    """The powder's temperature beside a part in a frame [K]: the calibrated median of the finite,
    in-range pixels of its ROI's ring (:attr:`Roi.ring_index`) that lie in none of the other
    parts' boxes ``others`` ((r0, r1, c0, c1) rows and columns, as :attr:`Roi.box`); None for no
    frame or no such pixel. What the part's ILT is compared with to tell that its ROI
    is on the part: heated from below, a part being built reads warmer through the fresh powder
    than the powder beside it."""
    if roi.ring_index is None or not isinstance(frame, np.ndarray) or frame.shape != (params.height_px, params.width_px):
        return None
    idx = roi.ring_index
    if others:
        rows, cols = np.divmod(idx, params.width_px)
        keep = np.ones(idx.size, dtype=bool)
        for r0, r1, c0, c1 in others:
            keep &= ~((rows >= r0) & (rows < r1) & (cols >= c0) & (cols < c1))
        idx = idx[keep]
    v = frame.reshape(-1)[idx].astype(np.float64)
    tol = params.range_tolerance_k
    v = v[np.isfinite(v) & (v > params.range_min_k + tol) & (v < params.range_max_k - tol)]
    if not v.size:
        return None
    k = (v.size - 1) // 2
    return float(calib.true_k(float(np.partition(v, k)[k])))
