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

import json
import shutil
from pathlib import Path

from planner.config import Config
from planner.errors import PlannerError
from planner.workspace import Workspace, shown_path, write_text_atomic

STUDY_DIR = "study-supports"
VARIANTS = (("unsupported", "none"), ("supported", "lines"))
RUN_ID = "closed-loop"
EXCITE_ID = "excite"
HEADS = {"unsupported": "unsupported", "supported": "supported (line supports)"}
CHANGE_ROWS = ("layers_within_1pct", "rise_time_layers", "heating_layers", "cooling_layers", "total_idt_min",
               "energy_kj", "build_time_h")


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
        _copy_config(config_source, sub)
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
        _drop_run(sub, RUN_ID)
        builds.append((f"{name}: closed-loop run at T_ref {t_ref - 273.15:.1f} °C", sub, cfg,
                       RunOptions(mode="closed-loop", seed=seed, t_ref_k={"": t_ref}, run_id=RUN_ID)))
    paths = run_builds(builds, config_source, scheduler, workers, progress, notify)
    journals = dict(zip(subs, paths))
    return study_outputs(base, part, part_id, journals, heating, notes)


def _build(root: str, cfg: Config, config_source: str, opts) -> str:
    """One build of a study on the virtual machine (a task: planner.tasks); its journal's path."""
    from planner.runtime.stage import start_run

    return str(start_run(Workspace(Path(root)), cfg, config_source, opts, lambda info: None, lambda msg: None)["journal"])


def run_builds(builds: list[tuple], config_source: str, scheduler: str | None = None, workers: int | None = None,
               progress=lambda info: None, notify=lambda msg: None) -> list[Path]:
    """The builds (label, sub-workspace, config, RunOptions), each an independent task
    (:mod:`planner.tasks`: a local Dask cluster by default, ``workers=0`` one after another
    here, with each layer's progress); their journals in the order given. Each build is seeded
    by its RunOptions, so where it ran changes nothing in it. A build that fails is named in one
    line; the others finish and are kept, and the study is not tabulated."""
    from planner.runtime.stage import start_run
    from planner.tasks import Executor, Task, TaskFailure

    if workers == 0 and scheduler is None:
        out = []
        for label, sub, cfg, opts in builds:
            notify(label)
            out.append(Path(start_run(sub, cfg, config_source, opts, progress, notify)["journal"]))
        return out
    executor = Executor(scheduler, workers)
    with executor:
        notify(f"{len(builds)} builds on {executor.describe()}")
        res = executor.run([Task(label, _build, (str(sub.root.resolve()), cfg, config_source, opts))
                            for label, sub, cfg, opts in builds], progress=progress)
    failed = [r for r in res if isinstance(r, TaskFailure)]
    for f in failed:
        notify(f.line())
    if failed:
        raise PlannerError(f"study: {len(failed)} of {len(builds)} builds failed ({failed[0].line()}); the "
                           f"{len(builds) - len(failed)} finished runs are kept; no study table written", exit_code=5)
    return [Path(r) for r in res]


def study_outputs(base: Path, part: Path, part_id: str, journals: dict[str, Path], heating: str,
                  notes: list[str]) -> dict:
    """Table, figure and page of the study from the two run journals."""
    from planner.report.figures import study_figure
    from planner.report.html import page
    from planner.report.runs import load_run
    from planner.report.tables import json_table, markdown, metrics_columns, table_rows

    runs = {name: load_run(path) for name, path in journals.items()}
    for name, r in runs.items():
        notes.extend(r.notes)
        if part_id not in r.parts:
            raise PlannerError(f"study: the {name} run {r.journal} has no finished layer of part {part_id}")
    cols = []
    for name, r in runs.items():
        c = metrics_columns([r])[0]
        c["column"] = name
        cols.append(c)
    change = _change(cols[0], cols[1])
    md = markdown(cols, title=f"Supports against dwell: {part_id}")
    md += "\n" + _change_markdown(change)
    for c in cols:
        c["journal"] = shown_path(c["journal"], base)
    body = {**json_table(cols), "part": part_id, "stl": shown_path(part, base), "heating_model": heating,
            "change_supported_vs_unsupported": change, "notes": notes}
    write_text_atomic(base / "study.md", md)
    write_text_atomic(base / "study.json", json.dumps(body, indent=2) + "\n")
    fig = study_figure([runs[n].parts[part_id] for n in journals], [HEADS[n] for n in journals], base / "study.png")
    header, rows = table_rows(cols)
    html_text = page(f"Supports against dwell: {part_id}", [f"part {Path(part).name}", f"heating model {heating}"],
                     [("Trade-off", header, rows, "Numbers from each run's journal (run_metrics).")], [fig], notes)
    write_text_atomic(base / "study.html", html_text)
    return {"study": str(base), "md": str(base / "study.md"), "json": str(base / "study.json"),
            "figure": fig.to_json_dict(), "html": str(base / "study.html"), "part": part_id,
            "journals": {n: str(p) for n, p in journals.items()}, "heating_model": heating,
            "columns": cols, "change": change, "notes": notes}


