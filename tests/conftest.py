import os
import shutil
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


@pytest.fixture(scope="session")
def sliced_pyramid(tmp_path_factory, examples_dir):
    """A factory of fresh workspaces, each holding the inverted pyramid sliced with the defaults
    (sliced once, copied): ``sliced_pyramid("name") -> Path``."""
    from typer.testing import CliRunner

    from planner.cli import app

    base = tmp_path_factory.mktemp("pyramid-sliced")
    res = CliRunner().invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(base)])
    assert res.exit_code == 0, res.output

    def make(name: str) -> Path:
        w = tmp_path_factory.mktemp(name)
        shutil.copytree(base, w, dirs_exist_ok=True)
        return w

    return make
