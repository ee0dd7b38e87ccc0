"""The optimize stage at its edge: layer table + model in, ``plan.csv`` + ``plan.json`` out."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from planner.artefacts.layers import LayerTable
from planner.artefacts.plan import COLUMNS, Plan
from planner.config import Config
from planner.config.optimize import Optimize
from planner.errors import PlannerError
from planner.ocp.plate import WINDOW_TOL_W, Plate, arrange, other_laser_s
from planner.ocp.problem import Bounds, PlateData, Solution, Weights, cached_problem
from planner.ocp.rule import switched_rule
from planner.thermal.affine import next_ilt
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import effective_g
from planner.thermal.modelfile import ModelFile
from planner.thermal.stack import power_change_pauses
from planner.tracking import relative_error, within_band
from planner.workspace import Workspace, read_sidecar, shown_path, sidecar, write_artefact

PLAN_CSV = "plan.csv"


@dataclass(frozen=True)
class OptimizeOptions:
    t_ref_k: dict[str, float]  # per part; key "" is the default for parts not named
    buffer_layers: int
    max_idt_s: float
    weights: Weights
    idt_only: bool = False
    power_only: bool = False
    order: tuple[str, ...] | None = None
    time_limit_s: float | None = None
    max_iter: int = Optimize.max_iter  # the [optimize] section's default: IPOPT's iteration limit
    compare_sequential: bool = True
    warm_start: bool = True

    def validate(self) -> None:
        """One line naming the flag and the value for the first option that cannot be planned."""
        from planner.config import MAX_IDT_LIMIT_S

        if self.idt_only and self.power_only:
            raise PlannerError("--idt-only and --power-only exclude each other")
        if not 0 <= self.max_idt_s <= MAX_IDT_LIMIT_S:
            raise PlannerError(f"--max-idt {self.max_idt_s}: must be >= 0 seconds and at most {MAX_IDT_LIMIT_S:g} "
                               "(as machine.max_idt_s)")
        if self.buffer_layers < 0:
            raise PlannerError(f"--buffer-layers {self.buffer_layers}: must be >= 0")
        if self.time_limit_s is not None and not self.time_limit_s > 0:
            raise PlannerError(f"--time-limit {self.time_limit_s}: must be > 0 seconds")


def plate_data(plate: Plate, model: ModelFile, cfg: Config, opts: OptimizeOptions) -> PlateData:
    g = effective_g(model.model, np.where(plate.active, plate.area_m2, 1e-6))
    t_ref = np.array([opts.t_ref_k.get(p, opts.t_ref_k.get("")) for p in plate.parts], dtype=float)
    return PlateData(
        area_m2=plate.area_m2, exposure_s=plate.exposure_s, other_laser_s=other_laser_s(plate), g_w_per_k=g,
        active=plate.active, t_ref_k=t_ref, ilt0_k=np.full(len(plate.parts), model.constants.initial_temperature_k),
        buffer_layers=opts.buffer_layers,
    )


def bounds_of(cfg: Config, opts: OptimizeOptions) -> Bounds:
    p = cfg.process
    return Bounds(p.power_min_w, p.power_max_w, p.power_nominal_w, opts.max_idt_s, opts.idt_only, opts.power_only)


def resimulate(data: PlateData, mat: ThermalConstants, power_w: np.ndarray, idt_s: np.ndarray):
    """ILT before each layer and the pre-dwell temperature, (P, N), by the model in numpy."""
    c = data.coefficients(mat)
    n_p, n_l = data.shape
    ilt = np.empty((n_p, n_l))
    pre = np.empty((n_p, n_l))
    t = np.asarray(data.ilt0_k, float).copy()
    for k in range(n_l):
        ck = tuple(v[:, k] for v in c.arrays())
        ilt[:, k] = t
        pre[:, k] = ck[0] * t + ck[1] + ck[2] * power_w[:, k]
        t = next_ilt(ck, t, power_w[:, k], idt_s[k])
    return ilt, pre


def _solve(plate: Plate, data: PlateData, model: ModelFile, cfg: Config, opts: OptimizeOptions, x0=None) -> Solution:
    p = cfg.process
    problem = cached_problem(len(plate.parts), plate.shape[1], model.constants, p.power_min_w, p.power_max_w,
                             opts.max_iter)
    sol = problem.solve(data, bounds_of(cfg, opts), opts.weights, x0=x0, time_limit_s=opts.time_limit_s)
    if not sol.success and sol.status != "Solved_To_Acceptable_Level":
        raise PlannerError(
            f"optimize: IPOPT did not solve the plan ({sol.status} after {sol.iterations} iterations); "
            f"no plan written ({_retry_hint(x0 is not None)})",
            exit_code=3,
        )
    return sol


def _metrics(plate: Plate, data: PlateData, cfg: Config, power: np.ndarray, idt: np.ndarray, ilt: np.ndarray) -> dict:
    p = cfg.process
    act = plate.active
    tracked = act.copy()
    tracked[:, : data.buffer_layers] = False
    tref = data.t_ref_k[:, None]
    rel = relative_error(ilt, tref)
    scan = np.where(act, plate.exposure_s, 0.0) + plate.support_exposure_s
    any_active = act.any(axis=0)
    pause = power_change_pauses(power.T, cfg.machine.controller_pause_s, act.T)  # the machine's, on a change of power
    layer_time = np.where(any_active, scan.sum(axis=0) + cfg.machine.recoat_s + idt + pause, 0.0)
    energy = np.where(act, power * plate.exposure_s, 0.0) + plate.support_energy_j
    # A cold layer is out of the window's reach when the layer before was already at P_high,
    # or was a buffer layer (its power is not the plan's to choose).
    prev_at_high = np.zeros_like(act)
    prev_at_high[:, 1:] = power[:, :-1] >= p.power_max_w - WINDOW_TOL_W
    prev_at_high[:, : data.buffer_layers + 1] = True
    outside = tracked & ~within_band(ilt, tref)
    cold_limited = outside & (ilt < tref) & prev_at_high
    # Dwell is the costly actuator: where the power is free (after the buffer) a plan should
    # dwell only at P_low. On a plate the dwell is shared; one part at P_low justifies it.
    free = act.copy()
    free[:, : data.buffer_layers] = False
    at_low = power <= p.power_min_w + 1.0
    dwell = idt > 1e-3
    dwell_at_high_power = dwell[None, :] & free & ~at_low
    plate_dwell_ok = ~(dwell & free.any(axis=0) & ~(at_low & free).any(axis=0))
    per_part = []
    for i, name in enumerate(plate.parts):
        m = tracked[i]
        per_part.append({
            "part": name, "t_ref_k": float(data.t_ref_k[i]),
            "layers": int(plate.n_layers[i]),
            "max_tracking_error_pct": float(100 * rel[i, m].max()) if m.any() else 0.0,
            "mean_tracking_error_pct": float(100 * rel[i, m].mean()) if m.any() else 0.0,
            "layers_within_1pct": int((m & within_band(ilt[i], tref[i])).sum()),
            "layers_tracked": int(m.sum()),
            "layers_outside_cold_at_p_high": int(cold_limited[i].sum()),
            "layers_outside_other": int((outside[i] & ~cold_limited[i]).sum()),
            "energy_kj": float(energy[i].sum() / 1000),
            "layers_dwell_above_p_low": int(dwell_at_high_power[i].sum()),
        })
    return {
        "build_time_h": float(layer_time.sum() / 3600),
        "total_idt_min": float(idt.sum() / 60),
        "power_change_pause_min": float(pause.sum() / 60),
        "energy_kj": float(energy.sum() / 1000),
        "max_tracking_error_pct": max(pp["max_tracking_error_pct"] for pp in per_part),
        "mean_tracking_error_pct": float(100 * rel[tracked].mean()) if tracked.any() else 0.0,
        "layers_outside_1pct_window_limited": int(cold_limited.sum()),
        "layers_outside_1pct_other": int((outside & ~cold_limited).sum()),
        "layers_dwell_without_p_low": int((~plate_dwell_ok).sum()),
        "parts": per_part,
        "_layer_time": layer_time,
        "_energy": energy,
    }


def _kept(res: dict) -> str:
    """", kept the Nth" where the outer solves did not settle on their last plan."""
    return "" if res["kept"] == res["outer"] else f", kept solve {res['kept']}"


def _retry_hint(warm: bool) -> str:
    """The flags that may get a failed solve past its failure; --cold first when it started from the
    workspace's previous plan (a plan for another T_ref can be a start IPOPT does not leave)."""
    rest = "--time-limit, other --weights or --max-idt"
    return f"it started from the previous plan.csv: try --cold, or {rest}" if warm else f"try {rest}"


