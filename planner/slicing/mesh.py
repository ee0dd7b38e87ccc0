"""Loading, checking and placing a part's mesh.

trimesh reads, checks and repairs; manifold3d holds the solid from then on (its sections are
exact polygon unions, and it is 10-70x faster than trimesh's multiplane sections here).
Every problem a user can fix is a one-line :class:`PlannerError` naming the file.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.errors import PlannerError

UNIT_SCALE_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}

# Peak bytes per triangle while loading (trimesh's float64 arrays, its caches, the manifold
# copy); measured ~150 B on the 83,750-triangle counter mesh, doubled for margin.
_BYTES_PER_TRIANGLE = 300


@dataclass(frozen=True)
class Part:
    """A checked, placed solid. Coordinates in mm, z = 0 on the plate."""

    part_id: str
    source: Path
    sha256: str
    solid: object  # manifold3d.Manifold
    bounds_mm: np.ndarray  # (2, 3): min and max corner
    triangles: int
    notes: tuple[str, ...] = field(default=())
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # applied after scaling
    scale_to_mm: float = 1.0

    @property
    def height_mm(self) -> float:
        return float(self.bounds_mm[1, 2] - self.bounds_mm[0, 2])


def _available_memory_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def estimate_triangles(path: Path) -> int:
    """Triangle count from a binary STL's header, else a size-based guess (ASCII ~250 B each)."""
    size = path.stat().st_size
    if size >= 84:
        with open(path, "rb") as fh:
            head = fh.read(84)
        (n,) = struct.unpack("<I", head[80:84])
        if 84 + 50 * n == size:
            return n
    return max(size // 250, 1)


def check_memory(path: Path, fraction: float) -> int:
    """Refuse a mesh that would need more than ``fraction`` of free memory; return triangles."""
    n = estimate_triangles(path)
    avail = _available_memory_bytes()
    need = n * _BYTES_PER_TRIANGLE
    if avail is not None and need > fraction * avail:
        raise PlannerError(
            f"{path}: about {n:,} triangles need ~{need / 2**30:.1f} GiB, more than "
            f"{fraction:.0%} of the {avail / 2**30:.1f} GiB free (slicing.max_memory_fraction); "
            "decimate the mesh or free memory"
        )
    return n


def _looks_like(extents_mm: np.ndarray) -> str | None:
    """Which other unit a mesh's size suggests, if any (STL stores no unit)."""
    largest = float(extents_mm.max())
    if largest < 1.0:
        return "m"
    # CAD parts drawn in inches have extents in whole eighths of an inch (1.375, 2.5, ...);
    # a part in mm that small and that round is rare, and --units mm overrides this guess.
    eighths = extents_mm * 8.0
    if largest <= 13.0 and np.allclose(eighths, np.round(eighths), atol=1e-6) and not np.allclose(
        extents_mm, np.round(extents_mm), atol=1e-6
    ):
        return "in"
    return None


def _check_binary_stl_size(path: Path) -> None:
    """A binary STL is an 80-byte header, a triangle count n and 50 bytes per triangle: one
    shorter than its count says was cut off (a copy or download that stopped); a text file (an
    ASCII STL) is left to the reader."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(84)
    if len(head) < 84:
        return
    n = int.from_bytes(head[80:84], "little")
    expected = 84 + 50 * n
    if size == expected:
        return
    if all(32 <= b < 127 or b in (9, 10, 13) for b in head.lstrip(b"\xef\xbb\xbf")):
        return  # text: an ASCII STL (its 'count' bytes are characters)
    if 0 < n and size < expected:
        raise PlannerError(f"{path}: truncated binary STL: its header says {n} triangles ({expected} bytes), "
                           f"the file has {size} bytes")


def load_part(
    path: Path,
    part_id: str | None = None,
    units: str | None = None,
    offset_mm: tuple[float, float] = (0.0, 0.0),
    max_memory_fraction: float = 0.5,
) -> Part:
    """Read, check, repair where possible, scale to mm, drop onto the plate, offset in x, y."""
    import trimesh  # heavy: only when slicing

    from planner.workspace import sha256_file

    path = Path(path)
    if not path.exists():
        raise PlannerError(f"{path}: file not found")
    if path.is_dir():
        raise PlannerError(f"{path}: is a folder, expected a mesh file (.stl)")
    if not os.access(path, os.R_OK):
        raise PlannerError(f"{path}: not readable (permission denied)")
    if path.stat().st_size == 0:
        raise PlannerError(f"{path}: file is empty")
    if units is not None and units not in UNIT_SCALE_TO_MM:
        raise PlannerError(f"--units {units!r}: expected one of {', '.join(UNIT_SCALE_TO_MM)}")
    triangles = check_memory(path, max_memory_fraction)

    notes: list[str] = []
    file_type = path.suffix.lower().lstrip(".") or "stl"
    if file_type == "stl":
        _check_binary_stl_size(path)
    try:
        mesh = trimesh.load(path, file_type=file_type, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds for garbage input
        raise PlannerError(f"{path}: not a readable mesh ({exc.__class__.__name__}: {str(exc)[:80]})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise PlannerError(f"{path}: contains no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise PlannerError(f"{path}: has non-finite vertex coordinates")

    degenerate = ~mesh.nondegenerate_faces()
    if degenerate.any():
        mesh.update_faces(~degenerate)
        mesh.remove_unreferenced_vertices()
        notes.append(f"removed {int(degenerate.sum())} degenerate triangles")

    if not mesh.is_watertight:
        open_edges = _open_edge_count(mesh)
        before = len(mesh.faces)
        trimesh.repair.fill_holes(mesh)
        if not mesh.is_watertight:
            why = (f"{open_edges} open edges" if open_edges else
                   "no open edges, but edges shared by more than two triangles or a surface without volume")
            raise PlannerError(
                f"{path}: mesh is not watertight ({why}) and filling holes did not close it; "
                "repair it in CAD or a mesh tool"
            )
        notes.append(f"mesh was not watertight ({open_edges} open edges); repaired by adding {len(mesh.faces) - before} triangles")
    if mesh.volume < 0:
        mesh.invert()
        notes.append("triangles were oriented inside out; flipped")

    extents = mesh.extents.astype(float)
    if units is None:
        guess = _looks_like(extents)
        if guess is not None:
            dims = " x ".join(f"{e:g}" for e in extents)
            raise PlannerError(
                f"{path}: size {dims} looks like {'metres' if guess == 'm' else 'inches'}, not mm; "
                f"rerun with --units {guess} (or --units mm to keep it as it is)"
            )
        units = "mm"
    scale = UNIT_SCALE_TO_MM[units]
    if scale != 1.0:
        mesh.apply_scale(scale)
        notes.append(f"scaled from {units} to mm (x{scale:g})")

    solid, shells = _to_manifold(mesh, path)
    if shells > 1:
        notes.append(f"{shells} shells; sliced as their union")

    box = solid.bounding_box()
    lo = np.array(box[:3], float)
    hi = np.array(box[3:], float)
    dz = -lo[2]
    if abs(dz) > 1e-9:
        where = "below" if dz > 0 else "above"
        notes.append(f"lowest point was {abs(dz):.4g} mm {where} the plate; moved onto it")
    dx, dy = float(offset_mm[0]), float(offset_mm[1])
    if dz != 0.0 or dx != 0.0 or dy != 0.0:
        solid = solid.translate((dx, dy, dz))
        lo = lo + (dx, dy, dz)
        hi = hi + (dx, dy, dz)
    if hi[2] - lo[2] <= 0:
        raise PlannerError(f"{path}: part is flat (zero height)")
    return Part(
        part_id=part_id or path.stem,
        source=path,
        sha256=sha256_file(path),
        solid=solid,
        bounds_mm=np.vstack([lo, hi]),
        triangles=triangles,
        notes=tuple(notes),
        translation_mm=(dx, dy, dz),
        scale_to_mm=scale,
    )


def _open_edge_count(mesh) -> int:
    import trimesh

    edges = mesh.edges_sorted
    groups = trimesh.grouping.group_rows(edges, require_count=1)
    return int(len(groups))


def _to_manifold(mesh, path: Path):
    """manifold3d solid of the mesh; separate shells are unioned (overlaps become one solid)."""
    import manifold3d as m3

    bodies = mesh.split(only_watertight=False) if mesh.body_count > 1 else [mesh]
    solids = []
    for body in bodies:
        solid = m3.Manifold(
            m3.Mesh(
                vert_properties=np.asarray(body.vertices, dtype=np.float32),
                tri_verts=np.asarray(body.faces, dtype=np.uint32),
            )
        )
        status = solid.status()
        if status != m3.Error.NoError:
            raise PlannerError(f"{path}: not a valid solid for slicing (manifold3d: {status.name})")
        solids.append(solid)
    if len(solids) == 1:
        return solids[0], 1
    return m3.Manifold.batch_boolean(solids, m3.OpType.Add), len(solids)


def load_companion(path: Path, part: Part, max_memory_fraction: float = 0.5):
    """A mesh in the same frame as ``part`` (e.g. its supports): checked, then moved with it."""
    import manifold3d as m3

    companion = load_part(path, units="mm", max_memory_fraction=max_memory_fraction)
    # load_part dropped the companion onto the plate; undo that and apply the part's motion.
    own = np.array(companion.translation_mm)
    s = part.scale_to_mm
    solid = companion.solid.translate(tuple(-own)).scale((s, s, s)).translate(part.translation_mm)
    if solid.status() != m3.Error.NoError:
        raise PlannerError(f"{path}: not a valid solid after placement")
    return solid, companion
