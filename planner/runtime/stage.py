"""The runtime stage at its edge: `planner run` (workspace -> runs/<id>/journal.sqlite)."""

from __future__ import annotations

import contextlib
import datetime as dt
import signal
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

import planner
from planner.artefacts.layers import LayerTable
from planner.config import Config
from planner.errors import PlannerError
from planner.runtime import journal as journal_file
from planner.runtime.export import resolve_run, runs_dir
from planner.runtime.journal import Journal
from planner.runtime.machines.base import MachineError
from planner.runtime.metrics import mpc_law_layers, run_metrics
from planner.runtime.options import PLAN_MODES, MpcOptions, RunOptions
from planner.runtime.policy import Policy
from planner.runtime.blind import CameraLoss, CameraLost
from planner.runtime.run import GracefulStop, Reader, RunContext, StopRequested, run_layers
from planner.workspace import Workspace, sha256_file, shown_path

def _loops(workspace: Workspace, cfg: Config) -> dict[str, list[list[np.ndarray]]]:
    from planner.slicing.stage import reslice_from_sidecar

    result = reslice_from_sidecar(workspace, cfg)
    return {sp.part.part_id: [sp.sections.loops_of_layer(i) for i in range(sp.n_layers)] for sp in result.parts}


def _check_sliced(layers_path: Path, table: LayerTable, loops: dict) -> None:
    """The layer table against what its sidecar says was sliced (the sections the camera's regions
    of interest come from): the same parts in the same order, as many layers each."""
    if list(loops) != table.parts:
        raise PlannerError(f"{layers_path}: parts {', '.join(table.parts)}; its sidecar {layers_path.with_suffix('.json').name} "
                           f"(what was sliced): {', '.join(loops)}: the table was edited after `planner slice`; rerun it")
    for p in table.parts:
        n = int(np.sum(table.part == p))
        if len(loops[p]) != n:
            raise PlannerError(f"{layers_path}: part {p} has {n} layers; its sidecar's sliced file {len(loops[p])}: the "
                               "table was edited after `planner slice`; rerun it")


def _context(table: LayerTable, cfg: Config, t_ref_k: dict[str, float], loops, buffer_layers: int = 0) -> RunContext:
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
        support_exposure_s={p: table.of_part(p).support_exposure_s for p in parts},
        recoat_s=cfg.machine.recoat_s,
        controller_pause_s=cfg.machine.controller_pause_s,
        buffer_layers=buffer_layers,
    )


def _policy(opts: RunOptions, cfg: Config, workspace: Workspace, table: LayerTable, ctx: RunContext) -> Policy:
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
        from planner.runtime.mpcsetup import mpc_law

        policy.law = mpc_law(opts, cfg, workspace, table, policy)  # the feedback law its fallback
    return policy


def _plan_grid(workspace: Workspace, ctx: RunContext):
    from planner.artefacts.plan import Plan

    plan = Plan.from_csv(workspace.require("plan.csv", "planner optimize"))
    n = max(ctx.n_layers.values())
    power, idt = {}, np.zeros(n)
    for p in ctx.parts:
        mine = plan.of_part(p)
        n = ctx.n_layers[p]
        # Layer k's power goes to grid row k - 1: a layer 0 would be the last layer's, 1151 an IndexError.
        wrong = [int(k) for k in mine.layer if not 1 <= k <= n]
        if wrong:
            raise PlannerError(f"plan.csv: part {p}, layer {wrong[0]}: expected layers 1..{n} (as in layers.csv); run "
                               "`planner optimize` again")
        if len(mine) != n or len(set(mine.layer.tolist())) != n:
            raise PlannerError(f"plan.csv has {len(set(mine.layer.tolist()))} distinct layers in {len(mine)} rows of "
                               f"part {p}, the layer table {n}: run `planner optimize` again")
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
    if opts.machine == "virtual":
        from planner.runtime.machines.virtual import Latencies, VirtualMachine
        from planner.runtime.virtual.frame_faults import FaultInjector

        faults = FaultInjector({int(k): v for k, v in opts.faults.items()}, seed=opts.seed) if opts.faults else None
        m = cfg.machine
        return VirtualMachine(
            table, loops, params=replace(cfg.virtual, recoat_s=m.recoat_s), camera_params=cfg.camera,
            latencies=Latencies(m.controller_pause_s, m.snapshot_s, m.recoat_s), seed=opts.seed,
            power_min_w=cfg.process.power_min_w, power_max_w=cfg.process.power_max_w,
            support_power_w=cfg.process.support_power_w, order=order, faults=faults,
        )
    if opts.machine.startswith("exec:"):
        from planner.runtime.machines.external import ExternalMachine

        return ExternalMachine(opts.machine[5:], cfg, table, seed=opts.seed)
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
    t_ref = {p: float(given.get(p, default)) for p in parts}
    from planner.units import check_t_ref_above_plate

    check_t_ref_above_plate({p: t for p, t in given.items() if p in t_ref or p == ""} | {"": default},
                            cfg.material.plate_temperature_k, "material.plate_temperature_k")
    return t_ref


