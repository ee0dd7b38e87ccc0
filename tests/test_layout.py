"""`planner layout`: candidate orientations, placement on the plate, ranking, cache, Dask."""

import csv
import json

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from planner.cli import app
from planner.errors import PlannerError
from planner.layout.orientations import candidate_orientations, fibonacci_directions, read_rotations, rotation_up
from planner.layout.placement import place, turn

runner = CliRunner()


# -- orientations ---------------------------------------------------------------------------

def test_the_fibonacci_lattice_is_unit_vectors_in_equal_bands_of_z():
    d = fibonacci_directions(24)
    assert d.shape == (24, 3)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    # equal areas: a sphere's zone between two heights has area proportional to their difference
    assert np.allclose(d[:, 2], 1 - (2 * np.arange(24) + 1) / 24)
    # an even spread: no two points closer than half the spacing of 24 equal caps
    cos = np.clip(d @ d.T, -1, 1) - 2 * np.eye(24)
    assert np.arccos(cos.max()) > 0.5 * np.sqrt(4 * np.pi / 24)


@settings(max_examples=50, deadline=None)
@given(st.tuples(*[st.floats(-1, 1) for _ in range(3)]).filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_rotation_up_turns_the_direction_onto_z(v):
    r = rotation_up(np.array(v))
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)
    assert np.allclose(r @ (np.array(v) / np.linalg.norm(v)), [0, 0, 1], atol=1e-9)


def test_candidates_are_the_files_own_then_the_sphere_then_the_users(tmp_path):
    f = tmp_path / "rot.txt"
    f.write_text("# up along -x\n-1, 0, 0\n\n0 1 0  -1 0 0  0 0 1   # a quarter turn about z\n")
    user = read_rotations(f)
    assert [u.origin for u in user] == ["user:2", "user:4"]
    assert np.allclose(user[0].rotation @ [-1, 0, 0], [0, 0, 1])
    assert np.allclose(user[1].rotation, [[0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    c = candidate_orientations(5, user)
    assert [o.origin for o in c] == ["file"] + ["sphere"] * 5 + ["user:2", "user:4"]
    assert np.array_equal(c[0].rotation, np.eye(3))


@pytest.mark.parametrize("text, message", [
    ("1 0 0 0 1 0 0 0 -1\n", "line 1: not a rotation"),
    ("1 2\n", "line 1: 2 numbers; expected 9"),
    ("up\n", "line 1: 'up' is not numbers"),
    ("0 0 0\n", "the direction 0 0 0"),
    ("# nothing\n", "no rotation in the file"),
])
def test_a_bad_rotations_file_is_one_line(tmp_path, text, message):
    f = tmp_path / "rot.txt"
    f.write_text(text)
    with pytest.raises(PlannerError, match=message):
        read_rotations(f)


def test_rotated_turns_a_box_about_its_centre_onto_the_plate(tmp_path):
    from planner.slicing.mesh import load_part, rotated

    stl = tmp_path / "box.stl"
    trimesh.creation.box((10.0, 6.0, 4.0)).apply_translation((20, 0, 2)).export(stl)
    part = load_part(stl)
    up_x = rotation_up([1.0, 0.0, 0.0])  # the box's 10 mm side stands up
    turned = rotated(part, up_x)
    size = turned.bounds_mm[1] - turned.bounds_mm[0]
    assert np.allclose(sorted(size[:2]), [4.0, 6.0]) and np.isclose(size[2], 10.0)
    assert np.isclose(turned.bounds_mm[0, 2], 0.0)
    assert np.allclose(turned.bounds_mm[:, :2].mean(axis=0), [20.0, 0.0])
    assert np.isclose(turned.solid.volume(), 240.0)


# -- placement ------------------------------------------------------------------------------

def _distance_and_inside(footprints, places, plate):
    """Least distance between the placed footprints and whether all lie on the plate, by shapely."""
    from shapely.geometry import Polygon, box

    polys = [Polygon(turn(footprints[p.part_id], p.angle_deg) + np.array(p.centre_mm)) for p in places]
    inside = all(box(-plate / 2, -plate / 2, plate / 2, plate / 2).buffer(1e-6).contains(q) for q in polys)
    d = min((a.distance(b) for i, a in enumerate(polys) for b in polys[i + 1:]), default=np.inf)
    return d, inside


def _rect(w, h):
    return np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(2, 60), st.floats(2, 60)), min_size=1, max_size=6), st.floats(0, 10))