def _change(unsup: dict, sup: dict) -> dict:
    """Supported minus unsupported, and relative to unsupported [%], per row (None if undefined)."""
    out = {}
    for key in CHANGE_ROWS:
        a, b = unsup.get(key), sup.get(key)
        if a is None or b is None:
            out[key] = {"difference": None, "relative_pct": None}
            continue
        out[key] = {"difference": b - a, "relative_pct": 100.0 * (b - a) / a if a else None}
    return out


def _change_markdown(change: dict) -> str:
    from planner.report.tables import ROWS

    lines = ["## Supported against unsupported", "", "| | difference | relative |", "|---|---:|---:|"]
    for key, v in change.items():
        label, unit = ROWS[key]
        d, r = v["difference"], v["relative_pct"]
        ds = "n/a" if d is None else (f"{d:+.2f}" if isinstance(d, float) else f"{d:+d}")
        rs = "n/a" if r is None else f"{r:+.0f} %"
        lines.append(f"| {label} [{unit}] | {ds} | {rs} |")
    return "\n".join(lines) + "\n"


def _copy_config(config_source: str, sub: Workspace) -> None:
    """The sub-workspace gets the config the study ran with, so commands run there later agree."""
    target = sub.path("config.toml")
    src = Path(config_source)
    if src.is_file():
        if src.resolve() != target.resolve():
            write_text_atomic(target, src.read_text(encoding="utf-8"))
    elif target.exists():
        target.unlink()  # an earlier study's copy; this one runs on the built-in defaults


def _drop_run(sub: Workspace, run_id: str) -> None:
    run_dir = sub.path("runs") / run_id
    if run_dir.is_dir():
        shutil.rmtree(run_dir)


def _identify_here(subs: dict[str, Workspace], cfg: Config, config_source: str, seed: int, progress, notify) -> str:
    from planner.runtime.export import export_run
    from planner.runtime.identify import run_identify
    from planner.runtime.stage import RunOptions, start_run

    sub = subs["unsupported"]
    _drop_run(sub, EXCITE_ID)
    notify("no heating model: PRBS excitation run of the unsupported part, then identify")
    start_run(sub, cfg, config_source, RunOptions(mode="excite", seed=seed, run_id=EXCITE_ID), progress, notify)
    log = export_run(sub, EXCITE_ID, None)["build_log"]
    model = run_identify(Path(log), sub, cfg)["heating_model"]
    shutil.copyfile(model, subs["supported"].path("heating_model.json"))
    return model


# -- `planner study control PART.stl` ---------------------------------------------------------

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
CONTROLLERS = (  # run id suffix, legend, RunOptions fields
    ("switched", "switched (Algorithm 1)", {}),
    ("mpc", "switched + MPC", {"mpc": True}),
    ("mpc-online", "switched + MPC + online model", {"mpc": True, "online_model": True}),
)
CONTROL_COLUMNS = (  # key, CSV column (with its unit)
    ("case", "case"), ("controller", "controller"), ("layers_within_1pct", "layers_within_1pct [layers]"),
    ("rise_time_layers", "rise_time [layers]"), ("total_idt_min", "total_dwell [min]"),
    ("energy_kj", "energy [kJ]"), ("build_time_h", "build_time [h]"), ("heating_layers", "heating_layers [layers]"),
    ("cooling_layers", "cooling_layers [layers]"), ("mpc_fallbacks", "mpc_fallbacks [layers]"),
    ("mpc_step_median_ms", "mpc_step_median [ms]"), ("mpc_step_max_ms", "mpc_step_max [ms]"), ("seed", "seed"),
    ("mpc_law_layers", "mpc_law_layers [layers]"),
)
# The acceptance's three numbers, as MPC + online model minus switched (over the seeds of --seeds)
PAIRED = (("layers_within_1pct", "within 1 % [layers]", "{:+.0f}"), ("rise_time_layers", "rise [layers]", "{:+.0f}"),
          ("total_idt_min", "total dwell [min]", "{:+.2f}"))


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
    from planner.runtime.stage import RunOptions
    from planner.slicing.stage import PartSpec, run_slice

    part = Path(part)
    if not part.is_file():
        raise PlannerError(f"{part}: no such STL file")
    if not -1.0 < mismatch_rel < 1.0:
        raise PlannerError(f"--mismatch {mismatch_rel:g}: must be a fraction in (-1, 1) (0.3 is 30 %)")
    RunOptions(mode="closed-loop", seed=seed, mpc=True, mpc_horizon=horizon).validate(cfg.machine.max_idt_s)
    if seeds < 1:
        raise PlannerError(f"--seeds {seeds}: must be at least 1 (builds per controller and machine)")
    t_ref = cfg.optimize.t_ref_k if t_ref_k is None else float(t_ref_k)
    base = workspace.ensure().path(CONTROL_DIR) / control_folder(part, supports, mismatch_rel)
    sub = Workspace(base).ensure()
    _copy_config(config_source, sub)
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
            for name, legend, fields in CONTROLLERS:
                rid = f"{case}-{name}" + (f"-seed{s}" if s != seed else "")
                _drop_run(sub, rid)
                keys.append((case, name, s))
                builds.append((f"{case}: {legend}, T_ref {t_ref - 273.15:.1f} °C" + (f", seed {s}" if seeds > 1 else ""),
                               sub, case_cfg, RunOptions(mode="closed-loop", seed=s, t_ref_k={"": t_ref}, run_id=rid,
                                                         mpc_horizon=horizon, **fields)))
    journals = dict(zip(keys, run_builds(builds, config_source, scheduler, workers, progress, notify)))
    return control_outputs(base, part, part_id, journals, t_ref, mismatch_rel, horizon, notes)


