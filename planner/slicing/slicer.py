"""Parts on a plate -> layer table (and the geometry, for export): the slicing stage's core."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from planner.artefacts.layers import LayerTable
from planner.config import Config
from planner.errors import PlannerError
from planner.slicing.hatching import Hatches, hatch_layers, hatch_totals
from planner.slicing.mesh import Part
from planner.slicing.outline import Outline, plane_outline, solid_mesh
from planner.slicing.sections import Sections, layer_count, mid_planes_mm, section_layers


@dataclass(frozen=True)
class SlicedPart:
    """One part's outline per layer (and its supports' sections). The layer table needs only
    sums over the boundary (:mod:`planner.slicing.outline`); the ordered loops (``sections``)
    and the hatch vectors are built on first use, for export and the camera."""

    part: Part
    outline: Outline
    angles_rad: np.ndarray
    spacing_mm: float
    support_sections: Sections | None = None
    notes: tuple[str, ...] = ()

    @property
    def n_layers(self) -> int:
        return len(self.outline.z_mm)

    @cached_property
    def sections(self) -> Sections:
        return section_layers(self.part.solid, self.outline.z_mm)

    @cached_property
    def hatches(self) -> Hatches:
        return _hatch(self.sections, self.angles_rad, self.spacing_mm)

    @cached_property
    def support_hatches(self) -> Hatches | None:
        if self.support_sections is None:
            return None
        return _hatch(self.support_sections, self.angles_rad, self.spacing_mm)


@dataclass(frozen=True)
class SliceResult:
    table: LayerTable
    parts: list[SlicedPart]


def hatch_angles_rad(n_layers: int, cfg: Config) -> np.ndarray:
    """Hatch direction of layers 1..n: the first layer's angle, then + rotation each layer."""
    p = cfg.process
    deg = (p.hatch_angle_deg + p.hatch_rotation_deg * np.arange(n_layers)) % 180.0
    return np.deg2rad(deg)


def _hatch(sections: Sections, angles: np.ndarray, spacing_mm: float) -> Hatches:
    edges, owner = sections.edges()
    return hatch_layers(edges, owner, angles, spacing_mm)


def _hatch_totals(sections: Sections | Outline, angles: np.ndarray, spacing_mm: float):
    edges, owner = sections.edges()
    return hatch_totals(edges, owner, angles, spacing_mm, len(sections.z_mm))


def _scan_figures(sections: Sections | Outline, hatch_mm: np.ndarray, vectors: np.ndarray, cfg: Config) -> dict:
    """Scanned length [mm] and exposure time [s] per layer, contours included."""
    p = cfg.process
    contour_mm = p.contour_passes * sections.perimeter_mm
    scan_mm = hatch_mm + contour_mm
    exposure_s = scan_mm / p.scan_speed_mm_per_s + p.vector_delay_s * (
        vectors + p.contour_passes * sections.loop_count
    )
    return dict(scan_mm=scan_mm, exposure_s=exposure_s)


# More layers than any real build (a 500 mm tall part at 5 um): a thickness or unit mistake,
# and the slicer's arrays for it would not fit in memory.
MAX_LAYERS = 100_000


def slice_part(part: Part, cfg: Config, supports=None) -> SlicedPart:
    """Slice one placed part (and its supports' volume, a manifold3d.Manifold, if any)."""
    t = cfg.process.layer_thickness_mm
    height = part.height_mm
    n = layer_count(height, t)
    if n < 1:
        raise PlannerError(
            f"{part.source}: part is {height:.4g} mm tall, less than half a layer "
            f"(process.layer_thickness_mm = {t:g})"
        )
    if n > MAX_LAYERS:
        raise PlannerError(
            f"{part.source}: part is {height:.4g} mm tall, {n} layers at process.layer_thickness_mm = {t:g}, "
            f"more than the {MAX_LAYERS} layers a build can have; check the layer thickness (mm) and --units"
        )
    z = mid_planes_mm(n, t)
    angles = hatch_angles_rad(n, cfg)
    outline, notes = _united(part, plane_outline(*solid_mesh(part.solid), z))
    spacing = cfg.process.hatch_spacing_mm
    if supports is None or supports.is_empty():
        return SlicedPart(part, outline, angles, spacing, notes=notes)
    support_sections = section_layers(supports, z, minus=part.solid)
    return SlicedPart(part, outline, angles, spacing, support_sections, notes)


