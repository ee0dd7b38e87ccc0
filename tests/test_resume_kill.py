"""A run killed with SIGKILL at random instants resumes to the same journal, layer for layer."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from journal_probe import committed_layers
from planner.cli import app
from planner.runtime.journal import Journal

runner = CliRunner()


def write_plan(w):
    """A plan.csv for the pyramid that the closed loop acts on: power steps, a dwell in the
    buffer, P_low with a dwell after it (the feed-forward, issue 14)."""
    from planner.artefacts.plan import Plan

    k = np.arange(1, 334)
    power = np.select([k <= 60, k <= 100, k <= 180], [170.0, 150.0, 140.0], 165.0)
    idt = np.select([k <= 60, k <= 100, k <= 180], [0.0, 2.0, 6.0], 1.0)
    z = np.zeros(len(k))
    plan = Plan(np.array(["inverted_pyramid"] * len(k), dtype=object), k, power, idt, z, z, z, z, z)
    (w / "plan.csv").write_text(plan.to_csv_text(), encoding="utf-8")


@pytest.mark.parametrize("mode", [["--static-idt", "2"], ["--closed-loop", "--t-ref", "620C"],
                                  ["--closed-loop", "--t-ref", "620C", "plan"]],
                         ids=["static-idt", "closed-loop", "closed-loop-plan"])
def test_sigkill_then_resume_gives_the_uninterrupted_journal(tmp_path, examples_dir, mode):
    w = tmp_path / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    if mode[-1] == "plan":
        mode = mode[:-1]
        write_plan(w)
    res = runner.invoke(app, ["run", *mode, "--work", str(w), "--id", "ref", "--seed", "7"])
    assert res.exit_code == 0, res.output
    rng = np.random.default_rng(len(mode))
    journal = w / "runs" / "cut" / "journal.sqlite"
    cmd = [sys.executable, "-m", "planner.cli", "run", *mode, "--work", str(w), "--id", "cut", "--seed", "7", "--json"]
    kills = 0
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for target in sorted(rng.integers(5, 300, 3)):
        while proc.poll() is None and committed_layers(journal) < target:
            time.sleep(0.002)
        time.sleep(float(rng.uniform(0, 0.01)))  # somewhere inside a layer
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            kills += 1
        proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "run", "--resume", "cut", "--work", str(w),
                                 "--json"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    out = proc.communicate(timeout=120)[1]
    assert proc.returncode == 0, out
    assert kills >= 1
    ref = Journal(w / "runs" / "ref" / "journal.sqlite").dump()
    cut = Journal(journal).dump()
    assert len(cut["layers"]) == 333
    assert cut["layers"] == ref["layers"]
    assert cut["part_layers"] == ref["part_layers"]
    assert cut["snapshots"] == ref["snapshots"]
    assert Journal(journal).policy_layers() == Journal(w / "runs" / "ref" / "journal.sqlite").policy_layers()


def test_ctrl_c_stops_after_the_layer_and_resumes(tmp_path, examples_dir):
    w = tmp_path / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    journal = w / "runs" / "c" / "journal.sqlite"
    proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "run", "--static-idt", "2", "--work", str(w),
                             "--id", "c"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while proc.poll() is None and committed_layers(journal) < 30:
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 130, err
    assert "stopped safely after layer" in err and "--resume c" in err
    with Journal(journal) as j:
        stopped_at = j.last_layer()
        assert j.meta()["finished"] is False
    assert 30 <= stopped_at < 333
    res = runner.invoke(app, ["run", "--resume", "c", "--work", str(w), "--json"])
    assert res.exit_code == 0, res.output
    with Journal(journal) as j:
        assert j.last_layer() == 333 and j.meta()["finished"] is True


def test_sigterm_in_a_long_dwell_stops_at_once_and_resumes_to_the_uninterrupted_journal(tmp_path, examples_dir):
    """SIGTERM in a dwell waited for the layer to end: the whole dwell of snapshot cycles, here
    90 s of them on a machine whose every reply takes 20 ms of real time (minutes on a real
    machine). Now the dwell is interrupted within a cycle; the layer in progress is dropped, as
    after a kill, and the resumed run journals what an uninterrupted one does."""
    import shlex

    from planner.config import read_config
    from planner.runtime.stage import RunOptions, resume_run, start_run
    from planner.workspace import Workspace

    w = tmp_path / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    # The planner's plate at 0 C (the virtual machine's stays at 200 C), so that T_ref 1 C, never
    # reached, is not refused as below the plate: every cooling layer dwells machine.max_idt_s (layer 1 heats).
    (w / "config.toml").write_text("[machine]\nmax_idt_s = 90\n[material]\nplate_temperature_k = 273.15\n")
    cfg = read_config(w / "config.toml")  # read by the run and the served machine
    ws = Workspace(w)
    start_run(ws, cfg, "ref", RunOptions("closed-loop", seed=3, t_ref_k={"": 274.15}, buffer_layers=0, run_id="ref",
                                         max_layers=2))
    served = shlex.join([sys.executable, "-m", "planner.cli", "machine", "virtual", "--stdio", "--work", str(w),
                         "--seed", "3", "--latency-call", "0.02"])
    journal = w / "runs" / "cut" / "journal.sqlite"
    proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "run", "--closed-loop", "--t-ref", "1C",
                             "--buffer-layers", "0", "--seed", "3", "--machine", f"exec:{served}", "--work", str(w),
                             "--id", "cut"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while proc.poll() is None and committed_layers(journal) < 1:
        time.sleep(0.01)
    time.sleep(1.0)  # inside layer 2's dwell, which lasts 112 cycles (> 4 s here)
    assert proc.poll() is None and committed_layers(journal) == 1
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=60)[1]
    stopped_after_s = time.monotonic() - t0
    assert proc.returncode == 143, err  # SIGTERM's code (README: exit codes); Ctrl-C's is 130
    assert stopped_after_s < 2.0, f"took {stopped_after_s:.1f} s to stop"
    said = " ".join(err.split())  # the console wraps long lines
    assert "stopped safely after layer 1, laser off (layer 2 was stopped in its dwell: resuming builds it " \
           "again); resume with `planner run --resume cut`" in said, err
    assert "Traceback" not in err
    with Journal(journal) as j:
        assert j.last_layer() == 1 and j.meta()["finished"] is False
    done = resume_run(ws, cfg, "cut", max_layers=2)
    assert done["last_layer"] == 2
    ref, cut = Journal(w / "runs" / "ref" / "journal.sqlite").dump(), Journal(journal).dump()
    assert cut["layers"] == ref["layers"]
    assert cut["part_layers"] == ref["part_layers"]
    assert cut["snapshots"] == ref["snapshots"]
    assert ref["part_layers"][1][7] == "cooling"


def test_a_machine_that_resumes_by_layer_number_keeps_the_interrupted_layer(tmp_path, examples_dir, monkeypatch):
    """A real machine has built the layer it was dwelling after: a stop request in that dwell
    commits the layer with the dwell it had, says so, and the run resumes after it."""
    from dataclasses import replace

    from planner.config import Config
    from planner.runtime import stage
    from planner.runtime.stage import RunOptions, resume_run, start_run
    from planner.workspace import Workspace

    w = tmp_path / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    made = stage.make_machine

    def real_machine(*args, **kwargs):
        m = made(*args, **kwargs)
        caps, hold, holds = m.capabilities(), m.hold, []
        m.capabilities = lambda: replace(caps, resumes_from_state=False)

        def hold_then_stop(seconds, interrupt=None):
            holds.append(seconds)
            if len(holds) == 40:  # in layer 2's dwell: SIGTERM, as a user's `kill` would
                os.kill(os.getpid(), signal.SIGTERM)
            return hold(seconds, interrupt)

        m.hold = hold_then_stop
        return m

    monkeypatch.setattr(stage, "make_machine", real_machine)
    from planner.config import config_from_dict

    # T_ref 1 C is never reached: every layer dwells (the planner's plate at 0 C: not refused as below it).
    ws, cfg = Workspace(w), config_from_dict({"material": {"plate_temperature_k": 273.15}}, source="test")
    s = start_run(ws, cfg, "defaults", RunOptions("closed-loop", t_ref_k={"": 274.15}, buffer_layers=0, run_id="r"))
    assert s["finished"] is False and s["last_layer"] == 2
    with Journal(w / "runs" / "r" / "journal.sqlite") as j:
        layers = j.layers()
    assert 0 < layers["idt_s"][1] < 40 * 0.8  # cut short, far below machine.max_idt_s
    assert "dwell cut short by a stop request after 31.2 s" in layers["warnings"][1]
    done = resume_run(ws, cfg, "r", max_layers=3)
    assert done["last_layer"] == 3


def test_sigkill_at_any_instant_then_resume_latest_gives_the_uninterrupted_build_log(tmp_path, examples_dir):
    """Issue 17 item 1: 30 SIGKILLs at random instants over a whole closed-loop pyramid run: in its
    first second (imports, slicing again, the policy: no journal yet), around the journal's
    creation, in a resume's start-up, and inside layers (exposure, camera reads, dwell cycles)
    spread over all 333. After each kill `--resume latest` continues the run, or, when the kill
    came before the journal was complete, says in one line that the run can be started again
    (and it is). The journal and the build log end as an uninterrupted run's."""
    import shutil

    w, ref_w = tmp_path / "w", tmp_path / "ref"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    shutil.copytree(w, ref_w)  # its own workspace, so that `--resume latest` can only mean the killed run
    mode = ["--closed-loop", "--t-ref", "620C", "--seed", "7"]
    assert runner.invoke(app, ["run", *mode, "--work", str(ref_w), "--id", "cut", "--json"]).exit_code == 0
    journal = w / "runs" / "cut" / "journal.sqlite"
    start = [sys.executable, "-m", "planner.cli", "run", *mode, "--work", str(w), "--id", "cut", "--json"]
    resume = [sys.executable, "-m", "planner.cli", "run", "--resume", "latest", "--work", str(w), "--json"]
    rng = np.random.default_rng(17)
    targets = ([("created", float(u)) for u in rng.uniform(0.0, 0.012, 5)]
               + [("time", float(u)) for u in rng.uniform(0.0, 1.2, 7)]
               + [("layer", int(k), float(u)) for k, u in zip(np.sort(rng.choice(np.arange(1, 333), 18, replace=False)),
                                                              rng.uniform(0.0, 0.008, 18))])
    err = tmp_path / "stderr.txt"

    def launch(cmd):
        with open(err, "wb") as fh:
            return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=fh), time.monotonic(), committed_layers(journal)

    def after_kill():
        """`--resume latest`; without a complete journal it says so in one line and the run starts again."""
        if journal.exists():
            return launch(resume)
        done = subprocess.run(resume, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=60)
        lines = done.stderr.strip().splitlines()
        assert done.returncode != 0 and len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
        assert "run" in lines[0] and "start" in lines[0], lines[0]
        return launch(start)

    def files():
        return set(os.listdir(journal.parent)) if journal.parent.is_dir() else set()

    kills, finished = 0, False
    (proc, t0, layers_at_launch), before = launch(start), set()
    for target in targets:
        kind = target[0]
        if kind == "created" and journal.exists():
            kind, target = "time", ("time", target[1] * 100)  # the journal is there: in a resume's start-up
        if kind == "time":  # in a start-up, so at most a few layers in: a fast machine must not finish the build here
            while (proc.poll() is None and time.monotonic() - t0 < target[1]
                   and committed_layers(journal) < layers_at_launch + 3):
                time.sleep(0.001)
        elif kind == "created":  # from the first new file in the run's folder: the journal being made
            while proc.poll() is None and not files() - before:
                time.sleep(0.0002)
            time.sleep(target[1])
        else:
            while proc.poll() is None and committed_layers(journal) < target[1]:
                time.sleep(0.001)
            time.sleep(target[2])
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            kills += 1
        else:
            assert proc.returncode == 0, err.read_text()
            finished = True
            break
        before = files()
        proc, t0, layers_at_launch = after_kill()
    if not finished:
        assert proc.wait(timeout=120) == 0, err.read_text()
    assert kills >= 30
    ref = Journal(ref_w / "runs" / "cut" / "journal.sqlite").dump()
    cut = Journal(journal).dump()
    assert len(cut["layers"]) == 333
    for table in ("layers", "part_layers", "snapshots"):
        assert cut[table] == ref[table], table
    for ws in (w, ref_w):
        assert runner.invoke(app, ["export", "--work", str(ws)]).exit_code == 0
    assert (w / "runs" / "cut" / "build_log.csv").read_text() == (ref_w / "runs" / "cut" / "build_log.csv").read_text()


