"""Breakaway line supports under a part's downward-facing regions (docs/domain.md, "Test geometries").

Units: mm for lengths, degrees for angles, in the build frame (plate at z = 0, +z up).

The support is a set of thin vertical walls standing on the plate. Under each group of
downward faces of one orientation the walls are parallel strips, ``wall_mm`` thick with
``gap_mm`` of free powder between neighbours; each wall rises from z = 0 until it meets the
part's surface (no taper, no interface teeth) and is cut away wherever the part is, so the
supports touch the part but never overlap it. Walls of different groups are kept
``edge_gap_mm`` apart, so the wall sets under two faces meeting at an edge (the inverted
pyramid's diagonal corners) are not joined and break away face by face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import manifold3d as mf
import numpy as np

from planner.errors import PlannerError

# Triangles whose highest vertex is below this are on the plate and need no support.
_PLATE_TOL_MM = 1e-6
# Downward triangles whose normals lie within this of a group's seed normal join the group.
# Far below the 60 deg between the normals of two adjacent 45 deg faces of the pyramid (the
# edges the walls must not be joined across); coarse enough that a tessellated curved overhang
# falls into a few groups with room for walls, not one group per triangle (a 96-segment
# sphere's 50 deg cap gets 30 walls; at 0.5 deg it got none, each triangle's footprint being
# narrower than a wall once the edge gaps are cut away).
_GROUP_TOL_DEG = 20.0
# A face exactly at overhang_deg is not "below" it; the margin keeps the decision stable
# against the ~1e-12 deg noise of normals computed from vertices (the totem's 50 deg section).
_ANGLE_TOL_DEG = 1e-6
# Clipper2 (inside CrossSection) rounds to 1e-8 mm; anything thinner than a wall by more than
# this is a sliver cut at the footprint's edge, not a wall.
_WIDTH_TOL_MM = 1e-6


def line_supports(
    part: mf.Manifold,
    wall_mm: float = 0.4,
    gap_mm: float = 0.8,
    overhang_deg: float = 50.0,
    edge_gap_mm: float = 0.4,
) -> mf.Manifold:
    """Support volume [mm] of breakaway line supports for ``part`` (a closed solid, mm, on z = 0).

    Supported: triangles facing down whose slope from the horizontal is below
    ``overhang_deg`` [deg] (a face exactly at it is not) and that do not lie on the plate.
    They are grouped by orientation (normals within 20 deg of a group's largest triangle, so
    planar faces are groups of their own and a curved overhang splits into a few). The walls
    of one group are strips of width ``wall_mm`` at a pitch of ``wall_mm + gap_mm`` [mm],
    centred on the group's footprint (its projection on the plate). Where the footprints of
    two groups meet, each retreats by ``edge_gap_mm / 2`` from the other; where they only
    meet at a corner, the later group's walls are cut back further, so no two groups' walls
    come closer than ``edge_gap_mm``. Where footprints overlap in plan, the group with the
    highest face owns the overlap (its walls, cut by the part, also reach the lower face).
    Strips that the footprint's edge trims to less than a wall's thickness, or to shorter
    than one, are dropped.

    Wall direction: along each group's downhill direction (the horizontal part of its normal).
    A wall then climbs the face from its lowest to its highest edge, so every layer of the
    overhang is laid partly on wall tops: each layer gets the same conduction path to the
    plate (walls parallel to the contour lines would each touch the part in one layer only,
    every (wall + gap) / tan(slope) of height). The walls also end at the face's free outer
    edge, where they are gripped to break them away. Horizontal faces have no downhill
    direction; their walls run along x.

    Returns the support only (not unioned with the part), an empty Manifold when nothing needs
    support. Where the part itself lies between the plate and an overhang, the walls are cut
    away inside it: they stand on the plate below it and on its upper surface above it.
    """
    _check_options(wall_mm, gap_mm, overhang_deg, edge_gap_mm)
    if part.is_empty():
        return mf.Manifold()

    mesh = part.to_mesh64()
    verts = np.asarray(mesh.vert_properties, dtype=float)[:, :3]
    tris = verts[np.asarray(mesh.tri_verts, dtype=np.int64)]  # (n_tri, 3 corners, xyz) mm

    groups = _downward_groups(tris, overhang_deg)
    if not groups:
        return mf.Manifold()

    # Highest group first: it owns plan area shared with lower groups (see docstring).
    groups.sort(key=lambda g: -float(tris[g[0]][..., 2].max()))
    owned = _owned([_footprint(tris[idx]) for idx, _ in groups])
    spec = _Walls(wall_mm, gap_mm, edge_gap_mm)
    z_top_mm = float(verts[:, 2].max()) + 1.0
    walls: list[mf.Manifold] = []
    placed: list[mf.CrossSection] = []  # wall patterns of the groups done so far
    for i, (idx, normal) in enumerate(groups):
        others = _union2d([o for j, o in enumerate(owned) if j != i])
        pattern = spec.pattern(owned[i], others, placed, normal)
        if pattern is None:
            continue
        placed.append(pattern)
        walls.append(mf.Manifold.extrude(pattern, z_top_mm) ^ _shadow(tris[idx]))
    if not walls:
        return mf.Manifold()
    return mf.Manifold.batch_boolean(walls, mf.OpType.Add) - part


def _check_options(wall_mm: float, gap_mm: float, overhang_deg: float, edge_gap_mm: float) -> None:
    """:func:`line_supports`' options, each in its range."""
    for name, value in (("wall_mm", wall_mm), ("gap_mm", gap_mm)):
        if not value > 0.0:
            raise PlannerError(f"supports: {name} = {value} must be positive")
    if not edge_gap_mm >= 0.0:
        raise PlannerError(f"supports: edge_gap_mm = {edge_gap_mm} must be zero or positive")
    if not 0.0 < overhang_deg < 90.0:
        raise PlannerError(f"supports: overhang_deg = {overhang_deg} must be in (0, 90)")


