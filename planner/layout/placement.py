"""Parts placed on the plate: footprints that do not overlap and keep a spacing apart.

Each footprint (a part's convex outline on the plate) is grown by half the spacing
(manifold3d's CrossSection offset, round corners), so two grown footprints that do not
overlap keep at least the spacing between the parts. Parts go largest first, each at the
lowest, then leftmost, corner position where it fits (the plate's corner, or beside or above a
part already placed), turned by 0 or 90 degrees about z, whichever sits lower. The group is
then centred on the plate. Deterministic: the same footprints give the same places.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.errors import PlannerError

TOL_MM2 = 1e-6  # overlap below this is the polygon clipper's rounding, not an overlap


@dataclass(frozen=True)
class Place:
    part_id: str
    angle_deg: float  # turn about z [deg], counter-clockwise seen from above
    centre_mm: tuple[float, float]  # where the centre of the part's bounding box goes [mm]


def turn(points: np.ndarray, angle_deg: float) -> np.ndarray:
    """Points (K, 2) turned about the origin by ``angle_deg``; exact for multiples of 90."""
    quarter = {0.0: ((1, 0), (0, 1)), 90.0: ((0, -1), (1, 0)), 180.0: ((-1, 0), (0, -1)), 270.0: ((0, 1), (-1, 0))}
    a = float(angle_deg) % 360.0
    if a in quarter:
        m = np.array(quarter[a], float)
    else:
        c, s = np.cos(np.deg2rad(a)), np.sin(np.deg2rad(a))
        m = np.array([[c, -s], [s, c]])
    return np.asarray(points, float) @ m.T


def place(footprints: dict[str, np.ndarray], plate_mm: float, spacing_mm: float) -> list[Place]:
    """Places of the parts (in the order given) on the square plate of side ``plate_mm``
    centred on 0, footprints (K, 2) [mm] about each part's centre, ``spacing_mm`` apart."""
    import manifold3d as m3

    if not spacing_mm >= 0:
        raise PlannerError(f"--spacing {spacing_mm:g}: expected a distance >= 0 mm")
    half = plate_mm / 2
    grown = {}
    for pid, pts in footprints.items():
        for angle in (0.0, 90.0):
            poly = turn(pts, angle)
            shape = m3.CrossSection([poly.tolist()])
            grown[pid, angle] = (poly, shape.offset(spacing_mm / 2, m3.JoinType.Round) if spacing_mm > 0 else shape)
    order = sorted(footprints, key=lambda p: (-abs(_area(footprints[p])), list(footprints).index(p)))
    placed: dict[str, tuple[float, np.ndarray, tuple[float, float]]] = {}
    union = m3.CrossSection()
    tops, rights = [-half], [-half]
    missing = []
    for pid in order:
        best = None
        for angle in (0.0, 90.0):
            poly, shape = grown[pid, angle]
            lo, hi = poly.min(axis=0), poly.max(axis=0)
            if (hi - lo > plate_mm + 1e-9).any():
                continue
            for y in sorted(set(tops)):
                for x in sorted(set(rights)):
                    # the footprint's box corner at (x, y) from the plate's edge, else the grown one's
                    cx = x - lo[0] + (0.0 if x == -half else spacing_mm / 2)
                    cy = y - lo[1] + (0.0 if y == -half else spacing_mm / 2)
                    if cx + hi[0] > half + 1e-9 or cy + hi[1] > half + 1e-9:
                        continue
                    moved = shape.translate((cx, cy))
                    if (moved ^ union).area() > TOL_MM2:
                        continue
                    key = (cy + lo[1], cx + lo[0], angle)
                    if best is None or key < best[0]:
                        best = (key, angle, (cx, cy), moved)
                    break  # the leftmost for this y
        if best is None:
            missing.append(pid)
            continue
        _, angle, centre, moved = best
        placed[pid] = (angle, grown[pid, angle][0], centre)
        union = union + moved
        b = moved.bounds()
        tops.append(b[3])
        rights.append(b[2])
    if missing:
        sizes = ", ".join(f"{p} ({_extent(footprints[p])})" for p in missing)
        raise PlannerError(f"layout: the parts do not all fit on the {plate_mm:g} mm plate (machine.plate_size_mm) "
                           f"with --spacing {spacing_mm:g} mm: no room left for {sizes}; fewer parts, a smaller "
                           "spacing or a larger plate")
    lo = np.min([poly.min(axis=0) + c for _, poly, c in placed.values()], axis=0)
    hi = np.max([poly.max(axis=0) + c for _, poly, c in placed.values()], axis=0)
    shift = -(lo + hi) / 2
    return [Place(pid, placed[pid][0], (float(placed[pid][2][0] + shift[0]), float(placed[pid][2][1] + shift[1])))
            for pid in footprints]


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _extent(poly: np.ndarray) -> str:
    size = poly.max(axis=0) - poly.min(axis=0)
    return f"{size[0]:.1f} x {size[1]:.1f} mm"