def test_a_journal_killed_at_its_creation_is_named_and_the_run_starts_again(tmp_path, examples_dir):
    """What a kill at the journal's creation left before journals were created whole (an empty
    file, or tables without meta), and a run folder without a journal: `--resume` says in one line
    that nothing was built and the run can be started again; starting it again replaces the stub."""
    import sqlite3

    w = tmp_path / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    stub = w / "runs" / "s" / "journal.sqlite"
    stub.parent.mkdir(parents=True)
    (w / "runs" / "bare").mkdir()
    for content in ("empty", "schema"):
        stub.write_bytes(b"")
        if content == "schema":
            con = sqlite3.connect(stub)
            con.executescript("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);"
                              "CREATE TABLE layers (layer INTEGER PRIMARY KEY);")
            con.close()
        for run in ("s", "bare"):
            res = runner.invoke(app, ["run", "--resume", run, "--work", str(w)])
            assert res.exit_code == 2, res.output
            assert "nothing was built" in res.output and f"--id {run}" in res.output, res.output
    later = time.time() + 5
    os.utime(w / "runs" / "bare", (later, later))  # 'bare' was started last
    res = runner.invoke(app, ["run", "--resume", "latest", "--work", str(w)])
    assert res.exit_code == 2 and "run bare was stopped before its journal was complete" in res.output, res.output
    for run in ("s", "bare"):
        res = runner.invoke(app, ["run", "--uncontrolled", "--work", str(w), "--id", run, "--json"])
        assert res.exit_code == 0, res.output
        with Journal(w / "runs" / run / "journal.sqlite") as j:
            assert j.last_layer() == 333 and j.meta()["run"] == run
