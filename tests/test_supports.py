"""Line supports against the inverted pyramid's closed form (docs/domain.md, "Test geometries").

The pyramid (examples/geometry.py) has side(z) = 4 + 2 z mm, so its face towards -x is the
plane z = -x - 2 over the trapezoid x in [-12, -2], |y| <= -x, and likewise for the other
three faces by symmetry. Everything below is derived from that, not from the generator.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import manifold3d as mf
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "examples"))

import make_examples  # noqa: E402

from planner.errors import PlannerError  # noqa: E402
from planner.slicing.supports import line_supports  # noqa: E402

WALL_MM, GAP_MM, EDGE_MM = 0.4, 0.8, 0.4
LAYER_MM = 0.03
HALF_TOP_MM = 12.0  # half the pyramid's top side
HALF_BOTTOM_MM = 2.0
TOL_MM = 1e-3


@pytest.fixture(scope="module")
def pyramid() -> mf.Manifold:
    return make_examples.inverted_pyramid()


@pytest.fixture(scope="module")
def supports(pyramid) -> mf.Manifold:
    return line_supports(pyramid)


def polygons(section: mf.CrossSection) -> list[Polygon]:
    """Connected components of a section as shapely polygons (outer contour + holes)."""
    out = []
    for piece in section.decompose():
        rings = [np.asarray(c, dtype=float) for c in piece.to_polygons()]
        rings.sort(key=lambda r: -abs(Polygon(r).area))
        out.append(Polygon(rings[0], [r for r in rings[1:]]))
    return out


def _footprint(axis: int, sign: int) -> Polygon:
    # The -x face projects to the trapezoid (-2, -2), (-2, 2), (-12, 12), (-12, -12).
    b, t = HALF_BOTTOM_MM, HALF_TOP_MM
    pts = np.array([(b, -b), (t, -t), (t, t), (b, b)]) * [sign, 1]
    return Polygon(pts if axis == 0 else pts[:, ::-1])


FOOTPRINTS = {(axis, sign): _footprint(axis, sign) for axis in (0, 1) for sign in (-1, 1)}


def face_of(poly: Polygon) -> tuple[int, int]:
    """(axis, sign) of the pyramid face a component lies under: (0, -1) is the -x face."""
    c = poly.centroid
    if abs(c.x) > abs(c.y):
        return 0, int(np.sign(c.x))
    return 1, int(np.sign(c.y))


def walls_per_face(wall_mm, gap_mm, edge_mm) -> int:
    """Strips centred on the face's mid-line, pitch wall + gap, that fit at full width inside
    the face's trapezoid once it retreats edge / 2 from both diagonals (|y| <= 12 - edge/sqrt2
    at the outer edge)."""
    limit = HALF_TOP_MM - edge_mm / 2.0 * math.sqrt(2.0)
    pitch = wall_mm + gap_mm
    k = np.arange(-100, 101)
    return int(np.sum(np.abs(k * pitch) + wall_mm / 2.0 <= limit))


def check_section(section, z_mm, wall_mm, gap_mm, edge_mm) -> dict:
    """Assert the layer section at z_mm is separate walls of the right width, gap, side; returns
    {(axis, sign): number of walls}."""
    comps = polygons(section)
    by_face: dict[tuple[int, int], list[Polygon]] = {}
    for poly in comps:
        axis, sign = face_of(poly)
        by_face.setdefault((axis, sign), []).append(poly)
        pts = np.asarray(poly.exterior.coords)
        along, across = sign * pts[:, axis], np.abs(pts[:, 1 - axis])
        # Under its own face, edge / 2 clear of the other faces' foot prints.
        assert FOOTPRINTS[axis, sign].buffer(1e-6).contains(poly)
        for other, footprint in FOOTPRINTS.items():
            if other != (axis, sign):
                assert footprint.distance(poly) >= edge_mm / 2.0 - 1e-6
        # Under the overhang, out to the face's outer edge and in to the part's section
        # (|x| = 2 + z), unless the diagonal clearance stops the wall short of it.
        part_edge = HALF_BOTTOM_MM + z_mm
        assert along.max() <= HALF_TOP_MM + 1e-6
        assert along.min() >= part_edge - 1e-6
        if across.max() + edge_mm / 2.0 * math.sqrt(2.0) <= part_edge:
            assert along.min() == pytest.approx(part_edge, abs=1e-6)
    for (axis, sign), walls in by_face.items():
        # Walls run downhill (along the face's axis): their extent across it is the thickness.
        spans = sorted(
            (np.asarray(w.exterior.coords)[:, 1 - axis].min(),
             np.asarray(w.exterior.coords)[:, 1 - axis].max())
            for w in walls
        )
        lo, hi = np.array(spans).T
        np.testing.assert_allclose(hi - lo, wall_mm, atol=TOL_MM)
        np.testing.assert_allclose(lo[1:] - hi[:-1], gap_mm, atol=TOL_MM)
        # Centred on the face's mid-line.
        assert 0.5 * (lo.min() + hi.max()) == pytest.approx(0.0, abs=1e-6)
    faces = list(by_face)
    for i, a in enumerate(faces):
        for b in faces[i + 1:]:
            gap = unary_union(by_face[a]).distance(unary_union(by_face[b]))
            assert gap >= edge_mm - 1e-6
    return {face: len(walls) for face, walls in by_face.items()}


def test_supports_do_not_enter_the_part(pyramid, supports):
    assert supports.volume() > 0.0
    assert abs((supports ^ pyramid).volume()) < 1e-6 * supports.volume()


def test_support_volume_matches_closed_form(supports):
    # Wall k under the -x face: |y - 1.2 k| <= 0.2, x from -12 in to -max(2, |y| + d), with
    # d = (edge / 2) sqrt 2 the diagonal clearance; height z = -x - 2 up to the face.
    d = EDGE_MM / 2.0 * math.sqrt(2.0)
    top = HALF_TOP_MM - HALF_BOTTOM_MM

    def column_mm2(y):  # integral of (|x| - 2) dx from |x| = max(2, |y| + d) to 12
        inner = max(0.0, abs(y) + d - HALF_BOTTOM_MM)
        return (top**2 - inner**2) / 2.0

    pitch = WALL_MM + GAP_MM
    n = walls_per_face(WALL_MM, GAP_MM, EDGE_MM)
    total = 0.0
    for k in range(-(n // 2), n // 2 + 1):
        a, b = k * pitch - WALL_MM / 2.0, k * pitch + WALL_MM / 2.0
        total += quad(column_mm2, a, b, points=[c for c in (-2 + d, 2 - d) if a < c < b])[0]
    assert supports.volume() == pytest.approx(4.0 * total, rel=1e-6)


@pytest.mark.parametrize("layer", [1, 34, 100, 167, 250, 300, 333])
def test_layer_sections_are_separate_walls(supports, layer):
    z = (layer - 0.5) * LAYER_MM
    counts = check_section(supports.slice(z), z, WALL_MM, GAP_MM, EDGE_MM)
    n = walls_per_face(WALL_MM, GAP_MM, EDGE_MM)
    assert n == 19
    assert counts == {(0, -1): n, (0, 1): n, (1, -1): n, (1, 1): n}


def test_supports_stand_on_the_plate(supports):
    lo = supports.bounding_box()
    assert lo[2] == pytest.approx(0.0, abs=1e-9)
    assert lo[5] == pytest.approx(10.0, abs=1e-6)
    # The foot print on the plate is all walls: 76 of them.
    assert len(polygons(supports.slice(0.0))) == 76


@pytest.mark.parametrize(
    "x, y",
    [(-7.0, 0.0), (10.5, 3.6), (3.6, -9.0), (-6.0, 11.0), (-2.6, 0.0), (11.9, -1.2)],
)
def test_support_top_meets_the_underside(supports, pyramid, x, y):
    # Points on wall mid-lines (multiples of the 1.2 mm pitch across the face).
    underside = max(abs(x), abs(y)) - HALF_BOTTOM_MM
    below, above = underside - LAYER_MM, underside + LAYER_MM
    p = Point(x, y)
    assert any(poly.contains(p) for poly in polygons(supports.slice(below)))
    assert not any(poly.contains(p) for poly in polygons(supports.slice(above)))
    assert any(poly.contains(p) for poly in polygons(pyramid.slice(above)))


@pytest.mark.parametrize("x, y", [(-7.0, 0.6), (10.5, 4.2), (0.0, 0.0)])
def test_nothing_in_the_gaps_or_under_the_plate_face(supports, x, y):
    p = Point(x, y)
    for z in (0.015, 0.3, 4.0):
        assert not any(poly.contains(p) for poly in polygons(supports.slice(z)))


@pytest.mark.parametrize(
    "angle_deg, supported",
    [(30.0, True), (45.0, True), (48.0, True), (50.5, False), (52.0, False), (60.0, False)],
)
def test_only_faces_below_the_overhang_limit(angle_deg, supported):
    grow = 2.0 * 8.0 / math.tan(math.radians(angle_deg))
    part = make_examples.frustum(0.0, 8.0, 3.0, 3.0 + grow)
    assert line_supports(part, overhang_deg=50.0).is_empty() is not supported


def test_straight_prism_needs_no_support():
    prism = mf.Manifold.cube((5.0, 5.0, 10.0), center=True).translate((0.0, 0.0, 5.0))
    assert line_supports(prism).is_empty()


def test_steeper_limit_leaves_the_pyramid_unsupported(pyramid):
    assert line_supports(pyramid, overhang_deg=40.0).is_empty()


def test_horizontal_overhang_gets_walls_along_x():
    # A table: 1.6 mm square stem, 11 mm square slab from z = 5 to 6.
    stem = mf.Manifold.cube((1.6, 1.6, 5.0), center=True).translate((0.0, 0.0, 2.5))
    slab = mf.Manifold.cube((11.0, 11.0, 1.0), center=True).translate((0.0, 0.0, 5.5))
    table = stem + slab
    sup = line_supports(table)
    assert abs((sup ^ table).volume()) < 1e-6 * sup.volume()
    comps = polygons(sup.slice(2.5))
    # Walls at y = 1.2 k, |k| <= 4; the one at y = 0 is split by the stem.
    assert len(comps) == 10
    for c in comps:
        x0, y0, x1, y1 = c.bounds
        assert y1 - y0 == pytest.approx(WALL_MM, abs=TOL_MM)
        assert x1 - x0 > 3.0
    assert sup.bounding_box()[5] == pytest.approx(5.0, abs=1e-9)
    # 9 walls over 11 mm, 5 mm tall, less the stem's 1.6 mm of the middle one.
    assert sup.volume() == pytest.approx((9 * 11.0 - 1.6) * WALL_MM * 5.0, rel=1e-6)


def test_totem_walls_only_under_its_48_deg_section_and_cut_by_the_part():
    # Of the totem's overhangs (52, 50, 48 deg; examples/geometry.py) only the 48 deg one is
    # below the 50 deg limit. Its foot print is the ring between the squares of side
    # side(25) and side(30); its walls rise from the plate past the lower sections, which
    # must be cut out of them.
    import geometry

    totem = make_examples.totem()
    sup = line_supports(totem)
    assert sup.volume() > 0.0
    assert abs((sup ^ totem).volume()) < 1e-6 * sup.volume()
    half_inner = geometry.totem_side_mm(25.0) / 2.0
    inner = Polygon([(-half_inner, -half_inner), (half_inner, -half_inner),
                     (half_inner, half_inner), (-half_inner, half_inner)])
    for z in (0.015, 5.0, 12.0, 17.0, 22.0, 27.0):
        section = unary_union(polygons(sup.slice(z)))
        assert section.area > 0.0
        assert section.intersection(inner).area < 1e-9


def test_empty_part_gives_empty_support():
    assert line_supports(mf.Manifold()).is_empty()


@pytest.mark.parametrize(
    "kwargs",
    [{"wall_mm": 0.0}, {"gap_mm": -1.0}, {"edge_gap_mm": -0.1}, {"overhang_deg": 90.0},
     {"overhang_deg": float("nan")}],
)
def test_bad_parameters_raise_planner_error(pyramid, kwargs):
    with pytest.raises(PlannerError):
        line_supports(pyramid, **kwargs)


@settings(max_examples=10, deadline=None)
@given(
    wall=st.floats(0.2, 1.0),
    gap=st.floats(0.3, 2.0),
    edge=st.floats(0.1, 1.0),
    layer=st.integers(1, 320),
)
def test_any_pattern_keeps_its_widths_gaps_and_edge_gaps(pyramid, wall, gap, edge, layer):
    sup = line_supports(pyramid, wall_mm=wall, gap_mm=gap, edge_gap_mm=edge)
    assert abs((sup ^ pyramid).volume()) < 1e-6 * sup.volume()
    z = (layer - 0.5) * LAYER_MM
    counts = check_section(sup.slice(z), z, wall, gap, edge)
    assert len(counts) == 4
    assert len(set(counts.values())) == 1  # the four faces alike
