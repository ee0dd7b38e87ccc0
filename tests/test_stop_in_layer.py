"""A stop request while the virtual machine computes a layer acts inside the layer, not after it
(issue 18 row 6: a stop honoured inside every long loop), and the resumed build equals an
uninterrupted one."""

import os
import signal

import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import Config
from planner.runtime.journal import Journal
from planner.runtime.stage import RunOptions, resume_run, start_run
from planner.runtime.virtual import plate as vplate
from planner.workspace import Workspace

runner = CliRunner()


@pytest.fixture
def w(tmp_path, examples_dir):
    w = tmp_path / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    return w


def _opts(run_id):
    return RunOptions("closed-loop", seed=1, t_ref_k={"": 893.15}, buffer_layers=2, run_id=run_id, max_layers=8)


def test_a_stop_in_a_layer_stops_inside_it_and_the_resumed_build_equals_an_uninterrupted_one(w, monkeypatch):
    cfg, ws = Config(), Workspace(w)
    start_run(ws, cfg, "ref", _opts("ref"))
    expose = vplate.VirtualPlate.expose
    seen = {"steps_after_stop": 0, "stopped": False}

    def expose_and_stop(self, part, *args, **kwargs):
        if self.layers_done(part) == 4 and not seen["stopped"]:  # layer 5 starts: Ctrl-C / SIGTERM now
            seen["stopped"] = True
            os.kill(os.getpid(), signal.SIGTERM)
        return expose(self, part, *args, **kwargs)

    step = vplate.VirtualPlate._step

    def counted_step(self, *args, **kwargs):
        if seen["stopped"]:
            seen["steps_after_stop"] += 1
        return step(self, *args, **kwargs)

    monkeypatch.setattr(vplate.VirtualPlate, "expose", expose_and_stop)
    monkeypatch.setattr(vplate.VirtualPlate, "_step", counted_step)
    start_run(ws, cfg, "cut", _opts("cut"))
    journal = w / "runs" / "cut" / "journal.sqlite"
    with Journal(journal) as j:
        assert j.last_layer() == 4 and j.meta()["finished"] is False  # layer 5 dropped, not committed
    # the plate stopped within one check of the request, not at the end of the layer's stepping
    assert seen["steps_after_stop"] <= vplate.STOP_CHECK_STEPS
    monkeypatch.setattr(vplate.VirtualPlate, "expose", expose)
    monkeypatch.setattr(vplate.VirtualPlate, "_step", step)
    assert resume_run(ws, cfg, "cut", max_layers=8)["last_layer"] == 8
    ref, cut = Journal(w / "runs" / "ref" / "journal.sqlite").dump(), Journal(journal).dump()
    assert cut["layers"] == ref["layers"]
    assert cut["part_layers"] == ref["part_layers"]
    assert cut["snapshots"] == ref["snapshots"]