def _previous_plan(workspace: Workspace, plate: Plate, cfg: Config):
    """The power (P, N) [W], dwell (N,) [s] and predicted ILT (P, N) [K] of the workspace's
    plan.csv, if it is a plan of this plate's parts and layers; else None."""
    path = workspace.path(PLAN_CSV)
    if not path.exists():
        return None
    try:
        old = Plan.from_csv(path)
    except PlannerError:
        return None
    n_p, n_l = plate.shape
    power = np.full((n_p, n_l), cfg.process.power_nominal_w)
    ilt = np.full((n_p, n_l), np.nan)
    idt = np.zeros(n_l)
    for i, name in enumerate(plate.parts):
        mine = old.of_part(name) if name in set(old.part) else None
        if mine is None or len(mine) != plate.n_layers[i]:
            return None
        power[i, mine.layer - 1] = mine.power_w
        ilt[i, mine.layer - 1] = mine.ilt_pred_k
        idt[mine.layer - 1] = mine.idt_s
    return power, idt, ilt


def _warm_start(workspace: Workspace, plate: Plate, data: PlateData, cfg: Config) -> np.ndarray | None:
    from planner.ocp.problem import IDT_SCALE_S, T_SCALE_K

    previous = _previous_plan(workspace, plate, cfg)
    if previous is None:
        return None
    power, idt, ilt = previous
    if np.isnan(ilt[plate.active]).any():
        return None
    span = cfg.process.power_max_w - cfg.process.power_min_w
    u = (power - cfg.process.power_min_w) / span
    ilt = np.where(np.isnan(ilt), cfg.material.initial_temperature_k, ilt)
    return np.concatenate([u.ravel(), idt / IDT_SCALE_S, (ilt[:, 1:] / T_SCALE_K).ravel()])


