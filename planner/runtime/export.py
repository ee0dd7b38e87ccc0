"""A run's journal as a build log (docs/build-log.md), so a run feeds `planner fit`."""

from __future__ import annotations

from pathlib import Path


from planner.errors import PlannerError
from planner.runtime.journal import Journal
from planner.workspace import Workspace, sidecar, write_artefact


def runs_dir(workspace: Workspace) -> Path:
    return workspace.path("runs")


def resolve_run(workspace: Workspace, run: str | None) -> Path:
    """The journal of run ``run`` (an id, or a path), default the latest run in the workspace."""
    base = runs_dir(workspace)
    if run:
        p = Path(run)
        for candidate in (p / "journal.sqlite", p, base / run / "journal.sqlite"):
            if candidate.is_file():
                return candidate
        raise PlannerError(f"run {run!r}: no journal in {base / run} (runs: {', '.join(_ids(base)) or 'none'})")
    ids = _ids(base)
    if not ids:
        raise PlannerError(f"{base}: no runs yet; run `planner run` first")
    return base / by_start(base)[-1] / "journal.sqlite"


def by_start(base: Path) -> list[str]:
    """The run ids in ``base`` from the first started to the last (ties: by id)."""
    return sorted(_ids(base), key=lambda i: (_created(base / i / "journal.sqlite"), i))


def _created(path: Path) -> str:
    """When the run started (the journal's ISO ``created``), '' if unreadable: the latest run is
    the one started last, whatever its id (``--run-id`` names need not sort by time)."""
    try:
        with Journal(path) as j:
            return str(j.meta().get("created", ""))
    except PlannerError:
        return ""


def _ids(base: Path) -> list[str]:
    if not base.is_dir():
        return []
    return sorted(p.name for p in base.iterdir() if (p / "journal.sqlite").is_file())


def build_log_text(journal: Journal) -> str:
    from planner.workspace import csv_text

    pl = journal.part_layers()
    layers = journal.layers()
    if len(pl.get("layer", [])) == 0:
        raise PlannerError(f"{journal.path}: the run has no finished layer yet")
    idt_of_layer = dict(zip(layers["layer"].astype(int).tolist(), layers["idt_s"].tolist()))
    layer = pl["layer"].astype(int)
    cols = {
        "part": [str(p) for p in pl["part"]],
        "layer": layer.tolist(),
        "power_w": pl["power_w"].tolist(),
        "idt_s": [idt_of_layer[k] for k in layer.tolist()],
        "ilt_k": pl["ilt_k"].tolist(),
        "exposure_s": pl["exposure_s"].tolist(),
        "pre_idt_k": pl["pre_idt_k"].tolist(),
        "mode": [str(m) for m in pl["mode"]],
    }
    text = csv_text(cols, {"power_w": ".4f", "idt_s": ".4f", "ilt_k": ".4f", "exposure_s": ".6f", "pre_idt_k": ".4f"})
    return text.replace(",nan", ",")  # unmeasured temperatures stay empty


def export_run(workspace: Workspace, run: str | None, out: Path | None) -> dict:
    path = resolve_run(workspace, run)
    with Journal(path) as journal:
        text = build_log_text(journal)
        meta = journal.meta()
    target = out or path.parent / "build_log.csv"
    write_artefact(Path(target), text, sidecar(
        "build log", {"power_w": "W", "idt_s": "s", "ilt_k": "K", "exposure_s": "s", "pre_idt_k": "K"},
        run=meta.get("run"), journal=str(path), format="docs/build-log.md"))
    return {"build_log": str(target), "run": meta.get("run"), "rows": text.count("\n") - 1}
