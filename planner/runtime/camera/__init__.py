"""The planner's thermal camera: from a frame of radiant temperature to each part's ILT, the mean
calibrated signal over its region of interest in a frame taken after recoating (docs/camera.md;
docs/domain.md, "The camera"). One module per step, for any machine's frames: the geometry
(homography.py), the parts' regions of interest (roi.py), the radiant-to-true calibration and
the Planck model that chose its defaults (radiometry.py), the reading and its faults
(reading.py) and frame files (frame_files.py). The synthetic frames the virtual machine
renders are its own, in planner/runtime/virtual/ (camera.py, frame_faults.py). This package names
the public ones; the config's [camera] section is CameraParams, typed in planner/config/camera.py.
"""

from planner.config.camera import CameraParams
from planner.runtime.camera.frame_files import load_frame, save_frame
from planner.runtime.camera.homography import Homography, camera_homography, mm_to_px, pinhole_homography, px_to_mm
from planner.runtime.camera.radiometry import (
    CALIBRATION_POINTS_K, Calibration, band_radiant_k, calibration, fit_calibration, planck_calibration,
)
from planner.runtime.camera.reading import (
    BAD_FRAME, CONSTANT, DEAD, DROPPED, FAULTS, FEW_PIXELS, IMPLAUSIBLE, LATE, NONFINITE, SATURATED, Reading,
    powder_beside_k, read_ilt, read_roi,
)
from planner.runtime.camera.roi import (
    Roi, RoiError, rasterize, roi_from_pixels, roi_from_section, rois_from_sections, shoelace_area,
)

__all__ = [
    "BAD_FRAME", "CALIBRATION_POINTS_K", "CONSTANT", "DEAD", "DROPPED", "FAULTS", "FEW_PIXELS", "IMPLAUSIBLE",
    "LATE", "NONFINITE", "SATURATED", "Calibration", "CameraParams", "Homography", "Reading", "Roi", "RoiError",
    "band_radiant_k", "calibration", "camera_homography", "fit_calibration", "load_frame", "mm_to_px",
    "pinhole_homography", "planck_calibration", "powder_beside_k", "px_to_mm", "rasterize", "read_ilt", "read_roi", "roi_from_pixels",
    "roi_from_section", "rois_from_sections", "save_frame", "shoelace_area",
]

# The synthetic camera moved to the virtual machine (issue 16); its names still resolve here, on
# first use, for scripts written against planner.runtime.camera before.
_MOVED = {"Background": "camera", "NoiseBank": "camera", "make_background": "camera", "render_frame": "camera",
          "FAULT_KINDS": "frame_faults", "FaultInjector": "frame_faults"}


def __getattr__(name: str):
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(f"planner.runtime.virtual.{_MOVED[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
