"""The stack model's NLP (planner.ocp.stackproblem): its hand-assembled derivatives against
CasADi's automatic ones, and its plan against the exact model's simulation."""

from __future__ import annotations

import numpy as np
import pytest

from planner.config import Config
from planner.ocp.problem import Bounds, Weights
from planner.ocp import stackproblem as sp
from planner.thermal import stack as st
from planner.thermal.model import ThermalConstants

MAT = ThermalConstants.from_config(Config())
LAYOUT = st.StackLayout((0.15e-3, 0.45e-3, 1.2e-3))
PARAMS = st.StackParams(absorptivity=0.45, conductivity_w_per_m_k=22.0, powder_effusivity_w_s05_per_m2_k=350.0,
                        top_loss_w_per_m2_k=12.0, plate_conductivity_w_per_m_k=1.5, emissivity=0.3)
BOUNDS = Bounds(140.0, 200.0, 150.0, 600.0)


def plate(n_layers=(150, 120), t_ref=(800.0, 780.0), buffer=40) -> sp.StackPlate:
    """Two inverted frustums on one plate (the second shorter), scanned one after the other."""
    n = max(n_layers)
    systems, te, act = [], np.zeros((len(n_layers), n)), np.zeros((len(n_layers), n), bool)
    for j, m in enumerate(n_layers):
        side = (4.0 + 0.06 * np.arange(m) + j) * 1e-3
        stk = st.PartStack(side**2, 4 * side, np.full(m, 30e-6))
        systems.append(st.stack_system(stk, PARAMS, MAT, LAYOUT))
        te[j, :m] = stk.area_m2 / (1e-4 * 0.8)
        act[j, :m] = True
    other = np.zeros_like(te)
    if len(n_layers) > 1:
        other[0] = te[1]  # the second part's scan follows the first's
    return sp.StackPlate(systems, te, other, act, np.array(t_ref), buffer, MAT.recoat_s, 2.0)


def test_assembled_derivatives_are_casadis():
    """grad_f, jac_g and hess_lag (upper triangle) of StackProblem equal CasADi's own derivatives
    of its objective and constraints, at a random point of a two-part plate."""
    import casadi as ca

    pl = plate()
    n_p, n_l = pl.shape
    prob = sp.StackProblem(n_p, n_l, LAYOUT.n_nodes)
    ref = pl.simulate(np.full(pl.shape, 150.0), t_ref=True, max_idt_s=600.0)
    coef = sp.cell_coefficients(pl, ref, 140.0, 60.0, pl.pauses(np.full(pl.shape, 150.0)))
    rng = np.random.default_rng(5)
    w = sp.initial_guess(pl, ref, np.full(pl.shape, 150.0), BOUNDS)
    w = w + 0.01 * rng.standard_normal(w.size)
    # the parameter vector solve() would build, taken from a solve's own assembly
    captured = {}
    real = prob._solver

    def spy(limit, warm=False):
        s = real(limit, warm)

        class Wrap:
            def __call__(self, **kw):
                captured.update(kw)
                return s(**kw)

            def stats(self):
                return s.stats()
        return Wrap()

    prob._solver = spy
    prob.solve(pl, coef, BOUNDS, Weights(), np.array([ref.states_k[j][0] for j in range(n_p)]), w)
    p = np.asarray(captured["p"], float)
    nlp = prob._nlp
    x, pp = nlp["x"], nlp["p"]
    f, g = nlp["f"], nlp["g"]
    lam = ca.MX.sym("lam", g.numel())
    sigma = ca.MX.sym("sigma")
    auto = ca.Function("auto", [x, pp, sigma, lam],
                       [ca.gradient(f, x), ca.jacobian(g, x), ca.triu(ca.hessian(sigma * f + ca.dot(lam, g), x)[0])])
    lam_v = rng.standard_normal(g.numel())
    a_grad, a_jac, a_hess = (np.asarray(ca.DM(v).full()) for v in auto(w, p, 0.7, lam_v))
    opts = prob._opts
    _, h_grad = opts["grad_f"](w, p)
    _, h_jac = opts["jac_g"](w, p)
    h_hess = opts["hess_lag"](w, p, 0.7, lam_v)
    assert np.allclose(np.asarray(ca.DM(h_grad).full()).ravel(), a_grad.ravel(), rtol=1e-9, atol=1e-9)
    assert np.allclose(np.asarray(ca.DM(h_jac).full()), a_jac, rtol=1e-9, atol=1e-9)
    assert np.allclose(np.asarray(ca.DM(h_hess).full()), a_hess, rtol=1e-8, atol=1e-8)


def test_plan_is_the_exact_models_and_tracks():
    """The plan's ILT (the NLP's) is the exact simulation's to within the outer tolerance, on a
    plate of two parts; on one part alone every tracked layer the window can reach (not cold
    with the layer before at P_high) is within 1 %; no dwell after the last layer; the powers
    in the window."""
    for pl in (plate(), plate((150,), (800.0,))):
        sol = sp.plan_stack(pl, BOUNDS, Weights())
        assert sol["success"]
        assert sol["drift_k"] <= 1.0
        assert sol["idt_s"][-1] == 0.0
        assert np.all((sol["power_w"] >= 140.0 - 1e-9) & (sol["power_w"] <= 200.0 + 1e-9))
    exact = sol["traj"].ilt_k.T
    rel = (exact - pl.t_ref_k[:, None]) / pl.t_ref_k[:, None]
    cold_at_high = np.zeros_like(pl.active)
    cold_at_high[:, 1:] = (sol["power_w"][:, :-1] >= 200.0 - 1e-6) & (rel[:, 1:] < 0)
    tracked = pl.active.copy()
    tracked[:, : pl.buffer_layers] = False
    reachable = tracked & ~cold_at_high
    assert reachable.sum() > 50
    assert np.all(np.abs(rel[reachable]) <= 0.01 + 1e-9)


def test_power_change_pauses():
    p = np.array([[150.0, 150.0], [150.0, 160.0], [150.0, 160.0], [140.0, 160.0]])
    assert st.power_change_pauses(p, 2.0).tolist() == [0.0, 2.0, 0.0, 2.0]
    act = np.array([[True, True], [True, False], [True, False], [True, False]])
    assert st.power_change_pauses(p, 2.0, act).tolist() == [0.0, 0.0, 0.0, 2.0]
    with pytest.raises(Exception):
        st.power_change_pauses(np.zeros((2, 2)), 2.0, np.zeros((3, 2), bool))
