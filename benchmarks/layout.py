"""Time `planner layout` on the issue's plate: the totem, the inverted pyramid, the sphere with
bores and the bracket of examples/stl, each in its own orientation and 24 over the sphere.

    .venv/bin/python benchmarks/layout.py                    # serial, 1 and 2 workers (~15 min, 2 cores)
    .venv/bin/python benchmarks/layout.py --modes 2 --orientations 8

Each mode lays the plate out in a fresh workspace (nothing cached), through the real CLI in
this process: "serial" (``--workers 0``, in process), "1" and "2" (``--workers N``, a local
Dask cluster of N processes, its start-up included). Default config and model, T_ref 650 C,
no supports. Printed: wall time of each mode, the ratio to serial, whether layout.csv is the
same bytes as serial's, and the per-candidate cost (median and spread of each candidate's
evaluation: load, turn, slice, plan alone) from the cache the serial mode wrote, and the
candidates' total against the wall time (what the plate's scan orders and the rest take).

A benchmark prints ratios; it asserts nothing about seconds (style.md).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure import cpu_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PARTS = ["totem", "inverted_pyramid", "sphere_bores", "bracket"]


def run(mode: str, work: Path, orientations: int) -> tuple[float, dict]:
    from typer.testing import CliRunner

    from planner.cli import app

    args = ["layout", *(str(ROOT / "examples" / "stl" / f"{p}.stl") for p in PARTS), "--orientations",
            str(orientations), "--work", str(work), "--json", "--workers", "0" if mode == "serial" else mode]
    t0 = time.perf_counter()
    res = CliRunner().invoke(app, args)
    wall = time.perf_counter() - t0
    if res.exit_code != 0:
        raise SystemExit(f"layout ({mode}) failed: {res.output[-2000:]}")
    return wall, json.loads(res.output.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--orientations", type=int, default=24)
    ap.add_argument("--modes", nargs="+", default=["serial", "1", "2"])
    args = ap.parse_args()
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} at the start")
    print(f"plate: {', '.join(PARTS)} x {args.orientations + 1} orientations each")
    walls, csvs, costs = {}, {}, None
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes:
            work = Path(tmp) / f"w-{mode}"
            wall, summary = run(mode, work, args.orientations)
            walls[mode] = wall
            csvs[mode] = (work / "layout.csv").read_bytes()
            if costs is None:
                cached = [json.loads(p.read_text()) for p in (work / "layout-cache").glob("*.json")]
                costs = [c["evaluate_s"] for c in cached if "evaluate_s" in c]  # the plate's plans are cached there too
            print(f"{mode:>7}: {wall:7.1f} s wall, {summary['candidates']} candidates on {summary['where']}; "
                  f"plate {summary['build_time_h']:.3f} h predicted, order {','.join(summary['order'])}; "
                  f"load average {os.getloadavg()[0]:.2f}")
    first = args.modes[0]
    for mode in args.modes[1:]:
        same = "identical" if csvs[mode] == csvs[first] else "DIFFERENT"
        print(f"{mode:>7} / {first}: x{walls[mode] / walls[first]:.2f} wall; layout.csv {same}")
    if costs:
        q = statistics.quantiles(costs, n=10)
        print(f"per candidate ({first}): median {statistics.median(costs):.2f} s, 10-90 % {q[0]:.2f}-{q[-1]:.2f} s, "
              f"max {max(costs):.2f} s; {len(costs)} candidates {sum(costs):.1f} s of {walls[first]:.1f} s wall")
    print(f"goal: under 60 s with the default local cluster; best measured {min(walls.values()):.1f} s "
          f"(x{min(walls.values()) / 60:.2f} of the goal)")


if __name__ == "__main__":
    main()
