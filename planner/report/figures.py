"""The report's figures: one matplotlib figure per topic, saved as PNG.

Built on ``matplotlib.figure.Figure`` (no pyplot: no global state, no GUI backend). Every
series is one artist over all layers (a line, or one collection for the mode shading and the
transition marks), so a 1000-layer run costs what a 10-layer one does. Temperatures are
shown in degrees Celsius (the files stay in kelvin). Each function returns a
:class:`FigureInfo`: the file and its panels, for the HTML page and the tests.

The x axis is the layer k of the journal: power_w and the dwell belong to layer k (the dwell
follows its recoat), the ILT is measured just before layer k's exposure. The temperature
before the dwell (after layer k-1's recoat) is drawn at k too, so where no dwell was
added it lies under the ILT, as in the paper's Fig. "totem_plot".
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.tracking import within_band

from planner.report.runs import CONVERGING, DIVERGING, MODE_NAMES, PartRun, Sections

DPI = 100
C0 = 273.15  # K at 0 °C
WIDTH_IN = 11.5
LEFT_IN, RIGHT_IN, TOP_IN, BOTTOM_IN = 0.85, 3.1, 0.85, 0.55  # margins; the legends sit right of the axes
ROW_IN = 1.75
MODE_STYLE = {  # mode -> colour, alpha, legend text (the paper: heating red, cooling blue)
    "buffer": ("#7f7f7f", 0.14, "buffer layers (controller not yet on)"),
    "heating": ("#d62728", 0.13, "heating mode (power varied)"),
    "cooling": ("#1f77b4", 0.16, "cooling mode (dwell added)"),
    "blind": ("#ffbf00", 0.20, "camera lost: the plan's power and dwell (--on-camera-loss plan)"),
}
RUN_COLORS = {
    "closed-loop": "#d62728", "heating-only": "#ff7f0e", "uncontrolled": "#404040",
    "static-idt": "#1f77b4", "open-loop": "#2ca02c", "excite": "#8c564b",
}
SPARE_COLORS = ("#9467bd", "#17becf", "#bcbd22", "#e377c2", "#8c564b", "#7f7f7f")
TRANSITION_STYLE = dict(colors="#303030", linestyles=(0, (5, 3)), linewidths=0.8)
LEGEND = dict(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8, frameon=False,
              handlelength=1.8)


@dataclass(frozen=True)
class FigureInfo:
    """A saved figure: file, title, panel keys (one per axes, top to bottom, left to right)."""

    name: str
    path: Path
    title: str
    caption: str
    panels: tuple[str, ...]
    width_px: int
    height_px: int

    def to_json_dict(self) -> dict:
        return {"name": self.name, "path": str(self.path), "title": self.title, "caption": self.caption,
                "panels": list(self.panels), "width_px": self.width_px, "height_px": self.height_px}


# -- layout and common marks ---------------------------------------------------------------


def _figure(rows: list[str], cols: int = 1, sharey_rows: bool = False, row_in: float = ROW_IN,
            width_in: float = WIDTH_IN, top_in: float = TOP_IN):
    from matplotlib.figure import Figure

    h = top_in + BOTTOM_IN + row_in * len(rows)
    fig = Figure(figsize=(width_in, h), dpi=DPI)
    axs = fig.subplots(len(rows), cols, sharex=True, sharey="row" if sharey_rows else False, squeeze=False)
    fig.subplots_adjust(left=LEFT_IN / width_in, right=1 - RIGHT_IN / width_in, top=1 - top_in / h,
                        bottom=BOTTOM_IN / h, hspace=0.12, wspace=0.06)
    for i, key in enumerate(rows):
        for j in range(cols):
            ax = axs[i, j]
            ax.set_label(key if cols == 1 else f"{key}:{j}")
            ax.grid(True, color="0.88", linewidth=0.6)
            ax.set_axisbelow(True)
            ax.tick_params(labelsize=8)
    for j in range(cols):
        axs[-1, j].set_xlabel("layer", fontsize=9)
    return fig, axs


# A title longer than this (a long run id) runs into the two-column key at the top right (seen at
# 88 characters in tests/test_report_browser.py's figure): it is cut,
# and the full id stays in the subtitle's journal path.
TITLE_CHARS = 56


def _title(fig, title: str, subtitle: str = "") -> None:
    w, h = fig.get_size_inches()
    if len(title) > TITLE_CHARS:
        title = title[: TITLE_CHARS - 1] + "…"
    fig.text(LEFT_IN / w, 1 - 0.22 / h, title, ha="left", va="top", fontsize=11.5, weight="bold")
    if subtitle:
        fig.text(LEFT_IN / w, 1 - 0.50 / h, subtitle, ha="left", va="top", fontsize=8.5, color="0.3")


def _ylabel(ax, text: str) -> None:
    ax.set_ylabel(text, fontsize=9)


def _runs_of(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the True stretches of ``mask``."""
    m = np.concatenate([[0], np.asarray(mask, dtype=np.int8), [0]])
    d = np.diff(m)
    return np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]


def _shade_modes(ax, layer: np.ndarray, mode: np.ndarray) -> set[str]:
    """Shade the layers of each controller mode (one collection per mode); return the modes."""
    from matplotlib.collections import PolyCollection

    seen = set()
    for m, (color, alpha, _) in MODE_STYLE.items():
        mask = mode == m
        if not mask.any():
            continue
        seen.add(m)
        s, e = _runs_of(mask)
        x0, x1 = layer[s] - 0.5, layer[e - 1] + 0.5
        verts = [((a, 0), (a, 1), (b, 1), (b, 0)) for a, b in zip(x0.tolist(), x1.tolist())]
        ax.add_collection(PolyCollection(verts, facecolors=color, alpha=alpha, linewidths=0, zorder=0,
                                         transform=ax.get_xaxis_transform()), autolim=False)
    return seen


def _mark_transitions(ax, transitions) -> None:
    from matplotlib.collections import LineCollection

    if len(transitions) == 0:
        return
    segs = [((x, 0), (x, 1)) for x in np.asarray(transitions, dtype=float).tolist()]
    ax.add_collection(LineCollection(segs, transform=ax.get_xaxis_transform(), zorder=1, **TRANSITION_STYLE),
                      autolim=False)


