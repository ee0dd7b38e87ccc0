"""The lumped top-element model: closed forms against solve_ivp, inverses, numpy vs CasADi."""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from planner.config import Config
from planner.errors import PlannerError
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel, effective_g
from planner.thermal.inverse import g_from_ilt_pair
from planner.thermal.model import (idt_reason, idt_to_cool, layer_affine, layer_map, off_asymptote_k, phase_end, post_exposure_k, pre_dwell_k, simulate, simulate_cooled)

MAT = ThermalConstants()
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def log_uniform(lo, hi):
    return st.floats(math.log(lo), math.log(hi)).map(math.exp)


# The physical range of the acceptance criterion.
areas = log_uniform(1e-6, 1e-3)  # m^2
conductances = log_uniform(1e-4, 1.0)  # W/K
powers = st.floats(0.0, 200.0)  # W
# Exactly 0, or from 1 us: LSODA itself hangs on subnormal spans (the closed form does not).
durations = st.one_of(st.just(0.0), st.floats(1e-6, 600.0))  # s
temperatures = st.floats(293.15, 2500.0)  # K


def ivp_phase(t0, a, p, dt, g, mat=MAT):
    """The phase ODE integrated numerically (LSODA copes with the stiff G/C ~ 450 1/s corner)."""
    cap = mat.heat_capacity_j_per_m2_k * a
    h_a = mat.convection_w_per_m2_k * a

    def rhs(_t, y):
        return (-g * (y - mat.plate_temperature_k) - h_a * (y - mat.ambient_temperature_k) + mat.absorptivity * p) / cap

    sol = solve_ivp(rhs, (0.0, dt), [t0], method="LSODA", rtol=1e-10, atol=1e-9)
    assert sol.success
    return float(sol.y[0, -1])


# ---- closed form vs solve_ivp ----------------------------------------------------------------


@SETTINGS
@given(t0=temperatures, a=areas, p=powers, dt=durations, g=conductances)
def test_exposure_phase_matches_solve_ivp(t0, a, p, dt, g):
    exact = float(phase_end(t0, a, p, dt, g, MAT))
    if dt == 0.0:
        assert exact == t0
        return
    ref = ivp_phase(t0, a, p, dt, g)
    assert abs(exact - ref) <= 1e-6 * abs(ref)


@SETTINGS
@given(t0=temperatures, a=areas, dt=durations, g=conductances)
def test_off_phase_matches_solve_ivp(t0, a, dt, g):
    exact = float(phase_end(t0, a, 0.0, dt, g, MAT))
    if dt == 0.0:
        assert exact == t0
        return
    ref = ivp_phase(t0, a, 0.0, dt, g)
    assert abs(exact - ref) <= 1e-6 * abs(ref)


def test_phase_end_limits():
    a, g = 1e-4, 1e-3
    cap = MAT.heat_capacity_j_per_m2_k * a
    # Long phase: the asymptote (G T_s + h a T_e + eta P) / (G + h a).
    t_inf = (g * MAT.plate_temperature_k + 15.0 * a * MAT.ambient_temperature_k + 0.4 * 150.0) / (g + 15.0 * a)
    assert phase_end(800.0, a, 150.0, 1e6, g, MAT) == pytest.approx(t_inf, rel=1e-14)
    # Short phase: slope = the right-hand side.
    dt = 1e-9
    slope = (-g * (800.0 - 473.15) - 15.0 * a * (800.0 - 293.15) + 60.0) / cap
    assert (phase_end(800.0, a, 150.0, dt, g, MAT) - 800.0) / dt == pytest.approx(slope, rel=1e-6)
    # L = G + h a = 0 (a G < 0 the fit may visit): finite, linear heating.
    g0 = -15.0 * a
    assert phase_end(800.0, a, 150.0, 2.0, g0, MAT) == pytest.approx(
        800.0 + 2.0 * (g0 * 473.15 + 15.0 * a * 293.15 + 60.0) / cap, rel=1e-12
    )


