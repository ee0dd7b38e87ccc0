"""`planner slice` and `planner config` end to end, through the real CLI."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.layers import COLUMNS, LayerTable
from planner.cli import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_slice_writes_table_and_sidecar(tmp_path, examples_dir):
    work = tmp_path / "w"
    res = run("slice", examples_dir / "inverted_pyramid.stl", "--work", work, "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["parts"][0]["layers"] == 333
    table = LayerTable.from_csv(work / "layers.csv")
    assert len(table) == 333
    meta = json.loads((work / "layers.json").read_text())
    assert meta["units"]["area_mm2"] == "mm^2"
    assert meta["inputs"][0]["sha256"] and len(meta["inputs"][0]["sha256"]) == 64
    assert meta["config"]["process"]["layer_thickness_mm"] == 0.03
    assert meta["planner_version"]
    assert list(meta["columns"]) == list(COLUMNS)
    assert summary["parts"][0]["exposure_s"] == pytest.approx(table.exposure_s.sum())


def test_json_output_is_one_object_on_stdout(tmp_path, examples_dir):
    proc = subprocess.run(
        [sys.executable, "-m", "planner.cli", "slice", str(examples_dir / "inverted_pyramid.stl"),
         "--work", str(tmp_path), "--json"],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1
    assert json.loads(lines[0])["layers_max"] == 333


def _binary_box() -> bytes:
    import io

    import trimesh

    buf = io.BytesIO()
    trimesh.creation.box(extents=(5, 5, 5)).export(buf, file_type="stl")
    return buf.getvalue()


def _write(path, data):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(
    "setup, words",
    [
        (lambda d: d / "missing.stl", "missing.stl: file not found"),
        (lambda d: _write(d / "empty.stl", b""), "empty.stl: file is empty"),
        (lambda d: _write(d / "junk.stl", b"\x00junk" * 40), "junk.stl"),
        (lambda d: _write(d / "cut.stl", _binary_box()[:400]),
         "cut.stl: truncated binary STL: its header says 12 triangles (684 bytes), the file has 400 bytes"),
    ],
)
def test_bad_input_one_line_nonzero_no_table(tmp_path, setup, words):
    path = setup(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "planner.cli", "slice", str(path), "--work", str(tmp_path / "w")],
        capture_output=True, text=True,
    )
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("planner: ") and words in lines[0]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "w" / "layers.csv").exists()


def test_failed_slice_keeps_previous_complete_table(tmp_path, examples_dir):
    work = tmp_path / "w"
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", work).exit_code == 0
    before = (work / "layers.csv").read_bytes()
    res = run("slice", tmp_path / "nope.stl", "--work", work)
    assert res.exit_code != 0
    assert (work / "layers.csv").read_bytes() == before
    assert not [p for p in work.iterdir() if p.name.endswith(".tmp")]


def test_layer_thicker_than_part(tmp_path):
    import trimesh

    m = trimesh.creation.box(extents=(10, 10, 0.2))
    m.apply_translation((5, 5, 0.1))
    m.export(tmp_path / "flat.stl")
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "config.toml").write_text("[process]\nlayer_thickness_mm = 0.5\n")
    res = run("slice", tmp_path / "flat.stl", "--work", tmp_path / "w")
    assert res.exit_code == 2
    assert "less than half a layer" in res.output


def test_layer_far_too_thin_is_refused_before_slicing(tmp_path):
    """layer_thickness_mm = 1e-9 (a unit slip) sliced 3e9 layers until the kernel killed the
    process (out of memory); now one line naming the layer count and the key."""
    import trimesh

    m = trimesh.creation.box(extents=(5, 5, 3))
    m.apply_translation((0, 0, 1.5))
    m.export(tmp_path / "box.stl")
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "config.toml").write_text("[process]\nlayer_thickness_mm = 1e-9\n")
    res = run("slice", tmp_path / "box.stl", "--work", tmp_path / "w", "--json")
    assert res.exit_code == 2
    assert "3000000000 layers at process.layer_thickness_mm = 1e-09, more than the 100000" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert json.loads(res.stdout)["exit_code"] == 2  # with --json, the error on stdout too
    assert not (tmp_path / "w" / "layers.csv").exists()


def test_bad_config_value_is_named(tmp_path, examples_dir):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[process]\npower_min_w = 210.0\n")
    res = run("slice", examples_dir / "inverted_pyramid.stl", "--work", tmp_path, "--config", cfg)
    assert res.exit_code == 2
    assert "process.power_min_w = 210 is above process.power_max_w = 200" in res.output


def test_config_init_then_show(tmp_path):
    res = run("config", "init", "--work", tmp_path)
    assert res.exit_code == 0
    assert (tmp_path / "config.toml").exists()
    assert run("config", "init", "--work", tmp_path).exit_code == 2  # no silent overwrite
    res = run("config", "show", "--work", tmp_path, "--json")
    data = json.loads(res.stdout)
    assert data["source"].endswith("config.toml")
    assert data["config"]["machine"]["recoat_s"] == 10.5


def test_multi_part_plate(tmp_path, examples_dir):
    res = run(
        "slice", examples_dir / "inverted_pyramid.stl", examples_dir / "inverted_pyramid.stl",
        "--offset", "-30,0", "--offset", "30,0", "--work", tmp_path, "--json",
    )
    assert res.exit_code == 0, res.output
    table = LayerTable.from_csv(tmp_path / "layers.csv")
    assert table.parts == ["inverted_pyramid", "inverted_pyramid-2"]
    a, b = table.of_part("inverted_pyramid"), table.of_part("inverted_pyramid-2")
    assert np.allclose(a.area_mm2, b.area_mm2, rtol=1e-6)


def test_help_starts_fast():
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "planner.cli", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "slice" in proc.stdout
    # heavy libraries are imported by the commands that need them, not at start-up
    proc = subprocess.run(
        [sys.executable, "-c", "import sys, planner.cli; print(sorted(m for m in ('numpy','trimesh','casadi','scipy') if m in sys.modules))"],
        capture_output=True, text=True,
    )
    assert proc.stdout.strip() == "[]"


@pytest.mark.parametrize("args, name", [(["--id", "a=b"], "'a=b'"), (["--id", "a,b"], "'a,b'"),
                                        (["--id", "a/b"], "'a/b'"), (["--id", " a"], "' a'"), (None, "'x=1'")])
def test_part_ids_that_would_break_t_ref_or_order_are_refused(tmp_path, examples_dir, args, name):
    """A part id is how --t-ref PART=T, --order A,B and the journal name a part: one holding
    '=', ',', '/' or padding spaces (given with --id, or a file's stem) is a one-line error."""
    import shutil

    stl = examples_dir / "inverted_pyramid.stl"
    if args is None:
        stl = shutil.copyfile(stl, tmp_path / "x=1.stl")
    res = run("slice", stl, *(args or []), "--work", tmp_path / "w")
    assert res.exit_code != 0 and f"part id {name}" in res.output and "give --id NAME" in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "w" / "layers.csv").exists()


