"""planner fit and planner predict end to end, through the CLI."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.layers import LayerTable
from planner.cli import app
from planner.config import Config
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel
from planner.thermal.predict import simulated_log

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def work(tmp_path_factory, examples_dir):
    w = tmp_path_factory.mktemp("thermal")
    assert run("slice", examples_dir / "totem.stl", "--work", w).exit_code == 0
    return w


def test_fit_recovers_the_model_of_a_simulated_log(work, tmp_path):
    table = LayerTable.from_csv(work / "layers.csv")
    truth = ConductanceModel.area(2.0e-7, 1.5e-3)
    log = simulated_log(table, truth, ThermalConstants.from_config(Config()), power_w=150.0, idt_s=15.0)
    path = tmp_path / "log.csv"
    path.write_text(log.to_csv_text())
    # A log of the lumped element itself: the stack model cannot follow it (its absorptivity ends
    # on its bound), so "best" plans with the lumped fit; "stack" would be refused.
    res = run("fit", path, "--layers", "100:300", "--work", work, "--json", "--family", "best")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["family"] == "area" and s["stack"]["at_bound"]
    assert s["area"]["alpha"] == pytest.approx(2.0e-7, rel=0.01)
    assert s["area"]["beta"] == pytest.approx(1.5e-3, rel=0.01)
    assert s["area"]["mape_pct"] < 0.01
    assert "gamma" in s["constant"] and s["constant"]["mape_pct"] > s["area"]["mape_pct"]
    model = json.loads((work / "model.json").read_text())
    assert model["provisional"] is False and len(model["source_log_sha256"]) == 64
    # the fitted model is what predict uses now
    res = run("predict", "--work", work, "--t-ref", "650C", "--json")
    assert res.exit_code == 0, res.output
    p = json.loads(res.stdout)
    assert p["model"].endswith("model.json")
    (work / "model.json").unlink()


def test_predict_writes_prediction_csv(work):
    res = run("predict", "--work", work, "--t-ref", "650C", "--idt", "15", "--json")
    assert res.exit_code == 0, res.output
    p = json.loads(res.stdout)
    assert p["idt_given_min"] == pytest.approx(1000 * 15 / 60)
    header = (work / "prediction.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["part", "layer", "ilt_k", "idt_needed_s"]
    data = np.genfromtxt(work / "prediction.csv", delimiter=",", skip_header=1, usecols=(2, 3))
    assert len(data) == 1000 and np.all(data[:, 0] > 400)


def test_bad_log_is_one_line(work, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("part,layer,power_w,idt_s,ilt_k\ntotem,1,150,0,650\ntotem,2,150,0,651\ntotem,2,150,0,652\n")
    res = run("fit", bad, "--work", work)
    assert res.exit_code == 2
    assert res.output.startswith("planner: ") and res.output.count("\n") == 1


def test_predict_options(work):
    assert "must be >= 0" in run("predict", "--work", work, "--idt", "-1").output
    assert "outside the process window" in run("predict", "--work", work, "--power", "250").output
    assert "expected a number with a unit" in run("predict", "--work", work, "--t-ref", "650").output


@pytest.mark.parametrize("key, value, message", [
    ("specific_heat_j_per_kg_k", "nan", "constants.specific_heat_j_per_kg_k = 'nan': expected a finite number"),
    ("specific_heat_j_per_kg_k", 0, "constants.specific_heat_j_per_kg_k = 0: expected a number > 0"),
    ("absorptivity", 5, "constants.absorptivity = 5: expected a number > 0 and <= 1"),
    ("recoat_s", None, "thermal constant(s) recoat_s missing"),
    # a model file is held to the config's ranges (it overflowed in the prediction)
    ("element_height_m", 1e-300, "constants.element_height_m = 1e-300 is outside the allowed range [1e-06, 0.1]: "
                                 "the lumped top element is a few layers to a few mm deep (the key is in metres) "
                                 "(as material.element_height_m in the config)"),
    ("recoat_s", 1e9, "constants.recoat_s = 1000000000.0 is outside the allowed range [0.0, 3600.0]"),
])
def test_model_file_with_bad_constants_is_one_line_error(work, tmp_path, key, value, message):
    """A model.json whose constants are NaN, zero, out of range or missing used to predict NaN
    ILTs into a prediction.csv that looked complete (and IPOPT to fail on NaN); now refused."""
    from planner.thermal.modelfile import DEFAULT_MODEL

    data = json.loads(DEFAULT_MODEL.read_text())
    if value is None:
        del data["constants"][key]
    else:
        data["constants"][key] = value
    path = tmp_path / "model.json"
    path.write_text(json.dumps(data))
    before = (work / "prediction.csv").read_bytes() if (work / "prediction.csv").exists() else None
    res = run("predict", "--work", work, "--model", path)
    assert res.exit_code == 2 and message in res.output and str(path) in res.output
    assert len(res.output.strip().splitlines()) == 1
    after = (work / "prediction.csv").read_bytes() if (work / "prediction.csv").exists() else None
    assert after == before


def test_output_path_that_is_a_folder_is_one_line_error(work, tmp_path):
    """`identify --out FOLDER` (and any artefact whose path is a folder) crashed with
    IsADirectoryError from the atomic rename; now one line naming the path."""
    ws = tmp_path / "w"
    ws.mkdir()
    for name in ("layers.csv", "layers.json"):
        (ws / name).write_bytes((work / name).read_bytes())
    (ws / "prediction.csv").mkdir()
    res = run("predict", "--work", ws)
    assert res.exit_code == 2 and f"{ws / 'prediction.csv'}: is a folder, expected a file to write" in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (ws / "prediction.json").exists()  # the pair's sidecar was not written either


@pytest.mark.parametrize("args, message", [
    (["--t-ref", ""], "--t-ref = '': expected a number with a unit"),
    (["--power", "nan"], "--power nan: must be >= 0 W and finite"),
    (["--power", "-5"], "--power -5.0: must be >= 0 W and finite"),
    (["--idt", "inf"], "--idt inf: must be >= 0 seconds and finite"),
])
def test_predict_bad_options_are_one_line_errors(work, args, message):
    before = (work / "prediction.csv").read_bytes() if (work / "prediction.csv").exists() else None
    res = run("predict", "--work", work, *args)
    assert res.exit_code != 0 and message in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1
    after = (work / "prediction.csv").read_bytes() if (work / "prediction.csv").exists() else None
    assert after == before  # nothing written


def _stack_log(tmp_path, power_scale=1.0, idt=15.0, name="log.csv"):
    """A build log of the default model's own stack prediction on a small pyramid (no camera)."""
    from planner.thermal.modelfile import load_model
    from planner.thermal.predict import predict

    work = tmp_path / "w"
    table = LayerTable.from_csv(work / "layers.csv")
    mf = load_model(work)
    pred = predict(table, mf.planning, mf.constants, power_w=150.0, idt_s=idt)
    rows = ["part,layer,power_w,idt_s,ilt_k,pre_idt_k"]
    for p, k, pw, d, t, q in zip(pred.part, pred.layer, pred.power_w, pred.idt_s, pred.ilt_k, pred.pre_idt_k):
        rows.append(f"{p},{k},{pw * power_scale:.6f},{d:.4f},{t:.4f},{q:.4f}")
    path = tmp_path / name
    path.write_text("\n".join(rows) + "\n")
    return path


