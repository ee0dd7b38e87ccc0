"""Slice + hatch + exposure: planner against PySLM and against manifold3d's bare slice + area.

    .venv/bin/python benchmarks/slice.py            # all meshes, ~4 min on a 2-core machine
    .venv/bin/python benchmarks/slice.py --only totem --pyslm-budget 10

For each mesh, in one process (interpreter start-up and imports excluded, one warm-up call
before timing):

- planner: ``slice_plate([part], Config())`` after ``load_part``: sections at every layer's
  mid-plane, hatch vectors clipped exactly (0.1 mm, 0 deg then +90 deg per layer) and the
  layer table with exposure times. Loading (read, check, repair, manifold) is timed apart,
  and the ratio with the load counted (planner's load + slice against PySLM's) is printed too.
- PySLM (``pip install -e '.[bench]'``): the same layers at the same mid-planes, each
  ``Part.getVectorSlice(z)`` then ``Hatcher.hatch`` (one contour on the section itself, no
  spot compensation or offsets, hatches at 0.1 mm, 0 deg then +90 deg per layer), summing
  the hatch length per layer. Where all layers would take longer than --pyslm-budget, an
  evenly spread subset of layer pairs is timed and scaled to all layers (said in the table).
- manifold3d: ``solid.slice(z).area()`` at the same mid-planes on the same solid: the floor
  for this work, since planner's sections are manifold3d's.

Timings are medians of several repetitions (fewer for PySLM). The answers are checked to be
the same work: planner's total hatch length against PySLM's over the same layers.
A benchmark prints ratios; it asserts nothing about seconds (style.md).
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import os
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from measure import cpu_model, median_time, timings_cpu  # benchmarks/measure.py

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "meshes"

# Goals of issue 2 on the 2-core reference machine.
TOTEM_GOAL_S = 0.15
PYSLM_RATIO_GOAL = 25.0
MANIFOLD_RATIO_GOAL = 3.0
AGREE_PCT = 2.0  # planner's and PySLM's scan-line grids differ by an offset, so totals differ a little


@dataclass
class Row:
    name: str
    triangles: int
    layers: int
    load_s: float
    planner_s: float
    manifold_s: float
    pyslm_s: float | None = None
    pyslm_load_s: float | None = None
    pyslm_layers: int | None = None  # layers PySLM actually ran (== layers unless extrapolated)
    hatch_diff_pct: float | None = None
    hatch_planner_m: float | None = None
    hatch_pyslm_m: float | None = None
    user_cpu_s: float | None = None  # planner's load_part + slice_plate in one go, CPU seconds (median)
    pyslm_cpu_s: float | None = None  # PySLM's load + all layers, CPU seconds (scaled like pyslm_s)

    @property
    def with_load(self) -> float | None:
        """PySLM's load + slice + hatch over planner's load + slice + hatch (issue 17 item 7:
        the ratio a user sees, reading and repairing the mesh counted)."""
        if self.pyslm_s is None or self.pyslm_load_s is None:
            return None
        return (self.pyslm_load_s + self.pyslm_s) / (self.load_s + self.planner_s)

    @property
    def with_load_cpu(self) -> float | None:
        """The same in CPU time: both run on one thread, so this is what a machine without the
        other sessions' jobs gives (wall times under a load of 6 on 2 cores swing by 2x)."""
        if self.user_cpu_s is None or self.pyslm_cpu_s is None:
            return None
        return self.pyslm_cpu_s / self.user_cpu_s


def reps_for(seconds: float, cap: int) -> int:
    """Enough repetitions for a steady median without spending more than ~10 s on one number."""
    if seconds <= 0:
        return cap
    return max(min(3, cap), int(min(cap, 10.0 / seconds)))