def test_a_surface_without_volume_says_why_it_is_not_watertight(tmp_path):
    """A flat, two-sided square has no open edge; the message says what is wrong instead of
    '0 open edges'."""
    import trimesh

    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]],
                           faces=[[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], process=False)
    path = tmp_path / "flat.stl"
    flat.export(path)
    res = run("slice", path, "--work", tmp_path / "w")
    assert res.exit_code != 0 and "no open edges, but edges shared by more than two triangles" in res.output
    assert "0 open edges" not in res.output and len(res.output.strip().splitlines()) == 1


@pytest.mark.parametrize("toml, message", [
    # layers.csv got NaN hatch lengths and exposure times, and the command succeeded
    ("[process]\nhatch_spacing_mm = 1e-300\n", "process.hatch_spacing_mm = 1e-300 is outside the allowed range "
                                               "[0.001, 10.0]: LPBF hatches are 0.02..0.5 mm apart"),
    ("[material]\nelement_height_m = 1e-300\n", "material.element_height_m = 1e-300 is outside the allowed range"),
])
def test_absurd_config_lengths_are_refused_before_slicing(tmp_path, examples_dir, toml, message):
    cfg = tmp_path / "planner.toml"
    cfg.write_text(toml)
    res = run("slice", examples_dir / "inverted_pyramid.stl", "--work", tmp_path / "w", "--config", cfg)
    assert res.exit_code == 2 and f"planner: {cfg}: {message}" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "w" / "layers.csv").exists()


