"""The options of `planner run` and `planner optimize` are checked by one validate() each, for
every caller: the CLI, and the stage functions the studies and recipes call directly (issue 16
item 6). The CLI's messages for the same mistakes: tests/test_runtime.py, tests/test_cli_optimize.py."""

import pytest

from planner.config import Config
from planner.errors import PlannerError
from planner.ocp.problem import Weights
from planner.ocp.stage import OptimizeOptions, run_optimize
from planner.runtime.options import MpcOptions, RunOptions
from planner.runtime.stage import start_run
from planner.thermal.modelfile import load_model
from planner.workspace import Workspace


@pytest.mark.parametrize("kw, mpc, said", [
    ({"mode": "closed-loop"}, {}, None),
    ({"mode": "closed-loop", "mpc": True}, {"online_model": True, "model_gain": True, "horizon": None}, None),
    ({"mode": "warm"}, {}, "run mode 'warm': expected one of"),
    ({"mode": "static-idt", "static_idt_s": 601.0}, {}, "--static-idt 601.0: expected a dwell in [0, 600]"),
    ({"mode": "uncontrolled", "seed": -2}, {}, "--seed -2: expected a whole number >= 0"),
    ({"mode": "uncontrolled", "run_id": "a b"}, {}, "--id 'a b': expected a folder name"),
    ({"mode": "closed-loop", "buffer_layers": -1}, {}, "--buffer-layers -1: must be >= 0"),
    ({"mode": "heating-only", "mpc": True}, {}, "--mpc, --online-model and --mpc-replan-dwell need --closed-loop"),
    ({"mode": "closed-loop"}, {"online_model": True}, "give --mpc with them"),
    ({"mode": "closed-loop", "mpc": True}, {"model_gain": True}, "give --online-model with it"),
    ({"mode": "closed-loop", "mpc": True}, {"model": "cubic"}, "--mpc-model 'cubic': expected"),
    ({"mode": "closed-loop", "mpc": True}, {"solver": "sqp"}, "--mpc-solver 'sqp': expected"),
    ({"mode": "closed-loop", "mpc": True}, {"budget_s": 0.0}, "--mpc-budget 0.0: must be > 0 seconds"),
    ({"mode": "closed-loop", "mpc": True}, {"max_offset_k": float("nan")}, "--mpc-max-offset nan: must be > 0"),
    ({"mode": "closed-loop", "mpc": True}, {"horizon": 1}, "--mpc-horizon 1: must be 0 (full horizon) or at least 2"),
])
def test_run_options_validate(kw, mpc, said):
    opts = RunOptions(**kw, mpc_options=MpcOptions(**mpc))
    if said is None:
        opts.validate(600.0)
    else:
        with pytest.raises(PlannerError) as err:
            opts.validate(600.0)
        assert said in err.value.message


@pytest.mark.parametrize("kw, said", [
    ({}, None),
    ({"horizon": 0}, None),
    ({"horizon": None, "max_offset_k": None, "model": "stack", "solver": "ipopt"}, None),
    ({"model_gain": True}, "--mpc-model-gain turns off the online model's gain correction: give --online-model with it"),
    ({"model": "cubic"}, "--mpc-model 'cubic': expected 'stack', 'lumped' or 'auto'"),
    ({"solver": "sqp"}, "--mpc-solver 'sqp': expected 'newton' or 'ipopt'"),
    ({"budget_s": -1.0}, "--mpc-budget -1.0: must be > 0 seconds"),
    ({"max_offset_k": 0.0}, "--mpc-max-offset 0.0: must be > 0 kelvin (inf: never)"),
    ({"horizon": -3}, "--mpc-horizon -3: must be 0 (full horizon) or at least 2 layers"),
])
def test_mpc_options_validate_says_the_flag_and_the_value(kw, said):
    opts = MpcOptions(**kw)
    if said is None:
        opts.validate()
    else:
        with pytest.raises(PlannerError) as err:
            opts.validate()
        assert err.value.message == said


def test_mpc_options_are_the_journals_meta_and_back():
    opts = MpcOptions(horizon=60, budget_s=2.0, solver="ipopt", max_offset_k=None, model="lumped", replan_dwell=True,
                      model_gain=True, online_model=True)
    meta = opts.meta(True)
    assert meta == {"mpc": True, "mpc_horizon": 60, "online_model": True, "mpc_budget_s": 2.0, "mpc_replan_dwell": True,
                    "mpc_model_gain": True, "mpc_solver": "ipopt", "mpc_max_offset_k": None, "mpc_model": "lumped"}
    assert MpcOptions.from_meta(meta) == (True, opts)
    assert MpcOptions().meta(False, window="stack")["mpc_model"] == "stack"  # the window the MPC chose
    # a journal from before the MPC (no "mpc") or before --mpc-model (the lumped window then)
    assert MpcOptions.from_meta(None) == (False, MpcOptions(model="lumped"))
    assert MpcOptions.from_meta({"mpc": True, "mpc_horizon": 120}) == (True, MpcOptions(horizon=120, model="lumped"))


def test_start_run_refuses_bad_options_before_it_touches_the_workspace(tmp_path):
    # a caller other than the CLI (a study, a recipe) gets the same line, and no run folder
    with pytest.raises(PlannerError) as err:
        start_run(Workspace(tmp_path), Config(), "defaults", RunOptions("static-idt", mpc=True, run_id="x"))
    assert "need --closed-loop" in err.value.message
    assert not (tmp_path / "runs").exists()


def test_run_optimize_refuses_bad_options_and_writes_no_plan(sliced_pyramid):
    work = sliced_pyramid("optimize-options")
    opts = OptimizeOptions(t_ref_k={"": 893.15}, buffer_layers=0, max_idt_s=-1.0, weights=Weights())
    with pytest.raises(PlannerError) as err:
        run_optimize(Workspace(work), Config(), "defaults", load_model(work, None), opts)
    assert "--max-idt -1.0: must be >= 0 seconds" in err.value.message
    assert not (work / "plan.csv").exists()
