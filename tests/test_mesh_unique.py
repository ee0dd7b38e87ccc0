"""planner.slicing.mesh._exact_unique_rows against what it replaced, np.unique over each row's
12 bytes: the same vertices in the same order (manifold3d's mesh, and so every last bit of the
slicer's sums, follows that order; issue 17 item 7 made the load faster without changing it)."""

import numpy as np
import pytest

from planner.slicing.mesh import _exact_unique_rows


def _reference(v):
    key = np.ascontiguousarray(v).view(np.dtype((np.void, 12))).ravel()
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)


@pytest.mark.parametrize("seed", range(5))
def test_the_same_rows_in_the_same_order_as_np_unique_of_the_bytes(seed):
    rng = np.random.default_rng(seed)
    pool = rng.normal(size=(200, 3)).astype(np.float32)
    pool[:10, 0] = 0.0
    pool[10:20, 0] = -0.0  # another bit pattern: another vertex, as before
    pool[20:30] = pool[30:40] * np.float32(1 + 2**-23)  # one ulp apart: distinct
    pool[40:50, 1] = pool[50:60, 1]  # rows sharing one or two coordinates
    pool[60:70, :2] = pool[70:80, :2]
    v = pool[rng.integers(0, len(pool), size=3 * 1000)]
    first, inverse = _exact_unique_rows(v)
    ref_first, ref_inverse = _reference(v)
    assert np.array_equal(first, ref_first) and np.array_equal(inverse, ref_inverse)
    assert np.array_equal(v[first][inverse].view(np.uint32), v.view(np.uint32))


def test_a_real_mesh_gives_the_same_arrays(examples_dir):
    from pathlib import Path

    from planner.slicing.mesh import _read_binary_stl

    v = np.ascontiguousarray(_read_binary_stl(Path(examples_dir) / "sphere_bores.stl", []), dtype=np.float32)
    first, inverse = _exact_unique_rows(v)
    ref_first, ref_inverse = _reference(v)
    assert np.array_equal(first, ref_first) and np.array_equal(inverse, ref_inverse)
