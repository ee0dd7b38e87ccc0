"""The runtime stage at its edge: `planner run` (workspace -> runs/<id>/journal.sqlite)."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, replace

import numpy as np

import planner
from planner.config import Config
from planner.errors import PlannerError
from planner.runtime.export import resolve_run, runs_dir
from planner.runtime.journal import Journal
from planner.runtime.machines.base import MachineError
from planner.runtime.metrics import mpc_law_layers, run_metrics
from planner.runtime.run import GracefulStop, Reader, RunContext, StopRequested, run_layers
from planner.slicing.table import LayerTable
from planner.workspace import Workspace, sha256_file

MODES = ("uncontrolled", "static-idt", "open-loop", "excite", "closed-loop", "heating-only")
PLAN_MODES = ("open-loop", "closed-loop", "heating-only")  # the modes that build plan.csv (if any)


@dataclass(frozen=True)
class RunOptions:
    mode: str
    seed: int = 0
    static_idt_s: float = 15.0
    t_ref_k: dict | None = None  # per part ("" = every part)
    buffer_layers: int | None = None
    machine: str = "virtual"
    run_id: str | None = None
    faults: dict | None = None  # snapshot index -> fault kind (tests, demonstrations)
    max_layers: int | None = None  # stop after this many plate layers (tests of resume)
    mpc: bool = False  # --closed-loop --mpc: predictive heating mode (planner.runtime.mpc)
    mpc_horizon: int | None = 200  # window [layers]; None or 0: the full remaining horizon
    online_model: bool = False  # --online-model: the MPC's G from the online estimate
    mpc_budget_s: float = 0.5  # --mpc-budget: wall-clock budget of a layer's solve [s]
    mpc_replan_dwell: bool = False  # --mpc-replan-dwell: the MPC's dwells become the plan's expected ones
    mpc_model_gain: bool = False  # --mpc-model-gain: no gain correction / keep-heating with the online model
    mpc_solver: str = "newton"  # --mpc-solver: "newton" (active-set Newton from warm starts, IPOPT if it fails) or "ipopt"
    mpc_max_offset_k: float | None = 50.0  # --mpc-max-offset: above this model offset [K] the law heats; None: never


def _loops(workspace: Workspace, cfg: Config) -> dict[str, list[list[np.ndarray]]]:
    from planner.slicing.stage import reslice_from_sidecar

    result = reslice_from_sidecar(workspace, cfg)
    return {sp.part.part_id: [sp.sections.loops_of_layer(i) for i in range(sp.n_layers)] for sp in result.parts}


def _context(table: LayerTable, cfg: Config, t_ref_k: dict[str, float], loops) -> RunContext:
    parts = table.parts
    return RunContext(
        parts=parts,
        n_layers={p: len(table.of_part(p)) for p in parts},
        exposure_s={p: table.of_part(p).exposure_s for p in parts},
        support_energy_j={p: table.of_part(p).support_energy_j for p in parts},
        t_ref_k=t_ref_k,
        snapshot_s=cfg.machine.snapshot_s,
        max_idt_s=cfg.machine.max_idt_s,
        power_min_w=cfg.process.power_min_w,
        power_max_w=cfg.process.power_max_w,
        loops=loops,
    )


def _policy(opts: RunOptions, cfg: Config, workspace: Workspace, table: LayerTable, ctx: RunContext):
    from planner.runtime.policies import Schedule, prbs

    parts, n = ctx.parts, max(ctx.n_layers.values())
    nominal = cfg.process.power_nominal_w
    flat = {p: np.full(n, nominal) for p in parts}
    if opts.mode == "uncontrolled":
        return Schedule("uncontrolled", parts, flat, np.zeros(n))
    if opts.mode == "static-idt":
        return Schedule("static-idt", parts, flat, np.full(n, opts.static_idt_s))
    if opts.mode == "excite":
        power = {p: prbs(n, opts.seed + i, cfg.process.power_min_w, cfg.process.power_max_w, start=20)
                 for i, p in enumerate(parts)}
        return Schedule("excite", parts, power, np.full(n, opts.static_idt_s))
    plan = _plan_grid(workspace, ctx) if opts.mode == "open-loop" or workspace.path("plan.csv").exists() else None
    if opts.mode == "open-loop":
        power, idt = plan
        return Schedule("open-loop", parts, power, idt)
    from planner.runtime.controller import switched_policy

    policy = switched_policy(opts, cfg, ctx, plan, workspace)
    if opts.mpc:
        from planner.runtime.mpc import mpc_policy

        policy = mpc_policy(opts, cfg, ctx, plan, workspace, table, policy)
    return policy


def _plan_grid(workspace: Workspace, ctx: RunContext):
    from planner.ocp.plan import Plan

    plan = Plan.from_csv(workspace.require("plan.csv", "planner optimize"))
    n = max(ctx.n_layers.values())
    power, idt = {}, np.zeros(n)
    for p in ctx.parts:
        mine = plan.of_part(p)
        if len(mine) != ctx.n_layers[p]:
            raise PlannerError(f"plan.csv has {len(mine)} layers of part {p}, the layer table {ctx.n_layers[p]}: "
                               "run `planner optimize` again")
        for name, values, lo, hi, unit in (("idt_s", mine.idt_s, 0.0, ctx.max_idt_s, "s (machine.max_idt_s)"),
                                            ("power_w", mine.power_w, ctx.power_min_w - 1e-6, ctx.power_max_w + 1e-6,
                                             "W (the process window)")):
            bad = np.flatnonzero((values < lo) | (values > hi))
            if bad.size:
                k = bad[0]
                raise PlannerError(f"plan.csv: part {p}, layer {int(mine.layer[k])}: {name} = {values[k]:g}: expected "
                                   f"{max(lo, 0.0):g}..{hi:g} {unit}; run `planner optimize` again")
        grid = np.full(n, float(mine.power_w[-1]))
        grid[mine.layer - 1] = mine.power_w
        power[p] = grid
        idt[mine.layer - 1] = mine.idt_s
    return power, idt


def make_machine(opts: RunOptions, cfg: Config, table: LayerTable, loops, order=None):
    from planner.runtime import camera as cam

    if opts.machine == "virtual":
        from planner.runtime.machines.virtual import Latencies, VirtualMachine

        faults = cam.FaultInjector({int(k): v for k, v in opts.faults.items()}, seed=opts.seed) if opts.faults else None
        m = cfg.machine
        return VirtualMachine(
            table, loops, params=replace(cfg.virtual, recoat_s=m.recoat_s), camera_params=cfg.camera,
            latencies=Latencies(m.controller_pause_s, m.snapshot_s, m.recoat_s), seed=opts.seed,
            power_min_w=cfg.process.power_min_w, power_max_w=cfg.process.power_max_w,
            support_power_w=cfg.process.support_power_w, order=order, faults=faults,
        )
    if opts.machine.startswith("exec:"):
        from planner.runtime.machines.external import ExternalMachine

        return ExternalMachine(opts.machine[5:], cfg, table)
    raise PlannerError(f"--machine {opts.machine!r}: expected 'virtual' or 'exec:COMMAND'")


def new_run_id(workspace: Workspace, mode: str) -> str:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = f"{stamp}-{mode}"
    rid, n = base, 1
    while (runs_dir(workspace) / rid).exists():
        n += 1
        rid = f"{base}-{n}"
    return rid


def _t_ref(opts: RunOptions, cfg: Config, parts: list[str]) -> dict[str, float]:
    given = opts.t_ref_k or {}
    unknown = sorted(p for p in given if p and p not in parts)
    if unknown:
        raise PlannerError(f"--t-ref {unknown[0]}=...: no part {unknown[0]!r} in layers.csv (parts: {', '.join(parts)})")
    default = given.get("", cfg.optimize.t_ref_k)
    return {p: float(given.get(p, default)) for p in parts}


def start_run(workspace: Workspace, cfg: Config, config_source: str, opts: RunOptions, progress=lambda i: None,
              notify=lambda m: None) -> dict:
    if opts.mode not in MODES:
        raise PlannerError(f"run mode {opts.mode!r}: expected one of {', '.join(MODES)}")
    layers_path = workspace.require("layers.csv", "planner slice PART.stl")
    table = LayerTable.from_csv(layers_path)
    loops = _loops(workspace, cfg)
    t_ref = _t_ref(opts, cfg, table.parts)
    ctx = _context(table, cfg, t_ref, loops)
    policy = _policy(opts, cfg, workspace, table, ctx)
    run_id = opts.run_id or new_run_id(workspace, opts.mode)
    path = runs_dir(workspace) / run_id / "journal.sqlite"
    if path.exists():
        raise PlannerError(f"{path}: run {run_id} exists; use --resume {run_id}")
    machine = make_machine(opts, cfg, table, loops)
    journal = Journal(path, create=True)
    try:
        journal.set_meta(
            run=run_id, mode=opts.mode, seed=opts.seed, static_idt_s=opts.static_idt_s, machine=opts.machine,
            parts=table.parts, t_ref_k=t_ref, power_min_w=cfg.process.power_min_w,
            power_max_w=cfg.process.power_max_w, config=cfg.to_dict(), config_source=config_source,
            layers_sha256=sha256_file(layers_path),
            plan_sha256=sha256_file(workspace.path("plan.csv")) if workspace.path("plan.csv").exists() else None,
            buffer_layers=opts.buffer_layers, faults=opts.faults, planner_version=planner.__version__,
            mpc={"mpc": opts.mpc, "mpc_horizon": opts.mpc_horizon, "online_model": opts.online_model,
                 "mpc_budget_s": opts.mpc_budget_s, "mpc_replan_dwell": opts.mpc_replan_dwell,
                 "mpc_model_gain": opts.mpc_model_gain, "mpc_solver": opts.mpc_solver,
                 "mpc_max_offset_k": opts.mpc_max_offset_k},
            created=dt.datetime.now().isoformat(timespec="seconds"), finished=False,
        )
        from planner.runtime.journal import LayerRecord
        from planner.runtime.run import _snap_and_read

        reader = Reader(ctx, cfg.camera)
        try:
            machine.start_job(1)
            # The ILT before the first layer: a frame of the plate before anything is exposed.
            first, _ = _snap_and_read(machine, reader, 1, LayerRecord(0, "", 0.0), 0, ctx.snapshot_s)
        except MachineError as exc:
            _machine_failed(machine, journal, run_id, exc)
        return _drive(machine, policy, journal, ctx, reader, 1, first, opts, progress, notify)
    finally:
        machine.stop()
        journal.close()


def _machine_failed(machine, journal: Journal, run_id: str, exc: Exception):
    machine.stop()
    journal.event(journal.last_layer(), None, "error", str(exc))
    raise PlannerError(f"run {run_id}: {exc}; stopped after layer {journal.last_layer()}, laser off, journal intact",
                       exit_code=4) from None


def resume_run(workspace: Workspace, cfg_default: Config, run: str | None, progress=lambda i: None,
               notify=lambda m: None, max_layers: int | None = None) -> dict:
    from planner.config import config_from_dict

    path = resolve_run(workspace, run)
    journal = Journal(path)
    try:
        meta = journal.meta()
        if meta.get("finished"):
            raise PlannerError(f"run {meta['run']} is finished ({journal.last_layer()} layers); nothing to resume")
        cfg = config_from_dict(meta["config"], source=f"{path} (config of the run)")
        layers_path = workspace.require("layers.csv", "planner slice PART.stl")
        if sha256_file(layers_path) != meta["layers_sha256"]:
            raise PlannerError(f"{layers_path}: changed since run {meta['run']} started; cannot resume it")
        plan_path = workspace.path("plan.csv")
        plan_sha = sha256_file(plan_path) if plan_path.exists() else None
        if meta["mode"] in PLAN_MODES and plan_sha != meta.get("plan_sha256"):
            # The plan is the run's feed-forward (buffer power and dwell, the power the law
            # corrects): another one would build the rest of the part with another controller.
            now = "was removed" if plan_sha is None else ("appeared" if meta.get("plan_sha256") is None else "changed")
            raise PlannerError(f"{plan_path}: {now} since run {meta['run']} started (it is the run's feed-forward); "
                               "cannot resume it")
        table = LayerTable.from_csv(layers_path)
        loops = _loops(workspace, cfg)
        opts = RunOptions(mode=meta["mode"], seed=int(meta["seed"]), static_idt_s=float(meta["static_idt_s"]),
                          t_ref_k=meta["t_ref_k"], buffer_layers=meta.get("buffer_layers"), machine=meta["machine"],
                          run_id=meta["run"], faults=meta.get("faults"), max_layers=max_layers,
                          **(meta.get("mpc") or {}))
        ctx = _context(table, cfg, {p: float(v) for p, v in meta["t_ref_k"].items()}, loops)
        policy = _policy(opts, cfg, workspace, table, ctx)
        machine = make_machine(opts, cfg, table, loops)
        last, mstate, cstate = journal.last_state()
        pending = {p: None for p in ctx.parts}
        try:
            if last > 0:
                machine.restore(mstate, last)
                policy.restore(cstate["policy"])
                pending = cstate["pending_ilt"]
            else:
                from planner.runtime.journal import LayerRecord
                from planner.runtime.run import _snap_and_read

                machine.start_job(1)
                reader0 = Reader(ctx, cfg.camera)
                pending, _ = _snap_and_read(machine, reader0, 1, LayerRecord(0, "", 0.0), 0, ctx.snapshot_s)
        except MachineError as exc:
            _machine_failed(machine, journal, meta["run"], exc)
        notify(f"resuming run {meta['run']} after layer {last}")
        journal.event(last, machine.now_s(), "info", f"resumed after layer {last}")
        reader = Reader(ctx, cfg.camera)
        return _drive(machine, policy, journal, ctx, reader, last + 1, pending, opts, progress, notify)
    finally:
        if "machine" in locals():
            machine.stop()
        journal.close()


def _drive(machine, policy, journal: Journal, ctx: RunContext, reader: Reader, first: int, pending, opts: RunOptions,
           progress, notify) -> dict:
    stop_after = None if opts.max_layers is None else opts.max_layers
    with GracefulStop() as stop:
        def should_stop():
            return stop() or (stop_after is not None and journal.last_layer() >= stop_after)

        try:
            run_layers(machine, policy, journal, ctx, reader, first, pending, progress, should_stop, interrupt=stop)
            finished = True
        except StopRequested as exc:
            finished = False
            redo = f" (layer {exc.redo_layer} was stopped in its dwell: resuming builds it again)" if exc.redo_layer else ""
            notify(f"stopped safely after layer {journal.last_layer()}, laser off{redo}; resume with "
                   f"`planner run --resume {journal.meta()['run']}`")
        except MachineError as exc:
            machine.stop()
            journal.event(journal.last_layer(), None, "error", str(exc))
            raise PlannerError(f"run {journal.meta()['run']}: {exc}; stopped after layer {journal.last_layer()}, "
                               "laser off, journal intact", exit_code=4) from None
        finally:
            machine.stop()
    metrics = run_metrics(journal)
    for part, pm in metrics["parts"].items():
        if pm.get("max_ilt_k") is None and journal.last_layer() > 0:
            # Nothing was measured: the run's numbers are the feed-forward's, not a control result.
            msg = (f"the camera read no ILT of part {part} in any layer (its region of interest gave no "
                   "usable pixels): the controller had nothing to act on")
            journal.event(journal.last_layer(), None, "warning", msg)
            notify(f"warning: {msg}")
    journal.set_meta(finished=finished, metrics=metrics)
    meta = journal.meta()
    law = mpc_law_layers(journal) if (meta.get("mpc") or {}).get("mpc") else {}
    for part, (n, heating) in law.items():
        if n:
            notify(f"note: MPC: the feedback law heated {n} of the {heating} heating layers of part {part}: the "
                   f"model's one-step error was above --mpc-max-offset {meta['mpc'].get('mpc_max_offset_k')} K there")
    extra = {"mpc_law_layers": {p: n for p, (n, _) in law.items()}} if law else {}
    return {"run": meta["run"], "journal": str(journal.path), "mode": meta["mode"], "finished": finished,
            "last_layer": journal.last_layer(), **metrics, **extra}

