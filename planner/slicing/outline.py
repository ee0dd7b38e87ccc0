"""Layer outlines straight from the triangles: every plane against every face, in numpy.

The layer table needs, per layer, the area, the perimeter, the number of loops and the hatch
totals. All of them are sums over the section's boundary edges, and a boundary edge is where a
plane cuts a triangle, so they can be had without building the sections' polygons one layer at
a time (what :func:`planner.slicing.sections.section_layers` does with manifold3d, and what
export and the camera still use: they need the loops in order). Here each (face, plane) pair
that crosses gives one oriented segment, all pairs at once:

* a vertex counts as above a plane when z >= z_plane, so a plane through a vertex or an edge
  cuts each face consistently and the segments still close up;
* the segment runs so that the solid lies on its left seen from +z (outer loops come out
  counter-clockwise, holes clockwise, as manifold3d orients them): the face's outward normal
  points to its right, which the winding of the face and the side of its lone vertex decide;
* loops are the connected components of the segments, joined where they share a crossing
  point (a point on a mesh edge, or a vertex lying on the plane).

The mesh must be closed and consistently wound (manifold3d's output of a ``Part`` is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Outline:
    """Boundary segments of a solid's sections at L heights.

    z_mm: (L,); segments_mm: (E, 4) x0, y0, x1, y1 [mm], oriented (solid on the left);
    segment_layer: (E,) layer index of each; area_mm2, perimeter_mm: (L,); loop_count: (L,).
    """

    z_mm: np.ndarray
    segments_mm: np.ndarray
    segment_layer: np.ndarray
    area_mm2: np.ndarray
    perimeter_mm: np.ndarray
    loop_count: np.ndarray

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(E, 4) segments and (E,) layer indices: the interface of ``Sections.edges``."""
        return self.segments_mm, self.segment_layer


# pattern (bit i: vertex i at or above the plane) -> lone vertex, and whether it is the one above
_LONE = np.array([0, 0, 1, 2, 2, 1, 0, 0], dtype=np.int64)
_LONE_ABOVE = np.array([False, True, True, False, True, False, False, False])


