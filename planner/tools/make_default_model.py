"""Make the default model ``planner/thermal/default_model.json`` from the calibration build.

    python -m planner.tools.make_default_model            # rerun the calibration build, rewrite the file
    python -m planner.tools.make_default_model --check    # rerun it, compare with the file, write nothing
    python -m planner.tools.make_default_model --work DIR # keep the calibration workspace in DIR

The default model is what the paper's reference build gives (issue 3 item 5, issue 5 item 6;
docs/calibration.md): the converging/diverging totem (examples/stl/totem.stl) at the nominal
150 W with a static 15 s dwell after every recoat, built on the virtual machine with the
synthetic camera in the loop, and the conductance fitted on layers 100..300. Beside it, in a
build of its own, the support coupon (examples/stl/support_coupon.stl, a slab on line supports)
under the same schedule: its log is what identifies the layer-stack model's heat path through
supports, which the totem (no supports) cannot. It runs planner's own stage functions, exactly
what these commands do, in a temporary workspace with the built-in config (``Config()``, the
virtual machine's default parameters, seed 0)::

    planner slice examples/stl/totem.stl --work W
    planner run --static-idt 15 --seed 0 --work W --id calibration
    planner export calibration --work W
    planner slice examples/stl/support_coupon.stl --supports lines --work W/coupon
    planner run --static-idt 15 --seed 0 --work W/coupon --id calibration
    planner export calibration --work W/coupon
    planner fit W/runs/calibration/build_log.csv W/coupon/runs/calibration/build_log.csv \
        --table W/layers.csv --table W/coupon/layers.csv --layers 100:300 --work W

The lumped fits use the first log (the totem's) only; the stack model is fitted on both.

The file keeps the model ``planner fit`` selects (its default, "best": the fit whose forward
prediction is closest inside the fit range), all three fits with their standard errors and MAPEs, the
planning model's constants, and what the run was (virtual machine parameters, layer table and
build log hashes, run metrics). A run is bit-for-bit repeatable for a seed, so ``--check``
compares every number to 1e-6 relative and every other value (the virtual machine's
parameters, the selection, the constants' names) exactly; it fails (exit 1) when the file is
stale, e.g. after a change of the virtual machine's calibration.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

from planner.config import Config
from planner.thermal.modelfile import DEFAULT_MODEL

OUT = DEFAULT_MODEL  # the shipped file stays beside the model's code
TOTEM_STL = Path(__file__).resolve().parents[2] / "examples" / "stl" / "totem.stl"
COUPON_STL = TOTEM_STL.with_name("support_coupon.stl")
COUPON_PART = "support_coupon"
RUN_ID = "calibration"
PART = "totem"
SEED = 0
STATIC_IDT_S = 15.0
FIT_LAYERS = (100, 300)
TARGET_MAPE_PCT = 3.0  # issue 5, acceptance
PAPER_MAPE_PCT = {"constant": 2.64, "area": 2.41}  # Kavas et al., real machine
KINDS = ("constant", "area", "linear")
KIND_TEXT = {"constant": "constant fit", "area": "alpha/A + beta fit", "linear": "beta + kappa A fit"}
COMMAND = "python -m planner.tools.make_default_model"
RTOL = 1e-6


def calibration_build(work: Path, cfg: Config | None = None, notify=lambda msg: None) -> dict:
    """Slice, run, export and fit in workspace ``work``; the raw results of each stage."""
    from planner.runtime.export import export_run
    from planner.runtime.stage import RunOptions, start_run
    from planner.slicing.stage import PartSpec, run_slice
    from planner.thermal.stage import run_fit
    from planner.workspace import Workspace, sha256_file

    cfg = cfg or Config()
    source = "built-in defaults"
    ws = Workspace(Path(work))
    coupon_ws = Workspace(Path(work) / "coupon")
    options = RunOptions(mode="static-idt", seed=SEED, static_idt_s=STATIC_IDT_S, run_id=RUN_ID)
    notify(f"slicing {TOTEM_STL} into {ws.root}")
    sliced = run_slice([PartSpec(TOTEM_STL, PART)], ws, cfg, source)
    notify(f"running the calibration build on the virtual machine (static {STATIC_IDT_S:g} s dwell, seed {SEED})")
    run = start_run(ws, cfg, source, options)
    exported = export_run(ws, RUN_ID, None)
    notify(f"slicing {COUPON_STL} with line supports into {coupon_ws.root}")
    coupon_sliced = run_slice([PartSpec(COUPON_STL, COUPON_PART)], coupon_ws, cfg, source, supports="lines")
    notify("running the support coupon's build (the same schedule)")
    coupon_run = start_run(coupon_ws, cfg, source, options)
    coupon_exported = export_run(coupon_ws, RUN_ID, None)
    logs = [Path(exported["build_log"]), Path(coupon_exported["build_log"])]
    notify(f"fitting layers {FIT_LAYERS[0]}..{FIT_LAYERS[1]} of {logs[0]} (and the stack model on both logs)")
    fit = run_fit(logs, ws, cfg, source, FIT_LAYERS, table_path=[ws.path("layers.csv"), coupon_ws.path("layers.csv")])
    model_file = json.loads(ws.path("model.json").read_text(encoding="utf-8"))
    return dict(
        cfg=cfg,
        sliced=sliced,
        run=run,
        fit=fit,
        model_file=model_file,
        layers_sha256=sha256_file(ws.path("layers.csv")),
        build_log_sha256=sha256_file(Path(exported["build_log"])),
        build_log_rows=exported["rows"],
        coupon=dict(sliced=coupon_sliced, run=coupon_run, layers_sha256=sha256_file(coupon_ws.path("layers.csv")),
                    build_log_sha256=sha256_file(logs[1]), build_log_rows=coupon_exported["rows"]),
    )


def _fit_entry(fit: dict) -> dict:
    keep = ("gamma", "gamma_se", "alpha", "alpha_se", "beta", "beta_se", "kappa", "kappa_se", "mape_pct", "mape_in_pct", "mape_out_pct",
            "rms_residual", "n_residuals", "converged", "units")
    return {k: fit[k] for k in keep if k in fit}


def document(raw: dict) -> dict:
    """The content of default_model.json for the results of :func:`calibration_build`."""
    cfg, fit, mf = raw["cfg"], raw["fit"], raw["model_file"]
    selected = fit["selected"]
    fits = {kind: _fit_entry(fit[kind]) for kind in KINDS}
    sel = fits[selected]
    met = sel["mape_pct"] is not None and sel["mape_pct"] < TARGET_MAPE_PCT
    stack = {k: v for k, v in mf["stack"].items() if k not in ("fit_s", "message", "nfev")}
    # The log lived in a temporary workspace: name it by its run.
    stack["logs"] = [{**{k: v for k, v in lg.items() if k not in ("label", "log")}, "label": f"{RUN_ID}:{lg['part']}"}
                     for lg in stack["logs"]]
    return {
        "provisional": False,
        "how_made": _how_made(cfg, fits, selected, met, stack),
        "command": COMMAND,
        "family": mf["family"],
        "stack": stack,
        "model": mf["model"],
        "selected": selected,
        "fits": fits,
        "fit_layers": list(FIT_LAYERS),
        "constants": mf["constants"],
        "acceptance": {
            "target_mape_pct": TARGET_MAPE_PCT,
            "selected_mape_pct": sel["mape_pct"],
            "met": bool(met),
            "paper_mape_pct": PAPER_MAPE_PCT,
            "mape_definition": mf.get("mape_definition"),
        },
        "calibration_build": {
            **_build_entry("examples/stl/totem.stl", None, raw, cfg),
            "no_solution_layers": len(raw["fit"]["no_solution_layers"]),
            "virtual_params": cfg.virtual.to_dict(),
            "camera_noise_k": cfg.camera.noise_k,
        },
        "support_coupon_build": _build_entry("examples/stl/support_coupon.stl", "lines", raw["coupon"], cfg),
    }


def _pct(v) -> str:
    return "n/a" if v is None else f"{v:.2f} %"


def _how_made(cfg: Config, fits: dict, selected: str, met: bool, stack: dict) -> str:
    """The file's ``how_made``: the commands, the fits' MAPEs against the target, the stack model's."""
    return (
        f"Made by `{COMMAND}` from the calibration build on the virtual machine, through planner's own stage "
        f"functions in a temporary workspace with the built-in config: `planner slice examples/stl/totem.stl`; "
        f"`planner run --static-idt {STATIC_IDT_S:g} --seed {SEED}` (the totem at the nominal "
        f"{cfg.process.power_nominal_w:g} W with a {STATIC_IDT_S:g} s dwell after every recoat, ILT read from the "
        f"synthetic camera's frames); `planner export`; `planner fit build_log.csv --layers "
        f"{FIT_LAYERS[0]}:{FIT_LAYERS[1]}`. The model is the fit planner fit selects ({selected}: the closest "
        f"forward prediction inside the fit range). Forward prediction of the run's ILT from layer "
        f"{FIT_LAYERS[0]}, MAPE over the whole part: "
        + "; ".join(f"{KIND_TEXT[k]} {_pct(fits[k]['mape_pct'])} (in range {_pct(fits[k]['mape_in_pct'])}, outside "
                    f"{_pct(fits[k]['mape_out_pct'])})" for k in KINDS)
        + f". Issue 5 asks for below {TARGET_MAPE_PCT:g} % (paper, real machine: {PAPER_MAPE_PCT['area']} % for "
        f"alpha/A + beta, {PAPER_MAPE_PCT['constant']} % constant), "
        + ("which the selected fit meets." if met else "which the selected fit does not reach (docs/calibration.md).")
        + f" The layer-stack model (planner/thermal/stack.py), which plans, is fitted on every layer of the same log "
        f"and of a second build under the same schedule, the support coupon (`planner slice "
        f"examples/stl/support_coupon.stl --supports lines`), whose log identifies the heat path through supports "
        f"(simulated from layer 1): MAPE {_pct(stack['mape_pct'])} (the worse of the two), conductivity and "
        f"emissivity from the config (docs/planning-model.md)."
    )


