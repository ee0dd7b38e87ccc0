"""`planner study control PART.stl`: the switched controller against switched + MPC and switched +
MPC + online model, on the virtual machine as configured and with a mismatch the model does
not know (:func:`run_control_study`); its tables and figure are :func:`planner.report.study.control_outputs`."""

from __future__ import annotations

import shutil
from pathlib import Path

from planner.config import Config
from planner.errors import PlannerError
from planner.report.study import CONTROLLERS, control_outputs
from planner.tools.builds import copy_config, drop_run, run_builds
from planner.workspace import Workspace

CONTROL_DIR = "study-control"
DEFAULT_MISMATCH = 0.3


def control_folder(part: Path, supports: str, mismatch_rel: float) -> str:
    """The study's folder name in WORK/study-control/: the part's stem, "-supported" with
    supports, "-mismatch-30" (the signed percentage) for another mismatch than the default 30 %
    (so a study of the colder machine does not overwrite the hotter one's)."""
    name = part.stem + ("" if supports == "none" else "-supported")
    if mismatch_rel != DEFAULT_MISMATCH:
        name += f"-mismatch{100 * mismatch_rel:+.4g}"
    return name


def mismatch_config(cfg: Config, mismatch_rel: float) -> Config:
    """The virtual machine of the mismatch case: absorptivity higher and powder conductivity
    lower than the config's by ``mismatch_rel`` (0.3: 30 %; both make the part hotter than the
    model fitted on the unchanged machine predicts), or the other way round for a negative
    value (a colder machine)."""
    v = cfg.virtual
    return cfg.replace("virtual", powder_conductivity_w_per_m_k=v.powder_conductivity_w_per_m_k * (1 - mismatch_rel),
                       absorptivity=min(v.absorptivity * (1 + mismatch_rel), 1.0))


def run_control_study(part: Path, workspace: Workspace, cfg: Config, config_source: str, t_ref_k: float | None = None,
                      mismatch_rel: float = DEFAULT_MISMATCH, horizon: int = 200, progress=lambda info: None,
                      notify=lambda msg: None, seed: int = 0, seeds: int = 1, supports: str = "none",
                      scheduler: str | None = None, workers: int | None = None) -> dict:
    """Switched vs switched + MPC vs switched + MPC + online model on ``part``, on the virtual
    machine as configured ("nominal") and with the mismatch of :func:`mismatch_config`; every
    run at the same T_ref [K]. Each of the six builds runs once per seed ``seed``,
    ``seed + 1``, ... (``seeds`` of them: the virtual machine's and camera's noise), so a
    difference between controllers can be told from the noise of one build. Writes
    WORK/study-control/<part>/study.{csv,md,json,png} (``<part>-supported/`` with ``supports``
    other than "none": 'lines' generates breakaway line supports, or an STL of them, as
    ``planner slice --supports``; ``-mismatch-30`` and the like appended for a mismatch other
    than 0.3: :func:`control_folder`); run ids ``<case>-<controller>`` for the first seed and
    ``<case>-<controller>-seed<N>`` for the others."""
    from planner.runtime.controller import DEFAULT_HEATING_MODEL
    from planner.runtime.options import MpcOptions, RunOptions
    from planner.slicing.stage import PartSpec, run_slice

    part = Path(part)
    if not part.is_file():
        raise PlannerError(f"{part}: no such STL file")
    if not -1.0 < mismatch_rel < 1.0:
        raise PlannerError(f"--mismatch {mismatch_rel:g}: must be a fraction in (-1, 1) (0.3 is 30 %)")
    RunOptions(mode="closed-loop", seed=seed, mpc=True, mpc_options=MpcOptions(horizon=horizon)).validate(cfg.machine.max_idt_s)
    if seeds < 1:
        raise PlannerError(f"--seeds {seeds}: must be at least 1 (builds per controller and machine)")
    t_ref = cfg.optimize.t_ref_k if t_ref_k is None else float(t_ref_k)
    base = workspace.ensure().path(CONTROL_DIR) / control_folder(part, supports, mismatch_rel)
    sub = Workspace(base).ensure()
    copy_config(config_source, sub)
    notes: list[str] = []
    notify(f"slicing {part}" + ("" if supports == "none" else f" with supports ({supports})"))
    sliced = run_slice([PartSpec(part)], sub, cfg, config_source, supports=supports, notify=notify)
    part_id = sliced["parts"][0]["part"]
    if supports != "none":
        if sliced["parts"][0]["support_exposure_s"] <= 0:
            notes.append(f"supports {supports}: none were generated (no face flatter than supports.overhang_deg = "
                         f"{cfg.supports.overhang_deg:g} deg): the part is built alone")
        else:
            notes.append(f"supports: {supports} (exposed at their fixed power, counted in exposure time and energy)")
    mine = workspace.path("heating_model.json")
    if mine.exists():
        shutil.copyfile(mine, sub.path("heating_model.json"))
        notes.append(f"heating model: {mine}")
    else:
        if sub.path("heating_model.json").exists():
            sub.path("heating_model.json").unlink()
        notes.append(f"heating model: the shipped {DEFAULT_HEATING_MODEL.name}")
    if workspace.path("model.json").exists():
        shutil.copyfile(workspace.path("model.json"), sub.path("model.json"))
        notes.append(f"thermal model: {workspace.path('model.json')}")
    else:
        if sub.path("model.json").exists():
            sub.path("model.json").unlink()
        notes.append("thermal model: the shipped default_model.json (fitted on the unchanged virtual machine)")
    v = cfg.virtual
    cases = {"nominal": cfg, "mismatch": mismatch_config(cfg, mismatch_rel)}
    mv = cases["mismatch"].virtual
    notes.append(f"mismatch: virtual.powder_conductivity_w_per_m_k {v.powder_conductivity_w_per_m_k:g} -> "
                 f"{mv.powder_conductivity_w_per_m_k:g} W/(m K), virtual.absorptivity {v.absorptivity:g} -> "
                 f"{mv.absorptivity:g} (the model is not refitted)")
    if seeds > 1:
        notes.append(f"{seeds} seeds ({seed}..{seed + seeds - 1}); the figure shows seed {seed}")
    keys, builds = [], []
    for s in range(seed, seed + seeds):
        for case, case_cfg in cases.items():
            for name, legend, (mpc, online) in CONTROLLERS:
                rid = f"{case}-{name}" + (f"-seed{s}" if s != seed else "")
                drop_run(sub, rid)
                keys.append((case, name, s))
                builds.append((f"{case}: {legend}, T_ref {t_ref - 273.15:.1f} °C" + (f", seed {s}" if seeds > 1 else ""),
                               sub, case_cfg, RunOptions(mode="closed-loop", seed=s, t_ref_k={"": t_ref}, run_id=rid, mpc=mpc,
                                                         mpc_options=MpcOptions(horizon=horizon, online_model=online))))
    journals = dict(zip(keys, run_builds(builds, config_source, scheduler, workers, progress, notify)))
    return control_outputs(base, part, part_id, journals, t_ref, mismatch_rel, horizon, notes)
