"""`planner report`: runs (journals), the plan and the fit -> WORK/report/ (PNG, Markdown, JSON, HTML).

Which runs: the ones named (ids or paths), every run of the workspace with ``--all``, else the
latest run (the one `planner export` picks). Beside them, from the workspace: the plan
(plan.csv) against the runs it drove, and the fit (model.json, with its build log) against a
closed-loop run. What cannot be drawn (no layer table of the run, a fit whose log is gone) is
left out with a note in the summary and on the page, never silently.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from planner.config import Config
from planner.errors import PlannerError
from planner.report import figures as F
from planner.report.runs import PartRun, Run, load_run, resolve_runs, sections
from planner.report.tables import json_table, markdown, metrics_columns, table_rows
from planner.workspace import Workspace, sha256_file, shown_path, write_text_atomic

PLAN_DRIVEN = ("open-loop", "closed-loop", "heating-only")


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(text)).strip("_") or "x"


def _secs(pr: PartRun):
    return sections(pr.layer, pr.area_mm2) if pr.area_mm2 is not None else None


def run_report(workspace: Workspace, cfg: Config, runs: list[str] | None = None, all_runs: bool = False,
               out: Path | None = None) -> dict:
    """Write the report; return the ``--json`` summary (files, figure manifest, table, notes)."""
    t0 = time.perf_counter()
    layout_only = not runs and not all_runs and workspace.path("layout.json").exists() and not any(
        workspace.path("runs").glob("*/journal*"))
    paths = [] if layout_only else resolve_runs(workspace, runs, all_runs)
    cache: dict = {}
    loaded, skipped = [], []
    for p in paths:
        try:
            loaded.append(load_run(p, cache))
        except PlannerError as exc:
            if not all_runs:  # a run asked for by name (or the latest) must be readable
                raise
            skipped.append(f"skipped: {exc}")  # --all reports what it can read
    notes = skipped + [n for r in loaded for n in r.notes]
    loaded = [r for r in loaded if r.parts]
    if not loaded and not layout_only:
        names = ", ".join(p.parent.name for p in paths)
        raise PlannerError(f"no finished layer in run(s) {names}: nothing to report")
    out_dir = Path(out) if out is not None else workspace.path("report")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlannerError(f"{out_dir}: cannot create the report folder ({exc.strerror})") from None
    final_dir = out_dir
    with _staged(final_dir) as out_dir:
        summary = _write_report(workspace, cfg, loaded, out_dir, notes)
        figs = _commit(out_dir, final_dir, summary)
    return {"report": str(final_dir), "html": str(final_dir / "report.html"),
            "metrics_md": str(final_dir / "metrics.md"), "metrics_json": str(final_dir / "metrics.json"),
            "runs": summary["runs"], "figures": [f.to_json_dict() for f in figs], "columns": summary["columns"],
            "fit": summary["fit"], "notes": summary["notes"], "seconds": time.perf_counter() - t0}


@contextlib.contextmanager
def _staged(final_dir: Path):
    """A folder beside the report's files (same file system) that the report is written into first;
    removed with whatever is left in it."""
    try:
        stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=final_dir))
    except OSError as exc:
        from planner.workspace import why_not_written

        raise PlannerError(f"{final_dir}: cannot write the report: {why_not_written(exc)}") from None
    try:
        yield stage
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _commit(stage: Path, final_dir: Path, summary: dict) -> list:
    """Rename the staged files into the report folder with Ctrl-C and SIGTERM held off, so that a
    stop never leaves metrics.md of the new report beside report.html of the old (issue 18): the
    signal acts once they are all in place. report.html, which shows the rest, goes last."""
    import signal

    from planner.workspace import why_not_written

    names = sorted((p.name for p in stage.iterdir()), key=lambda n: (n == "report.html", n))
    held = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        for name in names:
            try:
                os.replace(stage / name, final_dir / name)
            except OSError as exc:
                raise PlannerError(f"{final_dir / name}: cannot write: {why_not_written(exc)}") from None
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
    return [replace(f, path=final_dir / f.path.name) for f in summary["figs"]]


def _write_report(workspace: Workspace, cfg: Config, loaded: list, out_dir: Path, notes: list[str]) -> dict:
    """Every file of the report into ``out_dir``; the summary's parts that do not name files."""
    cols = metrics_columns(loaded)
    for c in cols:  # relative to the workspace: no absolute path in the report
        c["journal"] = shown_path(c["journal"], workspace.root)
    write_text_atomic(out_dir / "metrics.md", markdown(cols))
    write_text_atomic(out_dir / "metrics.json", json.dumps(json_table(cols), indent=2) + "\n")

    figs: list[F.FigureInfo] = []
    by_part: dict[str, list[PartRun]] = {}
    for r in loaded:
        for part, pr in r.parts.items():
            suffix = "" if len(r.parts) == 1 else f"_{safe_name(part)}"
            figs.append(F.run_figure(pr, _secs(pr), out_dir / f"run_{safe_name(r.run)}{suffix}.png"))
            by_part.setdefault(part, []).append(pr)
    for r in loaded:
        fig = F.model_figure(r.run, r.policy, out_dir / f"model_{safe_name(r.run)}.png") if r.policy else None
        if fig is not None:
            figs.append(fig)
    multi = len(by_part) > 1
    for part, prs in by_part.items():
        if len(prs) >= 2:
            ref = next((p for p in prs if p.area_mm2 is not None), None)
            name = f"compare_{safe_name(part)}.png" if multi else "compare.png"
            figs.append(F.comparison_figure(prs, _secs(ref) if ref else None, out_dir / name))
    figs += _plan_figures(workspace, loaded, out_dir, notes)
    figs += _layout_figures(workspace, out_dir, notes)
    fit_figs, fit_summary = _fit_figures(workspace, cfg, loaded, out_dir, notes)
    figs += fit_figs

    from planner.report.html import page

    header, body = table_rows(cols)
    import planner

    intro = [f"planner {planner.__version__}; workspace {workspace.root.name or workspace.root}",
             "runs: " + ", ".join(f"{r.run} ({r.mode})" for r in loaded)]
    tables = [("Metrics", header, body, "Numbers from each run's journal "
               "(run_metrics); metrics.json holds them unrounded, in kelvin.")]
    plan_table = _plan_against_runs(workspace, loaded)
    if plan_table is not None:
        tables.append(plan_table)
    tables.append(_provenance(workspace, loaded))
    html_text = page("planner report", intro, tables, figs, notes)
    write_text_atomic(out_dir / "report.html", html_text)
    return {
        "runs": [r.run for r in loaded],
        "figs": figs,
        "columns": cols,
        "fit": fit_summary,
        "notes": notes,
    }


