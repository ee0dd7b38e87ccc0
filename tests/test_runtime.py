"""planner run on the virtual machine: journal, determinism, resume, camera faults, export."""

import json
import sqlite3

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.buildlog import BuildLog
from planner.cli import app
from planner.config import Config
from planner.runtime.journal import Journal
from planner.runtime.stage import RunOptions, resume_run, start_run
from planner.workspace import Workspace

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def pyramid_ws(tmp_path_factory, examples_dir):
    w = tmp_path_factory.mktemp("pyr")
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", w).exit_code == 0
    return Workspace(w)


def test_uncontrolled_run_journal_and_metrics(pyramid_ws):
    res = run("run", "--uncontrolled", "--work", pyramid_ws.root, "--json", "--id", "u1", "--t-ref", "620C")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["run"] == "u1" and s["finished"] and s["last_layer"] == 333
    for key in ("layers_within_1pct", "rise_time_layers", "heating_layers", "cooling_layers", "total_idt_min",
                "energy_kj", "build_time_h", "max_ilt_k"):
        assert key in s
    assert s["total_idt_min"] == 0.0
    path = pyramid_ws.root / "runs" / "u1" / "journal.sqlite"
    with Journal(path) as j:
        pl = j.part_layers("inverted_pyramid")
        layers = j.layers()
        meta = j.meta()
    assert len(pl["layer"]) == 333 and np.all(pl["power_w"] == 150.0)
    # metrics are what the journal holds
    ilt = pl["ilt_k"]
    within = np.abs(ilt - 893.15) / 893.15 <= 0.01
    assert s["layers_within_1pct"] == int(np.nansum(within))
    assert s["energy_kj"] == pytest.approx(np.sum(pl["energy_j"]) / 1000)
    assert s["build_time_h"] == pytest.approx(layers["t_end_s"][-1] / 3600)
    assert meta["seed"] == 0 and meta["layers_sha256"]
    # the ILT rises through the overhang (docs/domain.md, "The process"): far above the start at the top
    assert np.nanmean(ilt[-20:]) > np.nanmean(ilt[40:60]) + 150
    # journal is WAL
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_the_summary_counts_the_power_change_pauses_beside_the_dwell(pyramid_ws):
    res = run("run", "--closed-loop", "--work", pyramid_ws.root, "--json", "--id", "cl-pauses", "--t-ref", "620C")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    with Journal(pyramid_ws.root / "runs" / "cl-pauses" / "journal.sqlite") as j:
        layers = j.layers()
    changes = int(np.sum(layers["power_changed"]))
    assert s["power_changes"] == changes > 10  # the feedback law moves the power on many layers
    # each change costs the machine's pause, and nothing else passes between two layers
    assert s["pause_min"] == pytest.approx(changes * Config().machine.controller_pause_s / 60)
    # the build's time is its layers' exposure and recoat, the dwell and the pauses, nothing more
    busy = np.sum(layers["t_recoated_s"] - layers["t_start_s"])
    assert 60 * (s["total_idt_min"] + s["pause_min"]) + busy == pytest.approx(layers["t_end_s"][-1])


def test_same_seed_same_journal_other_seed_differs(pyramid_ws):
    cfg = Config()
    a = start_run(pyramid_ws, cfg, "defaults", RunOptions("static-idt", seed=3, static_idt_s=5.0, run_id="s3a"))
    b = start_run(pyramid_ws, cfg, "defaults", RunOptions("static-idt", seed=3, static_idt_s=5.0, run_id="s3b"))
    c = start_run(pyramid_ws, cfg, "defaults", RunOptions("static-idt", seed=4, static_idt_s=5.0, run_id="s4"))
    dump = lambda rid: Journal(pyramid_ws.root / "runs" / rid / "journal.sqlite").dump()
    assert dump("s3a") == dump("s3b")
    assert dump("s3a") != dump("s4")
    assert a["total_idt_min"] == pytest.approx(332 * 5 / 60)  # no dwell after the last layer (issue 17, item 10)


