"""The slicing stage at its edge: files in, ``layers.csv`` + ``layers.json`` out."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.artefacts.layers import COLUMNS
from planner.config import Config
from planner.errors import PlannerError
from planner.workspace import Workspace, sha256_file, sidecar, write_artefact

LAYERS_CSV = "layers.csv"


@dataclass(frozen=True)
class PartSpec:
    """What the user asked for one part."""

    path: Path
    part_id: str | None = None
    offset_mm: tuple[float, float] = (0.0, 0.0)
    place: str | tuple[float, float] | None = None  # "keep", "center", (x, y) [mm]; None: keep if it fits


def _xy_mm(text: str, option: str, expected: str) -> tuple[float, float]:
    """``X,Y`` [mm] of an option, or one line naming the option, the value and what was expected."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise PlannerError(f"{option} {text!r}: expected {expected}") from None
    if not (np.isfinite(x) and np.isfinite(y)):
        raise PlannerError(f"{option} {text!r}: expected finite numbers")
    return x, y


def parse_offset(text: str) -> tuple[float, float]:
    return _xy_mm(text, "--offset", "X,Y in mm, e.g. 40,0")


def parse_place(text: str) -> str | tuple[float, float]:
    """``--place center|keep|X,Y`` -> "center", "keep" or the part's centre (x, y) [mm]."""
    word = text.strip().lower()
    if word in ("center", "centre", "keep"):
        return "center" if word != "keep" else "keep"
    return _xy_mm(text, "--place", "center, keep or X,Y in mm (where the part's centre goes)")


_ID_SEPARATORS = ("=", ",", "/", "\\")


def unique_ids(specs: list[PartSpec]) -> list[str]:
    """Part ids: as given, else the file's stem; repeats get -2, -3, ..."""
    ids, seen = [], {}
    for spec in specs:
        base = spec.part_id or spec.path.stem
        n = seen.get(base, 0) + 1
        seen[base] = n
        ids.append(base if n == 1 else f"{base}-{n}")
    return ids


def run_slice(
    specs: list[PartSpec],
    workspace: Workspace,
    cfg: Config,
    config_source: str,
    supports: str = "none",
    units: str | None = None,
    export_cli: Path | None = None,
    notify=lambda msg: None,
) -> dict:
    """Slice the parts into the workspace and return the summary (the ``--json`` object)."""
    from planner.slicing.slicer import slice_plate

    support_file = _support_file(specs, supports)
    ids = unique_ids(specs)
    _check_ids(specs, ids)
    parts, warnings = _loaded_parts(specs, ids, units, cfg, notify)
    _check_overlaps(parts, specs)
    _check_solids_apart(parts)
    workspace.ensure()
    support_solids, support_files = _support_solids(parts, supports, support_file, cfg, notify)

    notify(f"slicing {len(parts)} part(s) at {cfg.process.layer_thickness_mm * 1000:g} um")
    result = slice_plate(parts, cfg, support_solids)
    table = result.table
    slice_notes = {sp.part.part_id: list(sp.notes) for sp in result.parts}
    for part in parts:
        for note in slice_notes[part.part_id]:
            notify(f"{part.source}: {note}")

    # Everything is computed: now write, each artefact atomically.
    written = {}
    if supports == "lines":
        for part in parts:
            if part.part_id in support_solids:
                written[part.part_id] = _write_supports(workspace, part, support_solids[part.part_id])
    if export_cli is not None:
        from planner.slicing.export import write_slice_cli

        write_slice_cli(export_cli, result, cfg)

    supports_of = {**support_files, **{pid: {"generated": "lines", **w} for pid, w in written.items()}}
    inputs = [_input_entry(part, spec, units,
                           slice_notes[part.part_id] + ([warnings[part.part_id]] if part.part_id in warnings else []),
                           supports_of.get(part.part_id))
              for part, spec in zip(parts, specs)]
    summary = _summary(table, parts)
    meta = sidecar(
        "layer table",
        table.units(),
        columns={name: meaning for name, (_, meaning) in COLUMNS.items()},
        inputs=inputs,
        config_source=config_source,
        config=cfg.to_dict(),
        summary=summary,
    )
    write_artefact(workspace.path(LAYERS_CSV), table.to_csv_text(), meta)
    out = {"layers_csv": str(workspace.path(LAYERS_CSV)), **summary}
    if export_cli is not None:
        out["cli"] = str(export_cli)
    return out


