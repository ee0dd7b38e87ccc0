"""The options of `planner run` as dataclasses, :class:`RunOptions` holding the MPC's
:class:`MpcOptions`: each default written once (the command line's flags take theirs from
here), checked by one :meth:`RunOptions.validate` (which applies :meth:`MpcOptions.validate`)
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


@dataclass(frozen=True)
class MpcOptions:
    """The predictive heating mode's options (``--closed-loop --mpc``), each default written once:
    the ``--mpc-*`` and ``--online-model`` flags, the run's options and the MPC's parameters
    (:class:`planner.runtime.mpc.MpcParams`) take theirs from here. In the journal's meta
    "mpc" they are the keys of :meth:`meta`."""

    horizon: int | None = 200  # --mpc-horizon: window [layers]; None or 0: the full remaining horizon
    budget_s: float = 0.5  # --mpc-budget: wall-clock budget of one layer's solve [s]
    # --mpc-solver: "newton" (active-set Newton from warm starts, IPOPT if it fails) or "ipopt"
    solver: str = "newton"
    # --mpc-max-offset: above this model offset [K] the heating mode uses the feedback law; None: never
    max_offset_k: float | None = 50.0
    model: str = "auto"  # --mpc-model: the window's model, "stack", "lumped" or "auto" (model.json's family)
    replan_dwell: bool = False  # --mpc-replan-dwell: the MPC's dwells become the plan's expected ones
    model_gain: bool = False  # --mpc-model-gain: no gain correction / keep-heating with the online model
    online_model: bool = False  # --online-model: the MPC's G from the online estimate

    def validate(self) -> None:
        """One line naming the flag and the value for the first option that cannot run."""
        if self.model_gain and not self.online_model:
            raise PlannerError("--mpc-model-gain turns off the online model's gain correction: give --online-model with it")
        if self.model not in MPC_MODELS:
            raise PlannerError(f"--mpc-model {self.model!r}: expected 'stack', 'lumped' or 'auto'")
        if self.solver not in MPC_SOLVERS:
            raise PlannerError(f"--mpc-solver {self.solver!r}: expected 'newton' or 'ipopt'")
        if not self.budget_s > 0:
            raise PlannerError(f"--mpc-budget {self.budget_s}: must be > 0 seconds")
        if self.max_offset_k is not None and not self.max_offset_k > 0:
            raise PlannerError(f"--mpc-max-offset {self.max_offset_k}: must be > 0 kelvin (inf: never)")
        if self.horizon is not None and (self.horizon < 0 or self.horizon == 1):
            raise PlannerError(f"--mpc-horizon {self.horizon}: must be 0 (full horizon) or at least 2 layers")

    def meta(self, mpc: bool, window: str | None = None) -> dict:
        """The journal's meta "mpc": ``mpc`` (--mpc given) and the options under their keys, the
        window's model as the MPC chose it (``window``; None: as given)."""
        return {"mpc": mpc, "mpc_horizon": self.horizon, "online_model": self.online_model,
                "mpc_budget_s": self.budget_s, "mpc_replan_dwell": self.replan_dwell,
                "mpc_model_gain": self.model_gain, "mpc_solver": self.solver,
                "mpc_max_offset_k": self.max_offset_k, "mpc_model": window or self.model}

    @staticmethod
    def from_meta(meta: dict | None) -> tuple[bool, "MpcOptions"]:
        """(--mpc given, the options) from a journal's meta "mpc" (:meth:`meta`); a key it lacks
        has its default, but a journal from before --mpc-model ran the lumped window."""
        m = {"mpc_model": "lumped", **(meta or {})}
        names = {"mpc_horizon": "horizon", "online_model": "online_model", "mpc_budget_s": "budget_s",
                 "mpc_replan_dwell": "replan_dwell", "mpc_model_gain": "model_gain", "mpc_solver": "solver",
                 "mpc_max_offset_k": "max_offset_k", "mpc_model": "model"}
        return bool(m.get("mpc", False)), MpcOptions(**{names[k]: v for k, v in m.items() if k in names})


@dataclass(frozen=True)
class RunOptions:
    """One run's options; ``mpc``: --mpc given, and the MPC's own options in ``mpc_options``."""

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
    mpc_options: MpcOptions = MpcOptions()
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
        m = self.mpc_options
        if (self.mpc or m.online_model or m.replan_dwell) and self.mode != "closed-loop":
            raise PlannerError("--mpc, --online-model and --mpc-replan-dwell need --closed-loop")
        if (m.online_model or m.replan_dwell) and not self.mpc:
            raise PlannerError("--online-model and --mpc-replan-dwell act through the MPC: give --mpc with them")
        m.validate()
