"""Time the MPC's per-layer step (`planner run --closed-loop --mpc`) on the totem, against its peers.

    .venv/bin/python benchmarks/mpc.py                 # the stack model's window (the default model's)
    .venv/bin/python benchmarks/mpc.py --model lumped  # the conductance model's window, against do-mpc (~3 min)
    .venv/bin/python benchmarks/mpc.py --model lumped --horizons 200 --layers 300 --online-model
    .venv/bin/python benchmarks/mpc.py --model lumped --solver ipopt --no-peer   # IPOPT every layer

``--model stack`` (:class:`planner.runtime.stackmpc.StackMpcLaw`): every layer after the
buffer is one step; the "machine" is the stack model itself (a second
:class:`planner.thermal.stack.PlateStepper`, cooling to T_ref after each recoat, 1.5 K of camera
noise). step = the state's advance and the offset (``_innovate``) plus the window's
build and solve (``_solve``). The peers solve the same window QP (the Hessian and gradient
:func:`planner.ocp.stackwindow.solve_window` forms) with qpOASES through CasADi's ``conic``
(an active-set QP solver, cold) and scipy's BVLS (``lsq_linear``); the ratios of the medians of
the solver alone are printed.

The peers run on the first ``--peer-layers`` (100) steps.

``--model lumped``:
In one process (imports, slicing and the problem's build not timed). The totem
(``examples/stl/totem.stl``, 1000 layers) is sliced into a temporary workspace by planner's own
``run_slice``; the controller is :class:`planner.runtime.mpc.MpcLaw` as
``planner run --closed-loop --mpc`` builds it (default model, weights, window, T_ref 650 C,
buffer 100 layers), for a 200-layer window and for the full remaining horizon (900 layers).

Every layer after the buffer is one step of the receding horizon, warm-started from the
previous layer's solution shifted by one (what a run of heating layers does; the statistics
are over these, and the first step, which has nothing to start from, is printed apart): the "machine"
is the planning model itself with 1.5 K of camera noise (docs/domain.md, "The camera"), cooling to
T_ref after the recoat wherever the model's pre-dwell temperature is above it (what the
cooling mode's snapshots do). Per layer:

- solver = the solver call inside ``PlateProblem.solve`` (``Solution.solve_s``): the
  active-set Newton method of :mod:`planner.ocp.newton` from the shifted solution, IPOPT when
  it does not converge or there is no warm start (``--solver ipopt``: IPOPT every layer);
- overhead = the rest of the step: the one-step bias and (``--online-model``) the RLS update
  (``_innovate``), the window's data, the warm start's shift, the parameter vector and bounds
  (``MpcLaw._solve``'s wall time less the solver's, plus ``_innovate``);
- step = both.

The peer, do-mpc (``pip install -e .[bench]``; skipped if absent or ``--no-peer``), runs the
same steps on the same window data and machine (:func:`dompc_peer`) for ``--peer-layers``
layers, and the ratio of the median steps is printed.

A benchmark prints numbers; it asserts nothing about seconds.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import planner  # noqa: F401  (first: it sets OPENBLAS_NUM_THREADS=1 before numpy loads, as the CLI does)
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
T_REF_K = 923.15
STEP_GOAL_MS = 3.0  # issue 14: the stack window's step on a 200-layer window, median
NOISE_K = 1.5


def _controller(ws, cfg, horizon: int, online: bool, solver: str = "newton", model: str = "lumped"):
    """The MPC's heating law as `planner run --closed-loop --mpc` builds it (the switched
    controller's part; the benchmarks drive the law alone)."""
    from planner.artefacts.layers import LayerTable
    from planner.runtime import stage as st
    from planner.runtime.options import MpcOptions

    table = LayerTable.from_csv(ws.path("layers.csv"))
    ctx = st._context(table, cfg, {p: T_REF_K for p in table.parts}, st._loops(ws, cfg))
    opts = st.RunOptions("closed-loop", t_ref_k={"": T_REF_K}, mpc=True,
                         mpc_options=MpcOptions(horizon=horizon, online_model=online, solver=solver, model=model))
    return st._policy(opts, cfg, ws, table, ctx).law


