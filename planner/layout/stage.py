"""The layout stage at its edge: STLs in; ``layout.csv`` + ``layout.json``, the turned STLs and a
sliced workspace out (docs/layout.md).

1. Candidates: per part, its own orientation, ``--orientations N`` over the sphere and the
   ``--rotations FILE`` ones, each turned, given line supports (``--supports lines``), sliced
   and planned alone by the optimize stage's NLP (:mod:`planner.layout.candidate`), as
   independent tasks (:mod:`planner.tasks`), cached in WORK/layout-cache/ by their inputs'
   hash.
2. Ranking: per part by the predicted build time alone (exposure + recoat + planned dwell), then
   the support volume; the Pareto front of the two is marked.
3. The plate: each part's first-ranked candidate placed (:mod:`planner.layout.placement`; if
   they do not fit, each part's smallest footprint) and sliced together. Its scan orders (every
   permutation of up to MAX_PERMUTED_PARTS parts; else the parts that dwell most alone first,
   last, and as given) are ranked by Algorithm 1's switched rule run on the model, the first
   ORDERS_PLANNED of them planned by the NLP, and the shortest planned build kept.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

import planner
from planner.config import Config
from planner.errors import PlannerError
from planner.layout.candidate import FIGURES, CandidateSpec, evaluate
from planner.layout.orientations import Orientation, candidate_orientations, read_rotations
from planner.ocp.stage import OptimizeOptions, plan_table, rule_table
from planner.tasks import Executor, Task, TaskFailure
from planner.thermal.modelfile import ModelFile
from planner.workspace import Workspace, csv_text, sha256_bytes, shown_path, sidecar, write_artefact, write_text_atomic

LAYOUT_CSV = "layout.csv"
CACHE_DIR = "layout-cache"
STL_DIR = "layout"
EXIT_TASK_FAILED = 5
# Scan orders: every permutation is ranked by the switched rule on the model while there are at
# most this many parts (5! = 120 simulations of a few hundredths of a second); the NLP plans the
# first ORDERS_PLANNED of the ranking (one round on the default 2-worker cluster).
MAX_PERMUTED_PARTS = 5
ORDERS_PLANNED = 2
COLUMNS = ("part", "candidate", "origin", "up_x", "up_y", "up_z", "status", "rank", "pareto", "chosen",
           *FIGURES, "message")


@dataclass(frozen=True)
class LayoutOptions:
    orientations: int = 24
    rotations_file: Path | None = None
    spacing_mm: float = 5.0
    supports: str = "none"  # "none" or "lines"
    units: str | None = None
    scheduler: str | None = None
    workers: int | None = None  # None: a local cluster sized to the cores; 0: serial in this process


def run_layout(paths: list[Path], workspace: Workspace, cfg: Config, config_source: str, model: ModelFile,
               opts: OptimizeOptions, lopts: LayoutOptions, progress=lambda info: None,
               notify=lambda msg: None) -> dict:
    from planner.interrupts import Watch

    with Watch("layout", kept="no layout written; the finished candidates are cached in "
               f"{workspace.path(CACHE_DIR)}") as watch:
        return _layout(paths, workspace, cfg, config_source, model, opts, lopts, progress, notify, watch)


def _layout(paths, workspace, cfg, config_source, model, opts, lopts, progress, notify, watch) -> dict:
    from planner.slicing.mesh import load_part
    from planner.slicing.stage import PartSpec, unique_ids

    t_start = time.perf_counter()
    if not paths:
        raise PlannerError("no part given: planner layout PART.stl [MORE.stl ...]")
    if lopts.supports not in ("none", "lines"):
        raise PlannerError(f"--supports {lopts.supports}: expected 'none' or 'lines' (generated line supports)")
    if not lopts.spacing_mm >= 0 or not np.isfinite(lopts.spacing_mm):
        raise PlannerError(f"--spacing {lopts.spacing_mm:g}: expected a distance >= 0 mm")
    user: list[Orientation] = read_rotations(lopts.rotations_file) if lopts.rotations_file else []
    orientations = candidate_orientations(lopts.orientations, user)
    ids = unique_ids([PartSpec(Path(p)) for p in paths])
    files = {}
    for path, pid in zip(paths, ids):
        path = Path(path)
        if not path.is_file():
            raise PlannerError(f"{path}: file not found" if not path.exists() else f"{path}: not a file")
        part = load_part(path, pid, lopts.units, (0.0, 0.0), cfg.slicing.max_memory_fraction,
                         cfg.machine.plate_size_mm)  # the file's problems, said here once, not by each candidate
        for note in part.notes:
            notify(f"{path}: {note}")
        data = path.read_bytes()
        files[pid] = (path, data, sha256_bytes(data))
    # No wall-clock limit on the layout's solves (IPOPT's iteration limit bounds them): one would
    # make the result depend on the machine's load (docs/layout.md, "Running on Dask").
    opts = replace(opts, time_limit_s=None)
    unknown = sorted(p for p in opts.t_ref_k if p and p not in ids)
    if unknown:
        raise PlannerError(f"--t-ref {unknown[0]}=...: no part {unknown[0]!r} to lay out (parts: {', '.join(ids)})")
    # each candidate is planned alone, with its own T_ref (and its cache key holds no other part's)
    own = {pid: replace(opts, t_ref_k={k: v for k, v in opts.t_ref_k.items() if k in ("", pid)}) for pid in ids}
    specs = [CandidateSpec(pid, k, files[pid][0].name, files[pid][2], files[pid][1], lopts.units, o, lopts.supports,
                           cfg, model, own[pid])
             for pid in ids for k, o in enumerate(orientations)]

    cache = workspace.ensure().path(CACHE_DIR)
    keys = [s.cache_key() for s in specs]
    results: list = [_cached(cache / f"{k}.json") for k in keys]
    todo = [i for i, r in enumerate(results) if r is None]
    notify(f"layout: {len(ids)} part(s) x {len(orientations)} orientations = {len(specs)} candidates; "
           f"{len(specs) - len(todo)} cached, {len(todo)} to evaluate")
    executor = Executor(lopts.scheduler, lopts.workers)
    with executor:
        if todo:
            notify(f"layout: evaluating on {executor.describe()}")

        def keep(j: int, result) -> None:
            if not isinstance(result, TaskFailure):
                write_text_atomic(cache / f"{keys[todo[j]]}.json", json.dumps(result) + "\n")

        fresh = executor.run([Task(specs[i].label, evaluate, (specs[i],)) for i in todo], keep, progress)
        for i, r in zip(todo, fresh):
            results[i] = r
        failed = [r for r in results if isinstance(r, TaskFailure)]
        if failed:
            for f in failed:
                notify(f.line())
            raise PlannerError(f"layout: {len(failed)} of {len(specs)} candidates failed ({failed[0].line()}); the "
                               f"{len(specs) - len(failed)} finished are cached in {cache}, a rerun evaluates only "
                               "the rest; no layout written", exit_code=EXIT_TASK_FAILED)
        table = _ranked(specs, results)
        chosen = _choose(ids, table, files, cfg.machine.plate_size_mm)
        places, chosen = _placed(ids, table, chosen, cfg, lopts)
        parts = _plate_parts(ids, specs, chosen, places, files, lopts, cfg)
        plate_table = _plate_table(parts, cfg)
        orders, rule = _ranked_orders(_orders(ids, table, chosen), plate_table, cfg, model, opts)
        planned = _plan_orders(workspace, plate_table, orders[:ORDERS_PLANNED], cfg, model, opts, executor, progress)
        plate_results = planned + [None] * (len(orders) - len(planned))
    best = min(range(len(planned)), key=lambda k: (planned[k]["build_time_h"], k))
    for row in table:
        row["chosen"] = row["candidate"] == chosen[row["part"]] if row["status"] == "ok" else False

    watch.check(watch.kept)
    written = _write(workspace, cfg, config_source, model, opts, lopts, ids, specs, table, chosen, places, parts,
                     orders, rule, plate_results, best, files, executor.describe(), len(specs) - len(todo),
                     time.perf_counter() - t_start, notify)
    watch.check("layout.csv, layout.json, the turned STLs and layers.csv written whole before it")
    return written


def _cached(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError, OSError):
        return None  # a cache entry half-written by a killed run, or none: evaluated again


def _ranked(specs: list[CandidateSpec], results: list[dict]) -> list[dict]:
    rows = []
    for s, r in zip(specs, results):
        up = s.orientation.up
        row = {"part": s.part_id, "candidate": s.index, "origin": s.orientation.origin, "up_x": float(up[0]),
               "up_y": float(up[1]), "up_z": float(up[2]), "status": r["status"], "rank": None, "pareto": False,
               "chosen": False, **{k: r.get(k) for k in FIGURES}, "message": r.get("message", ""),
               "_footprint": np.asarray(r["footprint"], float), "_rotation": s.orientation.rotation,
               "_evaluate_s": r.get("evaluate_s")}
        rows.append(row)
    for pid in dict.fromkeys(s.part_id for s in specs):
        ok = [r for r in rows if r["part"] == pid and r["status"] == "ok"]
        for rank, r in enumerate(sorted(ok, key=lambda r: (r["build_time_h"], r["support_volume_mm3"],
                                                            r["candidate"])), 1):
            r["rank"] = rank
        for r in ok:
            r["pareto"] = not any(
                o["build_time_h"] <= r["build_time_h"] and o["support_volume_mm3"] <= r["support_volume_mm3"]
                and (o["build_time_h"] < r["build_time_h"] or o["support_volume_mm3"] < r["support_volume_mm3"])
                for o in ok)
    return rows


def _choose(ids: list[str], table: list[dict], files: dict, plate_mm: float) -> dict[str, int]:
    chosen = {}
    for pid in ids:
        mine = [r for r in table if r["part"] == pid]
        ok = [r for r in mine if r["status"] == "ok"]
        if not ok:
            path = files[pid][0]
            if all(r["status"] == "too large" for r in mine):
                raise PlannerError(f"{path}: part {pid} is larger than the {plate_mm:g} mm plate (machine.plate_size_mm) "
                                   f"in every one of its {len(mine)} orientations (the smallest: "
                                   f"{_smallest(mine)}); a larger plate or a smaller part")
            first = next(r for r in mine if r["status"] != "ok" and r["status"] != "too large")
            raise PlannerError(f"{path}: no candidate orientation of part {pid} could be planned (candidate "
                               f"{first['candidate']}: {first['message']})")
        chosen[pid] = next(r["candidate"] for r in ok if r["rank"] == 1)
    return chosen


def _smallest(rows: list[dict]) -> str:
    r = min(rows, key=lambda r: max(r["footprint_x_mm"], r["footprint_y_mm"]))
    return f"{r['footprint_x_mm']:.1f} x {r['footprint_y_mm']:.1f} mm"


def _row(table, pid, k) -> dict:
    return next(r for r in table if r["part"] == pid and r["candidate"] == k)


def _placed(ids, table, chosen, cfg: Config, lopts: LayoutOptions):
    """Places of the chosen candidates; if they do not fit, of each part's smallest footprint."""
    from planner.layout.placement import place

    plate = cfg.machine.plate_size_mm
    try:
        return place({p: _row(table, p, chosen[p])["_footprint"] for p in ids}, plate, lopts.spacing_mm), chosen
    except PlannerError as first:
        small = {p: min((r for r in table if r["part"] == p and r["status"] == "ok"),
                        key=lambda r: (r["footprint_mm2"], r["rank"]))["candidate"] for p in ids}
        if small == chosen:
            raise
        try:
            return place({p: _row(table, p, small[p])["_footprint"] for p in ids}, plate, lopts.spacing_mm), small
        except PlannerError:
            raise first from None


