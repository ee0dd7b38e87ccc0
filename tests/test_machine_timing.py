"""The machine's own times against what the planning model counts (planner.runtime.timing)."""

import numpy as np
import pytest

from planner.config import Config
from planner.runtime.journal import Journal
from planner.runtime.stage import RunOptions, resume_run, start_run
from planner.runtime.timing import MIN_LAYERS, machine_timing, table_laser_s, timing_warnings


def _layers(t_laser, recoat, dwell, pause, changed, first_layer=1):
    """Journal columns of layers built back to back: laser, recoat, dwell, then the pause before
    the next layer where its power changes."""
    n = len(t_laser)
    cols = {k: np.zeros(n) for k in ("t_start_s", "t_exposed_s", "t_recoated_s", "t_end_s")}
    t = 0.0
    for i in range(n):
        t += pause if changed[i] else 0.0
        cols["t_start_s"][i] = t
        t += t_laser[i]
        cols["t_exposed_s"][i] = t
        t += recoat[i]
        cols["t_recoated_s"][i] = t
        t += dwell[i]
        cols["t_end_s"][i] = t
    cols["layer"] = np.arange(first_layer, first_layer + n)
    cols["power_changed"] = np.asarray(changed, int)
    return cols


def test_the_medians_are_the_machines_times():
    table = np.array([2.0, 2.0, 4.0, 4.0, 0.05, 3.0, 3.0])  # one layer too short to time
    laser = table * 1.2
    laser[4] = 1.0
    recoat = np.array([8.0, 8.0, 8.1, 7.9, 8.0, 30.0, 8.0])  # one slow recoat: the median holds
    changed = [False, True, False, True, False, True, False]
    cols = _layers(laser, recoat, np.full(7, 5.0), 3.0, changed)
    t = machine_timing(cols, table)
    assert t.layers == 7 and t.recoat_s == 8.0 and t.pause_s == pytest.approx(3.0) and t.pause_layers == 3
    assert t.laser_ratio == pytest.approx(1.2)  # the 0.05 s layer (ratio 20) left out
    lines = timing_warnings(t, recoat_s=10.5, controller_pause_s=2.0)
    assert len(lines) == 3
    assert lines[0].startswith("the machine's recoat took 8.00 s (median of 7 layers) where machine.recoat_s is 10.5 s")
    assert "x1.200 the layer table's laser time" in lines[1]
    assert lines[2].startswith("the machine paused 3.00 s before a layer whose power changed (median of 3 layers)")
    # the config's own times, within the tolerances: nothing to say
    assert timing_warnings(t, recoat_s=8.2, controller_pause_s=3.2) == [lines[1]]


def test_a_resumed_session_times_only_its_own_layers():
    cols = _layers(np.full(12, 2.0), np.r_[np.full(6, 10.5), np.full(6, 8.0)], np.full(12, 1.0), 2.0,
                   [True] * 12)
    t = machine_timing(cols, np.full(12, 2.0), first=7)
    assert t.layers == 6 and t.recoat_s == 8.0 and t.pause_layers == 5  # layer 7's gap spans the sessions
    assert machine_timing(cols, np.full(12, 2.0), first=12 - MIN_LAYERS + 2) is None
    # over the whole run, the gap across the resume (hours of a machine's clock) is not a pause
    cols["t_start_s"][6:] += 3600.0
    cols["t_exposed_s"][6:] += 3600.0
    cols["t_recoated_s"][6:] += 3600.0
    cols["t_end_s"][6:] += 3600.0
    t = machine_timing(cols, np.full(12, 2.0), resumed_after=[6])
    assert t.pause_s == pytest.approx(2.0) and t.pause_layers == 10


def test_the_pause_is_timed_where_the_power_changed_whatever_the_machine_reported():
    """A machine that does not pause (and reports none) is still compared with the config's
    pause, on the layers whose power the journal shows changed."""
    changed = np.array([False, True, False, True, False, True, False])
    cols = _layers(np.full(7, 2.0), np.full(7, 10.5), np.full(7, 5.0), 0.0, changed)
    cols["power_changed"][:] = 0
    assert machine_timing(cols, np.full(7, 2.0)).pause_s is None  # by the machine's own report: never
    t = machine_timing(cols, np.full(7, 2.0), changed=changed)
    assert t.pause_s == pytest.approx(0.0) and t.pause_layers == 3
    assert timing_warnings(t, 10.5, 2.0)[0].startswith("the machine paused 0.00 s before a layer whose power changed")


