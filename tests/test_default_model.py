"""The shipped default model is the output of the calibration build (issue 3 item 5, issue 5 item 6).

Reruns ``python -m planner.tools.make_default_model`` (the totem at 150 W with a static 15 s
dwell on the virtual machine, camera in the loop, ``planner fit --layers 100:300``) in a
temporary workspace, once per module (~7 s), and compares it with
planner/thermal/default_model.json the way ``--check`` does. docs/calibration.md.
"""

from __future__ import annotations

import json

import pytest

from planner.config import Config
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel
from planner.thermal.modelfile import DEFAULT_MODEL, read_model
from planner.tools import make_default_model as mdm

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    return mdm.build(tmp_path_factory.mktemp("calibration"))


@pytest.fixture(scope="module")
def shipped():
    return json.loads(DEFAULT_MODEL.read_text(encoding="utf-8"))


def test_shipped_file_is_the_output_of_a_rerun(fresh, shipped):
    # every number within 1e-6 relative, everything else equal (what --check reports)
    assert mdm.check(DEFAULT_MODEL, fresh) == []
    for key, value in fresh["model"].items():
        if isinstance(value, float):
            assert shipped["model"][key] == pytest.approx(value, rel=1e-6, abs=0.0)


def test_the_check_sees_a_stale_file(fresh, tmp_path):
    stale = json.loads(json.dumps(fresh))
    key = "gamma" if stale["model"]["kind"] == "constant" else "beta"
    stale["model"][key] *= 1.0 + 1e-5
    stale["calibration_build"]["virtual_params"]["absorptivity"] = 0.5
    path = tmp_path / "stale.json"
    path.write_text(json.dumps(stale))
    diffs = mdm.check(path, fresh)
    assert any(d.startswith(f"model.{key}:") for d in diffs)
    assert any("virtual_params.absorptivity" in d for d in diffs)


def test_the_default_model_says_how_it_was_made(shipped):
    assert shipped["provisional"] is False
    assert mdm.COMMAND in shipped["how_made"] and "static-idt 15" in shipped["how_made"]
    assert "--layers 100:300" in shipped["how_made"]
    assert shipped["fit_layers"] == [100, 300]
    build = shipped["calibration_build"]
    assert (build["mode"], build["static_idt_s"], build["power_w"], build["seed"]) == ("static-idt", 15.0, 150.0, 0)
    assert build["virtual_params"] == Config().virtual.to_dict()
    # the selected fit is the model, and the file loads as a model with the built-in constants
    sel = shipped["fits"][shipped["selected"]]
    model = ConductanceModel.from_json_dict(shipped)
    for key, value in model.params.items():
        assert sel[key] == value
    assert read_model(DEFAULT_MODEL).provisional is False
    assert ThermalConstants.from_json_dict(shipped["constants"]) == ThermalConstants.from_config(Config())
    for kind in ("constant", "area", "linear"):
        f = shipped["fits"][kind]
        assert f["converged"] and f["mape_pct"] > 0 and f["mape_in_pct"] > 0 and f["mape_out_pct"] > 0
    assert shipped["acceptance"]["met"] == (shipped["acceptance"]["selected_mape_pct"] < 3.0)


def test_the_fit_predicts_the_calibration_build_within_3_percent(fresh):
    """Issue 5: the model fitted on layers 100..300 predicts the whole build within 3 % (MAPE,
    kelvin, forward from layer 100). It is the linear fit G = beta + kappa A that does; the
    paper's two families do not on this machine (docs/calibration.md)."""
    sel = fresh["fits"][fresh["selected"]]
    assert sel["mape_pct"] < 3.0 and fresh["acceptance"]["met"]
    assert fresh["selected"] == "linear"
    assert fresh["fits"]["area"]["mape_pct"] > 3.0 and fresh["fits"]["constant"]["mape_pct"] > 3.0
