"""The run loop's pieces (planner.runtime.run: expose, cooling dwell, fixed dwell, record), each
driven by a scripted machine whose clock and temperatures are written out here, and a scripted
camera that reads them; the expected waits, pauses and records are counted by hand from the
script, not taken from the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.errors import PlannerError
from planner.runtime import camera as cam
from planner.runtime import run as rl
from planner.runtime.blind import CameraLoss
from planner.runtime.journal import LayerRecord
from planner.runtime.machines.base import Capabilities, LayerDone, LayerInterrupted, Snapshot
from planner.runtime.policy import COOLING, HEATING, MIXED, Decision, Policy

CYCLE_S = 0.8
EXPOSE_S, RECOAT_S, PAUSE_S = 12.0, 8.0, 2.0
T_REF = {"a": 900.0, "b": 880.0}


class ScriptedMachine:
    """A clock and, per part, a temperature that starts at ``start_k`` after the recoat and then
    falls by ``rate_k_per_s`` while the machine holds; ``fail_hold_after`` holds succeed, the next
    is cut by a stop request; ``interrupt_exposure`` raises in run_layer."""

    def __init__(self, start_k: dict, rate_k_per_s: dict, fail_hold_after: int | None = None,
                 interrupt_exposure: bool = False):
        self.start_k, self.rate = dict(start_k), dict(rate_k_per_s)
        self.t = 0.0
        self.t_recoated = 0.0
        self.powers = None
        self.holds: list[float] = []
        self.fail_hold_after = fail_hold_after
        self.interrupt_exposure = interrupt_exposure

    def capabilities(self):
        return Capabilities(tuple(self.start_k), 140.0, 200.0)

    def set_power(self, power_w):
        pause = PAUSE_S if self.powers is not None and power_w != self.powers else 0.0
        self.powers = dict(power_w)
        self.t += pause
        return pause

    def run_layer(self, interrupt=None):
        if self.interrupt_exposure:
            raise LayerInterrupted()
        t0 = self.t
        self.t += EXPOSE_S + RECOAT_S
        self.t_recoated = self.t
        return LayerDone(1, t0, t0 + EXPOSE_S, self.t)

    def hold(self, seconds, interrupt=None):
        if self.fail_hold_after is not None and len(self.holds) >= self.fail_hold_after:
            return False
        self.holds.append(seconds)
        self.t += seconds
        return True

    def snapshot(self):
        return Snapshot(None, self.t, 0)

    def now_s(self):
        return self.t

    def temperature(self, part: str, t_s: float) -> float:
        return self.start_k[part] - self.rate[part] * (t_s - self.t_recoated)


class ScriptedReader:
    """The camera: each part's temperature at the frame's time, or a fault where ``blind`` says."""

    def __init__(self, ctx: rl.RunContext, machine: ScriptedMachine, blind=lambda part, t: False):
        self.ctx, self.machine, self.blind = ctx, machine, blind

    def rois(self, layer):
        return (), {}

    def read(self, snap, layer, request_s):
        return {p: (cam.Reading(p, None, 0, 100, fault=cam.FAULTS[0], reason="scripted fault")
                    if self.blind(p, snap.time_s) else cam.Reading(p, self.machine.temperature(p, snap.time_s), 100, 100))
                for p in self.ctx.parts}


class Observing(Policy):
    name = "scripted"

    def __init__(self, decision: Decision):
        self.decision = decision
        self.observed = None

    def decide(self, layer, ilt_k):
        return self.decision

    def observe(self, layer, decision, snapshots):
        self.observed = (layer, snapshots)


def context(max_idt_s=60.0) -> rl.RunContext:
    parts = ["a", "b"]
    return rl.RunContext(parts, {p: 3 for p in parts}, {"a": np.array([5.0, 5.0, 5.0]), "b": np.array([3.0, 3.0, 3.0])},
                         {"a": np.zeros(3), "b": np.array([0.0, 40.0, 0.0])}, T_REF, CYCLE_S, max_idt_s, 140.0, 200.0,
                         {p: [[]] * 3 for p in parts})


def dwell_after_recoat(machine, reader, ctx, k, rec) -> rl._Dwell:
    pre, seq = rl._snap_and_read(machine, reader, k, rec, 0, CYCLE_S)
    return rl._Dwell(last=dict(pre), seq=seq, start_s=machine.now_s(),
                     needed={p: 1 for p in pre if pre[p] is not None and pre[p] <= ctx.t_ref_k[p]})


def test_expose_sets_the_powers_pauses_on_a_change_and_keeps_the_layers_times():
    ctx = context()
    m = ScriptedMachine({"a": 950.0, "b": 950.0}, {"a": 1.0, "b": 1.0})
    d = Decision({"a": 150.0, "b": 160.0}, {"a": HEATING, "b": HEATING})
    rec = LayerRecord(1, "", 0.0)
    decision, power = rl._expose(m, Observing(d), CameraLoss(limit=10), ctx, 1, ["a", "b"], {}, rec, lambda: False)
    assert power == {"a": 150.0, "b": 160.0} and m.powers == power and not rec.power_changed
    assert (rec.t_start_s, rec.t_exposed_s, rec.t_recoated_s) == (0.0, EXPOSE_S, EXPOSE_S + RECOAT_S)
    # the same powers again: no pause; another power: the machine's pause, and the layer starts after it
    rec2 = LayerRecord(2, "", m.t)
    rl._expose(m, Observing(d), CameraLoss(limit=10), ctx, 2, ["a", "b"], {}, rec2, lambda: False)
    assert not rec2.power_changed and rec2.t_start_s == 20.0
    rec3 = LayerRecord(3, "", m.t)
    rl._expose(m, Observing(Decision({"a": 150.0, "b": 170.0}, d.mode)), CameraLoss(limit=10), ctx, 3, ["a", "b"], {},
               rec3, lambda: False)
    assert rec3.power_changed and rec3.t_start_s == 40.0 + PAUSE_S


def test_expose_refuses_a_power_outside_the_window_and_drops_an_interrupted_layer():
    ctx = context()
    bad = Observing(Decision({"a": 150.0, "b": 201.0}, {"a": HEATING, "b": HEATING}))
    m = ScriptedMachine({"a": 950.0, "b": 950.0}, {"a": 1.0, "b": 1.0})
    with pytest.raises(PlannerError, match=r"policy asked 201.0 W for b at layer 4, outside the window"):
        rl._expose(m, bad, CameraLoss(limit=10), ctx, 4, ["a", "b"], {}, LayerRecord(4, "", 0.0), lambda: False)
    assert m.powers is None  # refused before the machine was told anything
    ok = Observing(Decision({"a": 150.0, "b": 150.0}, {"a": HEATING, "b": HEATING}))
    m = ScriptedMachine({"a": 950.0, "b": 950.0}, {"a": 1.0, "b": 1.0}, interrupt_exposure=True)
    with pytest.raises(rl.StopRequested) as stop:
        rl._expose(m, ok, CameraLoss(limit=10), ctx, 5, ["a", "b"], {}, LayerRecord(5, "", 0.0), lambda: False)
    assert (stop.value.redo_layer, stop.value.during) == (5, "exposure")


def test_cooling_waits_whole_cycles_until_every_cooling_part_is_at_t_ref():
    """Part a starts 30 K above its T_ref and falls 4 K/s: at or below after ceil(30 / (4 x 0.8)) =
    10 cycles; b (heating) is below its T_ref from the first frame."""
    ctx = context()
    m = ScriptedMachine({"a": 930.0, "b": 870.0}, {"a": 4.0, "b": 1.0})
    reader = ScriptedReader(ctx, m)
    rec = LayerRecord(1, "", 0.0)
    m.run_layer()
    dw = dwell_after_recoat(m, reader, ctx, 1, rec)
    d = Decision({"a": 140.0, "b": 180.0}, {"a": COOLING, "b": HEATING}, wait_for_t_ref=True)
    rl._cooling_dwell(m, reader, ctx, 1, rec, d, ["a", "b"], dw, lambda: False)
    cycles = math.ceil(30.0 / (4.0 * CYCLE_S))
    assert m.holds == [CYCLE_S] * cycles
    assert dw.last["a"] <= T_REF["a"] < 930.0 - 4.0 * CYCLE_S * (cycles - 1)
    assert dw.snapshots == 1 + cycles and dw.needed == {"a": 1 + cycles, "b": 1} and not dw.cut
    assert not rec.events


def test_cooling_stops_at_the_machines_longest_dwell_and_falls_back_to_the_plan_when_blind():
    ctx = context(max_idt_s=4.0)  # 5 cycles would be 4.0 s: the cap allows 5, not 6
    m = ScriptedMachine({"a": 999.0, "b": 870.0}, {"a": 0.1, "b": 1.0})
    reader = ScriptedReader(ctx, m)
    m.run_layer()
    rec = LayerRecord(1, "", 0.0)
    dw = dwell_after_recoat(m, reader, ctx, 1, rec)
    d = Decision({"a": 140.0, "b": 180.0}, {"a": COOLING, "b": HEATING}, wait_for_t_ref=True)
    rl._cooling_dwell(m, reader, ctx, 1, rec, d, ["a", "b"], dw, lambda: False)
    assert m.holds == [CYCLE_S] * 5 and [e[2] for e in rec.events] == ["dwell capped at machine.max_idt_s = 4 s"]
    # blind from 2 s after the recoat: the plan's 10 s in all, of which 2.4 s are gone (3 cycles)
    ctx = context()
    m = ScriptedMachine({"a": 999.0, "b": 870.0}, {"a": 0.1, "b": 1.0})
    reader = ScriptedReader(ctx, m, blind=lambda part, t: t - m.t_recoated > 2.0)
    m.run_layer()
    rec = LayerRecord(1, "", 0.0)
    dw = dwell_after_recoat(m, reader, ctx, 1, rec)
    d = Decision({"a": 140.0, "b": 180.0}, {"a": COOLING, "b": HEATING}, wait_for_t_ref=True, expected_idt_s=10.0)
    rl._cooling_dwell(m, reader, ctx, 1, rec, d, ["a", "b"], dw, lambda: False)
    blind_from = 3  # holds of one cycle until the frame at 2.4 s faults (with its 3 retries, a cycle each)
    assert m.holds[:blind_from] == [CYCLE_S] * blind_from
    assert m.holds[blind_from:blind_from + rl.MAX_READ_RETRIES] == [CYCLE_S] * rl.MAX_READ_RETRIES
    waited = sum(m.holds[:blind_from + rl.MAX_READ_RETRIES])
    assert m.holds[blind_from + rl.MAX_READ_RETRIES] == pytest.approx(10.0 - waited)
    assert d.fallback == {"a": True} and any("falling back to the plan's dwell" in e[2] for e in rec.events)


def test_a_stop_request_cuts_the_dwell():
    ctx = context()
    m = ScriptedMachine({"a": 999.0, "b": 999.0}, {"a": 1.0, "b": 1.0}, fail_hold_after=2)
    reader = ScriptedReader(ctx, m)
    m.run_layer()
    rec = LayerRecord(1, "", 0.0)
    dw = dwell_after_recoat(m, reader, ctx, 1, rec)
    rl._cooling_dwell(m, reader, ctx, 1, rec, Decision({"a": 140.0, "b": 140.0}, {"a": COOLING, "b": COOLING},
                                                        wait_for_t_ref=True), ["a", "b"], dw, lambda: True)
    assert dw.cut and m.holds == [CYCLE_S, CYCLE_S]
    m = ScriptedMachine({"a": 999.0, "b": 999.0}, {"a": 1.0, "b": 1.0}, fail_hold_after=0)
    dw = dwell_after_recoat(m, ScriptedReader(ctx, m), ctx, 1, rec)
    rl._fixed_dwell(m, ScriptedReader(ctx, m), ctx, 1, rec, 15.0, dw, lambda: True)
    assert dw.cut and m.holds == []


def test_a_fixed_dwell_holds_it_and_reads_the_next_layers_ilt_at_its_end():
    ctx = context()
    m = ScriptedMachine({"a": 950.0, "b": 940.0}, {"a": 2.0, "b": 1.0})
    reader = ScriptedReader(ctx, m)
    m.run_layer()
    rec = LayerRecord(1, "", 0.0)
    dw = dwell_after_recoat(m, reader, ctx, 1, rec)
    rl._fixed_dwell(m, reader, ctx, 1, rec, 15.0, dw, lambda: False)
    assert m.holds == [15.0] and dw.snapshots == 2
    assert dw.last == pytest.approx({"a": 950.0 - 2.0 * 15.0, "b": 940.0 - 15.0})


def test_record_writes_the_layer_and_tells_the_policy_what_it_did():
    ctx = context()
    m = ScriptedMachine({"a": 930.0, "b": 870.0}, {"a": 4.0, "b": 1.0})
    reader = ScriptedReader(ctx, m)
    d = Decision({"a": 140.0, "b": 180.0}, {"a": COOLING, "b": HEATING}, wait_for_t_ref=True, notes=["a note"])
    policy = Observing(d)
    rec = LayerRecord(2, "", 0.0)
    _, power = rl._expose(m, policy, CameraLoss(limit=10), ctx, 2, ["a", "b"], {}, rec, lambda: False)
    dw = dwell_after_recoat(m, reader, ctx, 2, rec)
    pre = dict(dw.last)
    rl._cooling_dwell(m, reader, ctx, 2, rec, d, ["a", "b"], dw, lambda: False)
    rl._record(m, policy, ctx, 2, rec, d, ["a", "b"], power, {"a": 901.0, "b": 879.0}, pre, dw)
    cycles = math.ceil(30.0 / (4.0 * CYCLE_S))
    assert rec.idt_s == pytest.approx(cycles * CYCLE_S) and rec.t_end_s == m.t
    assert rec.mode == MIXED and [e[2] for e in rec.events] == ["a note"]
    assert rec.parts["a"]["energy_j"] == pytest.approx(140.0 * 5.0)
    assert rec.parts["b"]["energy_j"] == pytest.approx(180.0 * 3.0 + 40.0)  # its supports' energy in layer 2
    assert rec.parts["a"]["pre_idt_k"] == 930.0 and rec.parts["b"]["ilt_k"] == 879.0
    assert policy.observed == (2, {"a": 1 + cycles, "b": 1})
