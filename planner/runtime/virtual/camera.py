"""The virtual machine's thermal camera: synthetic frames of radiant temperature, (H, W) float32.
The powder bed at its temperature plus a static pattern made once per build (Background), each
part at its surface temperature mixed with the powder at its edge by its ROI's weights, all seen
through the inverse of the powder calibration (so a reader must calibrate, as on a real camera),
Gaussian noise (fresh, or from a NoiseBank made once per build, for speed) and the camera's range
(docs/camera.md, "Synthetic frames").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from planner.config.camera import CameraParams
from planner.runtime.camera.radiometry import Calibration
from planner.runtime.camera.homography import Homography, px_to_mm
from planner.runtime.camera.roi import Roi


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