# -- what the page was made from ----------------------------------------------------------------


def _short_sha(value) -> str:
    return str(value)[:12] if value else "-"


def _provenance(workspace: Workspace, loaded: list[Run]) -> tuple[str, list[str], list[list[str]], str]:
    """Version, config, seed, model and input hashes of every run, from its journal."""
    import hashlib

    def config_sha(meta) -> str:
        cfg = meta.get("config")
        return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest() if cfg else ""

    rows = {"planner version": lambda m: str(m.get("planner_version", "-")),
            "mode": lambda m: str(m.get("mode", "-")),
            "seed": lambda m: str(m.get("seed", "-")),
            "machine": lambda m: str(m.get("machine") or "virtual"),
            "config": lambda m: f"{Path(str(m.get('config_source', '-'))).name} (sha256 {_short_sha(config_sha(m))})"}
    names = sorted({n for r in loaded for n in (r.meta.get("inputs") or {})})
    for n in names:
        rows[f"{n} sha256"] = (lambda name: lambda m: _short_sha((m.get("inputs") or {}).get(name)) if
                               (m.get("inputs") or {}).get(name) else "- (built-in default)")(n)
    if not names:
        rows["layers.csv sha256"] = lambda m: _short_sha(m.get("layers_sha256"))
        rows["plan.csv sha256"] = lambda m: _short_sha(m.get("plan_sha256"))
    header = [""] + [r.run for r in loaded]
    body = [[label] + [fn(r.meta) for r in loaded] for label, fn in rows.items()]
    return ("Made from", header, body, "From each run's journal: the planner that ran it, its config (sha256 of "
            "the config as the run used it) and the SHA-256 (first 12 hex digits) of every workspace file it read; "
            "'built-in default' where the file was absent and the shipped model stood in.")


