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

# Peak bytes per triangle of `planner slice` (reading, trimesh's repair and caches, the
# manifold3d solid, the outline): 1,120-1,310 B measured by benchmarks/mesh_memory.py (docs/benchmarks.md),
# with half again for margin.
_BYTES_PER_TRIANGLE = 2000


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
    placed_mm: tuple[float, float] = (0.0, 0.0)  # x, y shift of placement (--place), in translation_mm

    @property
    def height_mm(self) -> float:
        return float(self.bounds_mm[1, 2] - self.bounds_mm[0, 2])


def _available_memory_bytes() -> int | None:
    """Bytes this process may still allocate: the least of the free memory (MemAvailable),
    the address-space limit (ulimit -v) less what the process maps already, and the cgroup's
    memory.max less its use (a container's or a systemd unit's limit)."""
    import resource

    limits = []
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    limits.append(int(line.split()[1]) * 1024)
                    break
    except OSError:
        try:
            limits.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            pass
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        limits.append(max(soft - _proc_status_bytes("VmSize:"), 0))
    cgroup = _cgroup_headroom_bytes()
    if cgroup is not None:
        limits.append(cgroup)
    return min(limits) if limits else None


def _proc_status_bytes(key: str) -> int:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _cgroup_headroom_bytes() -> int | None:
    """memory.max - memory.current of this process's cgroup (v2), None without a limit."""
    try:
        with open("/proc/self/cgroup") as fh:
            rel = next((line.strip().split(":", 2)[2] for line in fh if line.startswith("0::")), None)
        if rel is None:
            return None
        base = Path("/sys/fs/cgroup") / rel.lstrip("/")
        limit = (base / "memory.max").read_text().strip()
        if limit == "max":
            return None
        return max(int(limit) - int((base / "memory.current").read_text()), 0)
    except (OSError, ValueError):
        return None


