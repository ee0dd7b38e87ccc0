"""planner.slicing.outline (all planes against all faces in numpy) against manifold3d's
sections built loop by loop (planner.slicing.sections), a second method for the same sums."""

import manifold3d as mf
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.config import Config
from planner.slicing.hatching import hatch_totals
from planner.slicing.mesh import load_part
from planner.slicing.outline import plane_outline, solid_mesh
from planner.slicing.sections import layer_count, mid_planes_mm, section_layers
from planner.slicing.slicer import hatch_angles_rad

CFG = Config()


def _both(solid, z):
    return plane_outline(*solid_mesh(solid), z), section_layers(solid, z)


def _assert_same(outline, sections, spacing_mm=0.1):
    n = len(sections.z_mm)
    scale = max(float(sections.area_mm2.max()), 1e-9)
    np.testing.assert_allclose(outline.area_mm2, sections.area_mm2, rtol=1e-6, atol=1e-8 * scale)
    np.testing.assert_allclose(outline.perimeter_mm, sections.perimeter_mm, rtol=1e-6, atol=1e-8)
    assert outline.loop_count.tolist() == sections.loop_count.tolist()
    angles = hatch_angles_rad(n, CFG)
    h_o, c_o = hatch_totals(*outline.edges(), angles, spacing_mm, n)
    h_s, c_s = hatch_totals(*sections.edges(), angles, spacing_mm, n)
    # 10 nm of scan length: a sliver layer at the top of a tilted box (0.3 mm of hatch) differed
    # by 1.7 nm between the two, from manifold3d's rounding of the section's vertices.
    np.testing.assert_allclose(h_o, h_s, rtol=1e-6, atol=1e-5)
    assert c_o.tolist() == c_s.tolist()


# The bracket's corners are on the 0.1 mm grid, so the diagonals of its side faces cut the
# mid-planes on scan lines (outline.py's cut() interpolates each mesh edge one way for that).
@pytest.mark.parametrize("name", ["totem.stl", "inverted_pyramid.stl", "inverted_pyramid_supports.stl",
                                  "sphere_bores.stl", "bracket.stl"])
def test_examples_match_the_sections(examples_dir, name):
    part = load_part(examples_dir / name)
    z = mid_planes_mm(layer_count(part.height_mm, 0.03), 0.03)
    _assert_same(*_both(part.solid, z))


def test_a_real_mesh_with_holes_matches(meshes_dir):
    part = load_part(meshes_dir / "pyslm_frameGuide.stl")
    z = mid_planes_mm(layer_count(part.height_mm, 0.03), 0.03)
    outline, sections = _both(part.solid, z)
    assert outline.loop_count.max() > 1  # holes and islands
    _assert_same(outline, sections)


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(1.0, 20.0), b=st.floats(1.0, 20.0), h=st.floats(0.2, 3.0),
    hole=st.floats(0.1, 0.8), tilt=st.floats(0.0, 40.0), spin=st.floats(0.0, 180.0),
    shift=st.floats(0.001, 0.099),
)
def test_boxes_with_a_hole_match(a, b, h, hole, tilt, spin, shift):
    """A tilted, rotated box with a bore: loops, holes and slanted faces at every angle. Shifted
    off the hatch grid: where a vertex lies exactly on a hatch line the vector count may differ
    by a zero-length pair (hatch_totals' docstring), depending on how the boundary is split."""
    box = mf.Manifold.cube((a, b, h), center=True)
    r = hole * 0.5 * min(a, b)
    bore = mf.Manifold.cylinder(4 * h + 4 * max(a, b), r, r, 24, center=True)
    solid = (box - bore).rotate((tilt, 0.0, spin))
    lo = solid.bounding_box()[2]
    solid = solid.translate((shift, 0.5 * shift, -lo))
    height = solid.bounding_box()[5]
    n = layer_count(height, 0.03)
    z = mid_planes_mm(n, 0.03)
    outline, sections = _both(solid, z)
    _assert_same(outline, sections)
    # and the exact area of a horizontal cut where the box is untilted
    if tilt == 0.0:
        np.testing.assert_allclose(outline.area_mm2, a * b - 12.0 * r * r * np.sin(2.0 * np.pi / 24), rtol=1e-6)


def test_plane_through_vertices_closes_the_loops():
    """Planes exactly at vertex heights: every segment still has a successor, one loop each."""
    tetra = mf.Manifold.hull_points(np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [1, 1, 0.09]], dtype=float))
    z = np.array([0.015, 0.045, 0.09 - 1e-12, 0.075])[[0, 1, 3]]
    outline, sections = _both(tetra, z)
    _assert_same(outline, sections)
    v, f = solid_mesh(tetra)
    at_vertex = plane_outline(v, f, np.array([0.0 + 1e-15, 0.03, 0.06]))
    assert at_vertex.loop_count.tolist() == [1, 1, 1]


def test_empty_layers_and_no_crossings():
    cube = mf.Manifold.cube((1.0, 1.0, 1.0))
    v, f = solid_mesh(cube)
    out = plane_outline(v, f, np.array([-1.0, 0.5, 2.0]))
    assert out.area_mm2.tolist() == pytest.approx([0.0, 1.0, 0.0])
    assert out.loop_count.tolist() == [0, 1, 0]
    assert out.perimeter_mm.tolist() == pytest.approx([0.0, 4.0, 0.0])
