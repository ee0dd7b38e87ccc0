"""A layer table (or plan) edited by hand is read for what it says or refused in one line naming
what is wrong, never built with the wrong layer's figures or a traceback (issue 18, rows 10, 11)."""

import csv
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.layers import LayerTable
from planner.cli import app
from planner.config import Config
from planner.runtime.journal import Journal
from planner.runtime.stage import RunOptions, start_run
from planner.workspace import Workspace

runner = CliRunner()


@pytest.fixture(scope="module")
def sliced(tmp_path_factory, examples_dir):
    w = tmp_path_factory.mktemp("edits") / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(w)]).exit_code == 0
    assert runner.invoke(app, ["optimize", "--t-ref", "620C", "--work", str(w), "--json"]).exit_code == 0
    start_run(Workspace(w), Config(), "test", RunOptions("closed-loop", run_id="ref", t_ref_k={"": 893.15}, max_layers=8))
    return w


@pytest.fixture
def w(sliced, tmp_path):
    shutil.copytree(sliced, tmp_path / "w", ignore=shutil.ignore_patterns("runs"))
    return tmp_path / "w"


def edit(path, change):
    rows = list(csv.reader(open(path, newline="")))
    header, body = rows[0], rows[1:]
    body = change(header, body)
    with open(path, "w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows([header, *body])


def first_layers(w, run_id):
    start_run(Workspace(w), Config(), "test", RunOptions("closed-loop", run_id=run_id, t_ref_k={"": 893.15}, max_layers=8))
    with Journal(w / "runs" / run_id / "journal.sqlite") as j:
        return j.dump()


@pytest.mark.parametrize("change", [
    lambda h, body: body[::-1],  # row 10: exposure and energy of the wrong layers (151.6 vs 142.2 kJ), rc 0
    lambda h, body: [[f"  {v} " for v in r] for r in body],  # row 11: padded values, a KeyError traceback
], ids=["reversed", "padded"])
def test_a_reordered_or_padded_layer_table_is_read_as_it_was_written(sliced, w, change):
    edit(w / "layers.csv", change)
    a, b = LayerTable.from_csv(sliced / "layers.csv"), LayerTable.from_csv(w / "layers.csv")
    assert list(a.part) == list(b.part)
    assert np.array_equal(a.layer, b.layer) and np.array_equal(a.exposure_s, b.exposure_s)
    ref = Journal(sliced / "runs" / "ref" / "journal.sqlite").dump()
    got = first_layers(w, "edited")
    assert got["part_layers"] == ref["part_layers"] and got["snapshots"] == ref["snapshots"]


def swap(k_from, k_to):
    def change(h, body):
        i = h.index("layer")
        for r in body:
            if r[i] == str(k_from):
                r[i] = str(k_to)
        return body
    return change


@pytest.mark.parametrize("change, said", [
    (lambda h, body: body[:151] + [body[150]] + body[151:], "line 153: part inverted_pyramid, layer 151 again"),
    (swap(151, 1151), "line 152: part inverted_pyramid, layer 1151: expected layers 1..333 (no gap;"),
    (swap(1, 0), "line 2: part inverted_pyramid, layer 0: expected layers 1..333"),
], ids=["duplicate", "gap", "zero"])
def test_layer_numbers_other_than_1_to_n_are_refused_naming_the_line(w, change, said):
    edit(w / "layers.csv", change)
    res = runner.invoke(app, ["run", "--closed-loop", "--work", str(w)])
    assert res.exit_code == 2 and f"{w / 'layers.csv'}: {said}" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1


@pytest.mark.parametrize("change, said", [
    (swap(151, 1151), "plan.csv: part inverted_pyramid, layer 1151: expected layers 1..333"),  # an IndexError
    (swap(1, 0), "plan.csv: part inverted_pyramid, layer 0: expected layers 1..333"),  # layer 0 ran
], ids=["gap", "zero"])
def test_plan_layer_numbers_other_than_1_to_n_are_refused(w, change, said):
    edit(w / "plan.csv", change)
    res = runner.invoke(app, ["run", "--open-loop", "--work", str(w)])
    assert res.exit_code == 2 and said in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1


def test_a_part_renamed_in_the_table_but_not_in_its_sidecar_is_one_line(w):
    """Row 11: a KeyError traceback in `run`."""
    edit(w / "layers.csv", lambda h, body: [["other", *r[1:]] for r in body])
    res = runner.invoke(app, ["run", "--closed-loop", "--work", str(w), "--buffer-layers", "5"])
    assert res.exit_code == 2, res.output
    assert (f"{w / 'layers.csv'}: parts other; its sidecar layers.json (what was sliced): inverted_pyramid" in
            res.output), res.output
    assert len(res.output.strip().splitlines()) == 1