def _owned(footprints: list[mf.CrossSection]) -> list[mf.CrossSection]:
    """Each footprint less those before it: the plan area each group owns, in the order given."""
    owned: list[mf.CrossSection] = []
    for fp in footprints:
        taken = _union2d(owned)
        owned.append(fp - taken if not taken.is_empty() else fp)
    return owned


@dataclass(frozen=True)
class _Walls:
    """The walls asked for [mm]: their thickness, the gap between two, the clearance between groups."""

    wall_mm: float
    gap_mm: float
    edge_gap_mm: float

    def pattern(self, region: mf.CrossSection, others: mf.CrossSection, placed: list[mf.CrossSection],
                normal: np.ndarray) -> mf.CrossSection | None:
        """One group's walls in plan: strips across its owned ``region``, kept clear of the
        ``others``' footprints and of the walls ``placed`` so far; None if none is left whole."""
        if self.edge_gap_mm > 0.0 and not others.is_empty():
            # Miter, not Round: Clipper approximates round joins by inscribed chords (8 per
            # turn here), which left corners 0.92 x edge_gap_mm apart; a mitered (or squared)
            # corner contains the exact offset, so the clearance is never less than asked.
            region = region - others.offset(self.edge_gap_mm / 2.0, mf.JoinType.Miter)
        if region.is_empty():
            return None
        pattern, across = _strips(region, normal, self.wall_mm, self.gap_mm)
        if self.edge_gap_mm > 0.0 and placed:
            # Retreating edge/2 from each other's foot print leaves edge_gap_mm along a shared
            # edge, but two footprints that only meet at a corner (the pyramid's faces at the
            # plate-level square) can put walls closer across the empty region between them.
            pattern = pattern - _union2d(placed).offset(self.edge_gap_mm, mf.JoinType.Miter)
        pattern = _full_walls(pattern, across, self.wall_mm)
        return None if pattern.is_empty() else pattern


