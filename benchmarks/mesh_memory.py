"""Peak memory of `planner slice` per triangle: what slicing.max_memory_fraction's guard
(planner/slicing/mesh.py, _BYTES_PER_TRIANGLE) must assume.

Writes lat-long spheres (40 mm across) of N triangles as binary STL, slices each with the real
CLI in a subprocess and reads the subprocess's peak resident set (ru_maxrss). The cost per
triangle is the slope between the sizes, so the interpreter's and the libraries' own memory
(the smallest mesh's peak) is not counted in it.

    .venv/bin/python benchmarks/mesh_memory.py [--sizes 250000,1000000,2000000]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def sphere_stl(path: Path, triangles: int, radius_mm: float = 20.0) -> int:
    """A closed lat-long sphere with about ``triangles`` triangles, as binary STL; returns n."""
    n_lat = max(int(np.sqrt(triangles / 4)), 3)
    n_lon = max(triangles // (2 * n_lat), 3)
    th = np.linspace(0, np.pi, n_lat + 1)
    ph = np.linspace(0, 2 * np.pi, n_lon + 1)[:-1]
    t, p = np.meshgrid(th, ph, indexing="ij")
    pts = radius_mm * np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
    pts[:, :, 2] += radius_mm
    i, j = np.meshgrid(np.arange(n_lat), np.arange(n_lon), indexing="ij")
    j1 = (j + 1) % n_lon
    a, b, c, d = pts[i, j], pts[i + 1, j], pts[i + 1, j1], pts[i, j1]
    tri = np.concatenate([np.stack([a, b, c], -2), np.stack([a, c, d], -2)]).reshape(-1, 3, 3)
    # the poles' degenerate triangles are removed by the loader, as a real exporter would not write them
    rec = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("c", "<f4", (3, 3)), ("a", "<u2")])
    rec["c"] = tri
    path.write_bytes(b"\0" * 80 + len(tri).to_bytes(4, "little") + rec.tobytes())
    return len(tri)


def peak_rss_bytes(stl: Path, work: Path) -> int:
    code = (
        "import resource, sys\n"
        "from planner.cli import main\n"
        "try:\n    main()\nexcept SystemExit as e:\n    rc = e.code\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, file=sys.stderr)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, "slice", str(stl), "--work", str(work), "--json"],
                          capture_output=True, text=True)
    return int(proc.stderr.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="250000,1000000,2000000")
    sizes = [int(s) for s in ap.parse_args().sizes.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            stl = Path(tmp) / f"sphere_{n}.stl"
            n = sphere_stl(stl, n)
            rows.append((n, peak_rss_bytes(stl, Path(tmp) / f"w{n}")))
            stl.unlink()
            print(f"{n:>10,} triangles  peak {rows[-1][1] / 2**20:8.1f} MiB", flush=True)
    n = np.array([r[0] for r in rows], float)
    rss = np.array([r[1] for r in rows], float)
    slope = np.polyfit(n, rss, 1)[0]
    print(f"slope: {slope:.0f} B per triangle (peak RSS, load + slice)")


if __name__ == "__main__":
    main()
