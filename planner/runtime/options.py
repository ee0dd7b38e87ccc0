"""The options of `planner run` as one dataclass, :class:`RunOptions`: each default written once
(the command line's flags take theirs from here), checked by one :meth:`RunOptions.validate`
that every caller goes through (:func:`planner.runtime.stage.start_run`: the CLI, the studies,
the machine server, the recipes). Light on purpose: the CLI imports it for its defaults.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from planner.errors import PlannerError

MODES = ("uncontrolled", "static-idt", "open-loop", "excite", "closed-loop", "heating-only")
PLAN_MODES = ("open-loop", "closed-loop", "heating-only")  # the modes that build plan.csv (if any)
MPC_MODELS = ("auto", "stack", "lumped")
MPC_SOLVERS = ("newton", "ipopt")
# The MPC's defaults, for the flags, the run's options and the controller's parameters alike
DEFAULT_MPC_HORIZON = 200  # window [layers]
DEFAULT_MPC_BUDGET_S = 0.5  # wall-clock budget of one layer's solve [s]
DEFAULT_MPC_SOLVER = "newton"
DEFAULT_MPC_MAX_OFFSET_K = 50.0  # model offset [K] above which the heating mode uses the feedback law
DEFAULT_MPC_MODEL = "auto"


@dataclass(frozen=True)
class RunOptions:
    """One run's options. The ``mpc*`` and ``online_model`` fields are the journal's meta "mpc"
    keys and the ``--mpc*`` flags, named alike."""

    mode: str
    seed: int = 0
    static_idt_s: float = 15.0
    t_ref_k: dict | None = None  # per part ("" = every part)
    buffer_layers: int | None = None
    machine: str = "virtual"
    run_id: str | None = None
    faults: dict | None = None  # snapshot index -> fault kind (tests, demonstrations)
    max_layers: int | None = None  # stop after this many plate layers (tests of resume)
    mpc: bool = False  # --closed-loop --mpc: predictive heating mode (planner.runtime.mpc)
    mpc_horizon: int | None = DEFAULT_MPC_HORIZON  # window [layers]; None or 0: the full remaining horizon
    online_model: bool = False  # --online-model: the MPC's G from the online estimate
    mpc_budget_s: float = DEFAULT_MPC_BUDGET_S  # --mpc-budget: wall-clock budget of a layer's solve [s]
    mpc_replan_dwell: bool = False  # --mpc-replan-dwell: the MPC's dwells become the plan's expected ones
    mpc_model_gain: bool = False  # --mpc-model-gain: no gain correction / keep-heating with the online model
    # --mpc-solver: "newton" (active-set Newton from warm starts, IPOPT if it fails) or "ipopt"
    mpc_solver: str = DEFAULT_MPC_SOLVER
    # --mpc-max-offset: above this model offset [K] the law heats; None: never
    mpc_max_offset_k: float | None = DEFAULT_MPC_MAX_OFFSET_K
    mpc_model: str = DEFAULT_MPC_MODEL  # --mpc-model: the window's model, "stack", "lumped" or "auto" (model.json's family)
    on_camera_loss: str | None = None  # --on-camera-loss: "stop" or "plan"; None: controller.on_camera_loss

    def validate(self, max_idt_s: float) -> None:
        """One line naming the flag and the value for the first option that cannot run
        (``max_idt_s``: the machine's longest dwell [s], machine.max_idt_s)."""
        if self.mode not in MODES:
            raise PlannerError(f"run mode {self.mode!r}: expected one of {', '.join(MODES)}")
        if self.mode == "static-idt" and not 0 <= self.static_idt_s <= max_idt_s:
            raise PlannerError(f"--static-idt {self.static_idt_s}: expected a dwell in [0, {max_idt_s:g}] "
                               "seconds (machine.max_idt_s)")
        if self.seed < 0:
            raise PlannerError(f"--seed {self.seed}: expected a whole number >= 0")
        # --id names the run's folder WORK/runs/<id>: one plain folder name
        if self.run_id is not None and (self.run_id in ("", ".", "..")
                                        or not re.fullmatch(r"[A-Za-z0-9._-]+", self.run_id)):
            raise PlannerError(f"--id {self.run_id!r}: expected a folder name of letters, digits, '.', '_' or '-'")
        if self.buffer_layers is not None and self.buffer_layers < 0:
            raise PlannerError(f"--buffer-layers {self.buffer_layers}: must be >= 0")
        if (self.mpc or self.online_model or self.mpc_replan_dwell) and self.mode != "closed-loop":
            raise PlannerError("--mpc, --online-model and --mpc-replan-dwell need --closed-loop")
        if (self.online_model or self.mpc_replan_dwell) and not self.mpc:
            raise PlannerError("--online-model and --mpc-replan-dwell act through the MPC: give --mpc with them")
        if self.mpc_model_gain and not self.online_model:
            raise PlannerError("--mpc-model-gain turns off the online model's gain correction: give --online-model with it")
        if self.mpc_model not in MPC_MODELS:
            raise PlannerError(f"--mpc-model {self.mpc_model!r}: expected 'stack', 'lumped' or 'auto'")
        if self.mpc_solver not in MPC_SOLVERS:
            raise PlannerError(f"--mpc-solver {self.mpc_solver!r}: expected 'newton' or 'ipopt'")
        if not self.mpc_budget_s > 0:
            raise PlannerError(f"--mpc-budget {self.mpc_budget_s}: must be > 0 seconds")
        if self.mpc_max_offset_k is not None and not self.mpc_max_offset_k > 0:
            raise PlannerError(f"--mpc-max-offset {self.mpc_max_offset_k}: must be > 0 kelvin (inf: never)")
        if self.mpc_horizon is not None and (self.mpc_horizon < 0 or self.mpc_horizon == 1):
            raise PlannerError(f"--mpc-horizon {self.mpc_horizon}: must be 0 (full horizon) or at least 2 layers")
