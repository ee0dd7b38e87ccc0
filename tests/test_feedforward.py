"""The plan as the closed loop's feed-forward (issue 14, item 5): the buffer builds the plan's
power and dwell, the heating law corrects around the plan's power (the correction is what it
integrates), and without a plan the closed loop journals what it did before (main's code)."""

import json

import numpy as np
import pytest

from planner.artefacts.plan import Plan
from planner.config import Config
from planner.runtime import controller as ctl
from planner.runtime.controller import (BUFFER, COOLING, HEATING, ControllerParams, HeatingModel, SwitchedController,
                                        load_heating_model)
from planner.artefacts.layers import LayerTable
from planner.runtime.journal import Journal
from planner.runtime.options import MpcOptions
from planner.runtime.policy import Decision
from planner.runtime.stage import RunOptions, resume_run, start_run
from planner.slicing.stage import PartSpec, run_slice
from planner.workspace import Workspace

MODEL = HeatingModel(np.array([[0.6]]), np.array([0.5]), np.array([1.0]))  # C B = 0.5 K/W
T_REF = 900.0


def controller(ff, plan_idt=None, buffer_layers=2, **kw):
    """r = 0, alpha = 1: the law's step inverts the one-layer gain (2 W per K of error)."""
    params = ControllerParams(buffer_layers=buffer_layers, window_layers=1, r=0.0, step=1.0, **kw)
    ff = np.asarray(ff, float)
    return SwitchedController(["p"], {"p": T_REF}, {"p": ff}, plan_idt, MODEL, params, 140.0, 200.0)


def step(c, layer, ilt, snapshots=1):
    d = c.decide(layer, {"p": ilt})
    c.observe(layer, d, snapshots)
    return d


def plan_levels(n, *levels):
    """A power per layer from (first layer, power) steps, 1-based."""
    out = np.empty(n)
    for first, power in levels:
        out[first - 1:] = power
    return out


# -- the law around the plan ---------------------------------------------------------------

def test_control_starts_at_the_plans_power_not_at_the_buffers():
    # The buffer builds 150 W, the plan asks 170 W from layer 3 on; at T_ref the law has nothing
    # to correct. (Main's law went on from the buffer's power: 150 W, the plan's level lost.)
    c = controller(plan_levels(20, (1, 150.0), (3, 170.0)))
    assert step(c, 1, None).power_w["p"] == 150.0
    assert step(c, 2, 880.0).power_w["p"] == 150.0
    d = step(c, 3, T_REF)
    assert d.mode["p"] == HEATING and d.power_w["p"] == pytest.approx(170.0)
    d = step(c, 4, 895.0)  # 5 K cold: +10 W on the plan
    assert d.power_w["p"] == pytest.approx(180.0)


def test_a_step_of_the_plan_reaches_the_output_with_the_correction_kept():
    c = controller(plan_levels(20, (1, 150.0), (6, 185.0), (9, 160.0)))
    step(c, 1, None), step(c, 2, 890.0)
    assert step(c, 3, 895.0).power_w["p"] == pytest.approx(160.0)  # correction +10 W
    assert step(c, 4, T_REF).power_w["p"] == pytest.approx(160.0)
    assert step(c, 5, T_REF).power_w["p"] == pytest.approx(160.0)
    assert step(c, 6, T_REF).power_w["p"] == pytest.approx(195.0)  # the plan's +35 W, correction kept
    assert step(c, 7, T_REF).power_w["p"] == pytest.approx(195.0)


def test_the_correction_is_clipped_to_the_window_anti_windup():
    c = controller(plan_levels(20, (1, 150.0), (3, 190.0), (6, 150.0)))
    step(c, 1, None), step(c, 2, 800.0)
    for k in (3, 4, 5):  # 100 K cold, layer after layer: clipped at P_high
        assert step(c, k, 800.0).power_w["p"] == 200.0
    assert c.part_states["p"].u_w == pytest.approx(10.0)  # P_high - P_plan, not 3 x 200 W of windup
    # The plan drops to 150 W; at T_ref the output follows it with the +10 W correction.
    assert step(c, 6, T_REF).power_w["p"] == pytest.approx(160.0)


