"""A run's journal as a build log (docs/build-log.md), so a run feeds `planner fit`."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

from planner.artefacts.buildlog import UNITS
from planner.errors import PlannerError
from planner.runtime.journal import Journal
from planner.workspace import Workspace, sidecar, write_artefact


def runs_dir(workspace: Workspace) -> Path:
    return workspace.path("runs")


def resolve_run(workspace: Workspace, run: str | None, unstarted: bool = False) -> Path:
    """The journal of run ``run`` (an id, or a path), default the latest run in the workspace.

    ``unstarted`` (for `--resume`): a run whose folder holds no complete journal, because it was
    stopped before the journal was created whole, counts too (as the latest when it was started
    last) and is refused with the one line that says it can be started again.
    """
    base = runs_dir(workspace)
    if run:
        p = Path(run)
        for candidate in (p / "journal.sqlite", p, base / run / "journal.sqlite"):
            if candidate.is_file():
                return candidate
        if unstarted and (base / run).is_dir():
            raise _not_started(base, run)
        raise PlannerError(f"run {run!r}: no journal in {base / run} (runs: {', '.join(_ids(base)) or 'none'})")
    ids = _ids(base)
    stopped = _unstarted_ids(base) if unstarted else []
    if not ids and not stopped:
        if unstarted:
            raise PlannerError(f"{base}: no runs yet, nothing to resume; start one with `planner run`")
        raise PlannerError(f"{base}: no runs yet; run `planner run` first")
    latest = sorted(ids + stopped, key=lambda i: (_created(base / i / "journal.sqlite"), i))[-1]
    if latest in stopped:
        raise _not_started(base, latest)
    return base / latest / "journal.sqlite"


def _not_started(base: Path, run: str) -> PlannerError:
    from planner import locks

    busy = locks.busy(base / run / "journal.lock")
    if busy is not None:
        return PlannerError(f"run {run} is in use by {busy.who()}: it is starting; wait for it to end, or stop it first")
    return PlannerError(f"run {run} was stopped before its journal was complete, so nothing was built: start it "
                        f"again with the same options (`planner run ... --id {run}`)")


def by_start(base: Path) -> list[str]:
    """The run ids in ``base`` from the first started to the last (ties: by id)."""
    return sorted(_ids(base), key=lambda i: (_created(base / i / "journal.sqlite"), i))


def _created(path: Path) -> str:
    """When the run started (the journal's ISO ``created``), '' if unreadable: the latest run is
    the one started last, whatever its id (``--run-id`` names need not sort by time). A run with
    no journal, or a journal without meta, was started when its folder or file was last changed."""
    try:
        with Journal(path, readonly=True) as j:
            created = j.meta().get("created")
        if created:
            return str(created)
    except PlannerError:
        pass
    where = path if path.exists() else path.parent
    try:
        return dt.datetime.fromtimestamp(where.stat().st_mtime).isoformat(timespec="seconds")
    except OSError:
        return ""


def _unstarted_ids(base: Path) -> list[str]:
    """Run folders without a journal (a run stopped before its journal was created whole)."""
    if not base.is_dir():
        return []
    return sorted(p.name for p in base.iterdir()
                  if p.is_dir() and not p.name.startswith(".") and not (p / "journal.sqlite").exists())


def _ids(base: Path) -> list[str]:
    if not base.is_dir():
        return []
    return sorted(p.name for p in base.iterdir() if (p / "journal.sqlite").is_file())


def build_log_columns(journal: Journal) -> dict[str, list]:
    """The run's build log (docs/build-log.md) as columns, one row per part and layer."""
    pl = journal.part_layers()
    layers = journal.layers()
    if len(pl.get("layer", [])) == 0:
        raise PlannerError(f"{journal.path}: the run has no finished layer yet")
    idt_of_layer = dict(zip(layers["layer"].astype(int).tolist(), layers["idt_s"].tolist()))
    layer = pl["layer"].astype(int)
    return {
        "part": [str(p) for p in pl["part"]],
        "layer": layer.tolist(),
        "power_w": pl["power_w"].tolist(),
        "idt_s": [idt_of_layer[k] for k in layer.tolist()],
        "ilt_k": [float("nan") if v is None else float(v) for v in pl["ilt_k"].tolist()],
        "exposure_s": pl["exposure_s"].tolist(),
        "pre_idt_k": [float("nan") if v is None else float(v) for v in pl["pre_idt_k"].tolist()],
        "mode": [str(m) for m in pl["mode"]],
    }


def build_log(journal: Journal):
    """The run's build log as a :class:`planner.artefacts.buildlog.BuildLog` (what `planner fit`
    reads from the exported file)."""
    from planner.artefacts.buildlog import BuildLog

    c = build_log_columns(journal)
    return BuildLog.from_arrays(c["part"], c["layer"], c["power_w"], c["idt_s"], c["ilt_k"], c["exposure_s"],
                                c["pre_idt_k"], c["mode"], source=f"the journal of run {journal.meta().get('run')}")


def build_log_text(journal: Journal) -> str:
    from planner.workspace import csv_text

    text = csv_text(build_log_columns(journal),
                    {"power_w": ".4f", "idt_s": ".4f", "ilt_k": ".4f", "exposure_s": ".6f", "pre_idt_k": ".4f"})
    return text.replace(",nan", ",")  # unmeasured temperatures stay empty


def export_run(workspace: Workspace, run: str | None, out: Path | None) -> dict:
    path = resolve_run(workspace, run)
    with Journal(path, readonly=True) as journal:
        text = build_log_text(journal)
        meta = journal.meta()
    target = out or path.parent / "build_log.csv"
    write_artefact(Path(target), text, sidecar(
        "build log", UNITS, run=meta.get("run"), journal=str(path), format="docs/build-log.md"))
    return {"build_log": str(target), "run": meta.get("run"), "rows": text.count("\n") - 1}
