"""The laser's time elsewhere between a part's exposures, against the plate's scan walked event by event."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as hs

from planner.thermal.scan_order import other_laser_s


@settings(max_examples=60, deadline=None)
@given(seed=hs.integers(0, 10_000), n_p=hs.integers(1, 4), n_l=hs.integers(2, 8))
def test_other_laser_time_is_the_gap_in_the_scan_timeline(seed, n_p, n_l):
    rng = np.random.default_rng(seed)
    exposure = rng.uniform(0.1, 5.0, (n_p, n_l))
    support = np.where(rng.uniform(size=(n_p, n_l)) < 0.5, rng.uniform(0.0, 2.0, (n_p, n_l)), 0.0)
    active = rng.uniform(size=(n_p, n_l)) < 0.8
    support = np.where(active, support, 0.0)
    recoat = 7.0
    # Walk the plate: each layer scans the parts in order, each followed by its supports; then
    # the recoat. end[p, k]: when part p's own exposure of layer k ends; start[p, k]: begins.
    t, start, end = 0.0, np.full((n_p, n_l), np.nan), np.full((n_p, n_l), np.nan)
    for k in range(n_l):
        for p in range(n_p):
            if active[p, k]:
                start[p, k] = t
                t += exposure[p, k]
                end[p, k] = t
            t += support[p, k]
        t += recoat
    other = other_laser_s(exposure, support, active)
    for p in range(n_p):
        for k in range(n_l - 1):
            if active[p, k] and active[p, k + 1]:
                assert np.isclose(start[p, k + 1] - end[p, k] - recoat, other[p, k])
