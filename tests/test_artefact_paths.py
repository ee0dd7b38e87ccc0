"""Artefacts hold no absolute path of the user's machine, and every sidecar names the unit of
every column of its table (issue 17 item 9)."""

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.workspace import column_units, shown_path

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def _ok(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return res


@pytest.mark.slow
def test_no_absolute_path_in_plan_prediction_report_and_every_column_has_a_unit(tmp_path, examples_dir):
    work = tmp_path / "w"
    _ok("slice", examples_dir.resolve() / "inverted_pyramid.stl", "--work", work.resolve())
    _ok("predict", "--t-ref", "620C", "--work", work.resolve())
    _ok("optimize", "--t-ref", "620C", "--work", work.resolve())
    _ok("run", "--static-idt", "2", "--work", work.resolve(), "--id", "r1")
    _ok("export", "r1", "--work", work.resolve())
    _ok("report", "--work", work.resolve())
    checked = [work / "plan.json", work / "prediction.json", *sorted((work / "report").glob("*.html")),
               *sorted((work / "report").glob("*.json")), *sorted((work / "report").glob("*.md"))]
    for path in checked:
        text = path.read_text()
        for absolute in (str(tmp_path), str(tmp_path.resolve()), str(ROOT)):
            assert absolute not in text, (path.name, absolute)
    for table in [work / "layers.csv", work / "plan.csv", work / "prediction.csv", work / "runs" / "r1" / "build_log.csv"]:
        header = next(csv.reader(table.open()))
        units = json.loads(table.with_suffix(".json").read_text())["units"]
        assert [c for c in header if c not in units] == [], table.name


def test_shown_path_is_never_absolute(tmp_path):
    import planner

    assert shown_path(tmp_path / "plan.csv", tmp_path) == "plan.csv"
    builtin = Path(planner.__file__).parent / "thermal" / "default_model.json"
    assert shown_path(builtin, tmp_path) == "planner/thermal/default_model.json"
    assert not Path(shown_path(tmp_path.parent / "x.stl", tmp_path)).is_absolute()


def test_a_column_without_a_unit_is_a_bug():
    assert column_units(["part", "layer", "ilt_cooled_k", "g_w_per_k"], {})["g_w_per_k"] == "W/K"
    with pytest.raises(ValueError, match="'colour' has no unit"):
        column_units(["colour"], {})
