"""Closed forms of the example parts (docs/domain.md, "Test geometries"); all lengths in mm.

Every part is centred on x = y = 0 and stands on the plate z = 0. The pyramid and the totem
are square in plan, so each is fully described by its side length side(z) [mm]; the section
area is side(z)^2 [mm^2]. The bored sphere and the bracket have their section area A(z)
[mm^2] and perimeter P(z) [mm] written out below.

Overhang angles are measured from the build plate on the outside of the part. A wall at
angle a moves each side face outwards by dz / tan(a) over a height dz, so the side length
changes by 2 dz / tan(a): it grows for a < 90 deg (diverging) and shrinks for a > 90 deg
(converging; tan(a) < 0, i.e. each face moves in by dz / tan(180 - a)).

Inverted pyramid (square frustum, 45 deg on all four side faces)::

    side(z) = 4 + 2 z                 0 <= z <= 10
    area(z) = (4 + 2 z)^2             bottom 16 mm^2, top 576 mm^2

333 layers at 30 um, sliced at mid-planes (k - 1/2) 0.03 mm.

Converging/diverging "totem", 30 mm tall, bottom 0.4 mm x 0.4 mm, five frustums::

    section  z range [mm]  angle   side(z) [mm]
    1        0 .. 10        52     0.4 + 2 z / tan 52                 side(10) = 16.0257
    2        10 .. 15       130    side(10) - 2 (z - 10) / tan 50     side(15) =  7.6347
    3        15 .. 20       50     side(15) + 2 (z - 15) / tan 50     side(20) = 16.0257
    4        20 .. 25       120    side(20) - 2 (z - 20) / tan 60     side(25) = 10.2522
    5        25 .. 30       48     side(25) + 2 (z - 25) / tan 48     side(30) = 19.2563

side(z) is piecewise linear between these break points. The area reaches 10 mm^2 at
z = (sqrt(10) - 0.4) tan(52) / 2 = 1.768 mm (layer 60 of 30 um), well within the first 100
layers; 1000 layers at 30 um.

Sphere with four bores, R = 10 mm (20 mm diameter), cut flat 0.1 mm above its lowest point
so that it stands on a foot of pi (2 R 0.1 - 0.1^2) = 6.25 mm^2 (radius 1.41 mm); its centre
is at z_c = 9.9 mm and its top at 19.9 mm (663 layers at 30 um; the first layer's section,
at z = 0.015 mm, is 7.18 mm^2). Four horizontal through-bores of radius r = 2 mm (4 mm
diameter) in two pairs of parallel bores, e = 4 mm either side of the vertical axis: along x
(at y = -4, 4) at z_c - 3 = 6.9 mm, along y (at x = -4, 4) at z_c + 3 = 12.9 mm. Seen from
above they make a "#"; no two bores meet (two equal bores that cross are tangent where they
cross, which meshes into slivers). Each pair is a band of height 2 r; a 2 mm solid web
separates the bands. With rho(z)^2 = R^2 - (z - z_c)^2 the section is a disc of radius rho,
and inside a band, at a distance d = z - z_b from the bores' axes, the pair removes the strips
e - u < |s| < e + u, u = sqrt(r^2 - d^2), across the whole disc (s is y for the lower pair,
x for the upper), leaving three loops (the middle piece and two caps)::

    A(z) = pi rho^2 - 2 (G(e + u) - G(e - u)),   G(c) = c sqrt(rho^2 - c^2) + rho^2 asin(c / rho)
    P(z) = 2 pi rho - 4 rho (asin((e + u) / rho) - asin((e - u) / rho))
           + 4 (sqrt(rho^2 - (e - u)^2) + sqrt(rho^2 - (e + u)^2))

(G(c) - G(-rho) is the disc's area below the chord s = c; outside the bands A = pi rho^2,
P = 2 pi rho and there is one loop). The area is pi rho^2 everywhere but in the bands
4.9..8.9 mm and 10.9..14.9 mm, where the bores take up to 137.0 mm^2 (at their axes: 148.8
of the disc's 285.9 mm^2; the equator, in the web between the bands, has 314.2 mm^2).
Valid while the strips lie inside the disc and apart, e + r < rho and e > r (here
rho >= 8.66 mm in the bands).

Bracket: an angle bracket of constant section along y (depth 30 mm, y = -15..15): a vertical
web 5 mm thick (x = 2.5..7.5) standing on the plate, carrying at its top an arm that reaches
10 mm out to x = -7.5. The arm's underside is a 45 deg chamfer from the web at z = 3 mm to
the arm's 2 mm thick tip at z = 13 mm; the top is flat at z = 15 mm (500 layers at 30 um).
Its section is a rectangle 30 mm deep and w(z) wide::

    w(z) = 5 + clip(z - 3, 0, 10),  A(z) = 30 w(z),  P(z) = 2 (30 + w(z))

(150 mm^2 up to z = 3 mm, 450 mm^2 above z = 13 mm). The chamfer is the only downward face
off the plate (45 deg from it, below the 50 deg limit of the line supports): 25 walls along x,
0.4 mm thick at a 1.2 mm pitch in y, stand under it, from the plate to the chamfer, so their
section is 25 x 0.4 x (10 - clip(z - 3, 0, 10)) mm^2.
"""