def test_a_check_that_cannot_run_does_not_lose_the_build(tmp_path, examples_dir):
    """A model.json that cannot be read fails the end-of-run model check, not the run: the build
    finishes (exit 0, journaled finished with its checks) and one warning says the check did not run."""
    from typer.testing import CliRunner

    from planner.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(tmp_path)])
    assert res.exit_code == 0, res.output
    (tmp_path / "model.json").write_text("{ not json")
    res = runner.invoke(app, ["run", "--static-idt", "1", "--work", str(tmp_path), "--id", "s"])
    assert res.exit_code == 0, res.output
    assert "warning: the planning model's check of this build did not run (" in " ".join(res.output.split())
    with Journal(tmp_path / "runs" / "s" / "journal.sqlite") as j:
        meta = j.meta()
        assert meta["finished"] and meta["checks"]["model_check"] is None
        assert sum("check of this build did not run" in e[3] for e in j.dump()["events"]) == 1


def test_the_table_laser_time_is_every_parts_exposure_and_supports():
    got = table_laser_s({"a": np.array([1.0, 2.0, 3.0]), "b": np.array([0.5])}, {"a": np.array([0.1, 0.0, 0.0])}, 3)
    assert np.allclose(got, [1.6, 2.0, 3.0])


def test_a_machine_that_recoats_faster_than_the_config_says_so(tmp_path, examples_dir):
    """Through the protocol, the reference server with its own config (recoat 7.5 s): the run's
    summary has the machine's medians and the journal and terminal a warning naming the key."""
    import shlex
    import sys

    from typer.testing import CliRunner

    from planner.cli import app
    from planner.workspace import Workspace

    res = CliRunner().invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(tmp_path)])
    assert res.exit_code == 0, res.output
    machine_cfg = tmp_path / "machine.toml"
    machine_cfg.write_text("[machine]\nrecoat_s = 7.5\n")
    argv = [sys.executable, "-m", "planner.cli", "machine", "virtual", "--stdio", "--work", str(tmp_path),
            "--config", str(machine_cfg)]
    lines = []
    s = start_run(Workspace(tmp_path), Config(), "defaults",
                  RunOptions("static-idt", static_idt_s=1.0, run_id="fast", max_layers=12,
                             machine="exec:" + shlex.join(argv)), notify=lines.append)
    assert s["machine_timing"]["recoat_s"] == pytest.approx(7.5)
    assert s["machine_timing"]["laser_time_ratio"] == pytest.approx(1.0)
    expected = "warning: the machine's recoat took 7.50 s (median of 12 layers) where machine.recoat_s is 10.5 s"
    assert any(line.startswith(expected) for line in lines), lines
    # a session that stops says it; the journal gets it once the run finishes, over all its layers
    with Journal(tmp_path / "runs" / "fast" / "journal.sqlite") as j:
        assert not any("machine.recoat_s" in e[3] for e in j.dump()["events"])
    lines.clear()
    s = resume_run(Workspace(tmp_path), Config(), "fast", notify=lines.append, config_source="defaults")
    assert s["finished"] and s["machine_timing"]["layers"] == 333
    with Journal(tmp_path / "runs" / "fast" / "journal.sqlite") as j:
        said = [e for e in j.dump()["events"] if "machine.recoat_s" in e[3]]
    assert len(said) == 1 and "(median of 333 layers)" in said[0][3]


@pytest.mark.parametrize("virtual, warned", [({}, False),
                                             ({"absorptivity": 0.464, "powder_diffusivity_m2_per_s": 9e-07}, True)])