def _label_sections(ax, secs: Sections | None) -> None:
    if secs is None or len(secs.kind) == 0:
        return
    span = float(secs.last[-1] - secs.first[0]) or 1.0
    for a, b, kind in zip(secs.first, secs.last, secs.kind):
        if kind not in (DIVERGING, CONVERGING) or (b - a) < 0.07 * span:
            continue
        ax.text((a + b) / 2, 0.95, kind, transform=ax.get_xaxis_transform(), ha="center", va="top",
                fontsize=7.5, color="0.3")


def _legend_keys(modes: set[str], transitions: bool, extra=()) -> tuple[list, list[str]]:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles, labels = [], []
    for m, (color, alpha, text) in MODE_STYLE.items():
        if m in modes:
            handles.append(Patch(facecolor=color, alpha=min(1.0, alpha * 2.5), linewidth=0))
            labels.append(text)
    if transitions:
        handles.append(Line2D([], [], color=TRANSITION_STYLE["colors"], linestyle=(0, (5, 3)), linewidth=0.8))
        labels.append("diverging/converging transition")
    for h, t in extra:
        handles.append(h)
        labels.append(t)
    return handles, labels


def _fig_legend(fig, handles, labels) -> None:
    """The key to shading and marks: top right, beside the title."""
    if not handles:
        return
    w, h = fig.get_size_inches()
    fig.legend(handles, labels, loc="upper right", bbox_to_anchor=(1 - 0.15 / w, 1 - 0.1 / h), fontsize=8,
               frameon=False, ncol=1 if len(handles) <= 2 else 2, handlelength=1.6, borderaxespad=0.0,
               columnspacing=1.2)


def _xlim(axs, first: float, last: float) -> None:
    pad = max(0.5, 0.01 * (last - first))
    for ax in np.ravel(axs):
        ax.set_xlim(first - pad, last + pad)


def _hm(minutes: float) -> str:
    """A duration for a legend: '17.4 min' or '4 h 48 min'."""
    if not np.isfinite(minutes):
        return "n/a"
    if minutes < 60:
        return f"{minutes:.1f} min"
    h = int(minutes // 60)
    return f"{h} h {minutes - 60 * h:.0f} min"


def _ylim0(ax, *series) -> None:
    """y from 0 to a little above the largest value (a constant series stays inside the frame)."""
    top = max([float(np.nanmax(v)) for v in series if np.size(v) and np.isfinite(v).any()] + [0.0])
    ax.set_ylim(0, top * 1.12 if top > 0 else 1.0)


def _short_path(path) -> str:
    """``runs/<id>/<file>`` for a file of a run (the workspace's name is noise in a figure)."""
    p = Path(str(path))
    return f"runs/{p.parent.name}/{p.name}" if p.parent.parent.name == "runs" else p.name


def _dwell_total(pr: PartRun) -> str:
    """The dwell total for a legend; on a plate whose other parts go on, the plate's too."""
    own = float(np.sum(pr.idt_s)) / 60
    plate = pr.plate_idt_s / 60
    if abs(plate - own) <= 1e-9 * max(plate, 1.0):
        return f"total {_hm(own)}"
    return f"{_hm(own)} in its layers (plate {_hm(plate)})"


def _celsius(k):
    return np.asarray(k, dtype=float) - C0


def _t_ref(ax, t_ref_k: float, label: bool = True) -> None:
    lo, hi = (t_ref_k * 0.99 - C0, t_ref_k * 1.01 - C0)
    # ±1 % is ±9 K on a 500 K axis: a faint fill alone vanished, so its edges are drawn too
    ax.axhspan(lo, hi, facecolor="#2ca02c", alpha=0.22, linewidth=0, zorder=0.5)
    for edge in (lo, hi):
        ax.axhline(edge, color="#2ca02c", linewidth=0.6, alpha=0.8, zorder=0.6)
    ax.axhline(t_ref_k - C0, color="black", linestyle=":", linewidth=0.9,
               label=f"T_ref {t_ref_k - C0:.0f} °C, band ±1 % (±{0.01 * t_ref_k:.1f} K)" if label else None)


def _rolling(x: np.ndarray, w: int) -> np.ndarray:
    """Trailing mean over the last ``w`` finite values (the paper's rolling average, window 8)."""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    c = np.concatenate([[0.0], np.cumsum(np.where(ok, x, 0.0))])
    n = np.concatenate([[0], np.cumsum(ok)])
    i = np.arange(1, x.size + 1)
    j = np.maximum(i - w, 0)
    cnt = n[i] - n[j]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, (c[i] - c[j]) / np.maximum(cnt, 1), np.nan)


def _pre_dwell_at_next(pr: PartRun) -> tuple[np.ndarray, np.ndarray]:
    """The temperature after layer k's recoat, before its dwell, placed at layer k + 1."""
    return pr.layer + 1, _celsius(pr.pre_idt_k)


def _save(fig, path: Path, name: str, title: str, caption: str) -> FigureInfo:
    from planner.workspace import atomic_files

    panels = tuple(ax.get_label() for ax in fig.axes)
    w, h = fig.get_size_inches()
    with atomic_files(Path(path)) as (tmp,):
        # tight: a long tick or axis label grows the image instead of being cut at its edge
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight", pad_inches=0.08)
    with open(path, "rb") as fh:  # the PNG's own size (IHDR), which tight cropping sets
        head = fh.read(24)
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    return FigureInfo(name, Path(path), title, caption, panels, width, height)


def run_colors(runs: list[PartRun]) -> list[str]:
    """A colour per run: by mode (the same everywhere in the report), spare ones for repeats."""
    used, out, spare = set(), [], list(SPARE_COLORS)
    for r in runs:
        c = RUN_COLORS.get(r.mode)
        if c is None or c in used:
            c = next((s for s in spare if s not in used), "#000000")
        used.add(c)
        out.append(c)
    return out


# -- one run ----------------------------------------------------------------------------------


