"""Time `planner optimize`'s NLP on the totem and 4-part plates, against scipy.optimize.

    .venv/bin/python benchmarks/optimize.py              # ~3 min on a 2-core machine
    .venv/bin/python benchmarks/optimize.py --repeat 9 --no-scipy --no-generated

In one process (interpreter start-up, imports and slicing not timed; one warm-up call before
each median):

- Cases: the totem (``examples/stl/totem.stl``, 1000 layers), a plate of 4 totems (4 x 1000
  layers), the test suite's plate of 2 totems + 2 inverted pyramids (1000 and 333 layers)
  and the pyramid alone (333 layers), each sliced into a temporary workspace by planner's
  own ``run_slice``; the default thermal model, T_ref 650 C (pyramids 620 C), buffer 100
  layers, the default weights and window.
- end to end = ``arrange`` + ``plate_data`` (layer table and model -> data) + the problem +
  ``solve``. "first build" constructs ``PlateProblem`` (the first plan of a shape in a
  process), "cached" takes it from ``cached_problem`` (every later plan of that shape).
- build = ``PlateProblem(...)``; solve = ``PlateProblem.solve``, cold (its own start, the
  switched rule); IPOPT = the solver call inside it. re-plan = T_ref lowered by 10 K, started
  from the previous solution with its multipliers (the API's warm start), and from its
  primal alone (what ``planner optimize`` takes from the workspace's plan.csv). optimize
  stage = ``run_optimize`` on the sliced workspace (single parts: plates also re-plan every
  part alone for the comparison in plan.json).
- Peers, on the same objective:
  CasADi-generated derivatives: the same NLP written the direct way, SX over all cells, with
  ``nlpsol`` generating grad_f, jac_g and hess_lag itself (how PlateProblem was built
  before), from the same start;
  scipy L-BFGS-B: single shooting over (P, tau_idt) with the exact gradient by an adjoint
  pass over the affine layer map in numpy, from the same start and (single parts) from
  nominal power without dwell; scipy SLSQP, the same, on the 333-layer pyramid.
  "to IPOPT's optimum" is the time of scipy's first evaluation within 1e-6 (relative) of
  IPOPT's objective; "solve" runs until scipy stops (or --scipy-budget).

A benchmark prints ratios; it asserts nothing about seconds (style.md).
"""

from __future__ import annotations

import os

# scipy's L-BFGS-B calls BLAS on vectors of a few thousand: OpenBLAS's threads only contend
# on 2 busy cores (L-BFGS-B 3x to 6x slower here). One thread is the fair peer; it changes
# planner's solve by less than the noise. Set before numpy loads; the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import importlib.metadata as md
import math
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from measure import cpu_model, median_time  # noqa: E402  (benchmarks/measure.py)

ROOT = Path(__file__).resolve().parents[1]
STL = ROOT / "examples" / "stl"
SAME_OPTIMUM_REL = 1e-6  # scipy "reaches the optimum" within this of IPOPT's objective

# Goals of issue 4 on the 2-core reference machine.
TOTEM_E2E_GOAL_S = 0.150
TOTEM_SOLVE_GOAL_S = 0.040
PLATE_E2E_GOAL_S = 0.400
SCIPY_RATIO_GOAL = 20.0


# --- the cases ---------------------------------------------------------------------------


def sliced(folder: Path, name: str, parts: list[tuple[str, float]]):
    """The layer table of these STL files (name, x offset mm), sliced by planner into folder/name."""
    from planner.artefacts.layers import LayerTable
    from planner.config import Config
    from planner.slicing.stage import PartSpec, run_slice
    from planner.workspace import Workspace

    work = folder / name
    specs = [PartSpec(STL / f"{stl}.stl", None, (dx, 0.0)) for stl, dx in parts]
    run_slice(specs, Workspace(work), Config(), "benchmark")
    return LayerTable.from_csv(work / "layers.csv")


@dataclasses.dataclass
class Case:
    name: str
    table: object
    opts: object
    cfg: object
    model: object

    def data(self):
        from planner.ocp.stage import arrange, plate_data

        plate = arrange(self.table)
        return plate, plate_data(plate, self.model, self.cfg, self.opts)

    def problem_args(self, plate):
        p = self.cfg.process
        return len(plate.parts), plate.shape[1], self.model.constants, p.power_min_w, p.power_max_w

    @property
    def bounds(self):
        from planner.ocp.stage import bounds_of

        return bounds_of(self.cfg, self.opts)


