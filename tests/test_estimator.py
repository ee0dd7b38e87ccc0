"""The online conductance estimate (planner.runtime.estimator) on data of the model itself."""

import json

import numpy as np
import pytest

from planner.runtime.estimator import ConductanceEstimator, EstimatorParams
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel, effective_g
from planner.thermal.model import simulate
from planner.thermal.modelfile import DEFAULT_MODEL, read_model

MAT = ThermalConstants()
TRUE = ConductanceModel.area(2.0e-7, 3.0e-3)
AREA_START = ConductanceModel.area(0.0, 4.0e-3)  # a flat prior of the area family


def _build(model, n=600, seed=0, noise_k=0.0):
    """A virtual build through the planning model: a totem-like area profile, power and dwell
    varying as a controller would move them. Returns the per-layer inputs and measured ILTs."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    area = 1e-6 * (20 + 280 * (0.5 + 0.5 * np.sin(2 * np.pi * k / 300)))  # 20 .. 300 mm^2
    power = rng.uniform(140, 200, n)
    te = area / 1e-4 * 2.0 + 0.5
    idt = np.where(rng.random(n) < 0.3, rng.uniform(0, 30, n), 0.0)
    other = np.zeros(n)
    tr = simulate(MAT.initial_temperature_k, area, power, te, idt, effective_g(model, area), MAT, other)
    ilt = np.append(tr.ilt_k, tr.end_k[-1])
    ilt = ilt + rng.normal(0, noise_k, ilt.size)
    return area, power, te, other, idt, ilt


def _run(est, data, first=0):
    area, power, te, other, idt, ilt = data
    for i in range(first, len(area)):
        est.update(ilt[i], ilt[i + 1], area[i], power[i], te[i], other[i], idt[i])
    return est


@pytest.mark.parametrize("method", ["residual", "g"])
def test_converges_to_the_true_model_without_noise(method):
    start = AREA_START
    est = _run(ConductanceEstimator(start, MAT, EstimatorParams(method=method)), _build(TRUE))
    assert est.model.alpha == pytest.approx(TRUE.alpha, rel=1e-3)
    assert est.model.beta == pytest.approx(TRUE.beta, rel=1e-3)


def test_with_camera_noise_stays_within_a_few_percent():
    start = AREA_START
    errs = []
    for seed in range(3):
        est = _run(ConductanceEstimator(start, MAT, EstimatorParams(forgetting=0.995)),
                   _build(TRUE, n=800, seed=seed, noise_k=0.75))
        g_true, g_est = effective_g(TRUE, np.array([3e-5, 1e-4, 3e-4])), effective_g(est.model, np.array([3e-5, 1e-4, 3e-4]))
        errs.append(np.max(np.abs(g_est / g_true - 1)))
    assert max(errs) < 0.05, errs


def test_constant_model_converges():
    truth = ConductanceModel.constant(4e-3)
    est = _run(ConductanceEstimator(ConductanceModel.constant(2e-3), MAT), _build(truth, n=300))
    assert est.model.gamma == pytest.approx(4e-3, rel=1e-3)


def test_bounds_keep_it_physical():
    est = ConductanceEstimator(ConductanceModel.area(0.0, 3e-3), MAT,
                               EstimatorParams(beta_box=(0.0, 0.01), alpha_box=(-1e-6, 1e-6)))
    # measurements far hotter than any conductance explains: G wants to go negative
    for _ in range(50):
        est.update(900.0, 1400.0, 5e-5, 200.0, 2.0, 0.0, 0.0)
    assert 0.0 <= est.model.beta <= 0.01 and -1e-6 <= est.model.alpha <= 1e-6
    assert est.model.alpha / 5e-5 + est.model.beta >= -1e-12  # G >= 0 where it was used
    assert not est.update(None, 900.0, 5e-5, 150.0, 2.0, 0.0, 0.0)


def test_state_round_trip_through_json():
    data = _build(TRUE, n=200)
    a = _run(ConductanceEstimator(read_model(DEFAULT_MODEL).model, MAT), data)
    b = ConductanceEstimator(read_model(DEFAULT_MODEL).model, MAT)
    b.restore(json.loads(json.dumps(a.state())))
    more = _build(TRUE, n=260, seed=1)
    _run(a, more, first=200)
    _run(b, more, first=200)
    assert a.params() == b.params()


@pytest.mark.parametrize("curves", [False, True])
def test_online_model_converges_in_closed_loop_on_a_machine_that_is_the_model(curves):
    """Issue 8's acceptance: the MPC with the online model, on a 'virtual machine' whose physics
    is the planning model with known (alpha, beta), ends with those values and no bias; with
    ``curves`` the camera's readings of every wait reach the estimator as cooling curves, as
    planner run's loop gives them (run.py, observe_curve)."""
    from planner.runtime.controller import ControllerParams, SwitchedController, load_heating_model
    from planner.runtime.mpc import MpcLaw, MpcParams, PlateGrid
    from planner.thermal.model import layer_map, off_time_s

    n, buffer, t_ref, cycle_s = 260, 20, 893.15, 0.8
    k = np.arange(n)
    area = 1e-6 * (30 + 250 * (0.5 + 0.5 * np.sin(2 * np.pi * k / 130)))  # 30 .. 280 mm^2
    te = area / 1e-4 * 1.5 + 0.3
    plate = PlateGrid(area[None, :], te[None, :], np.zeros((1, n)), np.ones((1, n), bool))
    start = AREA_START
    est = ConductanceEstimator(start, MAT)
    ctl = SwitchedController(["p"], {"p": t_ref}, {"p": np.full(n, 150.0)}, None, load_heating_model(None),
                             ControllerParams(buffer_layers=buffer), 140.0, 200.0)
    ctl.law = MpcLaw(ctl, plate=plate, mat=MAT, model=start, mpc=MpcParams(horizon=30), estimator=est)

    def machine(ilt, j, power, idt):
        return float(layer_map(ilt, area[j], power, te[j], off_time_s(idt, MAT), effective_g(TRUE, area[j]), MAT))

    ilt, modes = MAT.initial_temperature_k, set()
    for layer in range(1, n + 1):
        d = ctl.decide(layer, {"p": ilt})
        power, j, idt, snaps = d.power_w["p"], layer - 1, 0.0, 1
        if d.wait_for_t_ref:  # cooling: a snapshot every cycle until at or below T_ref
            while machine(ilt, j, power, idt) > t_ref and idt < 300:
                idt += cycle_s
                snaps += 1
            ctl.warn_dwell(layer, idt)
        if curves:
            times = cycle_s * np.arange(snaps)
            ctl.observe_curve(layer, {"p": (1000.0 * layer + times, [machine(ilt, j, power, t) for t in times])})
        ctl.observe(layer, d, {"p": snaps})
        modes.add(d.mode["p"])
        ilt = machine(ilt, j, power, idt)
    assert {"heating", "cooling"} <= modes
    assert est.model.alpha == pytest.approx(TRUE.alpha, rel=0.02)
    assert est.model.beta == pytest.approx(TRUE.beta, rel=0.02)
    assert abs(ctl.law.bias["p"]) < 0.5  # the (learned) model predicts the machine: nothing left to correct
    assert (est.curve_updates > 50) == curves


