"""planner optimize: the NLP against independent solves, its KKT structure, and the acceptance."""

import json

import numpy as np
import pytest
from scipy.optimize import minimize

from planner.config import Config
from planner.ocp.problem import (DPOWER_UNIT_W, ENERGY_UNIT_J, TRACK_UNIT, Bounds, PlateData, PlateProblem,
                                 Weights)
from planner.ocp.rule import switched_rule
from planner.ocp.stage import resimulate
from planner.thermal.affine import layer_coefficients, next_ilt
from planner.thermal.constants import ThermalConstants
from planner.thermal.model import layer_map

MAT = ThermalConstants()


def small_plate(n=30, gamma=0.004, area_mm2=None, buffer=5, t_ref=923.15):
    z = np.arange(n)
    area = (area_mm2 if area_mm2 is not None else 40 + 6.0 * z)[None, :] * 1e-6
    te = area * 1e6 * 10 / 800  # 10 mm of scan per mm^2 at 800 mm/s
    return PlateData(area, te, np.zeros_like(area), np.full_like(area, gamma), np.ones_like(area, bool),
                     np.array([t_ref]), np.array([473.15]), buffer)


def objective_numpy(data, weights, power, idt, coef=None):
    """The documented objective, evaluated independently of CasADi (single shooting)."""
    if coef is None:
        ilt, _ = resimulate(data, MAT, power, idt)
    else:
        ilt = np.empty_like(power)
        t = float(data.ilt0_k[0])
        for k in range(power.shape[1]):
            ilt[0, k] = t
            t = float(next_ilt(tuple(x[0, k] for x in coef), t, power[0, k], idt[k]))
    tracked = np.ones_like(ilt, bool)
    tracked[:, : data.buffer_layers] = False
    err = (ilt - data.t_ref_k[:, None]) / data.t_ref_k[:, None] / TRACK_UNIT
    free = np.ones_like(ilt, bool)
    free[:, : data.buffer_layers] = False
    smooth = free[:, 1:] & free[:, :-1]
    return (weights.track * np.sum(err[tracked] ** 2) + weights.idt * idt.sum()
            + weights.energy * np.sum(power * data.exposure_s) / ENERGY_UNIT_J
            + weights.dpower * np.sum(smooth * (np.diff(power, axis=1) / DPOWER_UNIT_W) ** 2))


def test_coefficient_form_is_the_model():
    rng = np.random.default_rng(1)
    a = rng.uniform(1e-5, 5e-4, 50)
    te, other = rng.uniform(0.1, 8, 50), rng.uniform(0, 5, 50)
    g, t, p, idt = rng.uniform(1e-4, 0.05, 50), rng.uniform(500, 1200, 50), rng.uniform(140, 200, 50), rng.uniform(0, 60, 50)
    c = layer_coefficients(a, te, other, g, MAT)
    want = layer_map(t, a, p, te, other + MAT.recoat_s + idt, g, MAT)
    assert next_ilt(c, t, p, idt) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("gamma", [0.002, 0.006])
def test_no_better_point_found_by_scipy(gamma):
    n = 14
    data = small_plate(n=n, gamma=gamma, buffer=3, area_mm2=100 + 15.0 * np.arange(n))
    bounds = Bounds(140, 200, 150, 120.0)
    w = Weights()
    prob = PlateProblem(1, n, MAT, 140, 200)
    sol = prob.solve(data, bounds, w)
    assert sol.success
    j_ipopt = objective_numpy(data, w, sol.power_w, sol.idt_s)
    assert j_ipopt == pytest.approx(sol.objective, rel=1e-6)  # states meet the dynamics to ~1e-5 K
    b = data.buffer_layers
    free_p = np.arange(b, n)
    free_d = np.arange(b - 1, n)

    def unpack(z):
        power = np.full((1, n), 150.0)
        power[0, free_p] = z[: len(free_p)]
        idt = np.zeros(n)
        idt[free_d] = z[len(free_p):]
        return power, idt

    c = data.coefficients(MAT)
    coef = (c.slope, c.offset_k, c.gain_k_per_w, c.t_inf_k, c.tau_s)
    assert objective_numpy(data, w, sol.power_w, sol.idt_s, coef) == pytest.approx(j_ipopt, rel=1e-12)

    def f(z):
        return objective_numpy(data, w, *unpack(z), coef=coef)

    rng = np.random.default_rng(0)
    best = np.inf
    box = [(140, 200)] * len(free_p) + [(0, 120)] * len(free_d)
    for start in range(4):
        z0 = np.concatenate([rng.uniform(140, 200, len(free_p)), rng.uniform(0, 30, len(free_d))])
        res = minimize(f, z0, method="L-BFGS-B", bounds=box, options={"maxiter": 5000, "maxfun": 200000})
        best = min(best, res.fun)
    assert best >= j_ipopt - 1e-6 * max(1.0, abs(j_ipopt))