def start_run(workspace: Workspace, cfg: Config, config_source: str, opts: RunOptions, progress=lambda i: None,
              notify=lambda m: None) -> dict:
    opts.validate(cfg.machine.max_idt_s)
    with contextlib.ExitStack() as held:
        with workspace.reading():  # the inputs, and their hashes in the meta, are one set
            layers_path = workspace.require("layers.csv", "planner slice PART.stl")
            table = LayerTable.from_csv(layers_path)
            loops = _loops(workspace, cfg)
            _check_sliced(layers_path, table, loops)
            t_ref = _t_ref(opts, cfg, table.parts)
            ctx = _context(table, cfg, t_ref, loops, _buffer_layers(opts, cfg))
            _check_buffer(opts, cfg, ctx)
            policy = _policy(opts, cfg, workspace, table, ctx)
            run_id, path = _claim_run(held, workspace, opts, notify)
            meta = dict(
                run=run_id, mode=opts.mode, seed=opts.seed, static_idt_s=opts.static_idt_s, machine=opts.machine,
                parts=table.parts, t_ref_k=t_ref, power_min_w=cfg.process.power_min_w,
                power_max_w=cfg.process.power_max_w, config=cfg.to_dict(), config_source=config_source,
                layers_sha256=sha256_file(layers_path),
                plan_sha256=sha256_file(workspace.path("plan.csv")) if workspace.path("plan.csv").exists() else None,
                buffer_layers=opts.buffer_layers, faults=opts.faults, planner_version=planner.__version__,
                mpc=opts.mpc_options.meta(opts.mpc, policy.window),
                inputs=_inputs(workspace, opts), on_camera_loss=_camera_loss(opts, cfg, policy).action,
                created=dt.datetime.now().isoformat(timespec="seconds"), finished=False,
            )
        machine = make_machine(opts, cfg, table, loops)
        try:
            _check_bounds(machine, policy, ctx, 1)
            journal = Journal.create(path, meta)
        except BaseException:
            machine.stop()
            raise
        try:
            from planner.runtime.journal import LayerRecord
            from planner.runtime.run import _snap_and_read

            reader = Reader(ctx, cfg.camera)
            try:
                machine.start_job(1)
                # The ILT before the first layer: a frame of the plate before anything is exposed.
                first, _ = _snap_and_read(machine, reader, 1, LayerRecord(0, "", 0.0), 0, ctx.snapshot_s)
            except MachineError as exc:
                _machine_failed(machine, journal, run_id, exc)
            return _drive(machine, policy, journal, ctx, reader, 1, first, opts, progress, notify,
                          _camera_loss(opts, cfg, policy), _Checks(ctx, table, workspace, cfg, 1))
        finally:
            machine.stop()
            journal.close()


def _buffer_layers(opts: RunOptions, cfg: Config) -> int:
    """The run's buffer layers: --buffer-layers, else controller.buffer_layers."""
    return int(opts.buffer_layers if opts.buffer_layers is not None else cfg.controller.buffer_layers)


def _check_buffer(opts: RunOptions, cfg: Config, ctx: RunContext) -> None:
    """The controller starts after its buffer layers: a buffer as long as the plate leaves it
    nothing to do. Refused as `planner optimize` refuses it (one layer after the buffer is not a
    loop either)."""
    if opts.mode not in ("closed-loop", "heating-only"):
        return
    n = max(ctx.n_layers.values())
    given = opts.buffer_layers is not None
    b = _buffer_layers(opts, cfg)
    if b >= n - 1:
        what = f"--buffer-layers {b}" if given else f"controller.buffer_layers = {b}"
        raise PlannerError(f"{what}: the plate has only {n} layers; nothing left to control (give --buffer-layers "
                           f"{max(n - 2, 0)} or fewer)")