def test_a_supports_stl_sliced_as_a_part_gets_a_hint(tmp_path, examples_dir):
    """examples/stl/inverted_pyramid_supports.stl (the pyramid's support volume only) was sliced
    as a part without a word; the name says what it is (the examples' and `--supports lines`'s
    PART_supports.stl), so the slice warns and says how to slice it as supports."""
    supports = examples_dir / "inverted_pyramid_supports.stl"
    res = run("slice", supports, "--work", tmp_path)
    assert res.exit_code == 0, res.output
    warning = (f"the file name says supports, but it is sliced as a part of its own (inverted_pyramid_supports); "
               f"to slice it as the supports of its part: planner slice {examples_dir / 'inverted_pyramid.stl'} "
               f"--supports {supports}")
    assert f"warning: {supports}: {warning}" in " ".join(res.output.split())  # the console wraps
    meta = json.loads((tmp_path / "layers.json").read_text())
    assert warning in meta["inputs"][0]["notes"]
    # the part itself, and the supports given as --supports, are not warned about
    res = run("slice", examples_dir / "inverted_pyramid.stl", "--supports", supports, "--work", tmp_path)
    assert res.exit_code == 0 and "warning" not in res.output, res.output


# -- issue 17 item 6: placement --------------------------------------------------------------

def test_part_in_plate_coordinates_is_centred_with_a_note(tmp_path, meshes_dir):
    counter = meshes_dir / "trimesh_counter.unitsmm.STL"
    res = run("slice", counter, "--work", tmp_path / "w")
    assert res.exit_code == 0, res.output
    assert "centred on the plate" in res.output and "--place keep" in res.output
    entry = json.loads((tmp_path / "w" / "layers.json").read_text())["inputs"][0]
    lo, hi = np.array(entry["bounds_mm"])
    assert (lo[:2] + hi[:2]) / 2 == pytest.approx([0, 0], abs=1e-6)
    assert entry["placed_mm"] != [0.0, 0.0]
    res = run("slice", counter, "--work", tmp_path / "k", "--place", "keep")
    assert res.exit_code == 2 and "outside the 400 mm plate" in res.output and "--place center" in res.output


def test_place_x_y_and_keep(tmp_path, examples_dir):
    res = run("slice", examples_dir / "totem.stl", "--work", tmp_path, "--place", "50,-20", "--json")
    assert res.exit_code == 0, res.output
    lo, hi = np.array(json.loads((tmp_path / "layers.json").read_text())["inputs"][0]["bounds_mm"])
    assert (lo[:2] + hi[:2]) / 2 == pytest.approx([50, -20], abs=1e-6)
    res = run("slice", examples_dir / "totem.stl", "--work", tmp_path, "--place", "195,0")
    assert res.exit_code == 2 and "--place 195,0 puts the part at" in res.output
    res = run("slice", examples_dir / "totem.stl", "--work", tmp_path, "--place", "left")
    assert res.exit_code == 2 and "--place 'left': expected center, keep or X,Y" in res.output


def test_part_larger_than_the_plate_is_refused(tmp_path):
    import trimesh

    m = trimesh.creation.box(extents=(420, 20, 5))
    p = tmp_path / "long.stl"
    m.export(p)
    res = run("slice", p, "--work", tmp_path / "w")
    assert res.exit_code == 2 and "part is 420.0 x 20.0 mm, larger than the 400 mm plate" in res.output
