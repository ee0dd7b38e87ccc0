"""[virtual] and [camera] values inside the types' old bounds that no machine has (issue 18 row 6,
the remainder; the refusals themselves are cases of tests/test_config_physical.py): each took a run
for ever, ended in a traceback or gave a silently different build."""

import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import config_from_dict
from planner.config.virtual import VirtualParams, steps_per_minute

runner = CliRunner()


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


def test_planner_run_refuses_a_step_that_never_grows_at_once(sliced_pyramid):
    w = sliced_pyramid("steps")
    (w / "config.toml").write_text("[virtual]\nfirst_step_s = 1e-4\nstep_growth = 1.0\n")
    res = runner.invoke(app, ["run", "--closed-loop", "--work", str(w)])
    assert res.exit_code == 2, res.output
    lines = [s for s in res.output.splitlines() if s.startswith("planner: ")]
    assert len(lines) == 1 and "config.toml: virtual.first_step_s = 0.0001" in lines[0], res.output
    assert not (w / "runs").exists() or not any((w / "runs").iterdir())