def test_placed_footprints_keep_the_spacing_and_stay_on_the_plate(sizes, spacing):
    fp = {f"p{i}": _rect(w, h) for i, (w, h) in enumerate(sizes)}
    fp["tri"] = np.array([[-10.0, -5.0], [10.0, -5.0], [0.0, 12.0]])
    places = place(fp, 400.0, spacing)
    assert [p.part_id for p in places] == list(fp)
    d, inside = _distance_and_inside(fp, places, 400.0)
    assert inside and d >= spacing - 1e-6


def test_placement_turns_a_part_that_fits_only_turned():
    fp = {"long": _rect(50, 10), "wide": _rect(10, 48)}
    places = place(fp, 60.0, 5.0)
    d, inside = _distance_and_inside(fp, places, 60.0)
    assert inside and d >= 5.0 - 1e-6


def test_parts_that_cannot_all_fit_are_named():
    fp = {"a": _rect(30, 30), "b": _rect(30, 30)}
    with pytest.raises(PlannerError, match=r"do not all fit on the 50 mm plate .* no room left for b \(30.0 x 30.0 mm\)"):
        place(fp, 50.0, 5.0)


# -- end to end -----------------------------------------------------------------------------

def _parts(folder):
    box = folder / "box.stl"
    trimesh.creation.box((10.0, 6.0, 4.0)).export(box)
    pts = [[x * s, y * s, z] for z, s in ((0.0, 1.3), (4.6, 4.1)) for x in (-1, 1) for y in (-1, 1)]
    pyramid = folder / "cup.stl"
    trimesh.convex.convex_hull(np.array(pts)).export(pyramid)
    return [box, pyramid]


def _workspace(folder):
    folder.mkdir()
    (folder / "config.toml").write_text("[optimize]\nbuffer_layers = 10\n")
    return folder


def _layout(work, parts, *args):
    res = runner.invoke(app, ["layout", *map(str, parts), "--orientations", "3", "--t-ref", "600C",
                              "--work", str(work), "--json", *args])
    return res


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("layout")
    parts = _parts(tmp)
    work = _workspace(tmp / "serial")
    res = _layout(work, parts, "--workers", "0", "--supports", "lines", "--t-ref", "cup=590C")
    assert res.exit_code == 0, res.output
    return tmp, parts, work, json.loads(res.output.splitlines()[-1])


def test_the_scan_order_that_lets_the_hot_part_cool_longest_ranks_first(tmp_path):
    """A solid block (it needs dwell to reach 300 C) and a thin ring on one plate: scanned first,
    the block cools while the ring is exposed, so under the switched rule the plate needs less
    dwell and builds sooner than with the block last, and the layout ranks that order first.
    With three parts every order is compared, the heuristic ones listed first."""
    from dataclasses import replace

    from planner.artefacts.layers import LayerTable
    from planner.config import load_config
    from planner.layout import stage
    from planner.ocp.stage import options_from_config, rule_table
    from planner.thermal.modelfile import load_model

    block, ring = tmp_path / "block.stl", tmp_path / "ring.stl"
    trimesh.creation.box((12.0, 12.0, 4.0)).apply_translation((-25, 0, 2)).export(block)
    trimesh.creation.annulus(r_min=14.0, r_max=15.0, height=4.0).apply_translation((20, 0, 2)).export(ring)
    work = _workspace(tmp_path / "w")
    res = runner.invoke(app, ["slice", str(block), str(ring), "--work", str(work)])
    assert res.exit_code == 0, res.output
    table = LayerTable.from_csv(work / "layers.csv")
    cfg, _ = load_config(work)
    model = load_model(work)
    opts = options_from_config(cfg, {"": 573.15})
    first = rule_table(table, model, cfg, replace(opts, order=("block", "ring")))
    last = rule_table(table, model, cfg, replace(opts, order=("ring", "block")))
    assert first["total_idt_min"] > 1.0
    assert first["total_idt_min"] < last["total_idt_min"] and first["build_time_h"] < last["build_time_h"]
    ranked, rule = stage._ranked_orders([("ring", "block"), ("block", "ring")], table, cfg, model, opts)
    assert ranked == [("block", "ring"), ("ring", "block")] and rule == [first, last]

    chosen = {"pin": 0, "slab": 0, "peg": 0}
    rows = [{"part": p, "candidate": 0, "total_idt_min": d} for p, d in (("pin", 3.0), ("slab", 0.0), ("peg", 1.0))]
    orders = stage._orders(["slab", "peg", "pin"], rows, chosen)
    # most dwell first, then last (here also as given), then the other permutations
    assert orders[:2] == [("pin", "peg", "slab"), ("slab", "peg", "pin")]
    assert len(orders) == len(set(orders)) == 6


