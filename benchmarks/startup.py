"""Start-up time of the `planner` command: median wall time of a few invocations, each a
fresh process, as a user's shell runs them (issue 17 item 7; docs/benchmarks.md).

    .venv/bin/python benchmarks/startup.py [--repeat 11] [--planner PATH/TO/planner]

Rows: the bare interpreter (the floor), `import typer`, `planner --help`,
`planner slice --help`, `planner slice examples/stl/totem.stl` (into a temporary workspace).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLANNER = Path(sys.executable).with_name("planner")


def wall_s(argv: list[str], repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=11)
    ap.add_argument("--planner", default=str(PLANNER), help="the planner script to time (default: this venv's)")
    args = ap.parse_args()
    n, planner = args.repeat, args.planner
    with tempfile.TemporaryDirectory() as tmp:
        rows = [
            ("python -c pass", [sys.executable, "-c", "pass"], None),
            ("python -c 'import typer'", [sys.executable, "-c", "import typer"], None),
            ("planner --help", [planner, "--help"], 0.15),
            ("planner slice --help", [planner, "slice", "--help"], 0.2),
            ("planner slice examples/stl/totem.stl", [planner, "slice", str(ROOT / "examples" / "stl" / "totem.stl"),
                                                      "--work", tmp], 0.6),
        ]
        print(f"{'command':40s} {'median s':>9s} {'min s':>7s} {'goal s':>7s}   ({n} runs each)")
        for name, argv, goal in rows:
            t = wall_s(argv, n)
            print(f"{name:40s} {statistics.median(t):9.3f} {min(t):7.3f} {goal if goal else '':>7}", flush=True)


if __name__ == "__main__":
    main()