def estimate_triangles(path: Path) -> int:
    """Triangle count from a binary STL's header, a 3MF's model size (~100 B of XML per
    triangle and its share of vertices), else a size-based guess (ASCII STL ~250 B each)."""
    size = path.stat().st_size
    if path.suffix.lower() == ".3mf":
        import zipfile

        try:
            with zipfile.ZipFile(path) as z:
                model = sum(i.file_size for i in z.infolist() if i.filename.lower().endswith(".model"))
            return max(model // 100, 1)
        except (zipfile.BadZipFile, OSError):
            return 1
    if size >= 84:
        with open(path, "rb") as fh:
            head = fh.read(84)
        (n,) = struct.unpack("<I", head[80:84])
        if 84 + 50 * n <= size and not _is_text(head):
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


def _looks_like(extents_mm: np.ndarray, plate_mm: float = 400.0) -> tuple[str | None, str]:
    """Which other unit a mesh's size suggests (STL stores none): (unit to refuse with or
    None, and the reason), or (None, a note) when the size is only unusual for mm."""
    largest = float(extents_mm.max())
    if largest < 1.0:
        # Under a millimetre is no part: metres or inches. Say the one that gives a part
        # that fits the plate and is not itself tiny (a 0.94 in part is 940 mm as metres).
        fits = {u: 1.0 <= largest * UNIT_SCALE_TO_MM[u] <= plate_mm for u in ("m", "in")}
        if fits["in"] and not fits["m"]:
            return "in", f"as metres it would be {largest * 1000:g} mm, more than the {plate_mm:g} mm plate"
        if fits["m"] and not fits["in"]:
            return "m", f"as inches it would be {largest * 25.4:.3g} mm"
        return "m", f"or inches: --units in makes it {largest * 25.4:.3g} mm"
    # CAD parts drawn in inches have extents in whole eighths of an inch (1.375, 2.5, ...);
    # a part in mm that small and that round is rare, and --units mm overrides this guess.
    eighths = extents_mm * 8.0
    if largest <= 13.0 and np.allclose(eighths, np.round(eighths), atol=1e-6) and not np.allclose(
        extents_mm, np.round(extents_mm), atol=1e-6
    ):
        return "in", "its extents are whole eighths of an inch"
    if largest < _SMALL_MM and largest * 25.4 <= plate_mm:
        return None, (f"is {largest:g} mm at its largest, small for a part in mm; if the file is in inches, "
                      "rerun with --units in")
    return None, ""


# Below this largest extent [mm] a part is unusual enough to say that it might be in inches
# (a 4.7 in part read as 4.7 mm); 10 mm test cubes stay quiet.
_SMALL_MM = 8.0


MESH_FORMATS = ("stl", "3mf", "obj", "ply", "off")

# A binary STL record: normal, three corners (float32 x, y, z each), a 2-byte attribute.
_STL_RECORD = np.dtype([("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("attr", "<u2")])


def _is_text(head: bytes) -> bool:
    return all(32 <= b < 127 or b in (9, 10, 13) for b in head.lstrip(b"\xef\xbb\xbf"))


def _read_mesh(path: Path, notes: list[str]) -> tuple[np.ndarray, np.ndarray, bool, bool]:
    """Vertices (V, 3) [file units], faces (F, 3), whether vertex i is corner i % 3 of
    triangle i // 3 (an STL's triangle soup) rather than an indexed vertex, and whether the
    file said its unit (3MF: then the vertices are in mm). Unprocessed, so that a bad vertex
    can be named."""
    file_type = path.suffix.lower().lstrip(".") or "stl"
    if file_type not in MESH_FORMATS:
        raise PlannerError(f"{path}: unsupported mesh format .{file_type}; expected "
                           + ", ".join(f".{f}" for f in MESH_FORMATS))
    if file_type == "3mf":
        vertices, faces = _read_3mf(path)
        return vertices, faces, False, True
    if file_type == "stl":
        binary = _read_binary_stl(path, notes)
        if binary is not None:
            return binary, np.arange(len(binary)).reshape(-1, 3), True, False
    import trimesh

    try:
        mesh = trimesh.load(path, file_type=file_type, force="mesh", process=False)
    except ImportError as exc:  # an optional reader of trimesh's: not a mesh we read
        raise PlannerError(f"{path}: not a readable {file_type.upper()} file (its reader needs {exc.name}, "
                           "which planner does not install)") from None
    except Exception as exc:  # trimesh raises many kinds for garbage input
        raise PlannerError(f"{path}: not a readable mesh ({exc.__class__.__name__}: {str(exc)[:80]})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise PlannerError(f"{path}: contains no triangles")
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), file_type == "stl", False


def _read_binary_stl(path: Path, notes: list[str]) -> np.ndarray | None:
    """Corners (3n, 3) float64 [file units] of a binary STL, or None for a text (ASCII) STL.

    A binary STL is an 80-byte header, a triangle count n and 50 bytes per triangle: one
    shorter than its count says was cut off (a copy or download that stopped); bytes after
    the n-th triangle (some exporters pad or append) are not geometry and are ignored, said.
    """
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(84)
    if len(head) < 84 or _is_text(head):
        return None  # text: an ASCII STL (its 'count' bytes are characters)
    n = int.from_bytes(head[80:84], "little")
    expected = 84 + 50 * n
    if size < expected:
        raise PlannerError(f"{path}: truncated binary STL: its header says {n} triangles ({expected} bytes), "
                           f"the file has {size} bytes")
    if n == 0:
        raise PlannerError(f"{path}: contains no triangles (binary STL whose header says 0)")
    if size > expected:
        notes.append(f"{size - expected} bytes after the {n} triangles its header counts; ignored")
    records = np.fromfile(path, dtype=_STL_RECORD, count=n, offset=84)
    return records["corners"].reshape(-1, 3).astype(np.float64)


def _check_finite(path: Path, vertices: np.ndarray, corner_of: bool) -> None:
    """A NaN or infinite coordinate is an exporter's fault no repair can undo: name the first."""
    bad = ~np.isfinite(vertices).all(axis=1)
    if not bad.any():
        return
    i = int(np.flatnonzero(bad)[0])
    xyz = ", ".join(f"{c:g}" for c in vertices[i])
    where = f"triangle {i // 3 + 1}, corner {i % 3 + 1}" if corner_of else f"vertex {i + 1}"
    more = f" ({int(bad.sum())} such {'corners' if corner_of else 'vertices'} in all)" if bad.sum() > 1 else ""
    raise PlannerError(f"{path}: {where} is ({xyz}): not a finite coordinate{more}; export the mesh again")


_3MF_UNIT_TO_MM = {"micron": 1e-3, "millimeter": 1.0, "centimeter": 10.0, "inch": 25.4, "foot": 304.8, "meter": 1000.0}


def _read_3mf(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) [mm] and faces (F, 3) of a 3MF file's build items (core spec: each
    item an object, a mesh or components, with an optional 3x4 transform), stdlib only.

    The model's unit attribute is applied here (3MF, unlike STL, says its unit)."""
    import zipfile
    import xml.etree.ElementTree as ET

    try:
        with zipfile.ZipFile(path) as z:
            names = [n for n in z.namelist() if n.lower().endswith(".model")]
            main = next((n for n in names if n.lower() == "3d/3dmodel.model"), names[0] if names else None)
            if main is None:
                raise PlannerError(f"{path}: 3MF without a 3D model part (3D/3dmodel.model)")
            root = ET.fromstring(z.read(main))
    except (zipfile.BadZipFile, ET.ParseError, KeyError, OSError) as exc:
        raise PlannerError(f"{path}: not a readable 3MF file ({exc.__class__.__name__}: {str(exc)[:80]})") from None
    ns = root.tag[: root.tag.index("}") + 1] if root.tag.startswith("{") else ""
    scale = _3MF_UNIT_TO_MM.get(root.get("unit", "millimeter"))
    if scale is None:
        raise PlannerError(f"{path}: 3MF unit {root.get('unit')!r}: expected one of {', '.join(_3MF_UNIT_TO_MM)}")

    def transform(text: str | None) -> np.ndarray:
        m = np.eye(4)
        if text:
            v = [float(x) for x in text.split()]
            if len(v) != 12:
                raise PlannerError(f"{path}: 3MF transform {text!r}: expected 12 numbers")
            m[:3, :3] = np.array(v[:9]).reshape(3, 3).T  # 3MF's row-vector convention
            m[:3, 3] = v[9:]
        return m

    objects = {o.get("id"): o for o in root.iter(f"{ns}object")}
    vs, fs, count = [], [], 0

    def add(obj_id: str, m: np.ndarray, depth: int = 0) -> None:
        nonlocal count
        obj = objects.get(obj_id)
        if obj is None or depth > 16:
            raise PlannerError(f"{path}: 3MF build refers to object {obj_id!r}, which it does not define")
        mesh = obj.find(f"{ns}mesh")
        if mesh is not None:
            v = np.array([[float(e.get(a)) for a in "xyz"] for e in mesh.iter(f"{ns}vertex")], float).reshape(-1, 3)
            f = np.array([[int(e.get(a)) for a in ("v1", "v2", "v3")] for e in mesh.iter(f"{ns}triangle")],
                         np.int64).reshape(-1, 3)
            if len(f) and (f.min() < 0 or f.max() >= len(v)):
                raise PlannerError(f"{path}: 3MF object {obj_id}: a triangle refers to a vertex it does not have")
            vs.append(v @ m[:3, :3].T + m[:3, 3])
            fs.append(f + count)
            count += len(v)
        for c in obj.iter(f"{ns}component"):
            add(c.get("objectid"), m @ transform(c.get("transform")), depth + 1)

    try:
        for item in root.iter(f"{ns}item"):
            add(item.get("objectid"), transform(item.get("transform")))
    except (TypeError, ValueError) as exc:
        raise PlannerError(f"{path}: not a readable 3MF file (a vertex, triangle or transform: {exc})") from None
    if not fs or sum(len(f) for f in fs) == 0:
        raise PlannerError(f"{path}: contains no triangles")
    return np.vstack(vs) * scale, np.vstack(fs)


def load_part(
    path: Path,
    part_id: str | None = None,
    units: str | None = None,
    offset_mm: tuple[float, float] = (0.0, 0.0),
    max_memory_fraction: float = 0.5,
    plate_mm: float = 400.0,
) -> Part:
    """Read, check, repair where possible, scale to mm, drop onto the plate, offset in x, y.

    plate_mm: the plate's side [mm], for telling a part in metres from one in inches."""
    from planner.workspace import sha256_file

    path = Path(path)
    _check_readable(path)
    if units is not None and units not in UNIT_SCALE_TO_MM:
        raise PlannerError(f"--units {units!r}: expected one of {', '.join(UNIT_SCALE_TO_MM)}")
    triangles = check_memory(path, max_memory_fraction)

    notes: list[str] = []
    try:
        vertices, faces, corner_of, unit_known = _read_mesh(path, notes)
        _check_finite(path, vertices, corner_of)
        clean = _clean_solid(vertices, faces, notes)
        if clean is None:
            solid, shells, extents = _repaired(path, vertices, faces, notes)
        else:
            solid, shells = clean
            box = solid.bounding_box()
            extents = np.array(box[3:], float) - np.array(box[:3], float)
    except MemoryError:
        raise PlannerError(f"{path}: ran out of memory reading {triangles:,} triangles; decimate the mesh or "
                           "lower slicing.max_memory_fraction to be refused earlier") from None

    units = _units_of(path, units, unit_known, extents, plate_mm, notes)
    scale = UNIT_SCALE_TO_MM[units]
    if scale != 1.0:
        solid = solid.scale((scale, scale, scale))
        notes.append(f"scaled from {units} to mm (x{scale:g})")
    if shells > 1:
        notes.append(f"{shells} shells; sliced as their union")
    solid, lo, hi, shift = _on_plate(solid, offset_mm, notes)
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
        translation_mm=shift,
        scale_to_mm=scale,
    )


def _check_readable(path: Path) -> None:
    """A mesh file that exists, is a file, can be read and is not empty."""
    if not path.exists():
        raise PlannerError(f"{path}: file not found")
    if path.is_dir():
        raise PlannerError(f"{path}: is a folder, expected a mesh file (.stl)")
    if not os.access(path, os.R_OK):
        raise PlannerError(f"{path}: not readable (permission denied)")
    if path.stat().st_size == 0:
        raise PlannerError(f"{path}: file is empty")


def _units_of(path: Path, units: str | None, unit_known: bool, extents_mm: np.ndarray, plate_mm: float,
              notes: list[str]) -> str:
    """The mesh's unit: a 3MF's own (mm), else ``--units``, else mm unless its size ``extents_mm``
    looks like metres or inches on a ``plate_mm`` plate (then refused with the --units to give)."""
    if unit_known:  # 3MF: read in mm already
        if units not in (None, "mm"):
            notes.append(f"the 3MF file says its unit (read as mm); --units {units} ignored")
        units = "mm"
    if units is None:
        guess, why = _looks_like(extents_mm, plate_mm)
        dims = " x ".join(f"{e:g}" for e in extents_mm)
        if guess is not None:
            raise PlannerError(
                f"{path}: size {dims} looks like {'metres' if guess == 'm' else 'inches'}, not mm ({why}); "
                f"rerun with --units {guess} (or --units mm to keep it as it is)"
            )
        if why:
            notes.append(f"size {dims} {why}")
        units = "mm"
    return units


def _on_plate(solid, offset_mm: tuple[float, float], notes: list[str]):
    """(solid, lo [mm], hi [mm], (dx, dy, dz) [mm]): the solid dropped onto the plate (z = 0) and
    moved by ``offset_mm`` in x, y; its bounds after the move."""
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
    return solid, lo, hi, (dx, dy, dz)


def _clean_solid(vertices: np.ndarray, faces: np.ndarray, notes: list[str]):
    """(manifold3d solid, shells) straight from the triangles when they already close into a
    solid once exact duplicate vertices are merged (an exported CAD part's usual state), else
    None and trimesh repairs it (:func:`_repaired`). Skipping trimesh here skips its import
    (scipy.spatial: most of a small slice's start-up, docs/benchmarks.md)."""
    import manifold3d as m3

    v = np.ascontiguousarray(vertices, dtype=np.float32)
    if len(v) == 0 or len(faces) == 0:
        return None
    # exact duplicates only: a near-duplicate (float noise) leaves the mesh open, and trimesh merges it
    first, inverse = _exact_unique_rows(v)
    f = inverse[np.asarray(faces, np.int64)].reshape(-1, 3)
    pts = v[first]
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if degenerate.any():
        f = f[~degenerate]
    solid = m3.Manifold(m3.Mesh(vert_properties=pts, tri_verts=f.astype(np.uint32)))
    if solid.status() != m3.Error.NoError or solid.is_empty():
        return None
    if degenerate.any():
        notes.append(f"removed {int(degenerate.sum())} degenerate triangles")
    if solid.volume() < 0:
        solid = m3.Manifold(m3.Mesh(vert_properties=pts, tri_verts=f[:, ::-1].astype(np.uint32)))
        notes.append("triangles were oriented inside out; flipped")
    bodies = solid.decompose()
    if len(bodies) > 1:
        return m3.Manifold.batch_boolean(bodies, m3.OpType.Add), len(bodies)
    return solid, 1


def _exact_unique_rows(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, inverse) of the distinct rows of a (N, 3) float32 array, compared bit for bit:
    the unique rows are ``v[first]`` (each at its first occurrence) and ``v == v[first][inverse]``.

    The same arrays, in the same order, as ``np.unique`` over the rows' 12 bytes as one void
    scalar (memcmp order) with return_index and return_inverse, which is what this replaced:
    the vertex order decides manifold3d's mesh and so the last bits of every sum of the
    slicer. Two big-endian integer keys (bytes 0..7 and 8..11) sort in that byte order, and a
    stable lexsort of them is ~3x faster than sorting void scalars (150 -> 55 ms for the
    282k corners of a 94k-triangle STL, docs/benchmarks.md)."""
    b = np.ascontiguousarray(v, dtype=np.float32).view(np.uint8).reshape(-1, 12)
    hi = np.ascontiguousarray(b[:, :8]).view(">u8").ravel()
    lo = np.ascontiguousarray(b[:, 8:]).view(">u4").ravel()
    order = np.lexsort((lo, hi))  # stable: equal rows stay in file order, the first one leads
    h, l = hi[order], lo[order]
    new = np.empty(len(order), dtype=bool)
    new[:1] = True
    np.not_equal(h[1:], h[:-1], out=new[1:])
    new[1:] |= l[1:] != l[:-1]
    inverse = np.empty(len(order), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return order[new], inverse


def _repaired(path: Path, vertices: np.ndarray, faces: np.ndarray, notes: list[str]):
    """(solid, shells, extents [file units]) of a mesh that needs trimesh: merged, degenerate
    triangles removed, holes filled, turned outside out; one line naming the file if it cannot be."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=True)
    if len(mesh.faces) == 0:
        raise PlannerError(f"{path}: contains no triangles")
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

    solid, shells = _to_manifold(mesh, path)
    return solid, shells, mesh.extents.astype(float)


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


def moved(part: Part, dx_mm: float, dy_mm: float, note: str | None = None) -> Part:
    """The part shifted on the plate by dx_mm, dy_mm [mm] (placement), with the note said."""
    import dataclasses

    if dx_mm == 0.0 and dy_mm == 0.0:
        return part
    t = part.translation_mm
    return dataclasses.replace(
        part,
        solid=part.solid.translate((dx_mm, dy_mm, 0.0)),
        bounds_mm=part.bounds_mm + np.array([dx_mm, dy_mm, 0.0]),
        translation_mm=(t[0] + dx_mm, t[1] + dy_mm, t[2]),
        placed_mm=(part.placed_mm[0] + dx_mm, part.placed_mm[1] + dy_mm),
        notes=part.notes + ((note,) if note else ()),
    )


def rotated(part: Part, rotation: np.ndarray, note: str | None = None) -> Part:
    """The part turned by ``rotation`` (3, 3), a proper rotation about its bounding box's centre,
    then dropped onto the plate (z = 0) with that centre's x, y where it was (a build
    orientation: :mod:`planner.layout`). ``translation_mm`` is then the shift after the turn."""
    import dataclasses

    r = np.asarray(rotation, float)
    centre = part.bounds_mm.mean(axis=0)
    turned = part.solid.translate(tuple(-centre)).transform(np.hstack([r, np.zeros((3, 1))]))
    lo = np.array(turned.bounding_box()[:3])
    hi = np.array(turned.bounding_box()[3:])
    shift = np.array([centre[0] - (lo[0] + hi[0]) / 2, centre[1] - (lo[1] + hi[1]) / 2, -lo[2]])
    solid = turned.translate(tuple(shift))
    return dataclasses.replace(part, solid=solid, bounds_mm=np.array([lo + shift, hi + shift]),
                               translation_mm=tuple(float(v) for v in shift),
                               notes=part.notes + ((note,) if note else ()))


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
