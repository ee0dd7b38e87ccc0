"""Machine faults from a scripted fake machine (issue 17 item 4): each ends in one line, or is
read around as a camera fault, never a traceback and never a frame read as kelvin that is not."""

import json
import shlex
import sys
import textwrap

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import Config
from planner.errors import PlannerError
from planner.runtime.machines.external import ExternalMachine
from planner.slicing.table import LayerTable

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
        assert m.snapshot().frame is None  # a camera fault: retried, then the plan (run loop)
        log = m.log_path.read_text()
        assert f"holds {mode}, the machine's handshake says float32" in log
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