def test_phase_end_broadcasts_layers_by_parts():
    a = np.array([[1e-5, 2e-5, 4e-5]])  # 1 x 3 parts
    dt = np.array([[1.0], [5.0]])  # 2 layers x 1
    out = phase_end(700.0, a, 150.0, dt, 2e-3, MAT)
    assert out.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            assert out[i, j] == float(phase_end(700.0, a[0, j], 150.0, dt[i, 0], 2e-3, MAT))


def test_layer_map_composes_the_phases():
    a, p, te, off, g = 3e-5, 170.0, 2.5, 25.5, 4e-3
    t = layer_map(900.0, a, p, te, off, g, MAT)
    assert t == phase_end(phase_end(900.0, a, p, te, g, MAT), a, 0.0, off, g, MAT)
    pre = pre_dwell_k(900.0, a, p, te, g, MAT, other_laser_s=3.0)
    post = post_exposure_k(900.0, a, p, te, g, MAT)
    assert pre == pytest.approx(phase_end(post, a, 0.0, 3.0 + MAT.recoat_s, g, MAT), rel=1e-15)
    slope, offset = layer_affine(a, p, te, off, g, MAT)
    assert slope * 900.0 + offset == pytest.approx(t, rel=1e-13)


# ---- inverse identification ------------------------------------------------------------------


@SETTINGS
@given(t0=st.floats(473.15, 1500.0), a=areas, p=powers, te=st.floats(0.0, 10.0), off=st.floats(10.5, 600.0), g=conductances)
def test_g_inversion_inverts_the_forward_map(t0, a, p, te, off, g):
    t1 = float(layer_map(t0, a, p, te, off, g, MAT))
    ident = g_from_ilt_pair(t0, t1, a, p, te, off, MAT)
    g_inv = float(ident.g_w_per_k)
    # The forward map is only weakly sensitive to G in corners (an element that relaxes to the
    # plate within the layer): there the pair carries no information and may have no solution
    # within rounding. Skip those, but not silently everywhere: require a usable sensitivity.
    sens = abs(float(layer_map(t0, a, p, te, off, g * (1 + 1e-6), MAT)) - t1) / 1e-6  # |dT/dlnG|
    assume(sens > 1e-9 * t1)
    assert math.isfinite(g_inv), ident.reason
    # Exact inverse of the forward map...
    assert float(layer_map(t0, a, p, te, off, g_inv, MAT)) == pytest.approx(t1, rel=1e-12, abs=1e-9)
    # ...and the true G where the root is unique: ILT_next above the plate temperature (then
    # the whole layer stayed above T_s, where T_next falls strictly with G; see g_from_ilt_pair).
    unique = t1 > MAT.plate_temperature_k
    event("unique root (ILT_next > T_s)" if unique else "ILT_next <= T_s")
    if unique:
        tol = 1e-6 + 1e-12 * t1 / sens
        assert abs(math.log(g_inv / g)) <= tol
        assert not bool(ident.ambiguous)
    else:
        assert g_inv <= g * (1 + 1e-6) or not bool(ident.ambiguous)


@SETTINGS
@given(t0=st.floats(600.0, 1500.0), a=log_uniform(1e-5, 1e-3), p=st.floats(140.0, 200.0), off=st.floats(10.5, 60.0),
       g=log_uniform(1e-4, 3e-2))
def test_g_inversion_recovers_g_in_the_process_range(t0, a, p, off, g):
    # Exposure from the area as the slicer computes it (hatch 0.1 mm, 800 mm/s).
    te = a / (1e-4 * 0.8)
    t1 = float(layer_map(t0, a, p, te, off, g, MAT))
    assume(t1 > MAT.plate_temperature_k + 1.0)
    ident = g_from_ilt_pair(t0, t1, a, p, te, off, MAT)
    assert float(ident.g_w_per_k) == pytest.approx(g, rel=1e-8)
    assert not bool(ident.ambiguous)