def run_optimize(workspace: Workspace, cfg: Config, config_source: str, model: ModelFile, opts: OptimizeOptions,
                 notify=lambda msg: None) -> dict:
    """Plan the plate in the workspace's layer table; write plan.csv + plan.json; return the summary.
    A Ctrl-C (or SIGTERM) during it, even one IPOPT turned into a failed solve, is one line, exit
    130, and nothing written."""
    from planner.interrupts import Watch

    opts.validate()
    with Watch("optimize", kept="no plan written; plan.csv as it was") as watch:
        return _optimize(workspace, cfg, config_source, model, opts, notify, watch)


def _optimize(workspace: Workspace, cfg: Config, config_source: str, model: ModelFile, opts: OptimizeOptions,
              notify, watch) -> dict:
    """run_optimize's work; ``watch`` is asked before anything is written."""
    import time

    t_start = time.perf_counter()
    layers_path = workspace.require("layers.csv", "planner slice PART.stl")
    table = LayerTable.from_csv(layers_path)
    layers_meta = read_sidecar(layers_path)
    if model.provisional:
        notify(f"model: {model.source} is provisional ({model.data.get('how_made', '')[:60]}...)")
    diffs = model.constants.differences(ThermalConstants.from_config(cfg))
    if diffs:
        notify(f"model: {model.source} was made with other constants than the config: {'; '.join(diffs)}; using the model's")
    plate, data = checked_plate(table, model, cfg, opts)
    from planner.thermal.stack import parts_on_uncalibrated_supports, uncalibrated_supports_warning

    on_supports = parts_on_uncalibrated_supports(model.planning, table)
    if on_supports:
        notify(f"model: {model.source}: {uncalibrated_supports_warning(on_supports)}")
    sol, ilt, pre, rule_ilt, rule_power, rule_idt, x0 = solve_plate(workspace, table, plate, data, model, cfg, opts)
    m = _metrics(plate, data, cfg, sol.power_w, sol.idt_s, ilt)
    rule_m = _metrics(plate, data, cfg, rule_power, rule_idt, rule_ilt)
    verdict = plan_verdict(plate, data, ilt)

    summary = {
        "plan_csv": str(workspace.path(PLAN_CSV)),
        **verdict,
        "parts": m["parts"],
        "build_time_h": m["build_time_h"],
        "total_idt_min": m["total_idt_min"],
        "power_change_pause_min": m["power_change_pause_min"],
        "energy_kj": m["energy_kj"],
        "max_tracking_error_pct": m["max_tracking_error_pct"],
        "mean_tracking_error_pct": m["mean_tracking_error_pct"],
        "layers_outside_1pct_window_limited": m["layers_outside_1pct_window_limited"],
        "layers_outside_1pct_other": m["layers_outside_1pct_other"],
        "layers_dwell_without_p_low": m["layers_dwell_without_p_low"],
        "buffer_layers": opts.buffer_layers,
        "supports_uncalibrated": on_supports,
        "solver": {
            "status": sol.status, "success": sol.success, "iterations": sol.iterations,
            "solve_s": sol.solve_s, "build_s": sol.build_s, "objective": sol.objective,
            "warm_start": x0 is not None, "variables": int(len(sol.x)),
            "method": sol.solver,
        },
        "switched_rule": {
            "total_idt_min": rule_m["total_idt_min"], "build_time_h": rule_m["build_time_h"],
            "energy_kj": rule_m["energy_kj"], "max_tracking_error_pct": rule_m["max_tracking_error_pct"],
        },
        "model": {"source": model.source, "provisional": model.provisional, "family": model.family,
                  **model.planning.to_json_dict()},
    }
    if len(plate.parts) > 1 and opts.compare_sequential:
        summary["sequential"] = _sequential(table, plate, model, cfg, opts, summary)

    rows = _plan_rows(plate, data, sol, ilt, pre, m, cfg)
    meta = sidecar(
        "plan", Plan.units(),
        columns={name: meaning for name, (_, meaning) in COLUMNS.items()},
        inputs={"layers_csv": layers_path.name, "layers_sha256": layers_meta.get("table_sha256"),
                "model": shown_path(model.source, workspace.root)},
        config_source=config_source, config=cfg.to_dict(),
        options={"t_ref_k": opts.t_ref_k, "buffer_layers": opts.buffer_layers, "max_idt_s": opts.max_idt_s,
                 "weights": opts.weights.__dict__, "idt_only": opts.idt_only, "power_only": opts.power_only,
                 "order": plate.parts},
        summary={**summary, "plan_csv": PLAN_CSV,
                 "model": {**summary["model"], "source": shown_path(model.source, workspace.root)}},
    )
    summary["total_s"] = time.perf_counter() - t_start
    meta["summary"]["total_s"] = summary["total_s"]
    watch.check(watch.kept)
    write_artefact(workspace.path(PLAN_CSV), rows.to_csv_text(), meta)
    watch.check("plan.csv and plan.json written whole before it")
    return summary


