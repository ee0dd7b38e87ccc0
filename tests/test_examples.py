"""The example parts against their closed forms (docs/domain.md, "Test geometries").

Volumes are checked with the exact frustum formula V = h/3 (A1 + A2 + sqrt(A1 A2)) per
section; the side lengths at the break points against numbers worked out by hand from the
overhang angles (a wall at angle a changes the side by 2 dz / tan a). The bored sphere and the
bracket are sliced by planner's slicer, from the committed STL files as a user would, and
their layer areas compared with geometry.py's A(z).
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "examples"))

import geometry  # noqa: E402
import make_examples  # noqa: E402

LAYER_MM = 0.03
NAMES = ("inverted_pyramid", "inverted_pyramid_supports", "totem", "sphere_bores", "bracket", "support_coupon")


def frustum_volume_mm3(z_mm, side_mm) -> float:
    z, s = np.asarray(z_mm, float), np.asarray(side_mm, float)
    a = s**2
    return float(np.sum((z[1:] - z[:-1]) / 3.0 * (a[:-1] + a[1:] + np.sqrt(a[:-1] * a[1:]))))


# Break points worked out by hand (tan 52 = 1.27994, tan 50 = 1.19175, tan 60 = 1.73205,
# tan 48 = 1.11061).
PYRAMID = ([0.0, 10.0], [4.0, 24.0], 10.0, 16.0)
TOTEM = (
    [0.0, 10.0, 15.0, 20.0, 25.0, 30.0],
    [0.4, 16.0257, 7.6347, 16.0257, 10.2522, 19.2563],
    30.0,
    0.16,
)


@pytest.fixture(scope="module")
def stl_dir(tmp_path_factory) -> Path:
    """Run the real script once, as a user would."""
    out = tmp_path_factory.mktemp("stl")
    done = subprocess.run(
        [sys.executable, str(REPO / "examples" / "make_examples.py"), "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def meshes(stl_dir) -> dict[str, trimesh.Trimesh]:
    return {name: trimesh.load(stl_dir / f"{name}.stl", force="mesh") for name in NAMES}


def test_break_points_match_hand_values():
    z, side = geometry.totem_breaks()
    np.testing.assert_allclose(z, TOTEM[0])
    np.testing.assert_allclose(side, TOTEM[1], atol=1e-4)
    z, side = geometry.pyramid_breaks()
    np.testing.assert_allclose(side, PYRAMID[1], rtol=0, atol=0)


def test_closed_forms_between_break_points():
    z = np.linspace(0.0, 10.0, 41)
    np.testing.assert_allclose(geometry.pyramid_side_mm(z), 4.0 + 2.0 * z, rtol=1e-15)
    # Inside section 4 (converging 120 deg): each face moves in by dz / tan 60.
    assert geometry.totem_side_mm(22.0) == pytest.approx(TOTEM[1][3] - 4.0 / math.sqrt(3.0), abs=1e-4)
    assert geometry.totem_side_mm(-0.1) == 0.0 and geometry.totem_side_mm(30.1) == 0.0


@pytest.mark.parametrize("name, spec", [("inverted_pyramid", PYRAMID), ("totem", TOTEM)])
def test_stl_is_one_watertight_solid_of_the_closed_form_volume(meshes, name, spec):
    z_b, side_b, height, bottom_mm2 = spec
    mesh = meshes[name]
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(mesh.split(only_watertight=False)) == 1
    exact = frustum_volume_mm3(*getattr(geometry, name.split("_")[-1] + "_breaks")())
    assert mesh.volume == pytest.approx(exact, rel=1e-6)
    # ...and the hand-rounded break points agree to their rounding.
    assert mesh.volume == pytest.approx(frustum_volume_mm3(z_b, side_b), rel=1e-4)
    lo, hi = mesh.bounds
    assert lo[2] == 0.0 and hi[2] == pytest.approx(height, abs=1e-5)
    np.testing.assert_allclose(lo[:2], -hi[:2], atol=1e-6)  # centred on x = y = 0
    assert hi[0] == pytest.approx(max(side_b) / 2.0, abs=1e-4)
    # Bottom: faces pointing straight down at z = 0.
    down = (mesh.face_normals[:, 2] < -0.999999) & (mesh.triangles_center[:, 2] < 1e-9)
    assert mesh.area_faces[down].sum() == pytest.approx(bottom_mm2, rel=1e-6)


@pytest.mark.parametrize("name, spec", [("inverted_pyramid", PYRAMID), ("totem", TOTEM)])
def test_side_faces_have_the_paper_overhang_angles(meshes, name, spec):
    mesh = meshes[name]
    z_b = spec[0]
    angles = {
        "inverted_pyramid": [45.0],
        "totem": [section[2] for section in geometry.TOTEM_SECTIONS],
    }[name]
    side = np.abs(mesh.face_normals[:, 2]) < 0.999999
    # Overhang angle from the plate, outside the part: arccos(-n_z) of the outward normal.
    angle = np.degrees(np.arccos(-mesh.face_normals[side, 2]))
    section = np.searchsorted(z_b, mesh.triangles_center[side, 2]) - 1
    np.testing.assert_allclose(angle, np.asarray(angles)[section], atol=1e-3)


@pytest.mark.parametrize(
    "build, side_mm", [(make_examples.inverted_pyramid, geometry.pyramid_side_mm),
                       (make_examples.totem, geometry.totem_side_mm),
                       (make_examples.support_coupon, geometry.coupon_side_mm)],
)
def test_sections_are_squares_of_the_closed_form_side(build, side_mm):
    part = build()
    height = part.bounding_box()[5]
    for z in np.linspace(0.01, height - 0.01, 37):
        section = part.slice(z)
        # CrossSection rounds coordinates to 1e-8 mm (Clipper2), hence the absolute tolerances.
        assert section.area() == pytest.approx(side_mm(z) ** 2, rel=1e-9, abs=1e-6)
        x0, y0, x1, y1 = section.bounds()
        assert (x1 - x0, y1 - y0) == pytest.approx((side_mm(z), side_mm(z)), abs=1e-7)


@pytest.mark.parametrize(
    "build, layers", [(make_examples.inverted_pyramid, 333), (make_examples.totem, 1000),
                      (make_examples.support_coupon, 300)]
)
def test_layer_count_at_30_um_mid_planes(build, layers):
    part = build()
    assert part.slice((layers - 0.5) * LAYER_MM).area() > 0.0
    assert part.slice((layers + 0.5) * LAYER_MM).is_empty()


def test_totem_reaches_10_mm2_within_100_layers():
    z = (np.arange(1, 101) - 0.5) * LAYER_MM
    area = geometry.totem_side_mm(z) ** 2
    first = int(np.argmax(area >= 10.0)) + 1
    assert area[-1] >= 10.0 and first == 60
    assert make_examples.totem().slice(z[first - 1]).area() >= 10.0
    assert make_examples.totem().slice(z[first - 2]).area() < 10.0


def test_supports_stl_matches_the_generator(meshes):
    from planner.slicing.supports import line_supports

    mesh = meshes["inverted_pyramid_supports"]
    assert mesh.is_watertight
    assert len(mesh.split(only_watertight=False)) == 76  # 19 walls under each face
    expected = line_supports(make_examples.inverted_pyramid()).volume()
    assert mesh.volume == pytest.approx(expected, rel=1e-6)
    assert mesh.bounds[0][2] == 0.0


# The faceted sphere lies between the balls of radius R cos^2(pi / n) and R, a faceted bore
# between the cylinders of radius r cos(pi / n) and r (make_examples.py, "Tessellation"), so
# the mesh's sections lie between the closed form's for (R cos^2, r) and for (R, r cos).
_COS = math.cos(math.pi / make_examples.SEGMENTS)
SPHERE_LOW = dict(radius_mm=geometry.SPHERE_RADIUS_MM * _COS**2,
                  bore_radius_mm=geometry.SPHERE_BORE_RADIUS_MM)
SPHERE_HIGH = dict(radius_mm=geometry.SPHERE_RADIUS_MM,
                   bore_radius_mm=geometry.SPHERE_BORE_RADIUS_MM * _COS)
# float32 STL coordinates move the vertices of a ~60 mm section boundary by <= 1e-6 mm.
F32_MM2 = 1e-3


def _sphere_volume_mm3(**radii) -> float:
    from scipy.integrate import quad

    # The bands' edges are where A(z) has a square-root kink.
    edges = [zb + s * geometry.SPHERE_BORE_RADIUS_MM for zb, _ in geometry.SPHERE_BORE_PAIRS for s in (-1, 1)]
    v, _ = quad(lambda z: geometry.sphere_bores_area_mm2(z, **radii), 0.0, geometry.SPHERE_HEIGHT_MM,
                points=edges, limit=200, epsabs=1e-8)
    return v


def test_sphere_and_bracket_closed_forms_by_hand():
    # rho(z_c) = R: the equator is the full disc; the first layer and the foot, pi (2 R h - h^2).
    assert geometry.sphere_bores_area_mm2(geometry.SPHERE_CENTRE_Z_MM) == pytest.approx(100.0 * math.pi)
    assert geometry.sphere_bores_area_mm2(0.0) == pytest.approx(math.pi * 1.99)
    assert geometry.sphere_bores_area_mm2(0.015) == pytest.approx(math.pi * (20.0 * 0.115 - 0.115**2))
    # On the lower bores' axis (z_c - 3): rho^2 = 91, strips 2..6 mm either side.
    rho = math.sqrt(91.0)
    seg = [c * math.sqrt(91.0 - c * c) + 91.0 * math.asin(c / rho) for c in (2.0, 6.0)]
    assert geometry.sphere_bores_area_mm2(6.9) == pytest.approx(91.0 * math.pi - 2.0 * (seg[1] - seg[0]))
    assert geometry.sphere_bores_area_mm2(6.9) == pytest.approx(148.8412, abs=1e-4)
    assert geometry.sphere_bores_loops(np.array([0.0, 4.8, 5.0, 6.9, 9.9, 12.9, 19.9, 20.0])).tolist() == [
        1, 1, 3, 3, 1, 3, 1, 0]
    assert geometry.sphere_bores_perimeter_mm(9.9) == pytest.approx(20.0 * math.pi)
    # The sphere's volume without bores, cap cut off: 4/3 pi R^3 - pi h^2 (3 R - h) / 3; each
    # bore pair removes less than two full cylinders 2 rho_max long.
    whole = 4.0 / 3.0 * math.pi * 1000.0 - math.pi * 0.01 * (30.0 - 0.1) / 3.0
    no_bores = _sphere_volume_mm3(bore_radius_mm=1e-9)
    assert no_bores == pytest.approx(whole, rel=1e-9)
    assert whole - 4 * math.pi * 4.0 * 20.0 < _sphere_volume_mm3() < whole
    # Bracket: 150 mm^2 on the web, the chamfer half way up at z = 8 (5 + 5 mm wide), 450 on top.
    z = np.array([0.0, 2.0, 3.0, 8.0, 13.0, 14.0, 15.0, 15.1])
    assert geometry.bracket_area_mm2(z).tolist() == [150.0, 150.0, 150.0, 300.0, 450.0, 450.0, 450.0, 0.0]
    assert geometry.bracket_perimeter_mm(8.0) == 2.0 * (30.0 + 10.0)
    np.testing.assert_array_equal(geometry.bracket_profile_mm()[[0, 1, 3]],
                                  [[2.5, 0.0], [7.5, 0.0], [-7.5, 15.0]])


def test_sphere_stl_is_one_watertight_solid_between_its_bounds(meshes):
    mesh = meshes["sphere_bores"]
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(mesh.split(only_watertight=False)) == 1
    assert _sphere_volume_mm3(**SPHERE_LOW) < mesh.volume < _sphere_volume_mm3(**SPHERE_HIGH)
    lo, hi = mesh.bounds
    assert lo[2] == 0.0 and hi[2] == pytest.approx(geometry.SPHERE_HEIGHT_MM, abs=1e-6)
    np.testing.assert_allclose(lo[:2], -hi[:2], atol=1e-6)
    np.testing.assert_allclose(hi[:2], geometry.SPHERE_RADIUS_MM, atol=1e-6)  # meridians on +-x, +-y
    foot = (mesh.face_normals[:, 2] < -0.999999) & (mesh.triangles_center[:, 2] < 1e-9)
    assert (geometry.sphere_bores_area_mm2(0.0, **SPHERE_LOW) < mesh.area_faces[foot].sum()
            < geometry.sphere_bores_area_mm2(0.0))
    assert len(mesh.faces) < 50_000  # 1.8 MB of binary STL


def test_bracket_stl_is_the_profile_extruded(meshes):
    mesh = meshes["bracket"]
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(mesh.split(only_watertight=False)) == 1
    web, reach, z0 = geometry.BRACKET_WEB_MM, geometry.BRACKET_REACH_MM, geometry.BRACKET_CHAMFER_Z_MM
    height, depth = geometry.BRACKET_HEIGHT_MM, geometry.BRACKET_DEPTH_MM
    assert mesh.volume == pytest.approx(depth * (web * height + reach**2 / 2 + reach * (height - z0 - reach)),
                                        rel=1e-12)
    np.testing.assert_array_equal(mesh.bounds, [[-7.5, -15.0, 0.0], [7.5, 15.0, 15.0]])
    # The only downward faces: the foot of the web on the plate and the 45 deg chamfer.
    down = mesh.face_normals[:, 2] < -1e-9
    angle = np.degrees(np.arccos(-mesh.face_normals[down, 2]))
    on_plate = mesh.triangles_center[down, 2] < 1e-9
    np.testing.assert_allclose(angle[on_plate], 0.0, atol=1e-6)
    np.testing.assert_allclose(angle[~on_plate], geometry.BRACKET_OVERHANG_DEG, atol=1e-6)
    assert mesh.area_faces[down][on_plate].sum() == pytest.approx(web * depth)
    assert mesh.area_faces[down][~on_plate].sum() == pytest.approx(math.sqrt(2.0) * reach * depth)


@pytest.fixture(scope="module")
def sliced(examples_dir):
    from planner.config import Config
    from planner.slicing.mesh import load_part
    from planner.slicing.slicer import slice_plate

    parts = [load_part(examples_dir / f"{name}.stl") for name in ("sphere_bores", "bracket")]
    assert all(not p.notes for p in parts)  # nothing repaired, nothing moved
    table = slice_plate(parts, Config()).table
    return {name: table.of_part(name) for name in ("sphere_bores", "bracket")}


def test_sliced_sphere_areas_lie_within_the_tessellation_bounds(sliced):
    t = sliced["sphere_bores"]
    assert len(t) == 663 and t.z_mm[-1] == pytest.approx(19.875)
    np.testing.assert_allclose(t.z_mm, (np.arange(1, 664) - 0.5) * LAYER_MM)
    low = geometry.sphere_bores_area_mm2(t.z_mm, **SPHERE_LOW)
    high = geometry.sphere_bores_area_mm2(t.z_mm, **SPHERE_HIGH)
    assert np.all(t.area_mm2 >= low - F32_MM2) and np.all(t.area_mm2 <= high + F32_MM2)
    # ...which is within 0.17 mm^2 below and 0.28 mm^2 above the exact sections (the bound
    # make_examples.py states), 0.1 % of any layer above 150 mm^2.
    exact = geometry.sphere_bores_area_mm2(t.z_mm)
    assert np.max(exact - low) == pytest.approx(math.pi * 100.0 * (1.0 - _COS**4), rel=1e-6)
    assert np.max(exact - low) < 0.17 and np.max(high - exact) < 0.28
    big = exact > 150.0
    assert np.all(np.abs(t.area_mm2[big] / exact[big] - 1.0) < 1e-3)
    np.testing.assert_array_equal(t.contours, geometry.sphere_bores_loops(t.z_mm))
    # Each loop bounds a convex piece, and of two nested convex pieces the inner one has the
    # shorter perimeter: the same bounds hold for the contours.
    assert np.all(t.contour_mm >= geometry.sphere_bores_perimeter_mm(t.z_mm, **SPHERE_LOW) - 1e-4)
    assert np.all(t.contour_mm <= geometry.sphere_bores_perimeter_mm(t.z_mm, **SPHERE_HIGH) + 1e-4)
    # Within 1.3 % of the exact perimeter (near the poles, where rho is 1.5 mm), 0.1 % above
    # 150 mm^2.
    exact_mm = geometry.sphere_bores_perimeter_mm(t.z_mm)
    np.testing.assert_allclose(t.contour_mm, exact_mm, rtol=1.3e-2)
    np.testing.assert_allclose(t.contour_mm[big], exact_mm[big], rtol=1e-3)
    assert t.area_mm2[0] == pytest.approx(7.18, abs=0.1)
    assert t.area_mm2.max() == pytest.approx(100.0 * math.pi, abs=0.17)


def test_sliced_bracket_matches_its_closed_form(sliced):
    t = sliced["bracket"]
    assert len(t) == 500 and t.z_mm[-1] == pytest.approx(14.985)
    # Planar faces and float32-exact corners: the sections are the closed form's rectangles.
    np.testing.assert_allclose(t.area_mm2, geometry.bracket_area_mm2(t.z_mm), rtol=1e-9)
    np.testing.assert_allclose(t.contour_mm, geometry.bracket_perimeter_mm(t.z_mm), rtol=1e-9)
    assert set(t.contours.tolist()) == {1}
    assert (t.area_mm2.min(), t.area_mm2.max()) == pytest.approx((150.0, 450.0))
    # Hatch: scan lines on the global grid (j + 1/2) 0.1 mm, along x on odd layers (300 lines
    # across the 30 mm depth, each w long), along y on even ones (the lines between the arm's
    # underside at x = 7.5 - w, never on the grid, and the web's face at x = 7.5, each 30 mm).
    width = geometry.bracket_width_mm(t.z_mm)
    along_y = np.floor(7.5 / 0.1 - 0.5) - np.ceil((7.5 - width) / 0.1 - 0.5) + 1
    odd = t.layer % 2 == 1
    np.testing.assert_allclose(t.hatch_angle_deg, np.where(odd, 0.0, 90.0))
    np.testing.assert_allclose(t.hatch_mm, np.where(odd, 300 * width, 30.0 * along_y), rtol=1e-9)
    np.testing.assert_array_equal(t.hatch_vectors, np.where(odd, 300, along_y))


def test_bracket_chamfer_gets_line_supports_through_the_cli(tmp_path, examples_dir):
    from typer.testing import CliRunner

    from planner.artefacts.layers import LayerTable
    from planner.cli import app

    work = tmp_path / "w"
    done = CliRunner().invoke(app, ["slice", str(examples_dir / "bracket.stl"), "--supports", "lines",
                                    "--work", str(work)])
    assert done.exit_code == 0, done.output
    t = LayerTable.from_csv(work / "layers.csv")
    # Under the chamfer's 10 mm x 30 mm footprint: walls along x (its downhill direction),
    # 0.4 mm thick at a 1.2 mm pitch across y, centred: y = 1.2 k for |k| <= 12 (25 walls; the
    # next would stick out of the footprint). Each runs from the arm's tip (x = -7.5) to the
    # part, which at height z is at x = 2.5 - clip(z - 3, 0, 10).
    length_mm = geometry.BRACKET_REACH_MM - np.clip(t.z_mm - geometry.BRACKET_CHAMFER_Z_MM, 0.0, 10.0)
    np.testing.assert_allclose(t.support_area_mm2, 25 * 0.4 * length_mm, rtol=1e-6, atol=1e-6)
    assert t.support_area_mm2[0] == pytest.approx(100.0) and t.support_area_mm2[-1] == 0.0
    # The chamfer's last supported layer is the one below the arm's tip at z = 13 mm.
    assert np.flatnonzero(t.support_area_mm2 > 0)[-1] + 1 == 433
    np.testing.assert_allclose(t.area_mm2, geometry.bracket_area_mm2(t.z_mm), rtol=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_committed_stl_files_are_up_to_date(meshes, name):
    committed = REPO / "examples" / "stl" / f"{name}.stl"
    assert committed.exists(), "run python examples/make_examples.py"
    mesh = trimesh.load(committed, force="mesh")
    assert mesh.volume == pytest.approx(meshes[name].volume, rel=1e-9)
    np.testing.assert_allclose(mesh.bounds, meshes[name].bounds, atol=1e-9)


def test_the_coupon_rests_on_walls_under_its_slab_only(tmp_path, examples_dir):
    """Sliced with line supports, the coupon's walls stand on the plate under the slab's
    overhang, 3 mm tall (layers 1..100, the pillar's), and end where the slab begins: their
    section, about a third of the overhang (0.4 mm walls at a 1.2 mm pitch), is what rests
    under the slab's first layer."""
    from typer.testing import CliRunner

    from planner.artefacts.layers import LayerTable
    from planner.cli import app

    res = CliRunner().invoke(app, ["slice", str(examples_dir / "support_coupon.stl"), "--supports", "lines",
                                   "--work", str(tmp_path)])
    assert res.exit_code == 0, res.output
    t = LayerTable.from_csv(tmp_path / "layers.csv")
    z = np.asarray(t.z_mm)
    s = np.asarray(t.support_area_mm2)
    assert np.all(s[z < 3.0] > 0) and np.all(s[z > 3.0] == 0)
    overhang = 16.0**2 - 6.0**2
    assert 0.25 * overhang < s[0] < 0.4 * overhang