def test_g_inversion_vectorised_and_reports_no_solution():
    rng = np.random.default_rng(3)
    n = 1000
    a = np.exp(rng.uniform(np.log(1e-5), np.log(5e-4), n))
    g = np.exp(rng.uniform(np.log(1e-4), np.log(1e-1), n))
    t0 = rng.uniform(700, 1200, n)
    te = a / 8e-5
    t1 = layer_map(t0, a, 150.0, te, 25.5, g, MAT)
    t1[10] = 5000.0  # hotter than the laser can make it
    t1[20] = 400.0  # below the plate: no conductance explains it
    t1[30] = np.nan
    ident = g_from_ilt_pair(t0, t1, a, 150.0, te, 25.5, MAT)
    ok = np.ones(n, dtype=bool)
    ok[[10, 20, 30]] = False
    # Above the plate temperature the root is unique: the true G comes back.
    unique = ok & (t1 > MAT.plate_temperature_k)
    assert unique.sum() > 500
    np.testing.assert_allclose(ident.g_w_per_k[unique], g[unique], rtol=1e-8)
    assert not ident.ambiguous[unique].any()
    # Below it (element relaxed within the layer) the pair is reproduced; a second root is flagged.
    low = ok & ~unique
    assert low.sum() > 50
    np.testing.assert_allclose(layer_map(t0[low], a[low], 150.0, te[low], 25.5, ident.g_w_per_k[low], MAT), t1[low], rtol=1e-12)
    wrong_root = low & ~np.isclose(ident.g_w_per_k, g, rtol=1e-6)
    assert ident.ambiguous[wrong_root].all()
    assert (ident.g_w_per_k[wrong_root] < g[wrong_root]).all()
    assert np.isnan(ident.g_w_per_k[[10, 20, 30]]).all()
    assert "above" in ident.reason[10] and "G -> 0" in ident.reason[10]
    assert "below" in ident.reason[20]
    assert "missing" in ident.reason[30]
    assert (ident.reason[ok] == "").all()


def test_g_inversion_finds_roots_below_plate_temperature():
    # Early layers of a tiny section: the ILT dips below T_s and the map is not monotone in G.
    a, te = 2.6e-7, 0.003
    t0, g = 472.8, 0.08
    t1 = float(layer_map(t0, a, 150.0, te, 25.5, g, MAT))
    ident = g_from_ilt_pair(t0, t1, a, 150.0, te, 25.5, MAT)
    assert math.isfinite(float(ident.g_w_per_k))
    assert float(layer_map(t0, a, 150.0, te, 25.5, float(ident.g_w_per_k), MAT)) == pytest.approx(t1, abs=1e-9)


# ---- the dwell to T_ref ----------------------------------------------------------------------


@SETTINGS
@given(t_pre=st.floats(600.0, 2000.0), t_ref=st.floats(500.0, 1500.0), a=areas, g=conductances)
def test_idt_to_cool_is_exact(t_pre, t_ref, a, g):
    d = idt_to_cool(t_pre, t_ref, a, g, MAT)
    t_inf = float(off_asymptote_k(a, g, MAT))
    if t_pre <= t_ref:
        assert d == 0.0
    elif t_ref <= t_inf:
        assert d == math.inf
        assert "asymptote" in idt_reason(t_pre, t_ref, a, g, MAT).item()
    else:
        assert d > 0
        assert float(phase_end(t_pre, a, 0.0, d, g, MAT)) == pytest.approx(t_ref, rel=1e-10)
        assert idt_reason(t_pre, t_ref, a, g, MAT).item() == ""


def test_idt_to_cool_arrays_and_nan():
    out = idt_to_cool(np.array([900.0, 800.0, np.nan]), 850.0, 1e-4, 2e-3, MAT)
    assert out[0] > 0 and out[1] == 0.0 and np.isnan(out[2])


# ---- simulation ------------------------------------------------------------------------------


