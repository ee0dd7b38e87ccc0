"""`planner study control` one build after another against its builds as tasks on the default
local Dask cluster: wall time and whether study.csv is the same.

    .venv/bin/python benchmarks/study_scale.py                   # the totem, 5 seeds (~25 min, 2 cores)
    .venv/bin/python benchmarks/study_scale.py --seeds 1

Each mode runs the study in a fresh workspace through the real CLI in this process
(``--workers 0``: one after another in process; default: the local cluster, one process a core,
its start-up included). Printed: each wall time, the ratio (the issue's goal: at most 0.6 on 2
cores) and whether study.csv is the same, column by column (the MPC step's wall times
``mpc_step_*`` are clock readings and differ between any two runs).

A benchmark prints what it measured; it asserts nothing about seconds (style.md).
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure import cpu_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from typer.testing import CliRunner

    from planner.cli import app

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", default="totem")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--modes", nargs="+", default=["serial", "cluster"])
    args = ap.parse_args()
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f}")
    walls, tables = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes:
            work = Path(tmp) / mode
            cli = ["study", "control", str(ROOT / "examples" / "stl" / f"{args.part}.stl"), "--seeds", str(args.seeds),
                   "--work", str(work), "--json"] + (["--workers", "0"] if mode == "serial" else [])
            t0 = time.perf_counter()
            res = CliRunner().invoke(app, cli)
            walls[mode] = time.perf_counter() - t0
            if res.exit_code != 0:
                raise SystemExit(f"study ({mode}) failed: {res.output[-2000:]}")
            with open(work / "study-control" / args.part / "study.csv", newline="") as fh:
                tables[mode] = list(csv.DictReader(fh))
            print(f"{mode:>8}: {walls[mode]:7.1f} s wall, {len(tables[mode])} builds; load average "
                  f"{os.getloadavg()[0]:.2f}")
    a, b = args.modes[0], args.modes[-1]
    if a != b:
        cols = list(tables[a][0])
        differ = [c for c in cols if [r[c] for r in tables[a]] != [r[c] for r in tables[b]]]
        print(f"{b} / {a}: x{walls[b] / walls[a]:.2f} wall (goal <= 0.6); study.csv columns that differ: "
              f"{', '.join(differ) if differ else 'none'}")


if __name__ == "__main__":
    main()
