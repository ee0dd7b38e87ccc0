"""Does `planner layout`'s ranking predict the machine? Each candidate orientation built closed
loop on the virtual machine, its build time against the predicted one.

    .venv/bin/python benchmarks/layout_machine.py                 # bracket and pyramid, 8 each
    .venv/bin/python benchmarks/layout_machine.py --parts bracket --orientations 3

For each part (examples/stl): ``planner layout PART --orientations N-1`` (its own orientation
and N-1 over the sphere; default config and model, T_ref 650 C, no supports) gives each
candidate's predicted build time alone (layout.csv). Each candidate is then turned as the
layout turns it, sliced into a workspace of its own (`run_slice`), planned (`run_optimize`)
and built closed loop (the switched controller driven by that plan, seed 0) on the virtual
machine; the builds run as tasks on the default local Dask cluster (planner.tools.builds.run_builds).
Printed per part: predicted and built build time of each candidate, the Spearman rank
correlation of the two (the issue's goal: >= 0.9) and whether the first-ranked candidate
built no slower than the best of them.

A benchmark prints what it measured; it asserts nothing (style.md).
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
    import numpy as np
    import trimesh
    from scipy.stats import spearmanr

    from planner.config import Config
    from planner.layout.orientations import candidate_orientations
    from planner.layout.stage import LayoutOptions, run_layout
    from planner.ocp.stage import options_from_config, run_optimize
    from planner.runtime.journal import Journal
    from planner.runtime.metrics import run_metrics
    from planner.runtime.stage import RunOptions
    from planner.slicing.mesh import load_part, rotated
    from planner.slicing.stage import PartSpec, run_slice
    from planner.thermal.modelfile import load_model
    from planner.tools.builds import run_builds
    from planner.workspace import Workspace

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", nargs="+", default=["bracket", "inverted_pyramid"])
    ap.add_argument("--orientations", type=int, default=8, help="candidates per part, the file's own included")
    ap.add_argument("--t-ref-c", type=float, default=650.0)
    args = ap.parse_args()
    cfg = Config()
    t_ref = {"": args.t_ref_c + 273.15}
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in args.parts:
            stl = ROOT / "examples" / "stl" / f"{name}.stl"
            ws = Workspace(tmp / name)
            model = load_model(ws.root, None)
            opts = options_from_config(cfg, t_ref)
            t0 = time.perf_counter()
            run_layout([stl], ws, cfg, "defaults", model, opts, LayoutOptions(orientations=args.orientations - 1))
            t_layout = time.perf_counter() - t0
            with open(ws.path("layout.csv"), newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if r["status"] == "ok"]
            orientations = candidate_orientations(args.orientations - 1)
            builds, predicted, ranks = [], [], []
            t0 = time.perf_counter()
            for r in rows:
                k = int(r["candidate"])
                sub = Workspace(tmp / f"{name}-{k}").ensure()
                part = rotated(load_part(stl), orientations[k].rotation)
                mesh = part.solid.to_mesh()
                turned = sub.path(f"{name}.stl")
                trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts),
                                process=False).export(turned)
                run_slice([PartSpec(turned, name, place="center")], sub, cfg, "defaults", units="mm")
                run_optimize(sub, cfg, "defaults", model, opts)
                builds.append((f"{name}, candidate {k}", sub, cfg,
                               RunOptions(mode="closed-loop", seed=0, t_ref_k=t_ref, run_id="closed-loop")))
                predicted.append(float(r["build_time_h"]))
                ranks.append(int(r["rank"]))
            t_prep = time.perf_counter() - t0
            t0 = time.perf_counter()
            journals = run_builds(builds, "defaults")
            t_builds = time.perf_counter() - t0
            built = []
            for path in journals:
                with Journal(path) as j:
                    built.append(run_metrics(j)["build_time_h"])
            rho = spearmanr(predicted, built).statistic
            top = built[ranks.index(1)]
            print(f"\n{name}: {len(rows)} candidates; layout {t_layout:.0f} s, slice + plan {t_prep:.0f} s, "
                  f"{len(builds)} closed-loop builds {t_builds:.0f} s")
            print("  candidate  rank  predicted [h]  built [h]")
            for r, p, b in sorted(zip(rows, predicted, built), key=lambda x: int(x[0]["rank"])):
                print(f"  {int(r['candidate']):9d}  {int(r['rank']):4d}  {p:13.3f}  {b:9.3f}")
            print(f"  Spearman rank correlation predicted vs built: {rho:.3f} (goal >= 0.9)")
            print(f"  first-ranked built {top:.3f} h, best built {min(built):.3f} h: "
                  f"{'no slower' if top <= min(built) + 1e-9 else 'SLOWER'} than the best")


if __name__ == "__main__":
    main()
