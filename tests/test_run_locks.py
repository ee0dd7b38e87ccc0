"""A run holds its journal's lock; a second process on the same run is refused in one line naming
the holder, and a killed run leaves no stale lock (issue 18, row 1). The workspace's lock keeps a
run's inputs one consistent set while commands write artefacts."""

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest
from typer.testing import CliRunner

from journal_probe import committed_layers
from planner.cli import app
from planner.runtime.journal import Journal

runner = CliRunner()
HOST = socket.gethostname()
MODE = ["--closed-loop", "--t-ref", "620C"]


@pytest.fixture(scope="module")
def pyramid(tmp_path_factory, examples_dir):
    """A sliced pyramid workspace with an uninterrupted run of seed 0 ('ref0') and seed 5 ('ref5')."""
    w = tmp_path_factory.mktemp("locks") / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    for seed in (0, 5):
        res = runner.invoke(app, ["run", *MODE, "--seed", str(seed), "--work", str(w), "--id", f"ref{seed}", "--json"])
        assert res.exit_code == 0, res.output
    return w


def planner(w, *args):
    return subprocess.Popen([sys.executable, "-m", "planner.cli", "run", *args, "--work", str(w), "--json"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def same_build(w, run: str, ref: str) -> None:
    cut, uninterrupted = (Journal(w / "runs" / r / "journal.sqlite").dump() for r in (run, ref))
    assert len(cut["layers"]) == 333
    for table in ("layers", "part_layers", "snapshots"):
        assert cut[table] == uninterrupted[table], table


def test_two_runs_with_the_same_id_at_once_one_is_refused_naming_the_holder(pyramid):
    a = planner(pyramid, *MODE, "--seed", "0", "--id", "same")
    b = planner(pyramid, *MODE, "--seed", "5", "--id", "same")
    outs = {p: p.communicate(timeout=120)[1] for p in (a, b)}
    assert sorted(p.returncode for p in (a, b)) == [0, 2], outs
    winner, loser = (a, b) if a.returncode == 0 else (b, a)
    line = one_line(outs[loser])
    assert f"planner: run same is in use by pid {winner.pid} on host {HOST}" in line, line
    with Journal(pyramid / "runs" / "same" / "journal.sqlite") as j:
        seed = j.meta()["seed"]
    assert seed == (0 if winner is a else 5)
    same_build(pyramid, "same", f"ref{seed}")  # the meta and the layers of one run, not a mix


def test_resume_while_the_run_goes_on_is_refused_and_two_resumes_at_once_build_once(pyramid):
    journal = pyramid / "runs" / "busy" / "journal.sqlite"
    run = planner(pyramid, *MODE, "--id", "busy")
    while run.poll() is None and committed_layers(journal) < 20:
        time.sleep(0.002)
    for resume in ("busy", "latest"):
        res = subprocess.run([sys.executable, "-m", "planner.cli", "run", "--resume", resume, "--work", str(pyramid)],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2, res.stderr
        assert f"run busy is in use by pid {run.pid} on host {HOST} (planner run --closed-loop --id busy" in \
            one_line(res.stderr)
    assert run.poll() is None, "the refused resume stopped the run"
    os.kill(run.pid, signal.SIGKILL)  # a killed run leaves no stale lock:
    run.wait()
    first, second = planner(pyramid, "--resume", "busy"), planner(pyramid, "--resume", "busy")
    outs = {p: p.communicate(timeout=120)[1] for p in (first, second)}
    codes = sorted(p.returncode for p in (first, second))
    assert codes == [0, 2], outs
    winner, loser = (first, second) if first.returncode == 0 else (second, first)
    line = one_line(outs[loser])
    # Refused while the other resumes; or, had it come after that one ended, told there is nothing left.
    assert (f"run busy is in use by pid {winner.pid} on host {HOST} (planner run --resume busy" in line
            or "run busy is finished" in line), line
    same_build(pyramid, "busy", "ref0")


def test_a_lock_names_its_holder_and_ends_with_it(tmp_path):
    from planner import locks

    path = tmp_path / "journal.lock"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from planner import locks
        with locks.hold({str(path)!r}, command="planner run --closed-loop --id x"):
            print("held", flush=True)
            time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline() == "held\n"
    with pytest.raises(locks.LockBusy) as busy:
        locks.acquire(path, exclusive=False)
    assert busy.value.who().startswith(f"pid {holder.pid} on host {HOST} (planner run --closed-loop --id x, since ")
    assert locks.busy(path) is not None
    holder.kill()
    holder.wait()
    assert locks.busy(path) is None
    release = locks.acquire(path)  # at once: the kernel dropped the killed holder's lock
    release()


def test_artefacts_are_renamed_into_place_while_no_run_reads_the_workspace(tmp_path):
    """A command writing an artefact waits while a run reads its inputs (shared lock), so that the
    run hashes what it read; readers do not wait for each other."""
    from planner.workspace import Workspace, write_text_atomic

    w = tmp_path / "w"
    w.mkdir()
    (w / "layers.csv").write_text("x\n")  # a workspace
    reader = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from pathlib import Path
        from planner.workspace import Workspace
        with Workspace(Path({str(w)!r})).reading():
            print("reading", flush=True)
            time.sleep(1.0)
        """)], stdout=subprocess.PIPE, text=True)
    assert reader.stdout.readline() == "reading\n"
    with Workspace(w).reading():  # a second reader: at once
        pass
    t0 = time.monotonic()
    write_text_atomic(w / "plan.json", "{}\n")
    waited = time.monotonic() - t0
    assert reader.wait(timeout=30) == 0
    assert waited > 0.5, f"the write did not wait for the reader ({waited:.2f} s)"
    assert (w / "plan.json").read_text() == "{}\n"