def run_figure(pr: PartRun, secs: Sections | None, path: Path) -> FigureInfo:
    """Power, dwell, ILT (with the pre-dwell temperature), area and energy of one run's part."""
    rows = ["power", "dwell", "ilt"] + (["area"] if pr.area_mm2 is not None else []) + ["energy"]
    fig, axs = _figure(rows)
    ax = {k: axs[i, 0] for i, k in enumerate(rows)}
    x = pr.layer
    modes = set()
    trans = secs.transitions if secs is not None else []
    for a in axs[:, 0]:
        modes |= _shade_modes(a, x, pr.part_mode)
        _mark_transitions(a, trans)

    a = ax["power"]
    a.plot(x, pr.power_w, color="#b2182b", linewidth=1.0, label="laser power on the part")
    a.axhline(pr.power_min_w, color="0.4", linestyle="--", linewidth=0.7,
              label=f"process window {pr.power_min_w:g}..{pr.power_max_w:g} W")
    a.axhline(pr.power_max_w, color="0.4", linestyle="--", linewidth=0.7)
    lo, hi = pr.power_min_w, pr.power_max_w
    pad = 0.08 * max(hi - lo, 1.0)
    a.set_ylim(min(lo, np.nanmin(pr.power_w)) - pad, max(hi, np.nanmax(pr.power_w)) + pad)
    _ylabel(a, "power [W]")

    a = ax["dwell"]
    a.plot(x, pr.idt_s, color="#2166ac", linewidth=0.9, drawstyle="steps-mid",
           label=f"dwell after the recoat\n{_dwell_total(pr)}")
    _ylim0(a, pr.idt_s)
    _ylabel(a, "dwell (IDT) [s]")

    a = ax["ilt"]
    xp, pre = _pre_dwell_at_next(pr)
    a.plot(x, _celsius(pr.ilt_k), color="#d62728", linewidth=1.0, zorder=3, label="ILT, just before exposure")
    if np.any(pr.idt_s > 0):  # else the two are the same reading
        a.plot(xp, pre, color="#9467bd", linewidth=0.9, zorder=2, label="after the recoat, before the dwell")
    _t_ref(a, pr.t_ref_k)
    unread = _unread_spans(pr)
    for lo, hi in unread:  # layers without an ILT: the camera could not read the part
        a.axvspan(lo - 0.5, hi + 0.5, facecolor="0.85", hatch="//", edgecolor="0.6", linewidth=0, zorder=0)
    if unread:
        a.fill_between([], [], facecolor="0.85", hatch="//", edgecolor="0.6", label=f"no camera reading: {_spans_text(unread)}")
    m = _within_text(pr)
    a.plot([], [], " ", label=m)
    _ylabel(a, "temperature [°C]")

    if "area" in ax:
        a = ax["area"]
        a.plot(x, pr.area_mm2, color="black", linewidth=1.0, label="part cross-section")
        if pr.support_area_mm2 is not None and np.any(pr.support_area_mm2 > 0):
            a.plot(x, pr.support_area_mm2, color="0.45", linewidth=0.9, linestyle="--", label="supports")
        _ylim0(a, pr.area_mm2, pr.support_area_mm2)
        _label_sections(a, secs)
        _ylabel(a, "area [mm²]")

    a = ax["energy"]
    a.plot(x, pr.energy_j, color="#762a83", linewidth=0.9,
           label=f"laser energy per layer\ntotal {np.sum(pr.energy_j) / 1000:.1f} kJ")
    sup = pr.support_energy_j
    if np.any(sup > 0):
        a.plot(x, sup, color="#762a83", linewidth=0.8, linestyle="--",
               label=f"of which supports\n{np.sum(sup) / 1000:.1f} kJ")
    _ylim0(a, pr.energy_j)
    _ylabel(a, "energy [J]")

    for a in axs[:, 0]:
        a.legend(**LEGEND)
    _xlim(axs, x[0], x[-1])
    title = f"Run {pr.run}: {MODE_NAMES.get(pr.mode, pr.mode)}, part {pr.part}"
    stopped = "" if pr.finished else " (run stopped)"
    sub = f"T_ref {pr.t_ref_k - C0:.0f} °C; {len(x)} layers{stopped}; {_short_path(pr.journal)}"
    _title(fig, title, sub)
    _fig_legend(fig, *_legend_keys(modes, len(trans) > 0))
    caption = ("Per layer: laser power, dwell, ILT (red: just before the exposure; purple: after the previous "
               "layer's recoat, before its dwell), cross-section area and laser energy. Shading: controller mode; "
               "dashed lines: diverging/converging transitions of the area profile.")
    if unread:
        caption += (f" Hatched: layers {_spans_text(unread)} have no ILT: the camera could not read the part there "
                    "(its region of interest too small, or a camera fault; the run's journal warnings say which).")
    return _save(fig, path, path.stem, title, caption)


def _unread_spans(pr: PartRun) -> list[tuple[int, int]]:
    """(first, last) layer of each stretch without a measured ILT."""
    ks = pr.layer[~np.isfinite(pr.ilt_k)].astype(int)
    if ks.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(ks) != 1)
    return list(zip(np.r_[ks[0], ks[breaks + 1]].tolist(), np.r_[ks[breaks], ks[-1]].tolist()))


def _spans_text(spans: list[tuple[int, int]], most: int = 4) -> str:
    text = [f"{a}" if a == b else f"{a}..{b}" for a, b in spans[:most]]
    return ", ".join(text) + (" ..." if len(spans) > most else "")


def _within_short(pr: PartRun) -> str:
    within = within_band(pr.ilt_k, pr.t_ref_k)
    rise = f"rise {int(pr.layer[np.argmax(within)])}" if within.any() else "no rise"
    return f"{int(within.sum())} within 1 %, {rise}"


def _within_text(pr: PartRun) -> str:
    within = within_band(pr.ilt_k, pr.t_ref_k)
    rise = f"rise at layer {int(pr.layer[np.argmax(within)])}" if within.any() else "T_ref not reached"
    return f"within 1 %: {int(within.sum())} layers, {rise}"


# -- runs overlaid ----------------------------------------------------------------------------