def _machine_step(ctl, j: int, ilt: float, power: float, rng) -> tuple[float, float]:
    """(next ILT [K] with camera noise, dwell [s]) of layer index j on the planning model."""
    from planner.thermal.affine import dwell_to_reach, layer_coefficients, next_ilt, pre_dwell

    pl = ctl.plate
    g = np.maximum(ctl.base_model.g_w_per_k(pl.area_m2[0, j]), 0.0)
    c = layer_coefficients(pl.area_m2[0, j], pl.exposure_s[0, j], pl.other_laser_s[0, j], g, ctl.mat)
    pre = pre_dwell(c, ilt, power)
    idt = float(np.clip(dwell_to_reach(c, pre, T_REF_K), 0.0, 600.0))
    return float(next_ilt(c, ilt, power, idt)) + float(rng.normal(0.0, NOISE_K)), idt


def bench(ctl, first: int, last: int, seed: int = 0) -> dict:
    from planner.runtime.controller import PartState

    rng = np.random.default_rng(seed)
    part = ctl.parts[0]
    states = {p: PartState() for p in ctl.parts}  # the switched controller's, as the law reads them
    ilt = T_REF_K + 5.0
    rows = {"solver_ms": [], "overhead_ms": [], "step_ms": [], "iterations": [], "status": [], "solver": [],
            "warm": []}
    for layer in range(first, last + 1):
        t0 = time.perf_counter()
        ctl._innovate(layer, {part: ilt})
        t_inn = time.perf_counter() - t0
        states[part].history = [ilt]
        ctl._record = {}
        ctl._solve(layer, states)
        t = ctl.last_timing
        solver, total = t["solve_s"], t["total_s"] + t_inn
        rows["solver_ms"].append(1e3 * solver)
        rows["overhead_ms"].append(1e3 * (total - solver))
        rows["step_ms"].append(1e3 * total)
        rows["iterations"].append(t["iterations"])
        rows["status"].append(t["status"])
        rows["solver"].append(t["solver"])
        rows["warm"].append(bool(t["warm"]))
        power = ctl._power.get(part, ctl.power_max_w) if not ctl._fell_back else 150.0
        ctl._prev = (layer, {part: ilt}, {part: power})
        ilt, ctl._idt = _machine_step(ctl, layer - 1, ilt, power, rng)
    return rows