def checked_plate(table: LayerTable, model: ModelFile, cfg: Config, opts: OptimizeOptions) -> tuple[Plate, PlateData]:
    """The plate of ``table`` in the options' order and its NLP data, after the options are
    checked against it (a T_ref for every part, layers left after the buffer)."""
    plate = arrange(table, opts.order)
    for name in plate.parts:
        if name not in opts.t_ref_k and "" not in opts.t_ref_k:
            raise PlannerError(f"--t-ref: no reference temperature for part {name!r}")
    if opts.buffer_layers >= plate.shape[1] - 1:
        raise PlannerError(
            f"--buffer-layers {opts.buffer_layers}: the plate has only {plate.shape[1]} layers; nothing left to plan"
        )
    unknown = sorted(p for p in opts.t_ref_k if p and p not in plate.parts)
    if unknown:
        raise PlannerError(f"--t-ref {unknown[0]}=...: no part {unknown[0]!r} in layers.csv "
                           f"(parts: {', '.join(plate.parts)})")
    from planner.units import check_t_ref_above_plate

    check_t_ref_above_plate(opts.t_ref_k, model.constants.plate_temperature_k,
                            f"material.plate_temperature_k of the model, {model.source}")
    return plate, plate_data(plate, model, cfg, opts)


def solve_plate(workspace: Workspace | None, table: LayerTable, plate: Plate, data: PlateData, model: ModelFile,
                cfg: Config, opts: OptimizeOptions):
    """The plan of the plate by the model's NLP, and the switched rule's on the same model:
    (solution, plan's ILT (P, N) [K], pre-dwell ILT (P, N) [K], rule's ILT, power (P, N) [W] and
    dwell (N,) [s], the warm start used or None). ``workspace`` None: no warm start."""
    if model.family == "stack":
        return _solve_stack(workspace, table, plate, data, model, cfg, opts)
    x0 = _warm_start(workspace, plate, data, cfg) if opts.warm_start and workspace is not None else None
    sol = _solve(plate, data, model, cfg, opts, x0)
    ilt, pre = resimulate(data, model.constants, sol.power_w, sol.idt_s)
    drift = float(np.max(np.abs(ilt - sol.ilt_k)[plate.active])) if plate.active.any() else 0.0
    if drift > 0.05:
        raise PlannerError(f"optimize: the solution violates the model by {drift:.3g} K; no plan written", exit_code=3)
    rule = switched_rule(data.coefficients(model.constants), plate.active, data.ilt0_k, data.t_ref_k,
                         opts.buffer_layers, cfg.process.power_min_w, cfg.process.power_max_w,
                         cfg.process.power_nominal_w, opts.max_idt_s, opts.idt_only, opts.power_only)
    return sol, ilt, pre, rule.ilt_k, rule.power_w, rule.idt_s, x0