def test_simulate_is_the_layer_map_iterated_over_parts():
    rng = np.random.default_rng(0)
    n, parts = 50, 3
    a = rng.uniform(1e-5, 3e-4, (n, parts))
    p = rng.uniform(140, 200, (n, parts))
    te = a / 8e-5
    idt = rng.uniform(0, 20, (n, 1))  # plate-wide dwell
    other = rng.uniform(0, 4, (n, parts))
    g = rng.uniform(1e-3, 5e-3, (n, parts))
    tr = simulate(473.15, a, p, te, idt, g, MAT, other_laser_s=other)
    t = np.full(parts, 473.15)
    for k in range(n):
        np.testing.assert_allclose(tr.ilt_k[k], t, rtol=1e-12)
        pre = pre_dwell_k(t, a[k], p[k], te[k], g[k], MAT, other_laser_s=other[k])
        np.testing.assert_allclose(tr.pre_dwell_k[k], pre, rtol=1e-12)
        t = layer_map(t, a[k], p[k], te[k], other[k] + MAT.recoat_s + idt[k], g[k], MAT)
        np.testing.assert_allclose(tr.end_k[k], t, rtol=1e-12)


def test_simulate_cooled_waits_for_the_slowest_part():
    rng = np.random.default_rng(1)
    n, parts = 200, 2
    a = np.column_stack([np.linspace(1e-5, 3e-4, n), np.linspace(2e-5, 1e-4, n)])
    te = a / 8e-5
    other = te[:, ::-1]
    g = np.full((n, parts), 2e-3)
    t_ref = 923.15
    cool = simulate_cooled(473.15, a, 150.0, te, g, t_ref, MAT, other_laser_s=other, max_idt_s=600.0)
    need = idt_to_cool(cool.pre_dwell_k, t_ref, a, g, MAT)
    np.testing.assert_allclose(cool.idt_needed_s, need, rtol=1e-12)
    np.testing.assert_allclose(cool.plate_idt_s, np.minimum(need.max(axis=1), 600.0), rtol=1e-12)
    assert (cool.end_k <= t_ref * (1 + 1e-12)).all() or (cool.plate_idt_s == 600.0).any()
    assert cool.plate_idt_s.sum() > 0
    # The step after the dwell is the off phase of phase_end.
    k = int(np.argmax(cool.plate_idt_s))
    np.testing.assert_allclose(cool.end_k[k], phase_end(cool.pre_dwell_k[k], a[k], 0.0, cool.plate_idt_s[k], g[k], MAT), rtol=1e-12)
    _ = rng


# ---- numpy and CasADi agree ------------------------------------------------------------------


def test_casadi_sx_and_numpy_agree():
    t0, a, p, dt, g = (ca.SX.sym(n) for n in ("t0", "a", "p", "dt", "g"))
    fn = ca.Function("phase", [t0, a, p, dt, g], [phase_end(t0, a, p, dt, g, MAT)])
    rng = np.random.default_rng(2)
    for _ in range(200):
        args = (rng.uniform(300, 2000), math.exp(rng.uniform(math.log(1e-6), math.log(1e-3))), rng.uniform(0, 200),
                rng.choice([0.0, 1e-7, rng.uniform(0, 600)]), math.exp(rng.uniform(math.log(1e-4), 0.0)))
        assert float(fn(*args)) == pytest.approx(float(phase_end(*args, MAT)), rel=1e-13)


def test_casadi_mx_vector_with_numpy_arrays():
    n = 40
    rng = np.random.default_rng(4)
    a = rng.uniform(1e-5, 4e-4, n)
    te = a / 8e-5
    g = rng.uniform(1e-3, 5e-3, n)
    power = ca.MX.sym("P", n)
    idt = ca.MX.sym("idt", n)
    ilt = ca.MX.sym("ilt", n)
    nxt = layer_map(ilt, a, power, te, MAT.recoat_s + idt, g, MAT)
    fn = ca.Function("f", [ilt, power, idt], [nxt])
    P, D, T = rng.uniform(140, 200, n), rng.uniform(0, 30, n), rng.uniform(600, 1200, n)
    out = np.asarray(fn(T, P, D)).ravel()
    np.testing.assert_allclose(out, layer_map(T, a, P, te, MAT.recoat_s + D, g, MAT), rtol=1e-13)


