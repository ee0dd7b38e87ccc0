"""The stack model's NLP (planner.ocp.stackproblem): its hand-assembled derivatives against
CasADi's automatic ones, and its plan against the exact model's simulation."""

from __future__ import annotations

import numpy as np
import pytest

from planner.config import Config
from planner.ocp.problem import Bounds, Weights
from planner.ocp import stackproblem as sp
from planner.thermal import stack as st
from planner.thermal.constants import ThermalConstants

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


def plain_nlp(pl: sp.StackPlate, coef: np.ndarray, x0: np.ndarray, weights: Weights):
    """The stack NLP written plainly in CasADi SX, cell by cell, from the module's objective and
    the layer-map coefficients: (z, f, g) in StackProblem's scaled decisions (powers part-major,
    dwells, then each part's states layer by layer), g in kelvin."""
    import casadi as ca

    from planner.ocp.problem import DPOWER_UNIT_W, ENERGY_UNIT_J, IDT_SCALE_S, T_SCALE_K, TRACK_UNIT

    n_p, n_l = pl.shape
    nn = pl.n_nodes
    su, sd = ca.SX.sym("u", n_p, n_l), ca.SX.sym("d", n_l)
    sx = [ca.SX.sym(f"x{q}", nn, n_l - 1) for q in range(n_p)]
    P, tau, X = 140.0 + 60.0 * su, IDT_SCALE_S * sd, [T_SCALE_K * v for v in sx]
    f, g = 0, []
    c = coef.reshape(-1, n_p, n_l - 1)
    for q in range(n_p):
        x = ca.DM(x0[q])
        for k in range(n_l - 1):
            cc = c[:, q, k]
            B = ca.reshape(ca.DM(cc[: nn * nn]), nn, nn)
            b0, bu = cc[nn * nn: nn * nn + nn] * T_SCALE_K, cc[nn * nn + nn: nn * nn + 2 * nn] * T_SCALE_K
            o = nn * nn + 2 * nn
            V = ca.reshape(ca.DM(cc[o: o + nn * nn]), nn, nn)
            rate = cc[o + nn * nn: o + nn * nn + nn] / IDT_SCALE_S
            x_inf = cc[o + nn * nn + nn:] * T_SCALE_K
            modal = ca.mtimes(B, x) + b0 + bu * (P[q, k] - 140.0) / 60.0  # W (pre-dwell state - x_inf)
            g.append(x_inf + ca.mtimes(V, ca.exp(-rate * tau[k]) * modal) - X[q][:, k])
            x = X[q][:, k]
            if pl.active[q, k + 1]:
                err = (x[0] - pl.t_ref_k[q]) / pl.t_ref_k[q] / TRACK_UNIT
                f += weights.track * (err**2 if k + 1 >= pl.buffer_layers else ca.fmax(err, 0) ** 2)
                if pl.active[q, k]:
                    f += weights.dpower * ((P[q, k + 1] - P[q, k]) / DPOWER_UNIT_W) ** 2
        f += weights.energy * sum(P[q, k] * pl.exposure_s[q, k] for k in np.nonzero(pl.active[q])[0]) / ENERGY_UNIT_J
    f += weights.idt * ca.sum1(tau)
    z = ca.vertcat(ca.vec(su.T), sd, *[ca.vec(v) for v in sx])
    return z, f, ca.vertcat(*g)


def capture_solver_args(prob: sp.StackProblem) -> dict:
    """The arguments StackProblem.solve hands IPOPT (p, lbx, ubx, x0...), kept in the returned
    dict by every later solve of ``prob``."""
    captured = {}
    real = prob._solver

    def spy(*args, **kwargs):
        s = real(*args, **kwargs)

        class Wrap:
            def __call__(self, **kw):
                captured.update(kw)
                return s(**kw)

            def stats(self):
                return s.stats()
        return Wrap()

    prob._solver = spy
    return captured