def _inputs(workspace: Workspace, opts: RunOptions) -> dict[str, str | None]:
    """The workspace files the run reads, name -> SHA-256 (None: absent, a built-in default stands
    in), recorded at the start so that a resume continues on the same ones (_check_inputs)."""
    names = ["layers.csv", "layers.json"]
    if opts.mode in PLAN_MODES:
        names.append("plan.csv")  # the open loop's schedule, the controller's feed-forward when there
    if opts.mode in ("closed-loop", "heating-only"):
        names.append("heating_model.json")
    if opts.mpc:
        names.append("model.json")
    return {n: sha256_file(workspace.path(n)) if workspace.path(n).is_file() else None for n in names}


def _check_inputs(workspace: Workspace, meta: dict, cfg_now: Config, config_source: str | None) -> None:
    """Refuse to resume on an input (layer table, plan, models, config) other than the run's own."""
    rid = meta["run"]
    recorded = meta.get("inputs")
    if recorded is None:  # a journal from before the inputs were recorded: what it has
        recorded = {"layers.csv": meta["layers_sha256"]}
        if meta["mode"] in PLAN_MODES and "plan_sha256" in meta:
            recorded["plan.csv"] = meta["plan_sha256"]
    for name, then in recorded.items():
        path = workspace.path(name)
        now = sha256_file(path) if path.is_file() else None
        if now == then:
            continue
        if then is None:
            why = (f"was not in the workspace when run {rid} started (it ran without it); move it away to "
                   "resume the run, or start a new one")
        elif now is None:
            why = f"is gone since run {rid} started; put it back (SHA-256 {then[:12]}...) to resume the run"
        else:
            why = (f"changed since run {rid} started (SHA-256 {then[:12]}... then, {now[:12]}... now); restore it "
                   "to resume the run, or start a new one")
        raise PlannerError(f"{path}: {why}")
    from planner.config import config_from_dict

    then_cfg = config_from_dict(meta["config"], source=f"run {rid}'s journal").to_dict()
    now_cfg = cfg_now.to_dict()
    changed = [(f"{sec}.{key}", now_cfg.get(sec, {}).get(key), value)
               for sec, keys in then_cfg.items() for key, value in keys.items()
               if now_cfg.get(sec, {}).get(key) != value]
    if changed:
        key, now, then = changed[0]
        more = f" (and {len(changed) - 1} more)" if len(changed) > 1 else ""
        source = config_source or "the config given"
        started = meta.get("config_source") or "its config"
        raise PlannerError(f"{source}: {key} = {_shown(now)} now, {_shown(then)} when run {rid} started{more} (from "
                           f"{started}); resume with the run's config (--config FILE), or start a new run")


def _shown(value) -> str:
    return f"{value:g}" if isinstance(value, float) else repr(value)


MODE_FLAGS = {"closed-loop": "--closed-loop", "heating-only": "--heating-only", "open-loop": "--open-loop",
              "uncontrolled": "--uncontrolled", "static-idt": "--static-idt", "excite": "--excite"}


