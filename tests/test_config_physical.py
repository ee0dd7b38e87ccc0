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
