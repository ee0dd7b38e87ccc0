"""The options of `planner run` and `planner optimize` are checked by one validate() each, for
every caller: the CLI, and the stage functions the studies and recipes call directly (issue 16
item 6). The CLI's messages for the same mistakes: tests/test_runtime.py, tests/test_cli_optimize.py."""

import pytest

from planner.config import Config
from planner.errors import PlannerError
from planner.ocp.problem import Weights
from planner.ocp.stage import OptimizeOptions, run_optimize
from planner.runtime.options import RunOptions
from planner.runtime.stage import start_run
from planner.thermal.modelfile import load_model
from planner.workspace import Workspace


@pytest.mark.parametrize("kw, said", [
    ({"mode": "closed-loop"}, None),
    ({"mode": "closed-loop", "mpc": True, "online_model": True, "mpc_model_gain": True, "mpc_horizon": None}, None),
    ({"mode": "warm"}, "run mode 'warm': expected one of"),
    ({"mode": "static-idt", "static_idt_s": 601.0}, "--static-idt 601.0: expected a dwell in [0, 600]"),
    ({"mode": "uncontrolled", "seed": -2}, "--seed -2: expected a whole number >= 0"),
    ({"mode": "uncontrolled", "run_id": "a b"}, "--id 'a b': expected a folder name"),
    ({"mode": "closed-loop", "buffer_layers": -1}, "--buffer-layers -1: must be >= 0"),
    ({"mode": "heating-only", "mpc": True}, "--mpc, --online-model and --mpc-replan-dwell need --closed-loop"),
    ({"mode": "closed-loop", "online_model": True}, "give --mpc with them"),
    ({"mode": "closed-loop", "mpc": True, "mpc_model_gain": True}, "give --online-model with it"),
    ({"mode": "closed-loop", "mpc": True, "mpc_model": "cubic"}, "--mpc-model 'cubic': expected"),
    ({"mode": "closed-loop", "mpc": True, "mpc_solver": "sqp"}, "--mpc-solver 'sqp': expected"),
    ({"mode": "closed-loop", "mpc": True, "mpc_budget_s": 0.0}, "--mpc-budget 0.0: must be > 0 seconds"),
    ({"mode": "closed-loop", "mpc": True, "mpc_max_offset_k": float("nan")}, "--mpc-max-offset nan: must be > 0"),
    ({"mode": "closed-loop", "mpc": True, "mpc_horizon": 1}, "--mpc-horizon 1: must be 0 (full horizon) or at least 2"),
])
def test_run_options_validate(kw, said):
    opts = RunOptions(**kw)
    if said is None:
        opts.validate(600.0)
    else:
        with pytest.raises(PlannerError) as err:
            opts.validate(600.0)
        assert said in err.value.message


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
