"""Time `planner optimize` with the layer-stack model against issue 14's goals and the lumped NLP.

    .venv/bin/python benchmarks/optimize_stack.py [--repeat 5] [--no-lumped] [--cases totem,pyramid,4 totems]

In one process (imports and slicing not timed; one warm-up call before each median): the totem
(1000 layers, T_ref 650 C), the pyramid (333 layers, 620 C) and a plate of 4 totems, each
sliced into a temporary workspace; the shipped default model; buffer 100 layers; cold starts
(no previous plan) and no sequential comparison (plan.json's plate-versus-one-by-one figures
plan every part again). "stack" is ``run_optimize`` with the file's family (the stack model: NLP,
outer solves and the exact simulations between them); the peer is the same stage with the
lumped element (the file's ``model``, ``family`` set to it), whose NLP is the hand-assembled
PlateProblem. Both write plan.csv.

Issue 14's goals: the totem end to end <= 150 ms, the 4-part plate <= 600 ms; printed as the
ratio median / goal (<= 1 is met). Beside the medians, where one run's time goes: the exact
simulations (the cooling-mode start and the plan's), the NLP's coefficients, the IPOPT solves
(their function evaluations apart) and the rest (reading, metrics, writing), and the outer
solves' IPOPT iterations. The machine is shared, so the load average is printed with the
times; wall times follow it.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import planner  # noqa: F401  (first: it sets OPENBLAS_NUM_THREADS=1 before numpy loads, as the CLI does)
from measure import cpu_model, timings_cpu  # benchmarks/measure.py

ROOT = Path(__file__).resolve().parents[1]
STL = ROOT / "examples" / "stl"
GOALS_S = {"totem": 0.150, "4 totems": 0.600}
CASES = {"totem": ([("totem", 0.0)], 923.15), "pyramid": ([("inverted_pyramid", 0.0)], 893.15),
         "4 totems": ([("totem", -60.0), ("totem", -20.0), ("totem", 20.0), ("totem", 60.0)], 923.15)}


def median_time(fn, reps: int) -> tuple[float, float, float, object]:
    """Median and minimum wall time, median CPU time [s] of ``reps`` calls after one warm-up, and
    the last result."""
    wall, cpu, out = timings_cpu(fn, reps)
    return statistics.median(wall), min(wall), statistics.median(cpu), out


class StageClock:
    """Wall time [s] spent in the stack path's stages during one call (wrapped module functions)."""

    def __init__(self):
        from planner.ocp import stackproblem as sp
        from planner.thermal import stack as st

        self.spent = defaultdict(float)
        self.ipopt_fn = 0.0
        self.iterations = []
        clock = self

        def wrap(mod, name, label):
            f = getattr(mod, name)

            def timed(*a, **k):
                t0 = time.perf_counter()
                try:
                    return f(*a, **k)
                finally:
                    clock.spent[label] += time.perf_counter() - t0
            setattr(mod, name, timed)

        wrap(st, "simulate_plate", "simulate")
        wrap(sp, "cell_coefficients", "coefficients")
        solve = sp.StackProblem.solve

        def timed_solve(problem, *a, **k):
            t0 = time.perf_counter()
            res = solve(problem, *a, **k)
            clock.spent["ipopt"] += time.perf_counter() - t0
            clock.ipopt_fn += res.get("function_s", 0.0)
            clock.iterations.append(res["iterations"])
            return res
        sp.StackProblem.solve = timed_solve

    def reset(self):
        self.spent.clear()
        self.ipopt_fn = 0.0
        self.iterations = []


def machine() -> str:
    return f"{os.cpu_count()} cores, {cpu_model()}, {platform.system()} {platform.machine()}, Python {platform.python_version()}"


