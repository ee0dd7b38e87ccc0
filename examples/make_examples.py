"""Build the paper's test parts with manifold3d and write them as binary STL (mm).

    python examples/make_examples.py [--out examples/stl]

Writes, all centred on x = y = 0 and standing on z = 0 (docs/domain.md, "Test geometries"):

- ``inverted_pyramid.stl``: inverted square frustum, 10 mm tall, all four side faces at a
  45 deg overhang, bottom 4 mm x 4 mm. side(z) = 4 + 2 z mm, area(z) = (4 + 2 z)^2 mm^2
  for 0 <= z <= 10 (16 mm^2 at the bottom, 576 mm^2 at the top). 333 layers at 30 um.
- ``inverted_pyramid_supports.stl``: the pyramid's breakaway line supports
  (:func:`planner.slicing.supports.line_supports`, default parameters: 0.4 mm walls, 0.8 mm
  gaps, supported below 50 deg, so the 45 deg faces are), the support volume only.
- ``totem.stl``: the converging/diverging part, 30 mm tall, five stacked square frustums from
  a 0.4 mm x 0.4 mm bottom: 52 deg (z 0..10), 130 deg (10..15), 50 deg (15..20),
  120 deg (20..25), 48 deg (25..30). A wall at overhang angle a changes the side length by
  2 dz / tan(a), so side(z) is piecewise linear through (0, 0.4), (10, 16.0257),
  (15, 7.6347), (20, 16.0257), (25, 10.2522), (30, 19.2563) mm. 1000 layers at 30 um.

- ``sphere_bores.stl``: a 20 mm sphere cut flat 0.1 mm above its lowest point (a 6.25 mm^2
  foot) with four horizontal 4 mm through-bores in two parallel pairs 4 mm either side of the
  vertical axis: along x at z = 6.9 mm, along y at z = 12.9 mm (a "#" seen from above). 19.9 mm
  tall, 663 layers at 30 um; the area runs from 7.2 mm^2 (layer 1) to 314 mm^2 (the equator)
  and drops to 149 mm^2, in three pieces, at the bores' axes.
- ``support_coupon.stl``: the support calibration coupon, 9 mm tall, square prisms: a 6 mm
  pillar (z 0..3), a 16 mm slab (3..5) whose flat underside overhangs the pillar by 5 mm on
  every side, and an 8 mm column (5..9). Sliced with ``--supports lines``, the slab stands on
  line supports 3 mm tall. Built beside the totem's calibration build so that a log holds a
  part resting on supports (docs/planning-model.md); not one of the test parts. 300 layers.
- ``bracket.stl``: an angle bracket 15 mm (x) x 30 mm (y) x 15 mm (z): a 5 mm web standing on
  the plate and a 10 mm arm at its top whose underside is a 45 deg chamfer from z = 3 to
  13 mm. area(z) = 30 (5 + clip(z - 3, 0, 10)) mm^2, 150 to 450 mm^2; 500 layers at 30 um.

The closed forms live in ``examples/geometry.py`` (``pyramid_side_mm``, ``totem_side_mm``,
``sphere_bores_area_mm2``, ``bracket_area_mm2``, ...) so tests check the meshes against them.

Tessellation: the sphere is a revolved polygon and the bores are prisms, all with
``SEGMENTS`` = 192 segments per turn. The sphere's meridian is a polygon inscribed in the
circle with the same 2 pi / 192 step, so every section of the faceted sphere is a regular
192-gon and the faceted solid lies between the balls of radius R cos^2(pi / 192) and R; a
bore lies between the cylinders of radius r cos(pi / 192) and r. The sections of the mesh
therefore lie between the closed form's sections for those radii: the faceted sphere loses
at most pi R^2 (1 - cos^4(pi / 192)) = 0.168 mm^2 of any section (0.05 % of the equator,
2.7 % of the foot), and the bores' facets add at most 0.28 mm^2 (in the layer
nearest a bore's top or bottom). The mesh has 37k triangles (1.8 MB as binary STL).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import manifold3d as mf
import numpy as np
import trimesh

import geometry
from planner.slicing.supports import line_supports


def frustum(z0_mm: float, z1_mm: float, side0_mm: float, side1_mm: float) -> mf.Manifold:
    """Square frustum centred on the z axis between heights z0_mm and z1_mm [mm]."""
    square = mf.CrossSection.square((side0_mm, side0_mm), center=True)
    scale = side1_mm / side0_mm
    return mf.Manifold.extrude(square, z1_mm - z0_mm, scale_top=(scale, scale)).translate(
        (0.0, 0.0, z0_mm)
    )


def stacked_frustums(z_mm: np.ndarray, side_mm: np.ndarray) -> mf.Manifold:
    """One solid from frustums between consecutive break points (z_mm, side_mm), shape (n,)."""
    pieces = [
        frustum(z_mm[i], z_mm[i + 1], side_mm[i], side_mm[i + 1]) for i in range(len(z_mm) - 1)
    ]
    return mf.Manifold.batch_boolean(pieces, mf.OpType.Add)


def inverted_pyramid() -> mf.Manifold:
    return stacked_frustums(*geometry.pyramid_breaks())


def totem() -> mf.Manifold:
    return stacked_frustums(*geometry.totem_breaks())


# Segments per full turn of the sphere's meridian and its revolution, and of each bore; the
# error bound this gives is in the module docstring (tests/test_examples.py checks it).
SEGMENTS = 192


def sphere_bores() -> mf.Manifold:
    """The 20 mm sphere on its foot, minus the four bores (geometry.py, module docstring)."""
    r_mm, zc_mm = geometry.SPHERE_RADIUS_MM, geometry.SPHERE_CENTRE_Z_MM
    # The meridian, pole to pole, vertices on the circle; cut at the plate, then revolved.
    phi = np.linspace(0.0, np.pi, SEGMENTS // 2 + 1)
    meridian = np.column_stack([r_mm * np.sin(phi), zc_mm - r_mm * np.cos(phi)])
    meridian[[0, -1], 0] = 0.0  # the poles exactly on the axis (sin pi is 1e-16)
    above_plate = mf.CrossSection.square((r_mm + 1.0, 2.0 * r_mm + 1.0))
    ball = mf.Manifold.revolve(mf.CrossSection([meridian]) ^ above_plate, SEGMENTS)
    length_mm = 2.0 * r_mm + 2.0  # through: longer than the sphere is wide
    e_mm = geometry.SPHERE_BORE_OFFSET_MM
    bores = [
        mf.Manifold.cylinder(length_mm, geometry.SPHERE_BORE_RADIUS_MM, -1.0, SEGMENTS, True)
        # Half a segment about its axis: a facet, not an edge, at the bore's top and bottom.
        # An edge there lies in the plane of the sphere's ring of vertices at z_c +- 5 mm (the
        # meridian's vertex at 60 deg), and cutting one by the other leaves 1e-7 mm slivers
        # that float32 STL coordinates collapse (the file was not watertight).
        .rotate((0.0, 0.0, 180.0 / SEGMENTS))
        .rotate((0.0, 90.0, 0.0))  # axis along x
        .translate((0.0, side * e_mm, 0.0))
        .rotate((0.0, 0.0, yaw_deg))
        .translate((0.0, 0.0, z_mm))
        for z_mm, yaw_deg in geometry.SPHERE_BORE_PAIRS
        for side in (-1.0, 1.0)
    ]
    return ball - mf.Manifold.batch_boolean(bores, mf.OpType.Add)


def support_coupon() -> mf.Manifold:
    pieces = [frustum(z0, z1, side, side) for z0, z1, side in geometry.COUPON_SECTIONS]
    return mf.Manifold.batch_boolean(pieces, mf.OpType.Add)


def bracket() -> mf.Manifold:
    """The profile (x, z) extruded along y; rotate by 90 deg about x is exact in manifold3d."""
    depth_mm = geometry.BRACKET_DEPTH_MM
    profile = mf.CrossSection([geometry.bracket_profile_mm()])
    return (mf.Manifold.extrude(profile, depth_mm).rotate((90.0, 0.0, 0.0))
            .translate((0.0, depth_mm / 2.0, 0.0)))


def write_stl(part: mf.Manifold, path: Path) -> None:
    """Binary STL of part at path (vertices in mm, rounded to float32 by the format)."""
    mesh = part.to_mesh64()
    tm = trimesh.Trimesh(
        vertices=np.asarray(mesh.vert_properties)[:, :3],
        faces=np.asarray(mesh.tri_verts),
        process=False,
    )
    path.write_bytes(tm.export(file_type="stl"))


def build(out: Path) -> dict[str, Path]:
    """Write the example STL files into out; returns name -> path."""
    out.mkdir(parents=True, exist_ok=True)
    pyramid = inverted_pyramid()
    parts = {
        "inverted_pyramid": pyramid,
        "inverted_pyramid_supports": line_supports(pyramid),
        "totem": totem(),
        "sphere_bores": sphere_bores(),
        "bracket": bracket(),
        "support_coupon": support_coupon(),
    }
    paths = {}
    for name, part in parts.items():
        paths[name] = out / f"{name}.stl"
        write_stl(part, paths[name])
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parent / "stl",
        help="output folder (default: examples/stl next to this script)",
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    for name, path in build(args.out).items():
        print(f"{path}")
    print(f"built in {time.perf_counter() - start:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
