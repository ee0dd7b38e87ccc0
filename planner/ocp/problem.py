"""The feed-forward plan as a CasADi NLP (docs/domain.md, "The feed-forward plan").

Decisions, for a plate of P parts and N plate layers (cells are (part, layer), part-major):

* power u[p, k] in [0, 1], P = P_low + (P_high - P_low) u;
* dwell d[k] >= 0 (one per layer: the plate waits as a whole), tau_idt = IDT_SCALE_S d;
* state x[p, k] for k = 1..N-1, ILT before layer k's exposure = T_SCALE_K x (multiple
  shooting: the dynamics are equality constraints, so the KKT system stays banded).

The dynamics are :func:`planner.thermal.model.layer_map`, the one model of the physics,
evaluated on CasADi symbols in its coefficient form (:func:`planner.thermal.affine.next_ilt`,
one cell at a time: see :class:`PlateProblem`). Everything that describes a particular plate (areas, exposure
times, conductances, T_ref, weights, fixed cells) is a *parameter* or a bound, so one built
solver serves every plate of the same shape: a re-plan with new data does not rebuild.

Objective (all sums over cells or layers)::

    w_track  * sum_tracked ((ILT - T_ref) / T_ref / 1 %)^2        1 per layer at 1 % error
  + w_idt    * sum tau_idt [s]
  + w_energy * sum P tau_e [kJ]
  + w_dpower * sum ((P[k] - P[k-1]) / 10 W)^2
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from planner.errors import PlannerError
from planner.ocp.boundfunction import BoundFunction
from planner.ocp.rule import switched_rule
from planner.thermal.affine import (LayerCoefficients, dwell_to_reach, layer_coefficients, next_ilt,
                                   power_to_reach, pre_dwell)
from planner.thermal.constants import ThermalConstants
from planner.thermal.model import off_phase_k

T_SCALE_K = 1000.0
IDT_SCALE_S = 10.0
TRACK_UNIT = 0.01  # relative error that costs 1 per layer
ENERGY_UNIT_J = 1000.0
DPOWER_UNIT_W = 10.0
# Area given to cells where a part has no layer (its dynamics are masked off); any positive
# value keeps the heat capacity away from zero.
_INACTIVE_AREA_M2 = 1e-6


@dataclass(frozen=True)
class Weights:
    track: float = 1.0
    idt: float = 1e-2
    energy: float = 1e-3
    dpower: float = 1e-4

    def vector(self) -> np.ndarray:
        return np.array([self.track, self.idt, self.energy, self.dpower], dtype=float)


@dataclass(frozen=True)
class PlateData:
    """The numbers of one plate, arrays of shape (n_parts, n_layers) unless said.

    area_m2, exposure_s (the part's own scan), other_laser_s (scan time of everything else
    in the layer: other parts and all supports), g_w_per_k, active (bool: the part has this
    layer), t_ref_k (n_parts,), ilt0_k (n_parts,), buffer_layers B: layers 1..B run at
    nominal power and are not tracked; dwell is planned from the one before layer B+1 on.
    bias_k (optional, (n_parts, n_layers) or (n_parts,)): a disturbance [K] added to every
    active cell's next ILT, the model's measured one-step error (the MPC's offset estimate,
    :mod:`planner.runtime.mpc`); a parameter like the others, so it costs no rebuild.
    """

    area_m2: np.ndarray
    exposure_s: np.ndarray
    other_laser_s: np.ndarray
    g_w_per_k: np.ndarray
    active: np.ndarray
    t_ref_k: np.ndarray
    ilt0_k: np.ndarray
    buffer_layers: int
    bias_k: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.area_m2.shape

    def coefficients(self, mat: ThermalConstants) -> LayerCoefficients:
        """The layer map's coefficients per cell; a cell without a layer keeps the temperature
        (slope 1, no offset or gain, and a time constant so long that no dwell cools it)."""
        act = np.asarray(self.active, dtype=bool)
        c = layer_coefficients(
            np.where(act, self.area_m2, _INACTIVE_AREA_M2), np.where(act, self.exposure_s, 0.0),
            np.where(act, self.other_laser_s, 0.0), np.where(act, self.g_w_per_k, 1.0), mat,
        )
        offset = c.offset_k if self.bias_k is None else c.offset_k + np.reshape(
            np.asarray(self.bias_k, float), (act.shape[0], -1))
        return LayerCoefficients(
            np.where(act, c.slope, 1.0), np.where(act, offset, 0.0), np.where(act, c.gain_k_per_w, 0.0),
            np.where(act, c.t_inf_k, 0.0), np.where(act, c.tau_s, 1e30),
        )


@dataclass(frozen=True)
class Bounds:
    power_min_w: float
    power_max_w: float
    power_nominal_w: float
    max_idt_s: float
    fix_power: bool = False  # --idt-only: power at nominal everywhere
    no_dwell: bool = False  # --power-only
    no_first_dwell: bool = False  # the first layer's dwell is 0 (an MPC window started in heating mode)


@dataclass(frozen=True)
class DecisionSpace:
    """What a solve of one plate's data starts from (:meth:`PlateProblem.decision_space`).

    coefficients: the layer map's; smooth: (P, N) 1 where the power step to the layer before is
    penalised; u_nominal: the nominal power as a scaled decision; lbx, ubx: bounds of the scaled
    decision vector [u (P*N), d (N), x (P*(N-1))].
    """

    coefficients: LayerCoefficients
    smooth: np.ndarray
    u_nominal: float
    lbx: np.ndarray
    ubx: np.ndarray


@dataclass(frozen=True)
class Solution:
    power_w: np.ndarray  # (n_parts, n_layers)
    idt_s: np.ndarray  # (n_layers,)
    ilt_k: np.ndarray  # (n_parts, n_layers): ILT before each layer's exposure
    objective: float
    status: str
    success: bool
    iterations: int
    solve_s: float
    build_s: float
    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    solver: str = "ipopt"  # or "newton" (planner.ocp.newton, warm starts of the MPC), or "ipopt (newton: why it failed)"


# Cells per SX block. The cell derivatives are SX over a block of this many cells, mapped over
# the blocks in MX: a map over single cells costs call overhead in every evaluation, expanding
# every cell to SX costs build time (docs/benchmarks.md, optimize's "Before and after", 2.).
_BLOCK = 64
# A steady-rule start whose ILTs are the map's to within this [K] is used as is (initial_guess).
_START_DEFECT_K = 5.0


@lru_cache(maxsize=1)
def _cell_blocks():
    """One cell's defect term and its derivatives, by CasADi AD on scalar symbols, as SX
    functions of a block of ``_BLOCK`` cells (each argument and result a column).

    Arguments: the cells' scaled ILT x, power u and dwell d, and their coefficients in scaled
    form (:func:`_scaled_coefficients`); ``hess`` also the defects' multipliers lam. Results:
    ``nxt`` ILT_k+1 / T_SCALE_K; ``jac`` that and its derivatives in x, u, d; ``hess`` lam times
    the structurally non-zero entries (i, j) of the upper triangle of its Hessian in (x, u, d),
    listed in ``pairs``. :func:`next_ilt` is the physics; nothing here restates it.
    """
    import casadi as ca

    x, u, d, lam = (ca.SX.sym(name) for name in ("x", "u", "d", "lam"))
    c = [ca.SX.sym(name) for name in ("slope", "offset", "gain", "t_inf", "tau")]
    z = ca.vertcat(x, u, d)
    nxt = next_ilt(tuple(c), x, u, d)
    hess = ca.hessian(nxt, z)[0]
    pairs = tuple((i, j) for j in range(3) for i in range(j + 1)
                  if hess.sparsity().has_nz(i, j) and not hess[i, j].is_zero())
    grad = ca.jacobian(nxt, z)
    cells = {"nxt": ([x, u, d, *c], [nxt]),
             "jac": ([x, u, d, *c], [nxt] + [grad[i] for i in range(3)]),
             "hess": ([x, u, d, *c, lam], [lam * hess[i, j] for i, j in pairs])}
    blocks = {}
    for name, (ins, outs) in cells.items():
        one = ca.Function(f"cell_{name}", ins, outs)
        cols = [ca.SX.sym(v.name(), _BLOCK) for v in ins]
        res = one.map(_BLOCK)(*(v.T for v in cols))
        res = list(res) if isinstance(res, (list, tuple)) else [res]
        blocks[name] = ca.Function(f"block_{name}", cols, [r.T for r in res])
    _check_scaling()
    return blocks, pairs


def _scaled_coefficients(c: LayerCoefficients, power_min_w: float, span_w: float) -> tuple:
    """The coefficients for which :func:`next_ilt` maps the scaled variables: ILT / T_SCALE_K,
    u = (P - P_low) / span, d = tau_idt / IDT_SCALE_S, to the next ILT / T_SCALE_K.

    The map is affine in the temperatures and the power and depends on the dwell only through
    tau_idt / tau, so scaling its coefficients is exact (checked by :func:`_check_scaling`);
    the NLP then spends no operations per cell on units.
    """
    return (c.slope, (c.offset_k + c.gain_k_per_w * power_min_w) / T_SCALE_K, c.gain_k_per_w * span_w / T_SCALE_K,
            c.t_inf_k / T_SCALE_K, c.tau_s / IDT_SCALE_S)


def _check_scaling() -> None:
    """Guard for :func:`_scaled_coefficients`: should the layer map ever stop being affine in
    temperature and power, the scaled form must not silently differ from it."""
    rng = np.random.default_rng(0)
    c = LayerCoefficients(*(rng.uniform(lo, hi, 8) for lo, hi in ((0.2, 1.0), (50, 400), (0.5, 3), (400, 600),
                                                                (5, 60))))
    ilt, power, idt = rng.uniform(500, 1200, 8), rng.uniform(140, 200, 8), rng.uniform(0, 60, 8)
    scaled = next_ilt(_scaled_coefficients(c, 140.0, 60.0), ilt / T_SCALE_K, (power - 140.0) / 60.0, idt / IDT_SCALE_S)
    if not np.allclose(scaled * T_SCALE_K, next_ilt(c, ilt, power, idt), rtol=1e-12, atol=1e-9):
        raise AssertionError("planner.ocp.problem: next_ilt is no longer affine; revise _scaled_coefficients")


def _sparse(ca, rows, cols, vals, shape, sign=None):
    """The MX matrix sum_t sign_t vals_t e_(rows_t) e_(cols_t)^T of a known sparsity.

    The triplets are put in the column-major order of the result's nonzeros, duplicates summed,
    by one constant sparse product (a permutation if there are none), so an evaluation costs
    one pass over the values.
    """
    keys = cols * shape[0] + rows
    if sign is None and len(np.unique(keys)) == len(keys):
        order = np.argsort(keys, kind="stable")
        nz, keys = vals[order.tolist()], keys[order]
    else:
        keys, inv = np.unique(keys, return_inverse=True)
        gather = ca.Sparsity(len(keys), len(inv), list(range(len(inv) + 1)), inv.tolist())
        nz = ca.mtimes(ca.DM(gather, np.ones(len(inv)) if sign is None else sign), vals)
    colind = np.searchsorted(keys // shape[0], np.arange(shape[1] + 1))
    return ca.MX(ca.Sparsity(shape[0], shape[1], colind.tolist(), (keys % shape[0]).tolist()), nz)


class _Call:
    """An nlpsol solver as a :class:`BoundFunction`, called with its named arguments."""

    def __init__(self, solver, n_x: int, n_g: int, n_p: int):
        sizes = {"x0": n_x, "p": n_p, "lbx": n_x, "ubx": n_x, "lbg": n_g, "ubg": n_g, "lam_x0": n_x, "lam_g0": n_g}
        self.args = {name: np.zeros(sizes[name]) for name in solver.name_in()}
        self.bound = BoundFunction(solver, list(self.args.values()))
        self.res = dict(zip(solver.name_out(), self.bound.res))

    def __call__(self, **args) -> tuple[dict, dict]:
        for name, a in self.args.items():
            a[...] = args.get(name, 0.0)
        self.bound()
        return {k: v.copy() for k, v in self.res.items()}, self.bound.buffer.stats()


def _assembled(ca, n_p: int, n_l: int, dz, h_cell, pairs, step_h, track_h):
    """The defects' Jacobian and the Lagrangian's Hessian (upper triangle) as sparse MX from the
    cells' derivatives (:func:`_cell_blocks`): ``dz`` the defect's derivatives by (x, u, d) per
    defect, ``h_cell`` the second derivatives of lam_g' g for the cell pairs ``pairs``, and the
    objective's: ``step_h`` (n_s,) the power steps' sigma * weight, ``track_h`` (n_s,) the
    tracking's sigma * weight * factor^2 (each times 2 here)."""
    m = n_l - 1
    n_s, o_d = n_p * m, n_p * n_l
    o_x = o_d + n_l
    n_x = o_x + n_s
    pp, kk = np.repeat(np.arange(n_p), m), np.tile(np.arange(m), n_p)
    j = np.arange(n_s)
    cell = pp * n_l + kk
    var = (o_x + j - 1, cell, o_d + kk)  # variable index of the cell's (x, u, d); no x at k = 0
    has_x = kk >= 1
    sel = np.nonzero(has_x)[0]
    jac = _sparse(ca, np.r_[j, j, sel, j], np.r_[var[1], var[2], var[0][sel], o_x + j],
                  ca.vertcat(dz[1], dz[2], dz[0][sel.tolist()], -ca.DM.ones(n_s)), (n_s, n_x))
    rows, cols, vals, sign = [], [], [], []
    for h, (a, b) in zip(h_cell, pairs):
        keep = has_x if 0 in (a, b) else np.ones(n_s, bool)
        rows.append(np.minimum(var[a][keep], var[b][keep]))
        cols.append(np.maximum(var[a][keep], var[b][keep]))
        vals.append(h if keep.all() else h[np.nonzero(keep)[0].tolist()])
        sign.append(np.ones(int(keep.sum())))
    # The objective: the power steps tridiagonal, the tracking on the states' diagonal.
    for r, cl, sg in ((cell + 1, cell + 1, 1.0), (cell, cell, 1.0), (cell, cell + 1, -1.0)):
        rows.append(r)
        cols.append(cl)
        vals.append(2 * step_h)
        sign.append(np.full(n_s, sg))
    rows.append(o_x + j)
    cols.append(o_x + j)
    vals.append(2 * track_h)
    sign.append(np.ones(n_s))
    hess = _sparse(ca, np.concatenate(rows), np.concatenate(cols), ca.vertcat(*vals), (n_x, n_x), np.concatenate(sign))
    return jac, hess