def _conflicts(meta: dict, cfg: Config, given: dict) -> list[tuple[str, str]]:
    """(given, the journal's) for each option of `planner run` given with --resume that differs
    from the run's journal. ``given``: option -> value as the run command takes it (--t-ref:
    (texts, {part or '': kelvin or None}); --mpc-horizon 0 and --mpc-max-offset inf as None)."""
    ran_mpc, mpc = MpcOptions.from_meta(meta.get("mpc"))
    mode = meta["mode"]
    ran = MODE_FLAGS[mode] + (f" {float(meta['static_idt_s']):g}" if mode == "static-idt" else "")
    journal = {"--seed": meta["seed"], "--machine": meta["machine"], "--id": meta["run"],
               "--buffer-layers": cfg.controller.buffer_layers if meta.get("buffer_layers") is None
               else meta["buffer_layers"],
               "--mpc": ran_mpc, "--mpc-horizon": mpc.horizon, "--mpc-budget": mpc.budget_s,
               "--mpc-replan-dwell": mpc.replan_dwell, "--online-model": mpc.online_model,
               "--mpc-model-gain": mpc.model_gain, "--mpc-solver": mpc.solver, "--mpc-max-offset": mpc.max_offset_k,
               "--mpc-model": mpc.model}
    shown = {"--mpc-horizon": lambda v: "0" if v is None else str(v), "--mpc-max-offset": lambda v: "inf" if v is None else f"{v:g}"}
    out = []
    for opt, value in given.items():
        if opt in MODE_FLAGS.values():
            if opt == "--static-idt":
                if mode != "static-idt" or abs(float(value) - float(meta["static_idt_s"])) > 1e-9:
                    out.append((f"--static-idt {float(value):g}", ran))
            elif value and opt != MODE_FLAGS[mode]:
                out.append((opt, ran))
        elif opt == "--t-ref":
            texts, kelvin = value
            t_ref = {p: float(k) for p, k in meta["t_ref_k"].items()}
            asked = {p: kelvin.get(p, kelvin.get("")) for p in t_ref}
            if any(k is not None and abs(k - t_ref[p]) > 1e-6 for p, k in asked.items()):
                named = [p for p in kelvin if p and kelvin[p] is not None]
                if kelvin.get("") is not None and len(set(t_ref.values())) == 1:
                    had = f"--t-ref {next(iter(t_ref.values())) - 273.15:g}C"
                else:
                    had = " ".join(f"--t-ref {p}={t_ref[p] - 273.15:g}C" for p in (named or t_ref) if p in t_ref)
                out.append((" ".join(f"--t-ref {t}" for t in texts), had))
        elif opt in journal:
            then = journal[opt]
            same = (abs(float(value) - float(then)) <= 1e-9 if isinstance(value, float) and then is not None
                    else value == then)
            if not same:
                show = shown.get(opt, lambda v: f"{v:g}" if isinstance(v, float) else str(v))
                if isinstance(value, bool):
                    out.append((opt, opt if then else f"no {opt}"))
                else:
                    out.append((f"{opt} {show(value)}", f"{opt} {show(then)}"))
    return out


def _journal_lock(path: Path) -> Path:
    return path.with_name("journal.lock")


def _lock_run(held: contextlib.ExitStack, path: Path, command: str) -> None:
    """Hold run ``path``'s journal lock until ``held`` closes; another holder is one line naming it."""
    from planner import locks

    try:
        held.callback(locks.acquire(_journal_lock(path), command=command))
    except locks.LockBusy as busy:
        raise PlannerError(f"run {path.parent.name} is in use by {busy.who()}: wait for it to end, or stop it "
                           "first") from None
    except OSError as exc:
        raise PlannerError(f"{_journal_lock(path)}: cannot lock the run ({exc.strerror or exc.__class__.__name__})") from None


def _claim_run(held: contextlib.ExitStack, workspace: Workspace, opts: RunOptions, notify) -> tuple[str, Path]:
    """The new run's id and journal path, its lock held in ``held``. Until its journal exists, the
    run's folder is removed again if the start fails (a kill leaves it: `--resume` names it)."""
    for _ in range(100):
        run_id = opts.run_id or new_run_id(workspace, opts.mode)
        path = runs_dir(workspace) / run_id / "journal.sqlite"
        attempt = contextlib.ExitStack()
        try:
            _lock_run(attempt, path, f"planner run --{opts.mode} --id {run_id}")
        except PlannerError:
            if opts.run_id:
                raise
            continue  # another run took this time stamp's id just now: the next one
        with attempt:
            if path.exists():
                if not opts.run_id:
                    continue
                if journal_file.lacks_meta(path) and not journal_file.is_stub(path):
                    kept = journal_file.set_aside(path)
                    notify(f"run {run_id}: its journal had no meta (nothing can resume it): kept as {kept}, starting "
                           "again")
                elif not journal_file.is_stub(path):
                    raise PlannerError(f"{path}: run {run_id} exists; use --resume {run_id}")
                else:
                    notify(f"run {run_id}: replacing its empty journal (the run was killed while it created it)")
                    journal_file.remove(path)
            held.enter_context(attempt.pop_all())
            held.callback(_remove_unstarted, path)  # runs before the lock's release
            return run_id, path
    raise PlannerError(f"{runs_dir(workspace)}: no free run id; give one with --id")


