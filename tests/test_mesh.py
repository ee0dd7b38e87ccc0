"""Loading, checking, repairing and placing meshes: every bad input is one clear line."""

import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from planner.errors import PlannerError
from planner.slicing import mesh as mesh_mod
from planner.slicing.mesh import load_part


def _box(tmp_path, extents=(10, 10, 5), shift=(0, 0, 0), name="box.stl"):
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(np.array(extents) / 2 + np.array(shift))
    p = tmp_path / name
    m.export(p)
    return p


def test_box_loads_and_sits_on_plate(tmp_path):
    part = load_part(_box(tmp_path))
    assert part.bounds_mm[0, 2] == 0.0
    assert part.height_mm == pytest.approx(5.0)
    assert part.notes == ()
    assert len(part.sha256) == 64


@pytest.mark.parametrize("dz, word", [(7.5, "above"), (-3.0, "below")])
def test_floating_or_sunken_part_is_dropped_and_said(tmp_path, dz, word):
    part = load_part(_box(tmp_path, shift=(0, 0, dz)))
    assert part.bounds_mm[0, 2] == pytest.approx(0.0, abs=1e-6)
    assert any(word in n and "moved onto it" in n for n in part.notes)


def test_offset(tmp_path):
    part = load_part(_box(tmp_path), offset_mm=(40.0, -20.0))
    assert part.bounds_mm[0, :2] == pytest.approx([40.0, -20.0])


def test_missing_empty_garbage_folder(tmp_path):
    with pytest.raises(PlannerError, match="file not found"):
        load_part(tmp_path / "nope.stl")
    empty = tmp_path / "empty.stl"
    empty.write_bytes(b"")
    with pytest.raises(PlannerError, match="file is empty"):
        load_part(empty)
    garbage = tmp_path / "garbage.stl"
    garbage.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(PlannerError, match="garbage.stl"):
        load_part(garbage)
    with pytest.raises(PlannerError, match="is a folder"):
        load_part(tmp_path)


def test_open_mesh_is_repaired_and_reported(tmp_path):
    m = trimesh.creation.box(extents=(10, 10, 10))
    m.apply_translation((5, 5, 5))
    m.update_faces(np.arange(len(m.faces)) != 0)  # one triangle missing: a small hole
    p = tmp_path / "holed.stl"
    m.export(p)
    part = load_part(p)
    assert any("not watertight" in n and "repaired" in n for n in part.notes)
    assert part.solid.volume() == pytest.approx(1000.0, rel=1e-6)


def test_unrepairable_mesh_is_refused(tmp_path):
    m = trimesh.creation.box(extents=(10, 10, 10))
    m.apply_translation((5, 5, 5))
    keep = np.ones(len(m.faces), bool)
    keep[:6] = False  # three whole sides gone: no hole filler closes that
    m.update_faces(keep)
    p = tmp_path / "open.stl"
    m.export(p)
    with pytest.raises(PlannerError, match=r"not watertight \(\d+ open edges\)"):
        load_part(p)


def test_metres_and_inches_are_flagged(tmp_path):
    with pytest.raises(PlannerError, match="looks like metres.*--units m"):
        load_part(_box(tmp_path, extents=(0.02, 0.02, 0.01)))
    with pytest.raises(PlannerError, match="looks like inches.*--units in"):
        load_part(_box(tmp_path, extents=(5, 2.5, 1.375)))
    part = load_part(_box(tmp_path, extents=(5, 2.5, 1.375)), units="in")
    assert part.height_mm == pytest.approx(1.375 * 25.4, rel=1e-6)
    part = load_part(_box(tmp_path, extents=(0.02, 0.02, 0.01)), units="m")
    assert part.height_mm == pytest.approx(10.0, rel=1e-5)


