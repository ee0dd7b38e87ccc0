"""CLI files: round trips, files written by hand after the CLI v2.0 spec, CLI+ lines, errors."""

from __future__ import annotations

import datetime as dt
import os
import re
import string
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.errors import PlannerError
from planner.slicing import cli_format
from planner.slicing.cli_format import (
    CliHatches,
    CliJob,
    CliLayer,
    CliParameters,
    CliPolyline,
    read_cli,
    write_cli,
)

TOL_MM = 1e-6

SQUARE = np.array([[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]], dtype=float)


def _write_text(tmp_path: Path, text: str, name: str = "job.cli") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode("ascii"))
    return path


# --- a file written by hand, per the spec ---------------------------------------------------

# Integer coordinates in units of 0.005 mm, as integer-style writers produce them.
HAND_WRITTEN = """\
// written by hand after the CLI v2.0 spec //
$$HEADERSTART
$$ASCII
$$UNITS/0.005
$$VERSION/200
$$DATE/070324
$$DIMENSION/0.000000,0.000000,0.030000,10.000000,10.000000,0.060000
$$LAYERS/2
$$LABEL/1,cube
$$LABEL/7,pin, with a comma
$$HEADEREND
$$GEOMETRYSTART
$$LAYER/6
$$POWER/200
$$SPEED/800.5
$$POLYLINE/1,1,5,0,0,2000,0,2000,2000,0,2000,0,0
$$HATCHES/1,2,10,10,1990,10,1990,20,10,20
$$POLYLINE/7,2,2,100,100,200,300
$$LAYER/12
$$POLYLINE/1,1,5,0,0,2000,0,2000,2000,0,2000,0,0
$$GEOMETRYEND
"""

# The same content as other writers lay it out: CRLF, spaces, lower case, a command broken
# over lines, comments in the geometry, $$FOCUS lines, no $$ASCII/$$VERSION/$$LABEL/$$LAYERS.
HAND_WRITTEN_VARIANT = (
    "$$HEADERSTART\r\n"
    "  $$units/ 0.005 // 5 um //\r\n"
    "$$HEADEREND $$GEOMETRYSTART\r\n"
    "$$LAYER/6\r\n"
    "$$FOCUS/0\r\n"
    "$$power/200 $$speed/800.5\r\n"
    "$$POLYLINE/1, 1, 5,\r\n   0,0, 2000,0, 2000,2000, 0,2000, 0,0\r\n"
    "// hatches follow //\r\n"
    "$$HATCHES/1,2,\t10,10,1990,10,1990,20,10,20\r\n"
    "$$POLYLINE/7,2,2,100,100,200,300\r\n"
    "$$LAYER/12\r\n"
    "$$POLYLINE/1,1,5,0,0,2000,0,2000,2000,0,2000,0,0\r\n"
    "$$GEOMETRYEND\r\n"
)


def _assert_hand_written_geometry(job: CliJob) -> None:
    assert job.units_mm == 0.005
    assert [layer.z_mm for layer in job.layers] == pytest.approx([0.03, 0.06], abs=1e-12)
    first, second = job.layers
    assert [(p.label, p.direction) for p in first.polylines] == [(1, 1), (7, 2)]
    np.testing.assert_allclose(first.polylines[0].points_mm, SQUARE, atol=1e-12)
    np.testing.assert_allclose(first.polylines[1].points_mm, [[0.5, 0.5], [1.0, 1.5]], atol=1e-12)
    assert len(first.hatches) == 1 and first.hatches[0].label == 1
    hatches_mm = [[0.05, 0.05, 9.95, 0.05], [9.95, 0.1, 0.05, 0.1]]
    np.testing.assert_allclose(first.hatches[0].vectors_mm, hatches_mm, atol=1e-12)
    # Label 7's line follows label 1's geometry with no $$POWER/$$SPEED of its own.
    assert first.parameters == {1: CliParameters(200.0, 800.5)}
    assert [p.label for p in second.polylines] == [1]
    assert second.hatches == [] and second.parameters == {}


