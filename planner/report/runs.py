"""What the report reads: one run's per-layer arrays of one part, and the area's sections.

A run is read from its journal (``runs/<id>/journal.sqlite``); the cross-section area comes
from the layer table of the run's own workspace (``<workspace>/layers.csv``, the folder that
holds ``runs/``), and only if that table is still the one the run was made with (its SHA-256
is in the journal's meta): a table sliced again since would put the wrong area under the run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.errors import PlannerError
from planner.runtime.journal import Journal
from planner.runtime.metrics import run_metrics

DIVERGING, CONVERGING, CONSTANT = "diverging", "converging", "constant"

MODE_NAMES = {
    "closed-loop": "switched heating/cooling",
    "heating-only": "heating only",
    "uncontrolled": "uncontrolled",
    "static-idt": "static dwell",
    "open-loop": "open loop (plan)",
    "excite": "PRBS excitation",
}


@dataclass(frozen=True)
class PartRun:
    """One part of one run; arrays of shape (n,) over the part's journaled layers, in order.

    ilt_k [K]: measured just before the layer's exposure (NaN where unreadable);
    pre_idt_k [K]: after the layer's recoat, before its dwell; idt_s [s]: the plate's dwell
    after this layer's recoat; energy_j [J]: part at its power plus its supports;
    area_mm2, support_area_mm2 [mm^2]: from the run's layer table, None if it is not the one
    the run was made with (``area_note`` says why).
    """

    run: str
    mode: str
    part: str
    journal: Path
    finished: bool
    t_ref_k: float
    power_min_w: float
    power_max_w: float
    static_idt_s: float
    layer: np.ndarray
    power_w: np.ndarray
    ilt_k: np.ndarray
    pre_idt_k: np.ndarray
    energy_j: np.ndarray
    exposure_s: np.ndarray
    part_mode: np.ndarray
    idt_s: np.ndarray
    area_mm2: np.ndarray | None
    support_area_mm2: np.ndarray | None
    area_note: str = ""
    plate_idt_s: float = 0.0  # all dwell of the plate [s] (more than this part's if it ends earlier)

    @property
    def label(self) -> str:
        """Legend text: the run id and what kind of run it is."""
        kind = MODE_NAMES.get(self.mode, self.mode)
        if self.mode == "static-idt":
            kind += f" {self.static_idt_s:g} s"
        norm = self.run.replace("-", " ").replace("_", " ").lower()
        return self.run if norm == kind.lower() else f"{self.run}: {kind}"

    @property
    def support_energy_j(self) -> np.ndarray:
        """Energy on the supports [J]: the journal's energy less the part's P * tau_e."""
        return np.maximum(self.energy_j - self.power_w * self.exposure_s, 0.0)


@dataclass(frozen=True)
class Run:
    """A run's journal, read once: meta, the metrics of ``run_metrics`` and its parts."""

    run: str
    mode: str
    journal: Path
    meta: dict
    metrics: dict
    plate_layers: dict[str, np.ndarray]
    parts: dict[str, PartRun] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    policy: dict[int, dict] = field(default_factory=dict)  # layer -> the policy's record (MPC runs)


def run_workspace(journal_path: Path) -> Path:
    """The workspace that holds a journal ``<ws>/runs/<id>/journal.sqlite``."""
    return Path(journal_path).resolve().parent.parent.parent


def load_run(journal_path: Path, table_cache: dict | None = None) -> Run:
    """Read a run journal (and its layer table's areas) for the report."""
    from planner.artefacts.layers import LayerTable
    from planner.workspace import sha256_file

    table_cache = {} if table_cache is None else table_cache
    with Journal(journal_path, readonly=True) as journal:
        meta = journal.meta()
        metrics = run_metrics(journal)
        plate = journal.layers()
        per_part = {p: journal.part_layers(p) for p in meta.get("parts", [])}
        policy = journal.policy_layers()
    run_id = str(meta.get("run", Path(journal_path).parent.name))
    notes = []
    table, why = None, ""
    layers_csv = run_workspace(journal_path) / "layers.csv"
    key = str(layers_csv)
    if key not in table_cache:
        ok = layers_csv.is_file()
        table_cache[key] = (sha256_file(layers_csv), LayerTable.from_csv(layers_csv)) if ok else (None, None)
    sha, cached = table_cache[key]
    if cached is None:
        why = f"no layer table at {layers_csv}"
    elif sha != meta.get("layers_sha256"):
        why = f"{layers_csv} was sliced again after run {run_id}; its areas are not the run's"
    else:
        table = cached
    if why:
        notes.append(f"run {run_id}: area and transitions left out ({why})")
    idt_of = dict(zip(plate.get("layer", np.zeros(0)).astype(int).tolist(), plate.get("idt_s", np.zeros(0)).tolist()))
    parts = {}
    for part, pl in per_part.items():
        if len(pl.get("layer", [])) == 0:
            continue
        layer = pl["layer"].astype(np.int64)
        area = support = None
        if table is not None and part in table.parts:
            t = table.of_part(part)
            pos = {int(k): i for i, k in enumerate(t.layer)}
            idx = np.array([pos.get(int(k), -1) for k in layer])
            if np.all(idx >= 0):
                area, support = t.area_mm2[idx], t.support_area_mm2[idx]
        parts[part] = PartRun(
            run=run_id, mode=str(meta.get("mode", "")), part=part, journal=Path(journal_path),
            finished=bool(meta.get("finished", False)), t_ref_k=float(meta["t_ref_k"][part]),
            power_min_w=float(meta["power_min_w"]), power_max_w=float(meta["power_max_w"]),
            static_idt_s=float(meta.get("static_idt_s") or 0.0),
            layer=layer, power_w=pl["power_w"], ilt_k=pl["ilt_k"], pre_idt_k=pl["pre_idt_k"],
            energy_j=pl["energy_j"], exposure_s=pl["exposure_s"], part_mode=pl["mode"].astype(object),
            idt_s=np.array([idt_of[int(k)] for k in layer]), area_mm2=area, support_area_mm2=support,
            area_note=why, plate_idt_s=float(np.sum(plate["idt_s"])) if len(plate.get("idt_s", [])) else 0.0,
        )
    if not parts:
        notes.append(f"run {run_id}: no finished layer yet")
    return Run(run_id, str(meta.get("mode", "")), Path(journal_path), meta, metrics, plate, parts, tuple(notes), policy)