def test_too_large_for_memory_refused_before_loading(tmp_path, monkeypatch):
    p = _box(tmp_path)
    monkeypatch.setattr(mesh_mod, "_available_memory_bytes", lambda: 1000)
    called = []
    monkeypatch.setattr(trimesh, "load", lambda *a, **k: called.append(1))
    with pytest.raises(PlannerError, match="triangles need"):
        load_part(p)
    assert not called


def test_binary_header_triangle_count(tmp_path):
    p = _box(tmp_path)
    assert mesh_mod.estimate_triangles(p) == 12


def test_overlapping_shells_are_united(tmp_path):
    a = trimesh.creation.box(extents=(10, 10, 10))
    a.apply_translation((5, 5, 5))
    b = trimesh.creation.box(extents=(10, 10, 10))
    b.apply_translation((10, 5, 5))  # overlaps a by half
    p = tmp_path / "two.stl"
    trimesh.util.concatenate([a, b]).export(p)
    part = load_part(p)
    assert any("2 shells" in n for n in part.notes)
    assert part.solid.volume() == pytest.approx(1500.0, rel=1e-6)


# -- issue 17 item 5: meshes that used to be sliced wrong or leak an exception --------------

def _write_stl(path, triangles, tail=b""):
    """A binary STL of (n, 3, 3) corners, with ``tail`` bytes appended."""
    tri = np.asarray(triangles, np.float32)
    rec = np.zeros(len(tri), dtype=mesh_mod._STL_RECORD)
    rec["corners"] = tri
    path.write_bytes(b"\0" * 80 + len(tri).to_bytes(4, "little") + rec.tobytes() + tail)
    return path


def _cube(size=10.0, at=(0, 0, 0)):
    m = trimesh.creation.box(extents=(size,) * 3)
    m.apply_translation(np.array(at, float) + size / 2)
    return m


def test_self_intersecting_single_shell_is_sliced_as_its_union(tmp_path):
    """Two cubes welded at one corner are one shell that overlaps itself: the outline's
    areas counted the overlap twice (202 mm² where the union has 140)."""
    from scipy.spatial.transform import Rotation

    from planner.config import Config
    from planner.slicing.slicer import slice_part

    a = _cube()
    b = a.copy()
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec([0, 0, np.pi / 6]).as_matrix() @ Rotation.from_rotvec([0.2, 0, 0]).as_matrix()
    b.apply_transform(turn)
    both = trimesh.util.concatenate([a, b])
    both.merge_vertices()
    assert both.body_count == 1
    p = tmp_path / "welded.stl"
    both.export(p)
    part = load_part(p)
    sp = slice_part(part, Config())
    union = np.array([part.solid.slice(z).area() for z in sp.outline.z_mm])
    assert sp.outline.area_mm2 == pytest.approx(union, rel=1e-6, abs=1e-6)
    # united at load (two bodies at a shared vertex) or per layer (one self-overlapping shell)
    assert any("intersects itself" in n and "union" in n for n in sp.notes) or any("2 shells" in n for n in part.notes)


def test_surface_folded_through_itself_is_refused_with_where(tmp_path):
    """A cube with two top corners pushed through its bottom encloses a region inside out:
    it was sliced with negative areas and hatch."""
    m = _cube()
    v = m.vertices.copy()
    v[(v[:, 2] > 9) & (v[:, 0] > 9), 2] = -5
    p = tmp_path / "folded.stl"
    trimesh.Trimesh(v, m.faces, process=False).export(p)
    from planner.config import Config
    from planner.slicing.slicer import slice_part

    with pytest.raises(PlannerError, match=r"folded.stl: the surface passes through itself.*inside out \(first at layer \d+, z = "):
        slice_part(load_part(p), Config())


def test_non_finite_vertex_is_named(tmp_path):
    tri = _cube().triangles.copy()
    tri[3, 1, 0] = np.nan
    tri[5, 2, 2] = np.inf
    with pytest.raises(PlannerError, match=r"nan.stl: triangle 4, corner 2 is \(nan, .*not a finite coordinate \(2 such"):
        load_part(_write_stl(tmp_path / "nan.stl", tri))


