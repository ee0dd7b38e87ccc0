"""The MPC on the layer-stack model: the window's algebra against the model's own simulation, the
box QP against two other solvers, and `planner run --closed-loop --mpc` end to end (stack
window, online refit, stop and resume)."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from scipy.optimize import lsq_linear, minimize
from typer.testing import CliRunner

from planner.cli import app
from planner.config import Config
from planner.ocp.problem import DPOWER_UNIT_W, ENERGY_UNIT_J, TRACK_UNIT, Weights
from planner.ocp.stackproblem import StackPlate
from planner.ocp.stackwindow import box_qp, solve_window, solve_window_pair, window_maps, window_response
from planner.runtime.journal import Journal
from planner.runtime.options import MpcOptions
from planner.runtime.stackrefit import RefitParams, StackRefit
from planner.runtime.stage import RunOptions, resume_run, start_run
from planner.thermal import stack as st
from planner.thermal.constants import ThermalConstants
from planner.workspace import Workspace

runner = CliRunner()
T_REF = "620C"
MAT = ThermalConstants()
PAUSE_S = 2.0


def _part(n=80, seed=0):
    """A part whose sections change (a cone and a neck): the maps differ from layer to layer."""
    rng = np.random.default_rng(seed)
    z = np.arange(n) * 30e-6 + 15e-6
    area = (40 + 30 * np.sin(np.arange(n) / 9.0) + rng.uniform(0, 5, n)) * 1e-6
    perim = 2 * np.sqrt(np.pi * area) * 1.1
    return st.PartStack(area, perim, st.layer_thickness_m(z))


def _plate(n=80, seed=0):
    system = st.stack_system(_part(n, seed), st.StackParams(), MAT)
    te = np.full((1, n), 1.5)
    return StackPlate([system], te, np.full((1, n), 0.4), np.ones((1, n), bool), np.array([893.0]), 10, MAT.recoat_s,
                      PAUSE_S)


def test_the_window_is_the_models_own_simulation_along_its_reference():
    """With the reference trajectory the schedule's own, the window's affine ILTs M P + m are
    the stepping simulation's (the same pauses: one before the window's first layer if its
    power changes, none after), from any layer on."""
    plate = _plate()
    n = plate.shape[1]
    rng = np.random.default_rng(1)
    power = rng.uniform(120, 200, (1, n))
    idt = np.where(rng.uniform(size=n) < 0.3, rng.uniform(1, 8, n), 0.0)
    first, h = 30, 40
    idt_run = idt.copy()
    idt_run[first] = 0.0  # heating holds no dwell
    for hold in (False, True):
        pause = np.zeros(n)
        pause[first] = 0.0 if hold else PAUSE_S  # the window's first layer: heating, after a power change or not
        ref = st.simulate_plate(plate.systems, power.T, plate.exposure_s.T, plate.other_laser_s.T, plate.recoat_s,
                                plate.active.T, idt_s=idt_run, pause_s=pause)
        maps = window_maps(plate.systems[0], ref, 0, plate.exposure_s[0], plate.other_laser_s[0] + plate.recoat_s,
                           idt, PAUSE_S, h)
        big_m, m = window_response(maps, first, h, ref.states_k[0][first], hold)
        pred = big_m @ power[0, first:first + h] + m
        np.testing.assert_allclose(pred, ref.ilt_k[first + 1:first + h + 1, 0], rtol=0, atol=1e-8)
        assert np.allclose(np.triu(big_m, 1), 0.0) and (np.diag(big_m) > 0).all()  # causal, heating heats


@settings(max_examples=30, deadline=None)
@given(seed=hs.integers(0, 10_000), n=hs.integers(1, 60), lo=hs.floats(50, 150), width=hs.floats(1, 150))
def test_box_qp_finds_the_bounded_least_squares_optimum(seed, n, lo, width):
    """Against scipy's BVLS on the same problem written as a least squares."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n + 3, n)) * rng.uniform(0.1, 10, n)
    b = rng.normal(scale=100, size=n + 3)
    hess, grad = a.T @ a + 1e-6 * np.eye(n), -a.T @ b
    x, _, ok = box_qp(hess, grad, lo, lo + width, x0=rng.uniform(lo, lo + width, n))
    ref = lsq_linear(np.vstack([a, 1e-3 * np.eye(n)]), np.concatenate([b, np.zeros(n)]), bounds=(lo, lo + width),
                     method="bvls", tol=1e-14).x
    assert ok and (x >= lo).all() and (x <= lo + width).all()

    def f(v):
        return 0.5 * v @ hess @ v + grad @ v

    assert f(x) <= f(ref) + 1e-7 * max(1.0, abs(f(ref)))