def _plan_against_runs(workspace: Workspace, loaded: list[Run]):
    """plan.json's totals beside the runs' (those the plan drove are marked)."""
    plan_json = workspace.path("plan.json")
    plan_csv = workspace.path("plan.csv")
    if not plan_json.exists() or not plan_csv.exists():
        return None
    try:
        s = json.loads(plan_json.read_text())["summary"]
    except (OSError, ValueError, KeyError):
        return None
    sha = sha256_file(plan_csv)
    header = ["", "plan (plan.json)"] + [f"{r.run}{' (this plan)' if r.meta.get('plan_sha256') == sha else ''}"
                                         for r in loaded]
    metrics = {r.run: (r.metrics or {}) for r in loaded}

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    body = [
        ["total dwell [min]", f(s.get("total_idt_min"), ".2f")]
        + [f(metrics[r.run].get("total_idt_min"), ".2f") for r in loaded],
        ["energy [kJ]", f(s.get("energy_kj"), ".1f")] + [f(metrics[r.run].get("energy_kj"), ".1f") for r in loaded],
        ["build time [h]", f(s.get("build_time_h"), ".2f")]
        + [f(metrics[r.run].get("build_time_h"), ".2f") for r in loaded],
        ["model", f"{Path(str((s.get('model') or {}).get('source', '-'))).name} "
                  f"({(s.get('model') or {}).get('family', '-')})"] + ["" for _ in loaded],
        ["layers outside the ±1 % band", str(s.get("layers_outside_1pct", "-"))]
        + [str(metrics[r.run]["layers"] - metrics[r.run]["layers_within_1pct"])
           if metrics[r.run].get("layers_within_1pct") is not None else "-" for r in loaded],
    ]
    return ("Plan and runs", header, body, "The plan's totals are its model's prediction (plan.json); the runs' are "
            "what their journals recorded. 'this plan': the run was driven by this plan.csv (same SHA-256). The "
            "plan counts tracked layers after the buffer, the runs every layer.")


# -- the plan -----------------------------------------------------------------------------------


def _plan_figures(workspace: Workspace, loaded: list[Run], out_dir: Path, notes: list[str]) -> list[F.FigureInfo]:
    from planner.artefacts.layers import LayerTable
    from planner.artefacts.plan import Plan

    plan_path = workspace.path("plan.csv")
    if not plan_path.exists():
        return []
    plan = Plan.from_csv(plan_path)
    sha = sha256_file(plan_path)
    table = None
    layers_csv = workspace.path("layers.csv")
    if layers_csv.exists():
        table = LayerTable.from_csv(layers_csv)
    parts = list(dict.fromkeys(str(p) for p in plan.part))
    out = []
    for part in parts:
        drivers = [r.parts[part] for r in loaded
                   if r.mode in PLAN_DRIVEN and r.meta.get("plan_sha256") == sha and part in r.parts]
        if not drivers:
            notes.append(f"plan.csv, part {part}: no reported run was driven by this plan "
                         f"(modes {', '.join(PLAN_DRIVEN)} started with it); the plan is shown alone")
        area = secs = None
        mine = plan.of_part(part)
        if table is not None and part in table.parts:
            t = table.of_part(part)
            if len(t) == len(mine):
                area = (t.layer, t.area_mm2)
                secs = sections(t.layer, t.area_mm2)
        name = f"plan_{safe_name(part)}.png" if len(parts) > 1 else "plan.png"
        out.append(F.plan_figure(plan, part, drivers, secs, area, out_dir / name))
    return out


# -- the fit ------------------------------------------------------------------------------------