def _base_options(grad_f, jac_g, hess_lag, max_iter: int) -> dict:
    """IPOPT's options for the plate NLP, with its assembled derivative functions."""
    return {
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "print_time": False,
        "calc_lam_p": False,  # sensitivities to the parameters are not used; they cost a second build
        "no_nlp_grad": True,  # nor is the Lagrangian's gradient (IPOPT returns lam_x)
        "grad_f": grad_f,
        "jac_g": jac_g,
        "hess_lag": hess_lag,
        "ipopt.tol": 1e-8,
        "ipopt.acceptable_tol": 1e-6,
        "ipopt.max_iter": max_iter,
        "ipopt.mu_strategy": "adaptive",
        "ipopt.bound_mult_init_method": "mu-based",
        # IPOPT still refines a solve whose residual is too large; the one refinement it
        # forced on every solve cost 10-13 % of the CPU time of a solve (totem, 4 totems),
        # with the same iterations on every case of benchmarks/optimize.py.
        "ipopt.min_refinement_steps": 0,
    }


class PlateProblem:
    """The NLP for a plate of a given shape, built once; :meth:`solve` takes the data.

    The derivatives IPOPT needs are assembled here rather than generated by CasADi over the
    whole graph: the problem is separable per cell (part, layer), each defect depending only
    on its cell's ILT, power and dwell and on the next state, and the objective is diagonal in
    the states and tridiagonal in the powers. One cell's derivatives come from CasADi AD on
    scalar symbols (:func:`_cell_blocks`) and are mapped over the cells into sparsities known
    in advance. CasADi's own generation (sparsity detection and colouring of the Hessian of
    the Lagrangian over 3000 SX variables) made a totem's build 0.4 s; assembled, it is ~20 ms
    (benchmarks/optimize.py, docs/benchmarks.md).
    """

    def __init__(self, n_parts: int, n_layers: int, mat: ThermalConstants, power_min_w: float, power_max_w: float,
                 max_iter: int = 200):
        import casadi as ca

        t0 = time.perf_counter()
        if n_layers < 2:
            raise PlannerError("optimize needs at least 2 layers")
        self.n_parts, self.n_layers = n_parts, n_layers
        self.mat = mat
        self.power_min_w, self.power_max_w = power_min_w, power_max_w
        n_p, n_l = n_parts, n_layers
        m = n_l - 1  # states per part: the ILT before layers 1..N-1; defects: layers 0..N-2
        n_cells, n_s = n_p * n_l, n_p * m
        n_blocks = -(-n_s // _BLOCK)
        n_pad = n_blocks * _BLOCK
        o_d, o_x = n_cells, n_cells + n_l  # where the dwells and the states start in the variables
        n_x = o_x + n_s
        self._n_pad = n_pad

        xv = ca.MX.sym("x", n_x)
        u, d, x = xv[:o_d], xv[o_d:o_x], xv[o_x:]
        # Parameters (see _parameters), per defect j = (part p, layer k), part-major like the
        # states: the layer map's scaled coefficients (padded to whole blocks); for state j
        # (the ILT of layer k+1) its tracking factor and weight and the weight of the power
        # step into layer k+1. Per cell the energy per unit u; per part the scaled start ILT;
        # the objective's constant part and its dwell weight.
        sizes = [n_pad] * 5 + [n_s] * 3 + [n_cells, n_p, 2]
        pv = ca.MX.sym("p", int(np.sum(sizes)))
        pieces = ca.vertsplit(pv, np.r_[0, np.cumsum(sizes)].tolist())
        coef = pieces[:5]
        track_a, track_w, dpower_w, energy_w, x0, const = pieces[5:]

        # Each defect's cell: its ILT (x0 or the state before), power and dwell; and the power
        # of the layer after, for the power steps.
        def per_part(v, lo, hi, stride):
            return ca.vertcat(*[v[p * stride + lo: p * stride + hi] for p in range(n_p)])

        x_cell = ca.vertcat(*[ca.vertcat(x0[p], x[p * m: p * m + m - 1]) for p in range(n_p)])
        u_cell, u_next = per_part(u, 0, m, n_l), per_part(u, 1, n_l, n_l)
        d_cell = ca.repmat(d[:m], n_p, 1)

        def blocks(v):
            return ca.reshape(ca.vertcat(v, ca.DM.zeros(n_pad - n_s)) if v.numel() < n_pad else v, _BLOCK, n_blocks)

        def cells(v):
            return ca.reshape(v, n_pad, 1)[:n_s]

        lam_g = ca.MX.sym("lam_g", n_s)
        sigma = ca.MX.sym("sigma")
        fns, pairs = _cell_blocks()
        args = [blocks(v) for v in (x_cell, u_cell, d_cell, *coef)]
        gcon = cells(fns["nxt"].map(n_blocks)(*args)) - x  # predicted ILT of layer k+1 minus its state
        nxt, *dz = (cells(v) for v in fns["jac"].map(n_blocks)(*args))
        h_cell = fns["hess"].map(n_blocks)(*args, blocks(lam_g))
        h_cell = [cells(v) for v in (h_cell if isinstance(h_cell, (list, tuple)) else [h_cell])]

        err = track_a * x - 1.0 / TRACK_UNIT  # (ILT - T_ref) / T_ref / 1 %
        step = u_next - u_cell  # scaled power change into layer k+1
        objective = (ca.dot(track_w, err * err) + const[1] * ca.sum1(d) + ca.dot(energy_w, u) + const[0]
                     + ca.dot(dpower_w, step * step))
        push = 2 * dpower_w * step
        grad = ca.vertcat(
            energy_w + ca.vertcat(*[ca.vertcat(0, push[p * m: (p + 1) * m]) - ca.vertcat(push[p * m: (p + 1) * m], 0)
                                    for p in range(n_p)]),
            const[1] * ca.DM.ones(n_l), 2 * track_w * track_a * err)

        jac, hess = _assembled(ca, n_p, n_l, dz, h_cell, pairs, sigma * dpower_w, sigma * track_w * track_a * track_a)

        self._opts_base = _base_options(ca.Function("nlp_grad_f", [xv, pv], [objective, grad]),
                                        ca.Function("nlp_jac_g", [xv, pv], [nxt - x, jac]),
                                        ca.Function("nlp_hess_l", [xv, pv, sigma, lam_g], [hess]), max_iter)
        self._nlp = {"x": xv, "p": pv, "f": objective, "g": gcon}
        self._solvers: dict[tuple, _Call] = {}
        self._newton = None  # planner.ocp.newton.ActiveSetNewton, built on first use
        self.n_x = n_x
        self.n_g = n_s
        self.n_par = pv.numel()  # parameters
        self._solver(False, None)  # build the default solver now, so build_s is honest
        self.build_s = time.perf_counter() - t0

    def derivative_functions(self) -> dict:
        """The NLP's derivatives as CasADi functions of (x, p) (hess_lag also of sigma and
        lam_g): ``grad_f`` -> (f, grad f), ``jac_g`` -> (g, dg/dx), ``hess_lag`` -> the upper
        triangle of sigma grad^2 f + sum lam_g grad^2 g; what IPOPT is given."""
        return {k: self._opts_base[k] for k in ("grad_f", "jac_g", "hess_lag")}

    def stages(self) -> tuple[np.ndarray, np.ndarray]:
        """The layer (stage) and the place within it of every variable and then every
        constraint, both (n_x + n_g,): layer k holds its powers u[:, k], its dwell d[k], its
        defects (ILT of layer k+1 predicted minus state) and the states x[:, k+1]. Sorted so,
        the KKT matrix is a band of width ~3 P + 1 (planner.ocp.newton)."""
        n_p, n_l = self.n_parts, self.n_layers
        m = n_l - 1
        p_u, k_u = np.divmod(np.arange(n_p * n_l), n_l)
        p_s, k_s = np.divmod(np.arange(n_p * m), m)
        stage = np.concatenate([k_u, np.arange(n_l), k_s, k_s])
        place = np.concatenate([p_u, np.full(n_l, n_p), 2 * n_p + 1 + p_s, n_p + 1 + p_s])
        return stage, place

    def _solver(self, warm: bool, time_limit_s: float | None, profile: str = "plan") -> _Call:
        import casadi as ca

        key = (warm, time_limit_s, profile)
        if key not in self._solvers:
            opts = dict(self._opts_base)
            if warm:
                opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-9,
                             "ipopt.warm_start_mult_bound_push": 1e-9, "ipopt.mu_init": 1e-6})
                if profile == "mpc":
                    # A receding window's warm start is one layer off the optimum: a monotone
                    # barrier from mu 1e-6 to a 1e-6 tolerance (1e-6 of a layer's 1 % error)
                    # took half the time of the plan's settings (benchmarks/mpc.py).
                    opts.update({"ipopt.tol": 1e-6, "ipopt.mu_strategy": "monotone"})
            if time_limit_s is not None:
                opts["ipopt.max_wall_time"] = float(time_limit_s)
            self._solvers[key] = _Call(ca.nlpsol("plan", "ipopt", self._nlp, opts), self.n_x, self.n_g, self.n_par)
        return self._solvers[key]

    def _parameters(self, data: PlateData, weights: Weights, smooth: np.ndarray, c: LayerCoefficients) -> np.ndarray:
        """The parameter vector of one plate: the constructor's pieces, in order.

        The weights are folded into per-cell factors, and what does not depend on the
        variables (the energy at u = 0, the tracking of a layer-0 ILT) into one constant, so
        the objective is the module docstring's.
        """
        n_p, n_l = self.n_parts, self.n_layers
        act = np.asarray(data.active, dtype=bool)
        span = self.power_max_w - self.power_min_w
        track = weights.track * act
        track[:, : data.buffer_layers] = 0.0
        a = np.broadcast_to(T_SCALE_K / (np.asarray(data.t_ref_k, float)[:, None] * TRACK_UNIT), (n_p, n_l))
        x0 = np.asarray(data.ilt0_k, float) / T_SCALE_K
        te = np.where(act, data.exposure_s, 0.0)
        constant = (weights.energy * self.power_min_w * te.sum() / ENERGY_UNIT_J
                    + np.sum(track[:, 0] * (a[:, 0] * x0 - 1.0 / TRACK_UNIT) ** 2))
        # Written piece by piece into one new vector (np.r_ / concatenate of eleven pieces cost
        # a quarter of a millisecond per MPC step); the padding cells get harmless coefficients.
        n_s, n_pad = n_p * (n_l - 1), self._n_pad
        out = np.empty(self.n_par)
        at = 0
        for v in _scaled_coefficients(c, self.power_min_w, span):
            block = out[at: at + n_pad]
            block[:n_s].reshape(n_p, n_l - 1)[...] = np.broadcast_to(v, (n_p, n_l))[:, :-1]
            block[n_s:] = 1.0
            at += n_pad
        for v in (a[:, 1:], track[:, 1:], weights.dpower * (span / DPOWER_UNIT_W) ** 2 * smooth[:, 1:]):
            out[at: at + n_s].reshape(n_p, n_l - 1)[...] = v
            at += n_s
        out[at: at + n_p * n_l] = (weights.energy * span / ENERGY_UNIT_J * te).ravel()
        at += n_p * n_l
        out[at: at + n_p] = x0
        out[at + n_p:] = (constant, weights.idt * IDT_SCALE_S)
        return out

    def decision_space(self, data: PlateData, bounds: Bounds,
                       coefficients: LayerCoefficients | None = None) -> "DecisionSpace":
        """The bounds of the scaled decisions [u (P*N), d (N), x (P*(N-1))] for one plate's data,
        the power-smoothness mask and the layer coefficients: what every solve starts from."""
        n_p, n_l = self.n_parts, self.n_layers
        span = self.power_max_w - self.power_min_w
        act = np.asarray(data.active, dtype=bool)
        c = data.coefficients(self.mat) if coefficients is None else coefficients
        fixed = np.zeros((n_p, n_l), dtype=bool)
        fixed[:, : data.buffer_layers] = True
        fixed |= ~act
        if bounds.fix_power:
            fixed[:] = True
        # Smoothness is asked of the planned powers only: the step from the buffer's nominal
        # power to the first planned one is free (else it would buy dwell instead).
        smooth = np.zeros((n_p, n_l))
        smooth[:, 1:] = ~fixed[:, 1:] & ~fixed[:, :-1]

        u_nom = (bounds.power_nominal_w - self.power_min_w) / span if span > 0 else 0.0
        u_lo = np.zeros((n_p, n_l))
        u_hi = np.ones((n_p, n_l))
        u_lo[fixed] = u_nom
        u_hi[fixed] = u_nom
        d_hi = np.full(n_l, bounds.max_idt_s / IDT_SCALE_S)
        # The dwell after the last buffer layer's recoat already belongs to the first planned
        # layer (it decides when that layer starts), so a hot start can be cooled.
        d_hi[: max(data.buffer_layers - 1, 0)] = 0.0
        if bounds.no_dwell:
            d_hi[:] = 0.0
        if bounds.no_first_dwell:
            d_hi[0] = 0.0
        n_x_states = n_p * (n_l - 1)
        lbx = np.concatenate([u_lo.ravel(), np.zeros(n_l), np.full(n_x_states, 0.05)])
        ubx = np.concatenate([u_hi.ravel(), d_hi, np.full(n_x_states, 10.0)])
        return DecisionSpace(c, smooth, float(u_nom), lbx, ubx)

    def solve(self, data: PlateData, bounds: Bounds, weights: Weights, x0: np.ndarray | None = None,
              lam_x0: np.ndarray | None = None, lam_g0: np.ndarray | None = None,
              time_limit_s: float | None = None, profile: str = "plan",
              coefficients: LayerCoefficients | None = None, newton: bool = False) -> Solution:
        """Solve for one plate's data; x0, lam_x0, lam_g0 a warm start (all three: IPOPT's warm
        start; x0 alone: a primal start); time_limit_s IPOPT's wall-clock limit [s]; profile
        "plan" or "mpc" (the warm solver's settings for a receding window); coefficients
        ``data.coefficients(mat)`` when the caller has them already (an MPC window's are a
        slice of the plate's). ``newton``: with a warm start, try the active-set Newton method
        (:mod:`planner.ocp.newton`) first and call IPOPT only if it does not converge."""
        n_p, n_l = self.n_parts, self.n_layers
        if data.shape != (n_p, n_l):
            raise ValueError(f"data shape {data.shape} != problem shape {(n_p, n_l)}")
        span = self.power_max_w - self.power_min_w
        space = self.decision_space(data, bounds, coefficients)
        c, smooth, u_nom, lbx, ubx = space.coefficients, space.smooth, space.u_nominal, space.lbx, space.ubx

        if x0 is None:
            x0 = self.initial_guess(data, bounds, u_nom, c)
        x0 = np.clip(np.asarray(x0, float), lbx, ubx)
        warm = lam_x0 is not None and lam_g0 is not None
        params = self._parameters(data, weights, smooth, c)
        t0 = time.perf_counter()
        solver, newton_its, newton_status = "ipopt", 0, ""
        if newton and warm:
            if self._newton is None:
                from planner.ocp.newton import ActiveSetNewton

                self._newton = ActiveSetNewton(self)
            nr = self._newton.solve(x0, lam_g0, params, lbx, ubx)
            newton_its, newton_status = nr.iterations, nr.status
            if nr.success:
                res = {"x": nr.x, "f": np.array([nr.f]), "lam_x": nr.lam_x, "lam_g": nr.lam_g}
                stats = {"return_status": nr.status, "success": True, "iter_count": nr.iterations}
                solver = "newton"
        if solver == "ipopt":
            call = self._solver(warm, time_limit_s, profile)
            args = dict(x0=x0, p=params, lbx=lbx, ubx=ubx)
            if warm:
                args.update(lam_x0=lam_x0, lam_g0=lam_g0)
            try:
                res, stats = call(**args)
            except RuntimeError as exc:  # CasADi raises on evaluation errors (NaN in the model)
                raise PlannerError(f"optimize: the solver failed ({str(exc).splitlines()[0][:120]})") from None
            if newton_its or newton_status:
                solver = f"ipopt (newton: {newton_status})"
        solve_s = time.perf_counter() - t0
        xs = res["x"]
        n_cells = n_p * n_l
        power = self.power_min_w + span * xs[:n_cells].reshape(n_p, n_l)
        idt = IDT_SCALE_S * xs[n_cells: n_cells + n_l]
        ilt = np.empty((n_p, n_l))
        ilt[:, 0] = data.ilt0_k
        ilt[:, 1:] = T_SCALE_K * xs[n_cells + n_l:].reshape(n_p, n_l - 1)
        return Solution(
            power_w=power, idt_s=np.maximum(idt, 0.0), ilt_k=ilt, objective=float(res["f"][0]),
            status=str(stats.get("return_status", "unknown")), success=bool(stats.get("success", False)),
            iterations=int(stats.get("iter_count", -1)) + (newton_its if solver != "newton" else 0),
            solve_s=solve_s, build_s=self.build_s, x=xs, lam_x=res["lam_x"], lam_g=res["lam_g"], solver=solver,
        )

    def initial_guess(self, data: PlateData, bounds: Bounds, u_nom: float,
                      c: LayerCoefficients | None = None) -> np.ndarray:
        """The start of a cold solve: the model's ideal switched rule (:mod:`planner.ocp.rule`).

        Its vectorised steady form where that is the map's own trajectory to within
        ``_START_DEFECT_K`` on every layer (a single part whose window holds T_ref), else the
        rule layer by layer. On the totem either start takes IPOPT 6 iterations, against 18
        from nominal power without dwell; on the plate of 2 totems and 2 pyramids, where the
        shared dwell overcools the totems, the steady start leaves defects up to 340 K and
        takes 24 iterations, the sequential one 17.
        """
        if c is None:
            c = data.coefficients(self.mat)
        ilt, power, idt = self._steady_rule(data, bounds, c)
        act = np.asarray(data.active, dtype=bool)
        defect = np.where(act[:, :-1], next_ilt(c, ilt, power, idt)[:, :-1] - ilt[:, 1:], 0.0)
        if np.max(np.abs(defect), initial=0.0) > _START_DEFECT_K:
            ilt, power, idt = self._sequential_rule(data, bounds, c)
        span = self.power_max_w - self.power_min_w
        u = np.where(act, (power - self.power_min_w) / span, u_nom) if span > 0 else np.zeros(power.shape)
        return np.concatenate([u.ravel(), idt / IDT_SCALE_S, np.clip(ilt[:, 1:] / T_SCALE_K, 0.05, 10.0).ravel()])

    def _steady_rule(self, data: PlateData, bounds: Bounds, c: LayerCoefficients):
        """The switched rule with every planned ILT already on T_ref, vectorised over layers:
        (ILT [K], power [W], dwell [s]) of shapes (P, N), (P, N), (N,).

        The buffer layers at nominal power, then the dwell after the last of them that cools
        the plate to T_ref; from the first planned layer on, every ILT on T_ref, the power
        that keeps it there clipped to the window and, where that is below P_low, the dwell
        that cools the layer back to T_ref (the plate waits for the part that needs it
        longest). Where the window cannot hold T_ref, or the plate's dwell overcools a part,
        these ILTs are not the map's: multiple shooting accepts that as a start.
        """
        act = np.asarray(data.active, dtype=bool)
        n_p, n_l = self.n_parts, self.n_layers
        b = min(data.buffer_layers, n_l - 1)
        t_ref = np.asarray(data.t_ref_k, float)[:, None]
        lo, hi, nominal = self.power_min_w, self.power_max_w, bounds.power_nominal_w
        max_idt = 0.0 if bounds.no_dwell else bounds.max_idt_s
        ilt = np.broadcast_to(t_ref, (n_p, n_l)).copy()
        power = np.full((n_p, n_l), nominal)
        idt = np.zeros(n_l)
        # The buffer: nominal power and, after its last layer, the dwell that cools to T_ref.
        t = np.asarray(data.ilt0_k, float).copy()
        slope, base = c.slope.T, (c.offset_k + c.gain_k_per_w * nominal).T
        for k in range(b):
            ilt[:, k] = t
            t = np.where(act[:, k], slope[k] * t + base[k], t)
        if b > 0:
            ck = c.map(lambda v: v[:, b - 1])
            idt[b - 1] = min(float(np.max(np.where(act[:, b - 1], dwell_to_reach(ck, t, t_ref[:, 0]), 0.0))), max_idt)
            t = np.where(act[:, b - 1], off_phase_k(t, ck.t_inf_k, ck.tau_s, idt[b - 1]), t)
        ilt[:, b] = t
        with np.errstate(divide="ignore", invalid="ignore"):
            free = np.clip(power_to_reach(c, ilt, t_ref), lo, hi)
        if not bounds.fix_power:  # a layer whose power does nothing (no exposure) keeps nominal
            power[:, b:] = np.where(act[:, b:] & (c.gain_k_per_w[:, b:] > 0), free[:, b:], nominal)
        need = np.where(act, dwell_to_reach(c, pre_dwell(c, ilt, power), t_ref), 0.0)
        idt[b:] = np.clip(need[:, b:].max(axis=0), 0.0, max_idt)
        return ilt, power, idt

    def _sequential_rule(self, data: PlateData, bounds: Bounds, c: LayerCoefficients):
        """:func:`planner.ocp.rule.switched_rule` (layer by layer over Python floats, ~10 ms
        for 1000 layers of one part) as (ILT [K], power [W], dwell [s]) of shapes (P, N), (P, N),
        (N,)."""
        r = switched_rule(c, data.active, data.ilt0_k, data.t_ref_k, data.buffer_layers, self.power_min_w,
                          self.power_max_w, bounds.power_nominal_w, bounds.max_idt_s, fix_power=bounds.fix_power,
                          no_dwell=bounds.no_dwell)
        return r.ilt_k, r.power_w, r.idt_s


@lru_cache(maxsize=8)
def cached_problem(n_parts: int, n_layers: int, mat: ThermalConstants, power_min_w: float, power_max_w: float,
                   max_iter: int = 200) -> PlateProblem:
    """One built problem per shape and constants: re-plans with new data reuse it."""
    return PlateProblem(n_parts, n_layers, mat, power_min_w, power_max_w, max_iter)
