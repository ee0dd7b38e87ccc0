"""`planner study control PART.stl` on a small generated part (fast): table, figure, cases."""

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.config import Config
from planner.runtime.journal import Journal
from planner.tools.control_study import run_control_study
from planner.workspace import Workspace

runner = CliRunner()
T_REF_K = 893.15


def _small_pyramid(folder, top_half_mm: float, height_mm: float):
    """An inverted square pyramid, 3 x 3 mm at the plate, 2 top_half_mm wide at height_mm."""
    import trimesh

    pts = [[x * s, y * s, z] for z, s in ((0.0, 1.5), (height_mm, top_half_mm)) for x in (-1, 1) for y in (-1, 1)]
    stl = folder / "small.stl"
    trimesh.convex.convex_hull(np.array(pts)).export(stl)
    return stl


def _study_cli(tmp_path, stl, *args):
    """`planner study control` on stl in tmp_path/w (30 buffer layers, a 40-layer window), --json."""
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "config.toml").write_text("[controller]\nbuffer_layers = 30\n")
    res = runner.invoke(app, ["study", "control", str(stl), "--t-ref", "620C", "--mpc-horizon", "40", *args,
                              "--work", str(tmp_path / "w"), "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.output)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("control")
    stl = _small_pyramid(tmp, 6.0, 4.53)  # 12 x 12 mm at the top, 151 layers
    cfg = Config().replace("controller", buffer_layers=30)
    return run_control_study(stl, Workspace(tmp / "w"), cfg, "defaults", t_ref_k=T_REF_K, mismatch_rel=0.3,
                             horizon=60), cfg


def test_six_builds_and_their_table(study):
    s, cfg = study
    rows = s["rows"]
    assert [(r["case"], r["controller"]) for r in rows] == [
        (c, n) for c in ("nominal", "mismatch") for n in ("switched", "mpc", "mpc-online")]
    with open(s["csv"], newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 6 and all("[" in col for col in list(table[0]) if col not in ("case", "controller", "seed"))
    assert {line["seed"] for line in table} == {"0"}  # units in every number column; seed is a label
    for r, line in zip(rows, table):
        with Journal(r["journal"]) as j:
            pl = j.part_layers()
            layers = j.layers()
        # the table's numbers, recomputed from the journal here
        within = np.abs(pl["ilt_k"] - T_REF_K) / T_REF_K <= 0.01
        assert int(line["layers_within_1pct [layers]"]) == int(within.sum())
        assert int(line["rise_time [layers]"]) == int(pl["layer"][np.argmax(within)])
        assert float(line["total_dwell [min]"]) == pytest.approx(layers["idt_s"].sum() / 60)
        assert float(line["energy [kJ]"]) == pytest.approx(pl["energy_j"].sum() / 1000)
        if r["controller"] == "switched":
            assert line["mpc_step_median [ms]"] == "" and not (pl["fallback"] > 0).any()
        else:
            assert float(line["mpc_step_median [ms]"]) > 0
    assert set(s["acceptance"]) == {"nominal", "mismatch"}
    assert set(s["acceptance"]["mismatch"]) == {"within_1pct_at_least_as_many", "rise_no_later", "dwell_no_more"}
    assert json.loads(open(s["json"]).read())["rows"][0]["layers_within_1pct"] == rows[0]["layers_within_1pct"]


def test_the_mismatch_machine_is_30_percent_off_and_changes_the_build(study):
    s, cfg = study
    by = {(r["case"], r["controller"]): r for r in s["rows"]}
    with Journal(by[("mismatch", "switched")]["journal"]) as j:
        v = j.meta()["config"]["virtual"]
    assert v["absorptivity"] == pytest.approx(cfg.virtual.absorptivity * 1.3)
    assert v["powder_conductivity_w_per_m_k"] == pytest.approx(cfg.virtual.powder_conductivity_w_per_m_k * 0.7)
    # more absorbed power, less loss to the powder: the same controller needs more dwell
    assert by[("mismatch", "switched")]["total_idt_min"] > by[("nominal", "switched")]["total_idt_min"]


def test_the_figure_has_a_column_per_case(study):
    s, _ = study
    fig = s["figure"]
    assert fig["panels"] == [f"{row}:{j}" for row in ("ilt", "power", "dwell") for j in (0, 1)]
    assert open(fig["path"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args, message", [(["--mismatch", "1.5"], "--mismatch 1.5"),
                                           (["--mpc-horizon", "1"], "--mpc-horizon 1"),
                                           # numpy's SeedSequence raised ValueError: a traceback
                                           (["--seed", "-1"], "--seed -1: expected a whole number >= 0")])
def test_bad_options_are_one_line_errors(tmp_path, examples_dir, args, message):
    res = runner.invoke(app, ["study", "control", str(examples_dir / "inverted_pyramid.stl"), *args,
                              "--work", str(tmp_path)])
    assert res.exit_code != 0 and message in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_seeds_repeat_every_build_and_give_the_paired_spread(tmp_path):
    """`--seeds 2`: twelve builds through the CLI; the second seed's builds are other noise
    draws, and the spread of MPC + online minus switched is recomputed from the CSV."""
    s = _study_cli(tmp_path, _small_pyramid(tmp_path, 4.0, 2.43), "--seeds", "2", "--seed", "3")
    assert s["seeds"] == 2
    with open(s["csv"], newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 12 and sorted({line["seed"] for line in table}) == ["3", "4"]
    runs = tmp_path / "w" / "study-control" / "small" / "runs"
    assert (runs / "nominal-switched").is_dir() and (runs / "nominal-switched-seed4").is_dir()
    ilt = {}
    for seed in (3, 4):
        path = next(r["journal"] for r in s["rows"] if (r["case"], r["controller"], r["seed"]) == ("nominal", "switched", seed))
        with Journal(path) as j:
            ilt[seed] = j.part_layers()["ilt_k"]
    assert not np.array_equal(ilt[3], ilt[4])  # another draw of the machine's and camera's noise
    for case in ("nominal", "mismatch"):
        by = {(line["controller"], line["seed"]): line for line in table if line["case"] == case}
        diffs = [int(by[("mpc-online", sd)]["layers_within_1pct [layers]"])
                 - int(by[("switched", sd)]["layers_within_1pct [layers]"]) for sd in ("3", "4")]
        want = f"{np.median(diffs):+.0f} [{min(diffs):+.0f}, {max(diffs):+.0f}]"
        assert s["paired"][case]["within 1 % [layers]"] == want
        per_seed = s["acceptance_by_seed"][case]
        for key, held in s["acceptance"][case].items():
            assert held == all(v[key] for v in per_seed.values())
    assert "of 2 seeds" in open(s["md"]).read()


def test_seeds_must_be_positive(tmp_path, examples_dir):
    res = runner.invoke(app, ["study", "control", str(examples_dir / "inverted_pyramid.stl"), "--seeds", "0",
                              "--work", str(tmp_path)])
    assert res.exit_code != 0 and "--seeds 0" in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_supports_lines_builds_the_supported_part(tmp_path):
    """`--supports lines`: the study slices the part with generated line supports into
    <part>-supported/ (-mismatch-30 appended for the colder machine, so that it does not
    overwrite the default +30 % study), and their exposure counts in every build's energy."""
    s = _study_cli(tmp_path, _small_pyramid(tmp_path, 5.0, 2.43), "--supports", "lines", "--mismatch", "-0.3")
    assert s["study"].endswith("small-supported-mismatch-30")
    assert any(n.startswith("supports: lines") for n in s["notes"])
    with open(tmp_path / "w" / "study-control" / "small-supported-mismatch-30" / "layers.csv", newline="") as f:
        table = list(csv.DictReader(f))
    support_j = sum(float(r["support_energy_j"]) for r in table)
    assert support_j > 0
    for r in s["rows"]:
        with Journal(r["journal"]) as j:
            pl = j.part_layers()
        own = float(np.sum(pl["power_w"] * pl["exposure_s"]))
        assert r["energy_kj"] * 1000 == pytest.approx(own + support_j, rel=1e-9)


def test_the_terminal_table_keeps_its_labels_whole(tmp_path):
    """Without --json the terminal gets the acceptance's columns, and the case and controller
    names are never cut (14 columns at 120 characters were 'nomin…', 'switc…')."""
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "config.toml").write_text("[controller]\nbuffer_layers = 30\n")
    stl = _small_pyramid(tmp_path, 4.0, 2.43)
    res = runner.invoke(app, ["study", "control", str(stl), "--t-ref", "620C", "--mpc-horizon", "40",
                              "--work", str(tmp_path / "w")], env={"COLUMNS": "120"})
    assert res.exit_code == 0, res.output
    out = res.output
    assert "(all columns:" in " ".join(out.split()) and "study.md" in out
    for word in ("nominal", "mismatch", "switched", "mpc-online"):
        assert f" {word} " in out, out
    assert "…" not in out.split("control study ->")[1].split("MPC + online model vs switched")[0]


@pytest.mark.slow
def test_the_same_study_one_after_another_in_process_as_on_the_local_cluster(study, tmp_path):
    """The fixture's six builds ran as tasks on the default local Dask cluster; run here one after
    another, every column of study.csv is the same but the MPC step's wall times."""
    summary, cfg = study
    stl = _small_pyramid(tmp_path, 6.0, 4.53)
    serial = run_control_study(stl, Workspace(tmp_path / "w"), cfg, "defaults", t_ref_k=T_REF_K, mismatch_rel=0.3,
                               horizon=60, workers=0)

    def table(path):
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        return [{k: v for k, v in r.items() if not k.startswith("mpc_step_")} for r in rows]

    assert table(serial["csv"]) == table(summary["csv"])
    assert len(table(serial["csv"])) == 6