def _support_file(specs: list[PartSpec], supports: str) -> Path | None:
    """``--supports FILE``'s mesh file (None for 'none' and 'lines'), checked; a part is required."""
    if not specs:
        raise PlannerError("no part given: planner slice PART.stl [MORE.stl ...]")
    if supports in ("none", "lines"):
        return None
    support_file = Path(supports)
    if len(specs) != 1:
        raise PlannerError(f"--supports {supports}: a support mesh file needs exactly one part")
    if not support_file.exists():
        raise PlannerError(f"--supports {supports}: expected 'none', 'lines' or an existing STL file")
    return support_file


def _check_ids(specs: list[PartSpec], ids: list[str]) -> None:
    """Each part id is a name the other commands can take apart (--t-ref PART=T, --order A,B)."""
    for spec, part_id in zip(specs, ids):
        bad = sorted({c for c in part_id if c in _ID_SEPARATORS})
        if not part_id.strip() or bad or part_id != part_id.strip():
            given = "--id" if spec.part_id else f"the file name of {spec.path}"
            raise PlannerError(f"part id {part_id!r} (from {given}): a part id cannot be empty, start or end with a "
                               f"space, or hold {' '.join(repr(c) for c in _ID_SEPARATORS)} (they separate parts in "
                               "--t-ref PART=T and --order A,B); give --id NAME")


def _loaded_parts(specs: list[PartSpec], ids: list[str], units: str | None, cfg: Config, notify):
    """(the parts, read and placed; per part id the warning that its file looks like supports)."""
    from planner.slicing.mesh import load_part

    parts, warnings = [], {}
    for spec, part_id in zip(specs, ids):
        part = load_part(spec.path, part_id, units, spec.offset_mm, cfg.slicing.max_memory_fraction,
                         cfg.machine.plate_size_mm)
        part = _placed(part, spec.place, cfg)
        for note in part.notes:
            notify(f"{spec.path}: {note}")
        warning = _named_as_supports(spec.path, part_id)
        if warning:
            warnings[part_id] = warning
            notify(f"warning: {spec.path}: {warning}")
        parts.append(part)
    return parts, warnings


def _support_solids(parts, supports: str, support_file: Path | None, cfg: Config, notify):
    """(per part id its support solid, per part id the support file's record): generated line
    supports, or the one part's ``support_file``; both empty for ``--supports none``."""
    support_solids: dict[str, object] = {}
    support_files: dict[str, dict] = {}
    if supports == "lines":
        from planner.slicing.supports import line_supports

        s = cfg.supports
        for part in parts:
            solid = line_supports(part.solid, s.wall_mm, s.gap_mm, s.overhang_deg, s.edge_gap_mm)
            if solid.is_empty():
                notify(f"{part.source}: no face flatter than supports.overhang_deg = {s.overhang_deg:g}; no supports")
                continue
            support_solids[part.part_id] = solid
    elif support_file is not None:
        from planner.slicing.mesh import load_companion

        solid, companion = load_companion(support_file, parts[0], cfg.slicing.max_memory_fraction)
        support_solids[parts[0].part_id] = solid
        support_files[parts[0].part_id] = {"file": str(support_file), "file_resolved": str(support_file.resolve()),
                                           "sha256": companion.sha256}
    return support_solids, support_files


def _input_entry(part, spec: PartSpec, units: str | None, notes: list[str], supports: dict | None) -> dict:
    """layers.json's record of one part: its file, how it was placed, its notes (the load's, then
    ``notes``) and its ``supports`` (if any)."""
    entry = {
        "part": part.part_id,
        "file": str(spec.path),
        "file_resolved": str(Path(spec.path).resolve()),
        "sha256": part.sha256,
        "triangles": part.triangles,
        "offset_mm": list(spec.offset_mm),
        "place": spec.place if isinstance(spec.place, (str, type(None))) else list(spec.place),
        "placed_mm": list(part.placed_mm),
        "units": units or "mm",
        "translation_mm": list(part.translation_mm),
        "bounds_mm": part.bounds_mm.tolist(),
        "notes": list(part.notes) + notes,
    }
    if supports is not None:
        entry["supports"] = supports
    return entry