def _build_entry(part: str, supports: str | None, build: dict, cfg: Config) -> dict:
    """What one calibration build was: its part (and ``supports``), the schedule, its hashes and
    metrics (``build``: :func:`calibration_build`'s results, or their ``coupon``)."""
    return {
        "part": part,
        **({"supports": supports} if supports is not None else {}),
        "layers": int(build["sliced"]["layers_max"]),
        "mode": "static-idt",
        "static_idt_s": STATIC_IDT_S,
        "power_w": cfg.process.power_nominal_w,
        "seed": SEED,
        "machine": "virtual",
        "layers_sha256": build["layers_sha256"],
        "build_log_sha256": build["build_log_sha256"],
        "metrics": {k: build["run"][k] for k in ("max_ilt_k", "build_time_h", "total_idt_min", "energy_kj") if k in build["run"]},
    }


def build(work: Path | None = None, cfg: Config | None = None, notify=lambda msg: None) -> dict:
    """Run the calibration build (in ``work``, else a temporary directory) and return the document."""
    if work is not None:
        Path(work).mkdir(parents=True, exist_ok=True)
        return document(calibration_build(Path(work), cfg, notify))
    with tempfile.TemporaryDirectory(prefix="planner-calibration-") as tmp:
        return document(calibration_build(Path(tmp), cfg, notify))