def _turn_z(angle_deg: float) -> np.ndarray:
    from planner.layout.placement import turn

    m = np.eye(3)
    m[:2, :2] = turn(np.eye(2), angle_deg).T
    return m


def _plate_parts(ids, specs, chosen, places, files, lopts: LayoutOptions, cfg: Config) -> dict:
    """The chosen candidates turned and moved to their places: {part: (Part, rotation (3, 3),
    translation (3,) [mm], supports solid or None)}, x_build = rotation @ x_file + translation."""
    import tempfile

    from planner.slicing.mesh import load_part, moved, rotated

    out = {}
    for pid, pl in zip(ids, places):
        path, data, _ = files[pid]
        spec = next(s for s in specs if s.part_id == pid and s.index == chosen[pid])
        with tempfile.TemporaryDirectory(prefix="planner-layout-") as tmp:
            p = Path(tmp) / path.name
            p.write_bytes(data)
            part = load_part(p, pid, lopts.units, (0.0, 0.0), cfg.slicing.max_memory_fraction,
                             cfg.machine.plate_size_mm)
        part = replace(part, source=path)
        rot = _turn_z(pl.angle_deg) @ spec.orientation.rotation
        turned = rotated(part, rot)
        c = turned.bounds_mm[:, :2].mean(axis=0)
        turned = moved(turned, pl.centre_mm[0] - c[0], pl.centre_mm[1] - c[1])
        # load_part: x = s x_file + t0; rotated: rot (x - centre) + its shift; moved: + (dx, dy, 0)
        t = rot @ (np.array(part.translation_mm) - part.bounds_mm.mean(axis=0)) + np.array(turned.translation_mm)
        supports = None
        if lopts.supports == "lines":
            from planner.slicing.supports import line_supports

            s = cfg.supports
            supports = line_supports(turned.solid, s.wall_mm, s.gap_mm, s.overhang_deg, s.edge_gap_mm)
            supports = None if supports.is_empty() else supports
        out[pid] = (turned, rot, t, supports)
    return out