def comparison_figure(runs: list[PartRun], secs: Sections | None, path: Path) -> FigureInfo:
    """Several runs of one part overlaid: power, dwell, ILT (and pre-dwell), area."""
    order = list(RUN_COLORS)  # switched, heating only, uncontrolled, static dwell, open loop, excitation
    runs = sorted(runs, key=lambda r: order.index(r.mode) if r.mode in order else len(order))
    area_run = next((r for r in runs if r.area_mm2 is not None), None)
    rows = ["power", "dwell", "ilt"] + (["area"] if area_run is not None else [])
    fig, axs = _figure(rows)
    ax = {k: axs[i, 0] for i, k in enumerate(rows)}
    colors = run_colors(runs)
    trans = secs.transitions if secs is not None else []
    for a in axs[:, 0]:
        _mark_transitions(a, trans)
    lo = min(r.power_min_w for r in runs)
    hi = max(r.power_max_w for r in runs)
    ax["power"].axhline(lo, color="0.4", linestyle="--", linewidth=0.7, label=f"process window {lo:g}..{hi:g} W")
    ax["power"].axhline(hi, color="0.4", linestyle="--", linewidth=0.7)
    any_pre = False
    for r, c in zip(runs, colors):
        ax["power"].plot(r.layer, r.power_w, color=c, linewidth=1.0, label=r.label)
        ax["dwell"].plot(r.layer, r.idt_s, color=c, linewidth=0.9, drawstyle="steps-mid",
                         label=f"{r.run}: {_dwell_total(r)}")
        if np.any(r.idt_s > 0):
            xp, pre = _pre_dwell_at_next(r)
            ax["ilt"].plot(xp, pre, color=c, linewidth=0.6, alpha=0.45)
            any_pre = True
        ax["ilt"].plot(r.layer, _celsius(r.ilt_k), color=c, linewidth=1.0, label=f"{r.run}: {_within_short(r)}")
    for t in sorted({r.t_ref_k for r in runs}):
        _t_ref(ax["ilt"], t)
    if any_pre:
        ax["ilt"].plot([], [], color="0.3", linewidth=0.6, alpha=0.45, label="thin: before the dwell")
    pad = 0.08 * max(hi - lo, 1.0)
    ax["power"].set_ylim(min(lo, min(np.nanmin(r.power_w) for r in runs)) - pad,
                         max(hi, max(np.nanmax(r.power_w) for r in runs)) + pad)
    _ylim0(ax["dwell"], *[r.idt_s for r in runs])
    _ylabel(ax["power"], "power [W]")
    _ylabel(ax["dwell"], "dwell (IDT) [s]")
    _ylabel(ax["ilt"], "ILT [°C]")
    if area_run is not None:
        a = ax["area"]
        a.plot(area_run.layer, area_run.area_mm2, color="black", linewidth=1.0, label=f"part {area_run.part}")
        if np.any(area_run.support_area_mm2 > 0):
            a.plot(area_run.layer, area_run.support_area_mm2, color="0.45", linestyle="--", linewidth=0.9,
                   label="supports")
        _ylim0(a, area_run.area_mm2, area_run.support_area_mm2)
        _label_sections(a, secs)
        _ylabel(a, "area [mm²]")
    for a in axs[:, 0]:
        a.legend(**LEGEND)
    first = min(int(r.layer[0]) for r in runs)
    last = max(int(r.layer[-1]) for r in runs)
    _xlim(axs, first, last)
    part = runs[0].part
    title = f"Runs compared, part {part}"
    t_refs = ", ".join(f"{t - C0:.0f}" for t in sorted({r.t_ref_k for r in runs}))
    _title(fig, title, f"{len(runs)} runs, T_ref {t_refs} °C: " + ", ".join(r.run for r in runs))
    _fig_legend(fig, *_legend_keys(set(), len(trans) > 0))
    caption = ("The runs of one part overlaid: laser power, dwell, ILT just before each exposure (thin: after the "
               "recoat, before the dwell) and the area profile with its diverging/converging transitions.")
    return _save(fig, path, path.stem, title, caption)


# -- plan against the run ---------------------------------------------------------------------


def plan_figure(plan, part: str, runs: list[PartRun], secs: Sections | None, area: tuple | None,
                path: Path) -> FigureInfo:
    """Planned against realised power, dwell and ILT of one part (plan: a ``Plan``)."""
    mine = plan.of_part(part)
    rows = ["power", "dwell", "ilt"] + (["area"] if area is not None else [])
    fig, axs = _figure(rows)
    ax = {k: axs[i, 0] for i, k in enumerate(rows)}
    trans = secs.transitions if secs is not None else []
    modes = set()
    if len(runs) == 1:
        for a in axs[:, 0]:
            modes |= _shade_modes(a, runs[0].layer, runs[0].part_mode)
    for a in axs[:, 0]:
        _mark_transitions(a, trans)
    colors = run_colors(runs)
    k = mine.layer
    ax["power"].plot(k, mine.power_w, color="black", linestyle="--", linewidth=1.1, label="planned (plan.csv)")
    ax["dwell"].plot(k, mine.idt_s, color="black", linestyle="--", linewidth=1.0, drawstyle="steps-mid",
                     label=f"planned: total {_hm(float(np.sum(mine.idt_s)) / 60)}")
    ax["ilt"].plot(k + 1, _celsius(mine.pre_idt_pred_k), color="black", linestyle=":", linewidth=0.8,
                   label="planned, before the dwell")
    ax["ilt"].plot(k, _celsius(mine.ilt_pred_k), color="black", linestyle="--", linewidth=1.1,
                   label="planned ILT (model)")
    for r, c in zip(runs, colors):
        ax["power"].plot(r.layer, r.power_w, color=c, linewidth=1.0, label=f"realised, {r.label}")
        ax["dwell"].plot(r.layer, r.idt_s, color=c, linewidth=0.9, drawstyle="steps-mid",
                         label=f"realised, {r.run}: {_dwell_total(r)}")
        ax["ilt"].plot(r.layer, _celsius(r.ilt_k), color=c, linewidth=1.0, label=f"measured, {r.run}")
    t_refs = sorted({r.t_ref_k for r in runs})
    for t in t_refs:
        _t_ref(ax["ilt"], t)
    _ylim0(ax["dwell"], mine.idt_s, *[r.idt_s for r in runs])
    _ylabel(ax["power"], "power [W]")
    _ylabel(ax["dwell"], "dwell (IDT) [s]")
    _ylabel(ax["ilt"], "ILT [°C]")
    if area is not None:
        a = ax["area"]
        a.plot(area[0], area[1], color="black", linewidth=1.0, label=f"part {part}")
        _ylim0(a, area[1])
        _label_sections(a, secs)
        _ylabel(a, "area [mm²]")
    for a in axs[:, 0]:
        a.legend(**LEGEND)
    _xlim(axs, int(k[0]), int(max(k[-1], max((r.layer[-1] for r in runs), default=k[-1]))))
    title = f"Plan against the run, part {part}"
    sub = ("plan.csv (dashed) against " + ", ".join(r.run for r in runs)) if runs else \
        "plan.csv alone: no reported run was driven by this plan"
    _title(fig, title, sub)
    _fig_legend(fig, *_legend_keys(modes, len(trans) > 0))
    caption = ("The feed-forward plan (planner optimize) beside the runs it drove: planned and realised power "
               "and dwell, the model's predicted ILT against the measured one.")
    return _save(fig, path, path.stem, title, caption)


