"""A full disk, a file size limit or a read-only workspace is one line naming the file, never a
traceback, and nothing half-written (issue 18, row 14); reading a journal writes nothing."""

import os
import resource
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from planner.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def w(sliced_pyramid):
    w = sliced_pyramid("disk")
    res = runner.invoke(app, ["run", "--static-idt", "2", "--id", "r", "--work", str(w)])
    assert res.exit_code == 0, res.output
    return w


def limited(args, kib: int) -> subprocess.CompletedProcess:
    """`planner ARGS` with files limited to ``kib`` KiB (ulimit -f): a write beyond fails with EFBIG."""
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, kib * 1024))

    return subprocess.run([sys.executable, "-m", "planner.cli", *map(str, args)], preexec_fn=limit,
                          capture_output=True, text=True, timeout=300)


def test_a_file_size_limit_is_one_line_naming_the_file_and_keeps_the_previous_one(w, examples_dir):
    before = (w / "layers.csv").read_bytes()
    got = limited(["slice", examples_dir / "inverted_pyramid.stl", "--work", w], 20)
    assert got.returncode == 2, got.stderr
    line = " ".join(got.stderr.split())
    assert "Traceback" not in got.stderr and "layers.csv: cannot write: file too large (a file size limit: ulimit -f?)" \
        in line, got.stderr
    assert (w / "layers.csv").read_bytes() == before  # the previous table, whole
    assert not [p for p in os.listdir(w) if p.endswith(".tmp")]
    got = limited(["predict", "--t-ref", "620C", "--work", w], 20)
    assert got.returncode == 2 and "prediction.csv: cannot write: file too large" in " ".join(got.stderr.split())


def test_a_journal_that_cannot_be_written_is_one_line(w):
    got = limited(["run", "--static-idt", "2", "--id", "full", "--work", w], 64)
    line = " ".join(got.stderr.split())
    assert got.returncode == 4 and "Traceback" not in got.stderr, got.stderr
    assert "journal.sqlite: cannot write the run journal (" in line and "resume with `planner run --resume full`" in line


def test_reading_a_journal_writes_nothing(w, tmp_path, monkeypatch):
    import sqlite3

    opened = []
    connect = sqlite3.connect
    monkeypatch.setattr(sqlite3, "connect", lambda target, *a, **k: opened.append(str(target)) or connect(target, *a, **k))
    run = w / "runs" / "r"
    before = {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in run.iterdir()}
    assert runner.invoke(app, ["export", "r", "--out", str(tmp_path / "log.csv"), "--work", str(w)]).exit_code == 0
    assert runner.invoke(app, ["report", "r", "--out", str(tmp_path / "rep"), "--work", str(w)]).exit_code == 0
    after = {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in run.iterdir()}
    assert after == before  # no -shm, no -wal, the journal untouched: a read-only folder reads the same
    journals = [t for t in opened if "journal.sqlite" in t]
    assert journals and all(t.startswith("file:") and ("immutable=1" in t or "mode=ro" in t) for t in journals), journals