def _remove_unstarted(path: Path) -> None:
    """A start that failed before its journal was created leaves no run folder behind."""
    if path.exists():
        return
    journal_file.remove_leftovers(path)
    _journal_lock(path).unlink(missing_ok=True)
    try:
        path.parent.rmdir()
    except OSError:
        pass


def _laser_words(machine) -> str:
    """What a stop message may say of the laser: off only where the machine confirmed it."""
    if machine.laser_off_confirmed():
        return "laser off"
    return "the machine did not confirm the laser off (check it)"


def _machine_failed(machine, journal: Journal, run_id: str, exc: Exception):
    machine.stop()
    journal.event(journal.last_layer(), None, "error", str(exc))
    raise PlannerError(f"run {run_id}: {exc}; stopped after layer {journal.last_layer()}, {_laser_words(machine)}, "
                       "journal intact", exit_code=4) from None


def resume_run(workspace: Workspace, cfg_default: Config, run: str | None, progress=lambda i: None,
               notify=lambda m: None, max_layers: int | None = None, config_source: str | None = None,
               given: dict | None = None) -> dict:
    """Continue run ``run`` (None: the latest) from its journal, on the inputs and with the settings
    it started with: ``cfg_default`` (loaded from ``config_source``) must be the run's config, and
    the options ``given`` again (CLI spelling -> value, see _conflicts) must agree with the journal."""
    from planner.config import config_from_dict

    held = contextlib.ExitStack()
    path = resolve_run(workspace, run, unstarted=True)
    _lock_run(held, path, f"planner run --resume {path.parent.name}")
    if journal_file.is_stub(path):
        held.close()
        rid = path.parent.name
        raise PlannerError(f"run {rid} was killed while it created its journal, so nothing was built: start it "
                           f"again with the same options (`planner run ... --id {rid}`)")
    try:
        journal = Journal(path)
    except BaseException:
        held.close()
        raise
    try:
        meta = journal.meta()
        if meta.get("finished"):
            raise PlannerError(f"run {meta['run']} is finished ({journal.last_layer()} layers); nothing to resume")
        cfg = config_from_dict(meta["config"], source=f"{path} (config of the run)")
        conflicts = _conflicts(meta, cfg, given or {})
        if conflicts:
            raise PlannerError(f"--resume {meta['run']}: {', '.join(g for g, _ in conflicts)} given, the run's journal "
                               f"has {', '.join(j for _, j in conflicts)}; a run resumes with its own settings: drop "
                               "them, or start a new run")
        with workspace.reading():  # the inputs checked are the inputs read
            layers_path = workspace.require("layers.csv", "planner slice PART.stl")
            _check_inputs(workspace, meta, cfg_default, config_source)
            table = LayerTable.from_csv(layers_path)
            loops = _loops(workspace, cfg)
            _check_sliced(layers_path, table, loops)
            ran_mpc, mpc = MpcOptions.from_meta(meta.get("mpc"))
            opts = RunOptions(mode=meta["mode"], seed=int(meta["seed"]), static_idt_s=float(meta["static_idt_s"]),
                              t_ref_k=meta["t_ref_k"], buffer_layers=meta.get("buffer_layers"), machine=meta["machine"],
                              run_id=meta["run"], faults=meta.get("faults"), max_layers=max_layers, mpc=ran_mpc,
                              mpc_options=mpc)
            ctx = _context(table, cfg, {p: float(v) for p, v in meta["t_ref_k"].items()}, loops, _buffer_layers(opts, cfg))
            policy = _policy(opts, cfg, workspace, table, ctx)
        machine = make_machine(opts, cfg, table, loops)
        last, mstate, cstate = journal.last_state()
        _check_bounds(machine, policy, ctx, last + 1)
        loss = _camera_loss(replace(opts, on_camera_loss=_resumed_loss(journal, meta, given or {}, last)), cfg, policy)
        loss.restore(cstate or {})
        pending = {p: None for p in ctx.parts}
        try:
            if last > 0:
                machine.restore(mstate, last)
                shift = machine.continue_clock(float(journal.layers()["t_end_s"][-1]))
                if shift > 0:
                    msg = (f"the machine's clock started again on resume: its times from layer {last + 1} on are "
                           f"journaled {shift:.6g} s later, so layer times, pauses and the build time stay on one clock")
                    journal.event(last, None, "warning", msg)
                    notify(f"warning: {msg}")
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
        journal.resumed(last, machine.now_s())
        reader = Reader(ctx, cfg.camera, (cstate or {}).get("camera_check"))
        return _drive(machine, policy, journal, ctx, reader, last + 1, pending, opts, progress, notify, loss,
                      _Checks(ctx, table, workspace, cfg, last + 1))
    finally:
        if "machine" in locals():
            machine.stop()
        journal.close()
        held.close()