def _united(part: Part, outline: Outline) -> tuple[Outline | Sections, tuple[str, ...]]:
    """The outline, or where the surface passes through itself, the sections of its union.

    The outline sums the boundary's segments, so a region the surface encloses twice counts
    twice and one it encloses inside out counts negative (areas, hatch and energy below zero
    in layers.csv). manifold3d's section of the same solid is the region enclosed at least
    once, so the two areas differ exactly in the layers where the surface intersects itself.
    A region enclosed inside out (the surface folds through itself) has no meaning to slice:
    refused, with where it is.
    """
    import manifold3d as m3

    z = outline.z_mm
    united = np.fromiter((part.solid.slice(h).area() for h in z.tolist()), float, len(z))
    tol = 1e-6 * max(1.0, float(np.abs(united).max(initial=0.0)))
    bad = np.flatnonzero(np.abs(outline.area_mm2 - united) > tol)
    if bad.size == 0:
        return outline, ()
    v, f = solid_mesh(part.solid)
    flipped = m3.Manifold(m3.Mesh(vert_properties=v.astype(np.float32), tri_verts=f[:, ::-1].astype(np.uint32)))
    inside_out = np.array([flipped.slice(h).area() for h in z[bad].tolist()])
    if (inside_out > tol).any():
        i = int(bad[np.argmax(inside_out > tol)])
        raise PlannerError(
            f"{part.source}: the surface passes through itself and encloses {float(inside_out.max()):.3g} mm² inside "
            f"out (first at layer {i + 1}, z = {z[i]:.4g} mm, {int((inside_out > tol).sum())} layers in all); "
            "repair the mesh in CAD or a mesh tool (a self-intersection fix), then slice again"
        )
    note = (f"the surface intersects itself in {bad.size} layers ({bad[0] + 1}..{bad[-1] + 1}); "
            "sliced as the union of what it encloses")
    return section_layers(part.solid, z), (note,)


def layer_table(sliced: list[SlicedPart], cfg: Config) -> LayerTable:
    p = cfg.process
    tables = []
    for sp in sliced:
        n = sp.n_layers
        angles = sp.angles_rad
        hatch_mm, vectors = _hatch_totals(sp.outline, angles, sp.spacing_mm)
        fig = _scan_figures(sp.outline, hatch_mm, vectors, cfg)
        zeros = np.zeros(n)
        if sp.support_sections is not None:
            s_hatch, s_vec = _hatch_totals(sp.support_sections, angles, sp.spacing_mm)
            s_area = sp.support_sections.area_mm2
            s_fig = _scan_figures(sp.support_sections, s_hatch, s_vec, cfg)
            s_contour = p.contour_passes * sp.support_sections.perimeter_mm
        else:
            s_hatch, s_vec, s_area, s_contour = zeros, np.zeros(n, np.int64), zeros, zeros
            s_fig = dict(exposure_s=zeros, scan_mm=zeros)
        tables.append(
            LayerTable(
                part=np.array([sp.part.part_id] * n, dtype=object),
                layer=np.arange(1, n + 1, dtype=np.int64),
                z_mm=sp.outline.z_mm,
                area_mm2=sp.outline.area_mm2,
                contour_mm=p.contour_passes * sp.outline.perimeter_mm,
                contours=sp.outline.loop_count,
                hatch_mm=hatch_mm,
                hatch_vectors=vectors.astype(np.int64),
                hatch_angle_deg=np.rad2deg(angles),
                exposure_s=fig["exposure_s"],
                energy_j=p.power_nominal_w / p.scan_speed_mm_per_s * fig["scan_mm"],
                support_area_mm2=s_area,
                support_contour_mm=s_contour,
                support_hatch_mm=s_hatch,
                support_hatch_vectors=s_vec.astype(np.int64),
                support_exposure_s=s_fig["exposure_s"],
                support_energy_j=p.support_power_w / p.scan_speed_mm_per_s * s_fig["scan_mm"],
            )
        )
    return LayerTable.concat(tables)


def slice_plate(parts: list[Part], cfg: Config, supports: dict[str, object] | None = None) -> SliceResult:
    """Slice every part on the plate; part ids must be unique."""
    ids = [p.part_id for p in parts]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise PlannerError(f"part ids must be unique on the plate; repeated: {', '.join(dup)}")
    supports = supports or {}
    sliced = [slice_part(p, cfg, supports.get(p.part_id)) for p in parts]
    return SliceResult(layer_table(sliced, cfg), sliced)
