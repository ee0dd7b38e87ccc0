"""The layer-stack model (planner.thermal.stack) against independent constructions: the matrix
exponential, a fine ODE integration, enthalpy balances, brute-force dwell search; and its fit
(planner.thermal.stackfit) on logs the model made itself."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from planner.artefacts.buildlog import BuildLog
from planner.config import Config
from planner.errors import PlannerError
from planner.thermal import stack as st
from planner.thermal import stackfit as sf
from planner.thermal.constants import ThermalConstants

MAT = ThermalConstants.from_config(Config())
LAYOUT = st.StackLayout((0.15e-3, 0.45e-3, 1.2e-3))  # small nodes: short test parts still fill them
PARAMS = st.StackParams(absorptivity=0.45, conductivity_w_per_m_k=22.0, powder_effusivity_w_s05_per_m2_k=350.0,
                        top_loss_w_per_m2_k=12.0, plate_conductivity_w_per_m_k=1.5, emissivity=0.3)


def part(n=80, side0_mm=2.0, slope=0.03, t_m=30e-6) -> st.PartStack:
    """A square inverted frustum: side grows by 2 t / tan(overhang) per layer (mm)."""
    side = (side0_mm + slope * np.arange(n)) * 1e-3
    return st.PartStack(side**2, 4 * side, np.full(n, t_m))


def schedule(n, power=150.0, idt=5.0, stk=None):
    area = (stk or part(n)).area_m2
    exposure = area / (1e-4 * 0.8)  # hatch 0.1 mm at 800 mm/s
    return np.full(n, power), exposure, np.zeros(n), np.full(n, idt)


def loaded(system, i, top_k, fused):
    K, q = st.loaded_system(system, np.full(len(system), top_k), fused)
    return K[i], q[i]


@settings(max_examples=25, deadline=None)
@given(i=hs.integers(0, 79), t=hs.floats(0.01, 200.0), top=hs.floats(480.0, 1300.0))
def test_phase_is_the_matrix_exponential(i, t, top):
    """One phase's propagator V exp(-lambda t) W equals expm(-C^-1 K t) (scipy, Pade)."""
    system = st.stack_system(part(), PARAMS, MAT, LAYOUT)
    fused = st.fused_times_s(np.full(len(system), 20.0))
    maps = st.stack_maps(system, np.full(len(system), top), fused)
    K, _ = loaded(system, i, top, fused)
    ref = expm(-np.diag(1.0 / system.capacity[i]) @ K * t)
    got = maps.propagator(np.full(len(system), t))[i]
    assert np.allclose(got, ref, rtol=1e-9, atol=1e-12)


