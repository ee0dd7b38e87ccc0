"""The studies' tables, figures and pages, from their run journals: `planner study supports`
(:func:`study_outputs`) and `planner study control` (:func:`control_outputs`). The studies
themselves, which slice and build, are recipes that chain stages: planner/tools/supports_study.py
and planner/tools/control_study.py."""

from __future__ import annotations

import json
from pathlib import Path

from planner.errors import PlannerError
from planner.workspace import shown_path, write_text_atomic

HEADS = {"unsupported": "unsupported", "supported": "supported (line supports)"}
CHANGE_ROWS = ("layers_within_1pct", "rise_time_layers", "heating_layers", "cooling_layers", "total_idt_min",
               "energy_kj", "build_time_h")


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


# -- `planner study control PART.stl` ---------------------------------------------------------

CONTROLLERS = (  # run id suffix, legend, (--mpc, --online-model)
    ("switched", "switched (Algorithm 1)", (False, False)),
    ("mpc", "switched + MPC", (True, False)),
    ("mpc-online", "switched + MPC + online model", (True, True)),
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


def _control_row(case: str, name: str, seed: int, path: Path, part_id: str) -> dict:
    import numpy as np

    from planner.runtime.journal import Journal
    from planner.runtime.metrics import mpc_law_layers, run_metrics
    from planner.runtime.policy import HEATING

    with Journal(path) as j:
        m = run_metrics(j)
        law = mpc_law_layers(j)[part_id][0]
        pl = j.part_layers(part_id)
        records = j.policy_layers()
    steps = [r["mpc"]["total_ms"] for r in records.values() if "mpc" in r]
    heating = pl["mode"] == HEATING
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
