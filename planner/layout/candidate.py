"""One candidate orientation of one part, evaluated: turned, supported, sliced, planned alone.

:func:`evaluate` is the task a worker runs. It carries everything it needs (the STL's bytes,
the config, the model), so a worker on another machine needs only planner installed; it
returns plain numbers, the same in any process for the same inputs, and never raises at a
user: a candidate the plate cannot take, or the NLP cannot plan, is a status and a message.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, fields

import numpy as np

import planner
from planner.config import Config
from planner.errors import PlannerError
from planner.layout.orientations import Orientation
from planner.ocp.stage import OptimizeOptions, plan_table
from planner.thermal.modelfile import ModelFile

# The candidate's figures (layout.csv's columns after its identity) and their units.
FIGURES = {
    "build_time_h": "h",  # predicted: exposure + recoat + planned dwell (+ the machine's pauses)
    "energy_kj": "kJ",
    "support_volume_mm3": "mm^3",
    "total_idt_min": "min",
    "height_mm": "mm",
    "layers": "1 (count)",
    "layers_outside_1pct": "1 (count)",
    "footprint_mm2": "mm^2",
    "footprint_x_mm": "mm",
    "footprint_y_mm": "mm",
}


@dataclass(frozen=True)
class CandidateSpec:
    part_id: str
    index: int  # the candidate's number among its part's, from 0 (0: the file's own orientation)
    file_name: str
    stl_sha256: str
    stl_bytes: bytes
    units: str | None
    orientation: Orientation
    supports: str  # "none" or "lines"
    cfg: Config
    model: ModelFile
    opts: OptimizeOptions

    @property
    def label(self) -> str:
        return f"{self.part_id}, candidate {self.index} ({self.orientation.origin})"

    def cache_key(self) -> str:
        """SHA-256 of everything the result depends on: the STL's bytes, the rotation, the
        config, the model, the options and planner's version."""
        cfg = self.cfg.to_dict()
        opts = {f.name: getattr(self.opts, f.name) for f in fields(self.opts)}
        opts["weights"] = self.opts.weights.__dict__
        body = {"planner": planner.__version__, "stl": self.stl_sha256, "units": self.units,
                "rotation": [float(v).hex() for v in self.orientation.rotation.ravel()], "supports": self.supports,
                "config": cfg, "model": self.model.data, "model_family": self.model.family, "options": opts}
        return hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).hexdigest()


def footprint(part) -> np.ndarray:
    """The part's convex outline on the plate (K, 2) [mm], counter-clockwise, about the centre of
    its bounding box (supports stand under the part, inside it)."""
    from scipy.spatial import ConvexHull

    xy = np.asarray(part.solid.to_mesh().vert_properties, float)[:, :2]
    hull = xy[ConvexHull(xy).vertices]
    return hull - part.bounds_mm[:, :2].mean(axis=0)


def evaluate(spec: CandidateSpec) -> dict:
    """The candidate's figures (:data:`FIGURES`), ``status`` ("ok", or "not planned" with a
    ``message``), its ``footprint`` (K, 2) [mm] as a list, and ``evaluate_s`` [s]."""
    import tempfile
    from pathlib import Path

    from planner.slicing.mesh import load_part, rotated
    from planner.slicing.slicer import slice_plate

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="planner-layout-") as tmp:
        path = Path(tmp) / spec.file_name  # the user's file name, so that a message names it
        path.write_bytes(spec.stl_bytes)
        part = load_part(path, spec.part_id, spec.units, (0.0, 0.0), spec.cfg.slicing.max_memory_fraction,
                         spec.cfg.machine.plate_size_mm)
    part = rotated(part, spec.orientation.rotation)
    hull = footprint(part)
    size = part.bounds_mm[1] - part.bounds_mm[0]
    out = {"status": "ok", "message": "", "footprint": hull.tolist(), "height_mm": float(size[2]),
           "footprint_mm2": float(_area(hull)), "footprint_x_mm": float(size[0]), "footprint_y_mm": float(size[1])}
    plate = spec.cfg.machine.plate_size_mm
    if max(size[0], size[1]) > plate:
        out.update(status="too large", message=f"{size[0]:.1f} x {size[1]:.1f} mm on the plate, larger than the "
                   f"{plate:g} mm plate (machine.plate_size_mm)", support_volume_mm3=None, layers=None,
                   build_time_h=None, energy_kj=None, total_idt_min=None, layers_outside_1pct=None,
                   evaluate_s=time.perf_counter() - t0)
        return out
    supports = None
    if spec.supports == "lines":
        from planner.slicing.supports import line_supports

        s = spec.cfg.supports
        supports = line_supports(part.solid, s.wall_mm, s.gap_mm, s.overhang_deg, s.edge_gap_mm)
    out["support_volume_mm3"] = 0.0 if supports is None or supports.is_empty() else float(supports.volume())
    try:
        table = slice_plate([part], spec.cfg, {part.part_id: supports} if supports is not None else None).table
        plan = plan_table(table, spec.model, spec.cfg, spec.opts)
    except PlannerError as exc:
        out.update(status="not planned", message=exc.message, layers=None, build_time_h=None, energy_kj=None,
                   total_idt_min=None, layers_outside_1pct=None)
    else:
        out.update(layers=int(len(table)), build_time_h=plan["build_time_h"], energy_kj=plan["energy_kj"],
                   total_idt_min=plan["total_idt_min"], layers_outside_1pct=plan["layers_outside_1pct"])
    out["evaluate_s"] = time.perf_counter() - t0
    return out


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
