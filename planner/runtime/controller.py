"""The switched heating/cooling controller, the paper's Algorithm 1 (docs/domain.md, "The
switched controller"): :class:`SwitchedController` gives each part a mode, heats with a
feedback-optimisation law around the plan's power and cools by waiting for T_ref; the law's
gain comes from an identified LTI model of the ILT's response to power, :class:`HeatingModel`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from planner.errors import PlannerError
from planner.runtime.run import Decision

HEATING, COOLING, BUFFER = "heating", "cooling", "buffer"
DEFAULT_HEATING_MODEL = Path(__file__).with_name("default_heating_model.json")


@dataclass(frozen=True)
class HeatingModel:
    """An identified LTI model of the ILT's response to power (deviation variables).

    a (n, n), b (n,), c (n,): xi_{k+1} = a xi_k + b u_k, y_k = c xi_k [K per W of power
    deviation]. Only C B (the one-layer gain, K/W) enters the law.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    source: str = ""

    @property
    def cb_k_per_w(self) -> float:
        return float(np.dot(self.c, self.b))

    @property
    def dc_gain_k_per_w(self) -> float | None:
        """Steady-state gain C (I - A)^-1 B [K/W]: the settled ILT change per watt of a held power
        change; None when A has an eigenvalue on or outside the unit circle (no steady state)."""
        a = np.asarray(self.a, float)
        if np.max(np.abs(np.linalg.eigvals(a))) >= 1.0:
            return None
        return float(self.c @ np.linalg.solve(np.eye(a.shape[0]) - a, self.b))

    def to_json_dict(self) -> dict:
        return {"a": np.asarray(self.a).tolist(), "b": np.asarray(self.b).tolist(), "c": np.asarray(self.c).tolist(),
                "cb_k_per_w": self.cb_k_per_w, "units": {"u": "W (deviation from the feed-forward power)",
                                                         "y": "K (ILT deviation)"}}

    @staticmethod
    def from_json_dict(data: dict, source: str) -> "HeatingModel":
        try:
            a = np.atleast_2d(np.asarray(data["a"], dtype=float))
            b = np.atleast_1d(np.asarray(data["b"], dtype=float))
            c = np.atleast_1d(np.asarray(data["c"], dtype=float))
        except (KeyError, TypeError, ValueError):
            raise PlannerError(f"{source}: heating model needs numeric 'a', 'b', 'c'") from None
        n = a.shape[0]
        if a.shape != (n, n) or b.shape != (n,) or c.shape != (n,):
            raise PlannerError(f"{source}: heating model shapes a {a.shape}, b {b.shape}, c {c.shape} do not match")
        model = HeatingModel(a, b, c, source)
        if not model.cb_k_per_w > 0:
            raise PlannerError(f"{source}: heating model has C B = {model.cb_k_per_w:g} K/W; more power must heat (> 0)")
        return model


def load_heating_model(path: Path | None) -> HeatingModel:
    path = Path(path) if path is not None else DEFAULT_HEATING_MODEL
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PlannerError(f"{path}: heating model not found; run `planner identify LOG` first") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise PlannerError(f"{path}: not a readable heating model ({exc.__class__.__name__})") from None
    return HeatingModel.from_json_dict(data.get("model", data), str(path))


@dataclass(frozen=True)
class ControllerParams:
    buffer_layers: int = 100
    window_layers: int = 1  # w: ILT measurements averaged for y_hat
    q: float = 1.0  # weight of the tracking error [1/K^2]
    r: float = 1e-4  # weight of the power deviation [1/W^2]
    step: float = 0.3  # alpha
    heating_only: bool = False
    dwell_warning_factor: float = 2.0  # warn when a layer's dwell exceeds the plan's by this factor (+ 10 s)


@dataclass
class PartState:
    mode: str = BUFFER
    u_w: float = 0.0  # the law's state: correction to the feed-forward power at the last layer [W]
    power_w: float | None = None  # power of the last layer
    history: list = field(default_factory=list)  # last w ILT measurements [K]
    snapshots: int = 0  # N of the last layer