def test_plan_at_p_low_hot_part_cools_after_one_heating_layer_at_p_low():
    # Algorithm 1's switch is on the applied power: the plan's P_low alone does not switch, the
    # law does (its correction cannot go below 0 there).
    c = controller(plan_levels(20, (1, 150.0), (3, 140.0)))
    step(c, 1, None), step(c, 2, 900.0)
    d = step(c, 3, 910.0)
    assert d.mode["p"] == HEATING and d.power_w["p"] == 140.0 and not d.wait_for_t_ref
    d = step(c, 4, 905.0, snapshots=4)
    assert d.mode["p"] == COOLING and d.power_w["p"] == 140.0 and d.wait_for_t_ref


def test_plan_at_p_low_cold_part_is_heated_above_it():
    c = controller(plan_levels(20, (1, 150.0), (3, 140.0)))
    step(c, 1, None), step(c, 2, 900.0)
    d = step(c, 3, 890.0)
    assert d.mode["p"] == HEATING and d.power_w["p"] == pytest.approx(160.0)
    d = step(c, 4, 895.0)
    assert d.mode["p"] == HEATING and d.power_w["p"] == pytest.approx(170.0)


def test_a_buffer_that_ends_at_p_low_hands_over_to_cooling():
    c = controller(plan_levels(20, (1, 140.0)), plan_idt=np.full(20, 5.0))
    step(c, 1, None), step(c, 2, 910.0)
    d = step(c, 3, 910.0, snapshots=3)
    assert d.mode["p"] == COOLING and d.power_w["p"] == 140.0 and d.wait_for_t_ref and d.idt_s == 0.0


def test_heating_resumes_from_the_cooling_layers_correction():
    # Cooling through layers where the plan asked P_low; heating resumes where the plan asks
    # 180 W: from the plan's power (correction 0), not from P_low as main's law did.
    c = controller(plan_levels(20, (1, 150.0), (3, 140.0), (7, 180.0)))
    step(c, 1, None), step(c, 2, 900.0)
    step(c, 3, 910.0)  # P_low, heating
    assert step(c, 4, 910.0, snapshots=5).mode["p"] == COOLING
    assert step(c, 5, 905.0, snapshots=3).mode["p"] == COOLING
    assert step(c, 6, 901.0, snapshots=1).mode["p"] == COOLING  # no wait needed
    d = step(c, 7, 898.0)
    assert d.mode["p"] == HEATING and d.power_w["p"] == pytest.approx(184.0)


def test_cooling_where_the_plan_heats_resumes_from_p_low_plus_the_plans_change():
    # The part runs hotter than the plan thought: it cooled at P_low where the plan said 160 W
    # (correction -20 W); heating resumes from P_low plus the plan's change since (+10 W).
    c = controller(plan_levels(20, (1, 160.0), (7, 170.0)))
    step(c, 1, None), step(c, 2, 950.0)
    step(c, 3, 950.0)  # far too hot: P_low
    assert step(c, 4, 940.0, snapshots=6).mode["p"] == COOLING
    assert step(c, 5, 905.0, snapshots=1).mode["p"] == COOLING
    d = step(c, 6, 898.0)  # 2 K cold: +4 W on the correction of -20 W
    assert d.mode["p"] == HEATING and d.power_w["p"] == pytest.approx(144.0)
    assert step(c, 7, T_REF).power_w["p"] == pytest.approx(154.0)


def test_without_a_plan_heating_resumes_from_p_low():
    c = controller(np.full(20, 150.0))  # no plan: the nominal power is the feed-forward
    step(c, 1, None), step(c, 2, 950.0)
    step(c, 3, 950.0)
    assert step(c, 4, 940.0, snapshots=6).mode["p"] == COOLING
    assert step(c, 5, 905.0, snapshots=1).mode["p"] == COOLING
    d = step(c, 6, 895.0)
    assert d.mode["p"] == HEATING and d.power_w["p"] == pytest.approx(150.0)  # P_low + 2 W/K x 5 K