def solid_mesh(solid) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices [mm] and (F, 3) int64 faces of a manifold3d.Manifold."""
    mesh = solid.to_mesh64() if hasattr(solid, "to_mesh64") else solid.to_mesh()
    vertices = np.asarray(mesh.vert_properties, dtype=float)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64).reshape(-1, 3)
    return vertices, faces


def plane_outline(vertices_mm: np.ndarray, faces: np.ndarray, z_mm: np.ndarray) -> Outline:
    """Cut the closed mesh (V, 3) / (F, 3) with the horizontal planes z_mm (L,), increasing."""
    v = np.asarray(vertices_mm, dtype=float)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    z = np.asarray(z_mm, dtype=float)
    n_layers = len(z)
    fz = v[f, 2]  # (F, 3)
    # Planes with zmin < z_k <= zmax cross the face (some vertex below, some at or above).
    first = np.searchsorted(z, fz.min(axis=1), side="right")
    last = np.searchsorted(z, fz.max(axis=1), side="right")
    n_cuts = last - first
    face = np.repeat(np.arange(len(f)), n_cuts)
    offset = np.cumsum(n_cuts) - n_cuts  # where each face's pairs start
    layer = np.repeat(first - offset, n_cuts) + np.arange(len(face))
    zk = z[layer]
    above = fz[face] >= zk[:, None]  # (E, 3)
    # The lone vertex, the one on its own side of the plane, from the 3-bit pattern of
    # ``above`` (1..6; 0 and 7 do not cross).
    code = above[:, 0] + 2 * above[:, 1].astype(np.int8) + 4 * above[:, 2].astype(np.int8)
    lone = _LONE[code]
    lone_above = _LONE_ABOVE[code]
    ia = f[face, lone]
    ib = f[face, (lone + 1) % 3]
    ic = f[face, (lone + 2) % 3]

    def cut(ip, iq):
        """Point where the plane meets edge ip -> iq, and a key naming that point."""
        # Interpolate from the edge's lower-numbered vertex, whichever face asks: the two faces
        # on an edge have different lone vertices, and interpolating from opposite ends rounds
        # differently. Their segments then met a hair apart, and a scan line through that
        # point was counted by both or by neither: examples/stl/bracket.stl, where the diagonals
        # of the web's side faces cut the mid-planes on scan lines, had 2.5 or 7.5 mm of hatch
        # too much or too little (and a vector) in 22 of its 500 layers.
        lo, hi = np.minimum(ip, iq), np.maximum(ip, iq)
        p, q = v[lo], v[hi]  # the ends gathered in that order (not gathered, then swapped)
        t = (zk - p[:, 2]) / (q[:, 2] - p[:, 2])
        xy = p[:, :2] + t[:, None] * (q[:, :2] - p[:, :2])
        key = len(v) + lo * len(v) + hi  # an edge's interior point
        key = np.where(t <= 0.0, lo, np.where(t >= 1.0, hi, key))  # a vertex on the plane
        return xy, key

    p_xy, p_key = cut(ia, ib)
    q_xy, q_key = cut(ia, ic)
    # Orientation: the outward normal must point to the right of the segment. With the face
    # wound counter-clockwise seen from outside (a, b, c following the winding from the lone
    # vertex), p -> q runs that way when the lone vertex is above the plane and the other way
    # when it is below (the face's normal need not be computed).
    flip = ~lone_above
    start = np.where(flip[:, None], q_xy, p_xy)
    end = np.where(flip[:, None], p_xy, q_xy)
    segments = np.hstack([start, end])

    cross = start[:, 0] * end[:, 1] - end[:, 0] * start[:, 1]
    area = 0.5 * np.bincount(layer, weights=cross, minlength=n_layers)
    length = np.hypot(end[:, 0] - start[:, 0], end[:, 1] - start[:, 1])
    perimeter = np.bincount(layer, weights=length, minlength=n_layers)
    loops = np.zeros(n_layers, dtype=np.int64)
    e = len(layer)
    if e:
        # Each segment's successor is the segment that starts where it ends (same crossing
        # point, same layer); loops are the components of that successor graph.
        p_key = p_key * n_layers + layer
        q_key = q_key * n_layers + layer
        start_key, end_key = np.where(flip, q_key, p_key), np.where(flip, p_key, q_key)
        order = np.argsort(start_key, kind="stable")
        at = np.searchsorted(start_key[order], end_key).clip(max=e - 1)
        successor = order[at]
        closed = start_key[successor] == end_key  # False only on an open (broken) mesh
        n_comp, label = _components(successor, closed)
        # A plane touching a peak or a pit yields zero-length segments only: not a loop.
        comp_length = np.bincount(label, weights=length, minlength=n_comp)
        comp_layer = np.zeros(n_comp, dtype=np.int64)
        comp_layer[label] = layer
        real = comp_length > 1e-12 * float(length.max()) if length.max() > 0 else np.zeros(n_comp, bool)
        loops = np.bincount(comp_layer[real], minlength=n_layers).astype(np.int64)
    return Outline(z, segments, layer.astype(np.int64), area, perimeter, loops)


def _components(successor: np.ndarray, closed: np.ndarray) -> tuple[int, np.ndarray]:
    """(count, label) of the loops the successor map (E,) forms. On a closed mesh it is a
    permutation, whose cycles are the loops: each segment's label becomes the least index on
    its cycle by pointer doubling (log2 of the longest loop steps, numpy only: scipy.sparse's
    import was most of a small part's slicing time). An open mesh's paths go to scipy."""
    if not closed.all():
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        i = np.flatnonzero(closed)
        e = len(successor)
        graph = coo_matrix((np.ones(i.size), (i, successor[i])), shape=(e, e))
        return connected_components(graph, directed=False)
    label = np.arange(len(successor))
    jump = successor.copy()
    while True:
        new = np.minimum(label, label[jump])
        if np.array_equal(new, label):
            break
        label, jump = new, jump[jump]
    # Each cycle's label is its least index, which labels itself: number the cycles by it in
    # increasing order (what np.unique(label, return_inverse=True) gave, without its sort).
    root = label == np.arange(len(label))
    return int(root.sum()), (np.cumsum(root) - 1)[label]
