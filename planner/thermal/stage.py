"""The thermal stage at its edge: `planner fit` (log -> model.json) and `planner predict`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from planner.artefacts.layers import LayerTable
from planner.artefacts.modeljson import MODEL_JSON
from planner.config import Config
from planner.errors import PlannerError
from planner.thermal.modelfile import ModelFile
from planner.workspace import (Workspace, read_sidecar, sha256_file, shown_path, sidecar, write_artefact,
                               write_text_atomic)

PREDICTION_CSV = "prediction.csv"


FAMILY_CHOICES = ("stack", "constant", "area", "linear", "best")


def run_fit(log_path: Path | list[Path], workspace: Workspace, cfg: Config, config_source: str, layers: tuple[int, int],
            residual: str = "ilt", select: str = "best", parts: list[str] | None = None,
            table_path: Path | list[Path] | None = None, family: str = "stack") -> dict:
    """Fit the thermal models to one or more build logs; write WORK/model.json; return the --json summary.

    The lumped element's three G(A) fits use the first log (layer pairs FIRST..LAST, ``select``
    names the one the runtime's heating MPC uses); the layer-stack model is fitted on every
    log, from each part's first layer. ``family`` names the model predict and optimize plan
    with ("best": the closest forward prediction of the layers after FIRST). One layer table
    per log (``table_path``; the rest, and by default all, use WORK/layers.csv).
    """
    from planner.thermal import stack as st
    from planner.thermal.fit import fit_log
    from planner.thermal.constants import ThermalConstants
    from planner.thermal.stackfit import fit_stack, part_runs

    if family not in FAMILY_CHOICES:
        raise PlannerError(f"--family {family!r}: expected one of {', '.join(FAMILY_CHOICES)}")
    log_paths = [Path(p) for p in (log_path if isinstance(log_path, (list, tuple)) else [log_path])]
    given = [Path(p) for p in (table_path if isinstance(table_path, (list, tuple)) else ([table_path] if table_path else []))]
    if len(given) > len(log_paths):
        raise PlannerError(f"--table given {len(given)} times for {len(log_paths)} log(s): one table per log at most")
    logs, tables = _logs_and_tables(log_paths, given, workspace, cfg)
    mat = ThermalConstants.from_config(cfg)
    result = fit_log(logs[0], tables[0][1], mat, layers, residual=residual, parts=parts, select=select)
    body = result.to_json_dict()
    runs = [r for log, (_, table) in zip(logs, tables)
            for r in part_runs(log, table, mat, parts, cfg.machine.controller_pause_s)]
    stack_fit = fit_stack(runs, mat, st.StackModel.for_logs(cfg, [r.stack for r in runs]), layers=None,
                          report_layers=(layers[0] + 1, layers[1]))
    stack_body = stack_fit.to_json_dict()
    stack_body["at_bound"] = stack_fit.at_bound
    chosen = _choose_family(family, body, stack_body)
    if chosen == "stack" and stack_fit.at_bound:
        _refuse_at_bound(log_paths[0], stack_fit)
    out = {
        "artefact": "thermal model",
        **sidecar("thermal model", {"gamma": "W/K", "alpha": "W m^2/K", "beta": "W/K", "kappa": "W/(m^2 K)", "area": "m^2",
                                           "mape_pct": "%", **st.PARAM_UNITS},
                  source_log=str(log_paths[0]), source_log_sha256=sha256_file(log_paths[0]),
                  source_logs=[{"log": str(p), "sha256": sha256_file(p), "layer_table": str(tp)}
                               for p, (tp, _) in zip(log_paths, tables)],
                  layer_table=str(tables[0][0]), config_source=config_source),
        "provisional": False,
        "family": chosen,
        **body,
        "stack": stack_body,
    }
    write_text_atomic(workspace.ensure().path(MODEL_JSON), json.dumps(out, indent=2) + "\n")
    return {
        "model_json": str(workspace.path(MODEL_JSON)),
        "family": chosen,
        "stack": stack_body,
        **{k: body[k] for k in ("constant", "area", "linear", "selected", "fit_layers", "no_solution_layers")},
    }


def _logs_and_tables(log_paths: list[Path], given: list[Path], workspace: Workspace, cfg: Config):
    """The build logs, and per log (layer table's path, LayerTable): the ``given`` ones in order,
    WORK/layers.csv for the rest; a log part that its table does not hold is refused."""
    from planner.artefacts.buildlog import BuildLog

    default_table = None
    tables, logs = [], []
    for i, lp in enumerate(log_paths):
        if i < len(given):
            tp = given[i]
        else:
            default_table = default_table or workspace.require("layers.csv", "planner slice PART.stl")
            tp = default_table
        log = BuildLog.from_csv(lp, ambient_k=cfg.material.ambient_temperature_k)
        table = LayerTable.from_csv(tp)
        missing = [p for p in log.parts if p not in table.parts]
        if missing:
            raise PlannerError(
                f"{lp}: part(s) {', '.join(missing)} are not in {tp} (parts: {', '.join(table.parts)}); "
                "slice the build's parts first (or give its layer table with --table)"
            )
        tables.append((tp, table))
        logs.append(log)
    return logs, tables


def _refuse_at_bound(log_path: Path, stack_fit) -> None:
    """The stack fit ended at the edge of a parameter's physical range: no model.json, and the likely cause."""
    from planner.thermal import stack as st

    name = stack_fit.at_bound[0]
    lo, hi = st.PARAM_RANGES[name]
    raise PlannerError(
        f"{log_path}: the stack model's {name} = {getattr(stack_fit.model.params, name):.4g} "
        f"{st.PARAM_UNITS[name]} ended at the edge of its physical range [{lo:g}, {hi:g}]: no physical part "
        "behaves like this log. Check its units (power_w in W, not kW; temperatures in K; idt_s and exposure_s "
        "in s) and that the layer table is the build's; no model.json written (--family constant|area|linear "
        "plans with the lumped element instead)"
    )


def _choose_family(family: str, lumped: dict, stack: dict) -> str:
    """``family``, or for "best" the family whose forward prediction of the layers after the
    fit range's start is closest (the lumped fits' mape_pct; the stack model's over the same
    layers of the first log)."""
    if family != "best":
        return family
    scores = {k: lumped[k].get("mape_pct") for k in ("constant", "area", "linear") if lumped[k].get("converged")}
    first = stack["logs"][0] if stack.get("logs") else None
    if stack.get("converged") and not stack.get("at_bound") and first is not None:
        scores["stack"] = first.get("mape_after_pct")
    scores = {k: v for k, v in scores.items() if v is not None and math.isfinite(v)}
    if not scores:
        return lumped.get("selected", "linear")
    return min(scores, key=scores.get)


def run_predict(workspace: Workspace, cfg: Config, config_source: str, model: ModelFile, t_ref_k: float | None,
                power_w: float | None = None, idt_s: float | None = None, use_plan: bool = False) -> dict:
    from planner.thermal import stack as st
    from planner.thermal.predict import predict

    layers_path = workspace.require("layers.csv", "planner slice PART.stl")
    table = LayerTable.from_csv(layers_path)
    power = cfg.process.power_nominal_w if power_w is None else power_w
    idt = 0.0 if idt_s is None else idt_s
    schedule = f"{power:g} W, {idt:g} s dwell"
    if use_plan:
        from planner.artefacts.plan import Plan

        plan = Plan.from_csv(workspace.require("plan.csv", "planner optimize"))
        power, idt = _plan_schedule(plan, table)
        schedule = "plan.csv"
    p = cfg.process
    if np.any(np.asarray(power) < p.power_min_w - 1e-9) or np.any(np.asarray(power) > p.power_max_w + 1e-9):
        raise PlannerError(f"--power {power_w:g}: outside the process window [{p.power_min_w:g}, {p.power_max_w:g}] W")
    if t_ref_k is not None:
        from planner.units import check_t_ref_above_plate

        check_t_ref_above_plate({"": t_ref_k}, model.constants.plate_temperature_k,
                                f"material.plate_temperature_k of the model, {model.source}")
    pred = predict(table, model.planning, model.constants, power_w=power, idt_s=idt, t_ref_k=t_ref_k,
                   pause_s=cfg.machine.controller_pause_s,
                   max_idt_s=cfg.machine.max_idt_s)
    totals = pred.totals()
    meta = sidecar("ILT prediction", {"ilt_k": "K", "idt_needed_s": "s", "pre_idt_k": "K"},
                   inputs={"layers_csv": layers_path.name, "layers_sha256": read_sidecar(layers_path).get("table_sha256"),
                           "model": shown_path(model.source, workspace.root), "family": model.family,
                           "schedule": schedule},
                   config_source=config_source, totals=totals)
    write_artefact(workspace.path(PREDICTION_CSV), pred.to_csv_text(), meta)
    return {"prediction_csv": str(workspace.path(PREDICTION_CSV)), "schedule": schedule,
            "model": model.source, "family": model.family, "provisional_model": model.provisional, **totals,
            **_unserved(model, pred), "supports_uncalibrated": st.parts_on_uncalibrated_supports(model.planning, table)}


def _unserved(model: ModelFile, pred) -> dict:
    """The layers whose area the lumped fit cannot serve (its G there would be <= 0 or below the
    fitted layers' least G per m^2), which the prediction bounds (thermal.conductance.effective_g)."""
    from planner.thermal.conductance import ConductanceModel, unserved

    if not isinstance(model.planning, ConductanceModel):
        return {}
    rows = np.flatnonzero(unserved(model.planning, pred.area_m2))
    return {"unserved_layers": int(rows.size),
            "unserved_first": [{"part": str(pred.part[i]), "layer": int(pred.layer[i]),
                                "area_mm2": float(pred.area_m2[i] * 1e6)} for i in rows[:5]]}


def _plan_schedule(plan, table: LayerTable):
    """Per-row power and dwell of the layer table from a plan (same parts and layers)."""
    key = {(str(p), int(k)): i for i, (p, k) in enumerate(zip(plan.part, plan.layer))}
    idx = []
    for p, k in zip(table.part, table.layer):
        i = key.get((str(p), int(k)))
        if i is None:
            raise PlannerError(f"plan.csv has no row for part {p} layer {k}: run `planner optimize` again")
        idx.append(i)
    idx = np.array(idx)
    return plan.power_w[idx], plan.idt_s[idx]