def cases(folder: Path) -> list[Case]:
    from planner.config import Config
    from planner.ocp.problem import Weights
    from planner.ocp.stage import OptimizeOptions
    from planner.thermal.modelfile import DEFAULT_MODEL, read_model

    cfg = Config()
    model = read_model(DEFAULT_MODEL)
    t_ref = {"": 923.15, "inverted_pyramid": 893.15, "inverted_pyramid-2": 893.15}
    opts = OptimizeOptions(t_ref_k=t_ref, buffer_layers=100, max_idt_s=cfg.machine.max_idt_s, weights=Weights(),
                           compare_sequential=False, warm_start=False)
    plates = {
        "totem": [("totem", 0.0)],
        "4 totems": [("totem", x) for x in (-60.0, -20.0, 20.0, 60.0)],
        "2 totems + 2 pyramids": [("totem", -60.0), ("totem", -20.0), ("inverted_pyramid", 20.0),
                                  ("inverted_pyramid", 60.0)],
        "pyramid": [("inverted_pyramid", 0.0)],
    }
    return [Case(name, sliced(folder, name.replace(" ", "_"), parts), opts, cfg, model) for name, parts in plates.items()]


# --- peer 1: the same NLP with CasADi-generated derivatives -------------------------------


def generated_problem(n_p: int, n_l: int, mat, power_min_w: float, power_max_w: float):
    """(nlpsol, parameter function) of the documented NLP written directly over all cells in SX,
    every derivative left to CasADi (grad_f, jac_g and the Hessian of the Lagrangian with
    sparsity detection): how PlateProblem was built before it assembled them per cell."""
    import casadi as ca

    from planner.ocp import problem as op
    from planner.thermal.affine import next_ilt

    n_cells, span = n_p * n_l, power_max_w - power_min_w
    u, d, x = ca.SX.sym("u", n_cells), ca.SX.sym("d", n_l), ca.SX.sym("x", n_p * (n_l - 1))
    coef = [ca.SX.sym(k, n_cells) for k in ("slope", "offset", "gain", "t_inf", "tau")]
    te, track, smooth, tref = (ca.SX.sym(k, n_cells) for k in ("te", "track", "smooth", "tref"))
    ilt0, w = ca.SX.sym("ilt0", n_p), ca.SX.sym("w", 4)
    power = power_min_w + span * u
    ilt = ca.vertcat(*[ca.vertcat(ilt0[p], op.T_SCALE_K * x[p * (n_l - 1):(p + 1) * (n_l - 1)]) for p in range(n_p)])
    nxt = next_ilt(tuple(coef), ilt, power, ca.repmat(op.IDT_SCALE_S * d, n_p, 1))
    g = ca.vertcat(*[nxt[p * n_l: p * n_l + n_l - 1] / op.T_SCALE_K - x[p * (n_l - 1):(p + 1) * (n_l - 1)]
                     for p in range(n_p)])
    err = (ilt - tref) / tref / op.TRACK_UNIT
    steps = ca.vertcat(*[smooth[p * n_l + 1:(p + 1) * n_l]
                         * ((power[p * n_l + 1:(p + 1) * n_l] - power[p * n_l:(p + 1) * n_l - 1]) / op.DPOWER_UNIT_W) ** 2
                         for p in range(n_p)])
    f = (w[0] * ca.sum1(track * err ** 2) + w[1] * op.IDT_SCALE_S * ca.sum1(d)
         + w[2] * ca.sum1(te * power) / op.ENERGY_UNIT_J + w[3] * ca.sum1(steps))
    nlp = {"x": ca.vertcat(u, d, x), "p": ca.vertcat(*coef, te, track, smooth, tref, ilt0, w), "f": f, "g": g}
    solver = ca.nlpsol("generated", "ipopt", nlp, {
        "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "calc_lam_p": False,
        "ipopt.tol": 1e-8, "ipopt.acceptable_tol": 1e-6, "ipopt.mu_strategy": "adaptive",
        "ipopt.bound_mult_init_method": "mu-based"})

    def params(data, weights, smooth_cells, mat=mat):
        c = data.coefficients(mat)
        act = np.asarray(data.active, bool)
        tracked = act.copy()
        tracked[:, : data.buffer_layers] = False
        return np.concatenate([c.slope.ravel(), c.offset_k.ravel(), c.gain_k_per_w.ravel(), c.t_inf_k.ravel(),
                               c.tau_s.ravel(), np.where(act, data.exposure_s, 0.0).ravel(), tracked.ravel(),
                               smooth_cells.ravel(), np.repeat(data.t_ref_k, n_l), data.ilt0_k, weights.vector()])
    return solver, params