def _downward_groups(tris: np.ndarray, overhang_deg: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Indices and mean unit normal of each orientation group of supported triangles.

    tris: (n, 3, 3) mm. Returns [(indices (m,), normal (3,))], largest group area first.
    """
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    ok = area2 > 1e-12
    normal = np.zeros_like(cross)
    normal[ok] = cross[ok] / area2[ok, None]
    # Slope from the horizontal of a downward face is arccos(-n_z).
    cos_limit = math.cos(math.radians(overhang_deg - _ANGLE_TOL_DEG))
    on_plate = tris[:, :, 2].max(axis=1) < _PLATE_TOL_MM
    candidates = np.flatnonzero(ok & (-normal[:, 2] > cos_limit) & ~on_plate)

    cos_group = math.cos(math.radians(_GROUP_TOL_DEG))
    groups = []
    remaining = candidates[np.argsort(-area2[candidates], kind="stable")]
    while remaining.size:
        seed = normal[remaining[0]]
        member = normal[remaining] @ seed > cos_group
        idx = remaining[member]
        mean = (normal[idx] * area2[idx, None]).sum(axis=0)
        groups.append((idx, mean / np.linalg.norm(mean)))
        remaining = remaining[~member]
    return groups


def _footprint(tris: np.ndarray) -> mf.CrossSection:
    """Union of the triangles' projections on the plate; tris (m, 3, 3) mm."""
    xy = tris[:, :, :2]
    e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
    signed = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    # Downward triangles project clockwise; the Positive fill rule wants counter-clockwise.
    xy = np.where((signed < 0.0)[:, None, None], xy[:, ::-1], xy)
    return mf.CrossSection([t for t in xy])  # Positive fill rule (the default)


def _shadow(tris: np.ndarray) -> mf.Manifold:
    """Volume between the plate and the triangles (m, 3, 3) mm: one convex prism per triangle."""
    prisms = []
    for t in tris:
        base = t.copy()
        base[:, 2] = 0.0
        prism = mf.Manifold.hull_points(np.vstack([t, base]))
        if not prism.is_empty():
            prisms.append(prism)
    return mf.Manifold.batch_boolean(prisms, mf.OpType.Add)


def _strips(
    region: mf.CrossSection, normal: np.ndarray, wall_mm: float, gap_mm: float
) -> tuple[mf.CrossSection, np.ndarray]:
    """Parallel strips (wall_mm wide, pitch wall_mm + gap_mm) inside region, along the downhill
    direction of a face with unit normal (3,), centred on the region's mid-line.

    Returns the strips and the unit vector (2,) across them."""
    horizontal = np.asarray(normal[:2], dtype=float)
    length = float(np.linalg.norm(horizontal))
    u = horizontal / length if length > 1e-9 else np.array([1.0, 0.0])
    v = np.array([-u[1], u[0]])

    pts = np.vstack([np.asarray(p, dtype=float) for p in region.to_polygons()])
    pu, pv = pts @ u, pts @ v
    u0, u1 = pu.min() - 1.0, pu.max() + 1.0
    v_mid = 0.5 * (pv.min() + pv.max())
    pitch = wall_mm + gap_mm
    k_max = int(math.ceil((pv.max() - v_mid) / pitch)) + 1
    strips = []
    for k in range(-k_max, k_max + 1):
        c = v_mid + k * pitch
        a, b = c - wall_mm / 2.0, c + wall_mm / 2.0
        strips.append(np.array([u0 * u + a * v, u1 * u + a * v, u1 * u + b * v, u0 * u + b * v]))
    # Each strip is counter-clockwise: (u, v) is a right-handed frame.
    return mf.CrossSection(strips) ^ region, v


def _full_walls(pattern: mf.CrossSection, across: np.ndarray, wall_mm: float) -> mf.CrossSection:
    """The pieces of pattern that are a full wall thick across (2,) and at least as long."""
    kept = []
    for piece in pattern.decompose():
        q = np.vstack([np.asarray(p, dtype=float) for p in piece.to_polygons()]) @ across
        if q.max() - q.min() >= wall_mm - _WIDTH_TOL_MM and piece.area() >= wall_mm * wall_mm:
            kept.append(piece)
    return mf.CrossSection.compose(kept) if kept else mf.CrossSection()


def _union2d(sections: list[mf.CrossSection]) -> mf.CrossSection:
    if not sections:
        return mf.CrossSection()
    return mf.CrossSection.batch_boolean(sections, mf.OpType.Add)
