"""The switched heating/cooling controller, the paper's Algorithm 1 (docs/domain.md, "The
switched controller"): :class:`SwitchedController` gives each part a mode, heats with its
heating law (a :class:`HeatingLaw`; the paper's feedback-optimisation law around the plan's
power, :class:`FeedbackLaw`, or the MPC's) and cools by waiting for T_ref; the feedback law's
gain comes from an identified LTI model of the ILT's response to power, :class:`HeatingModel`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from planner.errors import PlannerError
from planner.runtime.policy import BUFFER, COOLING, HEATING, Decision, Policy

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


class HeatingLaw:
    """The heating mode's power, a part of :class:`SwitchedController`: the controller switches
    the modes and asks its law for each heating layer's power. :class:`FeedbackLaw` is the
    paper's; the MPC's (:mod:`planner.runtime.mpc`, :mod:`planner.runtime.stackmpc`) plan it
    over a window. A law reads the controller's per-part state and never writes it; the hooks
    other than :meth:`power` do nothing here, for a law without a state of its own."""

    name: str | None = None  # the controller's name with this law; None: the controller's own
    window: str | None = None  # the MPC window's model (Policy.window)
    has_state = False  # whether state() holds anything (the controller's journal state nests it then)

    def power(self, part: str, layer: int, states: dict[str, PartState]) -> tuple[float, float]:
        """The power [W] of a heating layer of ``part``, from the controller's per-part
        ``states`` before it (read, never written), and the correction to the feed-forward [W]
        it makes (the part's next ``u_w``)."""
        raise NotImplementedError

    def expected_idt_s(self, plan_idt_s: np.ndarray | None) -> np.ndarray | None:
        """The dwell [s] per plate layer that cooling expects, from the plan's (None: no plan)."""
        return plan_idt_s

    def begin(self, layer: int, ilt_k: dict[str, float | None]) -> None:
        """Before the controller decides ``layer`` from the ILTs [K] measured before it."""

    def end(self, layer: int, ilt_k: dict[str, float | None], decision: Decision) -> None:
        """After: the law's notes, fallbacks and record added to the controller's ``decision``."""

    def observe(self, layer: int, decision: Decision) -> None:
        """What was built in ``layer`` (the run may have replaced the decision: planner.runtime.blind)."""

    def observe_dwell(self, layer: int, idt_s: float) -> None:
        """The dwell [s] of a layer that waited for T_ref."""

    def observe_curve(self, layer: int, readings: dict[str, tuple[list, list]]) -> None:
        """The camera's readings after the layer's recoat, per part (Policy.observe_curve)."""

    def state(self) -> dict:
        return {}

    def restore(self, state: dict) -> None:
        pass


def feedforward_at(feedforward_w: np.ndarray, layer: int) -> float:
    """A part's feed-forward power [W] of plate layer ``layer`` (1-based; the last repeated)."""
    return float(feedforward_w[min(layer, len(feedforward_w)) - 1])


class FeedbackLaw(HeatingLaw):
    """The paper's feedback-optimisation law (Kavas et al. 2023): a projected, preconditioned
    gradient step on the tracking error of the identified LTI model, integrating a correction
    u around the feed-forward power P_ff[k] (see :class:`SwitchedController`)::

        u_k = Proj_U[ u_{k-1} - alpha P^-1 ((CB)^T Q (y_hat_k - r) + R u_{k-1}) ],
        P = (CB)^T Q (CB) + R,   U = [P_low - P_ff[k], P_high - P_ff[k]],   P_k = P_ff[k] + u_k
    """

    def __init__(self, t_ref_k: dict[str, float], feedforward_w: dict[str, np.ndarray], model: HeatingModel,
                 params: ControllerParams, power_min_w: float, power_max_w: float):
        self.t_ref_k = t_ref_k
        self.feedforward = feedforward_w
        self.model = model
        self.params = params
        self.power_min_w, self.power_max_w = power_min_w, power_max_w

    def power(self, part: str, layer: int, states: dict[str, PartState]) -> tuple[float, float]:
        st = states[part]
        cb = self.model.cb_k_per_w
        q, r, alpha = self.params.q, self.params.r, self.params.step
        y_hat = float(np.mean(st.history)) if st.history else self.t_ref_k[part]
        grad = cb * q * (y_hat - self.t_ref_k[part]) + r * st.u_w
        u = st.u_w - alpha * grad / (cb * q * cb + r)
        ff = feedforward_at(self.feedforward[part], layer)
        u = float(np.clip(u, self.power_min_w - ff, self.power_max_w - ff))  # Proj_U: the anti-windup
        return ff + u, u


class SwitchedController(Policy):
    """Algorithm 1 for the parts of one plate.

    Each part has its own mode. The first ``buffer_layers`` are open loop: with a plan in the
    workspace each of them gets the plan's power and the plan's dwell (the feed-forward alone),
    without one nominal power and no dwell. Then a part starts in HEATING:

    * HEATING: if the previous layer's power was above P_low, the heating law (``law``: the
      paper's :class:`FeedbackLaw` unless given another, the MPC's) sets the power; otherwise
      the power goes to P_low and the part switches to COOLING.
    * COOLING: power P_low; after the recoat the plate takes a snapshot every cycle until the
      part's ILT is at or below T_ref, then starts the layer. When the previous layer needed at
      most one snapshot (no wait), the part switches back to HEATING.

    The modes never act at once. The law integrates a correction u around the feed-forward
    power P_ff[k] (the plan's power; nominal power without a plan), not the power itself
    (:class:`FeedbackLaw`), so a step of the plan's power reaches the output the layer it is
    planned, and the projection onto U is the anti-windup: the correction never asks for more
    than the window gives. u_{k-1} is the correction the layer before was built with, whatever
    its mode: P_{k-1} - P_ff[k-1]. After the buffer that is 0 (the plan's power was applied), so
    control starts at the plan; after cooling it is P_low - P_ff[k-1], so heating resumes from
    P_low plus the plan's change since (Algorithm 1 resumes from P_low; without a plan P_ff is
    flat and this is exactly that). The R term pulls the correction back towards the plan.

    Where the plan's power is P_low (the plan asks to cool), the switch stays Algorithm 1's: on
    the applied power, not the plan's. There U = [0, P_high - P_low]: a part measured at or above
    T_ref gets P_low (the law's step is clipped at u = 0) and cools from the next layer on, one
    heating layer at P_low first as without a plan; a part measured below it is heated above the
    plan. A buffer that ends at P_low hands over straight to COOLING (the previous power was
    P_low). Cooling waits for T_ref as always; the plan's dwell is only what it expects (the
    fallback on camera faults and the dwell warning).
    """

    def __init__(self, parts: list[str], t_ref_k: dict[str, float], feedforward_w: dict[str, np.ndarray],
                 plan_idt_s: np.ndarray | None, model: HeatingModel, params: ControllerParams,
                 power_min_w: float, power_max_w: float, law: HeatingLaw | None = None):
        self.parts = parts
        self.t_ref_k = t_ref_k
        self.feedforward = feedforward_w
        self.plan_dwell_s = plan_idt_s  # the plan's own dwell (None: no plan), built in the buffer
        self.model = model
        self.params = params
        self.power_min_w, self.power_max_w = power_min_w, power_max_w
        self.part_states = {q: PartState() for q in parts}
        self.law = law if law is not None else FeedbackLaw(t_ref_k, feedforward_w, model, params, power_min_w, power_max_w)

    @property
    def name(self) -> str:
        return self.law.name or ("heating-only" if self.params.heating_only else "closed-loop")

    @property
    def window(self) -> str | None:
        return self.law.window

    @property
    def plan_idt(self) -> np.ndarray | None:
        """The dwell [s] per plate layer that cooling expects (the MPC may replan it:
        --mpc-replan-dwell): the fallback on camera faults and what the dwell warning compares."""
        return self.law.expected_idt_s(self.plan_dwell_s)

    def feedforward_w(self, part: str, layer: int) -> float:
        """The feed-forward power [W] of a part's layer: the plan's (nominal without a plan)."""
        return feedforward_at(self.feedforward[part], layer)

    def heating_power(self, part: str, layer: int) -> float:
        """The law's power [W] for a heating layer; the correction it makes is the part's ``u_w``."""
        power, self.part_states[part].u_w = self.law.power(part, layer, self.part_states)
        return power

    # -- the policy interface ----------------------------------------------------------------

    def decide(self, layer: int, ilt_k: dict[str, float | None]) -> Decision:
        self.law.begin(layer, ilt_k)
        power, mode = {}, {}
        for part in self.parts:
            st = self.part_states[part]
            if ilt_k.get(part) is not None:
                st.history.append(float(ilt_k[part]))
                del st.history[:-self.params.window_layers]
            power[part] = self._mode_and_power(part, layer, st)
            mode[part] = st.mode
        decision = self._decision(layer, power, mode)
        self.law.end(layer, ilt_k, decision)
        return decision

    def _mode_and_power(self, part: str, layer: int, st: PartState) -> float:
        """Algorithm 1's switch for one part: its mode (set in ``st``) and power [W] for the layer."""
        if layer <= self.params.buffer_layers:
            st.mode = BUFFER
            return self.feedforward_w(part, layer)
        if st.mode == BUFFER:
            st.mode = HEATING  # u_w = 0: the buffer built the plan's power (observe)
        if st.mode == COOLING and st.snapshots <= 1:
            # No wait was needed: back to heating, whose law takes this layer on from the
            # cooling layer's correction (P_low there; the P_low test below is for a
            # heating layer that ended at P_low).
            st.mode = HEATING
            return self.heating_power(part, layer)
        if st.mode == HEATING:
            if st.power_w is not None and st.power_w <= self.power_min_w + 1e-9 and not self.params.heating_only:
                st.mode = COOLING
                return self.power_min_w
            return self.heating_power(part, layer)
        return self.power_min_w

    def _decision(self, layer: int, power: dict[str, float], mode: dict[str, str]) -> Decision:
        cooling = any(m == COOLING for m in mode.values())
        expected_idt = self.plan_idt
        expected = float(expected_idt[layer - 1]) if expected_idt is not None and layer <= len(expected_idt) else 0.0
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
        self.law.observe_dwell(layer, idt_s)
        expected_idt = self.plan_idt
        if expected_idt is None or layer > len(expected_idt):
            return None
        expected = float(expected_idt[layer - 1])
        if idt_s > self.params.dwell_warning_factor * expected + 10.0:
            return f"dwell {idt_s:.1f} s is far above the plan's {expected:.1f} s: the model underestimates the heat"
        return None

    def observe_curve(self, layer: int, readings: dict[str, tuple[list, list]]) -> None:
        self.law.observe_curve(layer, readings)

    def observe(self, layer: int, decision: Decision, snapshots: dict[str, int] | int) -> None:
        self.law.observe(layer, decision)
        for part in self.parts:
            st = self.part_states[part]
            st.power_w = float(decision.power_w[part])
            if decision.mode.get(part) != HEATING:
                # The correction this layer was built with (the law set it in a heating layer):
                # 0 in the buffer, P_low - P_ff in cooling; the next heating layer goes on from it.
                st.u_w = st.power_w - self.feedforward_w(part, layer)
            n = snapshots.get(part, 1) if isinstance(snapshots, dict) else int(snapshots)
            st.snapshots = n if decision.mode.get(part) == COOLING else 0

    def plan(self) -> tuple[dict[str, np.ndarray], np.ndarray] | None:
        return None if self.plan_dwell_s is None else (self.feedforward, self.plan_dwell_s)

    def state(self) -> dict:
        """{part: its state}; with a law that has a state of its own, {"parts": that, **the law's}."""
        parts = {q: asdict(st) for q, st in self.part_states.items()}
        return {"parts": parts, **self.law.state()} if self.law.has_state else parts

    def restore(self, state: dict) -> None:
        parts = state["parts"] if self.law.has_state else state
        self.part_states = {q: PartState(**parts[q]) for q in self.parts}
        if self.law.has_state:
            self.law.restore(state)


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