def test_hand_written_file_parses_to_known_values(tmp_path):
    job = read_cli(_write_text(tmp_path, HAND_WRITTEN))
    assert job.labels == {1: "cube", 7: "pin, with a comma"}
    assert job.date == dt.date(2024, 3, 7)
    _assert_hand_written_geometry(job)


def test_layout_variants_of_the_spec_read_the_same(tmp_path):
    job = read_cli(_write_text(tmp_path, HAND_WRITTEN_VARIANT))
    assert job.labels == {} and job.date is None
    _assert_hand_written_geometry(job)


def test_units_scale_integer_coordinates_to_mm(tmp_path):
    text = HAND_WRITTEN.replace("$$UNITS/0.005", "$$UNITS/.001")
    job = read_cli(_write_text(tmp_path, text))
    assert job.units_mm == 0.001
    assert job.layers[0].z_mm == pytest.approx(0.006)
    np.testing.assert_allclose(job.layers[0].polylines[0].points_mm, SQUARE / 5, atol=1e-12)


# --- CLI+ parameters ----------------------------------------------------------------------


def test_parameters_attach_to_the_label_whose_geometry_follows(tmp_path):
    text = """$$HEADERSTART
$$ASCII
$$UNITS/1
$$HEADEREND
$$GEOMETRYSTART
$$LAYER/0.03
$$POWER/150
$$SPEED/700
$$HATCHES/2,1,0,0,1,0
$$POWER/250
$$SPEED/900
$$POLYLINE/1,1,4,0,0,1,0,0,1,0,0
$$HATCHES/1,1,0,0,1,1
$$POLYLINE/2,1,4,5,5,6,5,5,6,5,5
$$LAYER/0.06
$$HATCHES/1,1,0,0,1,1
$$POWER/300
$$SPEED/1000
$$LAYER/0.09
$$HATCHES/2,1,0,0,1,1
$$GEOMETRYEND
"""
    job = read_cli(_write_text(tmp_path, text))
    first, second, third = job.layers
    assert first.parameters == {2: CliParameters(150, 700), 1: CliParameters(250, 900)}
    assert second.parameters == {}  # label 1 runs on the modal 250 W, but the file does not say so
    # Parameters are modal: set at the end of one layer, they hold for the next geometry.
    assert third.parameters == {2: CliParameters(300, 1000)}


def test_writer_puts_parameter_lines_before_their_labels_geometry(tmp_path):
    layer = CliLayer(
        0.03,
        polylines=[CliPolyline(1, 1, SQUARE), CliPolyline(2, 1, SQUARE + 20)],
        hatches=[CliHatches(2, [[20, 21, 30, 21]]), CliHatches(1, [[0, 1, 10, 1]])],
        parameters={2: CliParameters(180.5, 950), 1: CliParameters(200, 800)},
    )
    path = write_cli(tmp_path / "two.cli", CliJob({1: "a", 2: "b"}, [layer], date=dt.date(2024, 3, 7)))
    geometry = path.read_text().split("$$GEOMETRYSTART\n")[1].splitlines()
    assert [line.split(",")[0] for line in geometry] == [
        "$$LAYER/0.03",
        "$$POWER/200",
        "$$SPEED/800",
        "$$POLYLINE/1",
        "$$HATCHES/1",
        "$$POWER/180.5",
        "$$SPEED/950",
        "$$POLYLINE/2",
        "$$HATCHES/2",
        "$$GEOMETRYEND",
    ]
    assert read_cli(path).layers[0].parameters == layer.parameters


def test_writer_header(tmp_path):
    layers = [
        CliLayer(0.03, [CliPolyline(3, 1, SQUARE + [-5, 2])]),
        CliLayer(0.06, [], [CliHatches(3, [[1, 1, 12, 1]])]),
    ]
    job = CliJob({3: "bracket"}, layers, date=dt.date(2024, 3, 7))
    text = write_cli(tmp_path / "h.cli", job).read_text()
    assert text.splitlines()[:10] == [
        "$$HEADERSTART",
        "$$ASCII",
        "$$UNITS/1.000000",
        "$$VERSION/200",
        "$$DATE/070324",
        "$$DIMENSION/-5.000000,1.000000,0.030000,12.000000,12.000000,0.060000",
        "$$LAYERS/2",
        "$$LABEL/3,bracket",
        "$$HEADEREND",
        "$$GEOMETRYSTART",
    ]
    assert "$$POLYLINE/3,1,5,-5.000000,2.000000,5.000000,2.000000," in text