def test_assembled_derivatives_are_casadis():
    """StackProblem's objective, defects, grad_f, jac_g and hess_lag (upper triangle), evaluated
    in numpy, equal CasADi's own derivatives of the plain formulation (:func:`plain_nlp`) at a
    random point of a two-part plate whose second part stops early, with a buffer."""
    import casadi as ca

    from planner.ocp.problem import T_SCALE_K

    pl = plate((40, 31), (800.0, 780.0), buffer=10)
    n_p, n_l = pl.shape
    weights = Weights()
    prob = sp.StackProblem(n_p, n_l, LAYOUT.n_nodes)
    ref = pl.simulate(np.full(pl.shape, 150.0), t_ref=True, max_idt_s=600.0)
    coef = sp.cell_coefficients(pl, ref, 140.0, 60.0, pl.pauses(np.full(pl.shape, 150.0)))
    x0 = np.array([ref.states_k[j][0] for j in range(n_p)])
    rng = np.random.default_rng(5)
    w = sp.initial_guess(pl, ref, np.full(pl.shape, 150.0), BOUNDS)
    w = w + 0.01 * rng.standard_normal(w.size)
    # the parameter vector solve() would build, taken from a solve's own assembly
    captured = capture_solver_args(prob)
    prob.solve(pl, coef, BOUNDS, weights, x0, w)
    p = np.asarray(captured["p"], float)
    z, f, g = plain_nlp(pl, coef, x0, weights)
    g = g / T_SCALE_K  # StackProblem's defects are scaled
    lam = ca.SX.sym("lam", g.numel())
    sigma = ca.SX.sym("sigma")
    auto = ca.Function("auto", [z, sigma, lam], [f, g, ca.gradient(f, z), ca.jacobian(g, z),
                                                  ca.triu(ca.hessian(sigma * f + ca.dot(lam, g), z)[0])])
    lam_v = rng.standard_normal(g.numel())
    a_f, a_g, a_grad, a_jac, a_hess = (np.asarray(ca.DM(v).full()) for v in auto(w, 0.7, lam_v))
    opts = prob._opts
    h_f, h_grad = opts["grad_f"](w, p)
    h_g, h_jac = opts["jac_g"](w, p)
    h_hess = opts["hess_lag"](w, p, 0.7, lam_v)
    nlp = ca.Function("nlp", [prob._nlp["x"], prob._nlp["p"]], [prob._nlp["f"], prob._nlp["g"]])(w, p)
    for mine in (h_f, nlp[0]):
        assert float(mine) == pytest.approx(float(a_f.ravel()[0]), rel=1e-12)
    for mine in (h_g, nlp[1]):
        assert np.allclose(np.asarray(ca.DM(mine).full()).ravel(), a_g.ravel(), rtol=1e-10, atol=1e-12)
    assert np.allclose(np.asarray(ca.DM(h_grad).full()).ravel(), a_grad.ravel(), rtol=1e-9, atol=1e-9)
    assert np.allclose(np.asarray(ca.DM(h_jac).full()), a_jac, rtol=1e-9, atol=1e-9)
    assert np.allclose(np.asarray(ca.DM(h_hess).full()), a_hess, rtol=1e-8, atol=1e-8)
    # the sparsities IPOPT is given hold every nonzero of CasADi's
    for mine, auto_v in ((h_jac, a_jac), (h_hess, a_hess)):
        pattern = np.zeros(auto_v.shape, bool)
        sp_ = ca.DM(mine).sparsity()
        r, c = sp_.get_triplet()
        pattern[r, c] = True
        assert not np.any((auto_v != 0) & ~pattern)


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


def test_optimum_is_a_plain_casadi_formulations():
    """StackProblem (derivatives assembled in numpy over the cells, the plan's IPOPT options)
    ends where IPOPT ends on the same NLP written plainly in CasADi from the module's objective
    and the same layer-map coefficients, with CasADi's own derivatives and default options: a
    two-part plate whose second part stops early (idle cells), with a buffer."""
    import casadi as ca

    from planner.ocp.problem import IDT_SCALE_S, T_SCALE_K

    pl = plate((30, 24), (600.0, 590.0), buffer=8)
    n_p, n_l = pl.shape
    nn = LAYOUT.n_nodes
    weights = Weights()
    power = np.full(pl.shape, 150.0)
    ref = pl.simulate(power, t_ref=True, max_idt_s=600.0)
    coef = sp.cell_coefficients(pl, ref, 140.0, 60.0, pl.pauses(power))
    x0 = np.array([ref.states_k[j][0] for j in range(n_p)])
    w0 = sp.initial_guess(pl, ref, power, BOUNDS)
    mine = sp.StackProblem(n_p, n_l, nn).solve(pl, coef, BOUNDS, weights, x0, w0)
    assert mine["success"]

    # The plain NLP in physical powers [W], dwells [s] and node temperatures [K], of decisions
    # scaled to O(1) as IPOPT needs them.
    z, f, g = plain_nlp(pl, coef, x0, weights)
    solver = ca.nlpsol("plain", "ipopt", {"x": z, "f": f, "g": g},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-10, "ipopt.sb": "yes"})
    n_u = n_p * n_l
    lb = np.concatenate([np.zeros(n_u), np.zeros(n_l), np.full(n_p * nn * (n_l - 1), 0.1)])
    ub = np.concatenate([np.ones(n_u), np.full(n_l, 600.0 / IDT_SCALE_S), np.full(n_p * nn * (n_l - 1), 3.0)])
    ub[n_u + n_l - 1] = 0.0
    idle = ~pl.active.ravel()
    lb[:n_u][idle] = ub[:n_u][idle] = (150.0 - 140.0) / 60.0
    res = solver(x0=np.clip(w0, lb, ub), lbx=lb, ubx=ub, lbg=0.0, ubg=0.0)
    assert solver.stats()["success"]
    plain = np.asarray(res["x"]).ravel()
    assert float(res["f"]) == pytest.approx(mine["objective"], rel=1e-9)
    w = mine["w"]
    # The same objective and dynamics: the plain NLP at StackProblem's solution.
    at_mine = ca.Function("at", [z], [f, g])(w)
    assert float(at_mine[0]) == pytest.approx(mine["objective"], rel=1e-10)
    assert np.max(np.abs(np.asarray(at_mine[1]))) < 1e-5  # K
    # The same optimum. This small hot plate is flat in its powers (solutions 0.5..1 W apart
    # differ by 1e-10 of the objective), so powers and states are held to that, the dwell tightly.
    on = pl.active.ravel()
    assert np.max(np.abs(60.0 * (w[:n_u] - plain[:n_u]))[on]) < 1.5  # W
    assert np.max(np.abs(IDT_SCALE_S * (w[n_u:n_u + n_l] - plain[n_u:n_u + n_l]))) < 1e-6  # s
    assert np.max(np.abs(T_SCALE_K * (w[n_u + n_l:] - plain[n_u + n_l:]))) < 0.2  # K


