"""The calibration cases of the virtual machine (docs/virtual-machine.md, "Calibration").

    python -m planner.tools.virtual_calibration [--out docs/virtual-machine-ilt.png]

slices the example parts (examples/stl), runs the four reference builds at constant power,
prints the numbers the calibration was judged by and draws ILT against layer. The same
functions are used by tests/test_virtual_calibration.py, so the document, the figure and the
tests cannot drift apart. It also fits the planning model to the static 15 s dwell build (the
calibration build of docs/calibration.md, here without the camera) and draws that fit's
prediction: the shipped default model comes from the same build with the camera in the loop
(``python -m planner.tools.make_default_model``).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.artefacts.layers import LayerTable
from planner.config.virtual import VirtualParams
from planner.runtime.virtual.openloop import OpenLoopRun, simulate_open_loop

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "stl"
# Section boundaries of the totem [layers] (examples/geometry.py: breaks at 10, 15, 20, 25 mm).
TOTEM_BREAKS = (333, 500, 667, 833)
TOTEM_SECTIONS = ("diverging 52 deg", "converging 130 deg", "diverging 50 deg", "converging 120 deg", "diverging 48 deg")
T_REF_PYRAMID_K = 893.15  # 620 C
T_REF_TOTEM_K = 923.15  # 650 C


def example_tables(stl_dir: Path | None = None) -> dict[str, LayerTable]:
    """The layer tables of the example parts at the default config: totem, pyramid, supported pyramid."""
    from planner.config import Config
    from planner.slicing.mesh import load_companion, load_part
    from planner.slicing.slicer import slice_plate

    stl_dir = Path(stl_dir) if stl_dir is not None else EXAMPLES
    cfg = Config()
    totem = load_part(stl_dir / "totem.stl", "totem", None, (0.0, 0.0), cfg.slicing.max_memory_fraction)
    pyramid = load_part(stl_dir / "inverted_pyramid.stl", "pyramid", None, (0.0, 0.0), cfg.slicing.max_memory_fraction)
    supports, _ = load_companion(stl_dir / "inverted_pyramid_supports.stl", pyramid, cfg.slicing.max_memory_fraction)
    return {
        "totem": slice_plate([totem], cfg).table,
        "pyramid": slice_plate([pyramid], cfg).table,
        "pyramid_supported": slice_plate([pyramid], cfg, {"pyramid": supports}).table,
    }


@dataclass(frozen=True)
class Case:
    name: str
    table: str
    power_w: float
    idt_s: float
    label: str


CASES = (
    Case("totem_150w", "totem", 150.0, 0.0, "totem, 150 W, no dwell"),
    Case("totem_150w_idt15", "totem", 150.0, 15.0, "totem, 150 W, static 15 s dwell"),
    Case("pyramid_150w", "pyramid", 150.0, 0.0, "pyramid, unsupported, 150 W, no dwell"),
    Case("pyramid_supported_150w", "pyramid_supported", 150.0, 0.0, "pyramid, supported, 150 W, no dwell"),
)


def run_case(case: Case, tables: dict[str, LayerTable], params: VirtualParams | None = None, seed: int = 0) -> OpenLoopRun:
    table = tables[case.table]
    return simulate_open_loop(table, params, case.power_w, case.idt_s, seed)


def run_cases(tables: dict[str, LayerTable], params: VirtualParams | None = None, seed: int = 0) -> dict[str, OpenLoopRun]:
    return {c.name: run_case(c, tables, params, seed) for c in CASES}


def ilt_of(run: OpenLoopRun) -> np.ndarray:
    (part,) = run.ilt_k
    return run.ilt_k[part]


def first_layer_at(ilt_k: np.ndarray, level_k: float) -> int | None:
    """First layer (1-based) whose ILT is at least level_k [K], None if never."""
    hit = np.flatnonzero(ilt_k >= level_k)
    return int(hit[0]) + 1 if hit.size else None


def section_extrema(ilt_k: np.ndarray, breaks=TOTEM_BREAKS) -> list[tuple[int, int, float, float, float]]:
    """Per section (first layer, last layer, ILT at its start, max, at its end) [K]."""
    edges = [0, *breaks, len(ilt_k)]
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        seg = ilt_k[a:b]
        out.append((a + 1, b, float(seg[0]), float(seg.max()), float(seg[-1])))
    return out


def summary(runs: dict[str, OpenLoopRun]) -> dict:
    """The numbers of docs/virtual-machine.md's calibration table."""
    out: dict = {}
    for name in ("totem_150w", "totem_150w_idt15"):
        ilt = ilt_of(runs[name])
        out[name] = dict(
            sections=section_extrema(ilt),
            max_k=float(ilt.max()),
            max_layer=int(ilt.argmax()) + 1,
            first_above_t_ref=first_layer_at(ilt, T_REF_TOTEM_K),
            build_time_h=runs[name].build_time_s / 3600.0,
        )
    for name in ("pyramid_150w", "pyramid_supported_150w"):
        ilt = ilt_of(runs[name])
        out[name] = dict(
            max_k=float(ilt.max()),
            max_layer=int(ilt.argmax()) + 1,
            first_above_t_ref=first_layer_at(ilt, T_REF_PYRAMID_K),
            at_layer_100_k=float(ilt[99]),
            at_layer_200_k=float(ilt[199]),
            build_time_h=runs[name].build_time_s / 3600.0,
        )
    return out


