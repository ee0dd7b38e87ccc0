import tomllib

import pytest

from planner.config import Config, config_from_dict, read_config, to_toml
from planner.errors import PlannerError
from planner.units import parse_layer_range, parse_t_ref, parse_temperature


def test_defaults_are_the_papers():
    cfg = Config()
    assert cfg.process.layer_thickness_mm == 0.03
    assert cfg.process.hatch_spacing_mm == 0.1
    assert (cfg.process.power_min_w, cfg.process.power_nominal_w, cfg.process.power_max_w) == (140, 150, 200)
    assert cfg.process.scan_speed_mm_per_s == 800
    assert cfg.machine.recoat_s == 10.5 and cfg.machine.snapshot_s == 0.8
    assert cfg.material.plate_temperature_k == 473.15


@pytest.mark.parametrize(
    "data, words",
    [
        ({"process": {"power_min_w": 210.0}}, ["process.power_min_w = 210", "process.power_max_w = 200"]),
        ({"process": {"scan_speed_mm_per_s": 0}}, ["process.scan_speed_mm_per_s = 0", "[1.0, 20000.0]"]),
        ({"process": {"layer_thickness_mm": -0.03}}, ["process.layer_thickness_mm = -0.03", "(0.0, 1.0]"]),
        ({"process": {"hatch_spacing": 0.1}}, ["unknown key process.hatch_spacing"]),
        ({"lasers": {}}, ["unknown section [lasers]"]),
        ({"process": {"contour_passes": 1.5}}, ["process.contour_passes = 1.5", "whole number"]),
        ({"process": {"power_nominal_w": "150"}}, ["expected a number"]),
        ({"material": {"absorptivity": 1.2}}, ["material.absorptivity = 1.2"]),
        ({"process": {"power_nominal_w": 139.0}}, ["power_nominal_w = 139", "outside the window"]),
        # no upper bound: a closed-loop run with an unreachable T_ref held a layer for 1e12 s (for ever)
        ({"machine": {"max_idt_s": 1e12}}, ["machine.max_idt_s = 1000000000000.0 is outside the allowed range "
                                            "(0.0, 3600.0]: 0 would allow no dwell, and no layer needs more than "
                                            "an hour to cool to the plate (a typo?)"]),
        ({"machine": {"max_idt_s": 0}}, ["machine.max_idt_s = 0.0", "(0.0, 3600.0]"]),
        ({"machine": {"max_idt_s": float("inf")}}, ["machine.max_idt_s = inf: expected a finite number"]),
        # a 1 ns camera cycle made a cooling dwell take 6e11 snapshots
        ({"machine": {"snapshot_s": 1e-9}}, ["machine.snapshot_s = 1e-09", "[0.01, 60.0]", "a thermal camera cycles"]),
        ({"machine": {"recoat_s": 1e9}}, ["machine.recoat_s = 1000000000.0", "[0.0, 3600.0]"]),
        ({"machine": {"controller_pause_s": 1e9}}, ["machine.controller_pause_s", "[0.0, 3600.0]"]),
        ({"machine": {"plate_size_mm": 1e-300}}, ["machine.plate_size_mm = 1e-300", "[1.0, 5000.0]"]),
        # tiny or huge physical constants passed and fitted nonsense (or overflowed) later
        ({"material": {"element_height_m": 1e-300}}, [
            "material.element_height_m = 1e-300 is outside the allowed range [1e-06, 0.1]: the lumped top element "
            "is a few layers to a few mm deep (the key is in metres)"]),
        ({"material": {"element_height_m": 0.6}}, ["material.element_height_m = 0.6", "[1e-06, 0.1]"]),
        ({"material": {"specific_heat_j_per_kg_k": 1e300}}, ["material.specific_heat_j_per_kg_k", "[50.0, 5000.0]"]),
        ({"material": {"density_kg_per_m3": 1e-300}}, ["material.density_kg_per_m3", "[500.0, 25000.0]"]),
        ({"material": {"convection_w_per_m2_k": 1e300}}, ["material.convection_w_per_m2_k", "[0.0, 1000.0]"]),
        ({"material": {"plate_temperature_k": 1e-300}}, [
            "material.plate_temperature_k = 1e-300 is outside the allowed range [273.15, 2000.0]: a build's "
            "temperatures lie between 0 C and 2000 K (above the melting range of LPBF alloys)"]),
        ({"material": {"ambient_temperature_k": 1e6}}, ["material.ambient_temperature_k", "[273.15, 2000.0]"]),
        ({"optimize": {"t_ref_k": 3273.15}}, ["optimize.t_ref_k = 3273.15", "[273.15, 2000.0]"]),
        # a hatch spacing of 1e-300 mm wrote NaN hatch lengths into layers.csv
        ({"process": {"hatch_spacing_mm": 1e-300}}, ["process.hatch_spacing_mm = 1e-300", "[0.001, 10.0]"]),
        ({"process": {"power_max_w": 1e300}}, ["process.power_max_w = 1e+300", "(0.0, 20000.0]"]),
        ({"supports": {"gap_mm": 1e-300}}, ["supports.gap_mm = 1e-300", "[0.01, 50.0]"]),
        ({"supports": {"wall_mm": 1e-300}}, ["supports.wall_mm = 1e-300", "[0.01, 10.0]"]),
    ],
)
def test_bad_values_name_key_value_and_range(data, words):
    with pytest.raises(PlannerError) as err:
        config_from_dict(data, source="cfg.toml")
    msg = str(err.value)
    assert msg.startswith("cfg.toml: ")
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_machine_timings_of_real_machines_pass():
    cfg = config_from_dict({"machine": {"max_idt_s": 3600.0, "recoat_s": 30.0, "snapshot_s": 0.04,
                                        "controller_pause_s": 0.0, "plate_size_mm": 800.0}})
    assert cfg.machine.max_idt_s == 3600.0 and cfg.machine.snapshot_s == 0.04