def plan_table(table: LayerTable, model: ModelFile, cfg: Config, opts: OptimizeOptions) -> dict:
    """The optimize stage's plan of a layer table in memory (no workspace, no warm start): its
    metrics (as plan.json's summary: build_time_h, total_idt_min, energy_kj, per part ...) and
    verdict (plan_status, layers_outside_1pct), without the per-layer arrays."""
    plate, data = checked_plate(table, model, cfg, opts)
    sol, ilt, *_ = solve_plate(None, table, plate, data, model, cfg, replace(opts, warm_start=False))
    m = _metrics(plate, data, cfg, sol.power_w, sol.idt_s, ilt)
    verdict = plan_verdict(plate, data, ilt)
    out = {k: v for k, v in m.items() if not k.startswith("_")}
    out.update(plan_status=verdict["plan_status"], layers_outside_1pct=verdict["layers_outside_1pct"],
               solver_status=sol.status, iterations=sol.iterations, parts_order=list(plate.parts))
    return out


def rule_table(table: LayerTable, model: ModelFile, cfg: Config, opts: OptimizeOptions) -> dict:
    """Algorithm 1's switched rule run on the planning model for the plate in the options' order
    (no NLP; with ``idt_only`` the cooling mode at nominal power, as the plan starts from):
    ``build_time_h`` [h] and ``total_idt_min`` [min] as :func:`plan_table` gives them for a plan. A few hundredths of a second for a plate of 1000 layers, so many scan orders can
    be compared on it."""
    plate, data = checked_plate(table, model, cfg, opts)
    if model.family == "stack":
        from planner.ocp.stackproblem import rule_start

        ref, power = rule_start(stack_plate(table, plate, data, model, cfg), bounds_of(cfg, opts))
        idt, ilt = ref.idt_s, np.where(plate.active, ref.ilt_k.T, data.ilt0_k[0])
    else:
        rule = switched_rule(data.coefficients(model.constants), plate.active, data.ilt0_k, data.t_ref_k,
                             opts.buffer_layers, cfg.process.power_min_w, cfg.process.power_max_w,
                             cfg.process.power_nominal_w, opts.max_idt_s, opts.idt_only, opts.power_only)
        power, idt, ilt = rule.power_w, rule.idt_s, rule.ilt_k
    m = _metrics(plate, data, cfg, power, idt, ilt)
    return {"build_time_h": m["build_time_h"], "total_idt_min": m["total_idt_min"]}


