"""The build-log format: round trip and one clear error per kind of bad log."""

from __future__ import annotations

import numpy as np
import pytest

from planner.artefacts.buildlog import BuildLog
from planner.errors import PlannerError
from planner.thermal.loggeometry import log_geometry
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel
from planner.thermal.predict import simulated_log
from planner.thermal.synthetic import square_layer_table, totem_table

MAT = ThermalConstants()

GOOD = """part,layer,power_w,idt_s,ilt_k,pre_idt_k,mode
A,1,150,0,473.15,,heating
A,2,150,0,480.2,480.2,heating
A,3,145,12.5,495.0,520.4,cooling
A,4,140,0,500.1,,cooling
"""


def write(tmp_path, text, name="log.csv"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def rows(n=5, part="A", ilt=900.0):
    return [f"{part},{k},150,0,{ilt + k}" for k in range(1, n + 1)]


def log_text(lines, header="part,layer,power_w,idt_s,ilt_k"):
    return "\n".join([header, *lines]) + "\n"


def test_read_good_log(tmp_path):
    log = BuildLog.from_csv(write(tmp_path, GOOD))
    assert len(log) == 4 and log.parts == ["A"]
    assert log.layer.tolist() == [1, 2, 3, 4]
    assert log.idt_s[2] == 12.5 and log.power_w[3] == 140.0
    assert np.isnan(log.pre_idt_k[0]) and log.pre_idt_k[2] == 520.4  # empty = not measured
    assert log.mode.tolist() == ["heating", "heating", "cooling", "cooling"]
    assert log.exposure_s is None


def test_round_trip_through_csv_is_exact(tmp_path):
    table = totem_table(300)
    log = simulated_log(table, ConductanceModel.area(2e-8, 2.5e-3), MAT, idt_s=15.0, noise_k=0.75)
    again = BuildLog.from_csv(write(tmp_path, log.to_csv_text()))
    for name in ("layer", "power_w", "idt_s", "ilt_k", "exposure_s", "pre_idt_k"):
        np.testing.assert_array_equal(getattr(again, name), getattr(log, name))
    assert again.part.tolist() == log.part.tolist() and again.mode.tolist() == log.mode.tolist()


def test_interleaved_parts_are_sorted(tmp_path):
    lines = []
    for k in (1, 2, 3):
        lines += [f"B,{k},150,0,{800 + k}", f"A,{k},150,0,{900 + k}"]
    log = BuildLog.from_csv(write(tmp_path, log_text(lines)))
    assert log.parts == ["B", "A"]
    assert log.of_part("A").ilt_k.tolist() == [901, 902, 903]
    with pytest.raises(PlannerError, match="no part 'C'"):
        log.of_part("C")


def test_exposure_from_the_log_or_the_table():
    table = square_layer_table(np.full(3, 100.0), part="A")
    base = dict(part="A", layer=[1, 2, 3], power_w=150.0, idt_s=0.0, ilt_k=[900.0, 901.0, 902.0])
    geo = log_geometry(BuildLog.from_arrays(**base), table)
    np.testing.assert_array_equal(geo.exposure_s, table.exposure_s)
    np.testing.assert_allclose(geo.area_m2, 1e-4)
    geo = log_geometry(BuildLog.from_arrays(**base, exposure_s=[1.0, 2.0, 3.0]), table)
    assert geo.exposure_s.tolist() == [1.0, 2.0, 3.0]


# ---- one clear line per error ----------------------------------------------------------------


def error_of(tmp_path, text, **kw):
    p = write(tmp_path, text)
    with pytest.raises(PlannerError) as exc:
        BuildLog.from_csv(p, **kw)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(str(p))
    return msg


def test_missing_file(tmp_path):
    with pytest.raises(PlannerError, match=r"nolog\.csv: build log not found"):
        BuildLog.from_csv(tmp_path / "nolog.csv")


def test_empty_and_header_only(tmp_path):
    assert "empty build log" in error_of(tmp_path, "")
    assert "header but no rows" in error_of(tmp_path, "part,layer,power_w,idt_s,ilt_k\n")


def test_missing_columns(tmp_path):
    msg = error_of(tmp_path, log_text(["A,1,150,900"], header="part,layer,power_w,ilt_k"))
    assert "missing column(s) idt_s" in msg
    msg = error_of(tmp_path, log_text(["A,1,150,0,900"], header="part,layer,power_w,idt_s,ILT_K"))
    assert "missing column(s) ilt_k" in msg and "case-sensitive" in msg
    msg = error_of(tmp_path, log_text(["A,1,150,0,627"], header="part,layer,power_w,idt_s,ilt_c"))
    assert "kelvin" in msg


def test_gap_in_layers(tmp_path):
    lines = rows(6)
    del lines[3]  # layer 4
    msg = error_of(tmp_path, log_text(lines))
    assert "part A: layer 4 missing (layers jump from 3 to 5)" in msg
    lines = rows(9)
    del lines[3:6]
    assert "layers 4..6 missing" in error_of(tmp_path, log_text(lines))


def test_repeated_layer(tmp_path):
    lines = rows(4)
    lines.insert(2, "A,2,150,0,905")
    msg = error_of(tmp_path, log_text(lines))
    assert "part A: layer 2 appears more than once (lines 3 and 4)" in msg


def test_nan_and_non_numeric(tmp_path):
    lines = rows(4)
    lines[2] = "A,3,150,0,nan"
    msg = error_of(tmp_path, log_text(lines))
    assert "column ilt_k, line 4 (part A): 'nan' is not a finite number (leave the cell empty" in msg
    lines[2] = "A,3,15O,0,903"
    msg = error_of(tmp_path, log_text(lines))
    assert "column power_w, line 4 (part A): '15O' is not a number" in msg
    lines[2] = "A,3,150,,903"
    assert "column idt_s, line 4 (part A): empty" in error_of(tmp_path, log_text(lines))
    lines[2] = "A,3.5,150,0,903"
    assert "column layer, line 4" in error_of(tmp_path, log_text(lines))


def test_short_row(tmp_path):
    assert "line 3: 4 fields, the header has 5" in error_of(tmp_path, log_text(["A,1,150,0,900", "A,2,150,0"]))


def test_celsius_columns(tmp_path):
    # A whole build in Celsius: the median is below 273.15.
    lines = [f"A,{k},150,0,{150 + k}" for k in range(1, 50)]
    msg = error_of(tmp_path, log_text(lines))
    assert "column ilt_k looks like Celsius (median" in msg and "add 273.15" in msg
    # Celsius on a heated plate: 200 C .. 650 C is "plausible kelvin" except that it starts
    # colder than the chamber.
    lines = [f"A,{k},150,0,{200 + 2 * k}" for k in range(1, 226)]
    msg = error_of(tmp_path, log_text(lines))
    assert "looks like Celsius (minimum 202.0 at line 2 (part A, layer 1)" in msg
    # The pre-dwell column is checked too.
    lines = [f"A,{k},150,0,{900 + k},{600 + k}" for k in range(1, 5)]
    lines[1] = "A,2,150,0,902,250"
    msg = error_of(tmp_path, log_text(lines, header="part,layer,power_w,idt_s,ilt_k,pre_idt_k"))
    assert "column pre_idt_k looks like Celsius" in msg
    # With a cold chamber configured, a cold log is accepted.
    cold = [f"A,{k},150,0,{280 + k}" for k in range(1, 5)]
    log = BuildLog.from_csv(write(tmp_path, log_text(cold)), ambient_k=275.0)
    assert len(log) == 4


def test_negative_dwell_and_power(tmp_path):
    lines = rows(4)
    lines[1] = "A,2,150,-3,902"
    msg = error_of(tmp_path, log_text(lines))
    assert "column idt_s, line 3 (part A, layer 2): -3 is negative" in msg
    lines[1] = "A,2,-150,0,902"
    assert "column power_w, line 3 (part A, layer 2): -150 is negative" in error_of(tmp_path, log_text(lines))
    lines[1] = "A,2,150,0,-5"
    assert "column ilt_k, line 3 (part A, layer 2): -5 is negative" in error_of(tmp_path, log_text(lines))


def test_negative_exposure_and_empty_part(tmp_path):
    lines = [f"A,{k},150,0,{900 + k},1.5" for k in range(1, 4)]
    lines[0] = "A,1,150,0,901,-1.5"
    msg = error_of(tmp_path, log_text(lines, header="part,layer,power_w,idt_s,ilt_k,exposure_s"))
    assert "column exposure_s, line 2 (part A, layer 1): -1.5 is negative" in msg
    assert "empty part id" in error_of(tmp_path, log_text([",1,150,0,900"]))


def test_from_arrays_validates_too():
    with pytest.raises(PlannerError, match=r"row 1 \(part A, layer 2\)"):
        BuildLog.from_arrays("A", [1, 2, 3], 150.0, [0.0, -1.0, 0.0], [900.0, 901.0, 902.0], source="sim")
    with pytest.raises(PlannerError, match="layer 2 missing"):
        BuildLog.from_arrays("A", [1, 3], 150.0, 0.0, [900.0, 901.0], source="sim")


def test_empty_ilt_means_not_measured(tmp_path):
    from planner.artefacts.buildlog import BuildLog

    lines = rows(4)
    lines[0] = "A,1,150,0,"
    p = tmp_path / "log.csv"
    p.write_text(log_text(lines))
    log = BuildLog.from_csv(p)
    assert np.isnan(log.ilt_k[0]) and np.isfinite(log.ilt_k[1:]).all()