@pytest.mark.parametrize("material, process", [
    # 316L at 10 um layers, a 5 mm element, argon flow
    ({"specific_heat_j_per_kg_k": 500.0, "density_kg_per_m3": 7900.0, "element_height_m": 0.005,
      "convection_w_per_m2_k": 100.0}, {"layer_thickness_mm": 0.01, "hatch_spacing_mm": 0.02}),
    # AlSi10Mg on a 200 C plate, 200 um layers
    ({"specific_heat_j_per_kg_k": 900.0, "density_kg_per_m3": 2670.0, "element_height_m": 0.002},
     {"layer_thickness_mm": 0.2, "hatch_spacing_mm": 0.5, "power_max_w": 1000.0, "power_nominal_w": 370.0}),
    # tungsten on a plate heated to 1000 C, a one-layer element
    ({"specific_heat_j_per_kg_k": 134.0, "density_kg_per_m3": 19300.0, "element_height_m": 3e-5,
      "plate_temperature_k": 1273.15, "initial_temperature_k": 1273.15, "convection_w_per_m2_k": 0.0},
     {"layer_thickness_mm": 0.03}),
])
def test_realistic_lpbf_values_pass(material, process):
    cfg = config_from_dict({"material": material, "process": process})
    assert cfg.material.element_height_m == material["element_height_m"]


def test_bad_machine_number_in_a_config_file_is_one_line_cli_error(tmp_path):
    from typer.testing import CliRunner

    from planner.cli import app

    p = tmp_path / "planner.toml"
    p.write_text("[machine]\nmax_idt_s = 1e12\n")
    res = CliRunner().invoke(app, ["config", "show", "--config", str(p)])
    assert res.exit_code == 2
    assert res.output.strip() == (f"planner: {p}: machine.max_idt_s = 1000000000000.0 is outside the allowed range "
                                  "(0.0, 3600.0]: 0 would allow no dwell, and no layer needs more than an hour to "
                                  "cool to the plate (a typo?)")


def test_template_parses_back_to_defaults(tmp_path):
    text = to_toml(Config(), commented=True)
    assert text.count("# ") > 20
    assert config_from_dict(tomllib.loads(text)).to_dict() == Config().to_dict()
    p = tmp_path / "c.toml"
    p.write_text("[process]\nscan_speed_mm_per_s = 1000\n")
    assert read_config(p).process.scan_speed_mm_per_s == 1000.0


def test_broken_toml_is_one_line(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[process\n")
    with pytest.raises(PlannerError, match="not valid TOML"):
        read_config(p)


@pytest.mark.parametrize("text, kelvin", [("650C", 923.15), ("923.15K", 923.15), ("620 °C", 893.15), ("0C", 273.15)])
def test_temperatures_need_a_unit(text, kelvin):
    assert parse_temperature(text) == pytest.approx(kelvin)


@pytest.mark.parametrize("text", ["650", "650F", "", "-300C", "abc"])
def test_bad_temperatures(text):
    with pytest.raises(PlannerError):
        parse_temperature(text, "--t-ref")


@pytest.mark.parametrize("text, kelvin", [("650C", 923.15), ("0C", 273.15), ("2000K", 2000.0), ("1726.85C", 2000.0)])
def test_sensible_reference_temperatures_pass(text, kelvin):
    assert parse_t_ref(text) == pytest.approx(kelvin)


@pytest.mark.parametrize("text, message", [
    # 3000C was planned for, 0.0001K predicted a 56 h build
    ("3000C", "--t-ref = '3000C': 3273.15 K is above the melting range of LPBF alloys; "
              "expected a reference ILT in [273.15, 2000] K (0 to 1726.85 °C)"),
    ("2001K", "2001 K is above the melting range"),
    ("100K", "--t-ref = '100K': 100 K is colder than the chamber and the plate; expected a reference ILT in"),
    ("0K", "--t-ref = '0K' is below absolute zero"),
])
def test_absurd_reference_temperatures_are_refused(text, message):
    with pytest.raises(PlannerError) as err:
        parse_t_ref(text)
    assert message in str(err.value)


def test_layer_range():
    assert parse_layer_range("100:300") == (100, 300)
    for bad in ["300:100", "0:5", "a:b", "100"]:
        with pytest.raises(PlannerError):
            parse_layer_range(bad)


def test_camera_and_virtual_sections(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[camera]\nnoise_k = 1.5\n[virtual]\nabsorptivity = 0.5\n")
    cfg = read_config(p)
    assert cfg.camera.noise_k == 1.5 and cfg.virtual.absorptivity == 0.5
    p.write_text("[virtual]\nabsorptivity = 1.5\n")
    with pytest.raises(PlannerError, match=r"virtual.absorptivity = 1.5"):
        read_config(p)
    p.write_text("[camera]\nnoise = 1\n")
    with pytest.raises(PlannerError, match="unknown key camera.noise"):
        read_config(p)
