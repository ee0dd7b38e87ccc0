"""A machine whose clock goes backwards is a protocol error (issue 18, row 16); one whose handshake
bounds are narrower than the powers the run may ask is refused before the first layer (row 21)."""

import shlex
import sys
import textwrap

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import Config
from planner.errors import PlannerError
from planner.runtime.journal import Journal
from planner.runtime.stage import RunOptions, start_run
from planner.workspace import Workspace

runner = CliRunner()

# Between the planner and the served virtual machine, a clock set back: `PROXY N SHIFT MACHINE...`
# from run_layer N on reports every time SHIFT seconds earlier (a time server, a restarted PLC);
# `PROXY restore 0 MACHINE...` counts every time from the restore's reply on from that reply's, as
# a machine whose clock restarts at 0 on resume would (the served machine's own clock goes on).
PROXY = textwrap.dedent("""
    import json, subprocess, sys
    when, shift = sys.argv[1], float(sys.argv[2])
    child = subprocess.Popen(sys.argv[3:], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    late = False
    for line in sys.stdin:
        child.stdin.write(line); child.stdin.flush()
        m = json.loads(line)
        late = late or (when != "restore" and m.get("op") == "run_layer" and m.get("layer") == int(when))
        while True:
            r = json.loads(child.stdout.readline())
            if when == "restore" and m.get("op") == "restore" and "time_s" in r:
                late, shift = True, r["time_s"]
            if late:
                for f in ("time_s", "t_start_s", "t_exposed_s", "t_recoated_s", "frame_time_s"):
                    if isinstance(r.get(f), (int, float)):
                        r[f] -= shift
            print(json.dumps(r), flush=True)
            if "ok" in r:
                break
""")


@pytest.fixture(scope="module")
def ws(sliced_pyramid):
    w = sliced_pyramid("clock")
    (w / "proxy.py").write_text(PROXY)
    return Workspace(w)


def served(ws, *extra) -> list[str]:
    return [sys.executable, "-m", "planner.cli", "machine", "virtual", "--stdio", "--work", str(ws.root),
            *map(str, extra)]


def test_a_machine_clock_that_goes_back_stops_the_run_as_a_protocol_error(ws):
    proxy = [sys.executable, str(ws.root / "proxy.py"), "5", "1000", *served(ws)]
    with pytest.raises(PlannerError) as err:
        start_run(ws, Config(), "defaults", RunOptions("static-idt", static_idt_s=2.0, run_id="back",
                                                       machine="exec:" + shlex.join(proxy)))
    msg = err.value.message
    assert "\n" not in msg and err.value.exit_code == 4, msg
    assert msg.startswith("run back: machine virtual: run_layer (layer 5): time_s ") and \
        "s before the last reply's" in msg and "the machine's clock must not go backwards" in msg, msg
    assert msg.endswith("stopped after layer 4, laser off, journal intact")
    with Journal(ws.root / "runs" / "back" / "journal.sqlite") as j:
        layers, last = j.layers(), j.last_layer()
    assert last == 4 and all(b >= a for a, b in zip(layers["t_end_s"], layers["t_end_s"][1:]))


def test_a_machine_narrower_than_the_controllers_window_is_refused_before_layer_1(ws):
    with pytest.raises(PlannerError) as err:
        start_run(ws, Config(), "defaults", RunOptions("closed-loop", t_ref_k={"": 893.15}, run_id="narrow",
                                                       machine="exec:" + shlex.join(served(ws, "--power-max", 190))))
    msg = err.value.message
    assert msg == ("machine virtual takes powers 140..190 W, narrower than the process window 140..200 W the "
                   "controller may ask, refused before layer 1; set process.power_min_w and process.power_max_w "
                   "inside the machine's bounds"), msg
    assert not (ws.root / "runs" / "narrow").exists()
    # A schedule inside the bounds runs: nominal power (150 W) fits 140..190 W.
    s = start_run(ws, Config(), "defaults", RunOptions("static-idt", static_idt_s=1.0, run_id="fits", max_layers=2,
                                                       machine="exec:" + shlex.join(served(ws, "--power-max", 190))))
    assert s["last_layer"] == 2


def test_a_machine_clock_that_starts_again_on_resume_is_continued(ws):
    """The build time and the layer times of a run resumed on a machine whose clock restarts are
    those of the run built through in one go (the same served machine, its clock carried on)."""
    from planner.runtime.stage import resume_run

    machine = "exec:" + shlex.join([sys.executable, str(ws.root / "proxy.py"), "restore", "0", *served(ws)])
    opts = RunOptions("static-idt", static_idt_s=2.0, run_id="restart", machine=machine, max_layers=6)
    start_run(ws, Config(), "defaults", opts)
    said = []
    resume_run(ws, Config(), "restart", max_layers=12, notify=said.append)
    whole = RunOptions("static-idt", static_idt_s=2.0, run_id="whole", machine="exec:" + shlex.join(served(ws)),
                       max_layers=12)
    start_run(ws, Config(), "defaults", whole)
    with Journal(ws.root / "runs" / "restart" / "journal.sqlite") as j:
        resumed, events = j.layers(), j.dump()["events"]
    with Journal(ws.root / "runs" / "whole" / "journal.sqlite") as j:
        once = j.layers()
    assert len(resumed["t_end_s"]) == len(once["t_end_s"]) == 12
    assert all(b >= a for a, b in zip(resumed["t_end_s"], resumed["t_end_s"][1:]))
    # the resumed session starts where the state was saved (after layer 6's snapshot), a moment
    # after layer 6 ended: its layers are that moment later than the run built in one go
    late = resumed["t_end_s"][6:] - once["t_end_s"][6:]
    assert np.all(late >= 0) and np.ptp(late) < 1e-6 and late[0] < 5.0
    np.testing.assert_array_equal(resumed["t_end_s"][:6], once["t_end_s"][:6])
    assert any("clock started again on resume" in e[3] for e in events if e[2] == "warning")
    assert any("clock started again on resume" in m for m in said)