def dompc_peer(ctl, first: int, last: int, seed: int = 0) -> dict | None:
    """The same receding-horizon step with do-mpc (the issue's peer), or None if it is not
    installed (``pip install -e .[bench]``).

    The same window (H layers from the controller's ``_window``: its layer coefficients, bias
    and gain included), the same scaled variables, bounds and objective terms as
    PlateProblem's: a discrete-time do-mpc model with the ILT as state, power and dwell as
    inputs and the coefficients and weights as time-varying parameters; do-mpc's rterm is the
    power-step term (it also weighs the step from the last applied power, ours does not);
    IPOPT with MUMPS through do-mpc's own CasADi NLP, warm-started by do-mpc from its last
    solution. The same "machine" and noise as :func:`bench`. step = ``make_step`` (do-mpc's
    time-varying-parameter callback included), wall clock.
    """
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc
    except ImportError:
        return None
    import casadi

    casadi.GlobalOptions.setNumpyMode(-1)  # do-mpc calls numpy on CasADi values: keep the legacy result, quietly
    from planner.ocp.problem import (DPOWER_UNIT_W, ENERGY_UNIT_J, IDT_SCALE_S, T_SCALE_K, TRACK_UNIT,
                                     _scaled_coefficients)
    from planner.thermal.affine import next_ilt

    h, w = ctl.horizon_layers, ctl.mpc.weights
    span = ctl.power_max_w - ctl.power_min_w
    model = do_mpc.model.Model("discrete", "SX")
    x = model.set_variable("_x", "x")
    u = model.set_variable("_u", "u")
    d = model.set_variable("_u", "d")
    names = ("slope", "offset", "gain", "t_inf", "tau", "track_a", "track_w", "energy_w")
    tv = {n: model.set_variable("_tvp", n) for n in names}
    model.set_rhs("x", next_ilt(tuple(tv[n] for n in names[:5]), x, u, d))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = h
    mpc.settings.t_step = 1.0
    mpc.settings.store_full_solution = False
    mpc.settings.supress_ipopt_output()
    err = tv["track_a"] * x - 1.0 / TRACK_UNIT
    mpc.set_objective(lterm=tv["track_w"] * err ** 2 + w.idt * IDT_SCALE_S * d + tv["energy_w"] * u,
                      mterm=tv["track_w"] * err ** 2)
    mpc.set_rterm(u=w.dpower * (span / DPOWER_UNIT_W) ** 2, d=0.0)
    mpc.bounds["lower", "_u", "u"], mpc.bounds["upper", "_u", "u"] = 0.0, 1.0
    mpc.bounds["lower", "_u", "d"], mpc.bounds["upper", "_u", "d"] = 0.0, ctl.bounds.max_idt_s / IDT_SCALE_S
    template = mpc.get_tvp_template()
    window = {}

    # The parameters' places in the template's flat vector, found once: writing them per
    # element through the structure (template["_tvp", k, name] = v, as do-mpc's examples do)
    # took 63 ms of an 90 ms step at 200 layers; through the flat vector it is noise.
    stages = np.minimum(np.arange(h + 1), h - 1)
    index = {n: [int(np.ravel(template.f["_tvp", k, n])[0]) for k in range(h + 1)] for n in names}

    def tvp(t_now):
        t0 = time.perf_counter()
        values = dict(zip(names[:5], (np.asarray(v, float)[stages] for v in window["coef"])))
        values["track_a"] = np.full(h + 1, window["a"])
        values["track_w"] = np.r_[0.0, np.full(h, w.track)]
        values["energy_w"] = np.asarray(window["energy"], float)[stages]
        flat = np.array(template.master).ravel()
        for n in names:
            flat[index[n]] = values[n]
        template.master = casadi.DM(flat)
        window["tvp_s"] = time.perf_counter() - t0
        return template

    def fill(layer, ilt):
        data, coef = ctl._window(layer, np.array([ilt]))
        window["coef"] = [np.asarray(v)[0] for v in _scaled_coefficients(coef, ctl.power_min_w, span)]
        window["a"] = T_SCALE_K / (T_REF_K * TRACK_UNIT)
        window["energy"] = w.energy * span / ENERGY_UNIT_J * np.where(data.active[0], data.exposure_s[0], 0.0)

    ilt = T_REF_K + 5.0
    fill(first, ilt)
    mpc.set_tvp_fun(tvp)
    mpc.setup()

    class Timed:  # do-mpc's nlpsol, timed: how much of make_step is IPOPT
        def __init__(self, solver):
            self.solver, self.last_s = solver, 0.0

        def __call__(self, *a, **k):
            t = time.perf_counter()
            out = self.solver(*a, **k)
            self.last_s = time.perf_counter() - t
            return out

        def __getattr__(self, name):
            return getattr(self.solver, name)

    timed = mpc.S = Timed(mpc.S)
    rng = np.random.default_rng(seed)
    rows = {"step_ms": [], "status": [], "iterations": [], "solver_ms": [], "tvp_ms": []}
    for layer in range(first, last + 1):
        t0 = time.perf_counter()
        fill(layer, ilt)
        if layer == first:
            mpc.x0 = np.array([ilt / T_SCALE_K])
            mpc.set_initial_guess()
        u0 = mpc.make_step(np.array([ilt / T_SCALE_K]))
        rows["step_ms"].append(1e3 * (time.perf_counter() - t0))
        rows["status"].append(mpc.solver_stats["return_status"])
        rows["iterations"].append(mpc.solver_stats["iter_count"])
        rows["solver_ms"].append(1e3 * timed.last_s)
        rows["tvp_ms"].append(1e3 * window["tvp_s"])
        power = ctl.power_min_w + span * float(u0[0, 0])
        ilt, _ = _machine_step(ctl, layer - 1, ilt, power, rng)
    return rows


