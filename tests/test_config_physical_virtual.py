"""[virtual] and [camera] values inside the types' old bounds that no machine has (issue 18 row 6,
the remainder): each took a run for ever, ended in a traceback or gave a silently different
build, and is now refused in one line naming the key."""

import shutil

import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import config_from_dict
from planner.errors import PlannerError
from planner.runtime.virtual.params import VirtualParams, steps_per_minute

runner = CliRunner()


@pytest.mark.parametrize("section, values, words", [
    # a step that never grows: 187,000 steps a layer, 7.6 s each, the pyramid's run most of an hour
    ("virtual", {"first_step_s": 1e-4, "step_growth": 1.0},
     ["virtual.step_growth = 1.0", "600,000 steps to simulate one minute", "at most 100,000"]),
    # every step retried down to 1e-7 s: no layer in a minute
    ("virtual", {"max_change_k": 1e-9}, ["virtual.max_change_k = 1e-09", "[1.0, 10000.0]", "never ends"]),
    # a NaN surface temperature (ValueError traceback)
    ("virtual", {"specific_heat_j_per_kg_k": 1e-300}, ["virtual.specific_heat_j_per_kg_k = 1e-300", "J/(kg K)"]),
    # OverflowError traceback
    ("virtual", {"convection_w_per_m2_k": 1e300}, ["virtual.convection_w_per_m2_k = 1e+300", "[0.0, 1000.0]"]),
    # "conduction matrix not positive definite", naming no key
    ("virtual", {"density_kg_per_m3": 1e-300}, ["virtual.density_kg_per_m3 = 1e-300", "kg/m^3"]),
    ("virtual", {"conductivity_w_per_m_k": 1e300}, ["virtual.conductivity_w_per_m_k = 1e+300", "W/(m K)"]),
    # rc 0: no dwell, 191.9 kJ instead of 142.2 (the part lost all its heat sideways)
    ("virtual", {"powder_loss_length_m": 1e-300}, ["virtual.powder_loss_length_m = 1e-300", "in metres"]),
    # rc 0: 61 min of dwell instead of 8.7 (a plate that takes no heat)
    ("virtual", {"plate_spreading_factor": 1e300}, ["virtual.plate_spreading_factor = 1e+300"]),
    # the synthetic camera's noise bank: 4.3 GiB
    ("camera", {"width_px": 4096, "height_px": 4096, "noise_bank_frames": 64},
     ["camera.noise_bank_frames = 64 with 4096 x 4096 px frames", "4.1 GiB (at most 1 GiB)"]),
])
def test_values_no_machine_has_are_refused_in_one_line(section, values, words):
    with pytest.raises(PlannerError) as err:
        config_from_dict({section: values}, source="cfg.toml")
    msg = err.value.message
    assert "\n" not in msg and msg.startswith("cfg.toml: "), msg
    for w in words:
        assert w in msg, msg


def test_what_real_machines_and_fine_numerics_do_passes():
    cfg = config_from_dict({"virtual": {"first_step_s": 1e-4, "max_step_s": 1e-3, "density_kg_per_m3": 4430.0,
                                        "conductivity_w_per_m_k": 6.7, "plate_spreading_factor": 0.0},
                            "camera": {"width_px": 4096, "height_px": 4096}})
    assert cfg.virtual.max_step_s == 1e-3 and cfg.camera.noise_bank_frames == 4
    # the tests' idealised physics (a bar with no losses) is built directly, not from a config
    assert VirtualParams(powder_loss_length_m=1e30, plate_conductivity_w_per_m_k=1e30).powder_loss_length_m == 1e30


def test_steps_per_minute():
    assert steps_per_minute(0.05, 2.5, 1.0) == pytest.approx(62.6, abs=0.1)  # the defaults
    assert steps_per_minute(1e-4, 1.0, 1.0) == pytest.approx(600_000)
    assert steps_per_minute(1e-3, 2.0, 1e-3) == pytest.approx(60_000)
    n = steps_per_minute(1e-3, 1.5, 100.0)  # still growing after a minute: the geometric sum
    assert 1e-3 * (1.5 ** n - 1) / 0.5 == pytest.approx(60.0)


def test_planner_run_refuses_a_step_that_never_grows_at_once(tmp_path, examples_dir):
    w = tmp_path / "w"
    res = runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)])
    assert res.exit_code == 0, res.output
    (w / "config.toml").write_text("[virtual]\nfirst_step_s = 1e-4\nstep_growth = 1.0\n")
    res = runner.invoke(app, ["run", "--closed-loop", "--work", str(w)])
    assert res.exit_code == 2, res.output
    lines = [s for s in res.output.splitlines() if s.startswith("planner: ")]
    assert len(lines) == 1 and "config.toml: virtual.first_step_s = 0.0001" in lines[0], res.output
    assert not (w / "runs").exists() or not any((w / "runs").iterdir())