def test_the_window_minimises_the_plans_objective():
    """solve_window's powers against L-BFGS-B on the objective written out term by term (tracking
    in 1 % units, power steps in 10 W units from the last power, energy in kJ)."""
    plate = _plate()
    n = plate.shape[1]
    ff = np.full((1, n), 150.0)
    ref = plate.simulate(ff, idt_s=np.zeros(n))
    idt = np.zeros(n)
    maps = window_maps(plate.systems[0], ref, 0, plate.exposure_s[0], plate.other_laser_s[0] + plate.recoat_s, idt,
                       PAUSE_S, 30)
    w = Weights(track=1.0, energy=1e-3, dpower=1e-4)
    first, h, t_ref, bias, last = 20, 30, 880.0, -4.0, 160.0
    x0 = ref.states_k[0][first]
    te = plate.exposure_s[0, first:first + h]
    sol = solve_window(maps, first, h, x0, t_ref, bias, last, te, 100.0, 200.0, w)
    big_m, m = window_response(maps, first, h, x0)

    def objective(p):
        ilt = big_m @ p + m + bias
        steps = np.diff(np.concatenate([[last], p]))
        return (w.track * np.sum(((ilt - t_ref) / t_ref / TRACK_UNIT) ** 2) + w.energy * np.sum(p * te) / ENERGY_UNIT_J
                + w.dpower * np.sum((steps / DPOWER_UNIT_W) ** 2))

    other = minimize(objective, np.full(h, 150.0), method="L-BFGS-B", bounds=[(100.0, 200.0)] * h,
                     options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 20000})
    assert sol.success
    assert objective(sol.power_w) <= objective(other.x) + 1e-9 * max(1.0, other.fun)
    np.testing.assert_allclose(sol.ilt_k, big_m @ sol.power_w + m + bias)
    assert sol.objective == pytest.approx(objective(sol.power_w), rel=1e-9)
    # held: the first power is the last one, the rest free (the objective of that problem)
    held = solve_window(maps, first, h, x0, t_ref, bias, last, te, 100.0, 200.0, w, hold=True)
    big_h, m_h = window_response(maps, first, h, x0, hold=True)
    assert held.success and held.power_w[0] == last
    np.testing.assert_allclose(held.ilt_k, big_h @ held.power_w + m_h + bias)
    # built together (one gather, the later powers' Hessian block shared): the same two optima
    for band in (None, 0.01):
        pair = solve_window_pair(maps, first, h, x0, t_ref, bias, last, te, 100.0, 200.0, w, band_rel=band)
        alone = (solve_window(maps, first, h, x0, t_ref, bias, last, te, 100.0, 200.0, w, band_rel=band),
                 solve_window(maps, first, h, x0, t_ref, bias, last, te, 100.0, 200.0, w, hold=True, band_rel=band))
        for a, b in zip(pair, alone):
            assert a.objective == pytest.approx(b.objective, rel=1e-9)
            np.testing.assert_allclose(a.power_w, b.power_w, atol=1e-6)