from __future__ import annotations

import math

import numpy as np

PYRAMID_HEIGHT_MM = 10.0
PYRAMID_BOTTOM_MM = 4.0
PYRAMID_OVERHANG_DEG = 45.0

TOTEM_BOTTOM_MM = 0.4
# (z_bottom_mm, z_top_mm, overhang_deg) of each frustum, bottom to top.
TOTEM_SECTIONS: tuple[tuple[float, float, float], ...] = (
    (0.0, 10.0, 52.0),
    (10.0, 15.0, 130.0),
    (15.0, 20.0, 50.0),
    (20.0, 25.0, 120.0),
    (25.0, 30.0, 48.0),
)
TOTEM_HEIGHT_MM = TOTEM_SECTIONS[-1][1]

SPHERE_RADIUS_MM = 10.0
SPHERE_CUT_MM = 0.1  # cap cut off the bottom for the foot
SPHERE_CENTRE_Z_MM = SPHERE_RADIUS_MM - SPHERE_CUT_MM
SPHERE_HEIGHT_MM = 2.0 * SPHERE_RADIUS_MM - SPHERE_CUT_MM
SPHERE_BORE_RADIUS_MM = 2.0
SPHERE_BORE_OFFSET_MM = 4.0  # e: each bore's axis from the vertical axis, in plan
# (z of the axes [mm], direction of the pair in plan [deg from +x]), bottom pair first; each
# pair is two bores at +-SPHERE_BORE_OFFSET_MM to the side of its direction.
SPHERE_BORE_PAIRS: tuple[tuple[float, float], ...] = (
    (SPHERE_CENTRE_Z_MM - 3.0, 0.0),
    (SPHERE_CENTRE_Z_MM + 3.0, 90.0),
)

BRACKET_WEB_MM = 5.0  # web thickness along x
BRACKET_REACH_MM = 10.0  # the arm's reach beyond the web, along -x
BRACKET_CHAMFER_Z_MM = 3.0  # the 45 deg underside starts here on the web
BRACKET_HEIGHT_MM = 15.0
BRACKET_DEPTH_MM = 30.0  # along y
BRACKET_OVERHANG_DEG = 45.0

# The support calibration coupon: square prisms, (z_bottom_mm, z_top_mm, side_mm) bottom to top.
# A pillar carries a slab whose flat underside overhangs it on every side (supported by line
# supports from the plate), and a column stands on the slab.
COUPON_SECTIONS: tuple[tuple[float, float, float], ...] = (
    (0.0, 3.0, 6.0),
    (3.0, 5.0, 16.0),
    (5.0, 9.0, 8.0),
)
COUPON_HEIGHT_MM = COUPON_SECTIONS[-1][1]

LAYER_MM = 0.03