def options_from_config(cfg: Config, t_ref_k: dict[str, float] | None = None, **changes) -> OptimizeOptions:
    """The options `planner optimize` runs with when given no flag (``t_ref_k`` and ``changes``
    replace fields)."""
    o = cfg.optimize
    weights = Weights(track=o.weight_track, idt=o.weight_idt_per_s, energy=o.weight_energy_per_kj,
                      dpower=o.weight_dpower)
    opts = OptimizeOptions(t_ref_k=t_ref_k or {"": o.t_ref_k}, buffer_layers=o.buffer_layers,
                           max_idt_s=cfg.machine.max_idt_s, weights=weights, time_limit_s=o.time_limit_s,
                           max_iter=o.max_iter)
    return replace(opts, **changes)


def plan_verdict(plate: Plate, data: PlateData, ilt: np.ndarray, shown: int = 20) -> dict:
    """Whether the plan holds T_ref by its own model's prediction: ``plan_status`` "holds" when
    every tracked layer (after the buffer) is predicted within 1 % of its T_ref, else "misses";
    ``layers_outside_1pct`` the count, ``outside_layers`` the first ``shown`` of them (part,
    layer, predicted ILT [K], T_ref [K])."""
    tracked = plate.active.copy()
    tracked[:, : data.buffer_layers] = False
    tref = data.t_ref_k[:, None]
    outside = tracked & ~within_band(ilt, tref)
    rows = [{"part": plate.parts[i], "layer": int(k + 1), "ilt_pred_k": float(ilt[i, k]), "t_ref_k": float(tref[i, 0])}
            for i, k in zip(*np.nonzero(outside))]
    return {"plan_status": "holds" if not rows else "misses", "layers_outside_1pct": len(rows),
            "outside_layers": rows[:shown]}


def stack_plate(table: LayerTable, plate: Plate, data: PlateData, model: ModelFile, cfg: Config):
    """The plate for the stack NLP (planner.ocp.stackproblem), parts in plate order."""
    from planner.ocp.stackproblem import StackPlate

    systems = model.stack.systems(table, model.constants, plate.parts)
    return StackPlate(systems, plate.exposure_s, data.other_laser_s, plate.active, data.t_ref_k, data.buffer_layers,
                      model.constants.recoat_s, cfg.machine.controller_pause_s)