# --- peer 2: scipy, single shooting with an adjoint gradient -------------------------------


class SingleShooting:
    """The documented objective as a function of the free powers and dwells alone.

    z = (u of the free cells, d of the free layers), scaled like the NLP (u = (P - P_low) /
    span, d = tau_idt / 10 s); the ILTs follow from the affine layer map, layer by layer.
    The gradient is one adjoint pass back over the same map: exact, at the cost of ~1 more
    function evaluation.
    """

    def __init__(self, problem, data, bounds, weights):
        from planner.ocp import problem as op

        self.op, self.data, self.w = op, data, weights
        n_p, n_l = data.shape
        self.lo, self.span = problem.power_min_w, problem.power_max_w - problem.power_min_w
        act = np.asarray(data.active, bool)
        c = data.coefficients(problem.mat)
        self.sl, self.of, self.ga, self.ti, self.ta = c.slope, c.offset_k, c.gain_k_per_w, c.t_inf_k, c.tau_s
        fixed = np.zeros((n_p, n_l), bool)
        fixed[:, : data.buffer_layers] = True
        fixed |= ~act
        if bounds.fix_power:
            fixed[:] = True
        self.smooth = np.zeros((n_p, n_l))
        self.smooth[:, 1:] = ~fixed[:, 1:] & ~fixed[:, :-1]
        d_hi = np.full(n_l, bounds.max_idt_s / op.IDT_SCALE_S)
        d_hi[: max(data.buffer_layers - 1, 0)] = 0.0
        if bounds.no_dwell:
            d_hi[:] = 0.0
        self.free_u, self.free_d = ~fixed, d_hi > 0
        self.u_fixed = (bounds.power_nominal_w - self.lo) / self.span
        self.box = [(0.0, 1.0)] * int(self.free_u.sum()) + [(0.0, float(h)) for h in d_hi[self.free_d]]
        self.tracked = act.copy()
        self.tracked[:, : data.buffer_layers] = False
        self.tref = np.asarray(data.t_ref_k, float)[:, None]
        self.te = np.where(act, data.exposure_s, 0.0)
        self.evaluations = 0

    def nlp_box(self, n_x: int) -> tuple[np.ndarray, np.ndarray]:
        """PlateProblem's bounds on its variables (u, d, states) for the same plate."""
        n_p, n_l = self.data.shape
        u_lo, u_hi = np.zeros((n_p, n_l)), np.ones((n_p, n_l))
        u_lo[~self.free_u] = u_hi[~self.free_u] = self.u_fixed
        d_hi = np.zeros(n_l)
        d_hi[self.free_d] = [hi for _, hi in self.box[int(self.free_u.sum()):]]
        n_s = n_x - n_p * n_l - n_l
        return (np.r_[u_lo.ravel(), np.zeros(n_l), np.full(n_s, 0.05)],
                np.r_[u_hi.ravel(), d_hi, np.full(n_s, 10.0)])

    def z_of(self, x_nlp: np.ndarray) -> np.ndarray:
        n_p, n_l = self.data.shape
        u, d = x_nlp[: n_p * n_l].reshape(n_p, n_l), x_nlp[n_p * n_l: n_p * n_l + n_l]
        return np.concatenate([u[self.free_u], d[self.free_d]])

    def controls(self, z):
        n_p, n_l = self.data.shape
        u = np.full((n_p, n_l), self.u_fixed)
        u[self.free_u] = z[: int(self.free_u.sum())]
        d = np.zeros(n_l)
        d[self.free_d] = z[int(self.free_u.sum()):]
        return u, d

    def __call__(self, z):
        """(objective, gradient in z)."""
        op, w = self.op, self.w
        self.evaluations += 1
        u, d = self.controls(z)
        power, idt = self.lo + self.span * u, op.IDT_SCALE_S * d
        e = np.exp(-idt / self.ta)  # (P, N) by broadcasting
        a = self.sl * e  # ILT_k+1 = a_k ILT_k + b_k, the map for these controls
        b = (self.of + self.ga * power - self.ti) * e + self.ti
        n_p, n_l = a.shape
        ilt = np.empty((n_p, n_l))
        for p in range(n_p):  # the one sequential part: a scalar recurrence per part
            t, row, ap, bp = float(self.data.ilt0_k[p]), ilt[p], a[p].tolist(), b[p].tolist()
            for k in range(n_l):
                row[k] = t
                t = ap[k] * t + bp[k]
        err = np.where(self.tracked, (ilt - self.tref) / self.tref / op.TRACK_UNIT, 0.0)
        dp = np.diff(power, axis=1) / op.DPOWER_UNIT_W
        f = (w.track * np.sum(err ** 2) + w.idt * idt.sum() + w.energy * np.sum(power * self.te) / op.ENERGY_UNIT_J
             + w.dpower * np.sum(self.smooth[:, 1:] * dp ** 2))
        # Adjoint: lam_k = dJ/dILT_k = direct_k + a_k lam_k+1.
        direct = 2.0 * w.track * err / self.tref / op.TRACK_UNIT
        lam_next = np.empty((n_p, n_l))  # lam_k+1 for each layer k
        for p in range(n_p):
            lam, row, ap, dr = 0.0, lam_next[p], a[p].tolist(), direct[p].tolist()
            for k in range(n_l - 1, -1, -1):
                row[k] = lam
                lam = dr[k] + ap[k] * lam
        g_power = w.energy * self.te / op.ENERGY_UNIT_J + lam_next * self.ga * e
        step = 2.0 * w.dpower * self.smooth[:, 1:] * dp / op.DPOWER_UNIT_W
        g_power[:, 1:] += step
        g_power[:, :-1] -= step
        pre = self.sl * ilt + self.of + self.ga * power
        g_idt = w.idt - np.sum(lam_next * (pre - self.ti) * e / self.ta, axis=0)
        grad = np.concatenate([(self.span * g_power)[self.free_u], (op.IDT_SCALE_S * g_idt)[self.free_d]])
        return f, grad


