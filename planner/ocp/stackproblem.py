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
from planner.tracking import within_band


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

    def switched(self, bounds: Bounds) -> st.PlateTrajectory:
        """The switched rule on the exact model: after the buffer each part's power brings its
        temperature after the recoat to T_ref within the window, the plate dwells to cool every
        part to its T_ref (none with ``bounds.no_dwell``); in the buffer P_low (the plan's
        objective only keeps it from overheating there). No pauses of power changes."""
        T = np.transpose
        n_l = self.shape[1]
        return st.simulate_plate(self.systems, np.zeros((n_l, self.shape[0])), T(self.exposure_s),
                                 T(self.other_laser_s), self.recoat_s, T(self.active), t_ref_k=self.t_ref_k,
                                 max_idt_s=0.0 if bounds.no_dwell else bounds.max_idt_s,
                                 power_window_w=(bounds.power_min_w, bounds.power_max_w), rule_from=self.buffer_layers)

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


class _Pattern:
    """A sparse matrix of known structure filled from triplets (rows, cols, signs) whose values
    come in a fixed order: the CasADi sparsity, and the scatter of the values (duplicates summed)
    into its column-major nonzeros."""

    def __init__(self, ca, rows, cols, shape, sign=None):
        keys = np.asarray(cols, np.int64) * shape[0] + np.asarray(rows, np.int64)
        uniq, self._inv = np.unique(keys, return_inverse=True)
        self.nnz = len(uniq)
        colind = np.searchsorted(uniq // shape[0], np.arange(shape[1] + 1))
        self.sparsity = ca.Sparsity(shape[0], shape[1], colind.tolist(), (uniq % shape[0]).tolist())
        self._sign = None if sign is None else np.asarray(sign, float)
        self._unique = self.nnz == len(keys)

    def fill(self, vals, out) -> None:
        v = vals if self._sign is None else vals * self._sign
        if self._unique:
            out[self._inv] = v
        else:
            out[:] = np.bincount(self._inv, weights=v, minlength=self.nnz)


class _Cells:
    """The NLP's functions evaluated in numpy, vectorised over the cells: objective, defects, and
    the derivatives IPOPT needs (gradient, Jacobian, upper triangle of the Lagrangian's Hessian).

    Cell j = (part q, layer k) maps its state x (the part's x0 for k = 0, else X[:, j - 1]),
    power u and dwell d to ``x_inf + V (e * z)`` with ``z = B x + b0 + bu u`` and ``e = exp(-rate
    d)`` (:func:`cell_coefficients`); the defect is that minus X[:, j]. Affine in x and u, so its
    only second derivatives are in the dwell: d-d ``lam' V (rate^2 e z)``, d-x ``c' B`` and d-u
    ``c' bu`` with ``c = -rate e (V' lam)``.
    """

    def __init__(self, ca, n_p: int, n_l: int, nn: int):
        m = n_l - 1
        self.n_p, self.n_l, self.nn, self.m = n_p, n_l, nn, m
        n_cells, n_s = n_p * n_l, n_p * m
        self.n_s = n_s
        self.o_d, self.o_x = n_cells, n_cells + n_l
        self.n_w = self.o_x + n_s * nn
        self.n_g = n_s * nn
        sizes = [nn * n_p, _n_coef(nn) * n_s, n_s, n_s, n_s, n_s, n_cells, 2]
        self.p_split = np.cumsum([0] + sizes)
        self.n_par = int(self.p_split[-1])
        qq, kk = np.repeat(np.arange(n_p), m), np.tile(np.arange(m), n_p)
        self.u_idx, self.d_idx = qq * n_l + kk, self.o_d + kk
        self.kk, self.qq = kk, qq
        self.sel = np.nonzero(kk >= 1)[0]  # cells whose state before is a variable (not x0)
        j = np.arange(n_s)
        i_n = np.arange(nn)
        rows_blk = j[:, None] * nn + i_n[None, :]  # (n_s, nn) defect rows
        sel = self.sel
        # Jacobian triplets in the order of the values: dx (sel cells, (i, l) row-major), du, dd, -1.
        jr = np.broadcast_to(rows_blk[sel][:, :, None], (len(sel), nn, nn))
        jc = np.broadcast_to((self.o_x + (sel - 1) * nn)[:, None, None] + i_n[None, None, :], (len(sel), nn, nn))
        self.jac = _Pattern(ca, np.concatenate([jr.ravel(), rows_blk.ravel(), rows_blk.ravel(), rows_blk.ravel()]),
                            np.concatenate([jc.ravel(), np.repeat(self.u_idx, nn), np.repeat(self.d_idx, nn),
                                            self.o_x + rows_blk.ravel()]), (self.n_g, self.n_w))
        self._jac_vals = np.empty(len(sel) * nn * nn + 3 * n_s * nn)
        self._jac_vals[len(sel) * nn * nn + 2 * n_s * nn:] = -1.0
        # Hessian of the Lagrangian, upper triangle: d-d, d-x (state before), d-u, the power
        # steps' tridiagonal block, the tracked tops' diagonal.
        cell = qq * n_l + kk
        hr = [self.d_idx, np.repeat(self.d_idx[sel], nn), self.u_idx, cell + 1, cell, cell, self.o_x + j * nn]
        hc = [self.d_idx, (self.o_x + (sel[:, None] - 1) * nn + i_n[None, :]).ravel(), self.d_idx, cell + 1, cell,
              cell + 1, self.o_x + j * nn]
        self.hess = _Pattern(ca, np.minimum(np.concatenate(hr), np.concatenate(hc)),
                             np.maximum(np.concatenate(hr), np.concatenate(hc)), (self.n_w, self.n_w))
        self._key = self._p_key = None

    def _params(self, p):
        """The parameters parsed, as owned arrays (p is the caller's buffer), kept for the last p."""
        key = p.tobytes()
        if self._p_key != key:
            self._p_key, self._p_val = key, self._parse(np.array(p))
        return self._p_val

    def _parse(self, p):
        nn, n_s = self.nn, self.n_s
        x0, coef, track_a, track_w, buffer_w, dpower_w, energy_w, const = (
            p[a:b] for a, b in zip(self.p_split[:-1], self.p_split[1:]))
        c = coef.reshape(n_s, _n_coef(nn))
        o = 0
        blocks = []
        for size in (nn * nn, nn, nn, nn * nn, nn, nn):
            blocks.append(c[:, o:o + size])
            o += size
        B = np.ascontiguousarray(blocks[0].reshape(n_s, nn, nn).transpose(0, 2, 1))  # column-major per cell
        V = np.ascontiguousarray(blocks[3].reshape(n_s, nn, nn).transpose(0, 2, 1))
        return (x0.reshape(self.n_p, nn), B, blocks[1], blocks[2], V, blocks[4], blocks[5], track_a, track_w, buffer_w,
                dpower_w, energy_w, const)

    def _cells(self, w, p):
        """The cells' states before, powers, dwells and intermediate terms at (w, p), cached for
        the last point (IPOPT asks several functions at each)."""
        x0, B, b0, bu, V, rate, x_inf, *obj = self._params(p)
        key = (w.tobytes(), self._p_key)
        if self._key == key:
            return self._val
        nn = self.nn
        X = w[self.o_x:].reshape(self.n_s, nn).copy()  # w is the caller's buffer: kept values are copies
        xc = np.empty_like(X)
        xc[self.sel] = X[self.sel - 1]
        first = self.kk == 0
        xc[first] = x0[self.qq[first]]
        u, d = w[self.u_idx], w[self.d_idx]
        e = np.exp(-rate * d[:, None])
        z = np.einsum("jil,jl->ji", B, xc) + b0 + bu * u[:, None]
        ez = e * z
        nxt = x_inf + np.einsum("jil,jl->ji", V, ez)
        self._key, self._val = key, (X, B, bu, V, rate, e, z, ez, nxt, u, d, obj)
        return self._val

    def objective(self, w, p) -> tuple[float, np.ndarray]:
        X, *_, obj = self._cells(w, p)
        track_a, track_w, buffer_w, dpower_w, energy_w, const = obj
        uu = w[:self.o_d]
        err = track_a * X[:, 0] - 1.0 / TRACK_UNIT
        over = np.maximum(err, 0.0)
        step = uu[self.u_idx + 1] - uu[self.u_idx]
        f = (track_w @ (err * err) + buffer_w @ (over * over) + const[1] * np.sum(w[self.o_d:self.o_x])
             + energy_w @ uu + dpower_w @ (step * step) + const[0])
        return float(f), err, over, step

    def gradient(self, w, p, out) -> float:
        X, *_, obj = self._cells(w, p)
        track_a, track_w, buffer_w, dpower_w, energy_w, const = obj
        f, err, over, step = self.objective(w, p)
        push = 2 * dpower_w * step
        out[:] = 0.0
        out[:self.o_d] = energy_w
        gu = out[:self.o_d]
        gu[self.u_idx + 1] += push  # each u index appears at most once per term: no duplicates
        gu[self.u_idx] -= push
        out[self.o_d:self.o_x] = const[1]
        out[self.o_x::self.nn] = 2 * track_a * (track_w * err + buffer_w * over)
        return f

    def defects(self, w, p, out) -> None:
        X, *_, nxt, u, d, obj = self._cells(w, p)
        out[:] = (nxt - X).ravel()

    def jacobian(self, w, p, g_out, jac_out) -> None:
        X, B, bu, V, rate, e, z, ez, nxt, u, d, obj = self._cells(w, p)
        g_out[:] = (nxt - X).ravel()
        nn, sel = self.nn, self.sel
        vals = self._jac_vals
        n_dx = len(sel) * nn * nn
        Ve = V * e[:, None, :]
        vals[:n_dx] = (Ve @ B)[sel].ravel()
        vals[n_dx:n_dx + self.n_s * nn] = np.einsum("jil,jl->ji", Ve, bu).ravel()
        vals[n_dx + self.n_s * nn:n_dx + 2 * self.n_s * nn] = -np.einsum("jil,jl->ji", V, rate * ez).ravel()
        self.jac.fill(vals, jac_out)

    def duals(self, w, p, lbx, ubx) -> tuple[np.ndarray, np.ndarray]:
        """Multipliers for a start w (states on their layer maps): lam_g (n_g,) such that the
        Lagrangian is stationary in the states (their bounds inactive), by the adjoint recursion
        lam_j = df/dX_j + (dF_(j+1)/dx)' lam_(j+1) from each part's last layer back, and lam_x
        (n_w,): the reduced gradient's push on the powers and dwells at a bound (CasADi's signs:
        grad f + J' lam_g + lam_x = 0 there), 0 elsewhere."""
        X, B, bu, V, rate, e, z, ez, nxt, u, d, obj = self._cells(w, p)
        nn, m, n_p = self.nn, self.m, self.n_p
        grad = np.empty(self.n_w)
        self.gradient(w, p, grad)
        Ve = V * e[:, None, :]
        dx = (Ve @ B).reshape(n_p, m, nn, nn)
        gx = grad[self.o_x:].reshape(n_p, m, nn)
        lam = _adjoint(np.ascontiguousarray(dx), np.ascontiguousarray(gx)).reshape(self.n_s, nn)
        r = grad
        np.add.at(r, self.u_idx, np.einsum("jil,jl,ji->j", Ve, bu, lam))
        np.add.at(r, self.d_idx, -np.einsum("jil,jl,ji->j", V, rate * ez, lam))
        lam_x = np.zeros(self.n_w)
        lo, hi = w <= lbx + 1e-9, w >= ubx - 1e-9
        lam_x[lo] = np.minimum(-r[lo], 0.0)
        lam_x[hi] = np.maximum(-r[hi], 0.0)
        lam_x[lo & hi] = -r[lo & hi]  # a fixed variable
        lam_x[self.o_x:] = 0.0
        return lam.ravel(), lam_x

    def hessian(self, w, p, sigma: float, lam, out) -> None:
        X, B, bu, V, rate, e, z, ez, nxt, u, d, obj = self._cells(w, p)
        track_a, track_w, buffer_w, dpower_w, energy_w, const = obj
        nn, sel = self.nn, self.sel
        lv = np.einsum("jil,ji->jl", V, lam.reshape(self.n_s, nn))  # V' lam per cell
        h_dd = np.einsum("jl,jl->j", lv, rate * rate * ez)
        c = -rate * e * lv
        h_dx = np.einsum("jl,jlk->jk", c[sel], B[sel]).ravel()
        h_du = np.einsum("jl,jl->j", c, bu)
        err = track_a * X[:, 0] - 1.0 / TRACK_UNIT
        h_step = 2 * sigma * dpower_w
        top = 2 * sigma * track_a * track_a * (track_w + buffer_w * (err > 0))
        self.hess.fill(np.concatenate([h_dd, h_dx, h_du, h_step, h_step, -h_step, top]), out)


def _adjoint(dx, gx):
    """lam[:, k] = gx[:, k] + dx[:, k + 1]' lam[:, k + 1] from the last k back (each part's states'
    multipliers), dx (P, m, nn, nn), gx (P, m, nn): a sequential recursion, compiled."""
    from numba import njit

    global _adjoint_jit
    if _adjoint_jit is None:
        @njit(cache=True)
        def run(dx, gx):
            n_p, m, nn = gx.shape
            lam = np.empty_like(gx)
            for q in range(n_p):
                lam[q, m - 1] = gx[q, m - 1]
                for k in range(m - 2, -1, -1):
                    for j in range(nn):
                        acc = gx[q, k, j]
                        for i in range(nn):
                            acc += dx[q, k + 1, i, j] * lam[q, k + 1, i]
                        lam[q, k, j] = acc
            return lam
        _adjoint_jit = run
    return _adjoint_jit(dx, gx)


_adjoint_jit = None


class _Buffered:
    """An nlpsol solver called through argument and result arrays bound once
    (:class:`planner.ocp.problem._Call`: a plan's ~80 000 numbers are not converted one by one),
    with the call's statistics kept for :meth:`stats`."""

    def __init__(self, solver, cells: "_Cells"):
        from planner.ocp.problem import _Call

        self._call = _Call(solver, cells.n_w, cells.n_g, cells.n_par)
        self._stats: dict = {}
        self._totals: dict = {}

    def __call__(self, **args) -> dict:
        res, stats = self._call(**args)
        # the buffer's function counters and timers add up over its calls: this call's share
        total = {k: v for k, v in stats.items() if k.startswith(("t_wall_nlp", "t_proc_nlp", "n_call_nlp"))}
        self._stats = {**stats, **{k: v - self._totals.get(k, 0) for k, v in total.items()}}
        self._totals = total
        return res

    def stats(self) -> dict:
        return self._stats


class _CellCallback:
    """One of :class:`_Cells`' functions as a CasADi Callback on its raw buffers (no DM copies)."""

    def __new__(cls, ca, name: str, cells: _Cells, kind: str):
        class Cb(ca.Callback):
            def __init__(self):
                ca.Callback.__init__(self)
                n_in = 4 if kind == "hess" else 2
                self._ins = [ca.Sparsity.dense(cells.n_w, 1), ca.Sparsity.dense(cells.n_par, 1),
                             ca.Sparsity.dense(1, 1), ca.Sparsity.dense(cells.n_g, 1)][:n_in]
                self._outs = {"f": [ca.Sparsity.dense(1, 1)], "g": [ca.Sparsity.dense(cells.n_g, 1)],
                              "grad": [ca.Sparsity.dense(1, 1), ca.Sparsity.dense(cells.n_w, 1)],
                              "jac": [ca.Sparsity.dense(cells.n_g, 1), cells.jac.sparsity],
                              "hess": [cells.hess.sparsity]}[kind]
                self.construct(name, {})

            def get_n_in(self):
                return len(self._ins)

            def get_n_out(self):
                return len(self._outs)

            def get_sparsity_in(self, i):
                return self._ins[i]

            def get_sparsity_out(self, i):
                return self._outs[i]

            def has_eval_buffer(self):
                return True

            def eval_buffer(self, arg, res):
                a = [np.frombuffer(v, dtype=np.float64) for v in arg]
                r = [np.frombuffer(v, dtype=np.float64) for v in res]
                if kind == "f":
                    r[0][0] = cells.objective(a[0], a[1])[0]
                elif kind == "g":
                    cells.defects(a[0], a[1], r[0])
                elif kind == "grad":
                    r[0][0] = cells.gradient(a[0], a[1], r[1])
                elif kind == "jac":
                    cells.jacobian(a[0], a[1], r[0], r[1])
                else:
                    cells.hessian(a[0], a[1], float(a[2][0]), a[3], r[0])
                return 0

        return Cb()


class StackProblem:
    """The NLP for a plate of a given shape, built once; :meth:`solve` takes the data.

    The functions IPOPT calls are evaluated in numpy over all cells at once (:class:`_Cells`,
    CasADi Callbacks on their raw buffers): each defect depends on its cell's state, power and
    dwell and on the next state, so the Jacobian and the Lagrangian's Hessian have sparsities
    known in advance and one vectorised pass fills them. CasADi's own Hessian of the whole
    expanded graph took seconds to build for the totem's 7000 variables, and its SX virtual
    machine over the cells ~5 ms per IPOPT iteration (docs/benchmarks.md).
    """

    def __init__(self, n_parts: int, n_layers: int, nn: int, max_iter: int = 300):
        import casadi as ca

        t0 = time.perf_counter()
        if n_layers < 2:
            raise PlannerError("optimize needs at least 2 layers")
        self.shape = (n_parts, n_layers)
        self.nn = nn
        cells = _Cells(ca, n_parts, n_layers, nn)
        self._cells_eval = cells
        self.n_u, self.n_d, self.n_x = n_parts * n_layers, n_layers, cells.n_s * nn
        w = ca.MX.sym("w", cells.n_w)
        p = ca.MX.sym("p", cells.n_par)
        self._callbacks = {k: _CellCallback(ca, f"stack_{k}", cells, k) for k in ("f", "g", "grad", "jac", "hess")}
        sigma, lam_g = ca.MX.sym("sigma"), ca.MX.sym("lam_g", cells.n_g)
        cb = self._callbacks
        self._opts = {
            "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.max_iter": max_iter,
            "ipopt.tol": 1e-8, "ipopt.acceptable_tol": 1e-6, "ipopt.mu_strategy": "adaptive", "calc_lam_p": False,
            # MUMPS' AMD ordering of the banded KKT system and no forced refinement step: the same
            # iterates, 5..20 % less CPU per solve (totem, pyramid, 4 totems; docs/benchmarks.md).
            "ipopt.mumps_pivot_order": 0, "ipopt.min_refinement_steps": 0,
            "no_nlp_grad": True,
            "grad_f": ca.Function("stack_grad_f", [w, p], cb["grad"](w, p)),
            "jac_g": ca.Function("stack_jac_g", [w, p], cb["jac"](w, p)),
            "hess_lag": ca.Function("stack_hess_l", [w, p, sigma, lam_g], [cb["hess"](w, p, sigma, lam_g)]),
        }
        self._nlp = {"x": w, "p": p, "f": cb["f"](w, p), "g": cb["g"](w, p)}
        self._solvers = {}
        self.max_iter = max_iter
        self.n_g = cells.n_g
        self._solver(None)
        self.build_s = time.perf_counter() - t0

    def _solver(self, time_limit_s: float | None, warm: str | None = None, max_iter: int | None = None,
                barrier: str = "adaptive"):
        """IPOPT for these options; ``warm``: None (a cold start), "near" (from a point and
        multipliers close to the optimum: kept at the bounds, a small barrier) or "far" (from a
        point whose problem has changed: pushed off the bounds, the default barrier); ``barrier``:
        IPOPT's mu_strategy."""
        import casadi as ca

        key = (time_limit_s, warm, max_iter, barrier)
        if key not in self._solvers:
            opts = dict(self._opts)
            opts["ipopt.mu_strategy"] = barrier
            if max_iter is not None:
                opts["ipopt.max_iter"] = int(max_iter)
            if warm == "near":
                opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-9,
                             "ipopt.warm_start_mult_bound_push": 1e-9, "ipopt.mu_init": 1e-6})
            elif warm == "far":
                opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-2,
                             "ipopt.warm_start_mult_bound_push": 1e-2, "ipopt.mu_init": 0.1})
            if time_limit_s is not None:
                opts["ipopt.max_wall_time"] = float(time_limit_s)
            self._solvers[key] = _Buffered(ca.nlpsol("stack_plan", "ipopt", self._nlp, opts), self._cells_eval)
        return self._solvers[key]

    def _parameters(self, plate: StackPlate, coef: np.ndarray, bounds: Bounds, weights: Weights,
                    x0_states: np.ndarray, hold=None) -> np.ndarray:
        """The NLP's parameter vector: start states, cell coefficients, the objective's weights."""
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
        return np.concatenate([(np.asarray(x0_states, float) / T_SCALE_K).T.ravel(order="F"), coef.ravel(order="F"),
                               track_a, track_w, buffer_w, dpower_w, energy_w, const])

    def _bounds(self, plate: StackPlate, bounds: Bounds) -> tuple[np.ndarray, np.ndarray]:
        """The decision vector's bounds (scaled): the power window, the dwell, the states' box."""
        span = bounds.power_max_w - bounds.power_min_w
        lbx = np.concatenate([np.zeros(self.n_u), np.zeros(self.n_d), np.full(self.n_x, 0.1)])
        ubx = np.concatenate([np.ones(self.n_u), np.full(self.n_d, bounds.max_idt_s / IDT_SCALE_S), np.full(self.n_x, 3.0)])
        u_nom = (bounds.power_nominal_w - bounds.power_min_w) / span
        if bounds.fix_power:
            lbx[: self.n_u] = ubx[: self.n_u] = u_nom
        if bounds.no_dwell:
            ubx[self.n_u: self.n_u + self.n_d] = 0.0
        ubx[self.n_u + self.n_d - 1] = 0.0  # nothing follows the last layer's dwell
        # a cell without a layer: its power does not matter
        idle = ~plate.active.ravel()
        lbx[: self.n_u][idle] = ubx[: self.n_u][idle] = u_nom
        return lbx, ubx

    def plan_objective(self, plate: StackPlate, traj: st.PlateTrajectory, power_w, bounds: Bounds,
                       weights: Weights) -> float:
        """The objective of a plan (power (P, N) [W], ``traj.idt_s``) on its trajectory ``traj`` of
        the exact model: the NLP's objective with the model's states in place of the NLP's."""
        x0 = np.array([traj.states_k[j][0] for j in range(self.shape[0])])
        coef = np.zeros(_n_coef(self.nn) * self.n_x // self.nn)
        p = self._parameters(plate, coef, bounds, weights, x0)
        return self._cells_eval.objective(initial_guess(plate, traj, power_w, bounds), p)[0]

    def solve(self, plate: StackPlate, coef: np.ndarray, bounds: Bounds, weights: Weights, x0_states: np.ndarray,
              w0: np.ndarray, lam_g0=None, lam_x0=None, time_limit_s: float | None = None, hold=None,
              estimate_duals: bool = False, far: bool = False) -> dict:
        """Solve for coefficients ``coef`` (:func:`cell_coefficients`) from the start states
        x0_states (P, nn) [K] and the initial guess w0 ([u, d, X] scaled). ``hold`` (N,) bool:
        layers whose power should stay the layer before's (their power step weighs HOLD_WEIGHT
        times more: the coefficients assume no pause there). Without multipliers,
        ``estimate_duals`` starts IPOPT warm from w0 with multipliers estimated there
        (:meth:`_Cells.duals`) for at most DUAL_START_MAX_ITER iterations; if that does not
        succeed, it is solved again cold. ``far``: the multipliers are of a problem whose
        coefficients have changed much since (a warm start from the default barrier)."""
        p = self._parameters(plate, coef, bounds, weights, x0_states, hold)
        lbx, ubx = self._bounds(plate, bounds)
        w0 = np.clip(w0, lbx, ubx)
        t0 = time.perf_counter()
        args = dict(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
        estimated = lam_g0 is None and estimate_duals
        if estimated:
            lam_g0, lam_x0 = self._cells_eval.duals(w0, p, lbx, ubx)
        if lam_g0 is not None:
            args.update(lam_g0=lam_g0, lam_x0=lam_x0)
        warm = None if lam_g0 is None else "far" if far else "near"
        adaptive_cap = min(self.max_iter, ADAPTIVE_COLD_MAX_ITER)
        cap = DUAL_START_MAX_ITER if estimated else adaptive_cap if warm is None else None
        solver = self._solver(time_limit_s, warm=warm, max_iter=cap)
        res = solver(**args)
        stats = solver.stats()

        def again_cold(barrier: str = "adaptive"):
            """Solve once more from w0 without multipliers, in the time left; iterations summed."""
            left = None if time_limit_s is None else max(time_limit_s - (time.perf_counter() - t0), 1e-3)
            cold = self._solver(left, barrier=barrier, max_iter=adaptive_cap if barrier == "adaptive" else None)
            out = cold(**{k: v for k, v in args.items() if k not in ("lam_g0", "lam_x0")})
            return out, {**cold.stats(), "iter_count": cold.stats().get("iter_count", 0) + stats.get("iter_count", 0)}

        if estimated and not stats.get("success", False):
            res, stats = again_cold()
        if stats.get("return_status") == "Maximum_Iterations_Exceeded":
            # Far from the optimum the Hessian can be indefinite (a plate whose T_ref some parts
            # cannot reach): the adaptive barrier rule then crawls to the iteration limit, where
            # the monotone rule, from a cold start, converges (docs/benchmarks.md).
            res, stats = again_cold("monotone")
        w = np.asarray(res["x"]).ravel()
        n_p, n_l = self.shape
        m, span = n_l - 1, bounds.power_max_w - bounds.power_min_w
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
            "objective": float(np.asarray(res["f"]).ravel()[0]), "w": w, "lam_g": np.asarray(res["lam_g"]).ravel(),
            "lam_x": np.asarray(res["lam_x"]).ravel(),
        }


# The share of the plate's layers (and at least how many) whose pause may change between two
# outer solves for the second to start warm near the first's optimum; above it, the warm start
# begins from IPOPT's default barrier (docs/benchmarks.md, "Plates: the outer solves' warm starts").
FAR_PAUSE_SHARE, FAR_PAUSE_LAYERS = 0.01, 20

# IPOPT's iterations from a start with estimated multipliers before it is solved cold instead:
# from a start near the optimum (the totem's switched rule) the warm solve takes 5, from one
# whose active set is far off (sphere_bores, a totem + pyramid plate) 70..120, where a cold
# solve takes ~40 (docs/benchmarks.md).
DUAL_START_MAX_ITER = 8

# IPOPT's iterations for a cold solve with the adaptive barrier rule before it is solved again,
# cold, with the monotone rule (which has the full iteration limit). Where the adaptive rule
# converges, it has done so within this on every case measured; where it does not (a plate on which
# most layers cannot reach T_ref), it crawls on to any limit, and the monotone rule converges
# (docs/benchmarks.md, "Plates: the cold solve's budget").
ADAPTIVE_COLD_MAX_ITER = 100

# Outer solves after max_outer, where the trajectory no longer moves and only the set of pauses
# still shrinks (a few of a plate's hundreds each solve, each solve a few warm iterations).
PAUSE_TAIL_SOLVES = 10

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
    rows = p.tolist()  # each layer against the one before as kept: a sequential pass, on floats
    for row in rows:
        for k in range(1, len(row)):
            if abs(row[k] - row[k - 1]) < POWER_STEP_MIN_W:
                row[k] = row[k - 1]
    return np.round(np.array(rows, dtype=float).reshape(p.shape), 4)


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


def _kept(plate: StackPlate, problem: "StackProblem", tried: list, settled: bool, bounds: Bounds,
          weights: Weights) -> tuple[int, dict, st.PlateTrajectory]:
    """The outer solve whose plan is kept (1-based), its result and its exact trajectory, from
    ``tried``, the (outer, result) of each successful solve: the last where the solves settled;
    else the one of least objective on the exact model, the later one on a tie."""
    if settled or len(tried) == 1:
        outer, sol = tried[-1]
        return outer, sol, plate.simulate(sol["power_w"], idt_s=sol["idt_s"])
    # Unsettled (cycling over the pauses, out of solves, or a later one failed): each plan is
    # ranked where it is what the machine would see.
    ranked = []
    for outer, sol in tried:
        traj = plate.simulate(sol["power_w"], idt_s=sol["idt_s"])
        ranked.append((problem.plan_objective(plate, traj, sol["power_w"], bounds, weights), -outer, outer, sol, traj))
    _, _, outer, sol, traj = min(ranked, key=lambda r: r[:2])
    return outer, sol, traj


def _tracks_every_layer(plate: StackPlate, traj: st.PlateTrajectory) -> bool:
    """Whether a single part's trajectory holds every tracked layer (after the buffer) within 1 %
    of T_ref: a switched rule's start whose active set is then the optimum's, so that IPOPT warm
    from its estimated multipliers converges in a few iterations (the totem: 5 against 28 cold).
    Where the rule misses layers (the pyramid, 98.7 % within; the bracket, 60 %), and on a plate,
    whose dwell the rule sets for the part that needs the most while the optimum trades it
    against the others' power (2, 3 and 4 totems), the warm start fails its DUAL_START_MAX_ITER
    iterations and the same cold solve follows (docs/benchmarks.md)."""
    if plate.shape[0] > 1:
        return False
    tracked = plate.active.copy()
    tracked[:, : plate.buffer_layers] = False
    return bool(np.all(within_band(traj.ilt_k.T[tracked], np.broadcast_to(plate.t_ref_k[:, None], plate.shape)[tracked])))


def _far(pauses: np.ndarray, assumed) -> bool:
    """Whether a solve assuming ``pauses`` (N,) [s] starts far from the last one's (which assumed
    ``assumed``, None for none): a warm start near its last optimum serves a solve whose pauses
    barely moved; where many moved (the first solve's power changes all become pauses), IPOPT
    from a small barrier crawls along the bounds (a 4-part plate: 200 iterations without
    converging)."""
    if assumed is None:
        return False
    return bool(np.count_nonzero(pauses != assumed) > max(FAR_PAUSE_SHARE * len(pauses), FAR_PAUSE_LAYERS))


def _start(plate: StackPlate, bounds: Bounds, swept: bool, start_power_w, start_idt_s):
    """The outer solves' first reference: (its exact trajectory, its powers (P, N) [W])."""
    n_p, n_l = plate.shape
    if swept:
        ref = plate.switched(bounds)
        return ref, ref.power_w.T.copy()
    if start_power_w is None:
        power = np.full((n_p, n_l), bounds.power_nominal_w)
        return plate.simulate(power, t_ref=not bounds.no_dwell, max_idt_s=bounds.max_idt_s,
                              idt_s=np.zeros(n_l) if bounds.no_dwell else None), power
    power = np.asarray(start_power_w, float)
    return plate.simulate(power, idt_s=np.asarray(start_idt_s, float)), power


def rule_start(plate: StackPlate, bounds: Bounds):
    """The schedule :func:`plan_stack` starts from when given none, on the exact model: (its
    trajectory, its powers (P, N) [W]); Algorithm 1's switched rule, or with the power fixed
    the cooling mode at nominal power."""
    return _start(plate, bounds, not bounds.fix_power, None, None)


def plan_stack(plate: StackPlate, bounds: Bounds, weights: Weights, time_limit_s=None, max_outer: int = 6,
               tol_k: float = 1.0, start_power_w=None, start_idt_s=None, max_iter: int = 300) -> dict:
    """Plan a plate with the stack model: the NLP along a reference trajectory, re-taken along its
    own solution until that stops moving (``tol_k`` [K], at most ``max_outer`` solves, and up to
    PAUSE_TAIL_SOLVES more while the trajectory stays within ``tol_k`` and only the pauses move):
    there the radiation, the powder's ages and the pauses the NLP assumed are its plan's own,
    i.e. the exact model's. The plan is then simulated exactly (:meth:`StackPlate.simulate`) once.

    Starts from the given schedule, else from Algorithm 1's switched rule run on the model
    (:meth:`StackPlate.switched`; with the power fixed, the cooling mode at nominal power): its
    trajectory is the first reference, taken without the machine's pauses as the rule ran.
    ``time_limit_s``
    bounds all solves together. Where the solves settle, the last one's plan is kept; where they
    do not (they cycle over the pauses, run out of solves, or a later one fails), the successful
    plan with the least objective on the exact model (:meth:`StackProblem.plan_objective`).
    Returns the kept solve's result with ``traj`` (the exact simulation of the plan), ``start``
    (the start's exact trajectory), ``outer`` (solves made), ``kept`` (which of them, 1-based)
    and ``drift_k`` (the largest difference between the NLP's ILT and the exact model's).
    """
    n_p, n_l = plate.shape
    problem = cached_stack_problem(n_p, n_l, plate.n_nodes, max_iter)
    swept = start_power_w is None and not bounds.fix_power
    ref, power = _start(plate, bounds, swept, start_power_w, start_idt_s)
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
    assumed = None  # the pauses the last solve assumed
    tried = []  # (outer, result) of each solve that succeeded; a later one that fails falls back on them
    settled = False
    t_start = time.perf_counter()
    for outer in range(1, max_outer + PAUSE_TAIL_SOLVES + 1):
        pauses = plate.pauses(power) if outer > 1 or not swept else np.zeros(n_l)
        coef = cell_coefficients(plate, ref, bounds.power_min_w, span, pauses)
        left = None if time_limit_s is None else max(time_limit_s - (time.perf_counter() - t_start), 1e-3)
        sol = problem.solve(plate, coef, bounds, weights, x0, w0, lam_g, lam_x, left, hold,
                            estimate_duals=swept and _tracks_every_layer(plate, start), far=_far(pauses, assumed))
        assumed = pauses
        total_solve += sol["solve_s"]
        if not sol["success"] and tried:
            history.append((sol["iterations"], None, round(sol["solve_s"], 3)))
            outer -= 1
            break
        new = nlp_trajectory(plate, sol, x0)
        moved = float(np.nanmax(np.abs(np.where(act, new.ilt_k - ref.ilt_k, 0.0))))
        same_pauses = np.array_equal(plate.pauses(sol["power_w"]), pauses)
        if plate.controller_pause_s > 0:
            hold = plate.pauses(sol["power_w"]) == 0
        history.append((sol["iterations"], round(moved, 3), round(sol["solve_s"], 3)))
        # Settled when the trajectory stops moving and the plan pauses where the solve assumed
        # (a pause assumed and dropped is off by its cooling: a two-part plate by 15 K).
        settled = sol["success"] and moved <= tol_k and same_pauses
        if sol["success"]:
            tried.append((outer, sol))
        if not sol["success"] or settled:
            break
        # Past max_outer only the pauses may still move: each solve drops the power changes too
        # small to keep, holds those layers from then on, and so ends in a set of pauses it keeps.
        if outer >= max_outer and moved > tol_k:
            break
        ref, power = new, sol["power_w"]
        w0, lam_g, lam_x = sol["w"], sol["lam_g"], sol["lam_x"]
    if tried:
        kept, sol, traj = _kept(plate, problem, tried, settled, bounds, weights)
    else:  # the first solve failed: its result says how (the stage reports it)
        kept, traj = outer, plate.simulate(sol["power_w"], idt_s=sol["idt_s"])
    drift = float(np.nanmax(np.abs(np.where(plate.active, traj.ilt_k.T - sol["ilt_k"], 0.0))))
    sol.update(traj=traj, start=start, outer=outer, kept=kept, drift_k=drift, build_s=problem.build_s, solve_s=total_solve,
               history=history)
    return sol