# -- the fit ------------------------------------------------------------------------------------


FIT_COLORS = {"constant": "#1f77b4", "area": "#ff7f0e", "linear": "#2ca02c", "stack": "#9467bd"}


def _fit_name(kind: str) -> str:
    return {"stack": "stack model"}.get(kind, kind + " fit")


@dataclass(frozen=True)
class _PartRows:
    """One part's rows of a ``FitView``: ``sel`` (bool, per fit row), their layers, their areas
    [mm^2], and the fit range (FIRST, LAST) [layer]."""

    sel: np.ndarray
    layer: np.ndarray
    area_mm2: np.ndarray
    fit_layers: tuple[int, int]

    @property
    def in_range(self) -> np.ndarray:
        return (self.layer >= self.fit_layers[0]) & (self.layer <= self.fit_layers[1])


def fit_figure(fit, part: str, predictions: dict, actual: PartRun | None, secs: Sections | None,
               path: Path, t_ref_k: float) -> FigureInfo:
    """The paper's Fig. "idt_prediction": identified G_k and both fits, predicted against measured
    ILT with their MAPE, predicted against actual dwell with totals, and the area; the fit
    range shaded. ``fit``: a ``FitView``; ``predictions``: kind -> (layer, dwell needed [s]) of
    ``part`` (or empty); ``actual``: a closed-loop run of the part, or None."""
    rows = ["g", "ilt"] + (["dwell"] if predictions or actual is not None else []) + ["area"]
    fig, axs = _figure(rows)
    ax = {k: axs[i, 0] for i, k in enumerate(rows)}
    rows_p = fit.part == part
    pr = _PartRows(rows_p, fit.layer[rows_p], fit.area_m2[rows_p] * 1e6, tuple(fit.fit_layers))
    first, last = fit.fit_layers
    trans = secs.transitions if secs is not None else []
    for a in axs[:, 0]:
        a.axvspan(first, last, color="0.55", alpha=0.2, linewidth=0, zorder=0)
        _mark_transitions(a, trans)
    _g_panel(ax["g"], fit, pr)
    _ilt_panel(ax["ilt"], fit, pr)
    if "dwell" in ax:
        _dwell_panel(ax["dwell"], predictions, actual)
    a = ax["area"]
    a.plot(pr.layer, pr.area_mm2, color="black", linewidth=1.0, label=f"part {part}")
    _ylim0(a, pr.area_mm2)
    _label_sections(a, secs)
    _ylabel(a, "area [mm²]")
    for a in axs[:, 0]:
        a.legend(**LEGEND)
    _xlim(axs, int(pr.layer[0]), int(pr.layer[-1]))
    title = f"Thermal model fit, part {part}"
    sub = (f"log {_short_path(fit.source)}, fit on layers {first}..{last} ({fit.residual} residual); "
           f"dwell predicted to cool to T_ref {t_ref_k - C0:.0f} °C at nominal power")
    _title(fig, title, sub)
    _fig_legend(fig, *_legend_keys(set(), len(trans) > 0))
    caption = ("Row 1: the conductance G_k identified layer by layer, the constant, α/A + β and β + κA fits; row 2: "
               "the ILT predicted by each fit against the measured one (MAPE in kelvin); row 3: the dwell each "
               "fit predicts to cool every layer to T_ref against the dwell a closed-loop run added; row 4: "
               "the area. Grey: the fit range.")
    return _save(fig, path, path.stem, title, caption)


def _g_panel(a, fit, pr: _PartRows) -> None:
    """Row 1 of :func:`fit_figure`: the identified G_k [mW/K] and the lumped fits' G(A)."""
    first, last = pr.fit_layers
    g_id = fit.g_identified_w_per_k[pr.sel] * 1e3
    a.plot(pr.layer, g_id, linestyle="none", marker=".", markersize=2.5, color="0.3",
           label="identified G_k (ILT_k -> ILT_k+1)")
    fits_g = _g_fits(a, fit, pr)
    a.plot([], [], color="0.55", alpha=0.4, linewidth=6, label=f"fit range, layers {first}..{last}")
    # Identified G_k of tiny or nearly steady layers can be wild (ILT noise over a small dT/dG):
    # the axis holds the identified values inside 3 interquartile ranges of the quartiles (all of
    # a smooth profile) and the fits in their range; wilder points are clipped.
    finite = g_id[np.isfinite(g_id)]
    bulk = np.zeros(0)
    if finite.size:
        q1, q3 = np.percentile(finite, [25, 75])
        fence = finite[(finite >= q1 - 3 * (q3 - q1)) & (finite <= q3 + 3 * (q3 - q1))]
        bulk = np.array([fence.min(), fence.max()]) if fence.size else bulk
    ref = np.concatenate([bulk] + fits_g)
    ref = ref[np.isfinite(ref)]
    if ref.size:
        lo, hi = float(ref.min()), float(ref.max())
        pad = 0.1 * max(hi - lo, abs(hi) * 0.05, 1e-9)
        a.set_ylim(lo - pad, hi + pad)
    _ylabel(a, "G [mW/K]")


def _g_fits(a, fit, pr: _PartRows) -> list[np.ndarray]:
    """The converged lumped fits' G [mW/K] over the part's layers, drawn; each fit's values in the
    fit range (all of them if none is), for the axis."""
    x, area_mm2, fits_g = pr.layer, pr.area_mm2, []
    in_range = pr.in_range
    if fit.fits["constant"].converged:
        gam = fit.fits["constant"].params["gamma"] * 1e3
        a.axhline(gam, color=FIT_COLORS["constant"], linewidth=1.3, label=f"constant fit: G = {gam:.3g} mW/K")
        fits_g.append(np.array([gam]))
    if fit.fits["area"].converged:
        al, be = fit.fits["area"].params["alpha"], fit.fits["area"].params["beta"]
        g_raw = (al / (area_mm2 * 1e-6) + be) * 1e3
        g_a = np.maximum(g_raw, 0.0)  # what prediction uses (thermal.conductance.effective_g)
        floored = " (floored at 0 as\nthe model uses it)" if np.any(g_raw < 0) else ""
        a.plot(x, g_a, color=FIT_COLORS["area"], linewidth=1.3,
               label=f"area fit: G = α/A + β{floored}\nα = {al:.3g} W m²/K, β = {be * 1e3:.3g} mW/K")
        fits_g.append(g_a[in_range] if in_range.any() else g_a)
    if fit.fits.get("linear") is not None and fit.fits["linear"].converged:
        be, ka = fit.fits["linear"].params["beta"], fit.fits["linear"].params["kappa"]
        g_raw = (be + ka * area_mm2 * 1e-6) * 1e3
        g_l = np.maximum(g_raw, 0.0)
        floored = " (floored at 0)" if np.any(g_raw < 0) else ""
        a.plot(x, g_l, color=FIT_COLORS["linear"], linewidth=1.3,
               label=f"linear fit: G = β + κA{floored}\nβ = {be * 1e3:.3g} mW/K, κ = {ka:.3g} W/(m² K)")
        fits_g.append(g_l[in_range] if in_range.any() else g_l)
    return fits_g


