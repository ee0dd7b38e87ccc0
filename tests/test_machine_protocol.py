"""The external machine protocol (docs/machine-protocol.md): a build through
`planner machine virtual --stdio` journals what the build in process does, and every machine
fault (error reply, hang, timeout, dead process, power outside the machine's bounds, bad
handshake) stops the run with one line, the journal intact and stop sent."""

import json
import re
import shlex
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.layers import LayerTable
from planner.cli import app
from planner.config import Config
from planner.errors import PlannerError
from planner.runtime.journal import Journal
from planner.runtime.machines import protocol as pm
from planner.runtime.machines.external import ExternalMachine
from planner.runtime.stage import RunOptions, resume_run, start_run
from planner.workspace import Workspace

runner = CliRunner()
T_REF = {"": 893.15}  # 620 C


@pytest.fixture(scope="module")
def ws(tmp_path_factory, examples_dir):
    w = tmp_path_factory.mktemp("proto")
    res = runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)])
    assert res.exit_code == 0, res.output
    return Workspace(w)


def served(ws, *extra) -> str:
    argv = [sys.executable, "-m", "planner.cli", "machine", "virtual", "--stdio", "--work", str(ws.root)]
    return "exec:" + shlex.join(argv + [str(e) for e in extra])


def dump(ws, run_id: str) -> dict:
    with Journal(ws.root / "runs" / run_id / "journal.sqlite") as j:
        d = j.dump()
    d["events"] = [e for e in d["events"] if e[2] != "error"]  # the fault itself, journaled by the run loop
    return d


