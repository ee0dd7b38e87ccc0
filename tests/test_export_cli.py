"""`planner slice --export-cli`: the file read back equals the layer table, layer by layer."""

import numpy as np
import pytest
from typer.testing import CliRunner

from planner.artefacts.layers import LayerTable
from planner.cli import app
from planner.slicing.cli_format import read_cli


def _shoelace(points):
    x, y = points[:-1, 0], points[:-1, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


@pytest.fixture(scope="module")
def exported(tmp_path_factory, examples_dir):
    work = tmp_path_factory.mktemp("w")
    out = work / "job.cli"
    res = CliRunner().invoke(
        app,
        ["slice", str(examples_dir / "inverted_pyramid.stl"), "--supports",
         str(examples_dir / "inverted_pyramid_supports.stl"), "--work", str(work), "--export-cli", str(out)],
    )
    assert res.exit_code == 0, res.output
    return LayerTable.from_csv(work / "layers.csv"), read_cli(out)


def test_cli_read_back_equals_table(exported):
    table, job = exported
    assert job.labels == {1: "inverted_pyramid", 2: "inverted_pyramid_supports"}
    assert len(job.layers) == len(table) == 333
    for k, layer in enumerate(job.layers):
        assert layer.z_mm == pytest.approx(table.z_mm[k] + 0.015, abs=1e-6)
        for label, prefix in ((1, ""), (2, "support_")):
            polys = [p for p in layer.polylines if p.label == label]
            hatches = [h.vectors_mm for h in layer.hatches if h.label == label]
            vec = np.vstack(hatches) if hatches else np.zeros((0, 4))
            area = sum(_shoelace(p.points_mm) for p in polys)
            perim = sum(float(np.hypot(*np.diff(p.points_mm, axis=0).T).sum()) for p in polys)
            length = float(np.hypot(vec[:, 2] - vec[:, 0], vec[:, 3] - vec[:, 1]).sum())
            assert area == pytest.approx(getattr(table, prefix + "area_mm2")[k], rel=1e-6, abs=1e-6)
            assert perim == pytest.approx(getattr(table, prefix + "contour_mm")[k], rel=1e-6, abs=1e-6)
            assert length == pytest.approx(getattr(table, prefix + "hatch_mm")[k], rel=1e-6, abs=1e-5)
            assert len(vec) == getattr(table, prefix + "hatch_vectors")[k]


def test_cli_parameters_part_and_supports(exported):
    table, job = exported
    for layer in job.layers:
        assert layer.parameters[1].power_w == 150.0
        assert layer.parameters[1].speed_mm_per_s == 800.0
        if 2 in layer.labels():
            assert layer.parameters[2].power_w == 150.0
    assert any(2 in layer.labels() for layer in job.layers)