def _breaks(bottom_mm: float, sections) -> tuple[np.ndarray, np.ndarray]:
    z = [sections[0][0]]
    side = [bottom_mm]
    for z0, z1, angle_deg in sections:
        z.append(z1)
        side.append(side[-1] + 2.0 * (z1 - z0) / math.tan(math.radians(angle_deg)))
    return np.array(z), np.array(side)


def pyramid_breaks() -> tuple[np.ndarray, np.ndarray]:
    """(z_mm, side_mm), both shape (2,): the pyramid's bottom and top square."""
    # Written out rather than via tan(45 deg), which is 1 - 1e-16 in floating point.
    return (np.array([0.0, PYRAMID_HEIGHT_MM]),
            np.array([PYRAMID_BOTTOM_MM, PYRAMID_BOTTOM_MM + 2.0 * PYRAMID_HEIGHT_MM]))


def totem_breaks() -> tuple[np.ndarray, np.ndarray]:
    """(z_mm, side_mm), both shape (6,): the totem's section boundaries and side lengths."""
    return _breaks(TOTEM_BOTTOM_MM, TOTEM_SECTIONS)


def _side(z_mm, breaks) -> np.ndarray | float:
    z_b, side_b = breaks
    z = np.asarray(z_mm, dtype=float)
    side = np.interp(z, z_b, side_b)
    # No part below the plate or above the top: side 0 there.
    side = np.where((z < z_b[0]) | (z > z_b[-1]), 0.0, side)
    return float(side) if side.ndim == 0 else side


def pyramid_side_mm(z_mm):
    """Side length [mm] of the inverted pyramid at height z_mm [mm]; arrays broadcast."""
    return _side(z_mm, pyramid_breaks())


def totem_side_mm(z_mm):
    """Side length [mm] of the totem at height z_mm [mm] (piecewise linear); arrays broadcast."""
    return _side(z_mm, totem_breaks())


def _sphere_disc_and_strips(z_mm, radius_mm: float, bore_radius_mm: float):
    """(rho, lo, hi, in_band, in_part) at heights z_mm [mm]: the disc's radius rho [mm], the
    edges e -+ u [mm] of the bores' strips (in the band z lies in) and where z is in a band
    and in the part."""
    z = np.asarray(z_mm, dtype=float)
    rho2 = radius_mm**2 - (z - SPHERE_CENTRE_Z_MM) ** 2
    in_part = (z >= 0.0) & (rho2 > 0.0)
    u = np.zeros_like(z)
    for zb, _ in SPHERE_BORE_PAIRS:
        d2 = bore_radius_mm**2 - (z - zb) ** 2
        u = np.where(d2 > 0.0, np.sqrt(np.maximum(d2, 0.0)), u)
    rho = np.sqrt(np.where(in_part, rho2, 0.0))
    in_band = in_part & (u > 0.0)
    u = np.where(in_band, u, 0.0)
    return rho, SPHERE_BORE_OFFSET_MM - u, SPHERE_BORE_OFFSET_MM + u, in_band, in_part


def _asin_ratio(c, rho):
    """asin(c / rho), 0 where rho = 0 (outside the part, where c is unused)."""
    return np.arcsin(np.clip(c / np.where(rho > 0.0, rho, 1.0), -1.0, 1.0))


def _scalar(x: np.ndarray):
    return float(x) if x.ndim == 0 else x


def sphere_bores_area_mm2(z_mm, radius_mm: float = SPHERE_RADIUS_MM,
                          bore_radius_mm: float = SPHERE_BORE_RADIUS_MM):
    """Section area [mm^2] of the bored sphere at height z_mm [mm]; arrays broadcast.

    radius_mm and bore_radius_mm default to the part's; tests pass the radii of the balls and
    cylinders inside and around the tessellated sphere and bores to bound the mesh's sections."""
    rho, lo, hi, in_band, _ = _sphere_disc_and_strips(z_mm, radius_mm, bore_radius_mm)

    def g(c):
        return c * np.sqrt(np.maximum(rho**2 - c**2, 0.0)) + rho**2 * _asin_ratio(c, rho)

    strips = np.where(in_band, 2.0 * (g(hi) - g(lo)), 0.0)
    return _scalar(math.pi * rho**2 - strips)