def test_layer_against_fine_ode_integration():
    """A whole layer (remap, exposure, recoat, dwell) against solve_ivp of C dx/dt = -K x + q + b P."""
    n = 60
    stk = part(n)
    system = st.stack_system(stk, PARAMS, MAT, LAYOUT)
    p, te, oth, idt = schedule(n)
    fused = st.fused_times_s(te + oth + MAT.recoat_s + idt)
    top = np.full(n, 900.0)
    maps = st.stack_maps(system, top, fused)
    lm = st.layer_maps(maps, te, oth + MAT.recoat_s, idt)
    i = 45
    rng = np.random.default_rng(1)
    x = 600.0 + 300.0 * rng.random(LAYOUT.n_nodes)
    K, q = loaded(system, i, 900.0, fused)
    C = system.capacity[i]
    xs = system.remap[i] @ x + system.remap_offset_k[i]

    def run(x0, power, dt):
        rhs = lambda _t, y: (-K @ y + q + system.absorbed * power) / C  # noqa: E731
        return solve_ivp(rhs, (0.0, dt), x0, method="Radau", rtol=1e-11, atol=1e-9).y[:, -1]

    xe = run(xs, p[i], te[i])
    xo = run(xe, 0.0, oth[i] + MAT.recoat_s)
    xd = run(xo, 0.0, idt[i])
    assert np.allclose(lm.pre[i] @ x + lm.pre_offset_k[i] + p[i] * lm.pre_gain_k_per_w[i], xo, atol=1e-6)
    assert np.allclose(lm.full[i] @ x + lm.full_offset_k[i] + p[i] * lm.full_gain_k_per_w[i], xd, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(i=hs.integers(1, 199), seed=hs.integers(0, 2**31 - 1))
def test_remap_conserves_enthalpy(i, seed):
    """Adding layer i moves layers between nodes with their enthalpy and brings the new one at T_s:
    sum C x after = sum C x before + c_i T_s."""
    stk = part(200)
    system = st.stack_system(stk, PARAMS, MAT, LAYOUT)
    x = 500.0 + 600.0 * np.random.default_rng(seed).random(LAYOUT.n_nodes)
    rho_c = MAT.specific_heat_j_per_kg_k * MAT.density_kg_per_m3
    c_new = rho_c * stk.thickness_m[i] * stk.area_m2[i]
    held_before = np.where(system.capacity[i - 1] != 1.0, system.capacity[i - 1], 0.0)
    held_after = np.where(system.capacity[i] != 1.0, system.capacity[i], 0.0)
    y = system.remap[i] @ x + system.remap_offset_k[i]
    assert held_after @ y == pytest.approx(held_before @ x + c_new * MAT.plate_temperature_k, rel=1e-12)
    assert held_after.sum() == pytest.approx(rho_c * np.sum(stk.thickness_m[: i + 1] * stk.area_m2[: i + 1]), rel=1e-12)


def test_insulated_part_keeps_its_energy():
    """Without any loss but the plate, and the plate cut off, a part's stored heat is what the
    laser put in (plus the powder's enthalpy at T_s): the layers' sum closes."""
    params = st.StackParams(absorptivity=0.5, conductivity_w_per_m_k=22.0, powder_effusivity_w_s05_per_m2_k=0.0,
                            top_loss_w_per_m2_k=0.0, plate_conductivity_w_per_m_k=1e-9, emissivity=0.0)
    n = 40
    stk = part(n)
    system = st.stack_system(stk, params, MAT, LAYOUT)
    p, te, oth, idt = schedule(n)
    tr = st.simulate_plate([system], p[:, None], te[:, None], oth[:, None], MAT.recoat_s, np.ones((n, 1), bool), idt_s=idt)
    x_end = st.simulate_maps(st.stack_maps(system, tr.ilt_k[:, 0], tr.fused_at_s), p, te, oth + MAT.recoat_s, idt,
                             st.initial_state(MAT, LAYOUT)).states_k[-1]
    held = np.where(system.capacity[-1] != 1.0, system.capacity[-1], 0.0)
    rho_c = MAT.specific_heat_j_per_kg_k * MAT.density_kg_per_m3
    total_c = rho_c * np.sum(stk.thickness_m * stk.area_m2)
    stored = held @ (x_end - MAT.plate_temperature_k)
    laser = 0.5 * np.sum(p * te)
    # the plate takes 4 k sqrt(A/pi) (T - T_s) at k = 1e-9 W/(m K), some 1e-8 of the heat; the
    # nearly singular K (its slowest rate ~1e-12 /s) costs digits in x_inf - x: 1e-5 is what is left
    assert stored == pytest.approx(laser, rel=1e-5)
    assert total_c > 0


def test_dwell_to_reach_against_a_dense_search():
    rng = np.random.default_rng(3)
    for _ in range(50):
        rates = np.sort(rng.uniform(1e-3, 5.0, 4))
        V0 = rng.uniform(0.1, 1.0, 4)
        coef = rng.uniform(5.0, 80.0, 4)
        y_inf = 700.0
        target = y_inf + rng.uniform(1.0, V0 @ coef - 1.0)
        t = st.dwell_to_reach(V0, coef, rates, y_inf, target)
        grid = np.linspace(0.0, 2 * t + 1.0, 200001)
        y = y_inf + np.exp(-np.outer(grid, rates)) @ (V0 * coef)
        t_ref = grid[np.argmax(y <= target)]
        assert t == pytest.approx(t_ref, abs=2 * (grid[1] - grid[0]))
    assert st.dwell_to_reach(V0, coef, rates, 700.0, 10_000.0) == 0.0
    assert st.dwell_to_reach(V0, coef, rates, 700.0, 699.0) == math.inf


def test_cooling_mode_reaches_t_ref():
    """In the cooling mode every layer that needed a dwell starts the next one at T_ref."""
    n = 150
    stk = part(n, side0_mm=3.0, slope=0.1)
    system = st.stack_system(stk, PARAMS, MAT, LAYOUT)
    p, te, oth, _ = schedule(n, stk=stk)
    t_ref = 900.0
    cool = st.simulate_plate([system], p[:, None], te[:, None], oth[:, None], MAT.recoat_s, np.ones((n, 1), bool),
                             t_ref_k=np.array([t_ref]))
    dwelt = np.nonzero(cool.idt_s[:-1] > 0)[0]
    assert dwelt.size > 20
    assert np.allclose(cool.ilt_k[dwelt + 1, 0], t_ref, atol=1e-6)
    assert np.all(cool.pre_idt_k[dwelt, 0] > t_ref)


def synthetic_log(stk, params, power, idt, noise_k=0.0, seed=0) -> BuildLog:
    n = len(stk)
    system = st.stack_system(stk, params, MAT, LAYOUT)
    _, te, oth, _ = schedule(n, stk=stk)
    tr = st.simulate_plate([system], power[:, None], te[:, None], oth[:, None], MAT.recoat_s, np.ones((n, 1), bool), idt_s=idt)
    rng = np.random.default_rng(seed)
    return BuildLog.from_arrays(part=np.full(n, "p", dtype=object), layer=np.arange(1, n + 1), power_w=power, idt_s=idt,
                                ilt_k=tr.ilt_k[:, 0] + rng.normal(0, noise_k, n), exposure_s=te,
                                pre_idt_k=tr.pre_idt_k[:, 0] + rng.normal(0, noise_k, n), mode="static", source="synthetic",
                                ambient_k=MAT.ambient_temperature_k)


class _Table:
    """The few LayerTable fields part_runs and log_geometry read."""

    def __init__(self, stk, exposure):
        n = len(stk)
        self.part = np.full(n, "p", dtype=object)
        self.layer = np.arange(1, n + 1)
        self.parts = ["p"]
        self.area_mm2 = stk.area_m2 * 1e6
        self.contour_mm = stk.perimeter_m * 1e3
        self.z_mm = (np.arange(n) + 0.5) * stk.thickness_m * 1e3
        self.exposure_s = exposure
        self.total_exposure_s = exposure
        self.support_area_mm2 = np.zeros(n)

    def of_part(self, p):
        return self


def test_fit_recovers_the_parameters_of_its_own_log():
    """A noise-free log made by the model gives back its parameters; with the camera's 0.75 K
    noise they come back within four standard errors."""
    n = 300
    stk = part(n, side0_mm=2.0, slope=0.05)
    rng = np.random.default_rng(7)
    power, idt = np.full(n, 150.0), np.where(rng.random(n) < 0.5, 5.0, 20.0)
    truth = PARAMS
    start = st.StackModel(st.StackParams(**{**truth.to_json_dict(), "absorptivity": 0.3, "powder_effusivity_w_s05_per_m2_k": 200.0,
                                            "top_loss_w_per_m2_k": 30.0, "plate_conductivity_w_per_m_k": 5.0}), LAYOUT)
    table = _Table(stk, schedule(n, stk=stk)[1])
    for noise in (0.0, 0.75):
        log = synthetic_log(stk, truth, power, idt, noise_k=noise, seed=11)
        runs = sf.part_runs(log, table, MAT)
        fit = sf.fit_stack(runs, MAT, start)
        assert fit.converged
        for name in st.FITTED:
            got, want = getattr(fit.model.params, name), getattr(truth, name)
            if noise == 0.0:
                assert got == pytest.approx(want, rel=1e-4), name
            else:
                assert abs(got - want) <= 4 * fit.se[name] + 1e-9, (name, got, want, fit.se[name])
        if noise == 0.0:
            assert fit.stats[0].mape_pct < 1e-4


def test_a_plates_parts_step_together_as_each_would_alone():
    """simulate_plate steps the parts of one model together (one batched eigen-decomposition per
    layer) and a part of other parameters on its own: on a common clock (every layer's laser
    time the same, the dwell given) each part's trajectory is the one it has simulated alone,
    with a part that ends early and one of another model on the plate."""
    n = 60
    stacks = [part(n), part(n, side0_mm=3.0, slope=0.02), part(45, side0_mm=2.5)]
    other = st.StackParams(**{**PARAMS.to_json_dict(), "emissivity": 0.5, "absorptivity": 0.35})
    systems = [st.stack_system(stacks[0], PARAMS, MAT, LAYOUT), st.stack_system(stacks[1], other, MAT, LAYOUT),
               st.stack_system(stacks[2], PARAMS, MAT, LAYOUT)]
    rng = np.random.default_rng(3)
    power = rng.uniform(140.0, 200.0, (n, 3))
    te = np.zeros((n, 3))
    act = np.zeros((n, 3), bool)
    for j, s in enumerate(stacks):
        te[: len(s), j] = s.area_m2 / (1e-4 * 0.8)
        act[: len(s), j] = True
    laser = te.max() * 1.5
    oth = np.where(act, laser - te, 0.0)
    idt = rng.uniform(0.0, 20.0, n)
    pauses = np.where(rng.uniform(size=n) < 0.3, 2.0, 0.0)
    plate = st.simulate_plate(systems, power, te, oth, MAT.recoat_s, act, idt_s=idt, pause_s=pauses)
    for j, s in enumerate(systems):
        alone = st.simulate_plate([s], power[:, j:j + 1], te[:, j:j + 1], oth[:, j:j + 1], MAT.recoat_s,
                                  act[:, j:j + 1], idt_s=idt, pause_s=pauses)
        np.testing.assert_allclose(plate.ilt_k[:, j], alone.ilt_k[:, 0], rtol=1e-13, atol=1e-9)
        np.testing.assert_allclose(plate.pre_idt_k[:, j], alone.pre_idt_k[:, 0], rtol=1e-13, atol=1e-9)
        np.testing.assert_allclose(plate.states_k[j], alone.states_k[0], rtol=1e-13, atol=1e-9)
        if j == 0:  # a part that runs to the last layer keeps the plate's clock
            np.testing.assert_array_equal(plate.fused_at_s, alone.fused_at_s)


def supported_part(n=200, t_m=30e-6):
    """A square slab on line supports: a 2 mm pillar for the first 60 layers, then a 6 mm slab
    whose underside rests on walls covering a third of the overhang (the rest is powder)."""
    side = np.where(np.arange(n) < 60, 2e-3, 6e-3)
    support = np.where(np.arange(n) < 60, (6e-3**2 - 2e-3**2) / 3.0, 0.0)
    return st.PartStack(side**2, 4 * side, np.full(n, t_m), st.support_joints_m2(support)), support


def test_support_joints_are_the_walls_that_end_under_each_layer():
    """The walls' section in each layer, given by hand: 0 under the pillar, the whole walls'
    section under the slab's first layer, and a wall set that ends in two steps."""
    assert st.support_joints_m2(np.zeros(5)) is None
    s = np.array([0.0, 3.0, 3.0, 2.0, 0.5, 0.5, 0.0, 0.0])
    np.testing.assert_allclose(st.support_joints_m2(s), [0.0, 0.0, 0.0, 1.0, 1.5, 0.0, 0.5, 0.0])
    stk, support = supported_part()
    assert stk.supported and stk.joints_m2.sum() == pytest.approx(support[0])
    assert np.nonzero(stk.joints_m2)[0].tolist() == [60]


def test_the_support_path_is_the_joint_in_series_with_the_walls_summed_by_node():
    """Each node's conductance to the plate through the supports, summed layer by layer by hand
    over the layers the node holds: the joint h per m^2 of wall section in series with the
    walls' k / height; it enters K's diagonal and q (toward the plate) and nothing else."""
    stk, _ = supported_part()
    h = 80.0
    with_path = st.StackParams(**{**PARAMS.to_json_dict(), "support_joint_w_per_m2_k": h})
    base = st.stack_system(stk, PARAMS, MAT, LAYOUT)
    sup = st.stack_system(stk, with_path, MAT, LAYOUT)
    height = np.concatenate([[0.0], np.cumsum(stk.thickness_m)[:-1]])
    per_layer = stk.joints_m2 / (1.0 / h + height / PARAMS.conductivity_w_per_m_k)
    nn = LAYOUT.n_nodes
    for i in (59, 60, 61, 75, 120, 199):
        expected = np.zeros(nn)
        for j in range(i + 1):  # layer j sits at depth i - j
            depth = i - j
            node = int(np.searchsorted(base.node_start, depth, side="right")) - 1
            expected[node] += per_layer[j]
        present = base.capacity[i] != 1.0
        got = np.diag(sup.conductance[i] - base.conductance[i])
        np.testing.assert_allclose(got[present], expected[present], rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(sup.source[i] - base.source[i], got * MAT.plate_temperature_k, rtol=1e-12, atol=1e-12)
        off = (sup.conductance[i] - base.conductance[i]) - np.diag(got)
        assert not off.any()
    assert not np.any(sup.conductance[:60] - base.conductance[:60])  # nothing rests on supports before the slab


def test_the_support_path_cools_a_supported_part_and_nothing_else():
    """h = 0 is the model without supports, bit for bit, but for the walls' section, which is no
    face to the powder (with the skin faces counted); h > 0 cools the slab, more for a larger h."""
    stk, support = supported_part()
    plain = st.PartStack(stk.area_m2, stk.perimeter_m, stk.thickness_m)
    n = len(stk)
    p, te, oth, idt = schedule(n, stk=stk)
    walls_only = st.StackLayout(LAYOUT.depths_m, skin_faces=False)

    def ilt(params, s, layout=LAYOUT):
        system = st.stack_system(s, params, MAT, layout)
        return st.simulate_plate([system], p[:, None], te[:, None], oth[:, None], MAT.recoat_s, np.ones((n, 1), bool),
                                 idt_s=idt).ilt_k[:, 0]

    np.testing.assert_array_equal(ilt(PARAMS, stk, walls_only), ilt(PARAMS, plain, walls_only))
    faces = st.stack_system(stk, PARAMS, MAT, LAYOUT).side_area_m2 - st.stack_system(plain, PARAMS, MAT, LAYOUT).side_area_m2
    np.testing.assert_allclose(faces, -stk.joints_m2, rtol=1e-12, atol=1e-18)
    assert faces[60] == pytest.approx(-support[0])
    prev = ilt(PARAMS, stk)
    for h in (30.0, 100.0, 300.0):
        now = ilt(st.StackParams(**{**PARAMS.to_json_dict(), "support_joint_w_per_m2_k": h}), stk)
        np.testing.assert_array_equal(now[:61], prev[:61])  # the joint's layer is fused at layer 61
        assert np.all(now[62:] < prev[62:])
        prev = now


def test_fit_recovers_the_support_joint_from_a_supported_log():
    """A log of a supported part made by the model (joint 80 W/(m^2 K)) gives the joint back with
    the other four parameters, from the fit's own start (StackModel.for_logs: 300)."""
    n = 200
    stk, support = supported_part(n)
    truth = st.StackParams(**{**PARAMS.to_json_dict(), "support_joint_w_per_m2_k": 80.0})
    rng = np.random.default_rng(5)
    power, idt = np.full(n, 150.0), np.where(rng.random(n) < 0.5, 5.0, 20.0)
    table = _Table(stk, schedule(n, stk=stk)[1])
    table.support_area_mm2 = support * 1e6
    log = synthetic_log(stk, truth, power, idt)
    runs = sf.part_runs(log, table, MAT)
    assert runs[0].stack.supported
    start = st.StackModel.for_logs(Config(), [r.stack for r in runs])
    assert start.support_calibrated and start.params.support_joint_w_per_m2_k == st.SUPPORT_JOINT_START_W_PER_M2_K
    start = st.StackModel(st.StackParams(**{**start.params.to_json_dict(), "conductivity_w_per_m_k": 22.0}), LAYOUT,
                          start.fitted)
    fit = sf.fit_stack(runs, MAT, start)
    assert fit.converged
    assert fit.model.params.support_joint_w_per_m2_k == pytest.approx(80.0, rel=1e-3)
    assert not st.StackModel.for_logs(Config(), [st.PartStack(stk.area_m2, stk.perimeter_m, stk.thickness_m)]).support_calibrated


def test_a_model_file_without_the_support_joint_loads_as_no_support_path():
    """model.json files written before the support path existed load unchanged (joint 0, not fitted)."""
    d = st.StackModel(PARAMS, LAYOUT).to_json_dict()
    del d["params"]["support_joint_w_per_m2_k"]
    m = st.StackModel.from_json_dict(d)
    assert m.params.support_joint_w_per_m2_k == 0.0 and not m.support_calibrated
    d["params"]["support_joint_w_per_m2_k"] = -1.0
    with pytest.raises(PlannerError, match="support_joint_w_per_m2_k"):
        st.StackModel.from_json_dict(d)


def test_a_fit_to_logs_without_supports_keeps_the_support_joint_it_started_from():
    """A model whose joint was calibrated (the shipped one), refitted on a log of an unsupported
    part (the online model, `planner fit` from such a start): the joint is not fitted, keeps its
    value, and has no standard error."""
    n = 150
    stk = part(n, side0_mm=2.0, slope=0.05)
    log = synthetic_log(stk, PARAMS, np.full(n, 150.0), np.full(n, 10.0))
    runs = sf.part_runs(log, _Table(stk, schedule(n, stk=stk)[1]), MAT)
    start = st.StackModel(st.StackParams(**{**PARAMS.to_json_dict(), "support_joint_w_per_m2_k": 70.0}), LAYOUT,
                          st.FITTED + st.SUPPORT_FITTED)
    fit = sf.fit_stack(runs, MAT, start)
    assert fit.model.params.support_joint_w_per_m2_k == 70.0 and fit.model.support_calibrated
    assert "support_joint_w_per_m2_k" not in fit.se
    assert fit.to_json_dict()["se"]["support_joint_w_per_m2_k"] is None


def test_skin_faces_are_the_overhang_over_powder_and_the_top_left_uncovered():
    """A stepped column built by hand: 1 mm^2, then 4 mm^2 (its first layer overhangs 3 mm^2 of
    powder), then 2 mm^2 (the 4 mm^2 layer's top is left uncovered by 2 mm^2); with 1.5 mm^2 of
    the overhang on support walls only 1.5 mm^2 of it faces powder. The side face the model
    uses is the wall plus these; a model file that does not say skin_faces keeps the wall only."""
    mm2 = 1e-6
    a = np.array([1.0, 1.0, 4.0, 4.0, 2.0, 2.0]) * mm2
    t = np.full(6, 30e-6)
    stk = st.PartStack(a, np.full(6, 4e-3), t)
    np.testing.assert_allclose(st.skin_faces_m2(stk) / mm2, [0, 0, 3, 2, 0, 0], atol=1e-12)
    on_walls = st.PartStack(a, np.full(6, 4e-3), t, np.array([0, 0, 1.5, 0, 0, 0]) * mm2)
    np.testing.assert_allclose(st.skin_faces_m2(on_walls) / mm2, [0, 0, 1.5, 2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(st.stack_system(stk, PARAMS, MAT, LAYOUT).side_area_m2,
                               4e-3 * t + st.skin_faces_m2(stk), rtol=1e-15)
    d = st.StackModel(PARAMS, LAYOUT).to_json_dict()
    assert d["layout"]["skin_faces"] is True and st.StackModel.from_json_dict(d).layout.skin_faces
    del d["layout"]["skin_faces"]
    assert st.StackModel.from_json_dict(d).layout == st.StackLayout(LAYOUT.depths_m, skin_faces=False)