def test_absorptivity_converges_when_asked():
    """With absorptivity=True the absorbed fraction is a third parameter; the power varies in
    the data, which separates it from G."""
    from dataclasses import replace

    truth_mat = replace(MAT, absorptivity=0.3)
    rng = np.random.default_rng(4)
    n = 700
    k = np.arange(n)
    area = 1e-6 * (20 + 280 * (0.5 + 0.5 * np.sin(2 * np.pi * k / 300)))
    power = rng.uniform(140, 200, n)
    te = area / 1e-4 * 2.0 + 0.5
    idt = np.where(rng.random(n) < 0.3, rng.uniform(0, 30, n), 0.0)
    tr = simulate(MAT.initial_temperature_k, area, power, te, idt, effective_g(TRUE, area), truth_mat, 0.0)
    ilt = np.append(tr.ilt_k, tr.end_k[-1])
    est = _run(ConductanceEstimator(AREA_START, MAT, EstimatorParams(absorptivity=True)),
               (area, power, te, np.zeros(n), idt, ilt))
    assert est.absorptivity == pytest.approx(0.3, rel=1e-3)
    assert est.model.alpha == pytest.approx(TRUE.alpha, rel=1e-2)
    assert est.model.beta == pytest.approx(TRUE.beta, rel=1e-2)
    assert est.params()["absorptivity"] == est.absorptivity


