"""planner optimize end to end: the totem acceptance, a 4-part plate, export, failures."""

import csv
import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.plan import Plan
from planner.cli import app
from planner.slicing.cli_format import read_cli

runner = CliRunner()


def run(*args):
    res = runner.invoke(app, [str(a) for a in args])
    return res


@pytest.fixture(scope="module")
def totem_work(tmp_path_factory, examples_dir):
    work = tmp_path_factory.mktemp("totem")
    assert run("slice", examples_dir / "totem.stl", "--work", work).exit_code == 0
    return work


def _model(tmp_path, gamma):
    constants = json.loads((__import__("planner.thermal.modelfile", fromlist=["x"]).DEFAULT_MODEL).read_text())["constants"]
    p = tmp_path / f"model_{gamma}.json"
    p.write_text(json.dumps({"model": {"kind": "constant", "gamma": gamma}, "constants": constants}))
    return p


@pytest.mark.parametrize("gamma", [None, 0.006])
def test_totem_acceptance(totem_work, tmp_path, gamma):
    args = ["optimize", "--work", totem_work, "--t-ref", "650C", "--buffer-layers", "100", "--json", "--cold"]
    if gamma is not None:
        args += ["--model", _model(tmp_path, gamma)]
    res = run(*args)
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["solver"]["success"]
    # within 1 % after the buffer except where the window cannot reach
    assert s["layers_outside_1pct_other"] == 0
    # dwell only where the power sits at P_low
    assert s["layers_dwell_without_p_low"] == 0
    assert s["total_idt_min"] <= s["switched_rule"]["total_idt_min"] + 1e-6
    plan = Plan.from_csv(totem_work / "plan.csv")
    assert len(plan) == 1000
    after = plan.layer > 100
    rel = np.abs(plan.ilt_pred_k - 923.15) / 923.15
    cold_limited = (plan.ilt_pred_k < 923.15) & np.r_[True, plan.power_w[:-1] >= 200 - 1e-3]
    cold_limited |= plan.layer == 101
    assert np.all((rel[after] <= 0.01) | cold_limited[after])
    dwell = plan.idt_s > 1e-3
    assert np.all(plan.power_w[dwell & (plan.layer > 100)][:-1] <= 140 + 1e-3)
    assert np.all((plan.power_w >= 140 - 1e-9) & (plan.power_w <= 200 + 1e-9))
    meta = json.loads((totem_work / "plan.json").read_text())
    assert meta["units"]["power_w"] == "W" and meta["summary"]["solver"]["status"]


def test_warm_start_from_previous_plan(totem_work):
    assert run("optimize", "--work", totem_work).exit_code == 0
    res = run("optimize", "--work", totem_work, "--json")
    s = json.loads(res.stdout)
    assert s["solver"]["warm_start"] is True