def _solve_stack(workspace: Workspace, table: LayerTable, plate: Plate, data: PlateData, model: ModelFile, cfg: Config,
                 opts: OptimizeOptions):
    """Plan with the stack model; the plan's and the switched rule's trajectories are the exact
    model's (simulate_plate), not the NLP's."""
    from planner.ocp.problem import Solution
    from planner.ocp.stackproblem import plan_stack

    sp = stack_plate(table, plate, data, model, cfg)
    bounds = bounds_of(cfg, opts)
    start = _previous_plan(workspace, plate, cfg) if opts.warm_start and workspace is not None else None
    res = plan_stack(sp, bounds, opts.weights, opts.time_limit_s, start_power_w=None if start is None else start[0],
                     start_idt_s=None if start is None else start[1], max_iter=opts.max_iter)
    if not res["success"] and res["status"] != "Solved_To_Acceptable_Level":
        raise PlannerError(
            f"optimize: IPOPT did not solve the plan ({res['status']} after {res['iterations']} iterations); "
            f"no plan written ({_retry_hint(start is not None)})",
            exit_code=3,
        )
    traj = res["traj"]
    ilt, pre = traj.ilt_k.T.copy(), traj.pre_idt_k.T.copy()
    ilt[~plate.active] = data.ilt0_k[0]
    pre[~plate.active] = data.ilt0_k[0]
    sol = Solution(res["power_w"], res["idt_s"], ilt, res["objective"], res["status"], res["success"], res["iterations"],
                   res["solve_s"], res["build_s"], res["w"], res["lam_x"], res["lam_g"],
                   solver=f"ipopt (stack model, {res['outer']} solve(s){_kept(res)}, NLP vs model {res['drift_k']:.2f} K)")
    # The paper's rule on the same model: nominal power, the cooling mode's dwell.
    power = np.full(plate.shape, cfg.process.power_nominal_w)
    rule = sp.simulate(
        power, t_ref=not opts.power_only, max_idt_s=opts.max_idt_s, idt_s=np.zeros(plate.shape[1]) if opts.power_only else None)
    rule_idt = rule.idt_s.copy()
    rule_ilt = np.where(plate.active, rule.ilt_k.T, data.ilt0_k[0])
    return sol, ilt, pre, rule_ilt, power, rule_idt, start


def _plan_rows(plate: Plate, data: PlateData, sol: Solution, ilt, pre, m, cfg) -> Plan:
    parts, layers, cols = [], [], {k: [] for k in ("power_w", "idt_s", "ilt_pred_k", "exposure_s", "layer_time_s",
                                                     "energy_j", "pre_idt_pred_k")}
    for i, name in enumerate(plate.parts):
        n = int(plate.n_layers[i])
        k = np.arange(n)
        parts += [name] * n
        layers.append(k + 1)
        cols["power_w"].append(sol.power_w[i, k])
        cols["idt_s"].append(sol.idt_s[k])
        cols["ilt_pred_k"].append(ilt[i, k])
        cols["exposure_s"].append(plate.exposure_s[i, k])
        cols["layer_time_s"].append(m["_layer_time"][k])
        cols["energy_j"].append(m["_energy"][i, k])
        cols["pre_idt_pred_k"].append(pre[i, k])
    return Plan(part=np.array(parts, dtype=object), layer=np.concatenate(layers),
                **{k: np.concatenate(v) for k, v in cols.items()})


def _sequential(table: LayerTable, plate: Plate, model: ModelFile, cfg: Config, opts: OptimizeOptions,
                summary: dict) -> dict:
    """Each part planned alone (the plate built one part after another), for comparison."""
    total_h, idt_min = 0.0, []
    planned = {}  # parts with the same layers and T_ref have the same plan alone: planned once
    for name in plate.parts:
        own = table.of_part(name)
        key = (opts.t_ref_k.get(name, opts.t_ref_k.get("")),
               *(getattr(own, f.name).tobytes() for f in fields(own) if f.name != "part"))
        if key not in planned:
            alone = arrange(own)
            data = plate_data(alone, model, cfg, opts)
            if model.family == "stack":
                sol, ilt, *_ = _solve_stack(None, own, alone, data, model, cfg, replace(opts, order=None, warm_start=False))
            else:
                sol = _solve(alone, data, model, cfg, replace(opts, order=None))
                ilt, _ = resimulate(data, model.constants, sol.power_w, sol.idt_s)
            planned[key] = _metrics(alone, data, cfg, sol.power_w, sol.idt_s, ilt)
        m = planned[key]
        total_h += m["build_time_h"]
        idt_min.append(m["total_idt_min"])
    return {
        "build_time_h": total_h,
        "idt_min_per_part": dict(zip(plate.parts, idt_min)),
        "plate_build_time_h": summary["build_time_h"],
        "plate_shorter": summary["build_time_h"] < total_h,
        "plate_idt_min_per_part": summary["total_idt_min"] / len(plate.parts),
        "sequential_mean_idt_min_per_part": float(np.mean(idt_min)),
    }