def _rows(work):
    with open(work / "layout.csv", newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_every_candidate_is_ranked_and_the_chosen_plate_is_laid_out(serial):
    _, parts, work, s = serial
    rows = _rows(work)
    assert len(rows) == 2 * 4 and s["candidates"] == 8 and s["evaluated"] == 8
    for pid in ("box", "cup"):
        mine = [r for r in rows if r["part"] == pid]
        assert all(r["status"] == "ok" for r in mine)
        times = {int(r["rank"]): float(r["build_time_h"]) for r in mine}
        assert [times[k] for k in sorted(times)] == sorted(times.values())
        assert sum(r["chosen"] == "true" for r in mine) == 1
        assert next(r for r in mine if r["rank"] == "1")["pareto"] == "true"
        # nothing on the front is dominated by another candidate
        front = [r for r in mine if r["pareto"] == "true"]
        for r in front:
            assert not any(float(o["build_time_h"]) < float(r["build_time_h"])
                           and float(o["support_volume_mm3"]) < float(r["support_volume_mm3"]) for o in mine)
    meta = json.loads((work / "layout.json").read_text())
    assert meta["units"]["build_time_h"] == "h" and meta["layout"]["order"] == s["order"]
    for p, stl in zip(sorted(meta["layout"]["parts"], key=lambda p: p["part"]), parts):
        # the written STL is the file's mesh under the recorded rotation and translation
        src = trimesh.load(stl)
        mapped = src.vertices @ np.array(p["rotation"]).T + np.array(p["translation_mm"])
        out = trimesh.load(work / p["stl"])
        assert np.allclose(mapped.min(axis=0), out.bounds[0], atol=1e-4)
        assert np.allclose(mapped.max(axis=0), out.bounds[1], atol=1e-4)
        assert np.isclose(mapped[:, 2].min(), 0.0, atol=1e-6)
    # the workspace is ready: optimize plans the same plate to the layout's figures
    res = runner.invoke(app, ["optimize", "--work", str(work), "--order", ",".join(s["order"]), "--t-ref", "600C",
                              "--t-ref", "cup=590C", "--json"])
    assert res.exit_code == 0, res.output
    plan = json.loads(res.output.splitlines()[-1])
    assert np.isclose(plan["build_time_h"], s["build_time_h"], rtol=1e-3)
    assert s["build_time_h"] == min(o["build_time_h"] for o in s["orders"] if o["planned"])
    # both scan orders are ranked by the switched rule on the model, both planned
    assert sorted(tuple(o["order"]) for o in s["orders"]) == [("box", "cup"), ("cup", "box")]
    rule = [o["rule_build_time_h"] for o in s["orders"]]
    assert rule == sorted(rule) and all(o["planned"] for o in s["orders"])


@pytest.mark.slow
def test_a_plate_that_misses_t_ref_says_so_part_by_part(serial):
    """The box cannot reach 600 C on this plate: layout.json and --json give each part's tracked
    layers and those within 1 % on the plate, which add up to the plan's count outside, and
    the terminal warns with the same numbers (the summary never reads as a plate that holds)."""
    _, parts, work, s = serial
    assert s["plan_status"] == "misses" and s["layers_outside_1pct"] > 0
    outside = {p["part"]: p["plate_layers_tracked"] - p["plate_layers_within_1pct"] for p in s["parts"]}
    assert sum(outside.values()) == s["layers_outside_1pct"]
    assert all(0 <= p["plate_layers_outside_cold_at_p_high"] <= outside[p["part"]] for p in s["parts"])
    meta = json.loads((work / "layout.json").read_text())["layout"]
    assert [p["plate_layers_within_1pct"] for p in meta["parts"]] == [p["plate_layers_within_1pct"] for p in s["parts"]]
    res = runner.invoke(app, ["layout", *map(str, parts), "--orientations", "3", "--t-ref", "600C", "--t-ref",
                              "cup=590C", "--supports", "lines", "--workers", "0", "--work", str(work)])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())  # the console wraps long lines
    assert f"warning: the plate's plan misses T_ref: {s['layers_outside_1pct']} tracked layer(s)" in text
    for p in s["parts"]:
        assert f"{p['part']} {outside[p['part']]} of {p['plate_layers_tracked']}" in text
    cold = sum(p["plate_layers_outside_cold_at_p_high"] for p in s["parts"])
    assert f"{cold} of them too cold with the layer before at P_high" in text


