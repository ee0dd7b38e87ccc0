"""A journal without its meta (issue 18, row 19) is named, never a KeyError: `report --all` skips
it and reports the other runs; `--resume` says what can be done; a stub restarts with `--id`."""

import sqlite3

import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.runtime.journal import SCHEMA

runner = CliRunner()


def said(res) -> str:
    return " ".join(res.output.split())


@pytest.fixture(scope="module")
def w(sliced_pyramid):
    w = sliced_pyramid("nometa")
    res = runner.invoke(app, ["run", "--static-idt", "2", "--id", "good", "--work", str(w)])
    assert res.exit_code == 0, res.output
    # A run whose meta is gone but whose layers are there (its meta rows deleted)
    (w / "runs" / "lost").mkdir()
    good = sqlite3.connect(w / "runs" / "good" / "journal.sqlite")
    lost = sqlite3.connect(w / "runs" / "lost" / "journal.sqlite")
    good.backup(lost)
    good.close()
    lost.execute("DELETE FROM meta")
    lost.commit()
    lost.close()
    # A stub: the schema, no meta, no layers (a kill at creation by an older planner)
    (w / "runs" / "stub").mkdir()
    stub = sqlite3.connect(w / "runs" / "stub" / "journal.sqlite")
    stub.executescript(SCHEMA)
    stub.close()
    return w


def test_report_all_names_and_skips_a_journal_without_meta(w):
    res = runner.invoke(app, ["report", "--all", "--work", str(w), "--json"])
    assert res.exit_code == 0, res.output
    text = said(res)
    assert "Traceback" not in text and "KeyError" not in text
    assert "lost" in text and "no meta" in text, text
    assert (w / "report" / "report.html").exists()


@pytest.mark.parametrize("args", [["run", "--resume", "lost"], ["export", "lost"], ["report", "lost"]])
def test_a_journal_without_meta_is_one_line(w, args):
    res = runner.invoke(app, [*args, "--work", str(w)])
    assert res.exit_code == 2, res.output
    text = said(res)
    assert "journal.sqlite: the run's journal has no meta" in text and "Traceback" not in text, text


def test_a_stub_is_resumable_as_restartable_and_restarts(w):
    res = runner.invoke(app, ["run", "--resume", "stub", "--work", str(w)])
    assert res.exit_code == 2 and "start it again with the same options" in said(res)
    res = runner.invoke(app, ["run", "--static-idt", "2", "--id", "stub", "--work", str(w)])
    assert res.exit_code == 0, res.output


def test_a_run_without_meta_starts_again_keeping_the_old_journal_aside(w):
    res = runner.invoke(app, ["run", "--static-idt", "2", "--id", "lost", "--work", str(w)])
    assert res.exit_code == 0, res.output
    assert "its journal had no meta (nothing can resume it): kept as" in said(res)
    assert (w / "runs" / "lost" / "journal-without-meta.sqlite").exists()
    res = runner.invoke(app, ["report", "--all", "--work", str(w), "--json"])
    assert res.exit_code == 0 and "no meta" not in said(res)