def load() -> str:
    try:
        return " / ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "?"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-lumped", action="store_true", help="skip the lumped NLP's peer times")
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated: " + ", ".join(CASES))
    args = ap.parse_args()

    import casadi
    import numpy as np

    from planner.config import Config
    from planner.ocp.problem import Weights
    from planner.ocp.stage import OptimizeOptions, run_optimize
    from planner.slicing.stage import PartSpec, run_slice
    from planner.thermal.modelfile import load_model
    from planner.workspace import Workspace

    print(f"machine: {machine()}; numpy {np.__version__}, casadi {casadi.__version__}; load average {load()} at the start")
    clock = StageClock()
    cfg = Config()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-optimize-stack-") as tmp:
        for name in args.cases.split(","):
            parts, t_ref = CASES[name]
            ws = Workspace(Path(tmp) / name.replace(" ", "_"))
            specs = [PartSpec(STL / f"{stem}.stl", f"{stem}{i}" if len(parts) > 1 else stem, offset_mm=(x, 0.0))
                     for i, (stem, x) in enumerate(parts)]
            run_slice(specs, ws, cfg, "bench")
            stack = load_model(ws.root)
            lumped = dataclasses.replace(stack, family=stack.model.kind)
            opts = OptimizeOptions(t_ref_k={"": t_ref}, buffer_layers=100, max_idt_s=cfg.machine.max_idt_s,
                                   weights=Weights(), warm_start=False, compare_sequential=False)
            load_before = load()
            t_stack, t_min, c_stack, s_stack = median_time(lambda: run_optimize(ws, cfg, "bench", stack, opts),
                                                           args.repeat)
            clock.reset()
            t0 = time.perf_counter()
            run_optimize(ws, cfg, "bench", stack, opts)
            one = time.perf_counter() - t0
            spent = dict(clock.spent)
            spent["rest"] = one - sum(spent.values())
            profile = ", ".join(f"{k} {v * 1e3:.0f}" for k, v in spent.items())
            t_lumped = None
            if not args.no_lumped:
                t_lumped, _, _, _ = median_time(lambda: run_optimize(ws, cfg, "bench", lumped, opts), args.repeat)
            rows.append((name, t_stack, t_min, c_stack, t_lumped, f"{load_before} .. {load()}"))
            goal = GOALS_S.get(name)
            print(f"{name}: stack median {t_stack * 1e3:.0f} ms (min {t_min * 1e3:.0f}, CPU median {c_stack * 1e3:.0f}; "
                  f"load {load_before}; {s_stack['plan_status']}, "
                  f"{s_stack['layers_outside_1pct']} layers outside, dwell {s_stack['total_idt_min']:.4f} min)"
                  + (f", goal {goal * 1e3:.0f} ms: x{t_stack / goal:.2f} (CPU x{c_stack / goal:.2f})" if goal else "")
                  + (f"; lumped {t_lumped * 1e3:.0f} ms" if t_lumped else ""), flush=True)
            print(f"  one run {one * 1e3:.0f} ms [ms]: {profile}; IPOPT's function evaluations {clock.ipopt_fn * 1e3:.0f} "
                  f"of its {spent.get('ipopt', 0.0) * 1e3:.0f}; IPOPT iterations per outer solve {clock.iterations}", flush=True)
    print(f"load average {load()} at the end")
    print()
    print("| case | stack end to end, median [ms] | min [ms] | CPU median [ms] | load average (1, 5, 15 min) | "
          "issue 14's goal [ms] | median / goal | CPU / goal | lumped [ms] | stack / lumped |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, ts, tm, tc, tl, ld in rows:
        goal = GOALS_S.get(name)
        ratio = "" if goal is None else f"{ts / goal:.2f} ({'met' if ts <= goal else f'missed by x{ts / goal:.2f}'})"
        cpu_ratio = "" if goal is None else f"{tc / goal:.2f}"
        lumped = "-" if tl is None else f"{tl * 1e3:.0f}"
        vs = "-" if tl is None else f"{ts / tl:.1f}"
        print(f"| {name} | {ts * 1e3:.0f} | {tm * 1e3:.0f} | {tc * 1e3:.0f} | {ld} | "
              f"{'' if goal is None else f'{goal * 1e3:.0f}'} | {ratio} | {cpu_ratio} | {lumped} | {vs} |")


if __name__ == "__main__":
    main()