@dataclass(frozen=True)
class Sections:
    """The area profile cut where d(area)/d(layer) changes sign.

    first, last: layer numbers of each section (neighbours share the extremum layer);
    kind: DIVERGING (area grows), CONVERGING or CONSTANT; transitions: the extremum layers.
    """

    first: np.ndarray
    last: np.ndarray
    kind: tuple[str, ...]

    @property
    def transitions(self) -> np.ndarray:
        return self.first[1:]


def sections(layer: np.ndarray, area_mm2: np.ndarray, min_layers: int | None = None,
             rel_tol: float = 1e-6) -> Sections:
    """Diverging/converging sections of an area profile (layers in order, contiguous).

    Steps of |dA| <= rel_tol * max A count as flat and keep the trend before them (a plateau of
    one or two equal layers at an extremum is not a section of its own). A trend shorter than
    ``min_layers`` (default max(3, n/100)) is noise of the slicer and joins the one before, so
    only real changes of the geometry are marked.
    """
    layer = np.asarray(layer, dtype=np.int64)
    a = np.asarray(area_mm2, dtype=float)
    n = a.size
    if n < 2:
        return Sections(layer[:1], layer[-1:], (CONSTANT,) * min(n, 1))
    min_layers = max(3, n // 100) if min_layers is None else int(min_layers)
    d = np.diff(a)
    s = np.sign(d) * (np.abs(d) > rel_tol * max(float(np.nanmax(np.abs(a))), 1e-300))
    nz = np.nonzero(s)[0]
    if nz.size == 0:
        return Sections(layer[:1], layer[-1:], (CONSTANT,))
    # zeros take the trend before them (leading zeros the first trend)
    idx = np.maximum.accumulate(np.where(s != 0, np.arange(s.size), nz[0]))
    s = s[idx]
    starts = np.concatenate([[0], np.nonzero(s[1:] != s[:-1])[0] + 1])
    ends = np.concatenate([starts[1:], [s.size]])
    runs = [[int(b), int(e), int(s[b])] for b, e in zip(starts, ends)]
    merged: list[list[int]] = []
    for r in runs:
        if merged and (r[1] - r[0] < min_layers or r[2] == merged[-1][2]):
            merged[-1][1] = r[1]  # too short to be a section: part of the one before
        else:
            merged.append(r)
    # a short first trend joins the next
    if len(merged) > 1 and merged[0][1] - merged[0][0] < min_layers:
        merged[1][0] = merged[0][0]
        merged.pop(0)
    # equal neighbours after the merges become one
    out: list[list[int]] = []
    for r in merged:
        if out and r[2] == out[-1][2]:
            out[-1][1] = r[1]
        else:
            out.append(r)
    kind = tuple(DIVERGING if r[2] > 0 else CONVERGING for r in out)
    # diff index i spans layer[i] -> layer[i + 1]: a section of diffs [b, e) covers layers b..e.
    # A boundary found after merging noise sits where the last flicker ended; the extremum of
    # the area within min_layers of it is the transition.
    bounds = [r[0] for r in out[1:]]
    for j, b in enumerate(bounds):
        lo, hi = max(out[j][0], b - min_layers), min(out[j + 1][1], b + min_layers)
        window = a[lo:hi + 1]
        bounds[j] = lo + int(np.argmax(window) if out[j][2] > 0 else np.argmin(window))
    first = np.array([layer[0]] + [layer[b] for b in bounds])
    last = np.array([layer[b] for b in bounds] + [layer[-1]])
    return Sections(first, last, kind)


def resolve_runs(workspace, runs: list[str] | None, all_runs: bool) -> list[Path]:
    """Journals to report: the runs given, every run (``all_runs``), else the latest run."""
    from planner.runtime.export import _ids, resolve_run, runs_dir

    if runs and all_runs:
        raise PlannerError("give run ids or --all, not both")
    if all_runs:
        ids = _ids(runs_dir(workspace))
        if not ids:
            raise PlannerError(f"{runs_dir(workspace)}: no runs yet; run `planner run` first")
        paths = [runs_dir(workspace) / i / "journal.sqlite" for i in ids]
    elif runs:
        paths = [resolve_run(workspace, r) for r in runs]
    else:
        paths = [resolve_run(workspace, None)]
    seen, out = set(), []
    for p in paths:
        key = Path(p).resolve()
        if key not in seen:
            seen.add(key)
            out.append(Path(p))
    return out