def _check_bounds(machine, policy: Policy, ctx: RunContext, first: int) -> None:
    """Before the first layer: every power the run may ask from layer ``first`` on [W] within the
    bounds the machine's handshake gave (issue 18: a machine narrower than the plan stopped the
    run at layer 101, after 100 layers were built). A schedule asks its own powers; a controller
    any power in the process window."""
    caps = machine.capabilities()
    lo, hi = caps.power_min_w, caps.power_max_w
    tol = 1e-9
    schedule = policy.scheduled_power_w()
    if schedule is not None:
        for p in ctx.parts:
            power = np.asarray(schedule[p], dtype=float)[first - 1:]
            bad = np.flatnonzero((power < lo - tol) | (power > hi + tol))
            if bad.size:
                k = first + int(bad[0])
                raise PlannerError(f"machine {caps.name} takes powers {lo:g}..{hi:g} W; the {policy.name} schedule asks "
                                   f"{power[bad[0]]:g} W for {p} at layer {k} ({bad.size} layers outside), refused before layer {first}; "
                                   "plan inside the machine's bounds (process.power_min_w, process.power_max_w)")
        return
    if ctx.power_min_w < lo - tol or ctx.power_max_w > hi + tol:
        raise PlannerError(f"machine {caps.name} takes powers {lo:g}..{hi:g} W, narrower than the process window "
                           f"{ctx.power_min_w:g}..{ctx.power_max_w:g} W the controller may ask, refused before layer {first}; set "
                           "process.power_min_w and process.power_max_w inside the machine's bounds")


def _camera_loss(opts: RunOptions, cfg: Config, policy: Policy) -> CameraLoss:
    """What the run does when the camera is lost (planner.runtime.blind): the controller's modes
    fall back on the plan they were given (its power and dwell); the schedules are their own plan."""
    action = opts.on_camera_loss or cfg.controller.on_camera_loss
    plan = None
    if opts.mode in ("closed-loop", "heating-only") and action == "plan":
        plan = policy.plan()
        if plan is None:
            raise PlannerError("--on-camera-loss plan: there is no plan.csv to build on when the camera is lost; run "
                               "`planner optimize` first, or give --on-camera-loss stop")
    return CameraLoss(limit=cfg.controller.camera_loss_layers, action=action, plan=plan)


def _resumed_loss(journal: Journal, meta: dict, given: dict, last: int) -> str | None:
    """--on-camera-loss given with --resume: the operator's call on a camera lost in the stop that
    came before (journaled), not a setting the build's result depends on; else the run's own."""
    now = given.get("--on-camera-loss")
    then = meta.get("on_camera_loss")
    if now is None or now == then:
        return then
    journal.event(last, None, "info", f"--on-camera-loss {now} from here on (was {then})")
    journal.set_meta(on_camera_loss=now)
    return now


def _say_unreadable(journal: Journal, reader: Reader, first: int, notify) -> None:
    """One journal warning per stretch of this session's layers whose part the camera could not
    read at all (its region of interest too small: the totem's first 41 layers), with why; those
    layers ran without a measured ILT (issue 17 item 11). Camera faults warn as they happen."""
    for part in journal.meta()["parts"]:
        pl = journal.part_layers(part)
        layers = pl["layer"].astype(int)
        # Layer k's ILT is the frame after layer k - 1, read through that layer's region.
        region = {int(k): max(int(k) - 1, 1) for k in layers[(layers >= first) & ~np.isfinite(pl["ilt_k"].astype(float))]}
        ks = np.array([k for k, r in region.items() if part in reader.rois(r)[1]], dtype=int)
        if ks.size == 0:
            continue
        breaks = np.flatnonzero(np.diff(ks) != 1)
        starts, ends = np.r_[ks[0], ks[breaks + 1]], np.r_[ks[breaks], ks[-1]]
        for a, b in zip(starts.tolist(), ends.tolist()):
            why = reader.rois(region[a])[1][part]
            span = f"layer {a}" if a == b else f"layers {a}..{b}"
            msg = (f"camera: part {part} could not be read in {span} ({why}); no ILT was measured there, the "
                   "controller acted on the plan or the model")
            journal.event(b, None, "warning", msg)
            notify(f"warning: {msg}")


