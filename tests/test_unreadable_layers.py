"""Layers the camera cannot read are said (issue 17 item 11): a journal warning with the
reason, a note in the run figure, and the reason in `planner fit`'s "without a G solution"."""

import json

import manifold3d as m3
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from planner.cli import app
from planner.runtime.journal import Journal

runner = CliRunner()


def _ok(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return res


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A 0.6 mm pin (20 layers, under the camera's 9 pixels) under a 10 mm block."""
    root = tmp_path_factory.mktemp("unread")
    pin = m3.Manifold.cube((0.6, 0.6, 0.6)).translate((-0.3, -0.3, 0.0))
    block = m3.Manifold.cube((10.0, 10.0, 1.5)).translate((-5.0, -5.0, 0.6))
    mesh = (pin + block).to_mesh()
    path = root / "pin.stl"
    trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts)).export(path)
    w = root / "w"
    _ok("slice", path, "--work", w)
    _ok("run", "--static-idt", "2", "--work", w, "--id", "r1")
    return w


def test_journal_warns_once_per_unreadable_stretch_with_the_reason(work):
    with Journal(work / "runs" / "r1" / "journal.sqlite") as j:
        events = [e for e in j.events() if "could not be read" in str(e)]
        ilt = j.part_layers("pin")["ilt_k"]
    assert len(events) == 1
    unread = np.flatnonzero(~np.isfinite(ilt.astype(float))) + 1
    assert unread[0] == 1 and len(unread) >= 15
    text = str(events[0])
    assert f"layers 1..{unread[-1]}" in text and "roi_min_pixels" in text


def test_run_figure_notes_the_unreadable_layers(work):
    res = _ok("report", "--work", work, "--json")
    report = json.loads(res.stdout.strip().splitlines()[-1])
    run_fig = next(f for f in report["figures"] if f["name"] == "run_r1")
    assert "Hatched: layers 1.." in run_fig["caption"] and "could not read" in run_fig["caption"]


def test_fit_says_why_layers_have_no_g_solution(work):
    _ok("export", "r1", "--work", work)
    res = _ok("fit", work / "runs" / "r1" / "build_log.csv", "--layers", "30:60", "--family", "area", "--work", work)
    assert "without a G solution: pin:1.." in res.output
    assert "no measured ILT, missing (the camera could not read this layer or the next" in res.output