def bench_stack(ctl, first: int, last: int, peers: int, seed: int = 0) -> dict:
    """The stack window's steps on the stack model as the machine (see the module); the peers
    on the first ``peers`` steps."""
    from planner.runtime.controller import PartState, feedforward_at
    from planner.thermal import stack as st

    rng = np.random.default_rng(seed)
    part = ctl.parts[0]
    states = {p: PartState() for p in ctl.parts}  # the switched controller's, as the law reads them
    sp = ctl.sp
    machine = st.PlateStepper(sp.systems, sp.recoat_s, sp.shape[1])
    rows = {"step_ms": [], "step_cpu_ms": [], "solver_ms": [], "iterations": [], "status": [], "qpoases_ms": [],
            "bvls_ms": []}
    power = feedforward_at(ctl.feedforward[part], 1)
    last_power = power
    for layer in range(1, last + 1):
        i = layer - 1
        ilt = float(machine.states_k[0, 0]) + float(rng.normal(0.0, NOISE_K))
        if layer >= first:
            c0 = time.process_time()
            t0 = time.perf_counter()
            ctl._record = {}
            ctl._innovate(layer, {part: ilt})
            states[part].power_w = last_power
            ctl._solve(layer, states)
            t1 = time.perf_counter()
            rows["step_ms"].append(1e3 * (t1 - t0))
            rows["step_cpu_ms"].append(1e3 * (time.process_time() - c0))
            t = ctl.last_timing
            rows["solver_ms"].append(1e3 * t["solve_s"])
            rows["iterations"].append(t["iterations"])
            rows["status"].append(t["status"])
            power = ctl._power.get(part, ctl.power_max_w) if not ctl._fell_back else 150.0
            if len(rows["qpoases_ms"]) < peers:
                q, b = _peer_times(ctl, i, last_power)
                rows["qpoases_ms"].append(q)
                rows["bvls_ms"].append(b)
        else:
            ctl._innovate(layer, {part: ilt})
            power = feedforward_at(ctl.feedforward[part], layer)
        pause = sp.controller_pause_s if i > 0 and abs(power - last_power) > 1e-9 else 0.0
        machine.expose(np.array([power]), sp.exposure_s[:, i], sp.other_laser_s[:, i], sp.active[:, i], pause)
        idt = float(np.clip(np.nan_to_num(machine.dwell_needed_s(sp.t_ref_k)[0], posinf=600.0), 0.0, 600.0))
        machine.dwell(idt)
        ctl._prev, ctl._idt = (layer, {part: ilt}, {part: power}), idt
        last_power = power
    return rows


