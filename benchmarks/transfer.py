"""Issue 14's acceptance: does the planning model transfer to parts, powers and dwells it was not fitted on?

    .venv/bin/python benchmarks/transfer.py                   # 86 jobs, ~8 min on 2 busy cores; writes docs/model-transfer.md
    .venv/bin/python benchmarks/transfer.py --quick           # totem + pyramid, two cases: ~2 min, doc untouched
    .venv/bin/python benchmarks/transfer.py --study           # also `planner study control --seeds 5` (~16 min per part)
    .venv/bin/python benchmarks/transfer.py --work planner-work/transfer --keep
    .venv/bin/python benchmarks/transfer.py --from-results planner-work/transfer/results.json   # re-render only

Every build runs through the real CLI (``planner slice/run/export/predict/optimize/fit --json``, one
subprocess each) on the virtual machine with its synthetic camera, seed 0, each in its own workspace
under ``--work`` (default: a temporary folder, removed at the end unless ``--keep``/``--study``):

1. Forward prediction of static builds. Every part x case (150 W at static dwell 5, 15, 30 s; 140 W
   and 200 W at 15 s): ``[process] power_nominal_w`` in the workspace's config.toml, ``planner run
   --static-idt S``, ``planner export``, then ``planner predict --power P --idt S`` with the shipped
   model (no model.json in the workspace). Over the layers after the 100-layer buffer that have a
   camera reading: MAPE = 100/N sum |T - T_hat| / T (kelvin), max |T_hat - T|, bias mean(T_hat - T).
   Acceptance: MAPE <= 2 % and max error <= 30 K on each.
2. The plan open loop (totem, pyramid, sphere): ``planner optimize --t-ref T``, ``planner run
   --open-loop``. From the exported build log: of the layers > 100 whose power is below P_high, the
   share within 1 % of T_ref (>= 70 %); the plan's total dwell against the closed loop's without a
   plan (item 3): within 10 %.
3. Closed loop with the plan in the workspace (feed-forward) and without (a workspace with the same
   layers.csv and no plan.csv/plan.json), every part: layers within 1 %, total dwell, max ILT (buffer
   included). Acceptance: with the plan no fewer layers within 1 % and no more dwell; the totem's max
   ILT at most 3 % above T_ref.
4. A machine the model does not share: ``[virtual] powder_diffusivity_m2_per_s`` x3 and
   ``absorptivity`` x0.8 (defaults read from ``planner config show``), recalibrated from its own
   calibration builds (totem and support coupon, 150 W, static 15 s; ``planner fit`` of both, as
   ``python -m planner.tools.make_default_model`` does for the shipped model), then item 1 again
   with that model: MAPE <= 3 %. The shipped model's MAPE on that machine is shown beside it.
5. ``--study``: ``planner study control PART --seeds 5`` on the totem and the pyramid; its table path.

Independent builds run in a process pool (``--workers``, default 2). The tables are printed and
written between the markers of docs/model-transfer.md (the rest of the file is kept). A benchmark
prints and records; it asserts nothing.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import datetime as dt
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from measure import cpu_model  # benchmarks/measure.py

ROOT = Path(__file__).resolve().parents[1]
STL = ROOT / "examples" / "stl"
DOC = ROOT / "docs" / "model-transfer.md"
BEGIN = "<!-- benchmarks/transfer.py: measured tables, begin (generated; edit the script, not this) -->"
END = "<!-- benchmarks/transfer.py: measured tables, end -->"

# key: (STL, --supports, T_ref [C], label)
PARTS = {
    "totem": ("totem.stl", "none", 650.0, "totem"),
    "pyramid": ("inverted_pyramid.stl", "none", 620.0, "inverted pyramid"),
    "pyramid_sup": ("inverted_pyramid.stl", "lines", 620.0, "inverted pyramid, line supports"),
    "sphere": ("sphere_bores.stl", "none", 650.0, "sphere with bores"),
    "bracket": ("bracket.stl", "none", 620.0, "bracket"),
}
# Real-world meshes nobody chose for this model (../shared/meshes, when it is beside the checkout):
# forward prediction only (items 1 and 4), in tables of their own, not counted in the acceptance.
# key: (file, --units, T_ref [C] (only --t-ref of predict: ILT is not tracked), label)
MESH_DIR = ROOT.parent / "shared" / "meshes"
MESHES = {
    "frameguide": ("pyslm_frameGuide.stl", "mm", 650.0, "PySLM's frameGuide"),
    "featuretype": ("trimesh_featuretype.STL", "in", 650.0, "trimesh's featuretype (inches)"),
}
CASES = [(150.0, 5.0), (150.0, 15.0), (150.0, 30.0), (140.0, 15.0), (200.0, 15.0)]  # (power W, static dwell s)
CALIBRATION_CASE = (150.0, 15.0)  # the shipped model's fit: totem and coupon, 150 W, 15 s, seed 0
COUPON_STL = "support_coupon.stl"  # the second calibration build: it identifies the path through supports
OPEN_LOOP_PARTS = ("totem", "pyramid", "sphere")
STUDY_PARTS = ("totem", "pyramid")
BUFFER_LAYERS = 100
WITHIN = 0.01  # "within 1 %": |T - T_ref| / T_ref <= 0.01, kelvin (planner/runtime/metrics.py)

# Acceptance (issue 14)
FWD_MAPE_PCT, FWD_MAX_K = 2.0, 30.0
OL_SHARE_PCT, OL_DWELL_REL = 70.0, 0.10
CL_TOTEM_OVERSHOOT_PCT = 3.0
MISMATCH_MAPE_PCT = 3.0
DIFFUSIVITY_FACTOR, ABSORPTIVITY_FACTOR = 3.0, 0.8

# numpy's BLAS threads only contend on a 2-core machine running two builds at once.
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


# ---------------------------------------------------------------------------------------------
# The CLI, one subprocess per command


def _planner_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "planner"
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c", "import sys; from planner.cli import main; sys.argv[0] = 'planner'; main()"]


PLANNER = _planner_cmd()


class CommandFailed(RuntimeError):
    pass


def planner(work: Path, *args: str) -> dict:
    """``planner ARGS --work WORK --json``; the JSON object it prints."""
    cmd = [*PLANNER, *args, "--work", str(work), "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, cwd=ROOT)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no stderr)"])[-1]
        raise CommandFailed(f"`planner {' '.join(args)}` (work {work}) exit {proc.returncode}: {tail}")
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    return json.loads(lines[-1]) if lines else {}


def write_config(work: Path, power_w: float | None = None, virtual: dict | None = None) -> None:
    work.mkdir(parents=True, exist_ok=True)
    text = []
    if power_w is not None:
        text += ["[process]", f"power_nominal_w = {power_w!r}", ""]
    if virtual:
        text += ["[virtual]"] + [f"{k} = {v!r}" for k, v in virtual.items()] + [""]
    if text:
        (work / "config.toml").write_text("\n".join(text), encoding="utf-8")


def slice_part(work: Path, key: str) -> dict:
    if key in MESHES:
        name, units, _, _ = MESHES[key]
        return planner(work, "slice", str(MESH_DIR / name), "--units", units)
    stl, supports, _, _ = PARTS[key]
    return planner(work, "slice", str(STL / stl), "--supports", supports)


def label(key: str) -> str:
    return (MESHES.get(key) or PARTS[key])[3]


def t_ref_arg(key: str) -> str:
    return f"{(MESHES.get(key) or PARTS[key])[2]:g}C"


def t_ref_k(key: str) -> float:
    return PARTS[key][2] + 273.15


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _num(text: str | None) -> float:
    if text is None or text.strip() == "":
        return math.nan
    return float(text)


# ---------------------------------------------------------------------------------------------
# Jobs (run in the pool: module-level functions, plain-data arguments and results)


def forward_build(work: Path, key: str, power_w: float, idt_s: float, virtual: dict | None,
                  predict_default: bool) -> dict:
    """Item 1 / 4: one static build, exported; with ``predict_default`` also the shipped model's
    prediction of it and the scores."""
    t0 = time.perf_counter()
    write_config(work, power_w, virtual)
    slice_part(work, key)
    run = planner(work, "run", "--static-idt", f"{idt_s:g}", "--seed", "0", "--id", "static")
    log = planner(work, "export", "static")
    out = {"work": str(work), "build_log": log["build_log"], "run_finished": run["finished"],
           "build_time_h": run["build_time_h"]}
    if predict_default:
        out["default"] = predict_and_score(work, key, power_w, idt_s, None, log["build_log"])
    out["wall_s"] = time.perf_counter() - t0
    return out


def predict_and_score(work: Path, key: str, power_w: float, idt_s: float, model: str | None, build_log: str) -> dict:
    """``planner predict --power P --idt S`` (shipped model, or ``--model``) against the build log."""
    if model is None and (work / "model.json").exists():
        raise RuntimeError(f"{work}/model.json exists: the prediction would not use the shipped model")
    args = ["predict", "--power", f"{power_w:g}", "--idt", f"{idt_s:g}", "--t-ref", t_ref_arg(key)]
    if model is not None:
        args += ["--model", model]
    pred = planner(work, *args)
    name = "prediction-default.csv" if model is None else "prediction-recalibrated.csv"
    kept = work / name
    shutil.copyfile(pred["prediction_csv"], kept)  # the next predict overwrites prediction.csv
    return {"model": pred["model"], "family": pred["family"], "prediction_csv": str(kept),
            **score(read_csv(Path(build_log)), read_csv(kept))}


def score(log_rows: list[dict], pred_rows: list[dict]) -> dict:
    """Measured ilt_k against predicted ilt_k, layers > buffer with a camera reading (kelvin)."""
    pred = {(r["part"], int(r["layer"])): float(r["ilt_k"]) for r in pred_rows}
    abs_rel, err, layers, skipped = [], [], [], 0
    for r in log_rows:
        layer = int(r["layer"])
        if layer <= BUFFER_LAYERS:
            continue
        t = _num(r["ilt_k"])
        if not math.isfinite(t):
            skipped += 1
            continue
        e = pred[(r["part"], layer)] - t
        err.append(e)
        layers.append(layer)
        abs_rel.append(abs(e) / t)
    n = len(err)
    if n == 0:
        return {"n": 0, "unread": skipped, "mape_pct": None, "max_err_k": None, "bias_k": None}
    worst = max(range(n), key=lambda i: abs(err[i]))
    return {"n": n, "unread": skipped, "mape_pct": 100.0 * sum(abs_rel) / n, "max_err_k": abs(err[worst]),
            "max_err_signed_k": err[worst], "max_err_layer": layers[worst], "bias_k": sum(err) / n}


def mismatch_predict(work: Path, key: str, power_w: float, idt_s: float, model: str, build_log: str) -> dict:
    t0 = time.perf_counter()
    out = {"recalibrated": predict_and_score(work, key, power_w, idt_s, model, build_log),
           "default": predict_and_score(work, key, power_w, idt_s, None, build_log)}
    out["wall_s"] = time.perf_counter() - t0
    return out


def calibrate(work: Path, virtual: dict) -> dict:
    """Item 4's calibration builds, the shipped model's recipe on this machine: the totem and the
    support coupon (on line supports), each 150 W, static 15 s, seed 0, then ``planner fit`` of both."""
    t0 = time.perf_counter()
    coupon = work / "coupon"
    write_config(work, None, virtual)
    write_config(coupon, None, virtual)
    slice_part(work, "totem")
    planner(coupon, "slice", str(STL / COUPON_STL), "--supports", "lines")
    logs = []
    for w in (work, coupon):
        planner(w, "run", "--static-idt", f"{CALIBRATION_CASE[1]:g}", "--seed", "0", "--id", "calibration")
        logs.append(planner(w, "export", "calibration")["build_log"])
    log = {"build_log": logs[0]}
    fit = planner(work, "fit", *logs, "--table", str(work / "layers.csv"), "--table", str(coupon / "layers.csv"))
    sk = fit.get("stack", {})
    return {"model_json": fit["model_json"], "family": fit["family"], "build_log": log["build_log"],
            "params": {k: sk["params"][k] for k in sk.get("fitted", [])},
            "se": {k: sk["se"][k] for k in sk.get("fitted", [])},
            "units": {k: sk["units"][k] for k in sk.get("fitted", [])},
            "converged": sk.get("converged"), "fit_mape_pct": [lg.get("mape_pct") for lg in sk.get("logs", [])],
            "wall_s": time.perf_counter() - t0}


def plan_chain(work: Path, key: str, open_loop: bool, p_high_w: float) -> dict:
    """Items 2 and 3 with the plan: slice, optimize, (open loop,) closed loop with the plan."""
    t0 = time.perf_counter()
    work.mkdir(parents=True, exist_ok=True)
    slice_part(work, key)
    opt = planner(work, "optimize", "--t-ref", t_ref_arg(key))
    part = opt["parts"][0]
    out = {"work": str(work), "plan": {
        "status": opt["solver"]["status"], "total_idt_min": opt["total_idt_min"],
        "layers_within_1pct": part["layers_within_1pct"], "layers_tracked": part["layers_tracked"],
        "layers_outside_cold_at_p_high": part.get("layers_outside_cold_at_p_high"),
        "layers_outside_other": part.get("layers_outside_other"),
        "model_kind": opt.get("model", {}).get("family") or opt.get("model", {}).get("kind"),
        "model_source": opt.get("model", {}).get("source")}}
    if open_loop:
        ol = planner(work, "run", "--open-loop", "--t-ref", t_ref_arg(key), "--id", "ol")
        log = planner(work, "export", "ol")
        m = next(iter(ol["parts"].values()))
        out["open_loop"] = {"total_idt_min": ol["total_idt_min"], "max_ilt_k": ol.get("max_ilt_k"),
                            "layers_within_1pct": m["layers_within_1pct"],
                            "unsaturated_after_rise": m["unsaturated_after_rise"],
                            "unsaturated_within_1pct_pct": m["unsaturated_within_1pct_pct"],
                            **open_loop_share(read_csv(Path(log["build_log"])), t_ref_k(key), p_high_w)}
        # The shipped model's forward prediction of the plan's schedule, against the open-loop build.
        pred = planner(work, "predict", "--plan", "--t-ref", t_ref_arg(key))
        scored = score(read_csv(Path(log["build_log"])), read_csv(Path(pred["prediction_csv"])))
        out["open_loop"]["predict_plan"] = {"model": pred["model"], "family": pred["family"], **scored}
    cl = planner(work, "run", "--closed-loop", "--t-ref", t_ref_arg(key), "--id", "cl-plan")
    out["closed_plan"] = {**closed_metrics(cl), "build_log": planner(work, "export", "cl-plan")["build_log"]}
    out["wall_s"] = time.perf_counter() - t0
    return out


def closed_no_plan(work: Path, key: str) -> dict:
    """Item 3 without the plan: the same layers.csv, no plan.csv / plan.json in the workspace."""
    t0 = time.perf_counter()
    work.mkdir(parents=True, exist_ok=True)
    slice_part(work, key)
    for name in ("plan.csv", "plan.json"):
        if (work / name).exists():
            raise RuntimeError(f"{work / name} exists in the no-plan workspace")
    cl = planner(work, "run", "--closed-loop", "--t-ref", t_ref_arg(key), "--id", "cl-noplan")
    log = planner(work, "export", "cl-noplan")
    return {"work": str(work), **closed_metrics(cl), "build_log": log["build_log"], "wall_s": time.perf_counter() - t0}


def closed_diff(plan_log: str, noplan_log: str) -> dict:
    """How far the closed loop with the plan departed from the one without: power, dwell, ILT per layer."""
    a = {(r["part"], int(r["layer"])): r for r in read_csv(Path(plan_log))}
    b = {(r["part"], int(r["layer"])): r for r in read_csv(Path(noplan_log))}
    both = sorted(set(a) & set(b))
    dp = [abs(float(a[k]["power_w"]) - float(b[k]["power_w"])) for k in both]
    di = [abs(float(a[k]["idt_s"]) - float(b[k]["idt_s"])) for k in both]
    dt_ = [abs(_num(a[k]["ilt_k"]) - _num(b[k]["ilt_k"])) for k in both]
    dt_ = [d for d in dt_ if math.isfinite(d)]
    # One part per workspace here: a layer's dwell is the row's (a plate's would repeat on every part).
    buffer_idt = [sum(float(r[k]["idt_s"]) for k in both if k[1] <= BUFFER_LAYERS) / 60 for r in (a, b)]
    return {"layers": len(both), "max_dpower_w": max(dp, default=0.0), "layers_dpower": sum(d > 1e-3 for d in dp),
            "max_didt_s": max(di, default=0.0), "max_dilt_k": max(dt_, default=0.0),
            "buffer_idt_min": buffer_idt[0], "noplan_buffer_idt_min": buffer_idt[1]}


def closed_metrics(run: dict) -> dict:
    m = next(iter(run["parts"].values()))
    return {"layers": run["layers"], "layers_within_1pct": m["layers_within_1pct"], "total_idt_min": run["total_idt_min"],
            "pause_min": run.get("pause_min"), "build_time_h": run.get("build_time_h"),
            "max_ilt_k": m["max_ilt_k"], "rise_time_layers": m["rise_time_layers"], "finished": run["finished"]}


def open_loop_share(rows: list[dict], t_ref: float, p_high_w: float) -> dict:
    """Of the layers > buffer that run below P_high (the row's power_w), the share within 1 % of T_ref."""
    below = [r for r in rows if int(r["layer"]) > BUFFER_LAYERS and float(r["power_w"]) < p_high_w - 1e-6]
    read = [_num(r["ilt_k"]) for r in below]
    read = [t for t in read if math.isfinite(t)]
    within = sum(abs(t - t_ref) / t_ref <= WITHIN for t in read)
    after = [_num(r["ilt_k"]) for r in rows if int(r["layer"]) > BUFFER_LAYERS]
    after = [t for t in after if math.isfinite(t)]
    return {"after_buffer": sum(int(r["layer"]) > BUFFER_LAYERS for r in rows), "below_p_high": len(below),
            "below_p_high_unread": len(below) - len(read), "below_p_high_within": int(within),
            "share_pct": 100.0 * within / len(read) if read else None,
            "mean_error_k": sum(t - t_ref for t in after) / len(after) if after else None}


def study(work: Path, key: str, seeds: int) -> dict:
    t0 = time.perf_counter()
    stl, supports, _, _ = PARTS[key]
    s = planner(work, "study", "control", str(STL / stl), "--t-ref", t_ref_arg(key), "--seeds", str(seeds),
                "--supports", supports)
    return {"md": s.get("md"), "csv": s.get("csv"), "seeds": seeds, "acceptance": s.get("acceptance"),
            "wall_s": time.perf_counter() - t0}


# ---------------------------------------------------------------------------------------------
# Orchestration


def case_id(power_w: float, idt_s: float) -> str:
    return f"{power_w:g}W-{idt_s:g}s"


def machine_info() -> dict:
    def sh(*cmd):
        try:
            return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT).stdout.strip()
        except OSError:
            return ""

    dirty = sh("git", "status", "--porcelain", "--", "planner")
    return {"nproc": sh("nproc") or str(os.cpu_count()), "cpu": cpu_model(),
            "python": platform.python_version(), "system": f"{platform.system()} {platform.machine()}",
            "commit": sh("git", "rev-parse", "--short", "HEAD"), "planner_dirty": bool(dirty),
            "load_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def shipped_stack() -> dict:
    """The shipped default model's fitted stack parameters (for table 4's comparison)."""
    d = json.loads((ROOT / "planner" / "thermal" / "default_model.json").read_text(encoding="utf-8"))
    sk = d.get("stack") or {}
    return {k: sk["params"][k] for k in sk.get("fitted", [])}


def run_all(args, work: Path) -> dict:
    parts = list(PARTS) if not args.quick else ["totem", "pyramid"]
    meshes = [k for k, m in MESHES.items() if (MESH_DIR / m[0]).is_file()] if not args.quick else []
    cases = CASES if not args.quick else [(150.0, 15.0), (200.0, 15.0)]
    ol_parts = [p for p in OPEN_LOOP_PARTS if p in parts]
    cfg = planner(work / "defaults", "config", "show")["config"]
    v = cfg["virtual"]
    mismatch = {"powder_diffusivity_m2_per_s": v["powder_diffusivity_m2_per_s"] * DIFFUSIVITY_FACTOR,
                "absorptivity": v["absorptivity"] * ABSORPTIVITY_FACTOR}
    p_high = cfg["process"]["power_max_w"]
    res = {"started": dt.datetime.now().isoformat(timespec="seconds"), "machine": machine_info(),
           "quick": args.quick, "workers": args.workers, "shipped_stack": shipped_stack(), "parts": parts,
           "meshes": meshes, "cases": [list(c) for c in cases], "open_loop_parts": ol_parts,
           "p_high_w": p_high, "virtual_default": {k: v[k] for k in mismatch}, "virtual_mismatch": mismatch,
           "forward": {}, "mismatch": {}, "plan": {}, "noplan": {}, "study": {}, "errors": [], "jobs": []}
    t_start = time.perf_counter()
    jobs: dict[cf.Future, tuple] = {}
    done = 0

    with cf.ProcessPoolExecutor(max_workers=args.workers) as pool:
        def submit(tag, fn, *a):
            jobs[pool.submit(fn, *a)] = tag

        # Longest first, so the pool's two lanes end together; the mismatch calibration early,
        # the mismatch predictions wait for it.
        if args.study:
            for key in STUDY_PARTS:
                if key in parts:
                    submit(("study", key), study, work / "study" / key, key, args.study_seeds)
        submit(("calibration",), calibrate, work / "mismatch" / "calibration", mismatch)
        for key in parts:
            submit(("plan", key), plan_chain, work / "plan" / key, key, key in ol_parts, p_high)
            submit(("noplan", key), closed_no_plan, work / "noplan" / key, key)
        for key in parts + meshes:
            for p, s in cases:
                submit(("forward", key, case_id(p, s)), forward_build, work / "forward" / key / case_id(p, s), key,
                       p, s, None, True)
                submit(("mismatch-build", key, case_id(p, s)), forward_build,
                       work / "mismatch" / key / case_id(p, s), key, p, s, mismatch, False)
        total = len(jobs) + len(parts + meshes) * len(cases)  # + the mismatch predictions
        pending_predict: list[tuple] = []
        calib: dict | None = None

        while jobs:
            finished, _ = cf.wait(list(jobs), return_when=cf.FIRST_COMPLETED)
            for fut in finished:
                tag = jobs.pop(fut)
                done += 1
                elapsed = time.perf_counter() - t_start
                try:
                    r = fut.result()
                except Exception as exc:  # noqa: BLE001 - a failed build is reported, the rest goes on
                    res["errors"].append({"job": list(tag), "error": str(exc)})
                    print(f"[{done:3d}/{total}] {elapsed / 60:5.1f} min  {' '.join(tag)}: FAILED: {exc}",
                          flush=True)
                    if tag[0] == "calibration":
                        calib = {"failed": str(exc)}
                        pending_predict.clear()
                    continue
                res["jobs"].append({"job": list(tag), "wall_s": r.get("wall_s")})
                kind = tag[0]
                note = ""
                if kind == "forward":
                    res["forward"].setdefault(tag[1], {})[tag[2]] = r
                    note = _fwd_note(r["default"])
                elif kind == "mismatch-build":
                    res["mismatch"].setdefault(tag[1], {})[tag[2]] = r
                    if calib is None:
                        pending_predict.append(tag)
                    elif "model_json" in calib:
                        _submit_predict(submit, tag, res, calib)
                elif kind == "calibration":
                    calib = r
                    res["calibration"] = r
                    note = f"model {r['family']}, fit MAPE {_fmt(r['fit_mape_pct'][0] if r['fit_mape_pct'] else None, 2)} %"
                    for t in pending_predict:
                        _submit_predict(submit, t, res, calib)
                    pending_predict.clear()
                elif kind == "mismatch-predict":
                    res["mismatch"][tag[1]][tag[2]].update(r)
                    note = "recalibrated " + _fwd_note(r["recalibrated"]) + "; shipped " + _fwd_note(r["default"])
                elif kind == "plan":
                    res["plan"][tag[1]] = r
                    note = (f"plan {r['plan']['status']}, {r['plan']['total_idt_min']:.1f} min dwell; closed loop "
                            f"{r['closed_plan']['layers_within_1pct']} within 1 %")
                    if "open_loop" in r:
                        note += f"; open loop {_fmt(r['open_loop']['share_pct'], 1)} % below P_high within 1 %"
                elif kind == "noplan":
                    res["noplan"][tag[1]] = r
                    note = f"{r['layers_within_1pct']} within 1 %, {r['total_idt_min']:.1f} min dwell"
                elif kind == "study":
                    res["study"][tag[1]] = r
                    note = f"table {r['md']}"
                print(f"[{done:3d}/{total}] {elapsed / 60:5.1f} min  {' '.join(tag)} "
                      f"({r.get('wall_s', 0):.0f} s){': ' + note if note else ''}", flush=True)
    res["closed_diff"] = {}
    for key in parts:
        a, b = res["plan"].get(key, {}).get("closed_plan"), res["noplan"].get(key)
        if a and b:
            res["closed_diff"][key] = closed_diff(a["build_log"], b["build_log"])
    res["wall_s"] = time.perf_counter() - t_start
    res["finished"] = dt.datetime.now().isoformat(timespec="seconds")
    res["machine"]["load_end"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return res


def _submit_predict(submit, tag: tuple, res: dict, calib: dict) -> None:
    key, case = tag[1], tag[2]
    p, s = (float(x[:-1]) for x in case.split("-"))
    build = res["mismatch"][key][case]
    submit(("mismatch-predict", key, case), mismatch_predict, Path(build["work"]), key, p, s, calib["model_json"],
           build["build_log"])


def _fwd_note(s: dict) -> str:
    return f"MAPE {_fmt(s['mape_pct'], 2)} %, max {_fmt(s['max_err_k'], 1)} K, bias {_fmt(s['bias_k'], 1, True)} K"


# ---------------------------------------------------------------------------------------------
# Tables


def _fmt(v, nd=2, sign=False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:+.{nd}f}" if sign else f"{v:.{nd}f}"


def verdict(value, limit, unit, upper=True, nd=2) -> str:
    """'met (x below)' / '**missed** by x' for value <= limit (upper) or value >= limit."""
    if value is None:
        return "n/a"
    margin = (limit - value) if upper else (value - limit)
    if margin >= 0:
        return f"met ({margin:.{nd}f} {unit} {'below' if upper else 'above'})"
    return f"**missed** by {-margin:.{nd}f} {unit}"


def _row(cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _table(header, rows) -> list[str]:
    return [_row(header), _row(["---"] * len(header)), *(_row(r) for r in rows)]


def render(res: dict) -> str:
    m = res["machine"]
    parts, cases = res["parts"], [tuple(c) for c in res["cases"]]
    out = []
    out.append(f"Measured {res['started'][:10]} by `.venv/bin/python benchmarks/transfer.py"
               f"{' --quick' if res['quick'] else ''}` on the virtual machine (synthetic camera, seed 0): "
               f"{m['nproc']} cores (`nproc`), {m['cpu']}, {m['system']}, Python {m['python']}, planner at "
               f"{m['commit']}{' (planner/ with uncommitted changes)' if m.get('planner_dirty') else ''}; "
               f"{len(res['jobs'])} jobs, {res.get('workers', 2)} at a time, {res['wall_s'] / 60:.1f} min wall clock "
               f"(load average {_fmt(m.get('load_start'), 2)} at the start, {_fmt(m.get('load_end'), 2)} at the end: "
               "the cores were shared).")
    out.append("")
    if res["errors"]:
        out.append("**Failed jobs:** " + "; ".join(f"`{' '.join(e['job'])}`: {e['error']}" for e in res["errors"]))
        out.append("")

    glance_at = len(out)
    glance = []  # [acceptance, met / total, worst case]
    meshes = res.get("meshes", [])
    counts = {"fwd": [0, 0], "mm": [0, 0], "fwd_mesh": [0, 0], "mm_mesh": [0, 0]}
    worst = {k: (None, None) for k in ("fwd", "fwd_max", "mm", "fwd_mesh", "fwd_mesh_max", "mm_mesh")}

    def keep_worst(slot, value, where):
        if value is not None and (worst[slot][0] is None or value > worst[slot][0]):
            worst[slot] = (value, where)

    def fwd_rows(section, which, limit_mape, limit_max, count_key, keys=parts):
        rows = []
        max_key = "fwd_mesh_max" if count_key == "fwd_mesh" else "fwd_max"
        for key in keys:
            for p, s in cases:
                cid = case_id(p, s)
                r = res[section].get(key, {}).get(cid, {})
                sc = r.get(which)
                name = label(key)
                case_text = f"{p:g} W, {s:g} s" + (" (the fit's build)" if section == "forward" and key == "totem"
                                                   and (p, s) == CALIBRATION_CASE else "")
                if not sc:
                    rows.append([name, case_text, "failed", "", "", "", "", ""] + ([""] if section == "mismatch" else []))
                    continue
                ok = sc["mape_pct"] is not None and sc["mape_pct"] <= limit_mape
                if limit_max is not None:
                    ok = ok and sc["max_err_k"] <= limit_max
                counts[count_key][0] += ok
                counts[count_key][1] += 1
                keep_worst(count_key, sc["mape_pct"], f"{name}, {p:g} W / {s:g} s")
                if limit_max is not None:
                    keep_worst(max_key, sc["max_err_k"], f"{name}, {p:g} W / {s:g} s")
                n_text = f"{sc['n']} ({sc['unread']} unread)" if sc.get("unread") else sc["n"]
                row = [name, case_text, n_text, _fmt(sc["mape_pct"]), _fmt(sc["max_err_k"], 1),
                       _fmt(sc["bias_k"], 1, True), verdict(sc["mape_pct"], limit_mape, "pp")]
                if limit_max is not None:
                    row.append(verdict(sc["max_err_k"], limit_max, "K", nd=1))
                else:
                    d = r.get("default")
                    row.append(_fmt(d["mape_pct"]) if d else "-")
                rows.append(row)
        return rows

    out.append("### 1. Forward prediction of static builds, shipped model")
    out.append("")
    out.append("Static builds on the nominal virtual machine (`[process] power_nominal_w` = P, `planner run "
               "--static-idt S`) against `planner predict --power P --idt S` with the shipped default model "
               "(stack family, fitted on the totem at 150 W / 15 s). Layers after the 100-layer buffer with a camera "
               "reading (N); error = predicted - measured ILT [K]; MAPE in kelvin. Acceptance: MAPE <= 2 % and "
               "max error <= 30 K.")
    out.append("")
    rows = fwd_rows("forward", "default", FWD_MAPE_PCT, FWD_MAX_K, "fwd")
    out += _table(["part", "case", "N", "MAPE [%]", "max err [K]", "bias [K]", "MAPE <= 2 %", "max <= 30 K"], rows)
    out.append("")
    out.append(f"Both met on {counts['fwd'][0]} of {counts['fwd'][1]} part/case pairs.")
    out.append("")
    glance.append(["1. forward MAPE <= 2 % and max error <= 30 K (shipped model)", f"{counts['fwd'][0]} / {counts['fwd'][1]}",
                   _worst_text(worst["fwd"], FWD_MAPE_PCT, "%") + "; " + _worst_text(worst["fwd_max"], FWD_MAX_K, "K", 1)])
    if meshes:
        out.append("#### Real-world meshes")
        out.append("")
        out.append("The same builds and scores on public meshes nobody chose for this model (`../shared/meshes`, "
                   "sources in its README), sliced without supports; not in the issue's list, so not counted in "
                   "its acceptance, held to the same limits.")
        out.append("")
        rows = fwd_rows("forward", "default", FWD_MAPE_PCT, FWD_MAX_K, "fwd_mesh", meshes)
        out += _table(["part", "case", "N", "MAPE [%]", "max err [K]", "bias [K]", "MAPE <= 2 %", "max <= 30 K"], rows)
        out.append("")
        out.append(f"Both met on {counts['fwd_mesh'][0]} of {counts['fwd_mesh'][1]} mesh/case pairs.")
        out.append("")
        glance.append(["1. (real-world meshes, not the issue's) the same", f"{counts['fwd_mesh'][0]} / {counts['fwd_mesh'][1]}",
                       _worst_text(worst["fwd_mesh"], FWD_MAPE_PCT, "%") + "; "
                       + _worst_text(worst["fwd_mesh_max"], FWD_MAX_K, "K", 1)])

    out.append("### 2. The plan executed open loop")
    out.append("")
    kinds = sorted({f"{r['plan']['model_kind']} ({Path(r['plan']['model_source'] or '').name})"
                    for r in res["plan"].values() if r.get("plan")})
    out.append("`planner optimize --t-ref T` then `planner run --open-loop` (optimize reported planning with: "
               + ", ".join(f"`{k}`" for k in kinds) + "). Share: of the layers > 100 whose logged power is below "
               f"P_high ({res['p_high_w']:g} W), those with |T - T_ref| / T_ref <= 1 % (layers without a camera "
               "reading left out). `metrics`: the run's own `unsaturated_within_1pct_pct` (layers after the rise "
               "whose previous layer ran below P_high). Mean error: measured - T_ref over layers > 100. "
               "`predict --plan`: the shipped model's MAPE on the open-loop build (its forward prediction of the "
               "plan's schedule, layers > 100). Dwell: the plan's total against the closed loop's without a plan "
               "(table 3). Acceptance: share >= 70 %, dwell within 10 %.")
    out.append("")
    rows = []
    share_ok, dwell_ok_n, share_worst, dwell_worst = 0, 0, (None, None), (None, None)
    for key in res["open_loop_parts"]:
        r = res["plan"].get(key)
        cl = res["noplan"].get(key)
        if not r or "open_loop" not in r:
            rows.append([PARTS[key][3], "failed"] + [""] * 11)
            continue
        pl, ol = r["plan"], r["open_loop"]
        share = ol["share_pct"]
        unread = f" ({ol['below_p_high_unread']} unread)" if ol["below_p_high_unread"] else ""
        ratio = pl["total_idt_min"] / cl["total_idt_min"] if cl and cl["total_idt_min"] > 0 else None
        dwell_ok = verdict(abs(ratio - 1) * 100, OL_DWELL_REL * 100, "pp", nd=1) if ratio is not None else "n/a"
        pp = ol.get("predict_plan") or {}
        share_ok += share is not None and share >= OL_SHARE_PCT
        if share is not None and (share_worst[0] is None or share < share_worst[0]):
            share_worst = (share, PARTS[key][3])
        if ratio is not None:
            dwell_ok_n += abs(ratio - 1) <= OL_DWELL_REL
            if dwell_worst[0] is None or abs(ratio - 1) > abs(dwell_worst[0] - 1):
                dwell_worst = (ratio, PARTS[key][3])
        rows.append([PARTS[key][3], f"{PARTS[key][2]:g}",
                     f"{pl['layers_within_1pct']}/{pl['layers_tracked']}, {pl['status']}",
                     ol["after_buffer"], f"{ol['below_p_high']}{unread}", ol["below_p_high_within"],
                     _fmt(share, 1), verdict(share, OL_SHARE_PCT, "pp", upper=False, nd=1),
                     _fmt(ol["unsaturated_within_1pct_pct"], 1), _fmt(ol["mean_error_k"], 1, True),
                     _fmt(pp.get("mape_pct")),
                     f"{pl['total_idt_min']:.1f} / {cl['total_idt_min']:.1f} = {ratio:.3f}" if ratio is not None
                     else f"{pl['total_idt_min']:.1f} / -", dwell_ok])
    out += _table(["part", "T_ref [C]", "plan: model's within 1 %", "layers > 100", "below P_high", "within 1 %",
                   "share [%]", "share >= 70 %", "metrics [%]", "mean err [K]", "predict --plan MAPE [%]",
                   "dwell [min]: plan / closed loop", "dwell within 10 %"], rows)
    out.append("")
    n_ol = len(res["open_loop_parts"])
    glance.append(["2. open loop: >= 70 % of layers > 100 below P_high within 1 %", f"{share_ok} / {n_ol}",
                   f"lowest {_fmt(share_worst[0], 1)} % ({share_worst[1]})"
                   + (f", missed by {OL_SHARE_PCT - share_worst[0]:.1f} pp" if share_worst[0] is not None
                      and share_worst[0] < OL_SHARE_PCT else "")])
    glance.append(["2. plan's dwell within 10 % of the closed loop's", f"{dwell_ok_n} / {n_ol}",
                   f"farthest: {dwell_worst[1]}, plan / closed loop = {dwell_worst[0]:.3f}"
                   + (f", missed by {100 * (abs(dwell_worst[0] - 1) - OL_DWELL_REL):.1f} pp"
                      if abs(dwell_worst[0] - 1) > OL_DWELL_REL else "") if dwell_worst[0] is not None else "-"])
    not_stack = [k for k in kinds if not k.startswith("stack")]
    if not_stack:
        out.append(f"Note: `planner optimize` reported planning with the lumped {', '.join(not_stack)} fit "
                   "(its `model.kind`), "
                   "not with the stack model that `planner predict` takes from the same file; the `predict --plan` "
                   "column is what the stack model says of the same schedule.")
        out.append("")

    out.append("### 3. Closed loop with and without the plan")
    out.append("")
    out.append("`planner run --closed-loop --t-ref T` with plan.csv (table 2's `planner optimize`) in the workspace as "
               "feed-forward, and in a workspace with the same layers.csv and no plan. Max ILT over all layers, "
               "buffer included. Max |dP|: the largest per-layer power difference between the two builds (0: the plan "
               "changed nothing). Acceptance: with the plan no fewer layers within 1 % and no more dwell; the totem's "
               f"max ILT at most {CL_TOTEM_OVERSHOOT_PCT:g} % above T_ref. Beside the dwell (the acceptance's "
               "figure): the dwell in the 100 buffer layers, the machine's power-change pauses (`pause_min`: the "
               "part waits in them as in a dwell, and the run without a plan changes power on more layers) and "
               "the build time.")
    out.append("")
    rows = []
    cl_within, cl_dwell, cl_n, totem_over = 0, 0, 0, None
    cl_wait, cl_build, cl_after = 0, 0, 0
    for key in parts:
        a, b = res["plan"].get(key, {}).get("closed_plan"), res["noplan"].get(key)
        if not a or not b:
            rows.append([PARTS[key][3], "failed"] + [""] * 11)
            continue
        tref = t_ref_k(key)
        dn = a["layers_within_1pct"] - b["layers_within_1pct"]
        dd = a["total_idt_min"] - b["total_idt_min"]
        over_a = 100 * (a["max_ilt_k"] - tref) / tref
        over_b = 100 * (b["max_ilt_k"] - tref) / tref
        within_v = f"met ({dn:+d})" if dn >= 0 else f"**missed** by {-dn} layers"
        dwell_v = f"met ({dd:+.2f} min)" if dd <= 1e-9 else f"**missed** by {dd:.2f} min"
        over_v = verdict(over_a, CL_TOTEM_OVERSHOOT_PCT, "pp") if key == "totem" else ""
        cl_n += 1
        cl_within += dn >= 0
        cl_dwell += dd <= 1e-9
        if key == "totem":
            totem_over = over_a
        diff = res.get("closed_diff", {}).get(key)
        dp = f"{diff['max_dpower_w']:.3f} ({diff['layers_dpower']} layers)" if diff else "-"
        buf = f"{diff['buffer_idt_min']:.2f} / {diff['noplan_buffer_idt_min']:.2f}" if diff and "buffer_idt_min" in diff else "-"
        if diff and "buffer_idt_min" in diff:
            cl_after += (a["total_idt_min"] - diff["buffer_idt_min"]) <= (b["total_idt_min"] - diff["noplan_buffer_idt_min"]) + 1e-9
        pauses = wait_v = build = "-"
        if a.get("pause_min") is not None and b.get("pause_min") is not None:
            pauses = f"{a['pause_min']:.2f} / {b['pause_min']:.2f}"
            dw = (a["total_idt_min"] + a["pause_min"]) - (b["total_idt_min"] + b["pause_min"])
            cl_wait += dw <= 1e-9
            wait_v = f"{dw:+.2f}"
        if a.get("build_time_h") is not None and b.get("build_time_h") is not None:
            dbuild = 60 * (a["build_time_h"] - b["build_time_h"])
            cl_build += dbuild <= 1e-9
            build = f"{a['build_time_h']:.4f} / {b['build_time_h']:.4f} ({dbuild:+.2f} min)"
        rows.append([PARTS[key][3], f"{PARTS[key][2]:g}",
                     f"{a['layers_within_1pct']} / {b['layers_within_1pct']} of {a['layers']}",
                     f"{a['total_idt_min']:.2f} / {b['total_idt_min']:.2f}", buf, pauses, wait_v, build,
                     f"{a['max_ilt_k'] - 273.15:.1f} ({over_a:+.1f} %) / {b['max_ilt_k'] - 273.15:.1f} ({over_b:+.1f} %)",
                     dp, within_v, dwell_v, over_v])
    out += _table(["part", "T_ref [C]", "within 1 %: plan / no plan", "dwell [min]: plan / no plan",
                   "of it in the buffer [min]", "power-change pauses [min]", "dwell + pauses: plan - no plan [min]",
                   "build time [h]: plan / no plan", "max ILT [C] (above T_ref): plan / no plan", "max abs dP [W]",
                   "within: no fewer", "dwell: no more", "totem max ILT <= +3 %"], rows)
    out.append("")
    same = {k: d for k, d in res.get("closed_diff", {}).items() if d["max_dpower_w"] < 0.01 and d["max_didt_s"] < 1e-3}
    if same:
        out.append(f"Note: on {', '.join(label(k) for k in same)} the two closed-loop builds have the same power "
                   "(to 0.01 W) and dwell (to 1 ms) on every layer, and ILTs within "
                   f"{max(d['max_dilt_k'] for d in same.values()):.2g} K: the plan changed neither, so 'no fewer' and "
                   "'no more' hold without the plan doing anything.")
        out.append("")
    glance.append(["3. closed loop with the plan: no fewer layers within 1 %", f"{cl_within} / {cl_n}",
                   f"the plan changed nothing on {len(same)} of {cl_n}" if same else ""])
    glance.append(["3. closed loop with the plan: no more dwell", f"{cl_dwell} / {cl_n}",
                   f"after the buffer: no more dwell on {cl_after} / {cl_n}; dwell + power-change pauses no more on "
                   f"{cl_wait} / {cl_n}; build time no longer on {cl_build} / {cl_n} (not the acceptance's figure)"])
    if totem_over is not None:
        glance.append(["3. totem's max ILT (buffer included) <= T_ref + 3 %", f"{int(totem_over <= CL_TOTEM_OVERSHOOT_PCT)} / 1",
                       f"{totem_over:+.1f} %" + (f", missed by {totem_over - CL_TOTEM_OVERSHOOT_PCT:.1f} pp"
                                                 if totem_over > CL_TOTEM_OVERSHOOT_PCT else "")])

    out.append("### 4. A machine the model does not share, recalibrated")
    out.append("")
    vd, vm = res["virtual_default"], res["virtual_mismatch"]
    cal = res.get("calibration") or {}
    out.append(f"The virtual machine with `[virtual] powder_diffusivity_m2_per_s` = {vm['powder_diffusivity_m2_per_s']:.3g} "
               f"(x{DIFFUSIVITY_FACTOR:g} of {vd['powder_diffusivity_m2_per_s']:.3g}) and `absorptivity` = "
               f"{vm['absorptivity']:.4g} (x{ABSORPTIVITY_FACTOR:g} of {vd['absorptivity']:.4g}). Model: `planner fit` "
               "of that machine's own calibration builds (totem and support coupon, 150 W, static 15 s, seed 0)"
               + (f", {cal['family']} family: " + ", ".join(_param_text(k, v, cal, res.get("shipped_stack") or {})
                                                         for k, v in cal["params"].items())
                  + f"; MAPE on its calibration build {_fmt(cal['fit_mape_pct'][0] if cal.get('fit_mape_pct') else None)} %"
                  if "params" in cal else ": **calibration failed**")
               + ". Same builds and scores as table 1; the last column is the shipped model on the same builds, "
               "for comparison. Acceptance: MAPE <= 3 %.")
    out.append("")
    rows = fwd_rows("mismatch", "recalibrated", MISMATCH_MAPE_PCT, None, "mm")
    out += _table(["part", "case", "N", "MAPE [%]", "max err [K]", "bias [K]", "MAPE <= 3 %", "shipped model MAPE [%]"],
                  rows)
    out.append("")
    out.append(f"Met on {counts['mm'][0]} of {counts['mm'][1]} part/case pairs.")
    out.append("")
    glance.append(["4. other machine, recalibrated: forward MAPE <= 3 %", f"{counts['mm'][0]} / {counts['mm'][1]}",
                   _worst_text(worst["mm"], MISMATCH_MAPE_PCT, "%")])
    if meshes:
        out.append("#### Real-world meshes")
        out.append("")
        rows = fwd_rows("mismatch", "recalibrated", MISMATCH_MAPE_PCT, None, "mm_mesh", meshes)
        out += _table(["part", "case", "N", "MAPE [%]", "max err [K]", "bias [K]", "MAPE <= 3 %",
                       "shipped model MAPE [%]"], rows)
        out.append("")
        out.append(f"Met on {counts['mm_mesh'][0]} of {counts['mm_mesh'][1]} mesh/case pairs.")
        out.append("")
        glance.append(["4. (real-world meshes, not the issue's) the same", f"{counts['mm_mesh'][0]} / {counts['mm_mesh'][1]}",
                       _worst_text(worst["mm_mesh"], MISMATCH_MAPE_PCT, "%")])

    out.append("### 5. Control study")
    out.append("")
    if res["study"]:
        for key, s in res["study"].items():
            out.append(f"- {PARTS[key][3]}: `planner study control --seeds {s.get('seeds', 5)}`, table `{s['md']}` "
                       f"({s['wall_s'] / 60:.0f} min)")
    else:
        out.append("Not run (`--study` adds `planner study control --seeds 5` on the totem and the pyramid, "
                   "~16 min per part); docs/control-study.md has the last one.")
    out.append("")
    # The acceptance at a glance goes first; it is counted while the tables are made.
    order = sorted(glance, key=lambda g: g[0][:1])
    out[glance_at:glance_at] = ["### Acceptance at a glance", "",
                                *_table(["acceptance (issue 14)", "met", "worst case"], order), ""]
    return "\n".join(out)


def _param_text(name: str, value: float, cal: dict, shipped: dict) -> str:
    unit = cal["units"].get(name, "")
    unit = "" if unit in ("1", "") else " " + unit
    was = f" (shipped model: {shipped[name]:.4g})" if name in shipped else ""
    return f"{name} = {value:.4g} ± {cal['se'][name]:.2g}{unit}{was}"


def _worst_text(worst: tuple, limit: float, unit: str, nd: int = 2) -> str:
    value, where = worst
    if value is None:
        return "-"
    text = f"worst {value:.{nd}f} {unit} ({where})"
    return text + (f", missed by {value - limit:.{nd}f} {'pp' if unit == '%' else unit}" if value > limit else "")


DOC_HEAD = """# Model transfer: does the planning model hold off its calibration build? (issue 14)

The planning model (`planner/thermal/stack.py`, fitted by `planner fit`) is calibrated on two builds
at 150 W with a static 15 s dwell on the virtual machine: the totem, and the support coupon
(`examples/stl/support_coupon.stl` on line supports), whose log identifies the heat path through
supports that the totem has none of (docs/calibration.md). `benchmarks/transfer.py` checks it
where it was not fitted: other parts, powers and dwells (forward prediction), the plan it makes run
open and closed loop, and a machine with other physics recalibrated from its own calibration build.
The acceptance figures are issue 14's. Rerun:

    .venv/bin/python benchmarks/transfer.py             # rewrites the section below
    .venv/bin/python benchmarks/transfer.py --quick     # smaller, prints only

## Measured tables

"""


def write_doc(path: Path, section: str) -> None:
    block = f"{BEGIN}\n\n{section.rstrip()}\n\n{END}\n"
    if path.exists():
        text = path.read_text(encoding="utf-8")
        if BEGIN in text and END in text:
            head, rest = text.split(BEGIN, 1)
            _, tail = rest.split(END, 1)
            tail = tail.lstrip("\n")
            path.write_text(head + block + ("\n" + tail if tail else ""), encoding="utf-8")
            return
        path.write_text(text.rstrip() + "\n\n## Measured tables\n\n" + block, encoding="utf-8")
        return
    path.write_text(DOC_HEAD + block, encoding="utf-8")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None, help="keep every workspace here (default: a temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    ap.add_argument("--quick", action="store_true", help="totem and pyramid, 150 W and 200 W at 15 s; doc untouched")
    ap.add_argument("--study", action="store_true", help="also `planner study control --seeds 5` on totem and pyramid")
    ap.add_argument("--study-seeds", type=int, default=5, help="seeds of the study (default 5, the acceptance's)")
    ap.add_argument("--workers", type=int, default=2, help="builds at once (default 2)")
    ap.add_argument("--doc", type=Path, default=None, help=f"markdown file to write (default {DOC.relative_to(ROOT)}; "
                                                           "--quick writes none unless given)")
    ap.add_argument("--no-doc", action="store_true", help="print only")
    ap.add_argument("--from-results", type=Path, default=None, help="render a results.json of an earlier run")
    args = ap.parse_args(argv)

    if args.from_results is not None:
        res = json.loads(args.from_results.read_text(encoding="utf-8"))
    else:
        tmp = None
        if args.work is None:
            tmp = Path(tempfile.mkdtemp(prefix="planner-transfer-"))
            work = tmp
        else:
            work = args.work.resolve()
            work.mkdir(parents=True, exist_ok=True)
            if any(work.iterdir()):
                print(f"{work}: not empty; give an empty or new --work folder", file=sys.stderr)
                return 2
        print(f"workspaces under {work}; {args.workers} worker(s); planner: {' '.join(PLANNER[:1])}", flush=True)
        res = run_all(args, work)
        (work / "results.json").write_text(json.dumps(res, indent=1, default=float) + "\n", encoding="utf-8")
        print(f"results -> {work / 'results.json'}")
        if tmp is not None and not (args.keep or args.study):
            shutil.rmtree(tmp, ignore_errors=True)
            print(f"removed {tmp} (--keep keeps it)")
    section = render(res)
    print()
    print(section)
    doc = args.doc or (None if res["quick"] else DOC)
    if doc is not None and not args.no_doc:
        write_doc(doc, section)
        print(f"tables -> {doc}")
    return 1 if res["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