def test_a_parameter_held_on_its_range_is_warned_once():
    part = _part()
    refit = StackRefit(st.StackModel(st.StackParams()), MAT, [part], ["p"], RefitParams(bound_layers=10))
    refit.at_bound = {"absorptivity": 100}
    refit.layer = 110
    assert refit.bound_warning() is None  # 10 layers: not yet
    refit.layer = 111
    msg = refit.bound_warning()
    assert msg.startswith("online model: absorptivity") and "bound for 11 layers" in msg
    refit.layer = 140
    assert refit.bound_warning() is None  # once per stay


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def pyramid(switched_pyramid):
    return switched_pyramid("stack-mpc")  # T_REF, seed 3: the run "switched"


def _journal(w, rid):
    return Journal(w / "runs" / rid / "journal.sqlite")


def test_the_stack_window_heats_every_heating_layer_and_tracks_no_worse(pyramid):
    """With the shipped (stack) model, --mpc predicts with the stack model: every heating layer
    is the window's, solved within the budget, and the part holds T_ref at least as often as
    under the switched controller, with no more dwell."""
    # (a budget no busy test machine can miss: lateness is tested with the lumped window)
    res = run("run", "--closed-loop", "--mpc", "--mpc-budget", "30", "--t-ref", T_REF, "--work", pyramid, "--id", "stack",
              "--seed", "3", "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    with _journal(pyramid, "stack") as j:
        assert j.meta()["mpc"]["mpc_model"] == "stack"
        pl, records = j.part_layers(), j.policy_layers()
    with _journal(pyramid, "switched") as ref:
        ref_m = ref.meta()["metrics"]
    heating = pl["layer"][pl["mode"] == "heating"].astype(int)
    assert len(heating) > 10
    for k in heating:
        m = records[k]["mpc"]
        assert m["solver"] == "projected-newton" and m["status"] == "Solve_Succeeded" and not m["fallback"]
    assert not any("law" in r for r in records.values())
    # the state's top node follows the camera: the filtered difference stays small
    bias = [abs(r["bias_k"][str(pl["part"][0])]) for k, r in records.items() if k > 100]
    assert np.median(bias) < 10.0
    assert s["layers_within_1pct"] >= ref_m["layers_within_1pct"]
    assert s["total_idt_min"] <= ref_m["total_idt_min"] * 1.01


def test_the_online_stack_model_refits_and_resumes_as_if_uninterrupted(pyramid):
    ws, cfg = Workspace(pyramid), Config()
    opts = dict(seed=5, t_ref_k={"": 893.15}, mpc=True, mpc_options=MpcOptions(horizon=60, online_model=True, budget_s=30.0))
    full = start_run(ws, cfg, "defaults", RunOptions("closed-loop", run_id="st-full", **opts))
    assert full["finished"]
    part = start_run(ws, cfg, "defaults", RunOptions("closed-loop", run_id="st-cut", max_layers=160, **opts))
    assert part["last_layer"] == 160 and not part["finished"]
    assert resume_run(ws, cfg, "st-cut")["finished"]
    with _journal(pyramid, "st-full") as a, _journal(pyramid, "st-cut") as b:
        da, db = a.dump(), b.dump()
        for key in ("layers", "part_layers", "snapshots"):
            assert da[key] == db[key]
        ra, rb = a.policy_layers(), b.policy_layers()

    def deterministic(r):  # everything but the wall-clock times
        out = {}
        for k, v in r.items():
            if isinstance(v, dict):
                v = {f: x for f, x in v.items() if not (f.endswith("_ms") or f == "ms")}
            out[k] = v
        return out

    assert [deterministic(r) for r in ra.values()] == [deterministic(r) for r in rb.values()]
    refits = [k for k, r in ra.items() if "refit" in r]
    assert refits and refits[0] >= RefitParams().min_layers + 1
    assert any(r["refit"]["changed"] for r in ra.values() if "refit" in r)
    first, last = ra[1]["model"], ra[333]["model"]
    assert first != last
    for name, v in last.items():
        lo, hi = st.PARAM_RANGES[name]
        assert lo <= v <= hi and math.isfinite(v)