def _peer_times(ctl, i: int, last_power: float) -> tuple[float, float]:
    """qpOASES (CasADi conic, cold) and scipy BVLS on this layer's window QP [ms], solver only."""
    import casadi
    from scipy.optimize import lsq_linear

    from planner.ocp.problem import DPOWER_UNIT_W, TRACK_UNIT
    from planner.ocp.stackwindow import window_response

    part = ctl.parts[0]
    n_own = len(ctl.sp.systems[0])
    h = min(ctl.horizon_layers, n_own - i)
    big_m, m = window_response(ctl._maps[0], i, h, ctl.stepper.states_k[0])
    w = ctl.mpc.weights
    t_ref = float(ctl.t_ref_k[part])
    s_t = np.sqrt(w.track) / (t_ref * TRACK_UNIT)
    s_s = np.sqrt(max(w.dpower, 1e-9)) / DPOWER_UNIT_W
    rows = np.vstack([s_t * big_m, s_s * (np.eye(h) - np.eye(h, k=-1))])
    rhs = np.concatenate([s_t * (t_ref - m - ctl.bias[part]), s_s * np.eye(h)[:, 0] * last_power])
    hess, grad = rows.T @ rows, -rows.T @ rhs
    key = ("qp", h)
    if key not in _PEERS:
        _PEERS[key] = casadi.conic("window", "qpoases", {"h": casadi.Sparsity.dense(h, h), "a": casadi.Sparsity(0, h)},
                                   {"printLevel": "none"})
    t0 = time.perf_counter()
    _PEERS[key](h=hess, g=grad, lbx=ctl.power_min_w, ubx=ctl.power_max_w)
    t1 = time.perf_counter()
    lsq_linear(rows, rhs, bounds=(ctl.power_min_w, ctl.power_max_w), method="bvls")
    t2 = time.perf_counter()
    return 1e3 * (t1 - t0), 1e3 * (t2 - t1)


_PEERS: dict = {}


def main_stack(args, ws, cfg) -> None:
    for h in (int(x) for x in args.horizons.split(",")):
        t0 = time.perf_counter()
        ctl = _controller(ws, cfg, h, args.online_model, model="stack")
        build = time.perf_counter() - t0
        first = ctl.buffer_layers + 1
        last = min(first + args.layers - 1, ctl.sp.shape[1] - 1)
        rows = bench_stack(ctl, first, last, args.peer_layers if args.peer else 0)
        name = f"stack window {ctl.horizon_layers} layers" + (" (full)" if h == 0 else "")
        for key in ("step_ms", "step_cpu_ms", "solver_ms"):
            print(f"{name:28s} {key[:-3]:9s} {_stats(rows[key][1:])}")
        step = float(np.median(rows["step_ms"][1:]))
        print(f"{'':28s} issue 14's goal: step median <= {STEP_GOAL_MS:g} ms: {step:.2f} ms, x{step / STEP_GOAL_MS:.2f} "
              f"({'met' if step <= STEP_GOAL_MS else f'missed by x{step / STEP_GOAL_MS:.2f}'}); CPU median "
              f"{np.median(rows['step_cpu_ms'][1:]):.2f} ms; load average {' / '.join(f'{v:.2f}' for v in os.getloadavg())}")
        ok = sum(s == "Solve_Succeeded" for s in rows["status"])
        it = np.asarray(rows["iterations"])
        print(f"{'':28s} {len(it)} steps ({ok} solved; the first, {rows['step_ms'][0]:.2f} ms, apart), projected "
              f"Newton iterations median {statistics.median(it):g}, max {it.max()}; controller built in {build:.2f} s")
        if args.peer:
            n_peer = len(rows["qpoases_ms"])
            for peer in ("qpoases", "bvls"):
                v = rows[f"{peer}_ms"][1:]
                ratio = np.median(v) / np.median(rows["solver_ms"][1:n_peer])
                print(f"{name:28s} {peer:9s} {_stats(v)}   peer median / planner solver median (the same "
                      f"{n_peer - 1} steps) = x{ratio:.1f}")


