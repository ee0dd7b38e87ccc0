"""The camera's geometry: the homography that maps the working plane (plate x, y [mm], the powder
bed's surface) to pixels of the frame, and the ideal pinhole camera that gives the default one.
The platform descends one layer per layer, so every layer's top lies in that same plane and its
homography is exact at any build height, not an approximation that worsens with it. Pixel
convention: pixel (row i, column j) is frame[i, j], its centre at (u, v) = (j, i), covering
[j - 1/2, j + 1/2] x [i - 1/2, i + 1/2] (docs/camera.md, "Geometry").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.config.camera import CameraParams
from planner.errors import PlannerError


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