def test_units_other_than_mm_are_written_in_those_units(tmp_path):
    layer = CliLayer(0.03, [CliPolyline(1, 1, SQUARE * 1.2345678)])
    path = write_cli(tmp_path / "um.cli", CliJob({1: "a"}, [layer], units_mm=0.001))
    text = path.read_text()
    assert "$$UNITS/0.001000" in text and "$$LAYER/30\n" in text
    assert "$$POLYLINE/1,1,5,0.000,0.000,12345.678,0.000," in text
    points_mm = read_cli(path).layers[0].polylines[0].points_mm
    np.testing.assert_allclose(points_mm, SQUARE * 1.2345678, atol=TOL_MM)


# --- round trip ------------------------------------------------------------------------------

_coord = st.floats(-300, 300, allow_nan=False, allow_infinity=False)


@st.composite
def _jobs(draw):
    ids = draw(st.lists(st.integers(0, 65535), min_size=1, max_size=3, unique=True))
    name = st.text(string.ascii_letters + string.digits + "_-. ,", max_size=12).map(str.strip)
    labels = {i: draw(name) for i in ids}
    z = 0.0
    layers = []
    for _ in range(draw(st.integers(0, 4))):
        z += draw(st.floats(0.001, 1.0))
        polylines, hatches, parameters = [], [], {}
        for _ in range(draw(st.integers(0, 3))):
            direction = draw(st.sampled_from([0, 1, 2]))
            points = np.array(draw(st.lists(st.tuples(_coord, _coord), min_size=2, max_size=6)))
            if direction != cli_format.OPEN:
                points = np.vstack([points, points[:1]])
            polylines.append(CliPolyline(draw(st.sampled_from(ids)), direction, points))
        for _ in range(draw(st.integers(0, 3))):
            vectors = draw(st.lists(st.tuples(_coord, _coord, _coord, _coord), min_size=1, max_size=5))
            hatches.append(CliHatches(draw(st.sampled_from(ids)), np.array(vectors)))
        layer = CliLayer(z, polylines, hatches, parameters)
        for label in layer.labels():
            if draw(st.booleans()):
                parameters[label] = CliParameters(draw(st.floats(0, 1000)), draw(st.floats(1, 5000)))
        layers.append(layer)
    units = draw(st.sampled_from([1.0, 0.001, 0.005, 0.1]))
    date = draw(st.dates(dt.date(2000, 1, 1), dt.date(2099, 12, 31)))
    return CliJob(labels, layers, units_mm=units, date=date)


def _by_label(layer: CliLayer):
    return {
        label: (
            [(p.direction, p.points_mm) for p in layer.polylines if p.label == label],
            [h.vectors_mm for h in layer.hatches if h.label == label],
        )
        for label in layer.labels()
    }


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(job=_jobs())
def test_write_then_read_returns_the_job(job):
    with tempfile.TemporaryDirectory() as tmp:
        back = read_cli(write_cli(Path(tmp) / "job.cli", job))
    assert back.labels == job.labels and back.date == job.date
    assert back.units_mm == job.units_mm
    assert len(back.layers) == len(job.layers)
    for want, got in zip(job.layers, back.layers):
        assert got.z_mm == pytest.approx(want.z_mm, abs=TOL_MM)
        assert got.labels() == want.labels()
        want_geo, got_geo = _by_label(want), _by_label(got)
        for label, (want_polys, want_hatches) in want_geo.items():
            got_polys, got_hatches = got_geo[label]
            assert [d for d, _ in got_polys] == [d for d, _ in want_polys]
            for (_, a), (_, b) in zip(want_polys, got_polys):
                assert a.shape == b.shape and np.abs(a - b).max() <= TOL_MM
            assert len(got_hatches) == len(want_hatches)
            for a, b in zip(want_hatches, got_hatches):
                assert a.shape == b.shape and np.abs(a - b).max() <= TOL_MM
        assert got.parameters.keys() == want.parameters.keys()
        for label, p in want.parameters.items():
            q = got.parameters[label]
            assert q.power_w == pytest.approx(p.power_w, abs=1e-6)
            assert q.speed_mm_per_s == pytest.approx(p.speed_mm_per_s, abs=1e-6)