def test_linear_model_converges_from_the_shipped_default():
    """The shipped default is the linear family G = beta + kappa A: from it, halved, the estimate
    reaches a linear truth with other parameters."""
    shipped = read_model(DEFAULT_MODEL).model
    assert shipped.kind == "linear"
    truth = ConductanceModel.linear(1.2e-3, 30.0)
    start = ConductanceModel.linear(0.5 * shipped.beta, 0.5 * shipped.kappa)
    est = _run(ConductanceEstimator(start, MAT), _build(truth))
    assert est.model.kind == "linear"
    assert est.model.beta == pytest.approx(1.2e-3, rel=1e-3)
    assert est.model.kappa == pytest.approx(30.0, rel=1e-3)


def _curves(model, n=300, seed=0, noise_k=0.0, cycle_s=0.8):
    """Cooling-mode dwells through the model's off phase: per layer a start temperature, an
    area and 2 to 8 readings one camera cycle apart, each the exact phase_end of the first."""
    from planner.thermal.model import phase_end

    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        area = 1e-6 * rng.uniform(20, 300)
        t0 = rng.uniform(880, 1000)
        times = cycle_s * np.arange(rng.integers(2, 9))
        temps = phase_end(t0, area, 0.0, times, effective_g(model, area), MAT)
        out.append((times + 100.0 * k, temps + rng.normal(0, noise_k, times.size), area))
    return out


@pytest.mark.parametrize("truth, start", [(TRUE, AREA_START),
                                          (ConductanceModel.linear(9e-4, 25.0), ConductanceModel.linear(2e-3, 5.0))])
def test_cooling_curves_alone_identify_the_model(truth, start):
    """update_curve: readings of the off phase only (no laser), exact; the estimate is the
    model that made them, whichever family."""
    est = ConductanceEstimator(start, MAT)
    used = sum(est.update_curve(times, temps, area, forget=True) for times, temps, area in _curves(truth))
    assert used == est.curve_updates > 300
    for key, value in truth.params.items():
        assert est.model.params[key] == pytest.approx(value, rel=1e-3), key


def test_cooling_curves_with_camera_noise_and_bad_readings():
    """Readings with 0.75 K of noise, some missing (NaN, as a camera fault leaves them): G within
    a few percent over the areas seen; a curve of one reading, or a tiny area, is not used."""
    errs = []
    for seed in range(3):
        est = ConductanceEstimator(AREA_START, MAT)
        for times, temps, area in _curves(TRUE, n=600, seed=seed, noise_k=0.75):
            temps = temps.copy()
            if temps.size > 3:
                temps[1] = np.nan
            est.update_curve(times, temps, area, forget=True)
        a = np.array([3e-5, 1e-4, 3e-4])
        errs.append(np.max(np.abs(effective_g(est.model, a) / effective_g(TRUE, a) - 1)))
    assert max(errs) < 0.05, errs
    est = ConductanceEstimator(AREA_START, MAT)
    assert est.update_curve([0.0], [950.0], 1e-4) == 0
    assert est.update_curve([0.0, 0.8], [950.0, 949.0], 1e-9) == 0
    assert est.update_curve([0.0, 0.8, 0.8], [950.0, 949.0, 948.0], 1e-4) == 1  # no time between: left out
    assert est.model == AREA_START or est.curve_updates == 1


def test_an_estimate_held_on_its_bound_is_warned_once():
    """Pairs no conductance can explain (the next ILT 200 K above the last with no power) drive the
    linear model's parameters onto their lower bounds; after more than 10 such layers the
    estimator warns once, and its count survives a state round trip (resume)."""
    from planner.runtime.estimator import ConductanceEstimator

    est = ConductanceEstimator(ConductanceModel.linear(1e-3, 20.0), MAT)
    notes = []
    for k in range(15):
        est.update(800.0, 1000.0, 100e-6, 0.0, 1.0, 0.0, 0.0)
        notes.append(est.bound_warning())
    said = [(k, n) for k, n in enumerate(notes) if n]
    assert len(said) == 1 and said[0][0] == 10, said
    assert "has sat on its lower bound for 11 layers" in said[0][1]
    other = ConductanceEstimator(ConductanceModel.linear(1e-3, 20.0), MAT)
    other.restore(est.state())
    assert other.on_bound == est.on_bound
