"""A camera that stops reading (issue 18, row 4): after controller.camera_loss_layers layers in a
row without a reading the run stops in one line (resumable) or builds on the plan
(`--on-camera-loss plan`); the summary says how many layers ran blind; a constant or implausible
frame is a fault, not a temperature."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import Config
from planner.errors import PlannerError
from planner.runtime import camera as cam
from planner.runtime.journal import Journal
from planner.runtime.stage import RunOptions, resume_run, start_run
from planner.workspace import Workspace

runner = CliRunner()
T_REF = {"": 893.15}  # 620 C


@pytest.fixture(scope="module")
def ws(sliced_pyramid):
    w = sliced_pyramid("blind")
    return Workspace(w)


def snapshots_before(ws, layer: int, **opts) -> int:
    """Snapshots the virtual machine takes before plate layer ``layer`` (the fault injector's index
    of that layer's first one), from a run cut there."""
    rid = f"ref-{layer}-{opts.get('mode', 'closed-loop')}"
    if not (ws.root / "runs" / rid).exists():
        start_run(ws, Config(), "defaults", RunOptions(opts.pop("mode", "closed-loop"), t_ref_k=T_REF, run_id=rid,
                                                       max_layers=layer - 1, **opts))
    with Journal(ws.root / "runs" / rid / "journal.sqlite") as j:
        s = j.snapshots()
    return 1 + len({(int(k), int(q)) for k, q in zip(s["layer"], s["seq"])})  # + the plate's before layer 1


def nan_from(index: int) -> dict:
    return {i: "nan" for i in range(index, index + 3000)}


def test_a_lost_camera_stops_the_closed_loop_in_one_line_and_resume_continues(ws):
    first = snapshots_before(ws, 40, buffer_layers=10)
    with pytest.raises(PlannerError) as err:
        start_run(ws, Config(), "defaults", RunOptions("closed-loop", t_ref_k=T_REF, buffer_layers=10, run_id="lost",
                                                       faults=nan_from(first)))
    msg = err.value.message
    assert "\n" not in msg and err.value.exit_code == 4, msg
    assert msg.startswith("run lost: the camera read no ILT of inverted_pyramid in 5 layers in a row (40..44: "
                          "nonfinite)") and "stopped after layer 44" in msg and "--resume lost" in msg, msg
    with Journal(ws.root / "runs" / "lost" / "journal.sqlite") as j:
        meta = j.meta()
        assert j.last_layer() == 44 and not meta["finished"]
        assert meta["metrics"]["blind_layers"] == 5 and meta["on_camera_loss"] == "stop"
        assert any(e[2] == "error" and "5 layers in a row" in e[3] for e in j.events())
    # Resumed with the camera still lost (the faults are the run's): five more layers, then the same stop.
    with pytest.raises(PlannerError) as err:
        resume_run(ws, Config(), "lost")
    assert "(45..49: nonfinite)" in err.value.message and "stopped after layer 49" in err.value.message


def test_the_default_limit_and_action_are_config_keys(ws, tmp_path):
    from planner.config import config_from_dict

    cfg = config_from_dict({"controller": {"camera_loss_layers": 2}}, source="t")
    assert Config().controller.camera_loss_layers == 5 and Config().controller.on_camera_loss == "stop"
    first = snapshots_before(ws, 40, buffer_layers=10)
    with pytest.raises(PlannerError) as err:
        start_run(ws, cfg, "t", RunOptions("closed-loop", t_ref_k=T_REF, buffer_layers=10, run_id="lost2",
                                           faults=nan_from(first)))
    assert "in 2 layers in a row (40..41" in err.value.message
    with pytest.raises(PlannerError, match="on_camera_loss = 'pause': expected one of stop, plan"):
        config_from_dict({"controller": {"on_camera_loss": "pause"}}, source="t")


def test_on_camera_loss_plan_builds_the_plan_blind_and_the_summary_counts_the_layers(ws):
    res = runner.invoke(app, ["optimize", "--t-ref", "620C", "--buffer-layers", "10", "--work", str(ws.root)])
    assert res.exit_code == 0, res.output
    try:
        first = snapshots_before(ws, 300, buffer_layers=10)
        res = runner.invoke(app, ["run", "--closed-loop", "--t-ref", "620C", "--buffer-layers", "10", "--id", "onplan",
                                  "--on-camera-loss", "plan", "--work", str(ws.root)], catch_exceptions=False)
        assert res.exit_code == 0, res.output  # without faults: nothing blind, nothing said
        assert "ran blind" not in res.output
        s = start_run(ws, Config(), "defaults", RunOptions("closed-loop", t_ref_k=T_REF, buffer_layers=10,
                                                           run_id="onplan-nan", on_camera_loss="plan",
                                                           faults=nan_from(first)))
        assert s["finished"] and s["last_layer"] == 333
        assert s["blind_layers"] == 34 and s["camera_lost_layers"] == 29  # 300..333; the plan's from the 6th
        from planner.artefacts.plan import Plan

        plan = Plan.from_csv(ws.path("plan.csv")).of_part("inverted_pyramid")
        with Journal(ws.root / "runs" / "onplan-nan" / "journal.sqlite") as j:
            pl = j.part_layers("inverted_pyramid")
            layers = j.layers()
        blind = pl["mode"] == "blind"
        assert np.flatnonzero(blind)[0] + 1 == 305
        np.testing.assert_allclose(pl["power_w"][blind], plan.power_w[304:], atol=1e-9)
        # the plan's dwell, then the camera's three retries of a cycle each (how it sees the camera come back)
        np.testing.assert_allclose(layers["idt_s"][blind][:-1], plan.idt_s[304:-1] + 3 * 0.8, atol=1e-6)
    finally:
        ws.path("plan.csv").unlink()
        ws.path("plan.json").unlink(missing_ok=True)


def test_on_camera_loss_plan_without_a_plan_is_refused(ws):
    res = runner.invoke(app, ["run", "--closed-loop", "--on-camera-loss", "plan", "--work", str(ws.root)])
    assert res.exit_code == 2 and "--on-camera-loss plan: there is no plan.csv" in res.output
    res = runner.invoke(app, ["run", "--closed-loop", "--on-camera-loss", "later", "--work", str(ws.root)])
    assert res.exit_code == 2 and "--on-camera-loss later: expected 'stop' or 'plan'" in res.output


def test_the_cli_prints_the_blind_layers_of_an_open_loop_run(ws):
    first = snapshots_before(ws, 331, mode="uncontrolled")
    res = runner.invoke(app, ["run", "--uncontrolled", "--id", "unc-blind", "--work", str(ws.root), "--json"])
    assert res.exit_code == 0
    assert json.loads(res.stdout)["blind_layers"] == 0
    s = start_run(ws, Config(), "defaults", RunOptions("uncontrolled", run_id="unc-nan", faults=nan_from(first),
                                                       on_camera_loss="plan"))
    assert s["finished"] and s["blind_layers"] == 3 and s["camera_lost_layers"] == 0


def frame(value=500.0):
    return np.full((384, 512), value, np.float32)


def test_a_constant_frame_and_an_implausible_reading_are_faults():
    params = cam.CameraParams()
    hom = cam.camera_homography(params)
    sq = [np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])]
    roi = cam.roi_from_section("p", sq, hom, params)
    calib = cam.calibration(params, "powder")
    got = cam.read_ilt(frame(), [roi], calib, params=params)["p"]
    assert got.fault == cam.CONSTANT and "every pixel of the frame is 500 K" in got.reason
    rng = np.random.default_rng(0)
    noisy = frame(500.0) + rng.normal(0, 0.75, (384, 512)).astype(np.float32)
    assert cam.read_ilt(noisy, [roi], calib, params=params)["p"].ok
    # 280 K radiant is 276 K calibrated over powder: a frame a few kelvin above the range floor
    cold = frame(276.0) + rng.normal(0, 0.75, (384, 512)).astype(np.float32)
    got = cam.read_ilt(cold, [roi], calib, params=params)["p"]
    assert got.fault == cam.IMPLAUSIBLE and "below camera.plausible_min_k = 273.15 K" in got.reason
