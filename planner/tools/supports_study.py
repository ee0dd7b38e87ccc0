"""`planner study supports PART.stl`: the paper's supported-against-unsupported comparison as one
command (Kavas et al., "Supported versus unsupported overhangs"; docs/domain.md, "The paper's results").

The part is sliced twice, into two sub-workspaces of WORK/study-supports/: ``unsupported`` (no
supports) and ``supported`` (generated breakaway line supports, config section [supports]).
Both are built closed-loop (the switched controller) on the virtual machine at the same T_ref
and seed, and the trade-off is tabulated (study.md, study.json) and drawn (study.png), with a
page holding both (study.html).

The heating law needs an identified model: WORK/heating_model.json if there is one (copied into
both sub-workspaces), else the model shipped with planner, else one identified here from a PRBS
excitation run of the unsupported part (``runs/excite``), and the summary says which.

Rerunning the study replaces what it wrote before: the two layer tables and the study's own
runs (ids ``closed-loop`` and ``excite``) in the sub-workspaces.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from planner.config import Config
from planner.errors import PlannerError
from planner.report.study import study_outputs
from planner.tools.builds import copy_config, drop_run, run_builds
from planner.workspace import Workspace, shown_path

STUDY_DIR = "study-supports"
VARIANTS = (("unsupported", "none"), ("supported", "lines"))
RUN_ID = "closed-loop"
EXCITE_ID = "excite"


def run_supports_study(part: Path, workspace: Workspace, cfg: Config, config_source: str, t_ref_k: float | None = None,
                       progress=lambda info: None, notify=lambda msg: None, seed: int = 0,
                       scheduler: str | None = None, workers: int | None = None) -> dict:
    from planner.runtime.controller import DEFAULT_HEATING_MODEL
    from planner.runtime.stage import RunOptions
    from planner.slicing.stage import PartSpec, run_slice

    part = Path(part)
    if not part.is_file():
        raise PlannerError(f"{part}: no such STL file")
    t_ref = cfg.optimize.t_ref_k if t_ref_k is None else float(t_ref_k)
    base = workspace.ensure().path(STUDY_DIR)
    notes: list[str] = []
    subs: dict[str, Workspace] = {}
    slices = {}
    for name, supports in VARIANTS:
        sub = Workspace(base / name).ensure()
        copy_config(config_source, sub)
        notify(f"{name}: slicing {part}" + (" with line supports" if supports == "lines" else ""))
        slices[name] = run_slice([PartSpec(part)], sub, cfg, config_source, supports=supports,
                                 notify=lambda m, name=name: notify(f"{name}: {m}"))
        subs[name] = sub
    part_id = slices["unsupported"]["parts"][0]["part"]
    if slices["supported"]["parts"][0]["support_exposure_s"] <= 0:
        notes.append(f"{part}: no face flatter than supports.overhang_deg = {cfg.supports.overhang_deg:g} deg, so "
                     "no supports were generated: both builds are the same part")

    # The heating law's model: the workspace's, else the shipped one, else identify one here.
    mine = workspace.path("heating_model.json")
    if mine.exists():
        for sub in subs.values():
            shutil.copyfile(mine, sub.path("heating_model.json"))
        heating = shown_path(mine, workspace.root)
        notes.append(f"heating model: {heating}")
    else:
        for sub in subs.values():
            stale = sub.path("heating_model.json")
            if stale.exists():
                stale.unlink()  # an earlier study's copy: this one uses what WORK holds now
        if DEFAULT_HEATING_MODEL.exists():
            heating = shown_path(DEFAULT_HEATING_MODEL, workspace.root)
            notes.append(f"heating model: none in the workspace, used the shipped {DEFAULT_HEATING_MODEL.name}")
        else:
            heating = _identify_here(subs, cfg, config_source, seed, progress, notify)
            heating = shown_path(heating, workspace.root)
            notes.append(f"heating model: none in the workspace and none shipped; identified {heating} from a "
                         f"PRBS excitation run of the unsupported part (run {EXCITE_ID})")

    builds = []
    for name, sub in subs.items():
        drop_run(sub, RUN_ID)
        builds.append((f"{name}: closed-loop run at T_ref {t_ref - 273.15:.1f} °C", sub, cfg,
                       RunOptions(mode="closed-loop", seed=seed, t_ref_k={"": t_ref}, run_id=RUN_ID)))
    paths = run_builds(builds, config_source, scheduler, workers, progress, notify)
    journals = dict(zip(subs, paths))
    return study_outputs(base, part, part_id, journals, heating, notes)


def _identify_here(subs: dict[str, Workspace], cfg: Config, config_source: str, seed: int, progress, notify) -> str:
    from planner.runtime.export import export_run
    from planner.runtime.identify import run_identify
    from planner.runtime.stage import RunOptions, start_run

    sub = subs["unsupported"]
    drop_run(sub, EXCITE_ID)
    notify("no heating model: PRBS excitation run of the unsupported part, then identify")
    start_run(sub, cfg, config_source, RunOptions(mode="excite", seed=seed, run_id=EXCITE_ID), progress, notify)
    log = export_run(sub, EXCITE_ID, None)["build_log"]
    model = run_identify(Path(log), sub, cfg)["heating_model"]
    shutil.copyfile(model, subs["supported"].path("heating_model.json"))
    return model