def _ilt_panel(a, fit, pr: _PartRows) -> None:
    """Row 2 of :func:`fit_figure`: the measured ILT [°C] and each converged fit's prediction."""
    a.plot(pr.layer, _celsius(fit.ilt_k[pr.sel]), color="black", linewidth=1.0, label="measured (fit's build log)")
    for kind, pf in fit.fits.items():
        if not pf.converged:
            continue
        a.plot(pr.layer, _celsius(pf.ilt_pred_k[pr.sel]), color=FIT_COLORS[kind], linewidth=1.1,
               label=f"{_fit_name(kind)}: MAPE {pf.mape_pct:.2f} %\n(in fit range {pf.mape_in_pct:.2f} %)")
    _ylabel(a, "ILT [°C]")


def _dwell_panel(a, predictions: dict, actual: PartRun | None) -> None:
    """Row 3 of :func:`fit_figure`: the dwell [s] each fit predicts, and a closed-loop run's."""
    for kind, (layer, need) in predictions.items():
        a.plot(layer, need, color=FIT_COLORS[kind], linewidth=1.0, drawstyle="steps-mid",
               label=f"predicted, {_fit_name(kind)}: total {_hm(float(np.nansum(need)) / 60)}")
    if actual is not None:
        a.plot(actual.layer, actual.idt_s, color="#d62728", linewidth=0.9, drawstyle="steps-mid",
               label=f"actual, run {actual.run}: {_dwell_total(actual)}")
    _ylim0(a, *[v[1] for v in predictions.values()], *([actual.idt_s] if actual is not None else []))
    _ylabel(a, "dwell (IDT) [s]")


# -- the supports study ---------------------------------------------------------------------


def study_figure(runs: list[PartRun], titles: list[str], path: Path) -> FigureInfo:
    """The paper's Fig. "supported_unsupported_comparison": one column per build, rows power,
    dwell (raw and rolling mean of 8), ILT (raw and rolling mean), area, energy."""
    rows = ["power", "dwell", "ilt", "area", "energy"]
    fig, axs = _figure(rows, cols=len(runs), sharey_rows=True, row_in=1.6, width_in=13.0, top_in=1.05)
    modes = set()
    for j, (r, head) in enumerate(zip(runs, titles)):
        col = axs[:, j]
        for a in col:
            modes |= _shade_modes(a, r.layer, r.part_mode)
        col[0].set_title(head, fontsize=10)
        a = col[0]
        a.plot(r.layer, r.power_w, color="#b2182b", linewidth=1.0, label="laser power on the part")
        a.axhline(r.power_min_w, color="0.4", linestyle="--", linewidth=0.7,
                  label=f"process window {r.power_min_w:g}..{r.power_max_w:g} W")
        a.axhline(r.power_max_w, color="0.4", linestyle="--", linewidth=0.7)
        a = col[1]
        a.plot(r.layer, r.idt_s, color="#74c476", linewidth=0.8, label="dwell per layer")
        a.plot(r.layer, _rolling(r.idt_s, 8), color="#006d2c", linewidth=1.1, label="rolling mean (8 layers)")
        a.text(0.02, 0.92, _dwell_total(r), transform=a.transAxes, ha="left", va="top", fontsize=8.5,
               bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=1.5))
        a = col[2]
        a.plot(r.layer, _celsius(r.ilt_k), color="#fc9272", linewidth=0.8, label="ILT per layer")
        a.plot(r.layer, _celsius(_rolling(r.ilt_k, 8)), color="#a50f15", linewidth=1.1,
               label="rolling mean (8 layers)")
        _t_ref(a, r.t_ref_k, label=(j == len(runs) - 1))
        a.text(0.98, 0.06, _within_text(r), transform=a.transAxes, ha="right", va="bottom", fontsize=8.5,
               bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=1.5))
        a = col[3]
        if r.area_mm2 is not None:
            a.plot(r.layer, r.area_mm2, color="black", linewidth=1.0, label="part")
            if np.any(r.support_area_mm2 > 0):
                a.plot(r.layer, r.support_area_mm2, color="0.45", linestyle="--", linewidth=0.9, label="supports")
        a = col[4]
        a.fill_between(r.layer, 0, r.energy_j, color="#9e9ac8", alpha=0.22, linewidth=0, step="mid")
        a.plot(r.layer, r.energy_j, color="#54278f", linewidth=0.9, label="laser energy per layer (part + supports)")
        sup = r.support_energy_j
        if np.any(sup > 0):
            a.plot(r.layer, sup, color="#54278f", linewidth=0.8, linestyle="--", label="of which supports")
        a.text(0.02, 0.92, f"total {np.sum(r.energy_j) / 1000:.1f} kJ", transform=a.transAxes, ha="left",
               va="top", fontsize=8.5, bbox=dict(facecolor="white", edgecolor="none", alpha=0.8, pad=1.5))
    for i, key in enumerate(rows):
        if key in ("dwell", "area", "energy"):  # the row shares y
            series = {"dwell": [r.idt_s for r in runs], "energy": [r.energy_j for r in runs],
                      "area": [v for r in runs for v in (r.area_mm2, r.support_area_mm2) if v is not None]}[key]
            _ylim0(axs[i, 0], *series)
        _ylabel(axs[i, 0], {"power": "power [W]", "dwell": "dwell (IDT) [s]", "ilt": "ILT [°C]",
                            "area": "area [mm²]", "energy": "energy [J]"}[key])
        # One legend per row, right of the last column: the series are the same in each column.
        handles, labels = {}, []
        for a in axs[i, :]:
            for h, lab in zip(*a.get_legend_handles_labels()):
                if lab not in handles:
                    handles[lab] = h
                    labels.append(lab)
        axs[i, -1].legend([handles[lab] for lab in labels], labels, **LEGEND)
    _xlim(axs, min(int(r.layer[0]) for r in runs), max(int(r.layer[-1]) for r in runs))
    title = f"Supports against dwell, part {runs[0].part}"
    _title(fig, title, f"switched controller on the virtual machine, T_ref {runs[0].t_ref_k - C0:.0f} °C")
    _fig_legend(fig, *_legend_keys(modes, False))
    caption = ("The same part built without and with line supports under the switched controller: laser power, "
               "dwell (light: per layer, dark: rolling mean of 8 layers, total in the box), ILT, cross-section "
               "area of the part and its supports, laser energy per layer (total in the box). Shading: mode.")
    return _save(fig, path, path.stem, title, caption)


