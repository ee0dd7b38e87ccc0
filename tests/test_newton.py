"""planner.ocp.newton: the MPC's warm-started active-set Newton method against IPOPT.

The reference is IPOPT on the same NLP from its own cold start (an independent method), and
the objective is re-evaluated by single shooting in numpy (tests/test_ocp.py's
objective_numpy), so a "solution" that is not feasible or not optimal cannot pass.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from planner.ocp.newton import ActiveSetNewton
from planner.ocp.problem import Bounds, PlateData, PlateProblem, Weights
from planner.thermal.constants import ThermalConstants

MAT = ThermalConstants()
N = 40
LO, HI = 140.0, 200.0


def plate(n_parts: int, t_ref: float, ilt0: float, gamma_scale: float, buffer: int = 0) -> PlateData:
    """A window-like plate: parts of growing and shrinking area, exposed one after another."""
    z = np.arange(N)
    areas = [40 + 6.0 * z, 60 + 4.0 * z][:n_parts]
    area = np.array(areas) * 1e-6
    te = area * 1e6 * 10 / 800  # 10 mm of scan per mm^2 at 800 mm/s
    other = te.sum(axis=0, keepdims=True) - te
    gamma = gamma_scale * np.array([0.004, 0.003][:n_parts])[:, None] * np.ones_like(area)
    return PlateData(area, te, other, gamma, np.ones_like(area, bool), np.full(n_parts, t_ref),
                     np.full(n_parts, ilt0), buffer)


BOUNDS = Bounds(LO, HI, 150.0, 120.0, no_first_dwell=True)


@pytest.fixture(scope="module", params=[1, 2], ids=["one part", "two parts"])
def solved(request):
    """(problem, Newton solver, base data, IPOPT's solution there) per plate size."""
    n_p = request.param
    prob = PlateProblem(n_p, N, MAT, LO, HI)
    data = plate(n_p, 900.0, 880.0, 1.0)
    sol = prob.solve(data, BOUNDS, Weights())
    assert sol.success
    return prob, ActiveSetNewton(prob), data, sol


def _newton(prob, nw, data, start):
    space = prob.decision_space(data, BOUNDS)
    p = prob._parameters(data, Weights(), space.smooth, space.coefficients)
    return nw.solve(start.x, start.lam_g, p, space.lbx, space.ubx)


def _numpy_objective(prob, data, x):
    """The objective of decisions x by single shooting from data's start, in numpy."""
    from test_ocp import objective_numpy

    n_p = data.shape[0]
    power = LO + (HI - LO) * x[: n_p * N].reshape(n_p, N)
    idt = 10.0 * x[n_p * N: n_p * N + N]
    total = 0.0
    for i in range(n_p):  # objective_numpy is per part; the dwell term is the plate's, once
        one = PlateData(*(np.asarray(v)[i: i + 1] for v in (data.area_m2, data.exposure_s, data.other_laser_s,
                                                            data.g_w_per_k, data.active, data.t_ref_k,
                                                            data.ilt0_k)), data.buffer_layers)
        w = Weights() if i == 0 else Weights(idt=0.0)
        total += objective_numpy(one, w, power[i: i + 1], idt)
    return total


def _check_same_optimum(prob, data, res, ref):
    """res (Newton) is IPOPT's optimum ref, feasible, within bounds, with consistent multipliers."""
    assert res.f == pytest.approx(ref.objective, rel=1e-6, abs=1e-6)
    # the defects are up to 1e-7 of 1000 K per layer (newton.PRIMAL_TOL): the re-simulated
    # objective agreed to 1.6e-7 (relative) in the worst example seen
    assert _numpy_objective(prob, data, res.x) == pytest.approx(res.f, rel=1e-6, abs=1e-6)
    n_p = data.shape[0]
    space = prob.decision_space(data, BOUNDS)
    # Powers and dwells agree to 2e-3 (0.12 W, 0.02 s). Where Newton sits on a bound, IPOPT's
    # interior point may stay off it by its complementarity over the bound's multiplier (a last
    # layer's power that only its energy pushes down, x z ~ 4e-7 in one example); there the two
    # must agree in what the offset costs to first order, |lam| |dx|, against the objective.
    k = n_p * N + N
    dx = np.abs(res.x[:k] - ref.x[:k])
    on_bound = (res.x[:k] <= space.lbx[:k] + 1e-12) | (res.x[:k] >= space.ubx[:k] - 1e-12)
    assert np.all((dx <= 2e-3) | (on_bound & (np.abs(res.lam_x[:k]) * dx <= 1e-7 * max(1.0, abs(ref.objective))))), (
        f"largest difference {dx.max():.3g} at {int(dx.argmax())}")
    assert np.all(res.x >= space.lbx) and np.all(res.x <= space.ubx)
    at_lo, at_hi = res.x <= space.lbx + 1e-12, res.x >= space.ubx - 1e-12
    assert np.all(res.lam_x[at_lo & ~at_hi] <= 1e-12) and np.all(res.lam_x[at_hi & ~at_lo] >= -1e-12)
    assert np.all(res.lam_x[~at_lo & ~at_hi] == 0.0)
    # dwell only where a part's power sits at P_low (the plate waits for the one that needs it;
    # the last layer moves no tracked ILT)
    power = LO + (HI - LO) * res.x[: n_p * N].reshape(n_p, N)
    dwell = 10.0 * res.x[n_p * N: n_p * N + N] > 1e-6
    assert np.all(power[:, :-1].min(axis=0)[dwell[:-1]] <= LO + 1e-6)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(dt_ref=st.floats(-2.0, 2.0), dt0=st.floats(-5.0, 5.0), dg=st.floats(-1.0, 1.0))
# Two parts: the first layer's power, at P_high with a multiplier just above C, was guessed held
# at P_low, and there (pushed up hard) at P_high again, every other iteration until max_iter;
# a bound is now guessed only for a variable on its side of the box (planner.ocp.newton).
@example(dt_ref=-2.0, dt0=2.0, dg=-1.0)
def test_from_a_neighbouring_solution_it_reaches_ipopts_optimum(solved, dt_ref, dt0, dg):
    """What the MPC sees from one layer to the next: the measured ILT, T_ref or the online
    model's G (here up to 2 %) moved a little. Newton converges, in a few iterations, to
    IPOPT's optimum."""
    prob, nw, base, start = solved
    scale = 1.0 + 0.02 * dg
    data = plate(base.shape[0], 900.0 + dt_ref, 880.0 + dt0, scale)
    ref = prob.solve(data, BOUNDS, Weights())  # IPOPT, cold
    assert ref.success
    res = _newton(prob, nw, data, start)
    assert res.success, res.status
    assert res.iterations <= 6
    _check_same_optimum(prob, data, res, ref)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(dt_ref=st.floats(-20.0, 20.0), dt0=st.floats(-100.0, 100.0), scale=st.floats(0.7, 1.3))
# Two parts: the second's last-layer power, on P_low in Newton's solution, 0.0022 above it in
# IPOPT's (see _check_same_optimum)
@example(dt_ref=0.0, dt0=100.0, scale=0.98828125)
def test_it_never_returns_a_wrong_solution(solved, dt_ref, dt0, scale):
    """Far from the start Newton (no globalisation) may fail; what it calls a solution is IPOPT's."""
    prob, nw, base, start = solved
    data = plate(base.shape[0], 900.0 + dt_ref, 880.0 + dt0, scale)
    res = _newton(prob, nw, data, start)
    if res.success:
        ref = prob.solve(data, BOUNDS, Weights())
        assert ref.success
        _check_same_optimum(prob, data, res, ref)
    else:
        assert res.status in ("max_iter", "singular KKT matrix", "not a minimum (negative curvature)", "not finite",
                              "a state left its bounds")


def test_a_start_it_cannot_converge_from_is_reported_and_ipopt_takes_over(solved):
    prob, _, base, start = solved
    data = plate(base.shape[0], 880.0, 1100.0, 1.3)
    nw = ActiveSetNewton(prob, max_iter=1)
    res = _newton(prob, nw, data, start)
    assert not res.success and res.status == "max_iter"
    ref = prob.solve(data, BOUNDS, Weights())
    sol = prob.solve(data, BOUNDS, Weights(), x0=start.x, lam_x0=start.lam_x, lam_g0=start.lam_g, newton=True)
    assert sol.success and (sol.solver == "newton" or sol.solver.startswith("ipopt (newton: "))
    assert sol.objective == pytest.approx(ref.objective, rel=1e-6)
    # the problem's own Newton (12 iterations) converges here; with one it cannot, and IPOPT solves
    prob._newton, kept = nw, prob._newton
    try:
        sol = prob.solve(data, BOUNDS, Weights(), x0=start.x, lam_x0=start.lam_x, lam_g0=start.lam_g, newton=True)
    finally:
        prob._newton = kept
    assert sol.success and sol.solver == "ipopt (newton: max_iter)"
    assert sol.objective == pytest.approx(ref.objective, rel=1e-6)


def test_non_finite_data_fails_cleanly(solved):
    prob, nw, base, start = solved
    space = prob.decision_space(base, BOUNDS)
    p = prob._parameters(base, Weights(), space.smooth, space.coefficients)
    p[:5] = np.nan
    res = nw.solve(start.x, start.lam_g, p, space.lbx, space.ubx)
    assert not res.success and res.status in ("not finite", "evaluation failed", "singular KKT matrix")


def test_the_kkt_band_is_narrow(solved):
    """The reordering makes the KKT matrix a band a few entries wide, whatever the horizon."""
    prob, nw, base, _ = solved
    n_p = base.shape[0]
    assert nw.n == prob.n_x + prob.n_g
    assert max(nw.lower, nw.upper) <= 3 * n_p + 1
    long = PlateProblem(n_p, 400, MAT, LO, HI)
    wide = ActiveSetNewton(long)
    assert (wide.lower, wide.upper) == (nw.lower, nw.upper)
