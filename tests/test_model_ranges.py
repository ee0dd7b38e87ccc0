"""Model parameters outside their physical range are refused at fit time with the likely cause, and
at model.json's load (issue 18, rows 7 and 13); a build log saved with a UTF-8 byte-order mark is
read (row 20)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.buildlog import BuildLog
from planner.artefacts.layers import LayerTable
from planner.cli import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def said(res) -> str:
    return " ".join(res.output.split())


@pytest.fixture(scope="module")
def w(sliced_pyramid):
    """A pyramid workspace and the build log of a static-dwell run on the virtual machine."""
    w = sliced_pyramid("ranges")
    assert run("run", "--static-idt", "15", "--id", "s", "--work", w).exit_code == 0
    res = run("export", "s", "--out", w / "log.csv", "--work", w)
    assert res.exit_code == 0, res.output
    return w


def edited(w, name: str, column: str, change) -> str:
    """A copy of the build log with ``column`` changed by ``change(values, rows)``."""
    lines = (w / "log.csv").read_text().splitlines()
    header = lines[0].split(",")
    j = header.index(column)
    rows = [ln.split(",") for ln in lines[1:]]
    values = change(np.array([float(r[j]) for r in rows]))
    for r, v in zip(rows, values):
        r[j] = repr(float(v))
    path = w / name
    path.write_text("\n".join([lines[0], *(",".join(r) for r in rows)]) + "\n")
    return path


def test_a_log_in_kilowatts_is_refused_at_fit_time_naming_the_units(w):
    kw = edited(w, "kw.csv", "power_w", lambda p: p / 1000)
    for family in ("constant", "best"):
        res = run("fit", kw, "--layers", "100:300", "--family", family, "--work", w)
        text = said(res)
        assert res.exit_code == 2, res.output
        assert "a conductance must be > 0" in text and "a log in kW? (power_w is in W)" in text, text
        assert "no model.json written" in text and not (w / "model.json").exists()


@pytest.mark.parametrize("power", [1e308, 1e20])
def test_an_absurd_power_in_the_log_is_named(w, power):
    def one(p):
        p = p.copy()
        p[150] = power
        return p

    res = run("fit", edited(w, "huge.csv", "power_w", one), "--layers", "100:300", "--work", w)
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert f"column power_w, line 152 (part inverted_pyramid, layer 151): {power:g} W is above 20000 W" in said(res)


def test_a_model_json_with_a_negative_conductance_is_refused_at_load(w):
    res = run("fit", w / "log.csv", "--layers", "100:300", "--family", "best", "--work", w, "--json")
    assert res.exit_code == 0, res.output
    model = json.loads((w / "model.json").read_text())
    lo, hi = model["fit_area_m2"]
    assert 0 < lo < hi
    try:
        bad = {**model, "family": "constant", "selected": "constant",
               "model": {"kind": "constant", "gamma": -0.0043, "units": {"gamma": "W/K"}}}
        (w / "model.json").write_text(json.dumps(bad))
        for args in (["predict", "--t-ref", "620C"], ["optimize", "--t-ref", "620C"]):
            res = run(*args, "--work", w)
            assert res.exit_code == 2, res.output
            assert "model.json: the constant model (gamma = -0.0043 W/K) gives G = -0.0043 W/K" in said(res)
        # An area model that turns negative inside the layers it was fitted on
        bad["model"] = {"kind": "area", "alpha": -2 * lo * 1e-3, "beta": 1e-3}
        (w / "model.json").write_text(json.dumps(bad))
        res = run("predict", "--t-ref", "620C", "--work", w)
        assert res.exit_code == 2 and "a conductance must be > 0" in said(res)
    finally:
        (w / "model.json").unlink()


def test_a_build_log_with_a_byte_order_mark_is_read(w, tmp_path):
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + (w / "log.csv").read_bytes())
    plain = BuildLog.from_csv(w / "log.csv")
    got = BuildLog.from_csv(bom)
    assert got.parts == plain.parts and np.array_equal(got.power_w, plain.power_w)
    table = tmp_path / "layers.csv"
    table.write_bytes(b"\xef\xbb\xbf" + (w / "layers.csv").read_bytes())
    assert LayerTable.from_csv(table).parts == LayerTable.from_csv(w / "layers.csv").parts


def test_layers_the_fit_cannot_serve_are_said_and_bounded(w):
    """Row 8: an area model alpha / A + beta with alpha < 0, fitted on 100..480 mm^2 layers, has G <= 0
    on the pyramid's thin first layers (16..60 mm^2); G = 0 there left only convection (an ILT of
    4610 K). Now their G is bounded by the fitted layers' least G per m^2, and predict says so."""
    import csv

    res = run("fit", w / "log.csv", "--layers", "100:300", "--family", "best", "--work", w)
    assert res.exit_code == 0, res.output
    model = json.loads((w / "model.json").read_text())
    try:
        lo, hi = 1e-4, 4.8e-4
        bad = {**model, "family": "area", "selected": "area", "fit_area_m2": [lo, hi],
               "model": {"kind": "area", "alpha": -5e-7, "beta": 1.5e-2}}  # G(16 mm^2) = -0.016 W/K
        (w / "model.json").write_text(json.dumps(bad))
        res = run("predict", "--t-ref", "620C", "--work", w, "--json")
        assert res.exit_code == 0, res.output
        s = json.loads(res.stdout)
        assert s["unserved_layers"] > 0 and s["unserved_first"][0]["layer"] == 1
        with open(w / "prediction.csv") as fh:
            rows = list(csv.DictReader(fh))
        g = np.array([float(r["g_w_per_k"]) for r in rows])
        ilt = np.array([float(r["ilt_k"]) for r in rows])
        assert np.all(g > 0) and ilt.max() < 1500.0
        assert "(fitted on 100..480 mm^2); used G = " in rows[0]["note"]
        res = run("predict", "--t-ref", "620C", "--work", w)
        assert "layers lie outside the areas the fit can serve (first: inverted_pyramid 1" in said(res)
    finally:
        (w / "model.json").unlink()