def test_kkt_dwell_only_at_p_low_and_multipliers():
    data = small_plate(n=60, gamma=0.003)
    prob = PlateProblem(1, 60, MAT, 140, 200)
    sol = prob.solve(data, Bounds(140, 200, 150, 300.0), Weights())
    assert sol.success
    power, idt = sol.power_w[0], sol.idt_s
    dwell = idt > 1e-4
    assert dwell.any()
    # The last layer's power moves no tracked ILT: only the tiny energy term acts on it.
    free = (np.arange(60) >= data.buffer_layers) & (np.arange(60) < 59)
    assert np.all(power[dwell & free] <= 140 + 1e-3)
    lam_u = sol.lam_x[:60]
    # A power at its lower bound has a non-positive multiplier (CasADi's sign: lower bound < 0);
    # a power strictly inside the window has none.
    inside = free & (power > 140.5) & (power < 199.5)
    assert np.all(np.abs(lam_u[inside]) < 1e-6)
    at_low = free & (power <= 140 + 1e-6) & dwell
    assert np.all(lam_u[at_low] <= 1e-8)
    # The dwell bound multiplier is zero where the dwell is strictly positive.
    lam_d = sol.lam_x[60:120]
    assert np.all(np.abs(lam_d[dwell & (idt < 299)]) < 1e-6)


def test_built_problem_is_reused_for_new_data():
    prob = PlateProblem(1, 30, MAT, 140, 200)
    a = prob.solve(small_plate(gamma=0.003), Bounds(140, 200, 150, 120.0), Weights())
    b = prob.solve(small_plate(gamma=0.003, t_ref=893.15), Bounds(140, 200, 150, 120.0), Weights())
    assert a.success and b.success
    assert np.mean(b.ilt_k[0, 10:]) < np.mean(a.ilt_k[0, 10:]) - 20  # followed the new T_ref
    assert len(prob._solvers) == 1


def test_plan_dwell_not_above_switched_rule():
    data = small_plate(n=80, gamma=0.003)
    sol = PlateProblem(1, 80, MAT, 140, 200).solve(data, Bounds(140, 200, 150, 600.0), Weights())
    rule = switched_rule(data.coefficients(MAT), data.active, data.ilt0_k, data.t_ref_k, data.buffer_layers,
                         140, 200, 150, 600.0)
    assert sol.idt_s.sum() <= rule.idt_s.sum() + 1e-6
    assert rule.idt_s.sum() > 0


def test_idt_only_keeps_nominal_and_power_only_has_no_dwell():
    data = small_plate(n=40, gamma=0.003)
    prob = PlateProblem(1, 40, MAT, 140, 200)
    s1 = prob.solve(data, Bounds(140, 200, 150, 300.0, fix_power=True), Weights())
    assert np.allclose(s1.power_w, 150.0)
    s2 = prob.solve(data, Bounds(140, 200, 150, 300.0, no_dwell=True), Weights())
    assert np.allclose(s2.idt_s, 0.0, atol=1e-9)
    assert s1.idt_s.sum() > 0


def test_switched_rule_inverts_the_layer_map():
    """Each planned layer of the rule lands on T_ref unless the window or the dwell cap binds."""
    from planner.thermal.affine import dwell_to_reach, power_to_reach

    data = small_plate(n=60, gamma=0.003)
    c = data.coefficients(MAT)
    r = switched_rule(c, data.active, data.ilt0_k, data.t_ref_k, data.buffer_layers, 140, 200, 150, 600.0)
    for k in range(data.buffer_layers, 59):
        ck = type(c)(*(getattr(c, f)[:, k] for f in ("slope", "offset_k", "gain_k_per_w", "t_inf_k", "tau_s")))
        want_p = np.clip(power_to_reach(ck, r.ilt_k[:, k], data.t_ref_k), 140, 200)
        assert r.power_w[0, k] == pytest.approx(want_p[0], rel=1e-12)
        pre = ck.slope * r.ilt_k[:, k] + ck.offset_k + ck.gain_k_per_w * r.power_w[:, k]
        assert r.idt_s[k] == pytest.approx(float(dwell_to_reach(ck, pre, data.t_ref_k)[0]), rel=1e-9, abs=1e-12)
        nxt = next_ilt(ck, r.ilt_k[:, k], r.power_w[:, k], r.idt_s[k])
        assert nxt[0] == pytest.approx(r.ilt_k[0, k + 1], rel=1e-12)
        if 140 < r.power_w[0, k] < 200 or r.idt_s[k] > 0:
            assert r.ilt_k[0, k + 1] == pytest.approx(923.15, abs=1e-6)