def reslice_from_sidecar(workspace: Workspace, cfg: Config):
    """Slice again exactly what made the workspace's layers.csv (for geometry export).

    The sources are checked against the SHA-256 recorded when they were sliced.
    """
    from planner.slicing.mesh import load_companion, load_part, moved
    from planner.slicing.slicer import slice_plate
    from planner.workspace import read_sidecar

    layers_path = workspace.require(LAYERS_CSV, "planner slice PART.stl")
    meta = read_sidecar(layers_path)
    parts, supports = [], {}
    for entry in meta.get("inputs", []):
        path = Path(entry["file"])
        if not path.exists() and entry.get("file_resolved"):
            path = Path(entry["file_resolved"])
        if not path.exists():
            raise PlannerError(f"{path}: source of part {entry['part']} (in {layers_path.with_suffix('.json')}) not found")
        if sha256_file(path) != entry["sha256"]:
            raise PlannerError(f"{path}: changed since it was sliced; run `planner slice` again")
        units = entry.get("units", "mm")
        part = load_part(path, entry["part"], units, tuple(entry["offset_mm"]), cfg.slicing.max_memory_fraction,
                         cfg.machine.plate_size_mm)
        dx, dy = entry.get("placed_mm", (0.0, 0.0))
        part = moved(part, float(dx), float(dy))
        parts.append(part)
        sup = entry.get("supports")
        if sup:
            sup_path = workspace.path(sup["supports_stl"]) if "supports_stl" in sup else Path(sup["file"])
            if not sup_path.exists() and sup.get("file_resolved"):
                sup_path = Path(sup["file_resolved"])
            solid, _ = load_companion(sup_path, part, cfg.slicing.max_memory_fraction)
            supports[part.part_id] = solid
    return slice_plate(parts, cfg, supports)


def _named_as_supports(path: Path, part_id: str) -> str | None:
    """Why a part file looks like a support mesh, or None. The name is the only reliable sign:
    the support meshes of the examples and of `--supports lines` are PART_supports.stl (the
    geometry, thin walls, is also what a lattice or a thin-walled part has)."""
    import re

    if not re.search(r"(^|[_-])supports?$", path.stem, re.IGNORECASE):
        return None
    stem = re.sub(r"[_-]?supports?$", "", path.stem, flags=re.IGNORECASE)
    owner = path.with_name(stem + path.suffix) if stem else None
    part = str(owner) if owner is not None and owner.exists() else "PART.stl"
    return (f"the file name says supports, but it is sliced as a part of its own ({part_id}); to slice it as "
            f"the supports of its part: planner slice {part} --supports {path}")


def _placed(part, place, cfg: Config):
    """The part where ``place`` puts it (see PartSpec); refused only when it fits nowhere."""
    from planner.slicing.mesh import moved

    half = cfg.machine.plate_size_mm / 2
    lo, hi = part.bounds_mm
    size = hi[:2] - lo[:2]
    span = f"x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f} mm"
    plate = f"the {cfg.machine.plate_size_mm:g} mm plate centred on 0 (machine.plate_size_mm)"
    if (size > 2 * half).any():
        raise PlannerError(f"{part.source}: part is {size[0]:.1f} x {size[1]:.1f} mm, larger than {plate}")
    fits = lo[0] >= -half and lo[1] >= -half and hi[0] <= half and hi[1] <= half
    centre = (lo[:2] + hi[:2]) / 2
    if place == "keep" or (place is None and fits):
        if not fits:
            raise PlannerError(f"{part.source}: part spans {span}, outside {plate}; "
                               "use --place center (or --place X,Y, or --offset X,Y)")
        return part
    if place is None or place == "center":
        target, why = np.zeros(2), "centred on the plate"
    else:
        target, why = np.asarray(place, float), f"its centre placed at {place[0]:g}, {place[1]:g} mm"
    dx, dy = (float(v) for v in target - centre)
    if place is None:
        note = (f"part spans {span} in its file, outside {plate}; {why} (moved by {dx:+.1f}, {dy:+.1f} mm; "
                "--place keep refuses instead)")
    else:
        note = f"{why} (moved by {dx:+.1f}, {dy:+.1f} mm)"
    new = moved(part, dx, dy, note)
    lo, hi = new.bounds_mm
    if lo[0] < -half - 1e-9 or lo[1] < -half - 1e-9 or hi[0] > half + 1e-9 or hi[1] > half + 1e-9:
        raise PlannerError(f"{part.source}: --place {place[0]:g},{place[1]:g} puts the part at x {lo[0]:.1f}..{hi[0]:.1f}, "
                           f"y {lo[1]:.1f}..{hi[1]:.1f} mm, outside {plate}")
    return new


