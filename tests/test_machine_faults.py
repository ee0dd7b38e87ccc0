"""Machine faults from a scripted fake machine (issue 17 item 4): each ends in one line, or is
read around as a camera fault, never a traceback and never a frame read as kelvin that is not."""

import json
import shlex
import sys
import textwrap

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.layers import LayerTable
from planner.cli import app
from planner.config import Config
from planner.errors import PlannerError
from planner.runtime.machines.external import ExternalMachine

runner = CliRunner()

FAKE = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    mode, frames = sys.argv[1], sys.argv[2]
    t = 0.0
    for line in sys.stdin:
        m = json.loads(line)
        op, r = m["op"], {"id": m["id"], "ok": True, "time_s": t}
        if op == "hello":
            caps = {"parts": [{"id": "inverted_pyramid", "layers": 333}], "bounds": {"power_w": [140, 200]},
                    "clock": "simulated", "state": False,
                    "frame": {"formats": ["npy"], "shape": [384, 512], "dtype": "float32", "unit": "K, radiant"}}
            if mode == "huge-timeout":
                caps["timeouts_s"] = {op: 1e300 for op in ("start", "snapshot", "stop", "ping")}
            if mode == "int-dtype-handshake":
                caps["frame"]["dtype"] = "int16"
            r.update(protocol=m["protocol"], machine="fake", capabilities=caps)
        elif op == "start":
            time.sleep(0.1)
            r.update(layer=1, status="paused")
        elif op == "snapshot":
            kind = {"int16": np.int16, "uint8": np.uint8}.get(mode, np.float32)
            path = f"{frames}/frame-{m['id']}.npy"
            np.save(path, np.full((384, 512), 250 if mode == "uint8" else 600, dtype=kind))
            r.update(frame=path, frame_time_s=t, seq=0)
        elif op == "stop":
            r.update(status="stopped")
        else:
            r = {"id": m["id"], "ok": False, "error": {"code": "unknown_op", "message": op}}
        print(json.dumps(r), flush=True)