def _orders(ids, table, chosen) -> list[tuple[str, ...]]:
    """Scan orders to compare: the parts that dwell most alone first, then last, then as given,
    then (up to MAX_PERMUTED_PARTS parts) every other permutation."""
    import itertools

    if len(ids) == 1:
        return [tuple(ids)]
    dwell = {p: _row(table, p, chosen[p])["total_idt_min"] for p in ids}
    first = tuple(sorted(ids, key=lambda p: (-dwell[p], ids.index(p))))
    every = itertools.permutations(ids) if len(ids) <= MAX_PERMUTED_PARTS else ()
    return list(dict.fromkeys([first, first[::-1], tuple(ids), *every]))


def _ranked_orders(orders, table, cfg, model, opts) -> tuple[list[tuple[str, ...]], list[dict]]:
    """The scan orders by the switched rule's build time on the model (ties: as listed), and
    the rule's figures of each (:func:`planner.ocp.stage.rule_table`)."""
    rule = [rule_table(table, model, cfg, replace(opts, order=o)) for o in orders]
    ranking = sorted(range(len(orders)), key=lambda k: (rule[k]["build_time_h"], k))
    return [orders[k] for k in ranking], [rule[k] for k in ranking]


def plan_order(table, model: ModelFile, cfg: Config, opts: OptimizeOptions) -> dict:
    """The plate's plan in one scan order (a task): plan_table's figures."""
    return plan_table(table, model, cfg, opts)


