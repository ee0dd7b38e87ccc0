"""Parts that overlap on the plate are refused (issue 18, row 12: `planner slice a.stl a.stl` built
two pyramids in one place)."""

from typer.testing import CliRunner

from planner.cli import app

runner = CliRunner()


def test_the_same_part_twice_without_offsets_is_refused(tmp_path, examples_dir):
    stl = str(examples_dir / "inverted_pyramid.stl")
    res = runner.invoke(app, ["slice", stl, stl, "--work", str(tmp_path)])
    text = " ".join(res.output.split())
    assert res.exit_code == 2, res.output
    assert "parts inverted_pyramid and inverted_pyramid" in text and "overlap (" in text
    assert "two parts in one place; give each its place with --offset X,Y" in text
    assert not (tmp_path / "layers.csv").exists()
    res = runner.invoke(app, ["slice", stl, stl, "--offset", "0,0", "--offset", "10,0", "--work", str(tmp_path)])
    assert res.exit_code == 2 and "overlap" in res.output  # 24 mm parts 10 mm apart
    res = runner.invoke(app, ["slice", stl, stl, "--offset", "-15,0", "--offset", "15,0", "--work", str(tmp_path)])
    assert res.exit_code == 0, res.output