def test_stop_and_resume_equals_uninterrupted(pyramid_ws):
    cfg = Config()
    start_run(pyramid_ws, cfg, "defaults", RunOptions("static-idt", seed=1, static_idt_s=3.0, run_id="full"))
    part = start_run(pyramid_ws, cfg, "defaults",
                     RunOptions("static-idt", seed=1, static_idt_s=3.0, run_id="cut", max_layers=120))
    assert part["finished"] is False and part["last_layer"] == 120
    done = resume_run(pyramid_ws, cfg, "cut")
    assert done["finished"] and done["last_layer"] == 333
    full = Journal(pyramid_ws.root / "runs" / "full" / "journal.sqlite").dump()
    cut = Journal(pyramid_ws.root / "runs" / "cut" / "journal.sqlite").dump()
    assert full["layers"] == cut["layers"]
    assert full["part_layers"] == cut["part_layers"]
    assert full["snapshots"] == cut["snapshots"]


@pytest.mark.parametrize("kind", ["dropped", "nan", "saturated", "late", "dead"])
def test_camera_fault_is_retried_and_journaled(pyramid_ws, kind):
    cfg = Config()
    # snapshot 2 * 150 + 1 is layer ~150's pre-dwell frame (two frames per layer with a dwell)
    s = start_run(pyramid_ws, cfg, "defaults",
                  RunOptions("static-idt", seed=0, static_idt_s=2.0, run_id=f"f-{kind}", faults={301: kind}))
    assert s["finished"]
    with Journal(pyramid_ws.root / "runs" / f"f-{kind}" / "journal.sqlite") as j:
        snaps = j.snapshots()
        events = j.events()
    faulty = snaps["fault"] != ""
    assert faulty.any(), "the injected fault was not seen"
    if kind == "dead":
        return  # 20 % dead pixels: detected as a fault or tolerated; either is journaled
    layer_of_fault = snaps["layer"][faulty]
    assert any("camera:" in e[3] for e in events)
    # the retry produced a good reading for the same layer
    for k in set(layer_of_fault.astype(int)):
        mine = (snaps["layer"] == k) & (snaps["fault"] == "")
        assert mine.any()