def twisted_column(folder: Path) -> Path:
    """A >= 200k-triangle test part, built the same way every run: a 20 mm column whose wavy
    24 mm outline (600 vertices) with four 4 mm bores is twisted by 120 deg over 151 slabs
    (manifold3d extrude), so every side triangle is non-planar to its neighbours and each
    section has 5 loops of ~850 vertices, as a meshed freeform CAD part would."""
    import manifold3d as m3
    import trimesh

    t = np.linspace(0.0, 2.0 * np.pi, 600, endpoint=False)
    outer = np.c_[np.cos(t), np.sin(t)] * (12.0 * (1.0 + 0.08 * np.cos(6.0 * t)))[:, None]
    h = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    holes = [
        np.c_[6.0 * np.cos(a) + 2.0 * np.cos(-h), 6.0 * np.sin(a) + 2.0 * np.sin(-h)]
        for a in np.arange(4) * np.pi / 2.0
    ]
    cs = m3.CrossSection([outer, *holes])  # holes run clockwise: the Positive rule cuts them
    solid = cs.extrude(20.0, n_divisions=150, twist_degrees=120.0)
    mesh = solid.to_mesh()
    tm = trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts), process=False)
    path = folder / "twisted_column.stl"
    tm.export(path)
    return path


def sphere_three_bores(folder: Path) -> Path:
    """Issue 17 item 7's part, built the same way every run: a 20 mm sphere (manifold3d,
    440 segments per turn) minus three 4 mm through-bores (128 segments), along x at
    z_c - 4 mm, along y at z_c + 4 mm and along z through the centre: 94,144 triangles, as
    binary STL (float32, as an exporter writes it)."""
    import manifold3d as m3

    ball = m3.Manifold.sphere(10.0, 440)
    bores = [m3.Manifold.cylinder(24.0, 2.0, -1.0, 128, True).rotate(r).translate(t)
             for r, t in (((0, 90, 0), (0, 0, -4.0)), ((90, 0, 0), (0, 0, 4.0)), ((0, 0, 0), (0, 0, 0)))]
    mesh = (ball - m3.Manifold.batch_boolean(bores, m3.OpType.Add)).to_mesh()
    corners = np.asarray(mesh.vert_properties)[:, :3][np.asarray(mesh.tri_verts)]
    records = np.zeros(len(corners), dtype=[("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
    records["corners"] = corners
    path = folder / "sphere_three_bores.stl"
    with open(path, "wb") as fh:
        fh.write(b"\0" * 80 + np.uint32(len(records)).tobytes())
        records.tofile(fh)
    return path


def meshes(folder: Path) -> list[tuple[str, Path]]:
    return [
        ("totem", ROOT / "examples/stl/totem.stl"),
        ("inverted_pyramid", ROOT / "examples/stl/inverted_pyramid.stl"),
        ("pyslm_frameGuide", SHARED / "pyslm_frameGuide.stl"),
        ("trimesh_counter", SHARED / "trimesh_counter.unitsmm.STL"),
        ("twisted_column", twisted_column(folder)),
        ("sphere_three_bores", sphere_three_bores(folder)),
    ]


# --- planner and the manifold3d floor ----------------------------------------------------


def load_planner(path: Path):
    """(part, median seconds of load_part)."""
    from planner.slicing.mesh import load_part

    once = time.perf_counter()
    part = load_part(path)
    once = time.perf_counter() - once
    load_s, part = median_time(lambda: load_part(path), reps_for(once, 3), warmup=0)
    return part, load_s


def user_cpu(path: Path, cfg, reps: int = 5) -> float:
    """Median CPU seconds of ``load_part`` + ``slice_plate`` in one go: what `planner slice`
    does in its process, reading and repairing counted (issue 17 item 7)."""
    from planner.slicing.mesh import load_part
    from planner.slicing.slicer import slice_plate

    _, cpu, _ = timings_cpu(lambda: slice_plate([load_part(path)], cfg).table, reps, warmup=1)
    return statistics.median(cpu)


def run_planner_and_floor(part, cfg, cap: int):
    """(layer table, planner median s, manifold3d bare median s, bare areas [mm^2]).

    The two are timed in alternation, planner then floor in each round, so that load from
    other processes on the machine falls on both alike and their ratio stays fair.
    """
    from planner.slicing.sections import layer_count, mid_planes_mm
    from planner.slicing.slicer import slice_plate

    solid = part.solid
    z_mm = mid_planes_mm(layer_count(part.height_mm, cfg.process.layer_thickness_mm),
                         cfg.process.layer_thickness_mm)

    def planner():
        return slice_plate([part], cfg).table

    def bare():
        return np.array([solid.slice(float(z)).area() for z in z_mm])

    t0 = time.perf_counter()
    planner()
    bare()  # warm-up of both, and the size of one round
    reps = reps_for(time.perf_counter() - t0, cap)
    times: dict[str, list[float]] = {"planner": [], "bare": []}
    out = {}
    for _ in range(reps):
        for key, fn in (("planner", planner), ("bare", bare)):
            t0 = time.perf_counter()
            out[key] = fn()
            times[key].append(time.perf_counter() - t0)
    return out["planner"], statistics.median(times["planner"]), statistics.median(times["bare"]), out["bare"]


# --- PySLM ------------------------------------------------------------------------------


def pyslm_available() -> bool:
    try:
        import pyslm  # noqa: F401
        import pyslm.hatching  # noqa: F401
    except ImportError:
        return False
    return True


def pyslm_part(path: Path):
    import pyslm

    part = pyslm.Part(path.stem)
    part.setGeometry(str(path))
    part.dropToPlatform()
    part.geometry  # applies the transform now, not inside the first timed slice
    return part


def pyslm_hatcher(spacing_mm: float):
    from pyslm import hatching

    h = hatching.Hatcher()
    h.hatchDistance = spacing_mm
    h.hatchAngle = 0.0
    # One contour on the section itself and hatches filling all of it: planner's work.
    h.spotCompensation = 0.0
    h.contourOffset = 0.0
    h.volumeOffsetHatch = 0.0
    h.numOuterContours = 1
    h.numInnerContours = 0
    return h


def pyslm_layers(part, hatcher, z_mm: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """Hatch length [mm] of each given layer, PySLM's way."""
    from pyslm.geometry import HatchGeometry

    out = np.zeros(len(z_mm))
    for i, (z, a) in enumerate(zip(z_mm, angle_deg)):
        hatcher.layerAngleIncrement = float(a)
        layer = hatcher.hatch(part.getVectorSlice(float(z)))
        if layer is None:
            continue
        for geom in layer.geometry:
            if isinstance(geom, HatchGeometry):
                c = np.asarray(geom.coords).reshape(-1, 2, 2)
                out[i] += np.hypot(*(c[:, 1] - c[:, 0]).T).sum()
    return out


def layer_pairs(n: int, m: int) -> np.ndarray:
    """About m layer indices in evenly spread consecutive pairs, so both hatch angles count."""
    starts = np.unique(np.linspace(0, max(n - 2, 0), max(m // 2, 1)).round().astype(int))
    return np.unique(np.concatenate([starts, np.minimum(starts + 1, n - 1)]))


def run_pyslm(path: Path, z_mm, angle_deg, spacing_mm: float, budget_s: float):
    """(seconds for all layers, load s, layer indices run, hatch mm of those layers, CPU
    seconds of load + all layers)."""
    n = len(z_mm)
    t0 = time.perf_counter()
    part = pyslm_part(path)
    once = time.perf_counter() - t0
    load_wall, load_cpu, part = timings_cpu(lambda: pyslm_part(path), reps_for(once, 3), warmup=0)
    load_s = statistics.median(load_wall)
    hatcher = pyslm_hatcher(spacing_mm)
    pyslm_layers(part, hatcher, z_mm[n // 2: n // 2 + 2], angle_deg[n // 2: n // 2 + 2])  # warm-up
    pilot = layer_pairs(n, 16)
    t0 = time.perf_counter()
    pyslm_layers(part, hatcher, z_mm[pilot], angle_deg[pilot])
    estimate = (time.perf_counter() - t0) / len(pilot) * n
    if estimate <= budget_s:
        idx = np.arange(n)
        reps = 3 if estimate < 20.0 else 1
    else:
        idx = layer_pairs(n, max(int(n * budget_s / estimate), 16))
        reps = 1
    wall, cpu, hatch = timings_cpu(lambda: pyslm_layers(part, hatcher, z_mm[idx], angle_deg[idx]), reps, warmup=0)
    scale = n / len(idx)
    cpu_s = statistics.median(load_cpu) + statistics.median(cpu) * scale
    return statistics.median(wall) * scale, load_s, idx, hatch, cpu_s


# --- report -----------------------------------------------------------------------------


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("lpbf-ilt-planner", "numpy", "trimesh", "manifold3d", "shapely", "pythonslm", "pyclipr"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def table(rows: list[Row]) -> str:
    head = ["mesh", "triangles", "layers", "planner s", "PySLM s", "manifold bare s",
            "PySLM/planner", "planner/manifold", "hatch diff %", "planner load s", "PySLM load s",
            "with load: PySLM/planner", "with load, CPU"]
    body = []
    for r in rows:
        pys = fmt(r.pyslm_s, ".3f")
        if r.pyslm_s is not None and r.pyslm_layers != r.layers:
            pys += f" (x{r.layers / r.pyslm_layers:.1f}: {r.pyslm_layers} layers)"
        body.append([
            r.name, f"{r.triangles:,}", str(r.layers), f"{r.planner_s:.3f}", pys,
            f"{r.manifold_s:.3f}",
            fmt(None if r.pyslm_s is None else r.pyslm_s / r.planner_s, ".1f"),
            f"{r.planner_s / r.manifold_s:.2f}",
            fmt(r.hatch_diff_pct, "+.2f"), f"{r.load_s:.3f}", fmt(r.pyslm_load_s, ".3f"),
            fmt(r.with_load, ".1f"), fmt(r.with_load_cpu, ".1f"),
        ])
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["| " + " | ".join(h.ljust(w) for h, w in zip(head, widths)) + " |",
             "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    lines += ["| " + " | ".join(c.ljust(w) for c, w in zip(b, widths)) + " |" for b in body]
    return "\n".join(lines)


def goals(rows: list[Row]) -> list[str]:
    out = []
    for r in rows:
        if r.name == "totem":
            ok = r.planner_s < TOTEM_GOAL_S
            out.append(f"totem under {TOTEM_GOAL_S} s: {r.planner_s:.3f} s -> {'met' if ok else 'MISSED'}")
    for r in rows:
        if r.pyslm_s is not None:
            ratio = r.pyslm_s / r.planner_s
            ok = ratio >= PYSLM_RATIO_GOAL
            out.append(f"{r.name}: {ratio:.1f}x faster than PySLM (goal >= {PYSLM_RATIO_GOAL:g}x) -> "
                       f"{'met' if ok else 'MISSED'}")
    for r in rows:
        if r.with_load is not None:
            ok = r.with_load >= PYSLM_RATIO_GOAL
            out.append(f"{r.name}: with the load counted ({r.load_s + r.planner_s:.3f} s against PySLM's "
                       f"{r.pyslm_load_s + r.pyslm_s:.3f} s), {r.with_load:.1f}x faster than PySLM "
                       f"(goal >= {PYSLM_RATIO_GOAL:g}x, issue 17 item 7) -> {'met' if ok else 'MISSED'}")
        if r.with_load_cpu is not None:
            ok = r.with_load_cpu >= PYSLM_RATIO_GOAL
            out.append(f"{r.name}: the same in CPU time ({r.user_cpu_s:.3f} s against {r.pyslm_cpu_s:.3f} s), "
                       f"{r.with_load_cpu:.1f}x -> {'met' if ok else 'MISSED'}")
    for r in rows:
        ratio = r.planner_s / r.manifold_s
        ok = ratio <= MANIFOLD_RATIO_GOAL
        out.append(f"{r.name}: {ratio:.2f}x manifold3d's bare slice + area (goal <= {MANIFOLD_RATIO_GOAL:g}x) -> "
                   f"{'met' if ok else 'MISSED'}")
    for r in rows:
        if r.hatch_diff_pct is not None:
            ok = abs(r.hatch_diff_pct) <= AGREE_PCT
            out.append(f"{r.name}: same work: hatch totals differ by {r.hatch_diff_pct:+.2f} % "
                       f"(<= {AGREE_PCT:g} %) -> {'yes' if ok else 'NO'}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="*", help="mesh names to run (default: all)")
    ap.add_argument("--reps", type=int, default=15, help="max repetitions for planner and manifold3d")
    ap.add_argument("--pyslm-budget", type=float, default=60.0,
                    help="run PySLM on all layers when that takes at most this many seconds, "
                         "else on an evenly spread subset sized to it, scaled to all layers")
    ap.add_argument("--no-pyslm", action="store_true", help="skip the PySLM peer")
    args = ap.parse_args(argv)

    from planner.config import Config

    cfg = Config()
    p = cfg.process
    have_pyslm = not args.no_pyslm and pyslm_available()
    if not args.no_pyslm and not have_pyslm:
        print("PySLM not installed: pip install -e '.[bench]'", file=sys.stderr)

    print(f"machine: {len(os.sched_getaffinity(0))} cores, {cpu_model()}, {platform.system()} {platform.machine()}")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in versions().items()))
    print("load average at start (1, 5, 15 min): " + ", ".join(f"{x:.2f}" for x in os.getloadavg())
          + " (timings are only clean near 0: other processes share these cores)")
    print(f"work: layer {p.layer_thickness_mm} mm, hatch {p.hatch_spacing_mm} mm, "
          f"{p.hatch_angle_deg:g} deg + {p.hatch_rotation_deg:g} deg per layer, {p.contour_passes} contour")

    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="planner-bench-") as tmp:
        for name, path in meshes(Path(tmp)):
            if args.only and name not in args.only:
                continue
            part, load_s = load_planner(path)
            tab, planner_s, manifold_s, area = run_planner_and_floor(part, cfg, args.reps)
            z = tab.z_mm
            # Same solid, same planes: planner's areas (from the faces) are manifold3d's (from
            # its sections) to its single-precision output.
            worst = float(np.max(np.abs(area - tab.area_mm2) / np.maximum(np.abs(area), 1.0)))
            if worst > 1e-6:
                raise SystemExit(f"{name}: planner's areas differ from manifold3d's by {worst:.2e} (relative)")
            row = Row(name, part.triangles, len(z), load_s, planner_s, manifold_s)
            row.user_cpu_s = user_cpu(path, cfg)
            if have_pyslm:
                pyslm_s, pyslm_load_s, idx, hatch, row.pyslm_cpu_s = run_pyslm(
                    path, z, tab.hatch_angle_deg, p.hatch_spacing_mm, args.pyslm_budget
                )
                mine = float(tab.hatch_mm[idx].sum())
                theirs = float(hatch.sum())
                row.pyslm_s, row.pyslm_load_s, row.pyslm_layers = pyslm_s, pyslm_load_s, len(idx)
                row.hatch_planner_m, row.hatch_pyslm_m = mine / 1e3, theirs / 1e3
                row.hatch_diff_pct = 100.0 * (theirs - mine) / mine if mine > 0 else float("nan")
            rows.append(row)
            print(f"  {name}: planner {planner_s:.3f} s, manifold {manifold_s:.3f} s"
                  + (f", PySLM {row.pyslm_s:.2f} s ({row.pyslm_layers}/{row.layers} layers run), "
                     f"hatch {row.hatch_planner_m:.2f} m vs {row.hatch_pyslm_m:.2f} m"
                     if row.pyslm_s is not None else ""), flush=True)

    print()
    print(table(rows))
    print()
    print("hatch diff % = (PySLM - planner) / planner total hatch length over the layers PySLM ran;")
    print("PySLM s with (xF: N layers) = N evenly spread layer pairs timed, scaled by F to all layers.")
    print("load average at end (1, 5, 15 min): " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    print()
    for line in goals(rows):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