def test_plate_of_four_uses_the_shared_layer_time(tmp_path, examples_dir):
    work = tmp_path / "plate"
    res = run("slice", *[examples_dir / "totem.stl"] * 2, *[examples_dir / "inverted_pyramid.stl"] * 2,
              "--offset", "-60,0", "--offset", "-20,0", "--offset", "20,0", "--offset", "60,0", "--work", work)
    assert res.exit_code == 0, res.output
    res = run("optimize", "--work", work, "--t-ref", "650C", "--t-ref", "inverted_pyramid=620C",
              "--t-ref", "inverted_pyramid-2=620C", "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    seq = s["sequential"]
    assert seq["plate_shorter"] and s["build_time_h"] < seq["build_time_h"]
    assert seq["plate_idt_min_per_part"] < seq["sequential_mean_idt_min_per_part"]
    assert [p["t_ref_k"] for p in s["parts"]] == pytest.approx([923.15, 923.15, 893.15, 893.15])
    meta = json.loads((work / "plan.json").read_text())
    assert "sequential" in meta["summary"]
    method = meta["summary"]["solver"]["method"]  # how many outer solves, and which was kept if unsettled
    assert method.startswith("ipopt (stack model, ") and "solve(s)" in method


@pytest.mark.slow
def test_a_plate_of_four_totems_settles_and_holds(tmp_path, examples_dir):
    """Four totems at 650 C: the outer solves go on past their usual six while only the set of
    power-change pauses still shrinks, until the plan pauses where its NLP assumed. Then the
    NLP's ILT is the planning model's (within 1 K) and every tracked layer of plan.csv, the
    model's own simulation of the plan, is within 1 % of T_ref."""
    work = tmp_path / "plate"
    res = run("slice", *[examples_dir / "totem.stl"] * 4, "--offset", "-60,0", "--offset", "-20,0",
              "--offset", "20,0", "--offset", "60,0", "--work", work)
    assert res.exit_code == 0, res.output
    res = run("optimize", "--work", work, "--t-ref", "650C", "--json")
    assert res.exit_code == 0, res.output
    s = json.loads((work / "plan.json").read_text())["summary"]
    method = s["solver"]["method"]
    solves = int(re.search(r"(\d+) solve\(s\)", method).group(1))
    assert solves > 6 and "kept solve" not in method, method
    assert float(re.search(r"NLP vs model ([0-9.]+) K", method).group(1)) <= 1.0
    rows = list(csv.DictReader((work / "plan.csv").open()))
    t_ref = 650 + 273.15
    outside = [r for r in rows if int(r["layer"]) > 100 and abs(float(r["ilt_pred_k"]) - t_ref) / t_ref > 0.01]
    assert s["plan_status"] == "holds" and s["layers_outside_1pct"] == 0 and not outside


def test_export_cli_powers_match_plan(totem_work, tmp_path):
    out = tmp_path / "job.cli"
    res = run("optimize", "--work", totem_work, "--model", _model(tmp_path, 0.006), "--export-cli", out)
    assert res.exit_code == 0, res.output
    plan = Plan.from_csv(totem_work / "plan.csv")
    job = read_cli(out)
    assert len(job.layers) == 1000
    powers = np.array([layer.parameters[1].power_w for layer in job.layers])
    assert powers == pytest.approx(plan.power_w, abs=1e-6)
    assert len(set(np.round(powers, 3))) > 5  # the plan really varies the power
    dwell = np.loadtxt(out.with_suffix(".dwell.csv"), delimiter=",", skiprows=1)
    assert dwell[:, 1] == pytest.approx(plan.idt_s, abs=1e-4)


def test_failed_solve_writes_no_plan(tmp_path, examples_dir):
    work = tmp_path / "w"
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", work).exit_code == 0
    res = run("optimize", "--work", work, "--time-limit", "0.000001", "--cold")
    assert res.exit_code == 3
    assert "no plan written" in res.output
    assert not (work / "plan.csv").exists()


@pytest.mark.parametrize(
    "args, words",
    [
        (["--t-ref", "650"], "expected a number with a unit"),
        (["--weights", "speed=1"], "unknown weight 'speed'"),
        (["--idt-only", "--power-only"], "exclude each other"),
        (["--buffer-layers", "5000"], "nothing left to plan"),
        (["--order", "a,b"], "--order"),
        # IPOPT failed on an infinite gradient (exit 3 and CasADi warnings): now refused up front
        (["--weights", "track=inf"], "--weights 'track=inf': track must be a finite number >= 0"),
        # a part the plate does not have was silently ignored
        (["--t-ref", "nope=620C"], "--t-ref nope=...: no part 'nope' in layers.csv (parts: inverted_pyramid)"),
        # an infinite dwell cap was planned with
        (["--max-idt", "inf"], "--max-idt inf: must be >= 0 seconds and at most 3600 (as machine.max_idt_s)"),
        (["--max-idt", "-1"], "--max-idt -1.0: must be >= 0 seconds"),
    ],
)
def test_bad_options(tmp_path, examples_dir, args, words):
    work = tmp_path / "w"
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", work).exit_code == 0
    res = run("optimize", "--work", work, *args)
    assert res.exit_code == 2
    assert words in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (work / "plan.csv").exists()


def test_optimize_needs_a_layer_table(tmp_path):
    res = run("optimize", "--work", tmp_path / "empty")
    assert res.exit_code == 2
    assert "layers.csv: not found; run `planner slice PART.stl` first" in res.output


@pytest.mark.parametrize("damage, words", [
    # a truncated layers.csv / plan.csv raised IndexError (a traceback) in from_csv
    (lambda w: (w / "layers.csv").write_text((w / "layers.csv").read_text()[:3000]),
     "layers.csv: line 22: 11 fields, the header has 17 (truncated or damaged; rerun `planner slice`)"),
    (lambda w: (w / "plan.csv").write_text((w / "plan.csv").read_text()[:2990].rsplit("\n", 1)[0] + "\ninverted_pyramid"),
     "fields, the header has 9 (truncated or damaged; rerun `planner optimize`)"),
    # a NaN area was planned around silently
    (lambda w: (w / "layers.csv").write_text((w / "layers.csv").read_text().replace(",17.724100,", ",nan,", 1)),
     "layers.csv: line 5: area_mm2 = nan: expected a finite number >= 0"),
    # a dwell of 1e9 s in plan.csv ran the open-loop build for ever on the virtual machine
    (lambda w: (w / "plan.csv").write_text((w / "plan.csv").read_text().replace(
        "inverted_pyramid,4,150.0000,0.0000,", "inverted_pyramid,4,150.0000,1e9,", 1)),
     "plan.csv: part inverted_pyramid, layer 4: idt_s = 1e+09: expected 0..600 s (machine.max_idt_s)"),
    # integer columns were truncated: layer 1.5 read as 1 (then 'appears more than once'), 40.7 vectors as 40
    (lambda w: (w / "layers.csv").write_text((w / "layers.csv").read_text().replace(
        "inverted_pyramid,2,0.0450,", "inverted_pyramid,1.5,0.0450,", 1)),
     "layers.csv: line 3: layer = 1.5: expected a whole number (damaged; rerun `planner slice`)"),
    (lambda w: (w / "layers.csv").write_text((w / "layers.csv").read_text().replace(
        ",161.200000,40,0.000,", ",161.200000,40.7,0.000,", 1)),
     "layers.csv: line 2: hatch_vectors = 40.7: expected a whole number (damaged; rerun `planner slice`)"),
    (lambda w: (w / "plan.csv").write_text((w / "plan.csv").read_text().replace(
        "inverted_pyramid,4,150.0000,0.0000,", "inverted_pyramid,4.5,150.0000,0.0000,", 1)),
     "plan.csv: line 5: layer = 4.5: expected a whole number (damaged; rerun `planner optimize`)"),
])
def test_damaged_layer_table_or_plan_is_one_line_error(tmp_path, examples_dir, damage, words):
    work = tmp_path / "w"
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", work).exit_code == 0
    assert run("optimize", "--work", work, "--idt-only").exit_code == 0
    assert "inverted_pyramid,4,150.0000,0.0000," in (work / "plan.csv").read_text()
    damage(work)
    res = run("run", "--open-loop", "--work", work)
    assert res.exit_code == 2 and words in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (work / "runs").exists() or not any((work / "runs").iterdir())


def test_plan_says_when_it_misses_t_ref(tmp_path, examples_dir):
    """A plan whose own model predicts layers outside the 1 % band says so: plan_status 'misses',
    the count and the layers in plan.json and the --json summary, a warning on the terminal,
    exit 0. The verdict is recounted from plan.csv's predicted ILT."""
    work = tmp_path / "w"
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", work).exit_code == 0
    for extra in (["--power-only"], ["--buffer-layers", "150"]):
        res = run("optimize", "--work", work, "--t-ref", "620C", *extra)
        assert res.exit_code == 0, res.output
        meta = json.loads((work / "plan.json").read_text())["summary"]
        rows = list(csv.DictReader((work / "plan.csv").open()))
        t_ref = 620 + 273.15
        buffer = int(extra[1]) if extra[0] == "--buffer-layers" else 100
        outside = [int(r["layer"]) for r in rows
                   if int(r["layer"]) > buffer and abs(float(r["ilt_pred_k"]) - t_ref) / t_ref > 0.01]
        assert meta["layers_outside_1pct"] == len(outside)
        assert [o["layer"] for o in meta["outside_layers"]] == outside[:20]
        assert meta["plan_status"] == ("misses" if outside else "holds")
        assert ("warning: the plan misses T_ref" in res.output) == bool(outside)
        assert not re.search(r"\[/?(yellow|red|green|bold)\]", res.output)  # the console prints no markup tags
        cold = meta["layers_outside_1pct_window_limited"]
        text = " ".join(res.output.split())
        assert (f"; {cold} of them too cold with the layer before at P_high" in text) == bool(cold)
        if extra == ["--power-only"]:
            assert outside, "without a dwell the pyramid cannot be held at 620 C"


def test_a_plan_out_of_the_windows_reach_says_why(tmp_path, examples_dir):
    """At 900 C no power in the window holds the pyramid: the warning counts the layers too cold
    with the layer before at P_high, plan.json's layers_outside_1pct_window_limited, recounted
    here from plan.csv (its predicted ILT below T_ref by more than 1 %, the power before at P_high)."""
    work = tmp_path / "w"
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", work).exit_code == 0
    res = run("optimize", "--work", work, "--t-ref", "900C")
    assert res.exit_code == 0, res.output
    meta = json.loads((work / "plan.json").read_text())["summary"]
    rows = list(csv.DictReader((work / "plan.csv").open()))
    t_ref = 900 + 273.15
    cold = sum(1 for prev, r in zip(rows, rows[1:]) if int(r["layer"]) > 100
               and (t_ref - float(r["ilt_pred_k"])) / t_ref > 0.01 and float(prev["power_w"]) >= 200.0 - 1e-6)
    assert cold > 0 and meta["layers_outside_1pct_window_limited"] == cold
    assert f"; {cold} of them too cold with the layer before at P_high" in " ".join(res.output.split())