CALIBRATION_FIT_LAYERS = (100, 300)


def calibration_fit(run: OpenLoopRun, table: LayerTable, layers=CALIBRATION_FIT_LAYERS):
    """``planner fit`` (planner.thermal.fit.fit_log, default options) on an open-loop run's ILT.

    For the static 15 s dwell totem build this is the calibration fit of docs/calibration.md,
    read without the camera (the true surface temperature instead of the frames' ROI mean).
    """
    from planner.artefacts.buildlog import BuildLog
    from planner.config import Config
    from planner.thermal.fit import fit_log
    from planner.thermal.constants import ThermalConstants

    (part,) = run.ilt_k
    t = table.of_part(part)
    log = BuildLog.from_arrays(part, run.layer[part], run.power_w[part], run.idt_s[: len(run.layer[part])],
                               run.ilt_k[part], exposure_s=t.exposure_s, source="open-loop run")
    return fit_log(log, table, ThermalConstants.from_config(Config()), layers)


def plot(runs: dict[str, OpenLoopRun], path: Path, fit=None) -> None:
    """ILT against layer for the four cases, and the calibration fit if given (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if fit is None:
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.6), constrained_layout=True)
    else:
        fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(18, 4.8), constrained_layout=True)
    style = {
        "totem_150w": dict(color="tab:red"),
        "totem_150w_idt15": dict(color="tab:blue"),
        "pyramid_150w": dict(color="tab:red"),
        "pyramid_supported_150w": dict(color="tab:green"),
    }
    for case in CASES:
        ax = ax1 if case.table == "totem" else ax2
        ilt = ilt_of(runs[case.name])
        ax.plot(np.arange(1, ilt.size + 1), ilt - 273.15, lw=1.3, label=case.label, **style[case.name])
    for b in TOTEM_BREAKS:
        ax1.axvline(b, color="0.6", ls="--", lw=0.8)
    names = ["div 52°", "conv 130°", "div 50°", "conv 120°", "div 48°"]
    edges = [0, *TOTEM_BREAKS, 1000]
    for name, a, b in zip(names, edges[:-1], edges[1:]):
        ax1.text((a + b) / 2, 0.02, name, transform=ax1.get_xaxis_transform(), ha="center", va="bottom", fontsize=8, color="0.35")
    ax1.axhline(T_REF_TOTEM_K - 273.15, color="k", lw=0.8, ls=":")
    ax1.text(995, T_REF_TOTEM_K - 273.15 + 5, "650 °C: totem T_ref", fontsize=8, ha="right")
    ax2.axhline(T_REF_PYRAMID_K - 273.15, color="k", lw=0.8, ls=":")
    ax2.text(330, T_REF_PYRAMID_K - 273.15 - 6, "620 °C: pyramid T_ref", fontsize=8, ha="right", va="top")
    ax1.set_title("Converging/diverging totem (1000 layers)")
    ax2.set_title("Inverted pyramid, 45° overhang (333 layers)")
    axes = [ax1, ax2]
    if fit is not None:
        layer = fit.layer
        ax3.plot(layer, fit.ilt_k - 273.15, color="tab:blue", lw=1.3, label="virtual machine, 150 W, static 15 s dwell")
        a0, a1 = fit.fit_layers
        ax3.axvspan(a0, a1, color="0.9", lw=0)
        ax3.text((a0 + a1) / 2, 0.97, "fit range", transform=ax3.get_xaxis_transform(), ha="center", va="top", fontsize=8)
        for kind, color in (("area", "tab:orange"), ("constant", "tab:purple"), ("linear", "tab:green")):
            f = getattr(fit, kind)
            label = (f"{kind} fit, MAPE {f.mape_pct:.1f} % (in {f.mape_in_pct:.1f} %, out {f.mape_out_pct:.1f} %)")
            ax3.plot(layer, f.ilt_pred_k - 273.15, color=color, lw=1.0, ls="--", label=label)
        for b in TOTEM_BREAKS:
            ax3.axvline(b, color="0.6", ls="--", lw=0.8)
        ax3.set_title("Calibration build and the planning model fitted to layers 100..300")
        axes.append(ax3)
    for ax in axes:
        ax.set_xlabel("layer")
        ax.set_ylabel("ILT before the layer's exposure [°C]")
        kelvin = ax.secondary_yaxis("right", functions=(lambda c: c + 273.15, lambda k: k - 273.15))
        kelvin.set_ylabel("[K]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    fig.suptitle("Virtual machine at constant laser power, default (calibrated) parameters, seed 0; layer time = exposure + 10.5 s recoat (+ dwell)", fontsize=10)
    if fit is not None:
        ax3.set_ylabel("ILT [°C] (model: forward prediction from layer 100)")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="write the ILT figure here (PNG)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    tables = example_tables()
    runs = run_cases(tables, VirtualParams(), args.seed)
    s = summary(runs)
    for name in ("totem_150w", "totem_150w_idt15"):
        print(f"{name}: max {s[name]['max_k']:.1f} K at layer {s[name]['max_layer']}, "
              f"first >= 923.15 K at layer {s[name]['first_above_t_ref']}, build {s[name]['build_time_h']:.2f} h")
        for (a, b, t0, tmax, t1), label in zip(s[name]["sections"], TOTEM_SECTIONS):
            print(f"    layers {a:4d}-{b:4d} {label:20s} start {t0:6.1f}  max {tmax:6.1f}  end {t1:6.1f} K")
    for name in ("pyramid_150w", "pyramid_supported_150w"):
        print(f"{name}: max {s[name]['max_k']:.1f} K at layer {s[name]['max_layer']}, first >= 893.15 K at layer "
              f"{s[name]['first_above_t_ref']}, layer 100: {s[name]['at_layer_100_k']:.1f} K, "
              f"layer 200: {s[name]['at_layer_200_k']:.1f} K, build {s[name]['build_time_h']:.2f} h")
    fit = calibration_fit(runs["totem_150w_idt15"], tables["totem"])
    for kind in ("area", "constant", "linear"):
        f = getattr(fit, kind)
        params = ", ".join(f"{k} = {v:.4g}" for k, v in f.params.items())
        print(f"calibration fit (layers 100..300 of totem_150w_idt15, no camera): {kind}: {params}; "
              f"MAPE {f.mape_pct:.2f} % (in range {f.mape_in_pct:.2f} %, outside {f.mape_out_pct:.2f} %)")
    if args.out is not None:
        plot(runs, args.out, fit)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