def test_casadi_gradient_is_finite_at_zero_dwell():
    # phi's series branch guards 0/0: a zero dwell must not poison the NLP's derivatives.
    idt = ca.SX.sym("idt")
    t = layer_map(900.0, 1e-4, 150.0, 1.3, MAT.recoat_s + idt - MAT.recoat_s, 2e-3, MAT)
    jac = ca.Function("j", [idt], [ca.jacobian(t, idt)])
    d0 = float(jac(0.0))
    assert math.isfinite(d0)
    h = 1e-6
    fd = (float(layer_map(900.0, 1e-4, 150.0, 1.3, h, 2e-3, MAT)) - float(layer_map(900.0, 1e-4, 150.0, 1.3, 0.0, 2e-3, MAT))) / h
    assert d0 == pytest.approx(fd, rel=1e-4)


def test_conductance_model_in_casadi():
    area = ca.SX.sym("A")
    m = ConductanceModel.area(2e-8, 3e-3)
    fn = ca.Function("g", [area], [m.g_w_per_k(area)])
    assert float(fn(1e-4)) == pytest.approx(2e-8 / 1e-4 + 3e-3)
    c = ConductanceModel.constant(2e-3)
    assert float(ca.Function("g", [area], [c.g_w_per_k(area)])(1e-4)) == 2e-3


# ---- constants and the conductance model -----------------------------------------------------


def test_constants_from_config():
    mat = ThermalConstants.from_config(Config())
    assert mat == ThermalConstants()
    assert mat.heat_capacity_j_per_m2_k == pytest.approx(468.0 * 8000.0 * 0.0006)
    cfg = Config().replace("machine", recoat_s=8.0).replace("material", element_height_m=0.001)
    mat2 = ThermalConstants.from_config(cfg)
    assert mat2.recoat_s == 8.0 and mat2.element_height_m == 0.001
    assert mat.differences(mat2) and not mat.differences(mat)
    assert ThermalConstants.from_json_dict(json.loads(json.dumps(mat.to_json_dict()))) == mat


def test_conductance_model_json_round_trip_and_errors():
    for m in (ConductanceModel.constant(2e-3), ConductanceModel.area(-1e-9, 4e-3)):
        d = json.loads(json.dumps(m.to_json_dict()))
        assert ConductanceModel.from_json_dict(d) == m
        assert ConductanceModel.from_json_dict({"provisional": True, "model": d}) == m
    with pytest.raises(PlannerError, match="kind"):
        ConductanceModel.from_json_dict({"kind": "cubic"})
    with pytest.raises(PlannerError, match="model.beta"):
        ConductanceModel.from_json_dict({"kind": "area", "alpha": 1e-9})
    with pytest.raises(PlannerError, match="model.gamma"):
        ConductanceModel.from_json_dict({"kind": "constant", "gamma": "big"})


def test_area_model_values_and_floor():
    m = ConductanceModel.area(-1e-9, 4e-3)
    a = np.array([1e-7, 1e-6, 1e-4])
    np.testing.assert_allclose(m.g_w_per_k(a), -1e-9 / a + 4e-3)
    assert effective_g(m, a)[0] == 0.0 and effective_g(m, a)[2] > 0


def test_default_model_file_is_loadable():
    from importlib.resources import files

    data = json.loads(files("planner.thermal").joinpath("default_model.json").read_text(encoding="utf-8"))
    assert "virtual machine" in data["how_made"]  # how it was made: tests/test_default_model.py
    model = ConductanceModel.from_json_dict(data)
    assert model.g_w_per_k(1e-4) > 0
    assert ThermalConstants.from_json_dict(data["constants"]) == ThermalConstants.from_config(Config())
