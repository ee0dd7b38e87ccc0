"""planner run --closed-loop --mpc --mpc-model lumped (the conductance model's window) on the
virtual machine: end to end, fallback, resume. The stack model's window: tests/test_stack_mpc.py.

The virtual machine is being recalibrated, so nothing here depends on its exact ILTs: the MPC
is compared with the switched controller on the same part, seed and machine.
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from journal_probe import committed_layers
from planner.cli import app
from planner.config import Config
from planner.runtime.journal import Journal
from planner.runtime.options import MpcOptions
from planner.runtime.stage import RunOptions, resume_run, start_run
from planner.thermal.modelfile import DEFAULT_MODEL, read_model
from planner.workspace import Workspace

SHIPPED_PARAMS = list(read_model(DEFAULT_MODEL).model.params)  # the default model's parameter names

runner = CliRunner()
T_REF = "620C"


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def pyramid(switched_pyramid):
    return switched_pyramid("mpc")  # T_REF, seed 3: the run "switched"


def _journal(w, rid):
    return Journal(w / "runs" / rid / "journal.sqlite")


def test_mpc_end_to_end_tracks_like_the_switched_controller(pyramid):
    import json

    # --mpc-max-offset inf: the window heats every layer, however far off the model is (this
    # small pyramid's offset grows past the default 50 K)
    res = run("run", "--closed-loop", "--mpc", "--mpc-model", "lumped", "--mpc-horizon", "120", "--t-ref", T_REF, "--work", pyramid,
              "--id", "mpc", "--seed", "3", "--json", "--mpc-max-offset", "inf")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    ref = _journal(pyramid, "switched")
    ref_m = ref.meta()["metrics"]
    with _journal(pyramid, "mpc") as j:
        assert j.meta()["mpc"]["mpc"] is True and j.meta()["mpc"]["mpc_horizon"] == 120
        pl, records = j.part_layers(), j.policy_layers()
    heating = np.nonzero(pl["mode"] == "heating")[0]
    assert len(heating) > 10
    # every heating layer was solved, and its record says how
    for k in pl["layer"][heating].astype(int):
        m = records[k]["mpc"]
        assert m["status"].startswith("Solve_Succeeded") and not m["fallback"] and m["solve_ms"] > 0
        assert m["total_ms"] >= m["solve_ms"]
    assert not pl["fallback"][heating].any()
    # after the first (cold, IPOPT) solve of a run of heating layers, Newton from the last
    # layer's solution does the work
    solvers = [records[k]["mpc"]["solver"] for k in pl["layer"][heating].astype(int)]
    assert solvers.count("newton") >= 0.7 * len(solvers), solvers
    # the MPC's powers are its own, not the law's, yet it tracks about as well
    assert not np.allclose(pl["power_w"], ref.part_layers()["power_w"])
    assert s["layers_within_1pct"] >= 0.95 * ref_m["layers_within_1pct"]
    assert s["rise_time_layers"] <= ref_m["rise_time_layers"] + 5
    ref.close()
    assert not any("law" in r for r in records.values())
    assert s["mpc_law_layers"] == {str(pl["part"][0]): 0}


def test_the_feedback_law_heats_while_the_offset_is_large(pyramid):
    """Default --mpc-max-offset 50: the layers whose offset is larger are heated by the law, and
    their records say so; the others by the window. On this small pyramid the offset is above
    50 K from the first heating layer on (the buffer's layers set it), so the build is the
    switched controller's."""
    res = run("run", "--closed-loop", "--mpc", "--mpc-model", "lumped", "--mpc-horizon", "120", "--t-ref", T_REF, "--work", pyramid,
              "--id", "mpc-gate", "--seed", "3")
    assert res.exit_code == 0, res.output
    with _journal(pyramid, "mpc-gate") as j:
        assert j.meta()["mpc"]["mpc_max_offset_k"] == 50.0
        pl, records = j.part_layers(), j.policy_layers()
    part = str(pl["part"][0])
    heating = pl["layer"][pl["mode"] == "heating"].astype(int)
    law = [k for k in heating if part in records[k].get("law", ())]
    assert law == list(heating)
    assert f"the feedback law heated {len(law)} of the {len(heating)} heating layers of part {part}" in res.output
    assert all(abs(records[k]["bias_k"][part]) > 50.0 for k in law)
    assert all(not records[k]["mpc"]["fallback"] for k in law)  # the solves ran, and were fine
    with _journal(pyramid, "switched") as ref:
        np.testing.assert_allclose(pl["power_w"], ref.part_layers()["power_w"], rtol=0, atol=1e-9)


def test_a_late_solve_falls_back_to_the_feedback_law_and_is_journaled(pyramid):
    # A budget no solve can meet: every heating layer is late and takes the switched law, so the
    # build must be the switched controller's, layer for layer.
    res = run("run", "--closed-loop", "--mpc", "--mpc-model", "lumped", "--mpc-budget", "1e-6", "--t-ref", T_REF, "--work", pyramid,
              "--id", "late", "--seed", "3", "--json")
    assert res.exit_code == 0, res.output
    with _journal(pyramid, "late") as j, _journal(pyramid, "switched") as ref:
        pl, layers, records = j.part_layers(), j.layers(), j.policy_layers()
        np.testing.assert_array_equal(pl["power_w"], ref.part_layers()["power_w"])
        np.testing.assert_array_equal(pl["ilt_k"], ref.part_layers()["ilt_k"])
    heating = pl["mode"] == "heating"
    assert heating.sum() > 10
    assert (pl["fallback"][heating] == 1).all()
    for k in pl["layer"][heating].astype(int):
        assert records[k]["mpc"]["fallback"] and records[k]["mpc"]["status"].startswith("late")
        assert "MPC fell back to the feedback law (late" in layers["warnings"][k - 1]


def test_a_failing_solver_falls_back(pyramid, monkeypatch):
    from planner.ocp.problem import PlateProblem

    def broken(self, *a, **k):
        raise RuntimeError("injected solver failure")

    monkeypatch.setattr(PlateProblem, "solve", broken)
    s = start_run(Workspace(pyramid), Config(), "defaults",
                  RunOptions("closed-loop", seed=3, t_ref_k={"": 893.15}, run_id="broken", mpc=True,
                             mpc_options=MpcOptions(model="lumped")))
    assert s["finished"]
    with _journal(pyramid, "broken") as j:
        pl, records = j.part_layers(), j.policy_layers()
    heating = pl["mode"] == "heating"
    assert (pl["fallback"][heating] == 1).all()
    assert all(records[int(k)]["mpc"]["status"] == "exception: injected solver failure"
               for k in pl["layer"][heating])


def test_stop_and_resume_with_the_online_model_equals_uninterrupted(pyramid):
    ws, cfg = Workspace(pyramid), Config()
    # no solve late on a loaded machine: the two builds must decide alike
    mpc = MpcOptions(model="lumped", horizon=60, online_model=True, replan_dwell=True, budget_s=600.0)
    opts = dict(seed=5, t_ref_k={"": 893.15}, mpc=True, mpc_options=mpc)
    start_run(ws, cfg, "defaults", RunOptions("closed-loop", run_id="on-full", **opts))
    part = start_run(ws, cfg, "defaults", RunOptions("closed-loop", run_id="on-cut", max_layers=140, **opts))
    assert part["last_layer"] == 140 and not part["finished"]
    assert resume_run(ws, cfg, "on-cut")["finished"]
    with _journal(pyramid, "on-full") as a, _journal(pyramid, "on-cut") as b:
        da, db = a.dump(), b.dump()
        for key in ("layers", "part_layers", "snapshots"):
            assert da[key] == db[key]
        ra, rb = a.policy_layers(), b.policy_layers()
    assert ra.keys() == rb.keys() and len(ra) == 333

    def deterministic(r):  # everything but the wall-clock times
        return {k: ({f: v for f, v in r["mpc"].items() if not f.endswith("_ms")} if k == "mpc" else v)
                for k, v in r.items()}

    assert [deterministic(r) for r in ra.values()] == [deterministic(r) for r in rb.values()]
    # the online model moved away from its start and is journaled every layer
    first, last = ra[1]["model"], ra[333]["model"]
    assert set(first) == set(SHIPPED_PARAMS) and first != last
    # every wait's readings reached it as a cooling curve: one residual per reading after the
    # first, counted here from the journal's snapshots (the last layer's curve is never used)
    with _journal(pyramid, "on-full") as a:
        snaps = a.snapshots()
        est = a.last_state()[2]["policy"]["estimator"]
    good = np.array([v is not None and not np.isnan(v) for v in snaps["ilt_k"]]) & (snaps["fault"] == "")
    layers, counts = np.unique(snaps["layer"][good & (snaps["layer"] < 333)], return_counts=True)
    expected = int(np.sum(counts[counts >= 2] - 1))
    assert expected > 50 and est["curve_updates"] == expected


def test_sigkill_then_resume_gives_the_uninterrupted_journal(pyramid):
    args = ["run", "--closed-loop", "--mpc", "--mpc-model", "lumped", "--online-model", "--mpc-horizon", "60", "--t-ref", T_REF,
            "--work", str(pyramid), "--seed", "9", "--mpc-budget", "600"]
    assert run(*args, "--id", "k-ref", "--json").exit_code == 0
    journal = pyramid / "runs" / "k-cut" / "journal.sqlite"
    proc = subprocess.Popen([sys.executable, "-m", "planner.cli", *args, "--id", "k-cut", "--json"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while proc.poll() is None and committed_layers(journal) < 150:  # inside the heating/cooling part
        time.sleep(0.002)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    res = subprocess.run([sys.executable, "-m", "planner.cli", "run", "--resume", "k-cut", "--work", str(pyramid),
                          "--json"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    ref, cut = _journal(pyramid, "k-ref").dump(), Journal(journal).dump()
    assert len(cut["layers"]) == 333
    for key in ("layers", "part_layers", "snapshots"):
        assert cut[key] == ref[key]


@pytest.mark.parametrize("args, message", [
    (["--static-idt", "2", "--mpc"], "need --closed-loop"),
    (["--closed-loop", "--online-model"], "give --mpc with them"),
    (["--closed-loop", "--mpc", "--mpc-horizon", "1"], "--mpc-horizon 1"),
    (["--closed-loop", "--mpc", "--mpc-budget", "0"], "--mpc-budget 0"),
    (["--closed-loop", "--mpc", "--mpc-max-offset", "0"], "--mpc-max-offset 0.0"),
    (["--closed-loop", "--mpc", "--mpc-max-offset", "nan"], "--mpc-max-offset nan"),
    (["--closed-loop", "--mpc", "--mpc-model-gain"], "give --online-model with it"),
    (["--closed-loop", "--mpc", "--mpc-model", "grey"], "--mpc-model 'grey'"),
])
def test_bad_mpc_options_are_one_line_errors(pyramid, args, message):
    res = run("run", *args, "--work", pyramid)
    assert res.exit_code != 0
    assert message in res.output and res.output.strip().startswith("planner:")
    assert len(res.output.strip().splitlines()) == 1


def test_report_draws_the_model_drift_of_an_online_run(pyramid):
    import json

    res = run("report", "on-full", "switched", "--work", pyramid, "--json")
    assert res.exit_code == 0, res.output
    figs = {f["name"]: f for f in json.loads(res.stdout)["figures"]}
    assert "model_on-full" in figs and not any(n.startswith("model_switched") for n in figs)
    assert figs["model_on-full"]["panels"] == [f"model:{k}" for k in SHIPPED_PARAMS] + ["bias", "solve"]


def test_the_window_is_the_plate_sliced(pyramid):
    """The MPC slices its window's layer coefficients from the plate's (computed once per
    model): they must be the window's own, bias included, also past the last layer."""
    from planner.artefacts.layers import LayerTable
    from planner.runtime import stage as st

    ws, cfg = Workspace(pyramid), Config()
    table = LayerTable.from_csv(ws.path("layers.csv"))
    ctx = st._context(table, cfg, {p: 893.15 for p in table.parts}, st._loops(ws, cfg))
    ctl = st._policy(RunOptions("closed-loop", mpc=True, mpc_options=MpcOptions(model="lumped", horizon=50)), cfg, ws, table, ctx)
    ctl.law.bias = {p: -23.0 for p in ctl.parts}
    for layer in (101, 300, 333):
        data, coef = ctl.law._window(layer, np.array([900.0]))
        own = data.coefficients(ctl.law.mat)
        for f in ("slope", "offset_k", "gain_k_per_w", "t_inf_k", "tau_s"):
            np.testing.assert_allclose(getattr(coef, f), getattr(own, f), rtol=1e-12)
        assert data.active[0].sum() == min(50, 333 - layer + 1)


def test_replan_dwell_puts_the_windows_dwells_into_the_plan(pyramid):
    from planner.artefacts.layers import LayerTable
    from planner.runtime import stage as st

    ws, cfg = Workspace(pyramid), Config()
    table = LayerTable.from_csv(ws.path("layers.csv"))
    ctx = st._context(table, cfg, {p: 893.15 for p in table.parts}, st._loops(ws, cfg))
    ctl = st._policy(RunOptions("closed-loop", mpc=True, mpc_options=MpcOptions(model="lumped", horizon=40, replan_dwell=True)), cfg, ws, table, ctx)
    part = ctl.parts[0]
    assert not ctl.plan_idt.any()  # no plan.csv: nothing expected yet
    ctl.part_states[part].history = [893.15 + 40.0]  # hot: the window plans dwell after its first layer
    ctl.law._solve(200, ctl.part_states)
    assert not ctl.law._fell_back
    planned = ctl.plan_idt[199:239]
    assert planned[0] == 0.0 and planned.max() > 0.0  # heating mode holds no dwell; later layers may
    d = ctl.decide(201, {part: 893.15})
    assert d.expected_idt_s == pytest.approx(ctl.plan_idt[200])


def _online_controller(pyramid, horizon=50, model_gain=False):
    from planner.artefacts.layers import LayerTable
    from planner.runtime import stage as st

    ws, cfg = Workspace(pyramid), Config()
    table = LayerTable.from_csv(ws.path("layers.csv"))
    ctx = st._context(table, cfg, {p: 893.15 for p in table.parts}, st._loops(ws, cfg))
    return st._policy(RunOptions("closed-loop", mpc=True, mpc_options=MpcOptions(
        model="lumped", online_model=True, horizon=horizon, model_gain=model_gain)), cfg, ws, table, ctx)


def test_the_online_models_window_has_the_heating_models_steady_state_gain(pyramid):
    """With --online-model the window's response to a held power change settles where the
    identified heating model's does (its step response, simulated here), while at the
    feed-forward power the map is the planning model's; the bias and the estimator get the
    power at which the planning model's own map gives the corrected response."""
    from planner.thermal.affine import LayerCoefficients, next_ilt

    ctl = _online_controller(pyramid)
    hm = ctl.model
    xi, y = np.zeros(len(hm.b)), 0.0
    for _ in range(3000):  # unit step of the LTI model xi+ = A xi + B u, y = C xi
        xi = hm.a @ xi + hm.b
        y = float(hm.c @ xi)
    assert ctl.law.mpc.dc_gain_k_per_w == pytest.approx(y, rel=1e-9)
    assert 0.5 < y / hm.cb_k_per_w  # a settled gain above the one-step gain: the heat stays
    ctl.law.bias = {p: 0.0 for p in ctl.parts}
    part = ctl.parts[0]
    for layer in (101, 200, 300):
        data, coef = ctl.law._window(layer, np.array([900.0]))
        own = data.coefficients(ctl.law.constants())
        act = data.active[0]
        i = 0  # the window's first layer, at no dwell
        ff = float(ctl.feedforward[part][layer - 1])
        cell = LayerCoefficients(*(np.asarray(getattr(c, f))[0, i] for c in (coef,) for f in
                                   ("slope", "offset_k", "gain_k_per_w", "t_inf_k", "tau_s")))
        base = LayerCoefficients(*(np.asarray(getattr(own, f))[0, i] for f in
                                   ("slope", "offset_k", "gain_k_per_w", "t_inf_k", "tau_s")))
        # the same level at the feed-forward
        assert next_ilt(cell, 900.0, ff, 0.0) == pytest.approx(next_ilt(base, 900.0, ff, 0.0), abs=1e-9)
        # a held step of 10 W over many layers of this geometry settles 10 * dc higher
        t_lo = t_hi = 900.0
        for _ in range(2000):
            t_lo, t_hi = next_ilt(cell, t_lo, ff, 0.0), next_ilt(cell, t_hi, ff + 10.0, 0.0)
        assert (t_hi - t_lo) / 10.0 == pytest.approx(y, rel=1e-6)
        # the estimator's and bias's power: the planning model's map at it is the corrected one
        j = layer - 1
        p_model = ctl.law._model_power(0, j, 180.0, ff)
        assert next_ilt(base, 900.0, p_model, 3.0) == pytest.approx(next_ilt(cell, 900.0, 180.0, 3.0), abs=1e-6)
        # cells without a layer keep the plate's coefficients
        np.testing.assert_array_equal(np.asarray(coef.gain_k_per_w)[0, ~act], np.asarray(own.gain_k_per_w)[0, ~act])


@pytest.mark.parametrize("dwells_next, ilt_k, cooling", [
    (True, 898.0, True),     # the plan dwells and the part is hot: Algorithm 1's switch
    (False, 898.0, False),   # no dwell planned: heating goes on just above P_low
    (True, 896.0, False),    # 2.85 K above T_ref: inside the 4 K margin, nothing needs cooling now
    (True, 892.0, False),    # below T_ref
])
def test_keep_heating_gives_p_low_only_when_the_plan_cools_a_hot_part(pyramid, dwells_next, ilt_k, cooling):
    """MpcParams.keep_heating (on): a window whose first power is P_low switches Algorithm 1 to
    cooling (P_low exactly) only if its plan dwells next and the measured ILT is more than
    keep_heating_margin_k (4 K) above T_ref (893.15 K); otherwise the heating mode continues
    2 mW above P_low."""
    ctl = _online_controller(pyramid)
    assert ctl.law.mpc.keep_heating and ctl.law.mpc.keep_heating_margin_k == 4.0
    part = ctl.parts[0]
    ctl.part_states[part].history = [ilt_k]
    ctl.law.bias = {part: 0.0}
    ctl.law._solved_layer, ctl.law._fell_back = 150, False
    ctl.law._power, ctl.law._stays_low = {part: ctl.power_min_w + 1e-4}, {part: dwells_next}
    p = ctl.heating_power(part, 150)
    assert (p == ctl.power_min_w) is cooling and ctl.power_min_w <= p <= ctl.power_min_w + 2.001e-3


@pytest.mark.parametrize("window_w, last_w, applied_w", [
    (160.0, 150.0, 157.0),    # inside the window: 0.7 of the step
    (150.0, 170.0, 156.0),
    (200.0, 170.0, 200.0),    # P_high as it is
    (141.0, 170.0, 149.7),
])
def test_the_applied_power_takes_a_fraction_of_the_windows_step(pyramid, window_w, last_w, applied_w):
    """MpcParams.power_filter_gain (0.7): last + 0.7 (window - last), except at the bounds."""
    ctl = _online_controller(pyramid)
    assert ctl.law.mpc.power_filter_gain == 0.7
    part = ctl.parts[0]
    ctl.part_states[part].history, ctl.part_states[part].power_w = [893.15], last_w
    ctl.law.bias = {part: 0.0}
    ctl.law._solved_layer, ctl.law._fell_back = 150, False
    ctl.law._power, ctl.law._stays_low = {part: window_w}, {part: False}
    assert ctl.heating_power(part, 150) == pytest.approx(applied_w, abs=1e-9)
    # Algorithm 1's switch is never filtered away: the window's P_low for a hot part that the plan cools
    ctl.part_states[part].history, ctl.law._power, ctl.law._stays_low = [900.0], {part: ctl.power_min_w}, {part: True}
    assert ctl.heating_power(part, 150) == ctl.power_min_w


@pytest.mark.parametrize("last_w, ilt_k, applied_w", [
    (200.0, 890.15, 200.0),   # at P_high, 3 K below T_ref (inside 1 %): P_high is kept
    (200.0, 878.15, 195.8),   # 15 K below (outside 1 % = 8.9 K): the window's step, filtered
    (200.0, 894.15, 195.8),   # above T_ref: the window's step
    (190.0, 890.15, 192.8),   # not at P_high: nothing kept
])
def test_p_high_is_kept_while_the_part_is_just_below_t_ref(pyramid, last_w, ilt_k, applied_w):
    """MpcParams.keep_high_within_rel (1 %): a window that steps off P_high (to 194 W here) is
    not followed while the part is measured below T_ref (893.15 K) but within 1 % of it."""
    ctl = _online_controller(pyramid)
    assert ctl.law.mpc.keep_high_within_rel == 0.01
    part = ctl.parts[0]
    ctl.part_states[part].history, ctl.part_states[part].power_w = [ilt_k], last_w
    ctl.law.bias = {part: 0.0}
    ctl.law._solved_layer, ctl.law._fell_back = 150, False
    ctl.law._power, ctl.law._stays_low = {part: 194.0}, {part: False}
    assert ctl.heating_power(part, 150) == pytest.approx(applied_w, abs=1e-9)


@pytest.mark.parametrize("offset_k", [80.0, -80.0])
def test_a_model_far_off_hands_heating_to_the_feedback_law(pyramid, offset_k):
    """MpcParams.max_offset_k (50 K): with a larger offset the heating mode's power is the
    switched controller's law (the same state gives the same power), recorded as ``law``."""
    ctl = _online_controller(pyramid)
    part = ctl.parts[0]
    ctl.part_states[part].history, ctl.part_states[part].power_w, ctl.part_states[part].u_w = [880.0], 170.0, 20.0
    ctl.law.bias = {part: offset_k}
    ctl.law._solved_layer, ctl.law._fell_back, ctl.law._record = 150, False, {}
    ctl.law._power, ctl.law._stays_low = {part: 141.0}, {part: True}
    p = ctl.heating_power(part, 150)
    ctl.part_states[part].u_w = 20.0
    assert p == ctl.law.fallback.power(part, 150, ctl.part_states)[0]  # the switched controller's feedback law
    assert ctl.law._record["law"] == [part] and part not in ctl.law._fallback_parts
    ctl.law.bias, ctl.law._record, ctl.part_states[part].u_w = {part: 0.5 * offset_k}, {}, 20.0
    assert ctl.heating_power(part, 150) != p and "law" not in ctl.law._record


def test_mpc_model_gain_turns_the_correction_off(pyramid):
    """--mpc-model-gain: the online model plans with the planning model's own gain, as --mpc alone."""
    ctl = _online_controller(pyramid, model_gain=True)
    assert ctl.law.mpc.dc_gain_k_per_w is None
    ctl.law.bias = {p: 0.0 for p in ctl.parts}
    data, coef = ctl.law._window(150, np.array([900.0]))
    np.testing.assert_allclose(coef.gain_k_per_w, data.coefficients(ctl.law.constants()).gain_k_per_w, rtol=1e-12)
    assert ctl.law._model_power(0, 149, 180.0, 150.0) == 180.0


def test_mpc_solver_ipopt_solves_every_layer_with_ipopt(pyramid):
    res = run("run", "--closed-loop", "--mpc", "--mpc-model", "lumped", "--mpc-solver", "ipopt", "--mpc-horizon", "120", "--t-ref", T_REF,
              "--work", pyramid, "--id", "mpc-ipopt", "--seed", "3", "--json")
    assert res.exit_code == 0, res.output
    with _journal(pyramid, "mpc-ipopt") as j:
        assert j.meta()["mpc"]["mpc_solver"] == "ipopt"
        solved = [r["mpc"] for r in j.policy_layers().values() if "mpc" in r]
    assert solved and all(m["solver"] == "ipopt" for m in solved)
    bad = run("run", "--closed-loop", "--mpc", "--mpc-model", "lumped", "--mpc-solver", "sqp", "--work", pyramid)
    assert bad.exit_code != 0 and "--mpc-solver 'sqp'" in bad.output and "Traceback" not in bad.output
