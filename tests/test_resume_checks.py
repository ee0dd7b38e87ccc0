"""`planner run --resume` continues a run only on the inputs it started with, and with its own
settings (issue 18, rows 2 and 3)."""

import shutil

import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import Config, read_config
from planner.runtime.journal import Journal
from planner.runtime.stage import RunOptions, start_run
from planner.workspace import Workspace

runner = CliRunner()


@pytest.fixture(scope="module")
def sliced(tmp_path_factory, examples_dir):
    """The pyramid sliced and planned at 620 C (copied for each test, which changes it)."""
    w = tmp_path_factory.mktemp("checks") / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    res = runner.invoke(app, ["optimize", "--t-ref", "620C", "--work", str(w), "--json"])
    assert res.exit_code == 0, res.output
    return w


@pytest.fixture
def w(sliced, tmp_path):
    shutil.copytree(sliced, tmp_path / "w")
    return tmp_path / "w"


def stopped_run(w, mode, run_id, layers, **kw):
    cfg = read_config(w / "config.toml") if (w / "config.toml").exists() else Config()
    s = start_run(Workspace(w), cfg, "test", RunOptions(mode, run_id=run_id, max_layers=layers, **kw))
    assert s["finished"] is False and s["last_layer"] == layers


def resume(w, run_id, *extra):
    res = runner.invoke(app, ["run", "--resume", run_id, "--work", str(w), *extra])
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    return res.exit_code, lines[0]


def test_a_plan_optimized_again_after_the_run_started_is_refused_by_resume(w):
    """Row 2: an open-loop run stopped at layer 150, a new `optimize --t-ref 600C`, then `--resume`
    ran its last 183 layers from the other plan, rc 0."""
    stopped_run(w, "open-loop", "ol", 150)
    assert runner.invoke(app, ["optimize", "--t-ref", "600C", "--work", str(w), "--json"]).exit_code == 0
    code, line = resume(w, "ol")
    assert code == 2
    assert f"{w / 'plan.csv'}: changed since run ol started" in line, line
    with Journal(w / "runs" / "ol" / "journal.sqlite") as j:
        assert j.last_layer() == 150 and j.meta()["finished"] is False


def change_layer_table(w, examples_dir):
    res = runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--id", "other", "--work", str(w)])
    assert res.exit_code == 0, res.output


def add_heating_model(w, examples_dir):
    from planner.runtime.controller import DEFAULT_HEATING_MODEL

    shutil.copyfile(DEFAULT_HEATING_MODEL, w / "heating_model.json")


def add_model(w, examples_dir):
    from planner.thermal.modelfile import DEFAULT_MODEL

    shutil.copyfile(DEFAULT_MODEL, w / "model.json")


def remove_plan(w, examples_dir):
    (w / "plan.csv").unlink()


@pytest.mark.parametrize("change, name, said, kw", [
    (change_layer_table, "layers.csv", "changed since run r started", {}),
    (add_heating_model, "heating_model.json", "was not in the workspace when run r started", {}),
    (add_model, "model.json", "was not in the workspace when run r started", {"mpc": True}),
    (remove_plan, "plan.csv", "is gone since run r started", {}),
])
def test_resume_refuses_any_input_changed_since_the_start_naming_it(w, examples_dir, change, name, said, kw):
    stopped_run(w, "closed-loop", "r", 3, t_ref_k={"": 893.15}, **kw)
    change(w, examples_dir)
    code, line = resume(w, "r")
    assert code == 2 and f"{w / name}: {said}" in line, line


def test_resume_refuses_a_config_changed_since_the_start_naming_the_key(w):
    (w / "config.toml").write_text("[machine]\nmax_idt_s = 90\n")
    stopped_run(w, "static-idt", "c", 3)
    (w / "config.toml").write_text("[machine]\nmax_idt_s = 60\n")
    code, line = resume(w, "c")
    assert code == 2 and "machine.max_idt_s = 60 now, 90 when run c started" in line and "config.toml" in line, line
    (w / "config.toml").unlink()  # the built-in defaults: 90 s is not theirs either
    code, line = resume(w, "c")
    assert code == 2 and "built-in defaults" in line and "machine.max_idt_s" in line, line
    (w / "config.toml").write_text("[machine]\nmax_idt_s = 90\n")  # as at the start: it goes on
    res = runner.invoke(app, ["run", "--resume", "c", "--work", str(w), "--json"])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("extra, given, journal", [
    # Row 3: rc 0 on the old settings, silently.
    (["--machine", "exec:/bin/false", "--seed", "9", "--t-ref", "500C"],
     "--seed 9, --t-ref 500C, --machine exec:/bin/false", "--seed 7, --t-ref 620C, --machine virtual"),
    (["--buffer-layers", "5", "--id", "other"], "--buffer-layers 5, --id other", "--buffer-layers 100, --id r"),
    (["--open-loop"], "--open-loop", "--closed-loop"),
    (["--closed-loop", "--mpc", "--mpc-horizon", "50"], "--mpc, --mpc-horizon 50", "no --mpc, --mpc-horizon 200"),
    (["--t-ref", "inverted_pyramid=600C"], "--t-ref inverted_pyramid=600C", "--t-ref inverted_pyramid=620C"),
])
def test_resume_refuses_options_that_conflict_with_the_journal_in_one_line(w, extra, given, journal):
    stopped_run(w, "closed-loop", "r", 3, t_ref_k={"": 893.15}, seed=7)
    code, line = resume(w, "r", *extra)
    assert code == 2, line
    assert f"--resume r: {given} given, the run's journal has {journal}" in line, line
    with Journal(w / "runs" / "r" / "journal.sqlite") as j:
        assert j.last_layer() == 3


def test_resume_takes_options_that_agree_with_the_journal(w):
    stopped_run(w, "closed-loop", "r", 3, t_ref_k={"": 893.15}, seed=7)
    res = runner.invoke(app, ["run", "--resume", "r", "--closed-loop", "--seed", "7", "--t-ref", "620C",
                              "--machine", "virtual", "--id", "r", "--buffer-layers", "100", "--work", str(w), "--json"])
    assert res.exit_code == 0, res.output