def test_export_feeds_fit(pyramid_ws):
    res = run("run", "--static-idt", "15", "--work", pyramid_ws.root, "--id", "cal", "--json")
    assert res.exit_code == 0, res.output
    res = run("export", "cal", "--work", pyramid_ws.root, "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    log = BuildLog.from_csv(out["build_log"])
    assert len(log) == 333 and np.all(log.idt_s[:-1] == 15.0) and log.idt_s[-1] == 0.0  # none after the last layer
    res = run("fit", out["build_log"], "--layers", "100:300", "--work", pyramid_ws.root, "--json")
    assert res.exit_code == 0, res.output


def test_run_needs_one_mode(pyramid_ws):
    res = run("run", "--work", pyramid_ws.root)
    assert res.exit_code == 2 and "give one mode" in res.output
    res = run("run", "--uncontrolled", "--open-loop", "--work", pyramid_ws.root)
    assert res.exit_code == 2
    res = run("export", "nope", "--work", pyramid_ws.root)
    assert res.exit_code == 2 and "no journal" in res.output


def test_a_part_the_camera_cannot_see_is_a_warning_not_a_traceback(tmp_path):
    """A 0.2 mm wall (narrower than the camera's region of interest can use): the closed-loop run
    finishes, says in a warning that it measured nothing, and its max ILT is empty, not a crash."""
    import trimesh

    stl = tmp_path / "wall.stl"
    trimesh.creation.box(extents=(0.2, 10.0, 0.9)).apply_translation((0, 0, 0.45)).export(stl)
    work = str(tmp_path / "w")
    assert runner.invoke(app, ["slice", str(stl), "--work", work]).exit_code == 0
    # 30 layers: a buffer shorter than the default 100, which would leave the controller nothing
    res = runner.invoke(app, ["run", "--closed-loop", "--t-ref", "620C", "--buffer-layers", "10", "--work", work])
    assert res.exit_code == 0, res.output
    assert "camera read no ILT of part wall in any layer" in " ".join(res.output.split())
    with Journal(next((tmp_path / "w" / "runs").glob("*/journal.sqlite"))) as j:
        meta, events = j.meta(), j.events()
        faults = set(j.snapshots()["fault"])
    assert meta["metrics"]["max_ilt_k"] is None and meta["finished"]
    assert "" not in faults and any(e[2] == "warning" and "camera read no ILT" in e[3] for e in events)


def test_the_latest_run_is_the_one_started_last_whatever_its_id(tmp_path, examples_dir):
    """`planner export` / `report` / `--resume latest` default to the run started last: a run
    named "zz-first" (which sorts after time-stamp ids) started before a default-id run is not it."""
    import datetime as dt
    from pathlib import Path

    from planner.runtime.export import resolve_run

    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", tmp_path).exit_code == 0
    ws, cfg = Workspace(tmp_path), Config()
    start_run(ws, cfg, "defaults", RunOptions("uncontrolled", run_id="zz-first", max_layers=3))
    with Journal(ws.path("runs") / "zz-first" / "journal.sqlite") as j:
        j.set_meta(created=(dt.datetime.now() - dt.timedelta(minutes=5)).isoformat(timespec="seconds"))
    later = start_run(ws, cfg, "defaults", RunOptions("uncontrolled", max_layers=3))
    assert resolve_run(ws, None) == Path(later["journal"])
    res = run("export", "--work", tmp_path)
    assert res.exit_code == 0 and later["run"] in res.output, res.output


@pytest.mark.parametrize("command, t_ref", [
    (["predict"], "3000C"),
    (["optimize"], "3000C"),
    (["optimize"], "inverted_pyramid=3000C"),
    (["run", "--uncontrolled"], "3000C"),
    (["run", "--closed-loop"], "inverted_pyramid=-10C"),
    (["study", "supports", "STL"], "3000C"),
    (["study", "control", "STL"], "3000C"),
    (["study", "control", "STL"], ""),  # an empty --t-ref fell back to the config's silently
])
def test_every_t_ref_option_refuses_absurd_references(pyramid_ws, examples_dir, command, t_ref):
    """--t-ref 3000C was accepted by every command that takes it; now one line, nothing written."""
    command = [examples_dir / "inverted_pyramid.stl" if c == "STL" else c for c in command]
    before = sorted(p.relative_to(pyramid_ws.root) for p in pyramid_ws.root.rglob("*"))
    res = run(*command, "--t-ref", t_ref, "--work", pyramid_ws.root)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("planner: --t-ref ") and "expected" in lines[0], res.output
    assert sorted(p.relative_to(pyramid_ws.root) for p in pyramid_ws.root.rglob("*")) == before


@pytest.mark.parametrize("args, message", [
    # numpy's SeedSequence raised ValueError (a traceback) and left an empty run folder
    (["--uncontrolled", "--seed", "-1"], "--seed -1: expected a whole number >= 0"),
    # a dwell of 1e9 s every layer ran for ever on the virtual machine; inf failed inside it
    (["--static-idt", "1e9"], "--static-idt 1000000000.0: expected a dwell in [0, 600] seconds (machine.max_idt_s)"),
    (["--static-idt", "inf"], "--static-idt inf: expected a dwell in [0, 600] seconds"),
    # the run id is a folder name: '..' put the journal in the workspace, 'a/b' a nested folder
    (["--uncontrolled", "--id", ".."], "--id '..': expected a folder name"),
    (["--uncontrolled", "--id", "a/b"], "--id 'a/b': expected a folder name"),
    # a part the plate does not have was silently ignored
    (["--closed-loop", "--t-ref", "nope=620C"], "--t-ref nope=...: no part 'nope' in layers.csv (parts: inverted_pyramid)"),
    # the controller never started, rc 0, no word (issue 18 row 15); `optimize` refuses the same value
    (["--closed-loop", "--buffer-layers", "400"], "--buffer-layers 400: the plate has only 333 layers; nothing left "
                                                  "to control"),
    (["--heating-only", "--buffer-layers", "332"], "--buffer-layers 332: the plate has only 333 layers"),
])
def test_bad_run_options_are_one_line_errors(tmp_path, examples_dir, args, message):
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", tmp_path).exit_code == 0
    res = run("run", *args, "--work", tmp_path)
    assert res.exit_code == 2 and message in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
    assert not (tmp_path / "journal.sqlite").exists()


def test_a_config_buffer_longer_than_the_plate_is_refused_naming_the_key(tmp_path, examples_dir):
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", tmp_path).exit_code == 0
    (tmp_path / "config.toml").write_text("[controller]\nbuffer_layers = 1000\n")
    res = run("run", "--closed-loop", "--work", tmp_path)
    assert res.exit_code == 2, res.output
    assert "controller.buffer_layers = 1000: the plate has only 333 layers; nothing left to control" in res.output
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
