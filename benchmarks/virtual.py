"""How long the virtual machine takes for the paper's reference build, against the real build.

    .venv/bin/python benchmarks/virtual.py [--repeat 5] [--layers 1000]

The totem (examples/stl/totem.stl, 1000 layers) at 150 W with a static 15 s dwell, driven as a
runtime drives the machine: per layer one surface reading before the exposure, the exposure,
the recoat, then the dwell in 0.8 s snapshot cycles with a surface reading after each (19 per
layer). Prints the median wall and CPU time of several runs, the simulated build time, their
ratio (the speed-up over the real machine) and the share of a 10 s budget used. No assertion on
seconds: the numbers depend on the machine and on what else runs on it.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planner.runtime.virtual import VirtualParams, VirtualPlate  # noqa: E402
from planner.tools.virtual_calibration import example_tables  # noqa: E402

DWELL_S = 15.0
SNAPSHOT_S = 0.8
BUDGET_S = 10.0


def build(table, layers: int) -> tuple[float, float, float, int]:
    """One build; returns (wall s, cpu s, simulated s, surface readings)."""
    plate = VirtualPlate(table, VirtualParams(), seed=0)
    part = plate.parts[0]
    reads = 0
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(min(layers, plate.n_layers(part))):
        plate.surface_k(part)
        plate.expose(part, 150.0)
        plate.recoat()
        waited = 0.0
        while waited < DWELL_S - 1e-9:
            step = min(SNAPSHOT_S, DWELL_S - waited)
            plate.wait(step)
            waited += step
            plate.surface_k(part)
            reads += 1
    return time.perf_counter() - wall, time.process_time() - cpu, plate.time_s, reads


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--layers", type=int, default=1000)
    args = ap.parse_args(argv)
    table = example_tables()["totem"]
    build(table, 20)  # warm-up: imports, caches
    runs = [build(table, args.layers) for _ in range(args.repeat)]
    wall = statistics.median(r[0] for r in runs)
    cpu = statistics.median(r[1] for r in runs)
    simulated, reads = runs[0][2], runs[0][3]
    layers = min(args.layers, 1000)
    print(f"virtual machine: totem, {layers} layers, 150 W, static {DWELL_S:g} s dwell, "
          f"{reads / layers:.0f} snapshots per layer, median of {args.repeat}")
    print(f"  wall      {wall:7.2f} s   (runs: {', '.join(f'{r[0]:.2f}' for r in runs)})")
    print(f"  cpu       {cpu:7.2f} s")
    print(f"  per layer {1e3 * wall / layers:7.2f} ms")
    print(f"  simulated {simulated / 3600:7.2f} h of build: {simulated / wall:,.0f} x faster than the machine")
    print(f"  budget    {wall / BUDGET_S:7.0%} of the {BUDGET_S:g} s the issue allows (frames not included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