def _layout_figures(workspace: Workspace, out_dir: Path, notes: list[str]) -> list[F.FigureInfo]:
    """`planner layout`'s candidates and plate, when the workspace has layout.csv + layout.json."""
    import csv

    path = workspace.path("layout.json")
    if not path.exists():
        return []
    try:
        layout = json.loads(path.read_text(encoding="utf-8"))["layout"]
        with open(workspace.path("layout.csv"), newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, KeyError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        notes.append(f"{path}: not readable with its layout.csv ({exc.__class__.__name__}); no layout figure")
        return []
    return [F.layout_figure(rows, layout, out_dir / "layout.png")]


def _fit_figures(workspace: Workspace, cfg: Config, loaded: list[Run], out_dir: Path,
                 notes: list[str]) -> tuple[list[F.FigureInfo], dict | None]:
    from planner.artefacts.buildlog import BuildLog
    from planner.artefacts.layers import LayerTable
    from planner.report.fitview import fit_view
    from planner.thermal.modelfile import read_model

    mpath = workspace.path("model.json")
    if not mpath.exists():
        return [], None
    mf = read_model(mpath)
    data = mf.data
    src = data.get("source_log")
    if not src or not data.get("fit_layers"):
        notes.append(f"{mpath}: names no source build log (not made by `planner fit`); no fit figure")
        return [], None
    log_path = Path(src)
    if not log_path.is_file():
        notes.append(f"{mpath}: its build log {log_path} is not readable; no fit figure")
        return [], None
    if data.get("source_log_sha256") and sha256_file(log_path) != data["source_log_sha256"]:
        notes.append(f"{log_path}: changed since `planner fit` used it; no fit figure (fit again)")
        return [], None
    table_path = Path(data.get("layer_table") or workspace.path("layers.csv"))
    if not table_path.is_file():
        notes.append(f"{mpath}: its layer table {table_path} is not readable; no fit figure")
        return [], None
    log = BuildLog.from_csv(log_path, ambient_k=mf.constants.ambient_temperature_k)
    view = fit_view(data, log, LayerTable.from_csv(table_path), mf.constants, cfg.machine.controller_pause_s)
    for kind, line in view.fits.items():
        if line.converged and not np.isclose(line.mape_recomputed_pct, line.mape_pct, rtol=1e-6, atol=1e-9):
            notes.append(f"{mpath}: the {kind} fit's prediction recomputed from its log has MAPE "
                         f"{line.mape_recomputed_pct:.4g} %, model.json says {line.mape_pct:.4g} %")
    ws_table = None
    if workspace.path("layers.csv").exists():
        ws_table = LayerTable.from_csv(workspace.path("layers.csv"))
    figs = []
    summary = {"model_json": str(mpath), "source_log": str(log_path), "fit_layers": list(view.fit_layers),
               "mape_constant_pct": view.fits["constant"].mape_pct, "mape_area_pct": view.fits["area"].mape_pct,
               "mape_linear_pct": view.fits["linear"].mape_pct,
               "parts": {}}
    for part in view.parts:
        actual = _closed_loop_run(workspace, loaded, part)
        t_ref = actual.t_ref_k if actual is not None else _prediction_t_ref(workspace, cfg)
        predictions, totals = {}, {}
        if ws_table is not None and part in ws_table.parts:
            predictions, totals = _predicted_dwell(ws_table, part, view, mf.constants, cfg, t_ref)
        elif ws_table is not None:
            notes.append(f"fit part {part} is not in {workspace.path('layers.csv')}: no dwell prediction")
        rows = view.part == part
        secs = sections(view.layer[rows], view.area_m2[rows] * 1e6)
        name = f"fit_{safe_name(part)}.png" if len(view.parts) > 1 else "fit.png"
        figs.append(F.fit_figure(view, part, predictions, actual, secs, out_dir / name, t_ref))
        summary["parts"][part] = {
            "t_ref_k": t_ref, "predicted_idt_min": totals,
            "actual_run": actual.run if actual is not None else None,
            "actual_idt_min": float(np.sum(actual.idt_s)) / 60 if actual is not None else None,
        }
        if actual is None:
            notes.append(f"fit, part {part}: no closed-loop run of the part in the workspace; "
                         "the predicted dwell is shown without the actual one")
    return figs, summary


def _closed_loop_run(workspace: Workspace, loaded: list[Run], part: str) -> PartRun | None:
    """A closed-loop run of ``part``: the first reported one, else the workspace's latest."""
    for r in loaded:
        if r.mode == "closed-loop" and part in r.parts:
            return r.parts[part]
    from planner.runtime.export import by_start, runs_dir
    from planner.runtime.journal import Journal

    for rid in reversed(by_start(runs_dir(workspace))):
        path = runs_dir(workspace) / rid / "journal.sqlite"
        with Journal(path, readonly=True) as j:
            meta = j.meta()
        if meta.get("mode") == "closed-loop" and part in meta.get("parts", []):
            run = load_run(path)
            if part in run.parts:
                return run.parts[part]
    return None


def _prediction_t_ref(workspace: Workspace, cfg: Config) -> float:
    """T_ref of the workspace's prediction.csv, else the config's."""
    p = workspace.path("prediction.json")
    if p.exists():
        try:
            t = json.loads(p.read_text(encoding="utf-8")).get("totals", {}).get("t_ref_k")
            if t:
                return float(t)
        except (OSError, json.JSONDecodeError):
            pass
    return cfg.optimize.t_ref_k


def _predicted_dwell(table, part: str, view, constants, cfg: Config, t_ref_k: float):
    """The dwell each fit predicts for every layer of ``part`` to cool to T_ref at nominal power
    (what `planner predict --t-ref` writes as idt_needed_s), capped at machine.max_idt_s."""
    from planner.thermal.predict import predict

    out, totals = {}, {}
    for kind, line in view.fits.items():
        if not line.converged:
            continue
        pred = predict(table, line.model, constants, power_w=cfg.process.power_nominal_w, idt_s=0.0,
                       t_ref_k=t_ref_k, max_idt_s=cfg.machine.max_idt_s, pause_s=cfg.machine.controller_pause_s)
        m = pred.part == part
        need = np.minimum(pred.idt_needed_s[m], pred.max_idt_s)
        out[kind] = (pred.layer[m], need)
        totals[kind] = float(np.nansum(need)) / 60
    return out, totals