def _numbers(d, prefix=""):
    """Flatten nested dicts into (dotted key, value) pairs."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _numbers(v, f"{prefix}{k}.")
    elif isinstance(d, list) and any(isinstance(v, dict) for v in d):
        for i, v in enumerate(d):
            yield from _numbers(v, f"{prefix}{i}.")
    else:
        yield prefix.rstrip("."), d


def compare(stored: dict, fresh: dict, rtol: float = RTOL) -> list[str]:
    """Differences between a stored document and a fresh one: numbers to ``rtol``, the rest exactly.

    ``how_made`` is text made from the numbers, and the files' hashes are a record, not a
    criterion (a last-digit difference in a 4-decimal build log on another platform is not a
    different calibration): neither is compared.
    """

    def kept(d):
        return {k: v for k, v in dict(_numbers({k: v for k, v in d.items() if k != "how_made"})).items()
                if not k.endswith("_sha256")}

    a, b = kept(stored), kept(fresh)
    out = []
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            out.append(f"{key}: only in the {'fresh' if key not in a else 'stored'} result")
            continue
        x, y = a[key], b[key]
        if isinstance(x, bool) or isinstance(y, bool) or not isinstance(x, (int, float)) or not isinstance(y, (int, float)):
            if x != y:
                out.append(f"{key}: stored {x!r}, fresh {y!r}")
        elif not math.isclose(x, y, rel_tol=rtol, abs_tol=0.0):
            out.append(f"{key}: stored {x!r}, fresh {y!r}")
    return out


def check(path: Path, fresh: dict) -> list[str]:
    """Differences between the file at ``path`` and a fresh document (what ``--check`` reports)."""
    stored = json.loads(Path(path).read_text(encoding="utf-8"))
    return compare(stored, fresh)


def _summary(doc: dict) -> str:
    lines = []
    for kind in KINDS:
        f = doc["fits"][kind]
        params = ", ".join(f"{k} = {f[k]:.6g} {f['units'][k]}" for k in f["units"])
        lines.append(f"{kind + ':':9s} {params}, MAPE {f['mape_pct']:.2f} % "
                     f"(in range {f['mape_in_pct']:.2f} %, outside {f['mape_out_pct']:.2f} %)")
    sk = doc["stack"]
    lines.append("stack:    " + ", ".join(f"{k} = {sk['params'][k]:.6g} {sk['units'][k]}" for k in sk["fitted"])
                 + f", MAPE {sk['mape_pct']:.2f} %")
    return (
        "\n".join(lines) + "\n"
        f"plans with: {doc['family']}; lumped fit selected: {doc['selected']}; acceptance (MAPE < {TARGET_MAPE_PCT:g} %): "
        f"{'met' if doc['acceptance']['met'] else 'NOT met'}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="rerun the calibration build and compare with the stored file")
    ap.add_argument("--out", type=Path, default=OUT, help=f"the model file (default {OUT})")
    ap.add_argument("--work", type=Path, default=None, help="keep the calibration workspace here (default: a temp dir)")
    args = ap.parse_args(argv)
    doc = build(args.work, notify=print)
    print(_summary(doc))
    if args.check:
        diffs = check(args.out, doc)
        if diffs:
            print(f"{args.out} is STALE ({len(diffs)} difference(s)); rerun without --check:")
            for d in diffs[:20]:
                print("  " + d)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