# --- writing safely ---------------------------------------------------------------------------


def test_failed_write_leaves_the_old_file_and_no_partial_one(tmp_path, monkeypatch):
    job = CliJob({1: "a"}, [CliLayer(0.03, [CliPolyline(1, 1, SQUARE)])])
    path = write_cli(tmp_path / "job.cli", job)
    before = path.read_bytes()

    def refuse(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cli_format.os, "replace", refuse)
    with pytest.raises(PlannerError, match="job.cli: cannot write: No space left on device"):
        write_cli(path, CliJob({1: "b"}, []))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["job.cli"]


def test_unwritable_directory_is_a_planner_error(tmp_path):
    with pytest.raises(PlannerError, match="cannot write"):
        write_cli(tmp_path / "missing" / "job.cli", CliJob({}, []))


@pytest.mark.parametrize("name", ["two$$dollars", "slash//es", "new\nline", "d\u00fcse"])
def test_part_names_that_would_break_the_file_are_refused(tmp_path, name):
    with pytest.raises(PlannerError, match="cannot be a CLI label"):
        write_cli(tmp_path / "job.cli", CliJob({1: name}, []))
    assert not (tmp_path / "job.cli").exists()


def test_parameters_without_geometry_are_refused(tmp_path):
    layer = CliLayer(0.03, [CliPolyline(1, 1, SQUARE)], parameters={2: CliParameters(200, 800)})
    with pytest.raises(ValueError, match=r"parameters for labels \[2\]"):
        write_cli(tmp_path / "job.cli", CliJob({}, [layer]))


# --- malformed files ----------------------------------------------------------------------

HEAD = "$$HEADERSTART\n$$ASCII\n$$UNITS/1\n$$HEADEREND\n$$GEOMETRYSTART\n$$LAYER/0.03\n"  # lines 1-6
TAIL = "$$GEOMETRYEND\n"

