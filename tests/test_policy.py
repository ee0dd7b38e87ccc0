"""The policy interface (planner.runtime.policy) and the switched controller's heating law as a
part (issue 16 item 5): the base classes' optional hooks do nothing, FeedbackLaw is the paper's
law, and the controller asks whichever law it holds."""

import json

import numpy as np
import pytest

from planner.runtime.controller import (ControllerParams, FeedbackLaw, HeatingLaw, HeatingModel, PartState,
                                        SwitchedController)
from planner.runtime.policies import Schedule
from planner.runtime.policy import BUFFER, COOLING, HEATING, Decision, Policy

MODEL = HeatingModel(np.array([[0.6]]), np.array([0.5]), np.array([1.0]))  # C B = 0.5 K/W


class Hold(Policy):
    name = "hold"

    def decide(self, layer, ilt_k):
        return Decision(power_w={"p": 150.0}, mode={"p": self.name})


def test_the_policy_bases_optional_hooks_do_nothing():
    p = Hold()
    d = p.decide(1, {"p": 900.0})
    assert p.observe(1, d, {"p": 1}) is None
    assert p.observe_curve(1, {"p": ([0.0, 0.8], [910.0, 905.0])}) is None
    assert p.warn_dwell(1, 30.0) is None
    assert p.scheduled_power_w() is None and p.plan() is None and p.window is None
    assert p.state() == {}
    assert p.restore({}) is None
    with pytest.raises(NotImplementedError):
        Policy().decide(1, {})


def test_a_schedule_names_its_powers_and_a_controller_its_plan():
    power, idt = {"p": np.array([150.0, 160.0])}, np.array([0.0, 4.0])
    s = Schedule("open-loop", ["p"], power, idt)
    assert s.scheduled_power_w() is power and s.plan() is None and s.state() == {}
    c = SwitchedController(["p"], {"p": 900.0}, power, idt, MODEL, ControllerParams(buffer_layers=0), 140.0, 200.0)
    assert c.scheduled_power_w() is None and c.plan() == (power, idt)
    assert SwitchedController(["p"], {"p": 900.0}, power, None, MODEL, ControllerParams(), 140.0, 200.0).plan() is None


def test_the_heating_law_bases_hooks_do_nothing():
    law = HeatingLaw()
    d = Decision(power_w={"p": 150.0}, mode={"p": HEATING})
    plan = np.array([1.0, 2.0])
    assert law.expected_idt_s(plan) is plan and law.expected_idt_s(None) is None
    for hook in (law.begin(1, {"p": 900.0}), law.end(1, {"p": 900.0}, d), law.observe(1, d), law.observe_dwell(1, 3.0),
                 law.observe_curve(1, {}), law.restore({})):
        assert hook is None
    assert law.state() == {} and not law.has_state and law.name is None and law.window is None
    assert d == Decision(power_w={"p": 150.0}, mode={"p": HEATING})  # end() left the decision as it was


def paper_law(cb, q, r, alpha, y_hat, t_ref, u_prev, ff, p_low, p_high):
    """Kavas et al. (2023), written out in matrix form: u_k = Proj_U[u_{k-1} - alpha P^-1 ((CB)^T
    Q (y_hat - r) + R u_{k-1})], P = (CB)^T Q (CB) + R, U = [P_low - P_ff, P_high - P_ff]."""
    CB, Q, R = np.array([[cb]]), np.array([[q]]), np.array([[r]])
    P = CB.T @ Q @ CB + R
    grad = CB.T @ Q @ np.array([y_hat - t_ref]) + R @ np.array([u_prev])
    u = np.array([u_prev]) - alpha * np.linalg.solve(P, grad)
    return float(np.clip(u[0], p_low - ff, p_high - ff))


@pytest.mark.parametrize("history, u_prev, power_w", [
    ([890.0, 894.0], 4.0, 157.0),  # y_hat 892: grad 0.5 (-8) + 0.25 4 = -3, P = 0.5: u = 4 + 0.5 3 / 0.5 = 7
    ([700.0], 4.0, 200.0),  # 200 K cold: clipped at P_high (u = 50)
    ([1000.0], 4.0, 140.0),  # 100 K hot: clipped at P_low (u = -10)
    ([], 4.0, 153.0),  # nothing measured: y_hat = T_ref, only R pulls u back towards the plan
])
def test_the_feedback_law_is_the_papers(history, u_prev, power_w):
    params = ControllerParams(window_layers=2, q=1.0, r=0.25, step=0.5)
    ff = np.full(10, 150.0)
    law = FeedbackLaw({"p": 900.0}, {"p": ff}, MODEL, params, 140.0, 200.0)
    st = PartState(mode=HEATING, u_w=u_prev, power_w=150.0, history=list(history))
    before = json.dumps(st.__dict__)
    power, u = law.power("p", 5, {"p": st})
    y_hat = float(np.mean(history)) if history else 900.0
    assert u == pytest.approx(paper_law(0.5, 1.0, 0.25, 0.5, y_hat, 900.0, u_prev, 150.0, 140.0, 200.0), abs=1e-12)
    assert power == pytest.approx(power_w, abs=1e-12) and power == 150.0 + u
    assert json.dumps(st.__dict__) == before  # the law reads the controller's state, never writes it


class Fixed(HeatingLaw):
    """A heating law at a fixed power, counting what it was asked."""

    name = "fixed"

    def __init__(self, power_w):
        self.power_w, self.asked = power_w, []

    def power(self, part, layer, states):
        self.asked.append((part, layer))
        return self.power_w, self.power_w - 150.0


def test_the_switched_controller_asks_its_law_in_heating_layers_only():
    law = Fixed(170.0)
    c = SwitchedController(["p"], {"p": 900.0}, {"p": np.full(10, 150.0)}, None, MODEL,
                           ControllerParams(buffer_layers=1), 140.0, 200.0, law=law)
    assert c.name == "fixed" and c.law is law
    d = c.decide(1, {"p": 900.0})
    assert d.mode["p"] == BUFFER and d.power_w["p"] == 150.0 and law.asked == []
    c.observe(1, d, {"p": 1})
    d = c.decide(2, {"p": 890.0})
    assert d.mode["p"] == HEATING and d.power_w["p"] == 170.0 and law.asked == [("p", 2)]
    assert c.part_states["p"].u_w == 20.0  # the controller keeps the correction the law made
    c.law = Fixed(140.0)  # P_low: Algorithm 1 switches to cooling, the law is not asked then
    c.observe(2, d, {"p": 1})
    c.observe(3, c.decide(3, {"p": 905.0}), {"p": 1})
    d = c.decide(4, {"p": 905.0})
    assert d.mode["p"] == COOLING and d.wait_for_t_ref and c.law.asked == [("p", 3)]


def test_the_controllers_state_is_the_parts_with_the_feedback_law():
    # the journal's policy state as it was before the law was a part: {part: its state}
    c = SwitchedController(["a", "b"], {"a": 900.0, "b": 900.0}, {"a": np.full(5, 150.0), "b": np.full(5, 150.0)},
                           None, MODEL, ControllerParams(buffer_layers=0), 140.0, 200.0)
    c.observe(1, c.decide(1, {"a": 880.0, "b": 910.0}), {"a": 1, "b": 1})
    state = json.loads(json.dumps(c.state()))
    assert set(state) == {"a", "b"} and set(state["a"]) == {"mode", "u_w", "power_w", "history", "snapshots"}