@dataclass
class _Checks:
    """What a session's end checks of the planning model's assumptions on this machine: its own
    times (recoat, laser time, power-change pause) against the config's, the model's forward
    prediction of the build against its camera, and how much warmer than the powder beside it
    each part read (the run loop warns as it goes where a part reads like powder)."""

    ctx: RunContext
    table: LayerTable
    workspace: Workspace
    cfg: Config
    first: int

    def __call__(self, journal: Journal, reader: Reader, finished: bool) -> tuple[dict, list[str], dict | None]:
        """(summary keys, warnings, the journal's ``checks`` meta or None). A finished run is checked
        over all its layers and its warnings journaled with the finish; a stopped session's times
        over its own layers, its warnings only shown."""
        from planner.runtime.timing import machine_timing, table_laser_s, timing_warnings

        ctx, summary, warnings = self.ctx, {}, []
        laser = table_laser_s(ctx.exposure_s, ctx.support_exposure_s or {}, max(ctx.n_layers.values()))
        timing = machine_timing(journal.layers(), laser, 1 if finished else self.first,
                                _power_changed(journal), journal.resumed_after())
        if timing is not None:
            warnings += timing_warnings(timing, ctx.recoat_s, ctx.controller_pause_s)
            summary["machine_timing"] = {"layers": timing.layers, "recoat_s": timing.recoat_s,
                                         "laser_time_ratio": timing.laser_ratio, "power_change_pause_s": timing.pause_s}
        above = reader.above_bed_k()
        if above:
            summary["camera_above_bed_k"] = above
        if not finished:
            return summary, warnings, None
        try:
            check = _model_check(journal, self.table, self.workspace, self.cfg, ctx.buffer_layers)
        except Exception as exc:  # noqa: BLE001 - a check that fails must not lose a finished build
            check = None
            warnings.append(f"the planning model's check of this build did not run ({getattr(exc, 'message', exc)})")
        if check is not None:
            summary["model_check"] = check
            warnings += _model_warnings(check)
        return summary, warnings, {"model_check": check, "machine_timing": summary.get("machine_timing")}


def _power_changed(journal: Journal) -> np.ndarray:
    """(n_layers,) bool per journaled plate layer: where the planning model counts a pause, some
    part's power differing from its layer before's (:func:`planner.thermal.stack.power_change_pauses`),
    whatever the machine reported."""
    from planner.thermal.stack import power_change_pauses

    layers = journal.layers()["layer"].astype(int)
    pl = journal.part_layers()
    parts = list(dict.fromkeys(pl["part"].tolist()))
    row = {int(k): i for i, k in enumerate(layers)}
    power = np.zeros((len(layers), len(parts)))
    active = np.zeros(power.shape, dtype=bool)
    for j, part in enumerate(parts):
        mine = pl["part"] == part
        idx = [row[int(k)] for k in pl["layer"][mine]]
        power[idx, j], active[idx, j] = pl["power_w"][mine].astype(float), True
    return power_change_pauses(power, 1.0, active) > 0


# The planning model's forward prediction of a finished build, after its buffer, farther than this
# from the camera (MAPE, kelvin) is worth a warning: the model was fitted on another machine, and
# its plans will miss the 1 % band here (issue 14's limit on the machine it was fitted on;
# docs/model-transfer.md has what it reaches there).
MODEL_CHECK_MAPE_PCT = 2.0


def _model_check(journal: Journal, table: LayerTable, workspace: Workspace, cfg: Config, after: int) -> dict | None:
    """The workspace's planning model (what `planner optimize` plans with) predicting this build
    from its first layer with the build's own power and dwell, scored after the buffer layers:
    {"model", "after_layer", "parts": {part: {layers, mape_pct, max_error_k, bias_k}}}; None
    for a lumped model or a build without readings after its buffer."""
    from planner.runtime.export import build_log
    from planner.thermal.modelfile import load_model
    from planner.thermal.stackfit import forward_errors

    model = load_model(workspace.root)
    if model.family != "stack" or model.stack is None:
        return None
    parts = forward_errors(build_log(journal), table, model.stack, model.constants, cfg.machine.controller_pause_s,
                           after)
    parts = {p: e for p, e in parts.items() if e["layers"] > 0}
    if not parts:
        return None
    return {"model": shown_path(model.source, workspace.root), "after_layer": after, "parts": parts}