def test_switched_rule_holds_t_ref_where_its_power_is_inside_the_window():
    """StackPlate.switched (the plan's start): the same trajectory as the exact simulation of its
    own powers and dwells (a second path through simulate_plate, no pauses); after the buffer,
    wherever a part's power is strictly inside the window its temperature after the recoat is its
    T_ref; P_low in the buffer; the plate dwells only to cool a part to T_ref."""
    pl = plate()
    traj = pl.switched(BOUNDS)
    power = traj.power_w.T
    T = np.transpose
    again = st.simulate_plate(pl.systems, T(power), T(pl.exposure_s), T(pl.other_laser_s), pl.recoat_s, T(pl.active),
                              idt_s=traj.idt_s)
    on = pl.active.T
    assert np.allclose(traj.ilt_k[on], again.ilt_k[on], rtol=0, atol=1e-9)
    assert np.allclose(traj.pre_idt_k[on], again.pre_idt_k[on], rtol=0, atol=1e-9)
    assert np.all(power[:, : pl.buffer_layers][pl.active[:, : pl.buffer_layers]] == 140.0)
    inside = pl.active & (power > 140.0 + 1e-6) & (power < 200.0 - 1e-6)
    inside[:, : pl.buffer_layers] = False
    assert inside.sum() > 20
    pre = traj.pre_idt_k.T
    assert np.allclose(pre[inside], np.broadcast_to(pl.t_ref_k[:, None], pre.shape)[inside], rtol=0, atol=1e-6)
    excess = np.max(np.where(on, traj.pre_idt_k - pl.t_ref_k[None, :], -np.inf), axis=1)
    assert np.all(traj.idt_s[excess <= 1e-9] < 1e-6)  # no dwell where every part is at or below T_ref
    hot = excess > 1e-6
    assert hot.sum() > 20 and np.all(traj.idt_s[hot] > 0)
    # the dwell brings the hottest part to its T_ref: the next ILT, where every part goes on
    nxt = np.max(np.where(on[1:], traj.ilt_k[1:] - pl.t_ref_k[None, :], -np.inf), axis=1)
    same = np.all(on[1:] == on[:-1], axis=1)
    assert np.allclose(nxt[hot[:-1] & same], 0.0, atol=1e-6)


def test_estimated_multipliers_are_ipopts_at_its_optimum():
    """_Cells.duals at IPOPT's solution (the adjoint recursion and the reduced gradient) gives
    IPOPT's own multipliers of the defects, and of the powers and dwells on their bounds."""
    pl = plate((40, 31), (800.0, 780.0), buffer=10)
    n_p, n_l = pl.shape
    prob = sp.StackProblem(n_p, n_l, LAYOUT.n_nodes)
    power = np.full(pl.shape, 150.0)
    ref = pl.simulate(power, t_ref=True, max_idt_s=600.0)
    coef = sp.cell_coefficients(pl, ref, 140.0, 60.0, pl.pauses(power))
    x0 = np.array([ref.states_k[j][0] for j in range(n_p)])
    captured = capture_solver_args(prob)
    sol = prob.solve(pl, coef, BOUNDS, Weights(), x0, sp.initial_guess(pl, ref, power, BOUNDS))
    assert sol["success"]
    p, lbx, ubx = (np.asarray(captured[k], float) for k in ("p", "lbx", "ubx"))
    w = np.clip(sol["w"], lbx, ubx)
    lam_g, lam_x = prob._cells_eval.duals(w, p, lbx, ubx)
    scale = np.max(np.abs(sol["lam_g"]))
    assert np.max(np.abs(lam_g - sol["lam_g"])) < 1e-5 * scale
    n_ud = prob.n_u + prob.n_d
    bound = (np.abs(sol["lam_x"][:n_ud]) > 1e-3 * scale) & (lbx[:n_ud] < ubx[:n_ud])
    assert bound.sum() > 10
    assert np.allclose(lam_x[:n_ud][bound], sol["lam_x"][:n_ud][bound], rtol=1e-3, atol=1e-6 * scale)


