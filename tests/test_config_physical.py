"""Config values physical machines never leave (issue 18, row 6): each refused in one line naming the
key, instead of a run at full CPU for an hour, a NaN or a 149 GiB allocation."""

import pytest

from planner.config import config_from_dict
from planner.errors import PlannerError


@pytest.mark.parametrize("section, values, words", [
    ("process", {"scan_speed_mm_per_s": 1e-300}, ["process.scan_speed_mm_per_s = 1e-300", "[1.0, 20000.0]"]),
    ("process", {"scan_speed_mm_per_s": 1e300}, ["process.scan_speed_mm_per_s = 1e+300", "10..15000 mm/s"]),
    ("virtual", {"first_step_s": 1e-9, "max_step_s": 1e-9}, ["virtual.first_step_s = 1e-09", "1e-4..60 s"]),
    ("virtual", {"plate_temperature_k": 1e30}, ["virtual.plate_temperature_k = 1e+30", "[273.15, 2000] K"]),
    ("camera", {"width_px": 100000, "height_px": 100000}, ["camera.width_px = 100000", "16384"]),
    ("camera", {"width_px": 8000, "height_px": 8000}, ["8000 x 8000: 244 MiB a frame", "16777216 pixels"]),
    # the rest of the row: inside the keys' old bounds, each ran for ever, raised a traceback or
    # built something else at rc 0 (more in tests/test_config_physical_virtual.py)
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
    # the synthetic camera's noise bank: 4.1 GiB
    ("camera", {"width_px": 4096, "height_px": 4096, "noise_bank_frames": 64},
     ["camera.noise_bank_frames = 64 with 4096 x 4096 px frames", "4.1 GiB (at most 1 GiB)"]),
])
def test_values_outside_what_machines_do_are_refused_in_one_line(section, values, words):
    with pytest.raises(PlannerError) as err:
        config_from_dict({section: values}, source="cfg.toml")
    msg = err.value.message
    assert "\n" not in msg and msg.startswith("cfg.toml: "), msg
    for w in words:
        assert w in msg, msg


def test_what_real_machines_do_passes():
    cfg = config_from_dict({"process": {"scan_speed_mm_per_s": 7000.0},
                            "camera": {"width_px": 1280, "height_px": 1024},
                            "virtual": {"first_step_s": 0.001, "max_step_s": 0.05, "plate_temperature_k": 773.15}})
    assert cfg.camera.width_px == 1280 and cfg.virtual.max_step_s == 0.05