def _control_row(case: str, name: str, seed: int, path: Path, part_id: str) -> dict:
    import numpy as np

    from planner.runtime.journal import Journal
    from planner.runtime.metrics import mpc_law_layers, run_metrics

    with Journal(path) as j:
        m = run_metrics(j)
        law = mpc_law_layers(j)[part_id][0]
        pl = j.part_layers(part_id)
        records = j.policy_layers()
    steps = [r["mpc"]["total_ms"] for r in records.values() if "mpc" in r]
    heating = pl["mode"] == "heating"
    pm = m["parts"][part_id]
    return {"case": case, "controller": name, "layers_within_1pct": pm["layers_within_1pct"],
            "rise_time_layers": pm["rise_time_layers"], "total_idt_min": m["total_idt_min"],
            "energy_kj": pm["energy_kj"], "build_time_h": m["build_time_h"], "heating_layers": pm["heating_layers"],
            "cooling_layers": pm["cooling_layers"],
            "mpc_fallbacks": int(np.sum(pl["fallback"][heating] > 0)) if steps else None,
            "mpc_step_median_ms": float(np.median(steps)) if steps else None,
            "mpc_step_max_ms": float(np.max(steps)) if steps else None, "seed": seed,
            "mpc_law_layers": law if steps else None,
            "journal": str(path)}


def _acceptance(rows: list[dict]) -> dict:
    """Per case, MPC + online model against the switched controller: the issue's three tests,
    each true when it holds for every seed."""
    by_seed = _acceptance_by_seed(rows)
    return {case: {k: all(v[k] for v in seeds.values()) for k in next(iter(seeds.values()))}
            for case, seeds in by_seed.items()}


def _pairs(rows: list[dict]):
    """(case, seed, switched row, MPC + online row) for every case and seed that has both."""
    for case in sorted({r["case"] for r in rows}):
        for seed in sorted({r["seed"] for r in rows if r["case"] == case}):
            by = {r["controller"]: r for r in rows if r["case"] == case and r["seed"] == seed}
            if "switched" in by and "mpc-online" in by:
                yield case, seed, by["switched"], by["mpc-online"]


def _acceptance_by_seed(rows: list[dict]) -> dict:
    """{case: {seed: the three tests}} of MPC + online model against the switched controller."""
    out: dict = {}
    for case, seed, a, b in _pairs(rows):
        rise_ok = b["rise_time_layers"] is not None and (a["rise_time_layers"] is None
                                                       or b["rise_time_layers"] <= a["rise_time_layers"])
        out.setdefault(case, {})[seed] = {
            "within_1pct_at_least_as_many": b["layers_within_1pct"] >= a["layers_within_1pct"],
            "rise_no_later": bool(rise_ok), "dwell_no_more": b["total_idt_min"] <= a["total_idt_min"] + 1e-9}
    return out


def _paired(rows: list[dict]) -> dict:
    """{case: {key: [MPC + online minus switched, one per seed]}} for the acceptance's numbers
    (None where a rise time is missing)."""
    out: dict = {}
    for case, _, a, b in _pairs(rows):
        for key, _, _ in PAIRED:
            d = None if a[key] is None or b[key] is None else b[key] - a[key]
            out.setdefault(case, {}).setdefault(key, []).append(d)
    return out


