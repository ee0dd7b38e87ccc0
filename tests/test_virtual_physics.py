"""The virtual machine's physics against closed forms, its energy balance and its numerics.

Synthetic layer tables keep these fast; the example parts are in test_virtual_calibration.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.artefacts.layers import COLUMNS, LayerTable
from planner.errors import PlannerError
from planner.runtime.virtual import VirtualParams, VirtualPlate
from planner.runtime.virtual.openloop import simulate_open_loop

LAYER_MM = 0.03


def table(area_mm2, part="p", exposure_s=None, support_mm2=None, perimeter_mm=None) -> LayerTable:
    """A layer table of square sections (perimeter 4 sqrt(A) unless given), exposure A / (v h)."""
    a = np.asarray(area_mm2, float)
    n = a.size
    cols = {name: np.zeros(n) for name in COLUMNS if name != "part"}
    cols["layer"] = np.arange(1, n + 1)
    cols["z_mm"] = (np.arange(1, n + 1) - 0.5) * LAYER_MM
    cols["area_mm2"] = a
    cols["contour_mm"] = 4.0 * np.sqrt(a) if perimeter_mm is None else np.broadcast_to(perimeter_mm, (n,)).astype(float)
    cols["exposure_s"] = a / (800.0 * 0.1) if exposure_s is None else np.broadcast_to(exposure_s, (n,)).astype(float)
    if support_mm2 is not None:
        s = np.asarray(support_mm2, float)
        cols["support_area_mm2"] = s
        cols["support_contour_mm"] = 2.0 * s / 0.4  # walls 0.4 mm thick
        cols["support_exposure_s"] = s / (800.0 * 0.1)
    for name in ("layer", "contours", "hatch_vectors", "support_hatch_vectors"):
        cols[name] = np.asarray(cols[name]).astype(np.int64)
    return LayerTable(part=np.array([part] * n, dtype=object), **cols)


def concat(*tables) -> LayerTable:
    return LayerTable.concat(list(tables))


# A plain conducting bar: constant properties, Dirichlet plate, nothing lost anywhere else.
BAR = VirtualParams(
    absorptivity=1.0, absorptivity_noise_rel=0.0,
    specific_heat_slope_j_per_kg_k2=0.0, conductivity_slope_w_per_m_k2=0.0,
    powder_loss_length_m=1e30, convection_w_per_m2_k=0.0, emissivity_powder=0.0, emissivity_solid=0.0,
    plate_contact_resistance_m2_k_per_w=0.0, plate_conductivity_w_per_m_k=1e30,
    recoat_powder_temperature_k=673.15, merge_growth=0.0,
)


def stack_instantly(plate: VirtualPlate, part: str, n: int) -> None:
    """Build n layers in zero time (zero exposure, zero recoat): a uniform stack at the powder temperature."""
    for _ in range(n - 1):
        plate.expose(part, 0.0)
        plate.recoat(0.0)
    plate.expose(part, 0.0)


@pytest.mark.parametrize(
    "numerics, tolerance_k",
    [
        # fine steps: the finite-volume solution itself, 300 nodes
        (dict(first_step_s=0.001, step_growth=1.2, max_step_s=0.05), {2.0: 0.005, 10.0: 0.002, 40.0: 0.002}),
        # the default steps: largest right after a discontinuity, gone by the time an ILT is read
        ({}, {2.0: 0.6, 10.0: 0.05, 40.0: 0.02}),
    ],
)
def test_bar_relaxes_like_the_fourier_series(numerics, tolerance_k):
    """Uniform 9 mm bar at 673 K, plate held at 473 K below, insulated elsewhere."""
    n = 300
    p = BAR.replace(**numerics)
    plate = VirtualPlate(table(np.full(n, 4.0), exposure_s=0.0), p)
    stack_instantly(plate, "p", n)
    L = n * LAYER_MM * 1e-3
    alpha = p.conductivity_w_per_m_k / (p.density_kg_per_m3 * p.specific_heat_j_per_kg_k)
    ts, t0 = p.plate_temperature_k, p.recoat_powder_temperature_k
    t1 = LAYER_MM * 1e-3  # layer 1 started at the plate temperature, the others at t0
    m = np.arange(400)
    lam = (2 * m + 1) * math.pi / (2 * L)
    b = (t0 - ts) * 2.0 * np.cos(lam * t1) / (lam * L)  # sine coefficients of that start
    elapsed = 0.0
    for t_s, tol in tolerance_k.items():
        plate.wait(t_s - elapsed)
        elapsed = t_s
        prof = plate.profile("p")
        z = prof["z_m"]
        exact = ts + (b * np.sin(np.outer(z, lam)) * np.exp(-(lam**2) * alpha * t_s)).sum(1)
        err = np.abs(prof["t_k"] - exact).max()
        assert err < tol, (t_s, err)


def test_bar_steady_state_with_a_flux_is_linear():
    n, area_mm2, q_w = 200, 4.0, 0.5
    exposure = np.zeros(n)
    exposure[-1] = 4000.0  # the last layer's "exposure" holds the flux on until steady
    params = BAR.replace(recoat_powder_temperature_k=BAR.plate_temperature_k)
    plate = VirtualPlate(table(np.full(n, area_mm2), exposure_s=exposure), params)
    stack_instantly(plate, "p", n - 1)
    plate.recoat(0.0)
    plate.expose("p", q_w)
    prof = plate.profile("p")
    k, a = params.conductivity_w_per_m_k, area_mm2 * 1e-6
    exact = params.plate_temperature_k + q_w * prof["z_m"] / (k * a)
    assert np.abs(prof["t_k"] - exact).max() < 1e-6 * (exact[-1] - params.plate_temperature_k)
    # and the whole flux goes to the plate
    e = plate.energy("p")
    assert e.plate_j == pytest.approx(e.laser_j - e.stored_change_j, rel=1e-9)


def test_steady_state_with_temperature_dependent_conductivity():
    """Kirchhoff transform: int k(T) dT = q z / A, k = k0 + k1 T, solved for T(z)."""
    n, area_mm2, q_w = 200, 4.0, 2.0
    exposure = np.zeros(n)
    exposure[-1] = 4000.0
    # refreeze_k small: k is otherwise linearised at a temperature up to 20 K off
    params = BAR.replace(conductivity_slope_w_per_m_k2=0.01571, recoat_powder_temperature_k=BAR.plate_temperature_k,
                         refreeze_k=0.05)
    plate = VirtualPlate(table(np.full(n, area_mm2), exposure_s=exposure), params)
    stack_instantly(plate, "p", n - 1)
    plate.recoat(0.0)
    plate.expose("p", q_w)
    prof = plate.profile("p")
    k0, k1, ts = params.conductivity_w_per_m_k, params.conductivity_slope_w_per_m_k2, params.plate_temperature_k
    rhs = k0 * ts + 0.5 * k1 * ts**2 + q_w * prof["z_m"] / (area_mm2 * 1e-6)
    exact = (-k0 + np.sqrt(k0**2 + 2 * k1 * rhs)) / k1
    assert exact[-1] - ts > 150.0
    assert np.abs(prof["t_k"] - exact).max() < 0.02


def diverging_part(n=240):
    side = 2.0 + 2.0 * np.arange(n) * LAYER_MM / math.tan(math.radians(50))
    side[n // 2 :] = side[n // 2] - 2.0 * np.arange(n - n // 2) * LAYER_MM / math.tan(math.radians(60))
    return side**2


def test_energy_balance_closes_over_a_build_with_every_loss():
    n = 240
    area = diverging_part(n)
    ring = np.maximum(area[-1] - area, 0.0)
    supports = ring / 3.0
    supports[n // 2 :] = 0.0  # supports end halfway
    tab = concat(table(area, "a", support_mm2=supports), table(np.full(150, 30.0), "b"))
    plate = VirtualPlate(tab, VirtualParams(), seed=3)
    simulate_open_loop(tab, VirtualParams(), {"a": 170.0, "b": 150.0}, np.r_[np.zeros(100), np.full(140, 7.0)],
                       snapshot_s=0.8, plate=plate)
    for part in ("a", "b"):
        e = plate.energy(part)
        assert e.laser_j > 1e3
        for value in (e.plate_j, e.powder_loss_j, e.convection_j, e.radiation_j):
            assert value > 0.0
        assert abs(e.residual_j) < 1e-9 * e.laser_j, e


def test_merging_changes_the_ilt_by_less_than_half_a_kelvin():
    tab = table(diverging_part(400))
    merged = simulate_open_loop(tab, VirtualParams(absorptivity_noise_rel=0.0), 150.0, 5.0)
    plate = VirtualPlate(tab, VirtualParams(absorptivity_noise_rel=0.0))
    fine = simulate_open_loop(tab, VirtualParams(merge_growth=0.0, absorptivity_noise_rel=0.0), 150.0, 5.0)
    assert np.abs(merged.ilt_k["p"] - fine.ilt_k["p"]).max() < 0.5
    assert np.abs(merged.pre_idt_k["p"] - fine.pre_idt_k["p"]).max() < 0.5
    # and the merged stack is small
    simulate_open_loop(tab, VirtualParams(absorptivity_noise_rel=0.0), 150.0, 5.0, plate=plate)
    assert plate.node_count("p") < 50


def test_time_steps_are_converged():
    """Default numerics against a converged run (steps 25x finer, properties refrozen every 0.5 K).

    The difference, a slight warm bias of the default steps, stays below the camera's 0.75 K noise.
    """
    tab = table(diverging_part(200))
    params = VirtualParams(absorptivity_noise_rel=0.0)
    fine = params.replace(first_step_s=0.002, step_growth=1.2, max_step_s=0.1, refreeze_k=0.5)
    a = simulate_open_loop(tab, params, 150.0, 15.0, snapshot_s=0.8)
    b = simulate_open_loop(tab, fine, 150.0, 15.0, snapshot_s=0.8)
    assert b.ilt_k["p"].max() - b.ilt_k["p"][0] > 100.0
    assert np.abs(a.ilt_k["p"] - b.ilt_k["p"]).max() < 0.6
    assert np.abs(a.pre_idt_k["p"] - b.pre_idt_k["p"]).max() < 0.6


def test_deterministic_for_a_seed_and_noisy_across_seeds():
    tab = table(diverging_part(120))
    runs = [simulate_open_loop(tab, VirtualParams(), 150.0, 2.0, seed=s).ilt_k["p"] for s in (7, 7, 8)]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0] - runs[2]).max() > 0.01


@pytest.mark.parametrize("stop", ["after_recoat", "mid_dwell", "after_expose"])
def test_restore_continues_bit_for_bit(stop):
    tab = concat(table(diverging_part(160), "a", support_mm2=np.linspace(40, 0, 160)), table(np.full(160, 25.0), "b"))
    params = VirtualParams()

    def layer(plate, k, part_two=True):
        plate.expose("a", 150.0 + (k % 3))
        if part_two:
            plate.expose("b", 160.0)
        plate.recoat()
        for _ in range(4):
            plate.wait(0.8)
            plate.surface_k("a")

    def rest(plate, k0):
        out = []
        for k in range(k0, 160):
            out.append((plate.surface_k("a"), plate.surface_k("b"), plate.time_s))
            layer(plate, k)
        return np.array(out), plate.energy("a")

    a = VirtualPlate(tab, params, seed=5)
    for k in range(80):
        layer(a, k)
    if stop == "mid_dwell":
        a.expose("a", 150.0)
        a.expose("b", 160.0)
        a.recoat()
        a.wait(0.8)
    elif stop == "after_expose":
        a.expose("a", 150.0)
    saved = a.state()
    b = VirtualPlate(tab, params, seed=5)
    b.restore(type(saved).from_bytes(saved.to_bytes()))

    def finish(plate):
        if stop == "mid_dwell":
            for _ in range(3):
                plate.wait(0.8)
            return rest(plate, 81)
        if stop == "after_expose":
            plate.expose("b", 160.0)
            plate.recoat()
            for _ in range(4):
                plate.wait(0.8)
            return rest(plate, 81)
        return rest(plate, 80)

    ra, ea = finish(a)
    rb, eb = finish(b)
    np.testing.assert_array_equal(ra, rb)
    assert ea == eb


def test_restore_refuses_a_state_of_another_plate():
    tab = table(diverging_part(20))
    a = VirtualPlate(tab, VirtualParams(), seed=1)
    with pytest.raises(PlannerError, match="another layer table"):
        VirtualPlate(tab, VirtualParams(), seed=2).restore(a.state())


def test_driver_errors_are_planner_errors():
    plate = VirtualPlate(table(np.full(3, 10.0)), VirtualParams())
    with pytest.raises(PlannerError, match="no part"):
        plate.surface_k("nope")
    plate.expose("p", 150.0)
    with pytest.raises(PlannerError, match="recoat first"):
        plate.expose("p", 150.0)
    with pytest.raises(PlannerError, match=">= 0"):
        plate.wait(-1.0)
    plate.recoat()
    with pytest.raises(PlannerError, match="power_w"):
        plate.expose("p", float("nan"))
    for _ in range(2):
        plate.expose("p", 150.0)
        plate.recoat()
    with pytest.raises(PlannerError, match="finished"):
        plate.expose("p", 150.0)
    with pytest.raises(PlannerError, match="no cross-section"):
        VirtualPlate(table(np.array([1.0, 0.0, 1.0])), VirtualParams())
    with pytest.raises(PlannerError, match="absorptivity"):
        VirtualParams(absorptivity=1.5)
    with pytest.raises(PlannerError, match="unknown"):
        VirtualParams().replace(nonsense_k=1.0)


def test_parts_share_the_time_line():
    """While one part is exposed the other cools; exposure order matters."""
    tab = concat(table(np.full(60, 60.0), "a"), table(np.full(60, 60.0), "b"))
    ab = simulate_open_loop(tab, VirtualParams(absorptivity_noise_rel=0.0), 150.0, 0.0, order=["a", "b"])
    ba = simulate_open_loop(tab, VirtualParams(absorptivity_noise_rel=0.0), 150.0, 0.0, order=["b", "a"])
    single = simulate_open_loop(table(np.full(60, 60.0), "a"), VirtualParams(absorptivity_noise_rel=0.0), 150.0, 0.0)
    # the layer time is longer with two parts, so each is cooler than alone
    assert (ab.ilt_k["a"][10:] < single.ilt_k["a"][10:]).all()
    # symmetric parts: swapping the order swaps the roles
    np.testing.assert_allclose(ab.ilt_k["a"], ba.ilt_k["b"], rtol=0, atol=1e-9)
    assert ab.build_time_s == pytest.approx(2 * single.build_time_s - 60 * 10.5, rel=1e-12)


def test_first_layers_of_a_tiny_neck_stay_finite():
    """0.16 mm^2 on the plate: the layer-average spike is thousands of kelvin for milliseconds."""
    tab = table(np.linspace(0.16, 4.0, 40))
    res = simulate_open_loop(tab, VirtualParams(), 150.0, 0.0)
    assert np.all(np.isfinite(res.ilt_k["p"])) and np.all(np.isfinite(res.pre_idt_k["p"]))
    assert res.ilt_k["p"].max() < 1000.0