@pytest.mark.slow
def test_a_rerun_evaluates_nothing_and_writes_the_same_layout(serial):
    _, parts, work, s = serial
    before = (work / "layout.csv").read_bytes()
    res = _layout(work, parts, "--workers", "0", "--supports", "lines", "--t-ref", "cup=590C")
    assert res.exit_code == 0, res.output
    again = json.loads(res.output.splitlines()[-1])
    assert again["cached"] == 8 and again["evaluated"] == 0
    # the plate's plans in each scan order are cached too
    assert len(list((work / "layout-cache").glob("plate-*.json"))) == sum(o["planned"] for o in s["orders"]) == 2
    assert (work / "layout.csv").read_bytes() == before


@pytest.mark.slow
def test_the_same_layout_csv_on_a_local_cluster_and_on_a_scheduler(serial):
    from distributed import LocalCluster

    tmp, parts, work, _ = serial
    res = _layout(_workspace(tmp / "default"), parts, "--supports", "lines", "--t-ref", "cup=590C")  # default cluster
    assert res.exit_code == 0, res.output
    assert json.loads(res.output.splitlines()[-1])["where"].startswith("local Dask cluster")
    assert (tmp / "default" / "layout.csv").read_bytes() == (work / "layout.csv").read_bytes()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      host="127.0.0.1") as cluster:
        res = _layout(_workspace(tmp / "cluster"), parts, "--supports", "lines", "--t-ref", "cup=590C",
                      "--scheduler", cluster.scheduler_address)
    assert res.exit_code == 0, res.output
    assert json.loads(res.output.splitlines()[-1])["where"] == f"Dask scheduler {cluster.scheduler_address} (2 workers)"
    assert (tmp / "cluster" / "layout.csv").read_bytes() == (work / "layout.csv").read_bytes()


def _one_line_error(res, message, work):
    assert res.exit_code != 0
    err = res.stderr if hasattr(res, "stderr") else res.output
    lines = [ln for ln in err.splitlines() if ln.startswith("planner: ")]
    assert len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in res.output
    assert not (work / "layout.csv").exists() and not (work / "layout.json").exists()


@pytest.mark.slow
def test_bad_input_is_one_line_and_writes_no_layout(tmp_path):
    parts = _parts(tmp_path)
    work = _workspace(tmp_path / "w")
    res = _layout(work, parts[:1], "--workers", "0", "--plate-size", "3", "--orientations", "1")
    _one_line_error(res, "part box is larger than the 3 mm plate (machine.plate_size_mm) in every one of its 2 "
                         "orientations", work)
    res = _layout(work, [parts[0], parts[0]], "--workers", "0", "--plate-size", "12")
    _one_line_error(res, "the parts do not all fit on the 12 mm plate", work)
    res = _layout(work, parts, "--workers", "0", "--t-ref", "bolt=620C")
    _one_line_error(res, "--t-ref bolt=...: no part 'bolt' to lay out (parts: box, cup)", work)
    res = _layout(work, parts, "--scheduler", "tcp://127.0.0.1:9")
    _one_line_error(res, "--scheduler tcp://127.0.0.1:9: no Dask scheduler answered", work)


@pytest.mark.slow
def test_a_failed_candidate_is_named_the_others_cached_and_a_rerun_does_only_it(tmp_path, monkeypatch):
    import planner.layout.stage as stage

    parts = _parts(tmp_path)
    work = _workspace(tmp_path / "w")
    real = stage.evaluate

    def flaky(spec):
        if spec.part_id == "cup" and spec.index == 2:
            raise RuntimeError("the worker ran out of luck")
        return real(spec)

    monkeypatch.setattr(stage, "evaluate", flaky)
    res = _layout(work, parts, "--workers", "0")
    _one_line_error(res, "layout: 1 of 8 candidates failed (cup, candidate 2 (sphere): failed: RuntimeError: the "
                         "worker ran out of luck)", work)
    assert res.exit_code == 5
    assert len(list((work / "layout-cache").glob("*.json"))) == 7
    monkeypatch.setattr(stage, "evaluate", real)
    res = _layout(work, parts, "--workers", "0")
    assert res.exit_code == 0, res.output
    s = json.loads(res.output.splitlines()[-1])
    assert s["evaluated"] == 1 and s["cached"] == 7


@pytest.mark.slow
def test_the_report_draws_the_front_and_the_plate(serial):
    _, _, work, s = serial
    res = runner.invoke(app, ["report", "--work", str(work), "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output.splitlines()[-1])
    fig = next(f for f in report["figures"] if f["name"] == "layout")
    assert fig["panels"] == ["front", "plate"] and (work / "report" / "layout.png").stat().st_size > 10_000
    assert "layout.png" in (work / "report" / "report.html").read_text()