def _plate_key(table, model: ModelFile, cfg: Config, opts: OptimizeOptions) -> str:
    """SHA-256 of a plate plan's inputs: the layer table, the model, the config, the options."""
    import hashlib

    body = json.dumps({"planner": planner.__version__, "table": table.to_csv_text(), "model": model.data,
                       "config": cfg.to_dict(), "options": repr(opts)}, sort_keys=True, default=str)
    return hashlib.sha256(body.encode()).hexdigest()


def _plate_table(parts, cfg: Config):
    """The layer table of the placed parts sliced together."""
    from planner.slicing.slicer import slice_plate

    supports = {pid: v[3] for pid, v in parts.items() if v[3] is not None}
    return slice_plate([v[0] for v in parts.values()], cfg, supports).table


def _plan_orders(workspace, table, orders, cfg, model, opts, executor: Executor, progress) -> list[dict]:
    cache = workspace.path(CACHE_DIR)
    keys = [_plate_key(table, model, cfg, replace(opts, order=o)) for o in orders]
    out = [_cached(cache / f"plate-{k}.json") for k in keys]
    todo = [i for i, r in enumerate(out) if r is None]
    tasks = [Task(f"the plate in scan order {','.join(orders[i])}", plan_order,
                  (table, model, cfg, replace(opts, order=orders[i]))) for i in todo]

    def keep(j: int, result) -> None:
        if not isinstance(result, TaskFailure):
            write_text_atomic(cache / f"plate-{keys[todo[j]]}.json", json.dumps(result) + "\n")

    for i, r in zip(todo, executor.run(tasks, keep, progress)):
        out[i] = r
    failed = [r for r in out if isinstance(r, TaskFailure)]
    if len(failed) == len(out):
        raise PlannerError(f"layout: the plate of the chosen candidates could not be planned ({failed[0].line()}); "
                           "no layout written", exit_code=EXIT_TASK_FAILED)
    return [r if not isinstance(r, TaskFailure) else {"build_time_h": float("inf"), "failed": r.message} for r in out]