def _spread(values: list, fmt: str) -> str:
    """'median [min, max]' of the numbers in values (one number alone as it is), '-' if none."""
    import numpy as np

    v = [x for x in values if x is not None]
    if not v:
        return "-"
    if len(v) == 1:
        return fmt.format(v[0])
    return f"{fmt.format(float(np.median(v)))} [{fmt.format(min(v))}, {fmt.format(max(v))}]"


def _fmt_cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def control_outputs(base: Path, part: Path, part_id: str, journals: dict[tuple[str, str], Path], t_ref_k: float,
                    mismatch_rel: float, horizon: int, notes: list[str]) -> dict:
    """Table (CSV, markdown, JSON) and figure of the control study from its run journals."""
    import csv
    import io

    from planner.report.figures import control_figure
    from planner.report.runs import load_run

    rows = [_control_row(case, name, seed, path, part_id) for (case, name, seed), path in journals.items()]
    accept, by_seed, paired = _acceptance(rows), _acceptance_by_seed(rows), _paired(rows)
    n_seeds = len({r["seed"] for r in rows})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([c for _, c in CONTROL_COLUMNS])
    for r in rows:
        w.writerow(["" if r[k] is None else r[k] for k, _ in CONTROL_COLUMNS])
    write_text_atomic(base / "study.csv", buf.getvalue())
    header = [c for _, c in CONTROL_COLUMNS]
    body = [[_fmt_cell(r[k]) for k, _ in CONTROL_COLUMNS] for r in rows]
    md = [f"# Control study: {part_id}", "",
          f"T_ref {t_ref_k - 273.15:.1f} °C; MPC window {horizon or 'full remaining horizon'} "
          f"{'layers' if horizon else ''}; mismatch {100 * mismatch_rel:.0f} %", "",
          "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(row) + " |" for row in body]
    md += ["", "## MPC + online model against the switched controller", "",
           "| case | within 1 % at least as many | rise no later | no more dwell |", "|---|---|---|---|"]
    keys = ("within_1pct_at_least_as_many", "rise_no_later", "dwell_no_more")
    for case, a in accept.items():
        held = [sum(bool(v[k]) for v in by_seed[case].values()) for k in keys]
        cells = [("yes" if a[k] else "no") + (f" ({n} of {n_seeds} seeds)" if n_seeds > 1 else "")
                 for k, n in zip(keys, held)]
        md.append(f"| {case} | " + " | ".join(cells) + " |")
    md += ["", "MPC + online model minus switched" + (f", median [min, max] over {n_seeds} seeds" if n_seeds > 1 else "")
           + ":", "", "| case | " + " | ".join(label for _, label, _ in PAIRED) + " |", "|---|" + "---:|" * len(PAIRED)]
    for case, d in paired.items():
        md.append(f"| {case} | " + " | ".join(_spread(d[key], fmt) for key, _, fmt in PAIRED) + " |")
    md += [""] + [f"- {n}" for n in notes]
    write_text_atomic(base / "study.md", "\n".join(md) + "\n")
    first = min(seed for _, _, seed in journals)
    runs = {(case, name): load_run(path).parts[part_id] for (case, name, seed), path in journals.items()
            if seed == first}
    legends = {name: legend for name, legend, _ in CONTROLLERS}
    fig = control_figure(runs, legends, base / "study.png")
    body_json = {"part": part_id, "stl": str(part), "t_ref_k": t_ref_k, "mismatch_rel": mismatch_rel,
                 "mpc_horizon_layers": horizon, "seeds": sorted({r["seed"] for r in rows}), "rows": rows,
                 "acceptance": accept,
                 "acceptance_by_seed": {c: {str(k): v for k, v in d.items()} for c, d in by_seed.items()},
                 "mpc_online_minus_switched": paired, "notes": notes,
                 "units": {c: c[c.find("[") + 1:-1] for _, c in CONTROL_COLUMNS if "[" in c}}
    write_text_atomic(base / "study.json", json.dumps(body_json, indent=2) + "\n")
    return {"study": str(base), "csv": str(base / "study.csv"), "md": str(base / "study.md"),
            "json": str(base / "study.json"), "figure": fig.to_json_dict(), "part": part_id, "rows": rows,
            "header": header, "table": body, "acceptance": accept, "acceptance_by_seed": by_seed,
            "paired": {c: {label: _spread(d[key], fmt) for key, label, fmt in PAIRED} for c, d in paired.items()},
            "seeds": n_seeds, "notes": notes}