MALFORMED = {
    "no header start": ("$$ASCII\n$$UNITS/1\n$$HEADEREND\n", 1, "expected $$HEADERSTART, found $$ASCII"),
    "not cli at all": ("solid cube\nfacet normal 0 0 1\n", 1, "not a CLI file"),
    "text before the header": ("hello\n" + HEAD + TAIL, 1, "not a CLI file"),
    "binary": ("$$HEADERSTART\n$$BINARY\n$$UNITS/1\n$$HEADEREND", 2, "binary CLI is not supported"),
    "no units": ("$$HEADERSTART\n$$ASCII\n$$HEADEREND\n$$GEOMETRYSTART\n" + TAIL, 3, "no $$UNITS"),
    "units not a number": ("$$HEADERSTART\n$$UNITS/mm\n$$HEADEREND\n", 2, "'mm' is not a number"),
    "no header end": ("$$HEADERSTART\n$$ASCII\n$$UNITS/1\n", 4, "no $$HEADEREND"),
    "geometry in the header": ("$$HEADERSTART\n$$UNITS/1\n$$LAYER/0.03\n", 3, "$$LAYER inside the header"),
    "no geometry start": ("$$HEADERSTART\n$$UNITS/1\n$$HEADEREND\n$$LAYER/1\n", 4, "expected $$GEOMETRYSTART"),
    "geometry before the first layer": (
        "$$HEADERSTART\n$$UNITS/1\n$$HEADEREND\n$$GEOMETRYSTART\n$$HATCHES/1,1,0,0,1,1\n" + TAIL,
        5,
        "$$HATCHES before the first $$LAYER",
    ),
    "hatch count": (HEAD + "$$HATCHES/1,2,0,0,1,1\n" + TAIL, 7, "n = 2 hatches need 8 coordinates, found 4"),
    "polyline count": (HEAD + "$$POLYLINE/1,1,4,0,0,1,0,0,0\n" + TAIL, 7, "n = 4 points need 8 coordinates, found 6"),
    "coordinate not a number": (HEAD + "$$HATCHES/1,1,0,0,abc,1\n" + TAIL, 7, "$$HATCHES: 'abc' is not a number"),
    "empty coordinate": (HEAD + "$$HATCHES/1,1,0,0,,1\n" + TAIL, 7, "$$HATCHES: '' is not a number"),
    "label not an integer": (HEAD + "$$POLYLINE/a1,1,2,0,0,1,1\n" + TAIL, 7, "label id 'a1' is not an integer"),
    "count not an integer": (HEAD + "$$HATCHES/1,1.5,0,0,1,1\n" + TAIL, 7, "hatch count '1.5' is not an integer"),
    "bad direction": (HEAD + "$$POLYLINE/1,5,2,0,0,1,1\n" + TAIL, 7, "direction 5 is not 0"),
    "no parameters": (HEAD + "$$HATCHES\n" + TAIL, 7, "$$HATCHES has no parameters"),
    "layer z not a number": (HEAD + "$$LAYER/0,06\n" + TAIL, 7, "$$LAYER takes one number, found 2"),
    "z going down": (HEAD + "$$LAYER/0.02\n" + TAIL, 7, "z = 0.02 mm is not above"),
    "truncated": (HEAD + "$$HATCHES/1,1,0,0,1,1\n", 8, "no $$GEOMETRYEND: the file is truncated"),
    "after the end": (HEAD + TAIL + "$$LAYER/0.06\n", 8, "$$LAYER after $$GEOMETRYEND"),
    "layer count": (
        "$$HEADERSTART\n$$UNITS/1\n$$LAYERS/3\n$$HEADEREND\n$$GEOMETRYSTART\n$$LAYER/1\n" + TAIL,
        3,
        "$$LAYERS/3 but the geometry has 1 layers",
    ),
    "negative power": (HEAD + "$$POWER/-5\n" + TAIL, 7, "power must not be negative"),
    "power without speed": (HEAD + "$$POWER/200\n$$HATCHES/1,1,0,0,1,1\n" + TAIL, 8, "lack $$SPEED"),
    "two parameter sets for one label": (
        HEAD + "$$POWER/100\n$$SPEED/500\n$$POLYLINE/1,2,2,0,0,1,1\n$$POWER/200\n$$HATCHES/1,1,0,0,1,1\n" + TAIL,
        11,
        "label 1 has two parameter sets",
    ),
    "stray dollars": (HEAD + "$$ 12,3\n" + TAIL, 7, "'$$' is not followed by a command name"),
}


@pytest.mark.parametrize("case", MALFORMED, ids=list(MALFORMED))
def test_malformed_file_names_the_line(tmp_path, case):
    text, line, message = MALFORMED[case]
    path = _write_text(tmp_path, text)
    with pytest.raises(PlannerError) as caught:
        read_cli(path)
    assert str(caught.value).startswith(f"{path}: line {line}: "), str(caught.value)
    assert message in str(caught.value)
    assert "\n" not in str(caught.value)


def test_missing_file_is_a_planner_error(tmp_path):
    with pytest.raises(PlannerError, match=re.escape(f"{tmp_path / 'nope.cli'}: cannot read")):
        read_cli(tmp_path / "nope.cli")


def test_version_and_python_m():
    """`planner --version` and `python -m planner --version` print the package's version."""
    import subprocess
    import sys

    import planner
    from typer.testing import CliRunner

    from planner.cli import app

    res = CliRunner().invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"planner {planner.__version__}"
    out = subprocess.run([sys.executable, "-m", "planner", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == f"planner {planner.__version__}"