def test_the_buffer_builds_the_plans_power_and_dwell():
    ff = plan_levels(10, (1, 170.0), (3, 150.0))
    idt = np.array([0.0, 4.5, 7.25, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    c = controller(ff, plan_idt=idt, buffer_layers=3)
    for k, (p, t) in enumerate(zip(ff[:3], idt[:3]), start=1):
        d = step(c, k, 900.0)
        assert d.mode["p"] == BUFFER and d.power_w["p"] == p and d.idt_s == t and not d.wait_for_t_ref
        assert d.record["feedforward"]["p"] == {"power_w": p, "correction_w": 0.0} and d.record["plan_idt_s"] == t
    d = step(c, 4, T_REF)  # control: the plan's dwell is only what cooling expects
    assert d.mode["p"] == HEATING and d.idt_s == 0.0 and d.expected_idt_s == 2.0
    assert d.record["feedforward"]["p"]["correction_w"] == pytest.approx(d.power_w["p"] - 150.0)


def test_without_a_plan_the_buffer_is_nominal_power_without_dwell():
    c = controller(np.full(10, 150.0), buffer_layers=3)
    for k in (1, 2, 3):
        d = step(c, k, 990.0)
        assert d.mode["p"] == BUFFER and d.power_w["p"] == 150.0 and d.idt_s == 0.0 and d.record is None


def test_state_round_trip_with_a_plan():
    ff, idt = plan_levels(30, (1, 150.0), (4, 140.0), (12, 175.0)), np.full(30, 3.0)
    c = controller(ff, plan_idt=idt)
    ilts = [None, 900, 915, 912, 908, 903, 899, 897, 896, 899, 901, 890]
    for k, y in enumerate(ilts, start=1):
        step(c, k, y, snapshots=3 if y and y > 905 else 1)
    d = controller(ff, plan_idt=idt)
    d.restore(json.loads(json.dumps(c.state())))
    for k, y in ((13, 893.0), (14, 899.0), (15, 930.0), (16, 920.0)):
        a, b = step(c, k, y, snapshots=4), step(d, k, y, snapshots=4)
        assert (a.power_w, a.mode, a.record) == (b.power_w, b.mode, b.record)


# -- main's controller, for the no-plan regression -------------------------------------------

class MainController(SwitchedController):
    """The switched controller as main had it (f1b9a37), before the feed-forward acted: its law
    went on from the last power at the switches (buffer -> heating, cooling -> heating)."""

    def decide(self, layer, ilt_k):
        self.law.begin(layer, ilt_k)
        power, mode = {}, {}
        for part in self.parts:
            st = self.part_states[part]
            if ilt_k.get(part) is not None:
                st.history.append(float(ilt_k[part]))
                del st.history[:-self.params.window_layers]
            ff = float(self.feedforward[part][min(layer, len(self.feedforward[part])) - 1])
            if layer <= self.params.buffer_layers:
                st.mode = BUFFER
                power[part] = ff
            else:
                if st.mode == BUFFER:
                    st.mode = HEATING
                    st.u_w = (st.power_w - ff) if st.power_w is not None else 0.0
                if st.mode == COOLING and st.snapshots <= 1:
                    st.mode = HEATING
                    st.u_w = self.power_min_w - ff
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
        decision = Decision(power_w=power, mode=mode, wait_for_t_ref=cooling, expected_idt_s=expected)
        self.law.end(layer, ilt_k, decision)
        return decision

    def observe(self, layer, decision, snapshots):
        self.law.observe(layer, decision)
        for part in self.parts:
            st = self.part_states[part]
            st.power_w = float(decision.power_w[part])
            n = snapshots.get(part, 1) if isinstance(snapshots, dict) else int(snapshots)
            st.snapshots = n if decision.mode.get(part) == COOLING else 0


@pytest.fixture(scope="module")
def pyramid_ws(tmp_path_factory, examples_dir):
    ws = Workspace(tmp_path_factory.mktemp("ffpyr"))
    run_slice([PartSpec(examples_dir / "inverted_pyramid.stl")], ws, Config(), "defaults")
    return ws


@pytest.fixture(scope="module")
def plate_ws(tmp_path_factory, examples_dir):
    ws = Workspace(tmp_path_factory.mktemp("ffplate"))
    pyr = examples_dir / "inverted_pyramid.stl"
    run_slice([PartSpec(pyr, offset_mm=(-20.0, 0.0), part_id="a"), PartSpec(pyr, offset_mm=(20.0, 0.0), part_id="b")],
              ws, Config(), "defaults")
    return ws


def _dump(ws, run_id):
    with Journal(ws.root / "runs" / run_id / "journal.sqlite") as j:
        out = j.dump()
        out["policy_layers"] = j.policy_layers()
        for rec in out["policy_layers"].values():  # wall-clock times of the MPC's solves differ run to run
            for key in ("solve_ms", "total_ms"):
                rec.get("mpc", {}).pop(key, None)
        out["state"] = j.last_state()[2]
        out["metrics"] = j.meta()["metrics"]
    return out


@pytest.mark.parametrize("case", [
    dict(ws="pyramid", mode="closed-loop", t_ref_k={"": 893.15}),
    dict(ws="pyramid", mode="heating-only", t_ref_k={"": 893.15}, max_layers=160),
    dict(ws="plate", mode="closed-loop", t_ref_k={"a": 893.15, "b": 873.15}, buffer_layers=30, max_layers=200),
    # a budget no loaded machine misses: a solve that ran late in one build and not the other
    # would fall back to the feedback law there, and the journals would differ for the clock's sake
    dict(ws="pyramid", mode="closed-loop", t_ref_k={"": 893.15}, mpc=True, max_layers=200,
         mpc_options=MpcOptions(replan_dwell=True, model="lumped", budget_s=600.0)),
], ids=["pyramid-closed-loop", "pyramid-heating-only", "plate-buffer-30", "pyramid-mpc-replan-dwell"])
def test_without_a_plan_the_closed_loop_journals_what_mains_did(case, pyramid_ws, plate_ws, monkeypatch):
    ws = pyramid_ws if case.pop("ws") == "pyramid" else plate_ws
    assert not ws.path("plan.csv").exists()
    name = "-".join([case["mode"], str(case.get("buffer_layers")), str(case.get("max_layers")), str(case.get("mpc"))])
    start_run(ws, Config(), "defaults", RunOptions(run_id=f"{name}-now", **case))
    monkeypatch.setattr(ctl, "SwitchedController", MainController)  # with --mpc, the MPC's law is its part
    start_run(ws, Config(), "defaults", RunOptions(run_id=f"{name}-main", **case))
    now, main = _dump(ws, f"{name}-now"), _dump(ws, f"{name}-main")
    if not case.get("mpc"):
        assert now["policy_layers"] == {}
    for key in ("layers", "part_layers", "snapshots", "events", "metrics", "state", "policy_layers"):
        assert now[key] == main[key], key
    modes = {row[7] for row in now["part_layers"]}
    assert {"buffer", "heating"} <= modes and (case["mode"] == "heating-only" or "cooling" in modes)


# -- end to end with a plan -------------------------------------------------------------------

def write_plan(ws, power_w, idt_s):
    """plan.csv for the workspace's one part: power and dwell per layer (the rest unused here)."""
    table = LayerTable.from_csv(ws.path("layers.csv"))
    (part,) = table.parts
    n = len(table.of_part(part))
    zeros = np.zeros(n)
    plan = Plan(np.array([part] * n, dtype=object), np.arange(1, n + 1), np.asarray(power_w, float),
                np.asarray(idt_s, float), zeros, zeros, zeros, zeros, zeros)
    ws.path("plan.csv").write_text(plan.to_csv_text(), encoding="utf-8")
    return n


def test_the_plan_drives_the_buffer_and_its_level_reaches_the_output(pyramid_ws):
    """Two plans alike in the buffer (150 W, a dwell in its last 40 layers), 160 W against 175 W
    after it: the buffer builds the plan, and the first controlled layer's power is each plan's
    plus the same law step from a zero correction (main's law gave both the buffer's 150 W + the
    step: with plan, without it or with another plan, the same powers)."""
    ws, n = pyramid_ws, 333
    idt = np.where((np.arange(1, n + 1) > 60) & (np.arange(1, n + 1) <= 100), 3.0, 0.0)
    model = load_heating_model(None)
    c = Config().controller
    first = {}
    try:
        # T_ref 1 K above the ILT the buffer hands over with, so that neither plan's first
        # controlled power is clipped (the buffer's dwell cools the part by some 70 K)
        write_plan(ws, plan_levels(n, (1, 150.0)), idt)
        start_run(ws, Config(), "defaults", RunOptions("closed-loop", buffer_layers=100, run_id="probe", max_layers=101))
        with Journal(ws.root / "runs" / "probe" / "journal.sqlite") as j:
            t_ref = float(j.part_layers("inverted_pyramid")["ilt_k"][100]) + 1.0
        for level in (160.0, 175.0):
            write_plan(ws, plan_levels(n, (1, 150.0), (101, level)), idt)
            rid = f"plan-{level:.0f}"
            s = start_run(ws, Config(), "defaults", RunOptions("closed-loop", t_ref_k={"": t_ref}, buffer_layers=100,
                                                               run_id=rid, max_layers=104))
            assert s["last_layer"] == 104
            with Journal(ws.root / "runs" / rid / "journal.sqlite") as j:
                pl, layers, rec = j.part_layers("inverted_pyramid"), j.layers(), j.policy_layers()
            buf = slice(0, 100)
            assert np.all(pl["mode"][buf] == "buffer") and np.all(pl["power_w"][buf] == 150.0)
            # the plan's dwell is held after the recoat (the ILT is read at its end)
            assert layers["idt_s"][buf] == pytest.approx(idt[buf], abs=1e-6)
            assert all(rec[k]["feedforward"]["inverted_pyramid"]["power_w"] == (150.0 if k <= 100 else level)
                       for k in range(1, 105))
            # layer 101: the law from correction 0, with the shipped model (alpha, Q, R of the config)
            err = pl["ilt_k"][100] - t_ref
            cb = model.cb_k_per_w
            u = -c.step * cb * c.q_per_k2 * err / (cb * c.q_per_k2 * cb + c.r_per_w2)
            assert pl["mode"][100] == "heating"
            assert pl["power_w"][100] == pytest.approx(float(np.clip(level + u, 140.0, 200.0)), abs=1e-9)
            assert rec[101]["feedforward"]["inverted_pyramid"]["correction_w"] == pytest.approx(u, abs=1e-9)
            first[level] = pl["power_w"][100]
    finally:
        ws.path("plan.csv").unlink()
    assert first[175.0] - first[160.0] == pytest.approx(15.0, abs=1e-6)  # not clipped (u = +0.7 W)


def test_a_run_with_a_plan_stopped_and_resumed_is_the_uninterrupted_run(pyramid_ws):
    """The controller state the journal restores holds the correction: a run with a plan (power
    steps, buffer dwell, P_low with dwell after the buffer) stopped in the buffer, at the
    handover and in control resumes to the uninterrupted journal."""
    ws, n = pyramid_ws, 333
    k = np.arange(1, n + 1)
    power = np.select([k <= 60, k <= 100, k <= 180], [170.0, 150.0, 140.0], 165.0)
    idt = np.select([k <= 60, k <= 100, k <= 180], [0.0, 2.0, 6.0], 1.0)
    write_plan(ws, power, idt)
    try:
        opts = dict(t_ref_k={"": 893.15}, buffer_layers=100)
        start_run(ws, Config(), "defaults", RunOptions("closed-loop", run_id="whole", **opts))
        start_run(ws, Config(), "defaults", RunOptions("closed-loop", run_id="cut", max_layers=80, **opts))
        for stop in (101, 140, None):
            resume_run(ws, Config(), "cut", max_layers=stop)
    finally:
        ws.path("plan.csv").unlink()
    whole, cut = _dump(ws, "whole"), _dump(ws, "cut")
    for key in ("layers", "part_layers", "snapshots", "events", "policy_layers"):
        assert cut[key] == whole[key], key
    assert len(cut["layers"]) == n


def test_resume_refuses_a_plan_that_changed_since_the_run_started(pyramid_ws):
    from planner.errors import PlannerError

    ws, n = pyramid_ws, 333
    write_plan(ws, np.full(n, 150.0), np.zeros(n))
    try:
        start_run(ws, Config(), "defaults", RunOptions("closed-loop", run_id="replanned", max_layers=3))
        write_plan(ws, np.full(n, 160.0), np.zeros(n))
        with pytest.raises(PlannerError, match=r"plan.csv: changed since run replanned started .*restore it to resume the run"):
            resume_run(ws, Config(), "replanned")
    finally:
        ws.path("plan.csv").unlink()
    with pytest.raises(PlannerError, match=r"plan.csv: is gone since run replanned started"):
        resume_run(ws, Config(), "replanned")
    start_run(ws, Config(), "defaults", RunOptions("closed-loop", run_id="unplanned", max_layers=3))
    write_plan(ws, np.full(n, 150.0), np.zeros(n))
    try:
        with pytest.raises(PlannerError, match=r"plan.csv: was not in the workspace when run unplanned started"):
            resume_run(ws, Config(), "unplanned")
    finally:
        ws.path("plan.csv").unlink()