def _stats(v) -> str:
    v = np.asarray(v, float)
    return f"{np.median(v):7.2f} {np.percentile(v, 95):7.2f} {np.max(v):7.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", choices=("stack", "lumped"), default="stack", help="the window's model (--mpc-model)")
    ap.add_argument("--horizons", default="200,0", help="window lengths [layers], 0 = the full remaining horizon")
    ap.add_argument("--layers", type=int, default=900, help="MPC steps per case (after the 100 buffer layers)")
    ap.add_argument("--online-model", action="store_true", help="also update the RLS estimate every step")
    ap.add_argument("--solver", choices=("newton", "ipopt"), default="newton",
                    help="the MPC's solver for warm-started layers (planner run --mpc-solver)")
    ap.add_argument("--no-peer", dest="peer", action="store_false", help="skip do-mpc")
    ap.add_argument("--peer-layers", type=int, default=100, help="do-mpc steps per case")
    args = ap.parse_args()

    import casadi

    from planner.config import Config
    from planner.slicing.stage import PartSpec, run_slice
    from planner.workspace import Workspace

    cfg = Config()
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
          f"CasADi {casadi.__version__}")
    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace(Path(tmp))
        run_slice([PartSpec(ROOT / "examples" / "stl" / "totem.stl")], ws, cfg, "defaults")
        if args.model == "stack":
            print(f"{'case':28s} {'':9s} {'median':>7s} {'p95':>7s} {'max':>7s}  [ms]")
            main_stack(args, ws, cfg)
            return
        print(f"{'case':28s} {'':9s} {'median':>7s} {'p95':>7s} {'max':>7s}  [ms]")
        for h in (int(x) for x in args.horizons.split(",")):
            t0 = time.perf_counter()
            ctl = _controller(ws, cfg, h, args.online_model, args.solver)
            build = time.perf_counter() - t0
            first = ctl.buffer_layers + 1
            last = min(first + args.layers - 1, ctl.plate.area_m2.shape[1])
            rows = bench(ctl, first, last)
            name = f"window {ctl.horizon_layers} layers" + (" (full)" if h == 0 else "")
            ok = sum(s.startswith("Solve_Succeeded") for s in rows["status"])
            warm = np.asarray(rows["warm"])
            for key in ("step_ms", "solver_ms", "overhead_ms"):
                print(f"{name:28s} {key[:-3]:9s} {_stats(np.asarray(rows[key])[warm])}")
            cold_ms = np.asarray(rows["step_ms"])[~warm]
            print(f"{'':28s} {warm.sum()} warm-started steps above; {len(cold_ms)} cold (the first: no solution "
                  f"to start from) took {', '.join(f'{v:.2f}' for v in cold_ms)} ms")
            it = np.asarray(rows["iterations"])
            print(f"{'':28s} {len(it)} steps, {ok} solved, iterations median {statistics.median(it):g}, max "
                  f"{it.max()}; controller + problem built in {build:.2f} s")
            used = {k: sum(1 for v in rows["solver"] if v == k) for k in sorted(set(rows["solver"]))}
            print(f"{'':28s} solved by: " + ", ".join(f"{k} {n}" for k, n in used.items()))
            if args.peer:
                ctl_p = _controller(ws, cfg, h, args.online_model)
                peer = dompc_peer(ctl_p, first, min(first + args.peer_layers - 1, last))
                if peer is None:
                    print(f"{'':28s} do-mpc not installed (pip install -e .[bench]): no peer")
                else:
                    ok_p = sum(st == "Solve_Succeeded" for st in peer["status"])
                    # its first step starts from do-mpc's initial guess, not a solution: apart, like ours
                    ratio = np.median(peer["step_ms"][1:]) / np.median(np.asarray(rows["step_ms"])[warm])
                    print(f"{name:28s} {'do-mpc':9s} {_stats(peer['step_ms'][1:])}")
                    print(f"{name:28s} {'its IPOPT':9s} {_stats(peer['solver_ms'][1:])}")
                    print(f"{name:28s} {'its tvp':9s} {_stats(peer['tvp_ms'][1:])}")
                    print(f"{'':28s} do-mpc's first step {peer['step_ms'][0]:.2f} ms")
                    print(f"{'':28s} {len(peer['status'])} steps, {ok_p} solved, IPOPT iterations median "
                          f"{statistics.median(peer['iterations']):g}; do-mpc median / planner median step = x{ratio:.1f}")
            cold = [s for s in rows["status"] if "cold" in s]
            if cold or ok < len(it):
                print(f"{'':28s} cold retries {len(cold)}; others: "
                      f"{sorted({s for s in rows['status'] if not s.startswith('Solve_Succeeded')})}")


if __name__ == "__main__":
    main()