# -- the MPC's model ----------------------------------------------------------------------------


def model_figure(run: str, records: dict[int, dict], path: Path) -> FigureInfo | None:
    """The drift of a run's online model and the MPC's offset, from the journal's policy_layers
    (``records``: layer -> record): the conductance parameters (those of the model's kind, SI,
    and the absorptivity [1] if estimated) per layer, the one-step bias [K] per
    part, and each solve's time [ms].
    None when the run kept no such record (not an MPC run)."""
    layers = np.array(sorted(records), dtype=int)
    if layers.size == 0:
        return None
    recs = [records[int(k)] for k in layers]
    has_model = any("model" in r for r in recs)
    has_bias = any("bias_k" in r for r in recs)
    solved = [(k, r["mpc"]) for k, r in zip(layers, recs) if "mpc" in r]
    if not (has_model or has_bias or solved):
        return None
    params = list(dict.fromkeys(p for r in recs for p in r.get("model", {})))
    stack = any("ilt_model_k" in r for r in recs)  # the stack model's window (planner.runtime.stackmpc)
    units = {"alpha": "W m²/K", "beta": "W/K", "gamma": "W/K", "kappa": "W/(m² K)", "absorptivity": "1",
             "powder_effusivity_w_s05_per_m2_k": "W s^0.5/(m² K)", "top_loss_w_per_m2_k": "W/(m² K)",
             "plate_conductivity_w_per_m_k": "W/(m K)"}
    names = {"powder_effusivity_w_s05_per_m2_k": "powder effusivity", "top_loss_w_per_m2_k": "top loss",
             "plate_conductivity_w_per_m_k": "plate conductivity"}
    rows = [f"model:{p}" for p in params] + (["bias"] if has_bias else []) + (["solve"] if solved else [])
    fig, axs = _figure(rows)
    ax = {k: axs[i, 0] for i, k in enumerate(rows)}
    for p in params:
        v = np.array([r.get("model", {}).get(p, np.nan) for r in recs], float)
        a = ax[f"model:{p}"]
        a.plot(layers, v, color="#1b7837", linewidth=1.0, label=f"online estimate of {names.get(p, p)}\n"
               f"start {v[np.isfinite(v)][0]:.3g}, end {v[np.isfinite(v)][-1]:.3g} {units.get(p, '')}")
        _ylabel(a, f"{names.get(p, p)} [{units.get(p, '')}]")
    if has_bias:
        a = ax["bias"]
        parts = sorted({p for r in recs for p in r.get("bias_k", {})})
        for part, color in zip(parts, SPARE_COLORS):
            v = np.array([r.get("bias_k", {}).get(part, np.nan) for r in recs], float)
            what = "measured ILT - model state" if stack else "one-step model error"
            a.plot(layers, v, color=color, linewidth=0.9, label=f"{what}, filtered:\n{part}")
        a.axhline(0.0, color="0.4", linewidth=0.7)
        _ylabel(a, "model bias [K]")
    if solved:
        a = ax["solve"]
        k = np.array([s[0] for s in solved])
        ms = np.array([s[1]["total_ms"] for s in solved], float)
        fb = np.array([bool(s[1]["fallback"]) for s in solved])
        # Which solver solved the layer (journals before the Newton method have no "solver": IPOPT)
        used = np.array([s[1].get("solver", "ipopt") for s in solved])
        kinds = (("newton", "#2166ac", "Newton"), ("ipopt", "#e08214", "IPOPT"),
                 ("projected-newton", "#2166ac", "projected Newton (QP)"))
        for sel, color, what in ((used == key, color, what) for key, color, what in kinds):
            if sel.any():
                a.plot(k[sel], ms[sel], ".", color=color, markersize=2.5,
                       label=f"{what}: {sel.sum()} layers, median\n{np.median(ms[sel]):.1f} ms, "
                             f"max {np.max(ms[sel]):.1f} ms")
        if fb.any():
            a.plot(k[fb], ms[fb], "x", color="#b2182b", markersize=4, label=f"fell back to the law ({fb.sum()})")
        if np.nanmax(ms) > 20 * max(np.nanmin(ms), 1e-3):
            a.set_yscale("log")  # Newton's ~1 ms and IPOPT's tens of ms on one axis
        else:
            _ylim0(a, ms)
        _ylabel(a, "MPC step [ms]")
    for a in axs[:, 0]:
        a.legend(**LEGEND)
    _xlim(axs, layers[0], layers[-1])
    title = f"Run {run}: the MPC's model during the build"
    _title(fig, title, "from the journal's policy_layers")
    if stack:
        caption = ("Per layer: the layer-stack model's parameters (refitted on the build's own readings every few "
                   "dozen layers, when the online model is on), the filtered difference between the measured ILT "
                   "and the model's state that the MPC adds to its window, and the wall-clock time of each heating "
                   "layer's step (crosses: fallback to the feedback law).")
    else:
        caption = ("Per layer: the online model's conductance parameters (RLS with forgetting on every measured "
                   "ILT pair), the filtered one-step error the MPC adds to its model, and the wall-clock time of "
                   "each heating layer's solve and overhead, by the solver that solved it (crosses: fallback to "
                   "the feedback law).")
    return _save(fig, path, path.stem, title, caption)


# -- the control study ------------------------------------------------------------------------


