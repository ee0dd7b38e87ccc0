"""--t-ref on every command that takes it: a reference ILT outside what an LPBF part can have
is refused on one line before anything is written (it planned for 3000 °C)."""

import pytest
from typer.testing import CliRunner

from planner.cli import app
from planner.errors import PlannerError
from planner.units import parse_t_ref

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def work(tmp_path_factory, examples_dir):
    w = tmp_path_factory.mktemp("tref")
    assert run("slice", examples_dir / "inverted_pyramid.stl", "--work", w).exit_code == 0
    return w


@pytest.mark.parametrize("text, kelvin", [("650C", 923.15), ("0C", 273.15), ("2000K", 2000.0), ("1726.85C", 2000.0)])
def test_sensible_references_pass(text, kelvin):
    assert parse_t_ref(text) == pytest.approx(kelvin)


@pytest.mark.parametrize("text, message", [
    ("3000C", "--t-ref = '3000C': 3273.15 K is above the melting range of LPBF alloys; "
              "expected a reference ILT in [273.15, 2000] K (0 to 1726.85 °C)"),
    ("2001K", "2001 K is above the melting range"),
    ("100K", "--t-ref = '100K': 100 K is colder than the chamber and the plate; expected a reference ILT in"),
    ("0K", "--t-ref = '0K' is below absolute zero"),
])
def test_absurd_references_are_refused(text, message):
    with pytest.raises(PlannerError) as err:
        parse_t_ref(text)
    assert message in str(err.value)


@pytest.mark.parametrize("command, t_ref", [
    (["predict"], "3000C"),
    (["optimize"], "3000C"),
    (["optimize"], "inverted_pyramid=3000C"),
    (["run", "--uncontrolled"], "3000C"),
    (["run", "--closed-loop"], "inverted_pyramid=-10C"),
    (["study", "supports", "STL"], "3000C"),
    (["study", "control", "STL"], "3000C"),
    (["study", "control", "STL"], ""),  # an empty --t-ref fell back to the config's silently
])
def test_every_t_ref_option_refuses_them(work, examples_dir, command, t_ref):
    command = [str(examples_dir / "inverted_pyramid.stl") if c == "STL" else c for c in command]
    before = sorted(p.name for p in work.iterdir())
    res = run(*command, "--t-ref", t_ref, "--work", work)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("planner: --t-ref ") and "expected" in lines[0], res.output
    assert sorted(p.name for p in work.iterdir()) == before  # nothing written
