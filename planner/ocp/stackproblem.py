"""The feed-forward plan as a CasADi NLP over the layer-stack model (planner.thermal.stack).

Decisions for a plate of P parts and N plate layers: power u[p, k] in [0, 1] (P = P_low + (P_high -
P_low) u), one dwell d[k] >= 0 per layer for the plate (tau_idt = IDT_SCALE_S d), and the stack's
state X[p, k] (nn nodes, / T_SCALE_K) before layers k = 1..N-1 (multiple shooting: the layer maps
are equality constraints, so IPOPT's KKT system stays banded).

The layer map is the stack model's own (:func:`planner.thermal.stack.stack_maps` and
:func:`planner.thermal.stack.layer_maps`): affine up to the dwell, then the laser-off phase
``x_inf + V exp(-lambda tau) W (x_pre - x_inf)`` with the dwell as a decision. The top's radiation
and the powder's age make the exact model slightly nonlinear; the NLP takes both at a reference
trajectory, and :func:`plan_stack` iterates: solve, simulate the plan with the exact model
(:func:`planner.thermal.stack.simulate_plate`), take that as the next reference, until the NLP's
temperatures are the model's. The coefficients are parameters, so one built solver serves every
iteration and every plate of the same shape.

Objective (sums over cells or layers)::

    w_track  * sum_tracked ((ILT - T_ref) / T_ref / 1 %)^2            after the buffer
  + w_track  * sum_buffer max(0, (ILT - T_ref) / T_ref / 1 %)^2       in the buffer: no overheating
  + w_idt    * sum tau_idt [s]
  + w_energy * sum P tau_e [kJ]
  + w_dpower * sum ((P[k] - P[k-1]) / 10 W)^2
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from planner.errors import PlannerError
from planner.ocp.problem import DPOWER_UNIT_W, ENERGY_UNIT_J, IDT_SCALE_S, T_SCALE_K, TRACK_UNIT, Bounds, Weights
from planner.thermal import stack as st


@dataclass(frozen=True)
class StackPlate:
    """One plate for the stack NLP, arrays (n_parts, n_layers) unless said: exposure_s (own
    scan), other_laser_s (the rest of the layer's scan), active; t_ref_k (n_parts,); systems:
    the parts' :class:`planner.thermal.stack.StackSystem`, in the same order."""

    systems: list
    exposure_s: np.ndarray
    other_laser_s: np.ndarray
    active: np.ndarray
    t_ref_k: np.ndarray
    buffer_layers: int
    recoat_s: float
    controller_pause_s: float = 0.0

    def pauses(self, power_w) -> np.ndarray:
        """The machine's power-change pause before each layer [s] (N,) for powers (P, N) [W]."""
        return st.power_change_pauses(np.transpose(power_w), self.controller_pause_s, np.transpose(self.active))

    @property
    def shape(self) -> tuple[int, int]:
        return self.active.shape

    @property
    def n_nodes(self) -> int:
        return self.systems[0].n_nodes

    def simulate(self, power_w, idt_s=None, t_ref=False, max_idt_s=math.inf) -> st.PlateTrajectory:
        """The exact model's trajectory under a schedule (power (P, N) [W], dwell (N,) [s]), or in
        the cooling mode toward T_ref with ``t_ref=True``."""
        T = np.transpose
        return st.simulate_plate(self.systems, T(power_w), T(self.exposure_s), T(self.other_laser_s), self.recoat_s,
                                 T(self.active), idt_s=idt_s, t_ref_k=self.t_ref_k if t_ref else None, max_idt_s=max_idt_s,
                                 pause_s=self.pauses(power_w))


def _n_coef(nn: int) -> int:
    return 2 * nn * nn + 4 * nn


def cell_coefficients(plate: StackPlate, ref: st.PlateTrajectory, power_min_w: float, span_w: float,
                      pause_s=None) -> np.ndarray:
    """Each cell's scaled layer-map coefficients, (n_coef, P * (N - 1)), part-major, at the
    reference trajectory ``ref`` (radiation at its top temperatures, powder at its ages), with
    the machine's pause pause_s (N,) [s] before each layer's exposure (the reference plan's).

    Per cell, in the modes of its dwell (pre-dwell state = A x + c0 + cu u, scaled, and the dwell
    x_inf + V exp(-lambda d) W (pre - x_inf)): B = W A (nn x nn, column-major), b0 = W (c0 -
    x_inf), bu = W cu, V (column-major), lambda * IDT_SCALE_S, x_inf (scaled); the cell's next
    state is x_inf + V exp(-lambda d) (B x + b0 + bu u). A cell without a layer keeps its state
    (B = V = I, the rest 0).
    """
    n_p, n_l = plate.shape
    nn = plate.n_nodes
    out = np.zeros((_n_coef(nn), n_p, n_l - 1))
    eye = np.eye(nn)
    for j, system in enumerate(plate.systems):
        n_own = len(system)
        top = ref.states_k[j][:n_own, 0]
        maps = st.stack_maps(system, top, ref.fused_at_s[:n_own])
        pause = 0.0 if pause_s is None else np.asarray(pause_s, float)[:n_own]
        lm = st.layer_maps(maps, plate.exposure_s[j, :n_own], plate.other_laser_s[j, :n_own] + plate.recoat_s, 0.0, pause)
        k = min(n_own, n_l - 1)
        W, x_inf = maps.modes_w[:k], maps.x_inf_k[:k] / T_SCALE_K
        c0 = (lm.pre_offset_k[:k] + power_min_w * lm.pre_gain_k_per_w[:k]) / T_SCALE_K
        blocks = [
            (W @ lm.pre[:k]).transpose(0, 2, 1).reshape(k, -1),  # column-major
            (W @ (c0 - x_inf)[..., None])[..., 0],
            (W @ (lm.pre_gain_k_per_w[:k] * span_w / T_SCALE_K)[..., None])[..., 0],
            maps.modes_v[:k].transpose(0, 2, 1).reshape(k, -1),
            maps.rates_per_s[:k] * IDT_SCALE_S,
            x_inf,
        ]
        col = np.concatenate(blocks, axis=1)  # (k, n_coef)
        idle = np.concatenate([eye.ravel(order="F"), np.zeros(2 * nn), eye.ravel(order="F"), np.zeros(2 * nn)])
        full = np.tile(idle, (n_l - 1, 1))
        on = plate.active[j, :k]
        full[:k][on] = col[on]
        out[:, j, :] = full.T
    return out.reshape(_n_coef(nn), -1)


@lru_cache(maxsize=4)
def _cell_functions(nn: int):
    """One cell's next state (scaled) from its state x (nn), power u, dwell d and coefficients c
    (:func:`cell_coefficients`), its derivatives, and lam^T times its second derivatives.

    The cell is affine in x and u; only the dwell enters through exp(-lambda d), so the only
    second derivatives are d-d, d-x and d-u (checked here, once, on CasADi's AD). In the modes
    of the dwell (B = W A) a cell takes ~300 operations with its Jacobian, not ~560.
    """
    import casadi as ca

    x = ca.SX.sym("x", nn)
    u, d = ca.SX.sym("u"), ca.SX.sym("d")
    c = ca.SX.sym("c", _n_coef(nn))
    lam = ca.SX.sym("lam", nn)
    i = 0

    def take(m):
        nonlocal i
        v = c[i: i + m]
        i += m
        return v

    B = ca.reshape(take(nn * nn), nn, nn)
    b0, bu = take(nn), take(nn)
    V = ca.reshape(take(nn * nn), nn, nn)
    rate, x_inf = take(nn), take(nn)
    nxt = x_inf + ca.mtimes(V, ca.exp(-rate * d) * (ca.mtimes(B, x) + b0 + bu * u))
    z = ca.vertcat(x, u, d)
    jac = ca.jacobian(nxt, z)
    hess = ca.hessian(ca.dot(lam, nxt), z)[0]
    for a in range(nn + 1):
        for b in range(nn + 1):
            if hess.sparsity().has_nz(a, b) and not hess[a, b].is_zero():
                raise AssertionError("stack cell: a second derivative other than in the dwell")
    return {
        "nxt": ca.Function("cell_nxt", [x, u, d, c], [nxt]),
        "jac": ca.Function("cell_jac", [x, u, d, c], [nxt, ca.reshape(jac[:, :nn], -1, 1), jac[:, nn], jac[:, nn + 1]]),
        "hess": ca.Function("cell_hess", [x, u, d, c, lam], [hess[nn + 1, nn + 1], hess[:nn, nn + 1], hess[nn, nn + 1]]),
    }


# Cells per SX block function: CasADi's map over single cells spent more on each call than on
# its ~500 operations; blocks of cells are one SX function each (planner.ocp.problem does the same).
_CELL_BLOCK = 32


@lru_cache(maxsize=16)
def _cell_block(fn):
    """``fn`` (one cell's, columns per argument) over _CELL_BLOCK cells as one SX function."""
    import casadi as ca

    ins = [ca.SX.sym(fn.name_in(k), fn.size1_in(k), _CELL_BLOCK * fn.size2_in(k)) for k in range(fn.n_in())]
    outs = fn.map(_CELL_BLOCK)(*ins)
    return ca.Function(f"{fn.name()}_block", ins, list(outs) if isinstance(outs, (list, tuple)) else [outs])


def _over_cells(fn, args, n_cells: int) -> list:
    """``fn`` mapped over n_cells cells (arguments and results one column per cell, MX), in
    blocks of _CELL_BLOCK cells (the last padded with zeros, which every cell function takes)."""
    import casadi as ca

    n_blocks = -(-n_cells // _CELL_BLOCK)
    pad = n_blocks * _CELL_BLOCK - n_cells
    padded = [ca.horzcat(a, ca.DM.zeros(a.size1(), pad)) if pad else a for a in args]
    outs = _cell_block(fn).map(n_blocks)(*padded)
    outs = list(outs) if isinstance(outs, (list, tuple)) else [outs]
    return [o[:, :n_cells] if pad else o for o in outs]


class StackProblem:
    """The NLP for a plate of a given shape, built once; :meth:`solve` takes the data.

    As in :class:`planner.ocp.problem.PlateProblem`, the derivatives IPOPT needs are assembled
    here: each defect depends on its cell's state, power and dwell and on the next state, so one
    cell's derivatives (CasADi AD, :func:`_cell_functions`) mapped over the cells fill
    sparsities known in advance. CasADi's own Hessian of the whole expanded graph took seconds
    to build for the totem's 7000 variables.
    """

    def __init__(self, n_parts: int, n_layers: int, nn: int, max_iter: int = 300):
        import casadi as ca

        from planner.ocp.problem import _sparse

        t0 = time.perf_counter()
        if n_layers < 2:
            raise PlannerError("optimize needs at least 2 layers")
        self.shape = (n_parts, n_layers)
        self.nn = nn
        n_p, n_l = n_parts, n_layers
        m = n_l - 1
        n_cells = n_p * n_l
        n_s = n_p * m  # states (each nn wide) and defect blocks
        self.n_u, self.n_d, self.n_x = n_cells, n_l, n_s * nn
        o_d, o_x = n_cells, n_cells + n_l
        n_w = o_x + n_s * nn
        w = ca.MX.sym("w", n_w)
        u, d = w[:o_d], w[o_d:o_x]
        X = ca.reshape(w[o_x:], nn, n_s)  # column j: part j // m, the state before layer j % m + 1
        x0 = ca.MX.sym("x0", nn, n_p)
        coef = ca.MX.sym("coef", _n_coef(nn), n_s)
        # per state j: tracking factor 1 / T_ref / 1 % (0 if untracked), tracking weight, buffer
        # (one-sided) weight, power-step weight into layer k+1; per cell: energy weight per unit u.
        track_a, track_w, buffer_w, dpower_w = (ca.MX.sym(n, n_s) for n in ("track_a", "track_w", "buffer_w", "dpower_w"))
        energy_w = ca.MX.sym("energy_w", n_cells)
        const = ca.MX.sym("const", 2)  # objective constant, dwell weight per scaled unit
        pars = [ca.reshape(x0, -1, 1), ca.reshape(coef, -1, 1), track_a, track_w, buffer_w, dpower_w, energy_w, const]
        p = ca.vertcat(*pars)

        x_cell = ca.horzcat(*[ca.horzcat(x0[:, q], X[:, q * m: q * m + m - 1]) for q in range(n_p)])
        u_cell = ca.vertcat(*[u[q * n_l: q * n_l + m] for q in range(n_p)])
        u_next = ca.vertcat(*[u[q * n_l + 1: q * n_l + n_l] for q in range(n_p)])
        d_cell = ca.repmat(d[:m], n_p, 1)
        fns = _cell_functions(nn)
        lam_g = ca.MX.sym("lam_g", n_s * nn)
        sigma = ca.MX.sym("sigma")
        args = (x_cell, u_cell.T, d_cell.T, coef)
        nxt, = _over_cells(fns["nxt"], args, n_s)
        nxt_j, dx, du, dd = _over_cells(fns["jac"], args, n_s)
        h_dd, h_dx, h_du = _over_cells(fns["hess"], (*args, ca.reshape(lam_g, nn, n_s)), n_s)

        top = X[0, :].T
        err = track_a * top - 1.0 / TRACK_UNIT
        over = ca.fmax(err, 0)
        step = u_next - u_cell
        objective = (ca.dot(track_w, err * err) + ca.dot(buffer_w, over * over) + const[1] * ca.sum1(d)
                     + ca.dot(energy_w, u) + ca.dot(dpower_w, step * step) + const[0])
        push = 2 * dpower_w * step
        grad_u = energy_w + ca.vertcat(*[ca.vertcat(0, push[q * m: (q + 1) * m]) - ca.vertcat(push[q * m: (q + 1) * m], 0)
                                         for q in range(n_p)])
        grad_top = 2 * track_a * (track_w * err + buffer_w * over)
        grad_x = ca.reshape(ca.vertcat(grad_top.T, ca.MX.zeros(nn - 1, n_s)), -1, 1)
        grad = ca.vertcat(grad_u, const[1] * ca.DM.ones(n_l), grad_x)

        # Index maps of cell j = (part q, layer k): its power, dwell, and states before and after.
        qq, kk = np.repeat(np.arange(n_p), m), np.tile(np.arange(m), n_p)
        j = np.arange(n_s)
        u_idx, d_idx = qq * n_l + kk, o_d + kk
        sel = np.nonzero(kk >= 1)[0]  # cells whose state before is a variable (not x0)
        i_n = np.arange(nn)
        rows_blk = (j[:, None] * nn + i_n[None, :]).ravel()  # defect rows, cell-major
        # dF/dx of cell j, column-major (entry (i, l) at l * nn + i), at row j nn + i and the
        # column of X[l, j - 1].
        ii, ll = np.meshgrid(i_n, i_n, indexing="xy")  # ii varies fastest: column-major order
        jr = (sel[:, None] * nn + ii.ravel()[None, :]).ravel()
        jc = (o_x + (sel[:, None] - 1) * nn + ll.ravel()[None, :]).ravel()
        jac = _sparse(
            ca,
            np.concatenate([jr, rows_blk, rows_blk, rows_blk]),
            np.concatenate([jc, np.repeat(u_idx, nn), np.repeat(d_idx, nn), o_x + rows_blk]),
            ca.vertcat(ca.reshape(dx[:, sel.tolist()], -1, 1), ca.reshape(du, -1, 1), ca.reshape(dd, -1, 1),
                       -ca.DM.ones(n_s * nn)),
            (n_s * nn, n_w),
        )
        # Hessian of the Lagrangian, upper triangle: the cells' d-d, d-x (the state before) and
        # d-u terms; the objective's tracking (diagonal on the top nodes) and power steps
        # (tridiagonal in u).
        hr, hc, hv, hs = [], [], [], []

        def add(r, c, v, sign=None):
            hr.append(np.minimum(r, c))
            hc.append(np.maximum(r, c))
            hv.append(v)
            hs.append(np.ones(len(r)) if sign is None else sign)

        add(d_idx, d_idx, ca.reshape(h_dd, -1, 1))
        add(np.repeat(d_idx[sel], nn), (o_x + (sel[:, None] - 1) * nn + i_n[None, :]).ravel(),
            ca.reshape(h_dx[:, sel.tolist()], -1, 1))
        add(u_idx, d_idx, ca.reshape(h_du, -1, 1))
        cell = qq * n_l + kk
        h_step = 2 * sigma * dpower_w
        for r, cl, sg in ((cell + 1, cell + 1, 1.0), (cell, cell, 1.0), (cell, cell + 1, -1.0)):
            add(r, cl, h_step, np.full(n_s, sg))
        hot = ca.if_else(over > 0, 1, 0)
        add(o_x + j * nn, o_x + j * nn, 2 * sigma * track_a * track_a * (track_w + buffer_w * hot))
        hess = _sparse(ca, np.concatenate(hr), np.concatenate(hc), ca.vertcat(*hv), (n_w, n_w), np.concatenate(hs))

        g = ca.reshape(nxt - X, -1, 1)
        self._opts = {
            "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.max_iter": max_iter,
            "ipopt.tol": 1e-8, "ipopt.acceptable_tol": 1e-6, "ipopt.mu_strategy": "adaptive", "calc_lam_p": False,
            # MUMPS' AMD ordering of the banded KKT system and no forced refinement step: the same
            # iterates, 5..20 % less CPU per solve (totem, pyramid, 4 totems; docs/benchmarks.md).
            "ipopt.mumps_pivot_order": 0, "ipopt.min_refinement_steps": 0,
            "no_nlp_grad": True,
            "grad_f": ca.Function("stack_grad_f", [w, p], [objective, grad]),
            "jac_g": ca.Function("stack_jac_g", [w, p], [ca.reshape(nxt_j - X, -1, 1), jac]),
            "hess_lag": ca.Function("stack_hess_l", [w, p, sigma, lam_g], [hess]),
        }
        self._nlp = {"x": w, "p": p, "f": objective, "g": g}
        self._solvers = {}
        self.n_g = n_s * nn
        self._solver(None)
        self.build_s = time.perf_counter() - t0

    def _solver(self, time_limit_s: float | None, warm: bool = False):
        import casadi as ca

        key = (time_limit_s, warm)
        if key not in self._solvers:
            opts = dict(self._opts)
            if warm:
                opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-9,
                             "ipopt.warm_start_mult_bound_push": 1e-9, "ipopt.mu_init": 1e-6})
            if time_limit_s is not None:
                opts["ipopt.max_wall_time"] = float(time_limit_s)
            self._solvers[key] = ca.nlpsol("stack_plan", "ipopt", self._nlp, opts)
        return self._solvers[key]

    def solve(self, plate: StackPlate, coef: np.ndarray, bounds: Bounds, weights: Weights, x0_states: np.ndarray,
              w0: np.ndarray, lam_g0=None, lam_x0=None, time_limit_s: float | None = None, hold=None) -> dict:
        """Solve for coefficients ``coef`` (:func:`cell_coefficients`) from the start states
        x0_states (P, nn) [K] and the initial guess w0 ([u, d, X] scaled). ``hold`` (N,) bool:
        layers whose power should stay the layer before's (their power step weighs HOLD_WEIGHT
        times more: the coefficients assume no pause there)."""
        n_p, n_l = self.shape
        m = n_l - 1
        span = bounds.power_max_w - bounds.power_min_w
        act = plate.active
        tref = plate.t_ref_k
        state_layer = np.tile(np.arange(1, n_l), n_p)  # layer whose ILT state j holds (0-based)
        state_part = np.repeat(np.arange(n_p), m)
        on = act[state_part, state_layer]
        tracked = on & (state_layer >= plate.buffer_layers)
        in_buffer = on & (state_layer < plate.buffer_layers)
        track_a = np.where(on, T_SCALE_K / tref[state_part] / TRACK_UNIT, 0.0)
        track_w = np.where(tracked, weights.track, 0.0)
        buffer_w = np.where(in_buffer, weights.track, 0.0)
        # power steps into layer k+1 where both layers exist
        dpower_w = np.where(on & act[state_part, state_layer - 1], weights.dpower * (span / DPOWER_UNIT_W) ** 2, 0.0)
        if hold is not None:
            dpower_w = np.where(np.asarray(hold, bool)[state_layer], dpower_w * HOLD_WEIGHT + HOLD_WEIGHT * 1e-4, dpower_w)
        energy_w = (weights.energy * np.where(act, plate.exposure_s, 0.0) * span / ENERGY_UNIT_J).ravel()
        const0 = float(weights.energy * np.sum(np.where(act, plate.exposure_s, 0.0)) * bounds.power_min_w / ENERGY_UNIT_J)
        const = np.array([const0, weights.idt * IDT_SCALE_S])
        p = np.concatenate([(np.asarray(x0_states, float) / T_SCALE_K).T.ravel(order="F"), coef.ravel(order="F"),
                            track_a, track_w, buffer_w, dpower_w, energy_w, const])
        lbx = np.concatenate([np.zeros(self.n_u), np.zeros(self.n_d), np.full(self.n_x, 0.1)])
        ubx = np.concatenate([np.ones(self.n_u), np.full(self.n_d, bounds.max_idt_s / IDT_SCALE_S), np.full(self.n_x, 3.0)])
        u_nom = (bounds.power_nominal_w - bounds.power_min_w) / span
        if bounds.fix_power:
            lbx[: self.n_u] = ubx[: self.n_u] = u_nom
        if bounds.no_dwell:
            ubx[self.n_u: self.n_u + self.n_d] = 0.0
        ubx[self.n_u + self.n_d - 1] = 0.0  # nothing follows the last layer's dwell
        # a cell without a layer: its power does not matter
        idle = ~act.ravel()
        lbx[: self.n_u][idle] = ubx[: self.n_u][idle] = u_nom
        w0 = np.clip(w0, lbx, ubx)
        t0 = time.perf_counter()
        args = dict(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
        if lam_g0 is not None:
            args.update(lam_g0=lam_g0, lam_x0=lam_x0)
        solver = self._solver(time_limit_s, warm=lam_g0 is not None)
        res = solver(**args)
        stats = solver.stats()
        w = np.asarray(res["x"]).ravel()
        # IPOPT's interior point stays a hair inside its bounds (or past them by its tolerance):
        # the plan states powers in the window and dwells >= 0, and no dwell of a microsecond.
        u = np.clip(w[: self.n_u], 0.0, 1.0).reshape(n_p, n_l)
        d = w[self.n_u: self.n_u + self.n_d]
        d = np.where(d * IDT_SCALE_S < 1e-6, 0.0, d)
        X = w[self.n_u + self.n_d:].reshape(n_p * m, self.nn)
        return {
            "power_w": _snapped(bounds.power_min_w + span * u, bounds), "idt_s": d * IDT_SCALE_S,
            "ilt_k": np.concatenate([np.asarray(x0_states, float)[:, :1], X[:, 0].reshape(n_p, m) * T_SCALE_K], axis=1),
            "status": stats.get("return_status", "unknown"), "success": bool(stats.get("success", False)),
            "iterations": int(stats.get("iter_count", 0)), "solve_s": time.perf_counter() - t0,
            "function_s": float(sum(v for k, v in stats.items() if k.startswith("t_wall_nlp"))),
            "objective": float(res["f"]), "w": w, "lam_g": np.asarray(res["lam_g"]).ravel(),
            "lam_x": np.asarray(res["lam_x"]).ravel(),
        }


# A power step smaller than this [W] is IPOPT's rounding, not a decision: the plan keeps the power
# (the machine would pause for any change, and a pause that comes and goes with the last digit
# keeps the outer solves from settling).
POWER_STEP_MIN_W = 0.5
# The weight of a power step where the outer solves have fixed that the machine does not pause
# (the step's usual weight times this): a penalty, not a constraint, so the problem's shape and
# its solver stay the same.
HOLD_WEIGHT = 1e8


def _snapped(power_w: np.ndarray, bounds: Bounds) -> np.ndarray:
    """Powers (P, N) [W] within POWER_STEP_MIN_W of a window bound on it, steps below it
    removed (each layer keeps the layer before's power), rounded as plan.csv states them."""
    p = np.array(power_w, dtype=float)
    for lim in (bounds.power_min_w, bounds.power_max_w):
        p[np.abs(p - lim) < POWER_STEP_MIN_W] = lim
    for k in range(1, p.shape[1]):
        keep = np.abs(p[:, k] - p[:, k - 1]) < POWER_STEP_MIN_W
        p[keep, k] = p[keep, k - 1]
    return np.round(p, 4)


@lru_cache(maxsize=4)
def cached_stack_problem(n_parts: int, n_layers: int, nn: int, max_iter: int = 300) -> StackProblem:
    return StackProblem(n_parts, n_layers, nn, max_iter)


def initial_guess(plate: StackPlate, traj: st.PlateTrajectory, power_w, bounds: Bounds) -> np.ndarray:
    """The scaled decision vector of a schedule and its trajectory (power (P, N) [W])."""
    n_p, n_l = plate.shape
    span = bounds.power_max_w - bounds.power_min_w
    u = (np.asarray(power_w, float) - bounds.power_min_w) / span
    X = np.concatenate([traj.states_k[j][1:n_l] for j in range(n_p)], axis=0) / T_SCALE_K
    return np.concatenate([u.ravel(), traj.idt_s / IDT_SCALE_S, X.ravel()])


def nlp_trajectory(plate: StackPlate, sol: dict, x0: np.ndarray) -> st.PlateTrajectory:
    """An NLP solution as a trajectory: its states, and when its schedule fuses each layer (its
    dwell, the pauses of its power changes); no pre-dwell temperatures (NaN)."""
    n_p, n_l = plate.shape
    m, nn = n_l - 1, plate.n_nodes
    X = sol["w"][n_p * n_l + n_l:].reshape(n_p * m, nn) * T_SCALE_K
    states = [np.vstack([x0[j], X[j * m:(j + 1) * m], X[(j + 1) * m - 1]]) for j in range(n_p)]
    act = plate.active
    plate_laser = np.where(act, plate.exposure_s + plate.other_laser_s, 0.0).max(axis=0)
    period = plate.pauses(sol["power_w"]) + plate_laser + plate.recoat_s + sol["idt_s"]
    fused = np.concatenate([[0.0], np.cumsum(period)[:-1]])
    ilt = np.where(act.T, np.stack([s_[:n_l, 0] for s_ in states], axis=1), np.nan)
    nan = np.full((n_l, n_p), np.nan)
    return st.PlateTrajectory(ilt, nan, nan.copy(), sol["idt_s"], fused, states)


def plan_stack(plate: StackPlate, bounds: Bounds, weights: Weights, time_limit_s=None, max_outer: int = 6,
               tol_k: float = 1.0, start_power_w=None, start_idt_s=None, max_iter: int = 300) -> dict:
    """Plan a plate with the stack model: the NLP along a reference trajectory, re-taken along its
    own solution until that stops moving (``tol_k`` [K], at most ``max_outer`` solves): there the
    radiation, the powder's ages and the pauses the NLP assumed are its plan's own, i.e. the
    exact model's. The plan is then simulated exactly (:meth:`StackPlate.simulate`) once.

    Starts from the given schedule, else the cooling mode at nominal power. ``time_limit_s``
    bounds all solves together; a solve that fails after one that succeeded leaves the plan of
    the one that succeeded. Returns the last (successful) solve's result with ``traj`` (the exact simulation of the plan), ``start`` (the start's
    exact trajectory), ``outer`` (solves made) and ``drift_k`` (the largest difference between
    the NLP's ILT and the exact model's).
    """
    n_p, n_l = plate.shape
    problem = cached_stack_problem(n_p, n_l, plate.n_nodes, max_iter)
    if start_power_w is None:
        power = np.full((n_p, n_l), bounds.power_nominal_w)
        ref = plate.simulate(power, t_ref=not bounds.no_dwell, max_idt_s=bounds.max_idt_s,
                             idt_s=np.zeros(n_l) if bounds.no_dwell else None)
    else:
        power = np.asarray(start_power_w, float)
        ref = plate.simulate(power, idt_s=np.asarray(start_idt_s, float))
    start = ref
    x0 = np.array([ref.states_k[j][0] for j in range(n_p)])
    span = bounds.power_max_w - bounds.power_min_w
    w0 = initial_guess(plate, ref, power, bounds)
    lam_g = lam_x = None
    total_solve = 0.0
    history = []
    act = plate.active.T
    # The machine's pauses are discrete: left free, the solves move the plan's power changes back
    # and forth. From the second solve on, the layers without a pause in the last plan keep their
    # power (hold), so the set of pauses can only shrink and the solves settle.
    hold = None
    best = None  # the last solve that succeeded: a later one that fails (its time ran out) falls back to it
    t_start = time.perf_counter()
    for outer in range(1, max_outer + 1):
        pauses = plate.pauses(power)
        coef = cell_coefficients(plate, ref, bounds.power_min_w, span, pauses)
        left = None if time_limit_s is None else max(time_limit_s - (time.perf_counter() - t_start), 1e-3)
        sol = problem.solve(plate, coef, bounds, weights, x0, w0, lam_g, lam_x, left, hold)
        total_solve += sol["solve_s"]
        if not sol["success"] and best is not None:
            history.append((sol["iterations"], None, round(sol["solve_s"], 3)))
            sol, outer = best, outer - 1
            break
        new = nlp_trajectory(plate, sol, x0)
        moved = float(np.nanmax(np.abs(np.where(act, new.ilt_k - ref.ilt_k, 0.0))))
        same_pauses = np.array_equal(plate.pauses(sol["power_w"]), pauses)
        if plate.controller_pause_s > 0:
            hold = plate.pauses(sol["power_w"]) == 0
        history.append((sol["iterations"], round(moved, 3), round(sol["solve_s"], 3)))
        # Settled when the trajectory stops moving and the plan pauses where the solve assumed
        # (a pause assumed and dropped is off by its cooling: a two-part plate by 15 K).
        if sol["success"]:
            best = sol
        if not sol["success"] or (moved <= tol_k and same_pauses):
            break
        ref, power = new, sol["power_w"]
        w0, lam_g, lam_x = sol["w"], sol["lam_g"], sol["lam_x"]
    traj = plate.simulate(sol["power_w"], idt_s=sol["idt_s"])
    drift = float(np.nanmax(np.abs(np.where(plate.active, traj.ilt_k.T - sol["ilt_k"], 0.0))))
    sol.update(traj=traj, start=start, outer=outer, drift_k=drift, build_s=problem.build_s, solve_s=total_solve,
               history=history)
    return sol
