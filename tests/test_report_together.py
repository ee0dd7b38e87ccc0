"""The report's files are replaced together (issue 18, row 18): a Ctrl-C while the report is drawn
leaves the old report whole, and the new one's files arrive all at once."""

import json
import os
import signal

import pytest
from typer.testing import CliRunner

from planner.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def w(sliced_pyramid):
    w = sliced_pyramid("rep")
    for rid in ("a", "b"):
        assert runner.invoke(app, ["run", "--static-idt", "2", "--id", rid, "--work", str(w)]).exit_code == 0
    assert runner.invoke(app, ["report", "a", "--work", str(w)]).exit_code == 0
    return w


def files(w):
    return {p.name: p.read_bytes() for p in (w / "report").iterdir() if p.is_file()}


def test_ctrl_c_while_the_report_is_drawn_leaves_the_old_report_whole(w, monkeypatch):
    from planner.report import figures as F

    before = files(w)
    draw = F.comparison_figure

    def interrupted(*args, **kwargs):
        out = draw(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)  # after metrics.md / metrics.json and a figure are drawn
        return out

    monkeypatch.setattr(F, "comparison_figure", interrupted)
    res = runner.invoke(app, ["report", "a", "b", "--work", str(w)])
    assert res.exit_code == 130, res.output
    assert files(w) == before  # metrics.md still lists run a only, as report.html does
    assert not [p for p in (w / "report").iterdir() if p.name.startswith(".")]


def test_a_new_report_replaces_every_file(w):
    res = runner.invoke(app, ["report", "a", "b", "--work", str(w), "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["runs"] == ["a", "b"] and s["html"] == str(w / "report" / "report.html")
    assert all(os.path.dirname(f["path"]) == str(w / "report") and os.path.exists(f["path"]) for f in s["figures"])
    md = (w / "report" / "metrics.md").read_text()
    assert "b" in md and "compare.png" in (w / "report" / "report.html").read_text()