class SwitchedController:
    """Algorithm 1 for the parts of one plate.

    Each part has its own mode. The first ``buffer_layers`` are open loop: with a plan in the
    workspace each of them gets the plan's power and the plan's dwell (the feed-forward alone),
    without one nominal power and no dwell. Then a part starts in HEATING:

    * HEATING: if the previous layer's power was above P_low, the feedback-optimisation law sets
      the power (a projected, preconditioned gradient step on the tracking error of an identified
      LTI model); otherwise the power goes to P_low and the part switches to COOLING.
    * COOLING: power P_low; after the recoat the plate takes a snapshot every cycle until the
      part's ILT is at or below T_ref, then starts the layer. When the previous layer needed at
      most one snapshot (no wait), the part switches back to HEATING.

    The modes never act at once. The law integrates a correction around the feed-forward power
    P_ff[k] (the plan's power; nominal power without a plan), not the power itself::

        u_k = Proj_U[ u_{k-1} - alpha P^-1 ((CB)^T Q (y_hat_k - r) + R u_{k-1}) ],
        P = (CB)^T Q (CB) + R,   y_hat_k = mean of the last w ILT measurements,
        U = [P_low - P_ff[k], P_high - P_ff[k]],   P_k = P_ff[k] + u_k   (Kavas et al. 2023)

    so a step of the plan's power reaches the output the layer it is planned, and the projection
    onto U is the anti-windup: the correction never asks for more than the window gives.
    u_{k-1} is the correction the layer before was built with, whatever its mode: P_{k-1} -
    P_ff[k-1]. After the buffer that is 0 (the plan's power was applied), so control starts at
    the plan; after cooling it is P_low - P_ff[k-1], so heating resumes from P_low plus the
    plan's change since (Algorithm 1 resumes from P_low; without a plan P_ff is flat and this is
    exactly that). The R term pulls the correction back towards the plan.

    Where the plan's power is P_low (the plan asks to cool), the switch stays Algorithm 1's: on
    the applied power, not the plan's. There U = [0, P_high - P_low]: a part measured at or above
    T_ref gets P_low (the law's step is clipped at u = 0) and cools from the next layer on, one
    heating layer at P_low first as without a plan; a part measured below it is heated above the
    plan. A buffer that ends at P_low hands over straight to COOLING (the previous power was
    P_low). Cooling waits for T_ref as always; the plan's dwell is only what it expects (the
    fallback on camera faults and the dwell warning).
    """

    name = "closed-loop"

    def __init__(self, parts: list[str], t_ref_k: dict[str, float], feedforward_w: dict[str, np.ndarray],
                 plan_idt_s: np.ndarray | None, model: HeatingModel, params: ControllerParams,
                 power_min_w: float, power_max_w: float):
        self.parts = parts
        self.t_ref_k = t_ref_k
        self.feedforward = feedforward_w
        self.plan_idt = plan_idt_s  # what cooling expects (the MPC may replan it: --mpc-replan-dwell)
        self.plan_dwell_s = plan_idt_s  # the plan's own dwell (None: no plan), built in the buffer
        self.model = model
        self.params = params
        self.power_min_w, self.power_max_w = power_min_w, power_max_w
        self.part_states = {q: PartState() for q in parts}
        if params.heating_only:
            self.name = "heating-only"

    # -- the law ---------------------------------------------------------------------------

    def feedforward_w(self, part: str, layer: int) -> float:
        """The feed-forward power [W] of a part's layer: the plan's (nominal without a plan)."""
        ff = self.feedforward[part]
        return float(ff[min(layer, len(ff)) - 1])

    def heating_power(self, part: str, layer: int) -> float:
        """The law's power for the layer; its state ``u_w`` is the correction to the feed-forward."""
        st = self.part_states[part]
        cb = self.model.cb_k_per_w
        q, r, alpha = self.params.q, self.params.r, self.params.step
        y_hat = float(np.mean(st.history)) if st.history else self.t_ref_k[part]
        grad = cb * q * (y_hat - self.t_ref_k[part]) + r * st.u_w
        u = st.u_w - alpha * grad / (cb * q * cb + r)
        ff = self.feedforward_w(part, layer)
        u = float(np.clip(u, self.power_min_w - ff, self.power_max_w - ff))  # Proj_U: the anti-windup
        st.u_w = u
        return ff + u

    # -- the policy interface ----------------------------------------------------------------

    def decide(self, layer: int, ilt_k: dict[str, float | None]) -> Decision:
        power, mode = {}, {}
        for part in self.parts:
            st = self.part_states[part]
            if ilt_k.get(part) is not None:
                st.history.append(float(ilt_k[part]))
                del st.history[:-self.params.window_layers]
            if layer <= self.params.buffer_layers:
                st.mode = BUFFER
                power[part] = self.feedforward_w(part, layer)
            else:
                if st.mode == BUFFER:
                    st.mode = HEATING  # u_w = 0: the buffer built the plan's power (observe)
                if st.mode == COOLING and st.snapshots <= 1:
                    # No wait was needed: back to heating, whose law takes this layer on from the
                    # cooling layer's correction (P_low there; the P_low test below is for a
                    # heating layer that ended at P_low).
                    st.mode = HEATING
                    power[part] = self.heating_power(part, layer)
                elif st.mode == HEATING:
                    if st.power_w is not None and st.power_w <= self.power_min_w + 1e-9 and not self.params.heating_only:
                        st.mode = COOLING
                        power[part] = self.power_min_w
                    else:
                        power[part] = self.heating_power(part, layer)
                else:
                    power[part] = self.power_min_w
            mode[part] = st.mode
        cooling = any(m == COOLING for m in mode.values())
        expected = float(self.plan_idt[layer - 1]) if self.plan_idt is not None and layer <= len(self.plan_idt) else 0.0
        plan = self.plan_dwell_s
        dwell = float(plan[layer - 1]) if plan is not None and layer <= len(plan) else 0.0
        record = None
        if plan is not None:
            record = {"feedforward": {p: {"power_w": self.feedforward_w(p, layer),
                                          "correction_w": float(power[p]) - self.feedforward_w(p, layer)}
                                      for p in self.parts},
                      "plan_idt_s": dwell}
        # The buffer is the feed-forward alone: the plan's dwell is held (none without a plan).
        return Decision(power_w=power, mode=mode, wait_for_t_ref=cooling,
                        idt_s=dwell if layer <= self.params.buffer_layers else 0.0, expected_idt_s=expected, record=record)

    def warn_dwell(self, layer: int, idt_s: float) -> str | None:
        """A warning when a layer's dwell is far above what the plan expected."""
        if self.plan_idt is None or layer > len(self.plan_idt):
            return None
        expected = float(self.plan_idt[layer - 1])
        if idt_s > self.params.dwell_warning_factor * expected + 10.0:
            return f"dwell {idt_s:.1f} s is far above the plan's {expected:.1f} s: the model underestimates the heat"
        return None

    def observe(self, layer: int, decision: Decision, snapshots: dict[str, int] | int) -> None:
        for part in self.parts:
            st = self.part_states[part]
            st.power_w = float(decision.power_w[part])
            if decision.mode.get(part) != HEATING:
                # The correction this layer was built with (the law set it in a heating layer):
                # 0 in the buffer, P_low - P_ff in cooling; the next heating layer goes on from it.
                st.u_w = st.power_w - self.feedforward_w(part, layer)
            n = snapshots.get(part, 1) if isinstance(snapshots, dict) else int(snapshots)
            st.snapshots = n if decision.mode.get(part) == COOLING else 0

    def state(self) -> dict:
        return {q: asdict(st) for q, st in self.part_states.items()}

    def restore(self, state: dict) -> None:
        self.part_states = {q: PartState(**state[q]) for q in self.parts}


def switched_policy(opts, cfg, ctx, plan, workspace) -> SwitchedController:
    """The controller for `planner run --closed-loop` / `--heating-only`."""
    n = max(ctx.n_layers.values())
    if plan is not None:
        ff, plan_idt = plan
    else:
        ff = {p: np.full(n, cfg.process.power_nominal_w) for p in ctx.parts}
        plan_idt = None
    c = cfg.controller
    params = ControllerParams(
        buffer_layers=c.buffer_layers if opts.buffer_layers is None else opts.buffer_layers,
        window_layers=c.window_layers, q=c.q_per_k2, r=c.r_per_w2, step=c.step, heating_only=opts.mode == "heating-only",
    )
    heating_model = workspace.path("heating_model.json")
    model = load_heating_model(heating_model if heating_model.exists() else None)
    return SwitchedController(ctx.parts, ctx.t_ref_k, ff, plan_idt, model, params, ctx.power_min_w, ctx.power_max_w)
