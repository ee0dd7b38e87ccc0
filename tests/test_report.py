"""`planner report` and `planner study supports`: the tables hold what the journals hold, every
figure is written with its panels, the page embeds every PNG, errors are one line.

Small builds keep this quick: the inverted pyramid sliced at 60 um (167 layers), controller
buffer 50 layers, T_ref 620 C (config.toml in the workspace).
"""

import base64
import json
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from planner.cli import app
from planner.report.runs import CONVERGING, DIVERGING, sections
from planner.runtime.journal import Journal

CONFIG = """
[process]
layer_thickness_mm = 0.06

[controller]
buffer_layers = 50

[optimize]
buffer_layers = 50
t_ref_k = 893.15
"""
T_REF_K = 893.15
RUN_PANELS = ["power", "dwell", "ilt", "area", "energy"]


def cli(*args):
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return res


def cli_json(*args):
    out = cli(*args, "--json").stdout.strip().splitlines()
    return json.loads(out[-1])


@pytest.fixture(scope="module")
def work(tmp_path_factory, examples_dir):
    """Four runs of the pyramid (uncontrolled, 15 s dwell, closed loop, open loop on a plan) and a fit."""
    w = tmp_path_factory.mktemp("report")
    (w / "config.toml").write_text(CONFIG)
    cli("slice", examples_dir / "inverted_pyramid.stl", "--work", w)
    cli("run", "--uncontrolled", "--id", "a-uncontrolled", "--work", w)
    cli("run", "--static-idt", "15", "--id", "b-static15", "--work", w)
    cli("run", "--closed-loop", "--id", "c-switched", "--work", w)
    cli("optimize", "--work", w)
    cli("run", "--open-loop", "--id", "d-openloop", "--work", w)
    cli("export", "b-static15", "--work", w)
    cli("fit", w / "runs" / "b-static15" / "build_log.csv", "--layers", "20:90", "--work", w)
    return w


@pytest.fixture(scope="module")
def report(work):
    return cli_json("report", "--all", "--work", work)


def _recompute(journal_path, part):
    """The table's numbers straight from the journal, without run_metrics."""
    with Journal(journal_path) as j:
        meta, plate, pl = j.meta(), j.layers(), j.part_layers(part)
    t_ref = meta["t_ref_k"][part]
    within = np.abs(pl["ilt_k"] - t_ref) / t_ref <= 0.01  # NaN compares False
    return {
        "layers": len(plate["layer"]),
        "t_ref_k": t_ref,
        "layers_within_1pct": int(within.sum()),
        "rise_time_layers": int(pl["layer"][within][0]) if within.any() else None,
        "heating_layers": int(np.sum(pl["mode"] == "heating")),
        "cooling_layers": int(np.sum(pl["mode"] == "cooling")),
        "total_idt_min": float(np.sum(plate["idt_s"])) / 60,
        "energy_kj": float(np.sum(pl["energy_j"])) / 1000,
        "build_time_h": float(plate["t_end_s"][-1]) / 3600,
        "max_ilt_k": float(np.nanmax(pl["ilt_k"])),
    }


def _check_columns(cols, work):
    for c in cols:
        want = _recompute(work / c["journal"], c["part"])
        for key, value in want.items():
            if isinstance(value, int) or value is None:
                assert c[key] == value, (c["column"], key)
            else:
                assert c[key] == pytest.approx(value, rel=1e-12, abs=1e-12), (c["column"], key)


def _md_table(text):
    rows = [r.strip().strip("|").split("|") for r in text.splitlines() if r.startswith("|")]
    header = [h.strip() for h in rows[0]]
    return header, {r[0].strip(): [v.strip() for v in r[1:]] for r in rows[2:]}


def _expected_md(v):
    return {
        "T_ref [°C]": f"{v['t_ref_k'] - 273.15:.1f}",
        "layers run": str(v["layers"]),
        "within 1 % of T_ref [layers]": str(v["layers_within_1pct"]),
        "rise time [layers]": "not reached" if v["rise_time_layers"] is None else str(v["rise_time_layers"]),
        "heating mode [layers]": str(v["heating_layers"]),
        "cooling mode [layers]": str(v["cooling_layers"]),
        "total IDT [min]": f"{v['total_idt_min']:.2f}",
        "energy [kJ]": f"{v['energy_kj']:.1f}",
        "build time [h]": f"{v['build_time_h']:.2f}",
        "max ILT [°C]": f"{v['max_ilt_k'] - 273.15:.1f}",
    }


def test_metrics_json_equals_the_journals(work, report):
    table = json.loads((work / "report" / "metrics.json").read_text())
    assert [c["run"] for c in table["columns"]] == ["a-uncontrolled", "b-static15", "c-switched", "d-openloop"]
    assert table["columns"] == report["columns"]
    _check_columns(table["columns"], work)
    switched = table["columns"][2]
    assert switched["heating_layers"] > 0 and switched["cooling_layers"] > 0  # the table is not all zeros
    assert switched["layers_within_1pct"] > 0


