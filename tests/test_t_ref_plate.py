"""A reference ILT at or below the plate's temperature is refused with the reason, by optimize,
run, predict and the config (issue 18, row 9: `--t-ref 0C` planned a 36 h build); a refusal names
the flag that gets past it (a failed warm-started solve names --cold)."""

import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import Config
from planner.errors import PlannerError
from planner.runtime.stage import RunOptions, start_run
from planner.workspace import Workspace

runner = CliRunner()


@pytest.fixture(scope="module")
def w(sliced_pyramid):
    w = sliced_pyramid("tref")
    return w


def said(res) -> str:
    return " ".join(res.output.split())


@pytest.mark.parametrize("args, flag", [
    (["optimize", "--t-ref", "0C"], "--t-ref 0C"),
    (["optimize", "--t-ref", "inverted_pyramid=200C"], "--t-ref inverted_pyramid=200C"),
    (["run", "--closed-loop", "--t-ref", "150C"], "--t-ref 150C"),
    (["run", "--uncontrolled", "--t-ref", "inverted_pyramid=199.5C"], "--t-ref inverted_pyramid=199.5C"),
    (["predict", "--t-ref", "473.15K"], "--t-ref 200C"),
])
def test_a_t_ref_at_or_below_the_plate_is_refused_naming_the_flag(w, args, flag):
    res = runner.invoke(app, [*args, "--work", str(w)])
    text = said(res)
    assert res.exit_code == 2, res.output
    assert f"{flag}: at or below the plate's 200 C (material.plate_temperature_k" in text, text
    assert "give " + flag.split(" ")[0] + " " in text and "above 200C" in text and "Traceback" not in text
    assert not (w / "runs").exists() or not any((w / "runs").iterdir())  # no run started
    assert not (w / "plan.csv").exists() and not (w / "prediction.csv").exists()


def test_the_config_default_is_held_to_the_plate_too(w):
    (w / "config.toml").write_text("[optimize]\nt_ref_k = 450.0\n")
    try:
        res = runner.invoke(app, ["optimize", "--work", str(w)])
        assert res.exit_code == 2
        assert "--t-ref 176.85C: at or below the plate's 200 C" in said(res)
        assert "(optimize.t_ref_k in the config for the default)" in said(res)
    finally:
        (w / "config.toml").unlink()


def test_the_run_api_refuses_it_as_the_command_does(w):
    with pytest.raises(PlannerError, match="--t-ref 0C: at or below the plate's 200 C"):
        start_run(Workspace(w), Config(), "defaults", RunOptions("closed-loop", t_ref_k={"": 273.15}, run_id="cold"))
    assert not (w / "runs" / "cold").exists()


def test_a_failed_solve_from_the_previous_plan_names_cold(w, monkeypatch):
    assert runner.invoke(app, ["optimize", "--t-ref", "620C", "--work", str(w)]).exit_code == 0
    try:
        import planner.ocp.stackproblem as sp

        monkeypatch.setattr(sp, "plan_stack", lambda *a, **k: {"success": False, "status": "Maximum_Iterations_Exceeded",
                                                               "iterations": 300})
        res = runner.invoke(app, ["optimize", "--t-ref", "640C", "--work", str(w)])
        assert res.exit_code == 3 and "it started from the previous plan.csv: try --cold" in said(res), res.output
        res = runner.invoke(app, ["optimize", "--t-ref", "640C", "--cold", "--work", str(w)])
        assert res.exit_code == 3 and "--cold" not in said(res) and "try --time-limit" in said(res)
    finally:
        for name in ("plan.csv", "plan.json"):
            (w / name).unlink(missing_ok=True)