def _check_overlaps(parts, specs) -> None:
    """Parts that placement moved must not land on each other (two centred parts would)."""
    for i, a in enumerate(parts):
        for b in parts[i + 1:]:
            if a.placed_mm == (0.0, 0.0) and b.placed_mm == (0.0, 0.0):
                continue  # where the user put them
            (alo, ahi), (blo, bhi) = a.bounds_mm, b.bounds_mm
            if (alo[:2] < bhi[:2]).all() and (blo[:2] < ahi[:2]).all():
                raise PlannerError(f"parts {a.part_id} and {b.part_id} overlap on the plate after placement; "
                                   "give each its own --place X,Y")


def _check_solids_apart(parts) -> None:
    """Two parts in one place (the same file twice without --offset, offsets that collide) would be
    built and heated as two: refused, naming both and where they meet (issue 18: a plate of one
    pyramid sliced twice ran at twice the energy)."""
    for i, a in enumerate(parts):
        for b in parts[i + 1:]:
            (alo, ahi), (blo, bhi) = a.bounds_mm, b.bounds_mm
            lo, hi = np.maximum(alo, blo), np.minimum(ahi, bhi)
            if np.any(hi <= lo):
                continue  # boxes apart: the solids are too
            common = (a.solid ^ b.solid).volume()
            if common > 1e-6 * min(a.solid.volume(), b.solid.volume()):
                raise PlannerError(
                    f"{a.source} and {b.source}: parts {a.part_id} and {b.part_id} overlap ({common:.4g} mm^3 in "
                    f"common, within x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f} mm): two parts in one "
                    "place; give each its place with --offset X,Y"
                )


def _write_supports(workspace: Workspace, part, solid) -> dict:
    import trimesh

    from planner.workspace import atomic_files

    def to_trimesh(m):
        mesh = m.to_mesh()
        return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts), process=False)

    supports_path = workspace.path(f"{part.part_id}_supports.stl")
    supported_path = workspace.path(f"{part.part_id}_supported.stl")
    with atomic_files(supports_path, supported_path) as (tmp_s, tmp_u):
        to_trimesh(solid).export(tmp_s, file_type="stl")
        to_trimesh(part.solid + solid).export(tmp_u, file_type="stl")
    return {
        "supports_stl": supports_path.name,
        "supported_stl": supported_path.name,
        "supports_sha256": sha256_file(supports_path),
    }


def _summary(table, parts) -> dict:
    out = {"parts": []}
    for part in parts:
        t = table.of_part(part.part_id)
        out["parts"].append(
            {
                "part": part.part_id,
                "layers": int(len(t)),
                "height_mm": round(part.height_mm, 6),
                "max_area_mm2": float(t.area_mm2.max()),
                "hatch_m": float(t.hatch_mm.sum() / 1000),
                "exposure_s": float(t.exposure_s.sum()),
                "energy_kj": float(t.energy_j.sum() / 1000),
                "support_exposure_s": float(t.support_exposure_s.sum()),
                "support_energy_kj": float(t.support_energy_j.sum() / 1000),
            }
        )
    out["layers_max"] = int(max(p["layers"] for p in out["parts"]))
    return out
