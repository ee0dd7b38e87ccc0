"""Time `planner optimize` with the layer-stack model against the lumped element's NLP.

    .venv/bin/python benchmarks/optimize_stack.py [--repeat 3]

In one process (imports and slicing not timed; one warm-up call before each median): the totem
(1000 layers, T_ref 650 C), the pyramid (333 layers, 620 C) and a plate of 4 totems, each
sliced into a temporary workspace; the shipped default model; buffer 100 layers; cold starts
(no previous plan). "stack" is ``run_optimize`` with the file's family (the stack model: NLP,
outer solves and the exact simulations between them); the peer is the same stage with the
lumped element (the file's ``model``, ``family`` set to it), whose NLP is the hand-assembled
PlateProblem. Both write plan.csv; the ratio is the stack's cost of its memory. Issue 14's goal:
the totem end to end <= 150 ms, the 4-part plate <= 600 ms.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STL = ROOT / "examples" / "stl"
GOALS_S = {"totem": 0.150, "4 totems": 0.600}


def median_time(fn, reps: int) -> tuple[float, object]:
    out = fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from planner.config import Config
    from planner.ocp.problem import Weights
    from planner.ocp.stage import OptimizeOptions, run_optimize
    from planner.slicing.stage import PartSpec, run_slice
    from planner.thermal.modelfile import load_model
    from planner.workspace import Workspace

    cfg = Config()
    cases = {"totem": ([("totem", 0.0)], 923.15), "pyramid": ([("inverted_pyramid", 0.0)], 893.15),
             "4 totems": ([("totem", -60.0), ("totem", -20.0), ("totem", 20.0), ("totem", 60.0)], 923.15)}
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-optimize-stack-") as tmp:
        for name, (parts, t_ref) in cases.items():
            ws = Workspace(Path(tmp) / name.replace(" ", "_"))
            specs = [PartSpec(STL / f"{stem}.stl", f"{stem}{i}" if len(parts) > 1 else stem, offset_mm=(x, 0.0))
                     for i, (stem, x) in enumerate(parts)]
            run_slice(specs, ws, cfg, "bench")
            stack = load_model(ws.root)
            lumped = dataclasses.replace(stack, family=stack.model.kind)
            opts = OptimizeOptions(t_ref_k={"": t_ref}, buffer_layers=100, max_idt_s=cfg.machine.max_idt_s,
                                   weights=Weights(), warm_start=False, compare_sequential=False)
            t_stack, s_stack = median_time(lambda: run_optimize(ws, cfg, "bench", stack, opts), args.repeat)
            t_lumped, s_lumped = median_time(lambda: run_optimize(ws, cfg, "bench", lumped, opts), args.repeat)
            rows.append((name, t_stack, t_lumped, s_stack, s_lumped))
            print(f"{name}: stack {t_stack * 1e3:.0f} ms ({s_stack['solver']['iterations']} IPOPT iterations in the last "
                  f"solve; {s_stack['plan_status']}, {s_stack['layers_outside_1pct']} layers outside), lumped "
                  f"{t_lumped * 1e3:.0f} ms, ratio {t_stack / t_lumped:.1f}", flush=True)
    print()
    print("| case | stack end to end [ms] | lumped [ms] | stack / lumped | goal [ms] |")
    print("| --- | --- | --- | --- | --- |")
    for name, ts, tl, _, _ in rows:
        goal = GOALS_S.get(name)
        verdict = "" if goal is None else f"{goal * 1e3:.0f} ({'met' if ts <= goal else f'missed x{ts / goal:.1f}'})"
        print(f"| {name} | {ts * 1e3:.0f} | {tl * 1e3:.0f} | {ts / tl:.1f} | {verdict} |")


if __name__ == "__main__":
    main()