def _plain_objective(pl: sp.StackPlate, traj: st.PlateTrajectory, power_w) -> float:
    """The module's objective written plainly (plain_nlp's f) at a plan and its trajectory."""
    import casadi as ca

    x0 = np.array([s[0] for s in traj.states_k])
    n_p = pl.shape[0]
    z, f, _ = plain_nlp(pl, np.zeros((sp._n_coef(pl.n_nodes), n_p * (pl.shape[1] - 1))), x0, Weights())
    return float(ca.Function("f", [z], [f])(sp.initial_guess(pl, traj, power_w, BOUNDS)))


def test_unsettled_solves_keep_the_plan_best_on_the_exact_model(monkeypatch):
    """Where the outer solves stop before they settle, the plan kept is the one of least
    objective on the exact model (the plain formulation's objective at each solve's plan and its
    exact simulation), not merely the last; a settled loop keeps its last plan."""
    pl = plate()
    plans = []
    real = sp.StackProblem.solve

    def spy(self, *args, **kw):
        res = real(self, *args, **kw)
        plans.append((res["power_w"].copy(), res["idt_s"].copy()))
        return res

    monkeypatch.setattr(sp.StackProblem, "solve", spy)
    sol = sp.plan_stack(pl, BOUNDS, Weights(), max_outer=3, tol_k=1e-9)  # tol_k: never settles
    assert sol["outer"] == len(plans) == 3
    exact = [_plain_objective(pl, pl.simulate(p, idt_s=d), p) for p, d in plans]
    best = int(np.argmin(exact))
    assert sol["kept"] == best + 1
    np.testing.assert_array_equal(sol["power_w"], plans[best][0])
    assert _plain_objective(pl, sol["traj"], sol["power_w"]) == pytest.approx(exact[best], rel=1e-12)
    plans.clear()
    settled = sp.plan_stack(pl, BOUNDS, Weights())
    assert settled["kept"] == settled["outer"] == len(plans)
    np.testing.assert_array_equal(settled["power_w"], plans[-1][0])


def test_a_cold_solve_that_the_adaptive_barrier_does_not_finish_is_solved_with_the_monotone_one(monkeypatch):
    """A cold solve stopped at ADAPTIVE_COLD_MAX_ITER is solved again cold with IPOPT's monotone
    barrier rule, to the same optimum; its iterations count both solves."""
    pl = plate((150,), (800.0,))
    coef = sp.cell_coefficients(pl, pl.switched(BOUNDS), BOUNDS.power_min_w, BOUNDS.power_max_w - BOUNDS.power_min_w)
    prob = sp.StackProblem(*pl.shape, pl.n_nodes)
    ref = pl.switched(BOUNDS)
    x0 = np.array([ref.states_k[0][0]])
    w0 = sp.initial_guess(pl, ref, ref.power_w.T, BOUNDS)
    free = prob.solve(pl, coef, BOUNDS, Weights(), x0, w0)
    assert free["success"] and free["iterations"] > 3
    asked = []
    real = sp.StackProblem._solver

    def spy(self, time_limit_s, warm=None, max_iter=None, barrier="adaptive"):
        asked.append((warm, max_iter, barrier))
        return real(self, time_limit_s, warm, max_iter, barrier)

    monkeypatch.setattr(sp.StackProblem, "_solver", spy)
    monkeypatch.setattr(sp, "ADAPTIVE_COLD_MAX_ITER", 3)
    capped = prob.solve(pl, coef, BOUNDS, Weights(), x0, w0)
    assert asked == [(None, 3, "adaptive"), (None, None, "monotone")]
    assert capped["success"]
    assert capped["objective"] == pytest.approx(free["objective"], rel=1e-7)
    # the objective is flat in the powers to ~1e-9 over a few tenths of a watt (as in the plain test)
    np.testing.assert_allclose(capped["power_w"], free["power_w"], atol=0.5)
    np.testing.assert_allclose(capped["idt_s"], free["idt_s"], atol=1e-3)
    mono_only = prob._solver(None, barrier="monotone").stats()["iter_count"]
    assert capped["iterations"] == 3 + mono_only