def test_a_build_the_planning_model_mispredicts_says_so_in_numbers(tmp_path, examples_dir, virtual, warned):
    """The shipped model predicts the pyramid's static build on the nominal virtual machine within
    ~1 %; on one with another powder and absorptivity (docs/model-transfer.md, table 4) it is
    several % off. The run's summary scores the model's forward prediction of the build itself
    (after the buffer, with the build's own power and dwell), the same as `planner predict`
    against the exported log, and warns above 2 %."""
    import json

    from typer.testing import CliRunner

    from planner.cli import app

    runner = CliRunner()
    if virtual:
        (tmp_path / "config.toml").write_text("[virtual]\n" + "".join(f"{k} = {v!r}\n" for k, v in virtual.items()))
    res = runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(tmp_path)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["run", "--static-idt", "15", "--work", str(tmp_path), "--id", "s"])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    with Journal(tmp_path / "runs" / "s" / "journal.sqlite") as j:
        events = [e[3] for e in j.dump()["events"] if "planning model" in e[3]]
    assert bool(events) == warned and ("warning: the planning model" in text) == warned
    # the same score from the exported log and `planner predict`
    res = runner.invoke(app, ["export", "s", "--work", str(tmp_path), "--json"])
    log = json.loads(res.output.splitlines()[-1])["build_log"]
    res = runner.invoke(app, ["predict", "--power", "150", "--idt", "15", "--t-ref", "620C", "--work", str(tmp_path),
                              "--json"])
    assert res.exit_code == 0, res.output
    pred = json.loads(res.output.splitlines()[-1])["prediction_csv"]
    import csv

    with open(log) as fh:
        measured = {(r["part"], int(r["layer"])): float(r["ilt_k"]) for r in csv.DictReader(fh) if r["ilt_k"]}
    with open(pred) as fh:
        predicted = {(r["part"], int(r["layer"])): float(r["ilt_k"]) for r in csv.DictReader(fh)}
    keys = [k for k in measured if k[1] > 100]
    mape = 100 * np.mean([abs(predicted[k] - measured[k]) / measured[k] for k in keys])
    if warned:
        assert f"predicts part inverted_pyramid's ILT in this build {mape:.1f} % off" in text
        assert mape > 2.0
    else:
        assert mape < 2.0


def test_a_camera_that_does_not_see_the_part_where_the_planner_looks_says_so(tmp_path, examples_dir):
    """The machine's camera aimed 40 mm off where the planner's config says (a bridge that got
    the geometry wrong): the pyramid's region of interest reads powder, which looks like a cold
    part. The run says the part reads no warmer than the bed; with the geometry right it reads
    hundreds of kelvin above it."""
    import shlex
    import sys

    from typer.testing import CliRunner

    from planner.cli import app
    from planner.workspace import Workspace

    res = CliRunner().invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(tmp_path)])
    assert res.exit_code == 0, res.output
    (tmp_path / "off.toml").write_text("[camera]\naim_x_mm = 40.0\n")
    for aim, warned in ((40.0, True), (0.0, False)):
        machine_cfg = tmp_path / "machine.toml"
        machine_cfg.write_text(f"[camera]\naim_x_mm = {aim}\n")
        argv = [sys.executable, "-m", "planner.cli", "machine", "virtual", "--stdio", "--work", str(tmp_path),
                "--config", str(machine_cfg)]
        shown = []
        s = start_run(Workspace(tmp_path), Config(), "defaults",
                      RunOptions("static-idt", static_idt_s=1.0, run_id=f"aim{aim:g}", max_layers=115,
                                 machine="exec:" + shlex.join(argv)), progress=shown.append)
        above = s["camera_above_bed_k"]["inverted_pyramid"]
        with Journal(tmp_path / "runs" / f"aim{aim:g}" / "journal.sqlite") as j:
            said = [e for e in j.dump()["events"] if "reads no warmer than the powder bed" in e[3]]
        if warned:
            # said once, in the layer its 10th reading after the buffer came (on the terminal too)
            assert abs(above) < 20.0 and len(said) == 1, (above, said)
            assert said[0][0] == 110 and "over 10 layers after layer 100" in said[0][3]
            assert "camera.homography" in said[0][3]
            assert any(said[0][3] in w for info in shown for w in info.get("warnings", ()))
        else:
            assert above > 200.0 and not said, (above, said)
    # stopped before the check and resumed: the journal says it where the uninterrupted run did
    start_run(Workspace(tmp_path), Config(), "defaults",
              RunOptions("static-idt", static_idt_s=1.0, run_id="cut", max_layers=105,
                         machine="exec:" + shlex.join(argv[:-1] + [str(tmp_path / "off.toml")])))
    resume_run(Workspace(tmp_path), Config(), "cut", max_layers=115, config_source="defaults")
    with Journal(tmp_path / "runs" / "cut" / "journal.sqlite") as j:
        cut = [e[:1] + e[2:] for e in j.dump()["events"] if "reads no warmer" in e[3]]
    with Journal(tmp_path / "runs" / "aim40" / "journal.sqlite") as j:
        whole = [e[:1] + e[2:] for e in j.dump()["events"] if "reads no warmer" in e[3]]
    assert cut == whole and len(cut) == 1