def control_figure(runs: dict[tuple[str, str], PartRun], legends: dict[str, str], path: Path) -> FigureInfo:
    """`planner study control`: one column per case (nominal, mismatch), the controllers
    overlaid; rows ILT (rolling mean of 8 layers), power, dwell (rolling mean of 8)."""
    cases = list(dict.fromkeys(c for c, _ in runs))
    names = list(dict.fromkeys(n for _, n in runs))
    colors = dict(zip(names, ("#d62728", "#1f77b4", "#2ca02c", "#9467bd")))
    rows = ["ilt", "power", "dwell"]
    fig, axs = _figure(rows, cols=len(cases), sharey_rows=True, row_in=2.0, width_in=13.0, top_in=1.05)
    for j, case in enumerate(cases):
        axs[0, j].set_title(case, fontsize=10)
        for name in names:
            r = runs.get((case, name))
            if r is None:
                continue
            c = colors[name]
            axs[0, j].plot(r.layer, _celsius(_rolling(r.ilt_k, 8)), color=c, linewidth=1.0,
                           label=f"{legends.get(name, name)}")
            axs[1, j].plot(r.layer, r.power_w, color=c, linewidth=0.8, label=legends.get(name, name))
            axs[2, j].plot(r.layer, _rolling(r.idt_s, 8), color=c, linewidth=0.9,
                           label=f"{legends.get(name, name)}: {_dwell_total(r)}")
        any_run = next(runs[(case, n)] for n in names if (case, n) in runs)
        _t_ref(axs[0, j], any_run.t_ref_k, label=(j == len(cases) - 1))
    _ylabel(axs[0, 0], "ILT, rolling 8 [°C]")
    _ylabel(axs[1, 0], "power [W]")
    _ylabel(axs[2, 0], "dwell, rolling 8 [s]")
    for i in range(len(rows)):
        axs[i, -1].legend(**LEGEND)
    first = next(iter(runs.values()))
    _xlim(axs, min(int(r.layer[0]) for r in runs.values()), max(int(r.layer[-1]) for r in runs.values()))
    title = f"Control study, part {first.part}"
    _title(fig, title, f"virtual machine, T_ref {first.t_ref_k - C0:.0f} °C; columns: machine as configured "
                       "and with the mismatch")
    caption = ("The switched controller, the switched controller with the MPC heating mode, and with the MPC "
               "and the online model, on the virtual machine as configured and on the mismatch machine: ILT "
               "(rolling mean of 8 layers), power and dwell per layer.")
    return _save(fig, path, path.stem, title, caption)


# -- planner layout ----------------------------------------------------------------------------


def layout_figure(rows: list[dict], layout: dict, path: Path) -> FigureInfo:
    """``planner layout``'s choice: per part, every planned candidate's predicted build time alone
    [h] against its support volume [mm^3] with the Pareto front and the chosen one (left), and the
    plate seen from above with each chosen footprint, its scan order and its place (right).
    ``rows``: layout.csv's rows (text, as read); ``layout``: layout.json's "layout"."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon, Rectangle

    w, h = WIDTH_IN, 5.2
    fig = Figure(figsize=(w, h), dpi=DPI)
    front_ax, plate_ax = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.25, 1.0]})
    fig.subplots_adjust(left=LEFT_IN / w, right=0.97, top=1 - TOP_IN / h, bottom=0.75 / h, wspace=0.28)
    front_ax.set_label("front")
    plate_ax.set_label("plate")
    parts = [p["part"] for p in layout["parts"]]
    colors = {p: (SPARE_COLORS + tuple(RUN_COLORS.values()))[i % 12] for i, p in enumerate(parts)}
    for pid in parts:
        mine = [r for r in rows if r["part"] == pid and r["status"] == "ok"]
        t = np.array([float(r["build_time_h"]) for r in mine])
        v = np.array([float(r["support_volume_mm3"]) for r in mine])
        front = np.array([r["pareto"] == "true" for r in mine])
        chosen = np.array([r["chosen"] == "true" for r in mine])
        c = colors[pid]
        front_ax.scatter(t, v, s=14, color=c, alpha=0.45, linewidths=0)
        order = np.argsort(t[front])
        front_ax.plot(t[front][order], v[front][order], "-o", color=c, markersize=4, linewidth=1.1,
                      label=f"{pid}: front ({int(front.sum())} of {len(mine)})")
        front_ax.scatter(t[chosen], v[chosen], s=140, marker="*", color=c, edgecolors="black", linewidths=0.6,
                         zorder=5)
    front_ax.scatter([], [], s=110, marker="*", color="white", edgecolors="black", label="chosen")
    front_ax.set_xlabel("predicted build time alone [h]", fontsize=9)
    _ylabel(front_ax, "support volume [mm³]")
    front_ax.grid(True, color="0.88", linewidth=0.6)
    front_ax.tick_params(labelsize=8)
    front_ax.legend(fontsize=7.5, frameon=False, loc="best")

    half = layout["plate_size_mm"] / 2
    plate_ax.add_patch(Rectangle((-half, -half), 2 * half, 2 * half, fill=False, edgecolor="0.3", linewidth=1.0))
    for p in layout["parts"]:
        poly = np.array(p["footprint_mm"])
        plate_ax.add_patch(Polygon(poly, closed=True, facecolor=colors[p["part"]], alpha=0.55,
                                   edgecolor="black", linewidth=0.7))
        cx, cy = p["centre_mm"]
        plate_ax.text(cx, cy, f"{p['order']}: {p['part']}", ha="center", va="center", fontsize=7.5)
    pts = np.concatenate([np.array(p["footprint_mm"]) for p in layout["parts"]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = max(0.15 * float((hi - lo).max()), 5.0)
    span = float((hi - lo).max()) / 2 + pad
    mid = (lo + hi) / 2
    plate_ax.set_xlim(max(mid[0] - span, -half - 1), min(mid[0] + span, half + 1))
    plate_ax.set_ylim(max(mid[1] - span, -half - 1), min(mid[1] + span, half + 1))
    plate_ax.set_aspect("equal")
    plate_ax.set_xlabel("x [mm]", fontsize=9)
    _ylabel(plate_ax, "y [mm]")
    plate_ax.tick_params(labelsize=8)
    plate_ax.grid(True, color="0.88", linewidth=0.6)
    _title(fig, "Layout: candidates and the chosen plate",
           f"plate {layout['build_time_h']:.3f} h predicted (one after another {layout['sequential_build_time_h']:.3f} h); "
           f"scan order {', '.join(layout['order'])}; spacing {layout['spacing_mm']:g} mm")
    return _save(fig, path, "layout", "Layout",
                 "Left: every planned candidate orientation of each part, its predicted build time alone against "
                 "its support volume, the Pareto front joined and the chosen one starred. Right: the plate from "
                 "above (zoomed to the parts), each part's footprint where it is placed, numbered in scan order.")
