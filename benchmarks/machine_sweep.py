"""How far does the planning model's structure carry? Recalibrate it on machines whose physics differ.

    .venv/bin/python benchmarks/machine_sweep.py                      # 10 machines, ~15 min on 2 busy cores
    .venv/bin/python benchmarks/machine_sweep.py powder_k_x2 top_loss_x2
    .venv/bin/python benchmarks/machine_sweep.py --from-results W/results.json   # re-render only

Issue 14's "other machine" (benchmarks/transfer.py, table 4) changes two of the virtual machine's
constants at once. Here each machine changes one physical effect of the virtual machine
(``[virtual]`` keys, by the factor its name gives), as a machine the project has not seen would:
the powder's conductivity and diffusivity, the top's loss, the plate contact, the powder's side
loss, the support joint, the absorptivity. On each, the shipped model's recipe is run as a user
would run it (benchmarks/transfer.py ``calibrate``: the totem and the support coupon, 150 W,
static 15 s, seed 0, ``planner fit`` of both logs), and the model it fits predicts static builds
(150 W, 15 s) of the parts that were not in the fit: the inverted pyramid with and without line
supports, the sphere with bores and the bracket. Scores as in transfer.py (layers after the
100-layer buffer with a camera reading, kelvin). Issue 14's bar for the other machine is
MAPE <= 3 %; it is shown, and nothing is asserted.

The table goes between its markers in docs/model-transfer.md (the rest of the file is kept).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime as dt
import json
import sys
import tempfile
import time
from pathlib import Path

import transfer as T  # benchmarks/transfer.py: the CLI calls, the calibration recipe, the scores

DOC = T.DOC
BEGIN = "<!-- benchmarks/machine_sweep.py: measured table, begin (generated; edit the script, not this) -->"
END = "<!-- benchmarks/machine_sweep.py: measured table, end -->"

# name: ([virtual] keys, what changed); the nominal values are planner/config/virtual.py's
MACHINES = {
    "powder_k_x2": ({"powder_conductivity_w_per_m_k": 0.6}, "powder conductivity x2 (0.3 -> 0.6 W/(m K))"),
    "powder_k_x0.5": ({"powder_conductivity_w_per_m_k": 0.15}, "powder conductivity x0.5"),
    "diffusivity_x0.3": ({"powder_diffusivity_m2_per_s": 1e-7}, "powder diffusivity x1/3 (3e-7 -> 1e-7 m^2/s)"),
    "top_loss_x2": ({"convection_w_per_m2_k": 30.0, "emissivity_powder": 0.7},
                    "top loss ~x2 (convection 15 -> 30 W/(m^2 K), powder emissivity 0.4 -> 0.7)"),
    "plate_contact_x3": ({"plate_spreading_factor": 3.0}, "plate contact x3 (spreading factor 9 -> 3)"),
    "plate_contact_x0.4": ({"plate_spreading_factor": 22.0}, "plate contact x0.4 (spreading factor 9 -> 22)"),
    "side_loss_x2": ({"powder_loss_length_m": 0.0075}, "young layers' side loss x2 (loss length 15 -> 7.5 mm)"),
    "support_joint_x3": ({"support_joint_w_per_m2_k": 300.0}, "support joint x3 (100 -> 300 W/(m^2 K))"),
    "support_joint_x0.3": ({"support_joint_w_per_m2_k": 30.0}, "support joint x0.3"),
    "absorptivity_x1.2": ({"absorptivity": 0.70}, "absorptivity x1.2 (0.58 -> 0.70)"),
}
PARTS = ("pyramid", "pyramid_sup", "sphere", "bracket")
CASE = (150.0, 15.0)  # power [W], static dwell [s]
BAR_MAPE_PCT = T.MISMATCH_MAPE_PCT


def machine(root: Path, name: str) -> tuple[str, dict]:
    """Calibrate on one machine, then predict its builds of the parts outside the fit."""
    virtual = MACHINES[name][0]
    work = root / name
    t0 = time.perf_counter()
    try:
        cal = T.calibrate(work / "calibration", virtual)
    except T.CommandFailed as exc:
        return name, {"error": f"calibration: {exc}"}
    out = {"params": cal["params"], "fit_mape": cal["fit_mape_pct"], "converged": cal["converged"], "parts": {}}
    for key in PARTS:
        try:
            build = T.forward_build(work / key, key, *CASE, virtual, predict_default=False)
            s = T.predict_and_score(work / key, key, *CASE, cal["model_json"], build["build_log"])
            out["parts"][key] = {k: s[k] for k in ("n", "mape_pct", "max_err_k", "bias_k", "max_err_layer")}
        except T.CommandFailed as exc:
            out["parts"][key] = {"error": str(exc)[-300:]}
    out["wall_s"] = time.perf_counter() - t0
    return name, out


def render(res: dict, meta: dict) -> str:
    head = ["machine (one change)"] + [T.PARTS[k][3] for k in PARTS] + ["worst", f"<= {BAR_MAPE_PCT:g} %",
                                                                         "fitted (absorptivity, effusivity, top loss, plate, joint)",
                                                                         "fit MAPE [%]: totem, coupon"]
    rows, met = [], 0
    for name, (_, label) in MACHINES.items():
        r = res.get(name)
        if r is None:
            continue
        if "error" in r:
            rows.append([label, r["error"]] + [""] * (len(head) - 2))
            continue
        cells, worst = [], 0.0
        for key in PARTS:
            p = r["parts"].get(key, {})
            if "mape_pct" not in p or p["mape_pct"] is None:
                cells.append(p.get("error", "-")[:60])
                worst = float("inf")
                continue
            worst = max(worst, p["mape_pct"])
            cells.append(f"{p['mape_pct']:.2f} % / {p['max_err_k']:.1f} K / {p['bias_k']:+.1f} K")
        ok = worst <= BAR_MAPE_PCT
        met += ok
        pr = r["params"]
        fitted = ", ".join(f"{pr[k]:.3g}" for k in ("absorptivity", "powder_effusivity_w_s05_per_m2_k",
                                                    "top_loss_w_per_m2_k", "plate_conductivity_w_per_m_k",
                                                    "support_joint_w_per_m2_k") if k in pr)
        rows.append([label] + cells + [f"{worst:.2f} %", "met" if ok else f"**missed** by {worst - BAR_MAPE_PCT:.2f} pp",
                                       fitted, ", ".join(f"{m:.2f}" for m in r["fit_mape"])])
    out = [BEGIN, "", f"Measured {meta['date']} by `.venv/bin/python benchmarks/machine_sweep.py` on the virtual machine "
                      f"(synthetic camera, seed 0): {meta['machine']}, planner at {meta['commit']}; "
                      f"{meta['wall_min']:.1f} min wall clock.", "",
           "Each cell: MAPE / max error / bias (predicted - measured) of the recalibrated model's forward prediction "
           f"of a static build at {CASE[0]:g} W, {CASE[1]:g} s, layers > 100 with a reading. The shipped model on "
           "the nominal machine, for comparison (table 1): 0.48 % / 7.4 K, 1.13 % / 11.1 K, 0.66 % / 21.4 K, "
           "0.22 % / 5.1 K.", ""]
    out += T._table(head, rows)
    out += ["", f"Under {BAR_MAPE_PCT:g} % on {met} of {len(rows)} machines.", "", END]
    return "\n".join(out)


def write_doc(section: str) -> None:
    text = DOC.read_text(encoding="utf-8")
    if BEGIN in text and END in text:
        text = text[:text.index(BEGIN)] + section + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n## Other machines, one change at a time\n\n" + section + "\n"
    DOC.write_text(text, encoding="utf-8")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("machines", nargs="*", help="names (default: all): " + ", ".join(MACHINES))
    ap.add_argument("--work", type=Path, default=None, help="keep the workspaces here (default: a temporary folder)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--from-results", type=Path, default=None, help="render a results.json of an earlier run")
    ap.add_argument("--commit", default=None, help="with --from-results: the commit it was measured at")
    ap.add_argument("--no-doc", action="store_true")
    args = ap.parse_args(argv)
    info = T.machine_info()
    meta = {"date": dt.date.today().isoformat(), "wall_min": 0.0, "commit": args.commit or info["commit"],
            "machine": f"{info['nproc']} cores (`nproc`), {info['cpu']}, {info['system']}, Python {info['python']}, "
                       f"load average {info['load_start']:.2f} at the start"}
    if args.from_results:
        data = json.loads(args.from_results.read_text(encoding="utf-8"))
        res, meta = data.get("results", data), {**meta, **data.get("meta", {})}
    else:
        names = args.machines or list(MACHINES)
        unknown = [n for n in names if n not in MACHINES]
        if unknown:
            ap.error(f"unknown machine(s) {unknown}; known: {', '.join(MACHINES)}")
        root = args.work or Path(tempfile.mkdtemp(prefix="machine-sweep-"))
        t0 = time.perf_counter()
        res = {}
        with cf.ProcessPoolExecutor(args.workers) as pool:
            for name, out in pool.map(machine, [root] * len(names), names):
                res[name] = out
                print(name, json.dumps(out), flush=True)
        meta["wall_min"] = (time.perf_counter() - t0) / 60
        (root / "results.json").write_text(json.dumps({"meta": meta, "results": res}, indent=1), encoding="utf-8")
    section = render(res, meta)
    print(section)
    if not args.no_doc:
        write_doc(section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