def test_fit_stack_from_two_logs_and_the_family(tmp_path, examples_dir):
    """planner fit LOG LOG2: the stack model fitted on both (its own prediction comes back: MAPE ~0),
    family 'stack' by default, --family linear plans with the lumped fit, --family best chooses."""
    work = tmp_path / "w"
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", work).exit_code == 0
    a, b = _stack_log(tmp_path, idt=15.0, name="a.csv"), _stack_log(tmp_path, idt=5.0, name="b.csv")
    res = run("fit", a, b, "--work", work, "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["family"] == "stack"
    assert [lg["log"] for lg in s["stack"]["logs"]] == [str(a), str(b)]
    assert all(lg["mape_pct"] < 0.01 for lg in s["stack"]["logs"])
    model = json.loads((work / "model.json").read_text())
    assert model["family"] == "stack" and set(model["stack"]["fitted"]) <= set(model["stack"]["params"])
    assert run("predict", "--work", work, "--t-ref", "620C").exit_code == 0
    assert json.loads((work / "prediction.json").read_text())["inputs"]["family"] == "stack"
    res = run("fit", a, "--work", work, "--family", "linear", "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["family"] == "linear"
    assert json.loads((work / "model.json").read_text())["family"] == "linear"
    res = run("fit", a, "--work", work, "--family", "best", "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["family"] == "stack"
    res = run("fit", a, "--work", work, "--family", "gray")
    assert res.exit_code == 2 and "--family 'gray': expected one of stack, constant, area, linear, best" in res.output


def test_fit_refuses_a_log_in_kilowatts(tmp_path, examples_dir):
    """A log whose power is in kW drives the stack model's absorptivity to its bound: refused with
    the likely cause, and no model.json written (issue 18, row 7)."""
    work = tmp_path / "w"
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", work).exit_code == 0
    kw = _stack_log(tmp_path, power_scale=1e-3)
    res = run("fit", kw, "--work", work)
    assert res.exit_code == 2, res.output
    text = " ".join(res.output.split())
    # the lumped element's fits are refused first (G <= 0 on the fitted layers), naming the units
    assert "a conductance must be > 0" in text and "a log in kW? (power_w is in W)" in text, text
    assert not (work / "model.json").exists()


def test_a_supported_part_is_planned_with_the_support_path_or_says_it_has_none(tmp_path, examples_dir):
    """The shipped model has a heat path through supports (fitted on the support coupon's log):
    predict and optimize of the pyramid on line supports say nothing, and its supported layers
    run cooler than with the path removed; a model.json without it (as fitted from logs of
    unsupported parts only) makes both say which part rests on supports it cannot model."""
    from planner.thermal.modelfile import DEFAULT_MODEL

    w = tmp_path / "w"
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--supports", "lines", "--work", w).exit_code == 0
    res = run("predict", "--idt", "15", "--work", w, "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["supports_uncalibrated"] == []
    with_path = np.loadtxt(w / "prediction.csv", delimiter=",", skiprows=1, usecols=2)

    shipped = json.loads(DEFAULT_MODEL.read_text(encoding="utf-8"))
    assert shipped["stack"]["params"]["support_joint_w_per_m2_k"] > 0
    assert "support_joint_w_per_m2_k" in shipped["stack"]["fitted"]
    shipped["stack"]["params"].pop("support_joint_w_per_m2_k")
    shipped["stack"]["fitted"].remove("support_joint_w_per_m2_k")
    (w / "model.json").write_text(json.dumps(shipped), encoding="utf-8")
    res = run("predict", "--idt", "15", "--work", w)
    assert res.exit_code == 0, res.output
    said = " ".join(res.output.split())
    assert "inverted_pyramid rest(s) on supports that the model has no heat path for" in said
    without = np.loadtxt(w / "prediction.csv", delimiter=",", skiprows=1, usecols=2)
    assert np.all(with_path[150:] < without[150:] - 5.0)  # tens of kelvin cooler over the supported layers
    res = run("optimize", "--t-ref", "620C", "--work", w, "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["supports_uncalibrated"] == ["inverted_pyramid"]
