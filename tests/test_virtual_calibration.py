"""The calibrated virtual machine shows the paper's behaviour on the example parts (issue 5, acceptance).

Slices examples/stl once (module fixture) and runs the four reference builds of
docs/virtual-machine.md through the same functions that print its table and draw its figure.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner.runtime.virtual import VirtualParams, VirtualPlate
from planner.tools.virtual_calibration import (
    T_REF_PYRAMID_K,
    T_REF_TOTEM_K,
    TOTEM_BREAKS,
    example_tables,
    first_layer_at,
    ilt_of,
    run_cases,
    section_extrema,
)
from planner.runtime.virtual.openloop import simulate_open_loop

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tables():
    return example_tables()


@pytest.fixture(scope="module")
def runs(tables):
    return run_cases(tables, VirtualParams(), seed=0)


@pytest.mark.parametrize("case, climb_k, fall_k", [("totem_150w", 10.0, 30.0), ("totem_150w_idt15", 40.0, 40.0)])
def test_totem_climbs_when_diverging_and_falls_when_converging(runs, case, climb_k, fall_k):
    # Without a dwell the totem stays above ~840 C after its first section, so the later
    # sections swing less than with the 15 s dwell (docs/virtual-machine.md, calibration table).
    ilt = ilt_of(runs[case])
    sections = section_extrema(ilt)
    for i, (first, last, start, peak, end) in enumerate(sections):
        if i % 2 == 0:  # diverging: the ILT ends (near) its maximum, above its start
            assert end > start + climb_k and peak - end < 30.0, sections[i]
        else:  # converging: it falls through the section
            assert end < start - fall_k, sections[i]
    if case != "totem_150w":
        return
    # the later diverging sections still overheat past the totem's 650 C
    for first, last, start, peak, end in sections[2::2]:
        assert peak > T_REF_TOTEM_K + 50.0
    assert ilt.max() < 1250.0  # hot, not absurd


def test_static_dwell_keeps_the_totem_lower_and_bounded(runs):
    hot, cooled = ilt_of(runs["totem_150w"]), ilt_of(runs["totem_150w_idt15"])
    assert (cooled[50:] < hot[50:] - 30.0).all()
    assert cooled.max() < T_REF_TOTEM_K + 15.0
    assert cooled.max() > T_REF_TOTEM_K - 60.0  # near 650 C, not far below


def test_supports_slow_the_pyramid_but_it_still_reaches_620c(runs):
    free, held = ilt_of(runs["pyramid_150w"]), ilt_of(runs["pyramid_supported_150w"])
    free_at, held_at = first_layer_at(free, T_REF_PYRAMID_K), first_layer_at(held, T_REF_PYRAMID_K)
    assert free.max() > T_REF_PYRAMID_K + 80.0
    assert free_at is not None and held_at is not None
    assert held_at > free_at + 40
    assert (held[20:] < free[20:]).all()


def test_more_power_heats_faster(tables):
    table = tables["pyramid"]
    p150 = ilt_of(simulate_open_loop(table, VirtualParams(), 150.0, 0.0))
    p200 = ilt_of(simulate_open_loop(table, VirtualParams(), 200.0, 0.0))
    assert first_layer_at(p200, T_REF_PYRAMID_K) < first_layer_at(p150, T_REF_PYRAMID_K) - 25
    assert p200[99] > p150[99] + 40.0


def test_low_power_and_a_dwell_cool_the_totem_to_t_ref_in_tens_of_seconds(tables):
    """The cooling mode of the paper's controller: P_low = 140 W, wait in 0.8 s snapshots."""
    plate = VirtualPlate(tables["totem"], VirtualParams(), seed=0)
    for _ in range(250):  # uncontrolled into the first diverging section
        plate.expose("totem", 150.0)
        plate.recoat()
    assert plate.surface_k("totem") > T_REF_TOTEM_K + 50.0
    dwells = []
    for _ in range(120):  # through its hottest layers and into the converging section
        plate.expose("totem", 140.0)
        plate.recoat()
        waited = 0.0
        while plate.surface_k("totem") > T_REF_TOTEM_K:
            plate.wait(0.8)
            waited += 0.8
            assert waited < 120.0
        dwells.append(waited)
    assert 1.0 < max(dwells) < 90.0  # first layers: the accumulated heat
    assert np.median(dwells[20:80]) < 30.0


def test_merging_is_invisible_on_the_totem(tables):
    table = tables["totem"]
    params = VirtualParams(absorptivity_noise_rel=0.0)
    merged = simulate_open_loop(table, params, 150.0, 0.0)
    fine = simulate_open_loop(table, params.replace(merge_growth=0.0), 150.0, 0.0)
    assert np.abs(merged.ilt_k["totem"] - fine.ilt_k["totem"]).max() < 0.5
