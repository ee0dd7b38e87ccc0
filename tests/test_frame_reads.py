"""Frame reads never hang (issue 18, row 5): a frame path that is a FIFO (or a folder) is refused at
once, a read that does not finish is dropped after camera.frame_read_timeout_s; through the machine
protocol the run goes on (and stops as a lost camera when no frame can be read)."""

import os
import shlex
import sys
import textwrap
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import Config
from planner.errors import PlannerError
from planner.runtime import camera as cam
from planner.runtime.camera import frame_files
from planner.runtime.stage import RunOptions, start_run
from planner.workspace import Workspace

runner = CliRunner()
P = cam.CameraParams()


def test_a_fifo_or_a_folder_is_refused_at_once(tmp_path):
    fifo = tmp_path / "frame.npy"
    os.mkfifo(fifo)  # nobody writes it: open() and read() would block for ever
    t0 = time.monotonic()
    with pytest.raises(PlannerError, match="frame.npy: is a FIFO, not a frame file"):
        cam.load_frame(fifo, P)
    (tmp_path / "dir.npy").mkdir()
    with pytest.raises(PlannerError, match="dir.npy: is a folder, not a frame file"):
        cam.load_frame(tmp_path / "dir.npy", P)
    assert time.monotonic() - t0 < 1.0


def test_a_read_that_hangs_is_dropped_after_the_timeout(tmp_path, monkeypatch):
    path = cam.save_frame(tmp_path / "f.npy", np.full((P.height_px, P.width_px), 500.0, np.float32))
    monkeypatch.setattr(frame_files, "_read_all", lambda fd, out: time.sleep(30))  # a hung network share
    params = cam.CameraParams(frame_read_timeout_s=0.2)
    t0 = time.monotonic()
    with pytest.raises(PlannerError, match="frame not read within camera.frame_read_timeout_s = 0.2 s"):
        cam.load_frame(path, params)
    assert time.monotonic() - t0 < 2.0


# Between the planner and the served virtual machine: from layer 3 on, every snapshot's frame is a
# FIFO nobody writes.
PROXY = textwrap.dedent("""
    import json, subprocess, sys
    fifo = sys.argv[1]
    child = subprocess.Popen(sys.argv[2:], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    late = False
    for line in sys.stdin:
        child.stdin.write(line); child.stdin.flush()
        m = json.loads(line)
        late = late or (m.get("op") == "run_layer" and m.get("layer") == 3)
        while True:
            r = json.loads(child.stdout.readline())
            if late and m.get("op") == "snapshot" and r.get("frame"):
                r["frame"] = fifo
            print(json.dumps(r), flush=True)
            if "ok" in r:
                break
""")


def test_a_fifo_frame_through_the_protocol_does_not_hang_the_run(tmp_path, examples_dir):
    w = tmp_path / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    (tmp_path / "proxy.py").write_text(PROXY)
    fifo = tmp_path / "frame.npy"
    os.mkfifo(fifo)
    served = [sys.executable, "-m", "planner.cli", "machine", "virtual", "--stdio", "--work", str(w)]
    proxy = [sys.executable, str(tmp_path / "proxy.py"), str(fifo), *served]
    t0 = time.monotonic()
    with pytest.raises(PlannerError) as err:
        start_run(Workspace(w), Config(), "defaults", RunOptions("static-idt", static_idt_s=1.0, run_id="fifo",
                                                                 machine="exec:" + shlex.join(proxy)))
    assert "the camera read no ILT of inverted_pyramid in 5 layers in a row (3..7: dropped)" in err.value.message
    # why, in the reading's own words: the planner gave up on the frame file
    assert "; last reading: inverted_pyramid: no frame from the camera (dropped: " in err.value.message, err.value.message
    assert time.monotonic() - t0 < 120


def test_a_stop_request_ends_the_camera_retries_at_once():
    """Ctrl-C while the camera faults: no more tries (each may take camera.frame_read_timeout_s)."""
    from planner.runtime.journal import LayerRecord
    from planner.runtime.machines.base import Snapshot
    from planner.runtime.run import Reader, _snap_and_read

    class Blind:
        snapshots = 0

        def now_s(self):
            return 0.0

        def hold(self, seconds, interrupt=None):
            return not (interrupt is not None and interrupt())

        def snapshot(self):
            Blind.snapshots += 1
            return Snapshot(None, 0.0, 0)

    class Ctx:
        parts = ["p"]
        loops = {"p": [[np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])]]}

    reader = Reader(Ctx(), P)
    values, _ = _snap_and_read(Blind(), reader, 1, LayerRecord(1, "", 0.0), 0, 0.8, interrupt=lambda: True)
    assert values == {"p": None} and Blind.snapshots == 1
    Blind.snapshots = 0
    _snap_and_read(Blind(), reader, 1, LayerRecord(1, "", 0.0), 0, 0.8)
    assert Blind.snapshots == 4  # without one: the try and its three retries
