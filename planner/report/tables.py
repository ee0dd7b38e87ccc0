"""The metrics table in the paper's form (Kavas et al., Table "mean_increase"), one column per
run and part, taken from :func:`planner.runtime.metrics.run_metrics` as it is: the JSON holds
those numbers unrounded, the Markdown shows them rounded. Temperatures are kelvin in the JSON
(``*_k``), degrees Celsius in the Markdown.

Rows: the paper's five (layers within 1 % of T_ref, rise time, heating-mode layers,
cooling-mode layers, total IDT), then energy, build time and maximum ILT. The total dwell and
the build time belong to the plate (every part of a run shows the same); the rest to the part.
"""

from __future__ import annotations

import math

from planner.report.runs import MODE_NAMES, Run

# key -> (label, unit shown in the Markdown)
ROWS: dict[str, tuple[str, str]] = {
    "layers_within_1pct": ("within 1 % of T_ref", "layers"),
    "rise_time_layers": ("rise time", "layers"),
    "heating_layers": ("heating mode", "layers"),
    "cooling_layers": ("cooling mode", "layers"),
    "total_idt_min": ("total IDT", "min"),
    "energy_kj": ("energy", "kJ"),
    "build_time_h": ("build time", "h"),
    "max_ilt_k": ("max ILT", "°C"),
    "model_mape_pct": ("planning model's forward MAPE after the buffer", "%"),
}
PAPER_ROWS = ("layers_within_1pct", "rise_time_layers", "heating_layers", "cooling_layers", "total_idt_min")


def column_name(run: Run, part: str) -> str:
    return run.run if len(run.parts) == 1 else f"{run.run}/{part}"


def metrics_columns(runs: list[Run]) -> list[dict]:
    """One dict per (run, part): identification plus the ROWS values from run_metrics."""
    cols = []
    for run in runs:
        m = run.metrics
        for part in run.parts:
            pm = m["parts"][part]
            cols.append({
                "column": column_name(run, part),
                "run": run.run,
                "part": part,
                "mode": run.mode,
                "journal": str(run.journal),
                "finished": bool(run.meta.get("finished", False)),
                "layers": int(m["layers"]),
                "t_ref_k": float(run.meta["t_ref_k"][part]),
                "static_idt_s": float(run.meta.get("static_idt_s") or 0.0) if run.mode == "static-idt" else None,
                "layers_within_1pct": pm["layers_within_1pct"],
                "rise_time_layers": pm["rise_time_layers"],
                "heating_layers": pm["heating_layers"],
                "cooling_layers": pm["cooling_layers"],
                "total_idt_min": m["total_idt_min"],
                "energy_kj": pm["energy_kj"],
                "build_time_h": m["build_time_h"],
                "max_ilt_k": pm["max_ilt_k"],
                "model_mape_pct": _model_mape(run, part),
            })
    return cols


def _model_mape(run: Run, part: str) -> float | None:
    """The workspace's planning model predicting the finished build (the journal's
    ``checks.model_check``, planner.runtime.stage): its MAPE [%] on the part, None without."""
    check = (run.meta.get("checks") or {}).get("model_check") or {}
    return ((check.get("parts") or {}).get(part) or {}).get("mape_pct")


def _cell(key: str, value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a" if key != "rise_time_layers" else "not reached"
    if key == "max_ilt_k":
        return f"{value - 273.15:.1f}"
    if key == "total_idt_min":
        return f"{value:.2f}"
    if key == "energy_kj":
        return f"{value:.1f}"
    if key in ("build_time_h", "model_mape_pct"):
        return f"{value:.2f}"
    return str(int(value))


def _kind(c: dict) -> str:
    kind = MODE_NAMES.get(c["mode"], c["mode"])
    if c.get("static_idt_s") is not None:
        kind += f" {c['static_idt_s']:g} s"
    return kind + ("" if c["finished"] else " (stopped)")


def table_rows(cols: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Header and body (strings) of the table: a head block (mode, T_ref, layers), then ROWS."""
    header = [""] + [c["column"] for c in cols]
    body = [
        ["run"] + [_kind(c) for c in cols],
        ["T_ref [°C]"] + [f"{c['t_ref_k'] - 273.15:.1f}" for c in cols],
        ["layers run"] + [str(c["layers"]) for c in cols],
    ]
    for key, (label, unit) in ROWS.items():
        body.append([f"{label} [{unit}]"] + [_cell(key, c[key]) for c in cols])
    return header, body


def markdown(cols: list[dict], title: str = "Run metrics") -> str:
    header, body = table_rows(cols)
    lines = [f"# {title}", "",
             "| " + " | ".join(header) + " |",
             "|" + "---|" + "---:|" * (len(header) - 1)]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    lines += ["",
              "Within 1 %: |ILT - T_ref| / T_ref <= 0.01 with both in kelvin (ILT measured just before the "
              "layer's exposure); rise time: the first such layer; heating/cooling-mode layers: layers the "
              "switched controller spent in each mode; total IDT and build time: the plate's (every part of "
              "a run shares them); energy: laser energy on the part and its supports. Numbers from "
              "`run_metrics` of each run's journal (metrics.json holds them unrounded, temperatures in K). "
              "Planning model's forward MAPE: the workspace's model predicting the finished build from its "
              "first layer with the build's own power and dwell, against its camera after the buffer (above "
              "2 % the run warned that plans from the model will miss T_ref on this machine).",
              ""]
    return "\n".join(lines)


def json_table(cols: list[dict]) -> dict:
    return {
        "rows": [{"key": k, "label": label, "unit": "K" if k == "max_ilt_k" else unit}
                 for k, (label, unit) in ROWS.items()],
        "paper_rows": list(PAPER_ROWS),
        "columns": cols,
        "within_1pct": "|ILT - T_ref| / T_ref <= 0.01, kelvin; rise time: first layer within 1 %",
    }