def scipy_solve(ss: SingleShooting, z0: np.ndarray, method: str, target: float, budget_s: float):
    """Run scipy.optimize.minimize from z0: (total s, s to reach target or None, best objective
    seen, evaluations, whether scipy stopped by itself within budget_s)."""
    from scipy.optimize import minimize

    t0 = time.perf_counter()
    seen = {"best": math.inf, "reached": None}
    ss.evaluations = 0

    def fun(z):
        f, g = ss(z)
        seen["best"] = min(seen["best"], f)
        if seen["reached"] is None and f <= target:
            seen["reached"] = time.perf_counter() - t0
        if time.perf_counter() - t0 > budget_s:
            raise TimeoutError
        return f, g

    opts = ({"maxiter": 100000, "maxfun": 200000, "ftol": 1e-15, "gtol": 1e-12, "maxcor": 20}
            if method == "L-BFGS-B" else {"maxiter": 2000, "ftol": 1e-14})
    try:
        minimize(fun, z0, jac=True, method=method, bounds=ss.box, options=opts)
        finished = True
    except TimeoutError:
        finished = False
    return time.perf_counter() - t0, seen["reached"], seen["best"], ss.evaluations, finished


# --- the run -------------------------------------------------------------------------------


def machine() -> str:
    model = cpu_model()
    versions = ", ".join(f"{p} {md.version(p)}" for p in ("numpy", "scipy", "casadi"))
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    return (f"{os.cpu_count()} CPUs ({model}), Python {platform.python_version()}, {versions}; "
            f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}; load average {load}")


def fmt_ms(s):
    return "-" if s is None or not math.isfinite(s) else f"{s * 1e3:8.1f}"


def stage_time(case: Case, folder: Path, reps: int) -> float:
    """Median seconds of the whole optimize stage (run_optimize: plan.csv, plan.json, metrics,
    the switched rule for comparison) on the case's workspace, problem cached."""
    from planner.ocp.stage import run_optimize
    from planner.workspace import Workspace

    ws = Workspace(folder / case.name.replace(" ", "_"))
    return median_time(lambda: run_optimize(ws, case.cfg, "benchmark", case.model, case.opts), reps)[0]


