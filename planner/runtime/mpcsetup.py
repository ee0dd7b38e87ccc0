"""The MPC heating law a run asks for (`planner run --closed-loop --mpc ...`): the window on the
layer-stack model (:mod:`planner.runtime.stackmpc`) or on the lumped one
(:mod:`planner.runtime.mpc`), as ``--mpc-model`` and model.json's family say, with its
parameters from the run's options and the config."""

from __future__ import annotations

from planner.ocp.problem import Weights
from planner.runtime.controller import SwitchedController
from planner.runtime.estimator import ConductanceEstimator
from planner.runtime.mpc import MpcLaw, MpcParams, PlateGrid
from planner.runtime.options import RunOptions
from planner.runtime.stackmpc import stack_mpc_law


def mpc_law(opts: RunOptions, cfg, workspace, table, base: SwitchedController) -> MpcLaw:
    """The heating law of `planner run --closed-loop --mpc [--mpc-horizon N] [--online-model
    [--mpc-model-gain]]` for the switched controller ``base`` (its parameters, and its feedback
    law as the fallback)."""
    from planner.errors import PlannerError
    from planner.ocp.plate import arrange, other_laser_s
    from planner.thermal.modelfile import load_model

    o, m = cfg.optimize, opts.mpc_options
    plate = arrange(table, tuple(base.parts))
    mf = load_model(workspace.root)
    weights = Weights(o.weight_track, o.weight_idt_per_s, o.weight_energy_per_kj, o.weight_dpower)
    window = m.model if m.model != "auto" else ("stack" if mf.planning is mf.stack else "lumped")
    if window == "stack":
        if mf.stack is None:
            raise PlannerError("--mpc-model stack: model.json has no stack model (fit one: planner fit LOG.csv "
                               "--family stack), or give --mpc-model lumped")
        if m.replan_dwell:
            raise PlannerError("--mpc-replan-dwell: the stack model's window holds the plan's dwells; give "
                               "--mpc-model lumped with it")
        params = MpcParams(horizon=m.horizon or None, weights=weights, budget_s=m.budget_s, max_offset_k=m.max_offset_k)
        return stack_mpc_law(cfg, params, mf, table, plate, other_laser_s(plate), m.online_model, base)
    grid = PlateGrid(plate.area_m2, plate.exposure_s, other_laser_s(plate), plate.active)
    # The online model comes with the gain correction to the heating model's DC gain unless
    # --mpc-model-gain (docs/control-study.md, "Gain correction"); Algorithm 1's switching stays.
    corrected = m.online_model and not m.model_gain
    dc = base.model.dc_gain_k_per_w if corrected else None
    params = MpcParams(horizon=m.horizon or None, weights=weights, budget_s=m.budget_s, replan_dwell=m.replan_dwell,
                       dc_gain_k_per_w=dc, newton=m.solver == "newton", max_offset_k=m.max_offset_k)
    est = ConductanceEstimator(mf.model, mf.constants) if m.online_model else None
    return MpcLaw(base, plate=grid, mat=mf.constants, model=mf.model, mpc=params,
                  power_nominal_w=cfg.process.power_nominal_w, max_idt_s=cfg.machine.max_idt_s, estimator=est)