def test_metrics_markdown_shows_the_journal_numbers(work, report):
    header, rows = _md_table((work / "report" / "metrics.md").read_text())
    assert header[1:] == [c["column"] for c in report["columns"]]
    for j, c in enumerate(report["columns"]):
        for label, text in _expected_md(_recompute(work / c["journal"], c["part"])).items():
            assert rows[label][j] == text, (c["column"], label)


def test_every_figure_is_written_with_its_panels(work, report):
    figs = {f["name"]: f for f in report["figures"]}
    assert set(figs) == {"run_a-uncontrolled", "run_b-static15", "run_c-switched", "run_d-openloop",
                         "compare", "plan", "fit"}
    for name in ("run_a-uncontrolled", "run_b-static15", "run_c-switched", "run_d-openloop"):
        assert figs[name]["panels"] == RUN_PANELS
    assert figs["compare"]["panels"] == ["power", "dwell", "ilt", "area"]
    assert figs["plan"]["panels"] == ["power", "dwell", "ilt", "area"]
    assert figs["fit"]["panels"] == ["g", "ilt", "dwell", "area"]
    for f in figs.values():
        with Image.open(f["path"]) as im:
            assert im.format == "PNG"
            assert im.size == (f["width_px"], f["height_px"])
            px = np.asarray(im.convert("L"))
        assert px.std() > 10  # something is drawn


def test_plan_and_fit_beside_the_runs(work, report):
    notes = " ".join(report["notes"])
    assert "no reported run was driven" not in notes  # d-openloop was driven by plan.csv
    model = json.loads((work / "model.json").read_text())
    fit = report["fit"]
    assert fit["mape_constant_pct"] == pytest.approx(model["constant"]["mape_pct"], rel=1e-9)
    assert fit["mape_area_pct"] == pytest.approx(model["area"]["mape_pct"], rel=1e-9)
    part = fit["parts"]["inverted_pyramid"]
    assert part["actual_run"] == "c-switched"
    with Journal(work / "runs" / "c-switched" / "journal.sqlite") as j:
        assert part["actual_idt_min"] == pytest.approx(float(np.sum(j.layers()["idt_s"])) / 60, rel=1e-12)
    assert set(part["predicted_idt_min"]) == {"constant", "area", "linear", "stack"}


def test_fit_view_draws_what_the_fit_computes(work, report):
    """The fit figure's curves (rebuilt without scipy) equal planner.thermal.fit's on the same log."""
    from planner.artefacts.buildlog import BuildLog
    from planner.artefacts.layers import LayerTable
    from planner.report.fitview import fit_view
    from planner.thermal.fit import fit_log
    from planner.thermal.modelfile import read_model

    mf = read_model(work / "model.json")
    log = BuildLog.from_csv(mf.data["source_log"])
    table = LayerTable.from_csv(mf.data["layer_table"])
    fit = fit_log(log, table, mf.constants, tuple(mf.data["fit_layers"]))
    view = fit_view(mf.data, log, table, mf.constants)
    np.testing.assert_allclose(view.g_identified_w_per_k, fit.g_identified_w_per_k, rtol=1e-12, equal_nan=True)
    for kind, pf in (("constant", fit.constant), ("area", fit.area)):
        np.testing.assert_allclose(view.fits[kind].ilt_pred_k, pf.ilt_pred_k, rtol=1e-9, equal_nan=True)
        assert view.fits[kind].mape_recomputed_pct == pytest.approx(mf.data[kind]["mape_pct"], rel=1e-9)
    assert not [n for n in report["notes"] if "recomputed" in n]


def test_html_embeds_every_png_and_nothing_else(work, report):
    html = (work / "report" / "report.html").read_text()
    for f in report["figures"]:
        data = base64.b64encode(open(f["path"], "rb").read()).decode("ascii")
        assert f'src="data:image/png;base64,{data}"' in html, f["name"]
    srcs = re.findall(r'(?:src|href)="([^"]*)"', html)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "<script" not in html and "<link" not in html
    for c in report["columns"]:
        assert f"<th>{c['column']}</th>" in html


def test_default_is_the_latest_run(work, tmp_path):
    summary = cli_json("report", "--work", work, "--out", tmp_path / "r")
    assert summary["runs"] == ["d-openloop"]
    assert [f["name"] for f in summary["figures"]] == ["run_d-openloop", "plan", "fit"]
    _check_columns(summary["columns"], work)


def test_named_runs_and_unknown_run(work, tmp_path):
    summary = cli_json("report", "c-switched", "a-uncontrolled", "--work", work, "--out", tmp_path / "r")
    assert summary["runs"] == ["c-switched", "a-uncontrolled"]
    res = CliRunner().invoke(app, ["report", "nope", "--work", str(work), "--out", str(tmp_path / "r2")])
    assert res.exit_code == 2
    assert "run 'nope': no journal" in res.output