""")


@pytest.fixture(scope="module")
def table(tmp_path_factory, examples_dir):
    w = tmp_path_factory.mktemp("faults")
    res = runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)])
    assert res.exit_code == 0, res.output
    return LayerTable.from_csv(w / "layers.csv")


@pytest.fixture
def fake(tmp_path):
    script = tmp_path / "fake_machine.py"
    script.write_text(FAKE)
    return lambda mode: shlex.join([sys.executable, str(script), mode, str(tmp_path)])


def test_a_huge_advertised_timeout_is_waited_in_slices(table, fake):
    """A handshake with timeouts of 1e300 s crashed the run: OverflowError: timestamp out of range."""
    m = ExternalMachine(fake("huge-timeout"), Config(), table)
    try:
        m.start_job(1)
        snap = m.snapshot()
        assert snap.frame is not None and float(snap.frame[0, 0]) == 600.0
    finally:
        m.stop()


@pytest.mark.parametrize("mode", ["int16", "uint8"])
def test_a_frame_of_another_dtype_than_the_handshake_is_not_read_as_kelvin(table, fake, mode):
    """An int16 frame of 600 was read as 600 K: dwell 0, 191.8 kJ against 139.7 kJ."""
    m = ExternalMachine(fake(mode), Config(), table)
    try:
        m.start_job(1)
        snap = m.snapshot()
        assert snap.frame is None  # a camera fault: retried, then the plan (run loop)
        log = m.log_path.read_text()
        assert f"holds {mode}, the machine's handshake says float32" in log
        # the reason reaches the readings (the journal's warning, a camera-loss stop), not only the
        # machine log, which is deleted at the end of a run that cites it nowhere
        assert f"holds {mode}, the machine's handshake says float32" in snap.dropped_why
        from types import SimpleNamespace

        from planner.runtime.camera import read_ilt

        roi = SimpleNamespace(part="p", n_pixels=9)  # a dropped frame reads no pixel of it
        reading = read_ilt(None, [roi], None, dropped_why=snap.dropped_why)["p"]
        assert reading.reason == f"no frame from the camera (dropped: {snap.dropped_why})"
    finally:
        m.stop()


def test_a_handshake_announcing_integer_frames_is_refused(table, fake):
    with pytest.raises(PlannerError) as err:
        ExternalMachine(fake("int-dtype-handshake"), Config(), table)
    msg = err.value.message
    assert 'capabilities.frame.dtype "int16": frames hold radiant temperature in K' in msg and "\n" not in msg
    import re
    from pathlib import Path

    log = re.search(r"machine log (\S+?);?(?: |$)", msg)
    if log:  # kept for the user since the message cites it; the test has read it
        Path(log.group(1)).unlink()


# -- faults in the middle of a build, through `planner run` -------------------------------------

BRIDGE = __import__("pathlib").Path(__file__).with_name("doc_bridge.py")


@pytest.fixture(scope="module")
def work(tmp_path_factory, examples_dir):
    w = tmp_path_factory.mktemp("faultrun")
    res = runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)])
    assert res.exit_code == 0, res.output
    return w


def _run(work, tmp_path, fault, run_id):
    import subprocess

    truth = tmp_path / f"{run_id}.jsonl"
    bridge = shlex.join([sys.executable, str(BRIDGE), str(work), str(tmp_path / "frames"), str(truth), fault])
    proc = subprocess.run([sys.executable, "-m", "planner", "run", "--static-idt", "2", "--work", str(work),
                           "--id", run_id, "--machine", "exec:" + bridge], capture_output=True, text=True, timeout=300)
    ops = (tmp_path / f"{run_id}.jsonl.ops").read_text().split()
    return proc, ops


@pytest.mark.parametrize("fault, words", [
    ("nan:5", "NaN is not valid JSON"),
    ("wrong-id:5", "reply for request"),
    ("garbage:5", "a line that breaks the protocol: not JSON"),
    ("truncated:5", "a line that breaks the protocol: not JSON"),
    ("stdout-log:5", "a line that breaks the protocol"),
    ("refuse-power:5", "machine_fault: laser interlock open"),
    ("die:5", "exited with code 3"),
])
def test_a_fault_mid_build_stops_in_one_line_laser_off_journal_intact(work, tmp_path, fault, words):
    import re
    from pathlib import Path

    from planner.runtime.journal import Journal

    run_id = "f-" + fault.split(":")[0]
    proc, ops = _run(work, tmp_path, fault, run_id)
    assert proc.returncode == 4, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    lines = [s for s in proc.stderr.replace("\r", "\n").splitlines() if s.startswith("planner: ")]
    # "laser off" only where the machine answered stop; one that exited (or broke off mid-line and
    # exited) was not there to confirm it
    gone = "exited" in words or "truncated" in fault
    tail = "the machine did not confirm the laser off (check it), journal intact" if gone else "laser off, journal intact"
    assert len(lines) == 1 and words in lines[0] and lines[0].endswith(tail), lines
    with Journal(work / "runs" / run_id / "journal.sqlite") as j:
        assert j.last_layer() == 4
    if not gone:
        assert ops[-1] == "stop"  # the machine was still there: stop sent
    log = re.search(r"machine log (\S+?);?(?: |$)", lines[0])
    if log:
        Path(log.group(1)).unlink()


def test_a_frame_from_the_future_is_read_around_with_a_warning(work, tmp_path):
    from planner.runtime.journal import Journal

    proc, ops = _run(work, tmp_path, "future-frame:5", "f-future")
    assert proc.returncode == 0, proc.stderr[-2000:]
    with Journal(work / "runs" / "f-future" / "journal.sqlite") as j:
        events = [str(e) for e in j.events()]
        snaps = j.snapshots()
    assert any("after the request" in e for e in events), events[:10]
    faults = set(np.asarray(snaps["fault"]).tolist())
    assert "late" in faults
