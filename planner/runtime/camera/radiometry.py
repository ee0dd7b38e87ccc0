"""Radiometry: the radiant temperature a camera reports (emissivity 1) against the true one. The
calibration is the linear map T_true = gain * T_radiant + offset [K], as configured (one map for
powder-covered surfaces, used for the ILT after recoating, one for bare ones) or fitted by least
squares to measured pairs, as the paper's procedure does with thermocouples under the top of cubes
on a plate heated from room temperature to 400 C. The band-integrated Planck model of a grey
surface in the camera's 7.5-14 um band is what chose the shipped defaults (planck_calibration(0.4)
for powder, (0.3) for bare); no frame is read through it, only through the linear map
(docs/camera.md, "Calibration").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.config.camera import CameraParams
from planner.errors import PlannerError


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


# Band-integrated Planck radiance: how the default calibrations were chosen.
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
