"""Ctrl-C during `planner optimize` (issue 18, row 17): exit 130 with one line and nothing written,
also when IPOPT turns the KeyboardInterrupt into a failed solve (CasADi does)."""

import os
import signal

import pytest
from typer.testing import CliRunner

from planner.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def w(sliced_pyramid):
    w = sliced_pyramid("intr")
    assert runner.invoke(app, ["optimize", "--t-ref", "620C", "--work", str(w)]).exit_code == 0
    return w


def swallowed(*args, **kwargs):
    """What CasADi's IPOPT does with a Ctrl-C in a solve: catches it, reports a failed solve."""
    try:
        os.kill(os.getpid(), signal.SIGINT)
    except KeyboardInterrupt:
        pass
    return {"success": False, "status": "NonIpopt_Exception_Thrown", "iterations": 21}


def raised(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGINT)


@pytest.mark.parametrize("solver", [swallowed, raised])
def test_ctrl_c_in_optimize_is_exit_130_one_line_and_the_plan_unchanged(w, monkeypatch, solver):
    import planner.ocp.stackproblem as sp

    before = {n: (w / n).read_bytes() for n in ("plan.csv", "plan.json")}
    monkeypatch.setattr(sp, "plan_stack", solver)
    res = runner.invoke(app, ["optimize", "--t-ref", "640C", "--work", str(w)])
    assert res.exit_code == 130, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert lines == ["planner: optimize: interrupted (Ctrl-C); no plan written; plan.csv as it was"], res.output
    assert {n: (w / n).read_bytes() for n in before} == before
    assert not [p for p in os.listdir(w) if p.endswith(".tmp")]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back