def ops(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def fails(ws, opts: RunOptions) -> str:
    with pytest.raises(PlannerError) as err:
        start_run(ws, Config(), "defaults", opts)
    msg = err.value.message
    assert "\n" not in msg and err.value.exit_code == 4, msg
    # "laser off" only where the machine answered stop: one whose process exited, or that hangs,
    # did not
    gone = "the machine process exited" in msg or ": no reply to " in msg
    tail = "the machine did not confirm the laser off (check it), journal intact" if gone else "laser off, journal intact"
    assert msg.startswith(f"run {opts.run_id}: machine virtual: ") and msg.endswith(tail), msg
    drop_log(msg)
    return msg


def drop_log(msg: str) -> None:
    """Remove the machine log an error message cites (kept for users; the test has read it)."""
    log = re.search(r"machine log (\S+?);?(?: |$)", msg)
    if log:
        Path(log.group(1)).unlink()


# -- the same journal ---------------------------------------------------------------------------


def test_closed_loop_through_the_subprocess_equals_in_process_and_resumes(ws):
    cfg = Config()
    start_run(ws, cfg, "defaults", RunOptions("closed-loop", seed=2, t_ref_k=T_REF, run_id="cl-in"))
    cut = start_run(ws, cfg, "defaults", RunOptions("closed-loop", seed=2, t_ref_k=T_REF, run_id="cl-ex",
                                                     machine=served(ws, "--seed", 2), max_layers=200))
    assert cut["last_layer"] == 200 and not cut["finished"]
    ref = dump(ws, "cl-in")
    part = dump(ws, "cl-ex")
    assert part["layers"] == ref["layers"][:200]
    assert part["part_layers"] == ref["part_layers"][:200]
    assert part["snapshots"] == [s for s in ref["snapshots"] if s[0] <= 200]
    assert any(m == "cooling" for m in np.array(part["part_layers"], dtype=object)[:, 7])  # cooling waited
    # A new machine process continues from the journal's state blob (start + restore).
    done = resume_run(ws, cfg, "cl-ex")
    assert done["finished"] and done["last_layer"] == 333
    assert dump(ws, "cl-ex") == ref


@pytest.mark.parametrize("stl, t_ref, plan", [("inverted_pyramid.stl", "620C", True), ("totem.stl", "650C", False)],
                         ids=["pyramid with its plan", "totem"])
def test_the_served_machine_takes_the_runs_seed(tmp_path, examples_dir, stl, t_ref, plan):
    """The transport changes nothing: `planner run --seed 2` through `planner machine virtual`
    given no --seed of its own (the seed travels with the job's start) journals the build in
    process, layer for layer (issue 17 item 2: 27.31 against 27.25 min before). The totem's first
    300 layers: the buffer, the rise and the cooling dwells, where the seed's noise shows from
    the first snapshot on."""
    w = str(tmp_path)
    assert runner.invoke(app, ["slice", str(examples_dir / stl), "--work", w]).exit_code == 0
    if plan:
        assert runner.invoke(app, ["optimize", "--t-ref", t_ref, "--work", w]).exit_code == 0
    ws = Workspace(tmp_path)
    t = {"": 893.15 if t_ref == "620C" else 923.15}
    cut = 300 if stl == "totem.stl" else None
    start_run(ws, Config(), "defaults", RunOptions("closed-loop", seed=2, t_ref_k=t, run_id="in", max_layers=cut))
    start_run(ws, Config(), "defaults", RunOptions("closed-loop", seed=2, t_ref_k=t, run_id="ex", machine=served(ws),
                                                   max_layers=cut))
    a, b = dump(ws, "in"), dump(ws, "ex")
    assert len(a["layers"]) == (cut or len(a["layers"])) and any(r[7] == "cooling" for r in a["part_layers"])
    for key in ("layers", "part_layers", "snapshots"):
        assert a[key] == b[key], key


def test_dropped_frame_through_the_protocol_is_retried_as_in_process(ws):
    cfg = Config()
    # Snapshot 11 is layer 6's first (one before the job, then two per layer with a dwell).
    start_run(ws, cfg, "defaults", RunOptions("static-idt", static_idt_s=2.0, run_id="cam-in", faults={11: "dropped"},
                                              max_layers=8))
    start_run(ws, cfg, "defaults", RunOptions("static-idt", static_idt_s=2.0, run_id="cam-ex", max_layers=8,
                                              machine=served(ws, "--camera-fault", "11:dropped")))
    ex = dump(ws, "cam-ex")
    assert ex == dump(ws, "cam-in")
    assert [s[:2] for s in ex["snapshots"] if s[5] == "dropped"] == [(6, 0)]
    assert (6, 1) in [s[:2] for s in ex["snapshots"] if s[5] == ""]  # the retry read it
    assert any("camera:" in e[3] for e in ex["events"])


# -- machine faults --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def prefix(ws):
    """Layers 1..3 of the fault runs, in process."""
    start_run(ws, Config(), "defaults", RunOptions("static-idt", static_idt_s=2.0, run_id="ref3", max_layers=3))
    return dump(ws, "ref3")


def test_error_reply_stops_the_run_in_one_line(ws, prefix, tmp_path):
    t = tmp_path / "t.jsonl"
    cmd = served(ws, "--fail-at-layer", 4, "--transcript", t)
    res = runner.invoke(app, ["run", "--static-idt", "2", "--work", str(ws.root), "--id", "err", "--json",
                              "--machine", cmd])
    assert res.exit_code == 4
    assert json.loads(res.stdout)["exit_code"] == 4  # with --json the error is one object on stdout too
    line = res.stderr.strip()
    assert line.count("\n") == 0 and line.startswith("planner: run err: machine virtual: run_layer (layer 4) failed: "
                                                     "machine_fault: virtual machine: injected fault at layer 4")
    assert dump(ws, "err") == prefix
    drop_log(line)
    with Journal(ws.root / "runs" / "err" / "journal.sqlite") as j:
        assert j.last_layer() == 3 and any(e[2] == "error" and "injected fault" in e[3] for e in j.events())
    sent = [m["op"] for m in ops(t)]
    assert sent[-2:] == ["run_layer", "stop"] and sent.count("run_layer") == 4


@pytest.mark.parametrize("how, expect", [
    (("--heartbeat", 0.2), "no reply to run_layer (layer 4) within 0.6 s (3 heartbeats of 0.2 s missed)"),
    (("--heartbeat", 0, "--timeout", "run_layer=1"), "no reply to run_layer (layer 4) within 1.0 s (timeout of "
                                                       "run_layer: 1 s)"),
])
def test_hung_machine_times_out(ws, prefix, tmp_path, how, expect):
    t = tmp_path / "t.jsonl"
    msg = fails(ws, RunOptions("static-idt", static_idt_s=2.0, run_id=f"hang{how[1]}",
                               machine=served(ws, "--hang-at-layer", 4, "--transcript", t, *how)))
    assert expect in msg and "machine log " in msg
    assert dump(ws, f"hang{how[1]}") == prefix
    assert ops(t)[-1]["op"] == "stop"  # sent; a hung machine does not answer it, so it is then killed


def test_dead_machine_process(ws, prefix, tmp_path):
    t = tmp_path / "t.jsonl"
    msg = fails(ws, RunOptions("static-idt", static_idt_s=2.0, run_id="dead",
                               machine=served(ws, "--die-at-layer", 4, "--transcript", t)))
    assert "the machine process exited with code 3 during run_layer (layer 4): " \
           "virtual machine: dying at layer 4 (--die-at-layer)" in msg
    assert dump(ws, "dead") == prefix
    assert ops(t)[-1]["op"] == "run_layer"


def test_power_outside_the_machines_bounds_is_not_sent(ws, tmp_path):
    """Issue 18 row 21: a schedule asking more than the machine's handshake bounds is refused before
    the first layer (it used to stop at the first such layer, with the layers before it built)."""
    from planner.runtime.policies import prbs

    t = tmp_path / "t.jsonl"
    # --excite: 170 W, then a PRBS between 140 and 200 W from layer 21; the machine takes <= 190 W.
    first_high = int(np.argmax(prbs(333, 0, 140.0, 200.0, start=20) == 200.0)) + 1
    with pytest.raises(PlannerError) as err:
        start_run(ws, Config(), "defaults", RunOptions("excite", run_id="bounds",
                                                       machine=served(ws, "--power-max", 190, "--transcript", t)))
    msg = err.value.message
    assert "\n" not in msg and msg.startswith("machine virtual takes powers 140..190 W; the excite schedule asks 200 W "
                                              f"for inverted_pyramid at layer {first_high} ("), msg
    assert "refused before layer 1" in msg
    assert not (ws.root / "runs" / "bounds").exists()
    assert [m["op"] for m in ops(t)] == ["hello", "stop"]  # no power sent, nothing built


# -- handshake -----------------------------------------------------------------------------------------

FAKE = textwrap.dedent("""
    import json, sys
    mode, transcript = sys.argv[1], open(sys.argv[2], "a")
    if mode == "exit":
        print("fake machine: no licence", file=sys.stderr)
        sys.exit(1)
    t = 0.0
    for line in sys.stdin:
        transcript.write(line); transcript.flush()
        m = json.loads(line)
        op, r = m["op"], {"id": m["id"], "ok": True, "time_s": t}
        if mode == "garbage":
            print("Welcome to the printer!", flush=True)
            continue
        if op == "hello":
            parts = [{"id": "inverted_pyramid", "layers": 333}] if mode != "parts" else [{"id": "gear", "layers": 12}]
            r.update(protocol="planner-machine/2" if mode == "version" else m["protocol"], machine="fake",
                     capabilities={"parts": parts, "bounds": {"power_w": [100, 300]}, "clock": "real", "state": False})
        elif op == "start":
            r.update(layer=m["resume_from_layer"] or 1, status="paused")
        elif op == "stop":
            r.update(status="stopped")
        else:
            r = {"id": m["id"], "ok": False, "error": {"code": "unknown_op", "message": op}}
        print(json.dumps(r), flush=True)
""")


@pytest.fixture
def fake(tmp_path):
    script = tmp_path / "fake_machine.py"
    script.write_text(FAKE)
    return lambda mode: (f"{shlex.quote(sys.executable)} {shlex.quote(str(script))} {mode} {tmp_path / 't.jsonl'}",
                         tmp_path / "t.jsonl")


@pytest.mark.parametrize("mode, expect", [
    ("version", "machine fake speaks planner-machine/2; planner speaks planner-machine/1"),
    ("parts", "machine fake holds parts gear (12 layers); the layer table has inverted_pyramid (333 layers)"),
    ("garbage", "a line that breaks the protocol: not JSON"),
    ("exit", "the machine process exited with code 1 during hello: fake machine: no licence"),
])
def test_bad_handshake_is_refused(ws, fake, mode, expect):
    table = LayerTable.from_csv(ws.path("layers.csv"))
    command, _ = fake(mode)
    with pytest.raises(PlannerError) as err:
        ExternalMachine(command, Config(), table)
    assert expect in err.value.message and "\n" not in err.value.message
    drop_log(err.value.message)


def test_machine_that_cannot_serve_says_why(ws, tmp_path):
    table = LayerTable.from_csv(ws.path("layers.csv"))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(PlannerError) as err:
        ExternalMachine(served(Workspace(empty))[5:], Config(), table)
    assert "hello failed: not_ready: virtual machine: " in err.value.message
    assert "layers.csv: not found" in err.value.message


def test_real_machine_resumes_by_layer_number(ws, fake):
    table = LayerTable.from_csv(ws.path("layers.csv"))
    command, t = fake("stateless")
    m = ExternalMachine(command, Config(), table)
    assert m.state() is None  # capabilities.state false: never asked
    m.restore(None, 7)
    m.stop()
    m.stop()
    sent = ops(t)
    assert [s["op"] for s in sent] == ["hello", "start", "stop"]
    assert sent[1]["resume_from_layer"] == 8 and sent[1]["layers"] == [1, 333]
    assert sent[0]["protocol"] == pm.PROTOCOL


def test_protocol_messages_are_checked():
    with pytest.raises(pm.ProtocolError, match="not JSON"):
        pm.decode("{id: 1}")
    with pytest.raises(pm.ProtocolError, match="NaN"):
        pm.decode('{"id": 1, "op": "hold", "seconds": NaN}')
    with pytest.raises(pm.ProtocolError, match="unknown op 'fly'") as err:
        pm.check_request({"id": 3, "op": "fly"})
    assert err.value.code == "unknown_op"
    with pytest.raises(pm.ProtocolError, match="set_power request 4: power_w\\['a'\\] = \"x\" is not a finite number"):
        pm.check_request({"id": 4, "op": "set_power", "layer": 1, "power_w": {"a": "x"}})
    with pytest.raises(pm.ProtocolError, match="missing field 'layer'"):
        pm.check_reply({"id": 5, "ok": True, "time_s": 0.0}, "run_layer", 5)
    with pytest.raises(pm.MachineReplyError, match="out_of_bounds: too hot"):
        pm.check_reply(pm.error(6, "out_of_bounds", "too hot"), "set_power", 6)
    with pytest.raises(pm.ProtocolError, match="NaN"):
        pm.encode(pm.ok(7, held_s=float("nan")))
    x = 0.1 + 0.2  # floats round-trip exactly: the journals through the protocol are bit for bit
    assert pm.decode(pm.encode(pm.ok(8, time_s=x)))["time_s"] == x
    assert pm.b64decode(pm.b64encode(b"\x00\xffstate")) == b"\x00\xffstate"


def test_machine_latencies_floor_the_dwell_and_heartbeats_keep_a_slow_machine_alive(ws):
    # Each reply takes 0.25 s, longer than 3 missed heartbeats of 0.05 s: only the heartbeats
    # keep the planner waiting. A 2 s dwell on a machine whose pause -> resume takes 3 s lasts 3 s.
    s = start_run(ws, Config(), "defaults", RunOptions(
        "static-idt", static_idt_s=2.0, run_id="slow", max_layers=1,
        machine=served(ws, "--latency-pause", 3, "--latency-call", 0.25, "--heartbeat", 0.05)))
    assert s["last_layer"] == 1
    with Journal(ws.root / "runs" / "slow" / "journal.sqlite") as j:
        assert j.layers()["idt_s"].tolist() == [3.0]


# -- a bridge written from the doc (issue 17 item 3) -------------------------------------------


def test_a_bridge_written_from_the_doc_builds_the_job(tmp_path, examples_dir):
    """tests/doc_bridge.py follows docs/machine-protocol.md and docs/camera.md only: the job's
    geometry and plate position from layers.json (the part is moved by --offset), frames through
    the configured camera and calibration, hold refused when finished (the state table). The
    planner must read the temperatures it rendered, and its energy is its own estimate."""
    work = tmp_path / "w"
    res = runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(work),
                              "--offset", "40,-15"])
    assert res.exit_code == 0, res.output
    bridge = Path(__file__).with_name("doc_bridge.py")
    truth = tmp_path / "truth.jsonl"
    command = shlex.join([sys.executable, str(bridge), str(work), str(tmp_path / "frames"), str(truth)])
    res = runner.invoke(app, ["run", "--closed-loop", "--t-ref", "620C", "--work", str(work), "--id", "doc",
                              "--machine", "exec:" + command, "--json"])
    assert res.exit_code == 0, res.output
    rendered: dict[int, list[float]] = {}
    for line in truth.read_text().splitlines():
        rec = json.loads(line)
        rendered.setdefault(rec["layer"], []).append(rec["temp_k"]["inverted_pyramid"])
    with Journal(work / "runs" / "doc" / "journal.sqlite") as j:
        pl = j.part_layers("inverted_pyramid")
    assert len(pl["layer"]) == 333
    read = {int(k): float(v) for k, v in zip(pl["layer"], pl["ilt_k"]) if v is not None and np.isfinite(v)}
    assert len(read) > 300  # the pyramid's first layers are too small for the ROI
    for k, ilt in read.items():  # the ROI saw the part where layers.json put it, not powder
        # layer k's ILT is read before layer k is exposed: the frames after layer k - 1
        assert min(abs(ilt - r) for r in rendered[k - 1]) < 0.05, (k, ilt, rendered[k - 1])
    assert max(read.values()) > 893.15  # the bridge's part overheats late: the cooling mode held dwells
    table = LayerTable.from_csv(work / "layers.csv")
    expect = float(np.sum(pl["power_w"] * table.exposure_s))
    assert float(np.sum(pl["energy_j"])) == pytest.approx(expect, rel=1e-9)