def sphere_bores_perimeter_mm(z_mm, radius_mm: float = SPHERE_RADIUS_MM,
                               bore_radius_mm: float = SPHERE_BORE_RADIUS_MM):
    """Perimeter [mm] of all loops of the bored sphere's section at height z_mm [mm].

    Every loop bounds a convex piece (the disc, or its parts between and beyond the strips),
    so a piece inside another has the shorter perimeter: the radii bound the mesh's as they
    do in :func:`sphere_bores_area_mm2`."""
    rho, lo, hi, in_band, _ = _sphere_disc_and_strips(z_mm, radius_mm, bore_radius_mm)
    arcs_cut = 4.0 * rho * (_asin_ratio(hi, rho) - _asin_ratio(lo, rho))
    chords = 4.0 * (np.sqrt(np.maximum(rho**2 - lo**2, 0.0)) + np.sqrt(np.maximum(rho**2 - hi**2, 0.0)))
    return _scalar(2.0 * math.pi * rho + np.where(in_band, chords - arcs_cut, 0.0))


def sphere_bores_loops(z_mm):
    """Loops of the bored sphere's section at height z_mm [mm]: 1, 3 in the bores' bands, 0
    outside the part."""
    _, _, _, in_band, in_part = _sphere_disc_and_strips(
        z_mm, SPHERE_RADIUS_MM, SPHERE_BORE_RADIUS_MM)
    loops = np.where(in_band, 3, np.where(in_part, 1, 0))
    return int(loops) if loops.ndim == 0 else loops


def bracket_width_mm(z_mm):
    """Width [mm] along x of the bracket's section at height z_mm [mm] (0 outside the part)."""
    z = np.asarray(z_mm, dtype=float)
    # tan(45 deg) written out: the chamfer moves the arm's underside out 1 mm per mm of height.
    w = BRACKET_WEB_MM + np.clip(z - BRACKET_CHAMFER_Z_MM, 0.0, BRACKET_REACH_MM)
    return _scalar(np.where((z < 0.0) | (z > BRACKET_HEIGHT_MM), 0.0, w))


def bracket_area_mm2(z_mm):
    """Section area [mm^2] of the bracket at height z_mm [mm]; arrays broadcast."""
    return _scalar(BRACKET_DEPTH_MM * np.asarray(bracket_width_mm(z_mm)))


def bracket_perimeter_mm(z_mm):
    """Perimeter [mm] of the bracket's section (one rectangle) at height z_mm [mm]."""
    w = np.asarray(bracket_width_mm(z_mm))
    return _scalar(np.where(w > 0.0, 2.0 * (BRACKET_DEPTH_MM + w), 0.0))


def bracket_profile_mm() -> np.ndarray:
    """(6, 2) corners (x, z) [mm] of the bracket's profile, counter-clockwise, from the web's
    outer foot."""
    half = (BRACKET_WEB_MM + BRACKET_REACH_MM) / 2.0
    web_x = half - BRACKET_WEB_MM
    tip_z = BRACKET_CHAMFER_Z_MM + BRACKET_REACH_MM
    return np.array([
        [web_x, 0.0], [half, 0.0], [half, BRACKET_HEIGHT_MM], [-half, BRACKET_HEIGHT_MM],
        [-half, tip_z], [web_x, BRACKET_CHAMFER_Z_MM],
    ])


def coupon_side_mm(z_mm):
    """The support coupon's side length [mm] at height z_mm [mm] (scalar or array); a section
    exactly at a step belongs to the prism above it."""
    z = np.asarray(z_mm, dtype=float)
    side = np.zeros_like(z)
    for z0, z1, s in COUPON_SECTIONS:
        side = np.where((z >= z0) & (z < z1), s, side)
    return _scalar(side)
