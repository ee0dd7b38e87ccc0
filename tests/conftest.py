import os
import shutil
import signal
import sys
from pathlib import Path

import planner  # noqa: F401  (first: it sets the BLAS threads before numpy loads, as the CLI does)
import pytest
from hypothesis import settings

# CI (.ci/run) draws the same examples every run (derandomized), so that whether a stop lands
# does not depend on a new random draw; a local `scripts/test` keeps exploring new examples
# and remembers its failures in .hypothesis/.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("HYPOTHESIS_PROFILE"):
    settings.load_profile(os.environ["HYPOTHESIS_PROFILE"])

# A suite started in the background by a shell without job control (`cmd &`, nohup) inherits
# SIGINT ignored, and Python then never installs its Ctrl-C handler: the tests of Ctrl-C would
# test the launcher. They run with the handler an interactive user has.
signal.signal(signal.SIGINT, signal.default_int_handler)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))
EXAMPLES = ROOT / "examples" / "stl"
MESHES = ROOT.parent / "shared" / "meshes"


@pytest.fixture(scope="session")
def examples_dir() -> Path:
    return EXAMPLES


@pytest.fixture(scope="session")
def meshes_dir() -> Path:
    if not MESHES.exists():
        pytest.skip(f"needs the real-world test meshes in {MESHES} (../shared/meshes beside the checkout); "
                    "not there, so this test did not run")
    return MESHES


def _copies(base: Path, tmp_path_factory):
    """``make(name) -> Path``: a fresh workspace holding a copy of ``base``."""

    def make(name: str) -> Path:
        w = tmp_path_factory.mktemp(name)
        shutil.copytree(base, w, dirs_exist_ok=True)
        return w

    return make


@pytest.fixture(scope="session")
def sliced_pyramid(tmp_path_factory, examples_dir):
    """A factory of fresh workspaces, each holding the inverted pyramid sliced with the defaults
    (sliced once, copied): ``sliced_pyramid("name") -> Path``."""
    from typer.testing import CliRunner

    from planner.cli import app

    base = tmp_path_factory.mktemp("pyramid-sliced")
    res = CliRunner().invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(base)])
    assert res.exit_code == 0, res.output

    return _copies(base, tmp_path_factory)


@pytest.fixture(scope="session")
def switched_pyramid(sliced_pyramid, tmp_path_factory):
    """A factory of fresh workspaces, each holding the sliced pyramid and its switched-controller
    run ``switched`` (620 C, seed 3, built once, copied): the MPC tests' reference."""
    from typer.testing import CliRunner

    from planner.cli import app

    base = sliced_pyramid("pyramid-switched")
    res = CliRunner().invoke(app, ["run", "--closed-loop", "--t-ref", "620C", "--work", str(base), "--id", "switched",
                                   "--seed", "3", "--json"])
    assert res.exit_code == 0, res.output

    return _copies(base, tmp_path_factory)