def _write(workspace, cfg, config_source, model, opts, lopts, ids, specs, table, chosen, places, parts, orders,
           rule, plate_results, best, files, where, cached, seconds, notify) -> dict:
    import trimesh

    from planner.slicing.stage import PartSpec, run_slice
    from planner.workspace import atomic_files

    stl_dir = workspace.path(STL_DIR)
    stls = {}
    for pid in ids:
        part = parts[pid][0]
        mesh = part.solid.to_mesh()
        target = stl_dir / f"{pid}.stl"
        with atomic_files(target) as (tmp,):
            trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts),
                            process=False).export(tmp, file_type="stl")
        stls[pid] = target
    order = orders[best]
    sliced = run_slice([PartSpec(stls[p], p, place="keep") for p in order], workspace, cfg, config_source,
                       supports=lopts.supports, units="mm", notify=notify)

    columns = {c: [_cell(r[c]) for r in table] for c in COLUMNS}
    units = {"part": "text (part id)", "candidate": "1 (number among the part's, from 0: the file's own)",
             "origin": "text: file, sphere (the lattice) or user:LINE (--rotations)",
             "up_x": "1 (the part's direction, in its file's frame, that points up)", "up_y": "1", "up_z": "1",
             "status": "text: ok, too large, not planned", "rank": "1 (by build time alone, then support volume)",
             "pareto": "true/false (not dominated in build time and support volume)",
             "chosen": "true/false (on the plate)", **FIGURES, "message": "text"}
    layout_parts = []
    for pid, pl in zip(ids, places):
        _, rot, t, _ = parts[pid]
        row = _row(table, pid, chosen[pid])
        layout_parts.append({
            "part": pid, "file": str(files[pid][0]), "file_resolved": str(files[pid][0].resolve()),
            "sha256": files[pid][2], "candidate": chosen[pid], "origin": row["origin"],
            "rotation": rot.tolist(), "translation_mm": [float(v) for v in t],
            "scale_to_mm": parts[pid][0].scale_to_mm,
            "turn_about_z_deg": pl.angle_deg, "centre_mm": list(pl.centre_mm), "order": order.index(pid) + 1,
            "footprint_mm": (row["_footprint"] @ _turn_z(pl.angle_deg)[:2, :2].T + np.array(pl.centre_mm)).tolist(),
            "stl": shown_path(stls[pid], workspace.root), "build_time_alone_h": row["build_time_h"],
            "support_volume_mm3": row["support_volume_mm3"], "total_idt_min_alone": row["total_idt_min"],
        })
    plate = plate_results[best]
    on_plate = {q["part"]: q for q in plate["parts"]}
    for lp in layout_parts:
        q = on_plate[lp["part"]]
        lp.update(plate_layers_tracked=q["layers_tracked"], plate_layers_within_1pct=q["layers_within_1pct"],
                  plate_layers_outside_cold_at_p_high=q["layers_outside_cold_at_p_high"],
                  plate_max_tracking_error_pct=q["max_tracking_error_pct"])
    summary = {
        "layout_csv": str(workspace.path(LAYOUT_CSV)), "candidates": len(specs), "cached": cached,
        "evaluated": len(specs) - cached, "where": where, "plate_size_mm": cfg.machine.plate_size_mm,
        "spacing_mm": lopts.spacing_mm, "order": list(order), "build_time_h": plate["build_time_h"],
        "total_idt_min": plate["total_idt_min"], "energy_kj": plate["energy_kj"],
        "layers_outside_1pct": plate["layers_outside_1pct"], "plan_status": plate["plan_status"],
        "sequential_build_time_h": float(sum(p["build_time_alone_h"] for p in layout_parts)),
        "orders": [{"order": list(o), "planned": r is not None,
                    "build_time_h": None if r is None or "failed" in r else r["build_time_h"],
                    "total_idt_min": None if r is None else r.get("total_idt_min"),
                    "rule_build_time_h": q["build_time_h"], "rule_total_idt_min": q["total_idt_min"],
                    **({"failed": r["failed"]} if r is not None and "failed" in r else {})}
                   for o, r, q in zip(orders, plate_results, rule)],
        "parts": layout_parts, "layers_csv": sliced["layers_csv"], "seconds": seconds,
    }
    meta = sidecar("layout", units, columns={c: units[c] for c in COLUMNS}, config_source=config_source,
                   config=cfg.to_dict(), inputs=[{"part": p, "file": str(files[p][0]), "sha256": files[p][2]}
                                                 for p in ids],
                   model=shown_path(model.source, workspace.root),
                   options={"orientations": lopts.orientations, "rotations_file": None if lopts.rotations_file is None
                            else str(lopts.rotations_file), "spacing_mm": lopts.spacing_mm,
                            "supports": lopts.supports, "t_ref_k": opts.t_ref_k},
                   layout={k: v for k, v in summary.items() if k not in ("layout_csv", "seconds", "where", "cached",
                                                                          "evaluated", "layers_csv")})
    write_artefact(workspace.path(LAYOUT_CSV), csv_text(columns), meta)
    return summary


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    return v