def test_binary_stl_with_trailing_bytes_is_read_and_said(tmp_path):
    p = _write_stl(tmp_path / "tail.stl", _cube().triangles, tail=b"\x00\x13" * 20)
    part = load_part(p)
    assert part.solid.volume() == pytest.approx(1000.0, rel=1e-6)
    assert any("40 bytes after the 12 triangles" in n for n in part.notes)


def _write_3mf(path, mesh, unit="millimeter", transform="1 0 0 0 1 0 0 0 1 0 0 0"):
    import zipfile

    verts = "".join(f'<vertex x="{x}" y="{y}" z="{z}"/>' for x, y, z in mesh.vertices)
    tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in mesh.faces)
    model = (f'<?xml version="1.0" encoding="UTF-8"?><model unit="{unit}" '
             'xmlns="http://schemas.microsoft.com/3dmanufacturing/core/2015/02"><resources>'
             f'<object id="1" type="model"><mesh><vertices>{verts}</vertices><triangles>{tris}</triangles></mesh>'
             f'</object></resources><build><item objectid="1" transform="{transform}"/></build></model>')
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("3D/3dmodel.model", model)
    return path


def test_3mf_is_read_with_its_unit_and_transform(tmp_path):
    p = _write_3mf(tmp_path / "cube.3mf", _cube(1.0), unit="inch", transform="1 0 0 0 1 0 0 0 2 5 0 0")
    part = load_part(p)
    assert part.height_mm == pytest.approx(2 * 25.4)
    assert part.solid.volume() == pytest.approx(2 * 25.4 ** 3, rel=1e-6)
    assert part.bounds_mm[0, 0] == pytest.approx(5 * 25.4)


@pytest.mark.parametrize("name, data, words", [
    ("junk.3mf", b"PK\x03\x04 not a zip", "junk.3mf: not a readable 3MF file"),
    ("part.step", b"ISO-10303-21;", "part.step: unsupported mesh format .step; expected .stl, .3mf"),
])
def test_unreadable_formats_refused_by_name(tmp_path, name, data, words):
    p = tmp_path / name
    p.write_bytes(data)
    with pytest.raises(PlannerError, match=re.escape(words)):
        load_part(p)


# -- issue 17 item 6: inches -----------------------------------------------------------------

@pytest.mark.parametrize("extents, unit", [((0.94, 0.5, 0.3), "inches"), ((0.02, 0.02, 0.01), "metres")])
def test_sub_millimetre_part_is_called_the_unit_that_fits_the_plate(tmp_path, extents, unit):
    with pytest.raises(PlannerError, match=f"looks like {unit}"):
        load_part(_box(tmp_path, extents=extents))


def test_small_part_says_it_may_be_inches(tmp_path):
    part = load_part(_box(tmp_path, extents=(4.7, 3.1, 2.2)))
    assert any("if the file is in inches, rerun with --units in" in n for n in part.notes)


@pytest.mark.slow
def test_memory_guard_holds_for_five_million_triangles_under_a_4_gib_limit(tmp_path):
    """It estimated 300 B per triangle and read only MemAvailable: a 5M-triangle STL passed
    and died in trimesh with a traceback under `ulimit -v 4G` (benchmarks/mesh_memory.py
    measures the real cost)."""
    import resource
    import subprocess
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from mesh_memory import sphere_stl

    stl = tmp_path / "sphere5m.stl"
    n = sphere_stl(stl, 5_010_000)
    assert n >= 5_000_000
    limit = 4 * 2**30

    proc = subprocess.run(
        [sys.executable, "-m", "planner", "slice", str(stl), "--work", str(tmp_path / "w")],
        capture_output=True, text=True, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit)),
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "triangles need" in lines[0] and "sphere5m.stl" in lines[0]
    assert not (tmp_path / "w" / "layers.csv").exists()
