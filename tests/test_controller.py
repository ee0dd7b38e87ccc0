"""The switched controller (Algorithm 1) and its heating law, then closed loop end to end."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.buildlog import BuildLog
from planner.cli import app
from planner.runtime.controller import (COOLING, HEATING, ControllerParams, HeatingModel, SwitchedController,
                                        load_heating_model)
from planner.runtime.identify import identify

runner = CliRunner()
MODEL = HeatingModel(np.array([[0.6]]), np.array([0.5]), np.array([1.0]))


def controller(**kw):
    params = ControllerParams(buffer_layers=2, window_layers=1, r=0.0, step=1.0, **kw)
    return SwitchedController(["p"], {"p": 900.0}, {"p": np.full(50, 150.0)}, None, MODEL, params, 140.0, 200.0)


def test_law_with_no_power_weight_inverts_the_one_layer_gain():
    c = controller()
    c.decide(1, {"p": 850.0})
    c.observe(1, c.decide(2, {"p": 850.0}), 1)
    d = c.decide(3, {"p": 880.0})  # 20 K cold: +20 K / 0.5 K/W = +40 W on top of u_prev = 0
    assert d.mode["p"] == HEATING
    assert d.power_w["p"] == pytest.approx(190.0)
    assert not d.wait_for_t_ref


def test_projection_onto_the_window():
    c = controller()
    c.observe(2, c.decide(2, {"p": 700.0}), 1)
    assert c.decide(3, {"p": 700.0}).power_w["p"] == 200.0  # 200 K cold: clipped at P_high


def test_preconditioned_step_with_power_weight():
    c = SwitchedController(["p"], {"p": 900.0}, {"p": np.full(50, 150.0)}, None, MODEL,
                           ControllerParams(buffer_layers=0, window_layers=1, q=1.0, r=0.25, step=0.5), 140, 200)
    d = c.decide(1, {"p": 890.0})
    # u = 0 - 0.5 * (0.5 * 1 * (890 - 900) + 0.25 * 0) / (0.25 + 0.25) = 5 W
    assert d.power_w["p"] == pytest.approx(155.0)


def test_switch_to_cooling_and_back():
    c = controller()
    c.observe(2, c.decide(2, {"p": 950.0}), 1)
    d = c.decide(3, {"p": 950.0})  # hot: the law drives the power to P_low, still heating mode
    assert d.mode["p"] == HEATING and d.power_w["p"] == 140.0
    c.observe(3, d, 1)
    d = c.decide(4, {"p": 940.0})  # previous power at P_low -> COOLING, wait for T_ref
    assert d.mode["p"] == COOLING and d.power_w["p"] == 140.0 and d.wait_for_t_ref
    c.observe(4, d, 7)  # needed 7 snapshots
    d = c.decide(5, {"p": 900.0})
    assert d.mode["p"] == COOLING  # N_{l-1} = 7 > 1: stay
    c.observe(5, d, 1)  # no wait needed
    d = c.decide(6, {"p": 880.0})
    assert d.mode["p"] == HEATING and d.power_w["p"] > 140.0 and not d.wait_for_t_ref


def test_heating_only_never_cools():
    c = controller(heating_only=True)
    for k in range(1, 10):
        d = c.decide(k, {"p": 990.0})
        c.observe(k, d, 1)
        assert d.mode["p"] != COOLING and not d.wait_for_t_ref


def test_state_round_trip():
    c = controller()
    for k in range(1, 6):
        c.observe(k, c.decide(k, {"p": 900.0 + 10 * k}), 2)
    d = controller()
    d.restore(json.loads(json.dumps(c.state())))
    assert d.decide(6, {"p": 930.0}).power_w == c.decide(6, {"p": 930.0}).power_w


def test_identify_recovers_an_arx_model():
    rng = np.random.default_rng(0)
    n = 300
    u = np.where(rng.random(n) < 0.5, 140.0, 200.0)
    drift = np.linspace(0, 80, n)  # slow geometry drive
    y = np.empty(n)
    y[0] = 800
    for k in range(n - 1):
        y[k + 1] = 0.7 * y[k] + 0.45 * u[k] + 0.3 * drift[k] + 150
    y += rng.normal(0, 0.5, n)  # camera noise
    log = BuildLog.from_arrays("p", np.arange(1, n + 1), u, 0.0, y)
    res = identify(log)
    # Camera noise on y makes the residual coloured, so BIC may prefer order 2; the one-layer
    # gain the law uses is b1 in either order.
    assert res["selected_order"] in (1, 2)
    assert res["cb_k_per_w"] == pytest.approx(0.45, rel=0.05)
    assert res["fits"][0]["a_coef"][0] == pytest.approx(0.7, rel=0.05)


def test_shipped_heating_model_loads():
    m = load_heating_model(None)
    assert m.cb_k_per_w > 0


def test_closed_loop_pyramid_end_to_end(tmp_path, examples_dir):
    w = tmp_path / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    res = runner.invoke(app, ["run", "--closed-loop", "--t-ref", "620C", "--work", str(w), "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    p = s["parts"]["inverted_pyramid"]
    assert p["heating_layers"] > 0 and p["cooling_layers"] > 0
    assert p["rise_time_layers"] is not None and p["layers_within_1pct"] > 100
    # power stays in the window, dwell only in cooling mode
    from planner.runtime.journal import Journal

    with Journal(w / "runs" / s["run"] / "journal.sqlite") as j:
        pl, layers = j.part_layers("inverted_pyramid"), j.layers()
    assert np.all((pl["power_w"] >= 140 - 1e-9) & (pl["power_w"] <= 200 + 1e-9))
    assert np.all(layers["idt_s"][layers["mode"] != "cooling"] == 0.0)


def test_shipped_heating_model_is_reproducible():
    from planner.tools.make_heating_model import main

    assert main(["--check"]) == 0


def test_closed_loop_plate_of_two_parts(tmp_path, examples_dir):
    w = tmp_path / "w"
    pyr = str(examples_dir / "inverted_pyramid.stl")
    res = runner.invoke(app, ["slice", pyr, pyr, "--offset", "-20,0", "--offset", "20,0", "--id", "a", "--id", "b",
                              "--work", str(w)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["run", "--closed-loop", "--t-ref", "a=620C", "--t-ref", "b=600C", "--work", str(w),
                              "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    from planner.runtime.journal import Journal

    with Journal(w / "runs" / s["run"] / "journal.sqlite") as j:
        a, b = j.part_layers("a"), j.part_layers("b")
        assert j.meta()["t_ref_k"] == {"a": pytest.approx(893.15), "b": pytest.approx(873.15)}
    # each part has its own power; the colder target gets less of it on average after the buffer
    assert not np.allclose(a["power_w"], b["power_w"])
    assert np.mean(b["power_w"][100:]) <= np.mean(a["power_w"][100:])
    assert s["parts"]["a"]["layers_within_1pct"] > 50 and s["parts"]["b"]["layers_within_1pct"] > 50