def nominal_start(prob, data, bounds) -> np.ndarray:
    """The NLP's variables for nominal power, no dwell and the ILTs they give (the start
    PlateProblem used before it started from the switched rule)."""
    from planner.ocp import problem as op
    from planner.ocp.stage import resimulate

    n_p, n_l = data.shape
    power = np.full((n_p, n_l), bounds.power_nominal_w)
    ilt, _ = resimulate(data, prob.mat, power, np.zeros(n_l))
    u = (power - prob.power_min_w) / (prob.power_max_w - prob.power_min_w)
    return np.concatenate([u.ravel(), np.zeros(n_l), np.clip(ilt[:, 1:] / op.T_SCALE_K, 0.05, 10.0).ravel()])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--no-scipy", action="store_true", help="skip the scipy peers")
    ap.add_argument("--no-generated", action="store_true", help="skip the CasADi-generated-derivatives peer")
    ap.add_argument("--scipy-budget", type=float, default=120.0, help="seconds per scipy run before giving up")
    args = ap.parse_args()

    from planner.ocp.problem import PlateProblem, cached_problem

    print(machine())
    r = args.repeat
    rows, peers, notes = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for case in cases(folder):
            plate, data = case.data()
            pargs = case.problem_args(plate)
            b, w = case.bounds, case.opts.weights

            # The first problem in a process also loads CasADi's IPOPT plugin: not counted below.
            t0 = time.perf_counter()
            PlateProblem(*pargs)
            if not notes:
                notes.append(f"the process's first PlateProblem ({case.name}, loads the IPOPT plugin): "
                             f"{(time.perf_counter() - t0) * 1e3:.1f} ms")
            t_build, prob = median_time(lambda: PlateProblem(*pargs), r)

            def e2e(make):
                pl, dt = case.data()
                return make(*case.problem_args(pl)).solve(dt, b, w)

            t_first, _ = median_time(lambda: e2e(PlateProblem), max(3, r // 2))
            t_cached, _ = median_time(lambda: e2e(cached_problem), r)
            t_solve, sol = median_time(lambda: prob.solve(data, b, w), r)
            ipopt_s = statistics.median([prob.solve(data, b, w).solve_s for _ in range(r)])
            moved = dataclasses.replace(data, t_ref_k=data.t_ref_k - 10.0)
            t_warm, warm = median_time(lambda: prob.solve(moved, b, w, x0=sol.x, lam_x0=sol.lam_x, lam_g0=sol.lam_g), r)
            t_primal, primal = median_time(lambda: prob.solve(moved, b, w, x0=sol.x), r)
            t_stage = stage_time(case, folder, max(3, r // 2)) if len(plate.parts) == 1 else None
            rows.append(dict(name=case.name, shape=plate.shape, nx=len(sol.x), first=t_first, cached=t_cached,
                             build=t_build, solve=t_solve, ipopt=ipopt_s, its=sol.iterations, warm=t_warm,
                             warm_its=warm.iterations, primal=t_primal, primal_its=primal.iterations,
                             obj=sol.objective, status=sol.status, stage=t_stage))
            x_nominal = nominal_start(prob, data, b)
            t_nom, nom = median_time(lambda: prob.solve(data, b, w, x0=x_nominal), max(3, r // 2))
            notes.append(f"{case.name}: IPOPT from nominal power without dwell (the start before): {nom.iterations} "
                         f"iterations, {t_nom * 1e3:.1f} ms, objective {nom.objective:.6f}")

            ss = SingleShooting(prob, data, b, w)
            x0 = prob.initial_guess(data, b, ss.u_fixed)
            if not args.no_generated and case.name != "pyramid":
                t0 = time.perf_counter()
                gen, gen_params = generated_problem(*pargs)
                t_gen_build = time.perf_counter() - t0
                lbx, ubx = ss.nlp_box(len(sol.x))
                call = dict(x0=np.clip(x0, lbx, ubx), p=gen_params(data, w, ss.smooth), lbx=lbx, ubx=ubx, lbg=0.0,
                            ubg=0.0)
                t_gen_solve, res = median_time(lambda: gen(**call), max(3, r // 2))
                peers.append(dict(name=case.name, peer="CasADi-generated derivatives, rule start",
                                  work=f"{int(gen.stats()['iter_count'])} its", build=t_gen_build, solve=t_gen_solve,
                                  to_opt=None, obj=float(res["f"]), row=rows[-1]))
                del gen

            if not args.no_scipy:
                target = sol.objective * (1 + SAME_OPTIMUM_REL)
                runs = [("L-BFGS-B", "rule", x0)]
                if len(plate.parts) == 1:
                    runs.append(("L-BFGS-B", "nominal", x_nominal))
                if case.name == "pyramid":
                    runs.append(("SLSQP", "rule", x0))
                for method, start, z_start in runs:
                    total, to_opt, best, evals, done = scipy_solve(ss, ss.z_of(z_start), method, target,
                                                                   args.scipy_budget)
                    peers.append(dict(name=case.name, peer=f"scipy {method} from the {start} start",
                                      work=f"{evals} evaluations{'' if done else ', stopped at the budget'}",
                                      build=None, solve=total, to_opt=to_opt, obj=best, row=rows[-1]))
                notes.append(f"{case.name}: the scipy objective (numpy) at IPOPT's solution {ss(ss.z_of(sol.x))[0]:.9f}, "
                             f"IPOPT's {sol.objective:.9f}")

    print()
    print("| case | cells | variables | end to end, first build | end to end, cached | build | solve | IPOPT | its "
          "| re-plan -10 K, x + lam | its | re-plan -10 K, x only | its | optimize stage | objective | status |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for q in rows:
        print(f"| {q['name']} | {q['shape'][0]} x {q['shape'][1]} | {q['nx']} | {fmt_ms(q['first'])} | "
              f"{fmt_ms(q['cached'])} | {fmt_ms(q['build'])} | {fmt_ms(q['solve'])} | {fmt_ms(q['ipopt'])} | "
              f"{q['its']} | {fmt_ms(q['warm'])} | {q['warm_its']} | {fmt_ms(q['primal'])} | {q['primal_its']} | "
              f"{fmt_ms(q['stage'])} | {q['obj']:.6f} | {q['status']} |")
    print("(milliseconds, medians)")
    if peers:
        print()
        print("| case | peer | work | peer build | peer solve | peer to IPOPT's optimum | peer objective | "
              "rel. to IPOPT's | peer / planner |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for q in peers:
            mine = q["row"]
            gap = (q["obj"] - mine["obj"]) / abs(mine["obj"]) if math.isfinite(q["obj"]) else math.nan
            if q["build"] is not None:
                ratio = (f"build x{q['build'] / mine['build']:.0f}, build + solve "
                         f"x{(q['build'] + q['solve']) / (mine['build'] + mine['solve']):.1f}")
            elif q["to_opt"] is not None:
                ratio = f"x{q['to_opt'] / mine['solve']:.0f} (to optimum / solve)"
            else:
                ratio = "did not reach it"
            print(f"| {q['name']} | {q['peer']} | {q['work']} | {fmt_ms(q['build'])} | {fmt_ms(q['solve'])} | "
                  f"{fmt_ms(q['to_opt'])} | {q['obj']:.6f} | {gap:+.1e} | {ratio} |")
    print()
    for line in notes:
        print(line)
    totem = next(q for q in rows if q["name"] == "totem")
    plate = next(q for q in rows if q["name"] == "4 totems")
    print(f"goals: totem end to end {totem['first'] * 1e3:.0f} ms first build, {totem['cached'] * 1e3:.0f} ms cached "
          f"(< {TOTEM_E2E_GOAL_S * 1e3:.0f}); totem solve {totem['solve'] * 1e3:.0f} ms "
          f"(< {TOTEM_SOLVE_GOAL_S * 1e3:.0f}); 4 totems end to end {plate['first'] * 1e3:.0f} / "
          f"{plate['cached'] * 1e3:.0f} ms (< {PLATE_E2E_GOAL_S * 1e3:.0f}); build / solve: totem "
          f"{totem['build'] / totem['solve']:.2f}, 4 totems {plate['build'] / plate['solve']:.2f} (<= 1); "
          f"scipy: >= {SCIPY_RATIO_GOAL:.0f}x")
    print(f"load average at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