def test_the_powder_beside_a_part_is_its_ring_less_the_other_parts():
    """The ring is every pixel whose chessboard distance from the part's pixels is in
    (gap, gap + width] (scipy's distance transform, an independent construction); the powder's
    level is the median of its in-range pixels that lie in no other part's box."""
    from scipy.ndimage import distance_transform_cdt

    from planner.runtime import camera as cam
    from planner.runtime.camera.roi import RING_GAP_PX, RING_WIDTH_PX

    p = cam.CameraParams()
    calib = cam.calibration(p, "powder")
    square = np.array([[100.0, 100.0], [160.0, 100.0], [160.0, 140.0], [100.0, 140.0]])
    roi = cam.roi_from_pixels("a", square, p)
    other = cam.roi_from_pixels("b", square + [66.0, 0.0], p)  # its box overlaps a's ring on the right
    inside = np.zeros((p.height_px, p.width_px), dtype=bool)
    inside[100:140, 101:161] = True  # the pixel centres (u, v) = (column, row) the fill counts inside
    d = distance_transform_cdt(~inside, metric="chessboard")
    gap = p.edge_blur_px + p.roi_margin_px + RING_GAP_PX
    expected = np.flatnonzero(((d > gap) & (d <= gap + RING_WIDTH_PX)).ravel())
    assert np.array_equal(roi.ring_index, expected)

    frame = np.full((p.height_px, p.width_px), 500.0, dtype=np.float32)
    frame[inside] = 700.0
    r0, r1, c0, c1 = other.box
    frame[r0:r1, c0:c1] = 760.0  # the other part, hotter still
    frame[:94, :] = np.nan  # the ring's top rows: not counted
    beside = cam.powder_beside_k(frame, roi, [other.box], calib, p)
    assert beside == pytest.approx(float(calib.true_k(500.0)))
    # counted, the other part's pixels (the ring's right side, 3 of its 4 sides left) would not be
    # the median, but they would be in it
    assert cam.powder_beside_k(frame, roi, [], calib, p) >= beside
    assert cam.powder_beside_k(None, roi, [other.box], calib, p) is None


def test_a_neighbour_too_small_to_read_is_left_out_of_the_powder_beside_a_part():
    """Part b's section is too small for an ROI but sits in part a's ring: the Reader still knows
    b's box from its section, and the powder beside a is read without b's hot pixels."""
    from planner.runtime import camera as cam
    from planner.runtime import run as rl

    p = cam.CameraParams()
    square = np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]])
    tiny = np.array([[11.2, -0.2], [11.6, -0.2], [11.6, 0.2], [11.2, 0.2]])  # 0.4 mm, beside a's edge
    ctx = rl.RunContext(["a", "b"], {"a": 3, "b": 3}, {"a": np.ones(3), "b": np.ones(3)},
                        {"a": np.zeros(3), "b": np.zeros(3)}, {"a": 900.0, "b": 900.0}, 0.8, 60.0, 140.0, 200.0,
                        {"a": [[square]] * 3, "b": [[tiny]] * 3})
    reader = rl.Reader(ctx, p)
    rois, unreadable = reader.rois(2)
    assert [r.part for r in rois] == ["a"] and "b" in unreadable
    r0, r1, c0, c1 = reader._boxes["b"]
    uv = cam.mm_to_px(reader.homography, tiny)
    assert (r0 <= uv[:, 1].min()) and (uv[:, 1].max() < r1) and (c0 <= uv[:, 0].min()) and (uv[:, 0].max() < c1)
    a = rois[0]
    calib = cam.calibration(p, "powder")
    frame = np.full((p.height_px, p.width_px), 500.0, dtype=np.float32)
    frame[r0:r1, c0:c1] = 760.0
    ring_rows, ring_cols = np.divmod(a.ring_index, p.width_px)
    assert ((ring_rows >= r0) & (ring_rows < r1) & (ring_cols >= c0) & (ring_cols < c1)).any()  # b is in a's ring
    assert cam.powder_beside_k(frame, a, [reader._boxes["b"]], calib, p) == pytest.approx(float(calib.true_k(500.0)))
