"""The plan for the machine: CLI+ with each part's planned power, and the dwell schedule.

CLI has no wait command, so the dwell goes beside the job as ``<job>.dwell.csv`` (layer,
idt_s) and ``<job>.dwell.json``; the machine's driver (or ``planner run``) holds each layer
that long after its recoat.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from planner.artefacts.plan import Plan
from planner.config import Config
from planner.errors import PlannerError
from planner.workspace import Workspace, atomic_files, csv_text


def dwell_paths(cli_path: Path) -> tuple[Path, Path]:
    cli_path = Path(cli_path)
    return cli_path.with_suffix(".dwell.csv"), cli_path.with_suffix(".dwell.json")


def export_plan_cli(workspace: Workspace, cfg: Config, cli_path: Path) -> str:
    from planner.slicing.export import write_slice_cli
    from planner.slicing.stage import reslice_from_sidecar

    plan = Plan.from_csv(workspace.require("plan.csv", "planner optimize"))
    result = reslice_from_sidecar(workspace, cfg)
    power = {}
    for sp in result.parts:
        mine = plan.of_part(sp.part.part_id)
        if len(mine) != sp.n_layers:
            raise PlannerError(
                f"plan.csv has {len(mine)} layers of part {sp.part.part_id}, the slice {sp.n_layers}: run `planner optimize` again"
            )
        power[sp.part.part_id] = mine.power_w
    # One dwell per plate layer (the plate waits as a whole).
    n_layers = max(sp.n_layers for sp in result.parts)
    idt = np.zeros(n_layers)
    idt[plan.layer - 1] = plan.idt_s
    csv_path, json_path = dwell_paths(cli_path)
    write_slice_cli(cli_path, result, cfg, power)
    with atomic_files(csv_path, json_path) as (tmp_csv, tmp_json):
        tmp_csv.write_text(csv_text({"layer": list(range(1, n_layers + 1)), "idt_s": idt.tolist()}, {"idt_s": ".4f"}))
        tmp_json.write_text(json.dumps({
            "job": Path(cli_path).name, "units": {"layer": "1 (layer number, from 1)", "idt_s": "s"},
            "meaning": "hold the plate this long after layer's recoat, before the next layer's exposure",
            "recoat_s": cfg.machine.recoat_s, "idt_s": idt.tolist(), "total_idt_min": float(idt.sum() / 60),
        }, indent=1) + "\n")
    return str(cli_path)