def test_no_runs_is_one_clear_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "planner.cli", "report", "--work", str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("planner: ") and "no runs yet" in lines[0], proc.stderr
    assert not (tmp_path / "report").exists()


def test_totem_transitions(examples_dir, tmp_path):
    cli("slice", examples_dir / "totem.stl", "--work", tmp_path)
    from planner.artefacts.layers import LayerTable

    t = LayerTable.from_csv(tmp_path / "layers.csv")
    s = sections(t.layer, t.area_mm2)
    # three diverging sections and two converging ones (docs/domain.md, "Test geometries"), equal heights of ~6 mm
    assert s.kind == (DIVERGING, CONVERGING, DIVERGING, CONVERGING, DIVERGING)
    assert np.all(np.abs(s.transitions - np.array([334, 500, 667, 834])) <= 2)


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_sections_of_a_noisy_profile(noise):
    k = np.arange(1, 601)
    area = np.where(k < 200, 1.0 * k, np.where(k < 400, 400.0 - k, k - 400.0 + 200.0)) + 10
    rng = np.random.default_rng(1)
    s = sections(k, area + noise * rng.standard_normal(k.size))
    assert s.kind == (DIVERGING, CONVERGING, DIVERGING)
    assert np.all(np.abs(s.transitions - np.array([200, 400])) <= 3)
    assert sections(k, np.full(k.size, 5.0)).transitions.size == 0


def test_study_supports_end_to_end(tmp_path, examples_dir):
    (tmp_path / "config.toml").write_text(CONFIG)
    s = cli_json("study", "supports", examples_dir / "inverted_pyramid.stl", "--t-ref", "620C", "--work", tmp_path)
    base = tmp_path / "study-supports"
    for name in ("unsupported", "supported"):
        assert (base / name / "layers.csv").exists()
        assert (base / name / "config.toml").read_text() == CONFIG
    body = json.loads((base / "study.json").read_text())
    assert [c["column"] for c in body["columns"]] == ["unsupported", "supported"]
    assert body["columns"] == s["columns"]
    _check_columns(body["columns"], base)
    unsup, sup = body["columns"]
    assert sup["t_ref_k"] == unsup["t_ref_k"] == pytest.approx(T_REF_K)
    # the supports take laser energy (and the heat), as in the paper
    assert sup["energy_kj"] > unsup["energy_kj"]
    assert body["change_supported_vs_unsupported"]["energy_kj"]["difference"] == pytest.approx(
        sup["energy_kj"] - unsup["energy_kj"], rel=1e-12)
    with Journal(base / "supported" / "runs" / "closed-loop" / "journal.sqlite") as j:
        pl = j.part_layers("inverted_pyramid")
        assert np.any(pl["energy_j"] > pl["power_w"] * pl["exposure_s"] + 1e-9)
    assert "shipped" in " ".join(s["notes"]) or "heating model:" in " ".join(s["notes"])
    fig = s["figure"]
    assert fig["panels"] == [f"{k}:{j}" for k in RUN_PANELS for j in (0, 1)]
    with Image.open(fig["path"]) as im:
        assert im.size == (fig["width_px"], fig["height_px"])
    html = (base / "study.html").read_text()
    assert base64.b64encode((base / "study.png").read_bytes()).decode("ascii") in html
    header, rows = _md_table((base / "study.md").read_text().split("## Supported against unsupported")[0])
    assert header[1:] == ["unsupported", "supported"]
    for j, c in enumerate(body["columns"]):
        for label, text in _expected_md(_recompute(base / c["journal"], c["part"])).items():
            assert rows[label][j] == text
    # a second run of the study replaces its runs instead of failing on them
    again = cli_json("study", "supports", examples_dir / "inverted_pyramid.stl", "--t-ref", "620C",
                     "--work", tmp_path)
    assert again["columns"][0]["layers_within_1pct"] == unsup["layers_within_1pct"]  # same seed: same build


def test_all_skips_an_unreadable_journal_and_says_so(work, tmp_path):
    """`report --all` reports the runs it can read and names the one it cannot (a journal cut
    short by a full disk, say); asked for by name, that run is a one-line error."""
    import shutil

    w = tmp_path / "w"
    shutil.copytree(work, w)
    bad = w / "runs" / "e-broken"
    bad.mkdir()
    good = (w / "runs" / "a-uncontrolled" / "journal.sqlite").read_bytes()
    (bad / "journal.sqlite").write_bytes(good[: len(good) // 3])
    summary = cli_json("report", "--all", "--work", w, "--out", tmp_path / "r")
    assert summary["runs"] == ["a-uncontrolled", "b-static15", "c-switched", "d-openloop"]
    assert any(n.startswith("skipped: ") and "e-broken" in n and "not a readable run journal" in n
               for n in summary["notes"])
    res = CliRunner().invoke(app, ["report", "e-broken", "--work", str(w), "--out", str(tmp_path / "r2")])
    assert res.exit_code == 2 and "not a readable run journal" in res.output
    assert len(res.output.strip().splitlines()) == 1
