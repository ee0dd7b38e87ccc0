"""Fitting G(A) to a build log and predicting ILT and dwell: round trips through the model."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

from planner.artefacts.buildlog import BuildLog
from planner.artefacts.layers import LayerTable
from planner.errors import PlannerError
from planner.thermal.fit import fit_log
from planner.thermal.loggeometry import log_geometry
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel
from planner.thermal.model import idt_to_cool, layer_map, phase_end, simulate
from planner.thermal.predict import predict, simulated_log
from planner.thermal.synthetic import square_layer_table, totem_area_mm2, totem_table

MAT = ThermalConstants()
FIT = (100, 300)  # the paper's range
# G falls with area (alpha > 0) and G rises with area (alpha < 0, the paper's observation);
# both positive on every layer of the totem, neck included.
TRUTHS = {
    "alpha>0": ConductanceModel.area(2e-8, 2.5e-3),
    "alpha<0": ConductanceModel.area(-5e-10, 4e-3),
}


@pytest.fixture(scope="module")
def totem() -> LayerTable:
    return totem_table(1000)


def static_log(table, truth, noise_k=0.0, noise="gaussian", seed=0):
    # The paper's calibration build: nominal power, a static 15 s dwell.
    return simulated_log(table, truth, MAT, power_w=150.0, idt_s=15.0, noise_k=noise_k, noise=noise, seed=seed)


# ---- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(TRUTHS))
@pytest.mark.parametrize("residual", ["ilt", "g"])
def test_noise_free_round_trip_gives_alpha_and_beta_back(totem, name, residual):
    truth = TRUTHS[name]
    assert (truth.g_w_per_k(totem.area_m2) > 0).all()
    fit = fit_log(static_log(totem, truth), totem, MAT, FIT, residual=residual)
    assert fit.area.converged
    assert fit.area.params["alpha"] == pytest.approx(truth.alpha, rel=1e-6)  # acceptance: 1 %
    assert fit.area.params["beta"] == pytest.approx(truth.beta, rel=1e-6)
    assert fit.area.mape_pct < 1e-8 and fit.area.mape_out_pct < 1e-8
    assert fit.no_solution_layers() == []


def test_noise_free_round_trip_constant(totem):
    truth = ConductanceModel.constant(2.1e-3)
    fit = fit_log(static_log(totem, truth), totem, MAT, FIT)
    assert fit.constant.params["gamma"] == pytest.approx(2.1e-3, rel=1e-9)
    assert fit.area.params["alpha"] == pytest.approx(0.0, abs=1e-15)
    assert fit.constant.mape_pct < 1e-9


@pytest.mark.parametrize("noise, noise_k", [("gaussian", 0.75), ("uniform", 1.5)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_round_trip_mape_below_one_percent(totem, noise, noise_k, seed):
    # The camera's +-1.5 K: Gaussian with sigma 0.75 K (so +-1.5 K is 2 sigma), or U(-1.5, 1.5) K.
    truth = TRUTHS["alpha>0"]
    log = static_log(totem, truth, noise_k=noise_k, noise=noise, seed=seed)
    fit = fit_log(log, totem, MAT, FIT)
    # The acceptance item is on the fit of the model class the log was made with (the area
    # model); the constant model is mis-specified here (its MAPE is reported: ~1.8 %).
    f = fit.area
    assert f.converged and fit.constant.converged
    assert f.mape_pct < 1.0 and f.mape_in_pct < 1.0 and f.mape_out_pct < 1.0
    # The parameters themselves come back to a few per cent (reported, not an acceptance item).
    assert fit.area.params["alpha"] == pytest.approx(truth.alpha, rel=0.05)
    assert fit.area.params["beta"] == pytest.approx(truth.beta, rel=0.02)
    # Standard errors are of the size of the errors.
    assert abs(fit.area.params["beta"] - truth.beta) < 5 * fit.area.se["beta"]


def test_area_model_beats_constant_when_g_depends_on_area(totem):
    fit = fit_log(static_log(totem, TRUTHS["alpha<0"], noise_k=0.75), totem, MAT, FIT)
    assert fit.area.mape_out_pct < fit.constant.mape_out_pct


# ---- what the fit reports --------------------------------------------------------------------


def test_fit_json_has_the_promised_keys(totem):
    log = static_log(totem, TRUTHS["alpha>0"], noise_k=0.75)
    fit = fit_log(log, totem, MAT, FIT)
    d = json.loads(json.dumps(fit.to_json_dict(), allow_nan=False))
    for key in ("gamma", "gamma_se", "mape_pct", "mape_in_pct", "mape_out_pct"):
        assert isinstance(d["constant"][key], float)
    for key in ("alpha", "alpha_se", "beta", "beta_se", "mape_pct", "mape_in_pct", "mape_out_pct"):
        assert isinstance(d["area"][key], float)
    assert d["fit_layers"] == [100, 300]
    assert d["n_pairs"] == 200  # pairs (k, k+1), 100 <= k < 300
    assert isinstance(d["no_solution_layers"], list)
    assert ConductanceModel.from_json_dict(d) == fit.model("area")
    assert ThermalConstants.from_json_dict(d["constants"]) == MAT


def test_prediction_starts_at_the_first_fitted_layer(totem):
    log = static_log(totem, TRUTHS["alpha>0"], noise_k=0.75)
    fit = fit_log(log, totem, MAT, FIT)
    pred = fit.area.ilt_pred_k
    assert np.isnan(pred[:99]).all()
    assert pred[99] == log.ilt_k[99]  # the measured ILT at layer 100
    assert np.isfinite(pred[99:]).all()


def test_no_solution_layers_are_listed_not_dropped(totem):
    log = static_log(totem, TRUTHS["alpha>0"])
    ilt = log.ilt_k.copy()
    ilt[150] = 3000.0  # layer 151: hotter than the laser can make it
    bad = BuildLog.from_arrays(log.part, log.layer, log.power_w, log.idt_s, ilt, exposure_s=log.exposure_s)
    fit = fit_log(bad, totem, MAT, FIT)
    listed = {d["layer"]: d["reason"] for d in fit.no_solution_layers()}
    assert 150 in listed and "above" in listed[150]  # the pair 150 -> 151
    # The ILT residual still uses the pair: the fit is pulled, not broken.
    assert fit.area.converged and fit.constant.converged
    # The paper's G residual drops it.
    assert fit_log(bad, totem, MAT, FIT, residual="g").area.n_residuals == 199


def test_fit_range_errors(totem):
    log = static_log(totem, TRUTHS["alpha>0"]).of_part("totem")
    short = log.select_rows(log.layer <= 50)
    with pytest.raises(PlannerError, match=r"--layers 100:300 holds no layer pair.*totem 1\.\.50"):
        fit_log(short, totem, MAT, FIT)
    with pytest.raises(PlannerError, match="FIRST < LAST"):
        fit_log(log, totem, MAT, (300, 300))
    with pytest.raises(PlannerError, match="no part"):
        fit_log(log, totem, MAT, FIT, parts=["pyramid"])


def test_log_part_missing_from_the_table(totem):
    log = static_log(totem, TRUTHS["alpha>0"])
    other = square_layer_table(totem_area_mm2(1000), part="pyramid")
    with pytest.raises(PlannerError, match="part totem is not in the layer table"):
        fit_log(log, other, MAT, FIT)
    short = square_layer_table(totem_area_mm2(500))
    with pytest.raises(PlannerError, match="layer 501 is not in the layer table"):
        fit_log(log, short, MAT, FIT)


# ---- prediction ------------------------------------------------------------------------------


def test_predict_default_schedule_is_the_simulation(totem):
    model = TRUTHS["alpha>0"]
    pred = predict(totem, model, MAT)
    tr = simulate(MAT.initial_temperature_k, totem.area_m2, 150.0, totem.exposure_s, 0.0, model.g_w_per_k(totem.area_m2), MAT)
    np.testing.assert_allclose(pred.ilt_k, tr.ilt_k, rtol=1e-13)
    np.testing.assert_allclose(pred.pre_idt_k, tr.pre_dwell_k, rtol=1e-13)
    assert np.isnan(pred.idt_needed_s).all()


def test_predicted_dwell_cools_each_layer_to_t_ref(totem):
    model = ConductanceModel.constant(2.1e-3)
    t_ref = 923.15
    pred = predict(totem, model, MAT, t_ref_k=t_ref)
    g = model.g_w_per_k(totem.area_m2)
    # Replay the cooled trajectory layer by layer with the kernels.
    t = MAT.initial_temperature_k
    for k in range(len(totem)):
        assert pred.ilt_cooled_k[k] == pytest.approx(t, rel=1e-11)
        post = phase_end(t, totem.area_m2[k], 150.0, totem.exposure_s[k], g[k], MAT)
        pre = phase_end(post, totem.area_m2[k], 0.0, MAT.recoat_s, g[k], MAT)
        need = idt_to_cool(pre, t_ref, totem.area_m2[k], g[k], MAT)
        assert pred.idt_needed_s[k] == pytest.approx(need, rel=1e-9, abs=1e-9)
        t = phase_end(pre, totem.area_m2[k], 0.0, min(need, 600.0), g[k], MAT)
        if pred.idt_needed_s[k] > 0:
            assert t == pytest.approx(t_ref, rel=1e-10)
    tot = pred.totals()
    assert tot["idt_needed_min"] == pytest.approx(np.sum(pred.idt_needed_s) / 60.0)
    assert 0 < tot["layers_needing_dwell"] < len(totem)
    assert tot["build_time_cooled_min"] > tot["build_time_given_min"]


def test_unreachable_t_ref_is_inf_with_a_note():
    table = square_layer_table(np.full(20, 100.0))
    # Asymptote (G T_s + h a T_e) / (G + h a) = 396.0 K for 100 mm^2 at G = 2 mW/K.
    pred = predict(table, ConductanceModel.constant(2e-3), MAT, t_ref_k=380.0, max_idt_s=60.0)
    assert np.isinf(pred.idt_needed_s).all()
    assert "asymptote" in pred.note[5]
    assert pred.totals()["idt_needed_min"] == pytest.approx(20 * 60.0 / 60.0)  # capped dwells
    assert pred.totals()["layers_capped"] == 20


def test_prediction_csv(totem):
    pred = predict(totem, TRUTHS["alpha>0"], MAT, power_w=160.0, idt_s=5.0, t_ref_k=923.15)
    rows = list(csv.reader(io.StringIO(pred.to_csv_text())))
    assert rows[0][:4] == ["part", "layer", "ilt_k", "idt_needed_s"]
    assert len(rows) == 1001
    assert rows[1][0] == "totem" and rows[1][1] == "1" and float(rows[1][2]) == pytest.approx(473.15)
    assert pred.totals()["idt_given_min"] == pytest.approx(1000 * 5.0 / 60.0)


def test_two_parts_share_the_dwell_and_cool_during_each_other():
    a = totem_area_mm2(300)
    t1 = square_layer_table(a, part="big")
    t2 = square_layer_table(a[:200] * 0.25, part="small")
    both = LayerTable.concat([t1, t2])
    model = ConductanceModel.constant(2.1e-3)
    alone = predict(t1, model, MAT, t_ref_k=900.0)
    pair = predict(both, model, MAT, t_ref_k=900.0)
    big = pair.part == "big"
    # The small part's exposure is extra cooling time for the big one.
    assert (pair.ilt_k[big][100:200] < alone.ilt_k[100:200]).all()
    np.testing.assert_allclose(pair.other_laser_s[big][:200], t2.exposure_s)
    # One dwell per layer: the largest need of the parts present.
    for k in (50, 150, 250):
        rows = pair.layer == k
        assert pair.plate_idt_s[rows].max() == pytest.approx(np.max(np.minimum(pair.idt_needed_s[rows], 600.0)))
    # Fitting a two-part log uses the other part's laser time too: the round trip still holds.
    log = simulated_log(both, model, MAT, idt_s=15.0)
    geo = log_geometry(log, both)
    # (the scan order: after the small part, the big part of the next layer is scanned)
    np.testing.assert_allclose(geo.other_laser_s[log.part == "small"], t1.exposure_s[1:201])
    fit = fit_log(log, both, MAT, (50, 150))
    assert fit.constant.params["gamma"] == pytest.approx(2.1e-3, rel=1e-9)


def test_predict_argument_errors(totem):
    model = ConductanceModel.constant(2e-3)
    with pytest.raises(PlannerError, match="power_w"):
        predict(totem, model, MAT, power_w=np.ones(7))
    with pytest.raises(PlannerError, match="idt_s"):
        predict(totem, model, MAT, idt_s=-1.0)
    with pytest.raises(PlannerError, match="t_ref"):
        predict(totem, model, MAT, t_ref_k=float("nan"))


def test_layer_map_matches_fit_forward_prediction(totem):
    # The fit's forward prediction is the same physics as layer_map.
    model = TRUTHS["alpha>0"]
    log = static_log(totem, model)
    fit = fit_log(log, totem, MAT, FIT)
    g = model.g_w_per_k(totem.area_m2)
    t = log.ilt_k[99]
    for k in range(99, 120):
        assert fit.area.ilt_pred_k[k] == pytest.approx(t, rel=1e-12)
        t = layer_map(t, totem.area_m2[k], 150.0, totem.exposure_s[k], MAT.recoat_s + 15.0, g[k], MAT)
    assert math.isfinite(fit.area.rms_residual)


# ---- the linear family G = beta + kappa A (ours, not the paper's) ------------------------------


@pytest.mark.parametrize("residual", ["ilt", "g"])
def test_noise_free_round_trip_linear(totem, residual):
    truth = ConductanceModel.linear(1.0e-3, 25.0)  # 1 mW/K plus 25 W/(m^2 K) of the layer's area
    fit = fit_log(static_log(totem, truth), totem, MAT, FIT, residual=residual)
    assert fit.linear.converged
    assert fit.linear.params["beta"] == pytest.approx(1.0e-3, rel=1e-6)
    assert fit.linear.params["kappa"] == pytest.approx(25.0, rel=1e-6)
    assert fit.linear.mape_pct < 1e-8
    assert fit.selected == "linear"  # "best": the closest forward prediction in the fit range
    assert fit.model().kind == "linear"


def test_best_selects_by_the_fit_range_only(totem):
    log = static_log(totem, TRUTHS["alpha>0"], noise_k=0.75)
    fit = fit_log(log, totem, MAT, FIT)
    best = min(("constant", "area", "linear"), key=lambda k: fit.fit(k).mape_in_pct)
    assert fit.selected == best
    assert fit_log(log, totem, MAT, FIT, select="constant").selected == "constant"
    with pytest.raises(PlannerError, match="select 'nope'"):
        fit_log(log, totem, MAT, FIT, select="nope")


def test_linear_model_json_round_trip():
    m = ConductanceModel.linear(8.7e-4, 22.7)
    d = json.loads(json.dumps(m.to_json_dict()))
    assert d["units"] == {"beta": "W/K", "kappa": "W/(m^2 K)"}
    assert ConductanceModel.from_json_dict(d) == m
    a = np.array([1e-6, 1e-4])
    np.testing.assert_allclose(m.g_w_per_k(a), 8.7e-4 + 22.7 * a)
    with pytest.raises(PlannerError, match="model.kappa"):
        ConductanceModel.from_json_dict({"kind": "linear", "beta": 1e-3})