def _model_warnings(check: dict) -> list[str]:
    out = []
    for part, e in check["parts"].items():
        if e["mape_pct"] > MODEL_CHECK_MAPE_PCT:
            out.append(f"the planning model ({check['model']}) predicts part {part}'s ILT in this build "
                       f"{e['mape_pct']:.1f} % off (MAPE over its {e['layers']} layers after layer {check['after_layer']}, "
                       f"max {e['max_error_k']:.0f} K, mean {e['bias_k']:+.0f} K; with the build's own power and dwell): "
                       "plans from it will miss T_ref on this machine; fit one on this machine's calibration build "
                       "(planner export, planner fit; docs/calibration.md)")
    return out


def _drive(machine, policy, journal: Journal, ctx: RunContext, reader: Reader, first: int, pending, opts: RunOptions,
           progress, notify, loss: CameraLoss | None = None, checks: _Checks | None = None) -> dict:
    stop_after = None if opts.max_layers is None else opts.max_layers
    with GracefulStop() as stop:
        def should_stop():
            return stop() or (stop_after is not None and journal.last_layer() >= stop_after)

        try:
            run_layers(machine, policy, journal, ctx, reader, first, pending, progress, should_stop, interrupt=stop,
                       loss=loss)
            finished = True
        except CameraLost as exc:
            machine.stop()
            rid = journal.meta()["run"]
            journal.set_meta(finished=False, metrics=run_metrics(journal))
            raise PlannerError(f"run {rid}: {exc.message}: stopped after layer {journal.last_layer()}, "
                               f"{_laser_words(machine)}, journal intact; resume with `planner run --resume {rid}` once the camera reads (or "
                               "with --on-camera-loss plan to build on the plan)", exit_code=4) from None
        except StopRequested as exc:
            finished = False
            redo = (f" (layer {exc.redo_layer} was stopped in its {exc.during}: resuming builds it again)"
                    if exc.redo_layer else "")
            machine.stop()
            safely = "safely " if machine.laser_off_confirmed() else ""
            notify(f"stopped {safely}after layer {journal.last_layer()}, {_laser_words(machine)}{redo}; resume with "
                   f"`planner run --resume {journal.meta()['run']}`")
        except MachineError as exc:
            machine.stop()
            journal.event(journal.last_layer(), None, "error", str(exc))
            raise PlannerError(f"run {journal.meta()['run']}: {exc}; stopped after layer {journal.last_layer()}, "
                               f"{_laser_words(machine)}, journal intact", exit_code=4) from None
        finally:
            machine.stop()
    _say_unreadable(journal, reader, first, notify)
    metrics = run_metrics(journal)
    for part, pm in metrics["parts"].items():
        if pm.get("max_ilt_k") is None and journal.last_layer() > 0:
            # Nothing was measured: the run's numbers are the feed-forward's, not a control result.
            msg = (f"the camera read no ILT of part {part} in any layer (its region of interest gave no "
                   "usable pixels): the controller had nothing to act on")
            journal.event(journal.last_layer(), None, "warning", msg)
            notify(f"warning: {msg}")
    found, said, checked = checks(journal, reader, finished) if checks is not None else ({}, [], None)
    for msg in said:
        notify(f"warning: {msg}")
    journal.finish(said if finished else [], finished=finished, metrics=metrics,
                   **({"checks": checked} if checked is not None else {}))
    meta = journal.meta()
    law = mpc_law_layers(journal) if (meta.get("mpc") or {}).get("mpc") else {}
    for part, (n, heating) in law.items():
        if n:
            notify(f"note: MPC: the feedback law heated {n} of the {heating} heating layers of part {part}: the "
                   f"model's one-step error was above --mpc-max-offset {meta['mpc'].get('mpc_max_offset_k')} K there")
    extra = {"mpc_law_layers": {p: n for p, (n, _) in law.items()}} if law else {}
    if not finished and stop.signum is not None:
        extra["stopped_by"] = signal.Signals(stop.signum).name
    return {"run": meta["run"], "journal": str(journal.path), "mode": meta["mode"], "finished": finished,
            "last_layer": journal.last_layer(), **metrics, **extra, **found}

