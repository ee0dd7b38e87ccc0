"""The pipeline's layering (pyproject.toml, [tool.importlinter]): kept by the source, and broken
by an import that runs back up."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path, pythonpath: Path) -> subprocess.CompletedProcess:
    if not LINT.exists():
        pytest.skip(f"{LINT} is missing: install the test extras (scripts/setup test)")
    env = {"PYTHONPATH": str(pythonpath), "PATH": "/usr/bin:/bin", "HOME": str(cwd)}
    return subprocess.run([str(LINT), "--no-cache"], cwd=cwd, env=env, capture_output=True, text=True)


def test_the_stages_import_only_the_stages_before_them():
    proc = _lint(ROOT, ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "2 kept, 0 broken" in proc.stdout


@pytest.mark.parametrize("module, line, broken", [
    ("slicing/_upward.py", "import planner.runtime.stage\n", "planner.slicing is not allowed to import planner.runtime"),
    ("thermal/_upward.py", "from planner.ocp import stackwindow\n", "planner.thermal is not allowed to import planner.ocp"),
    ("tracking_extra.py", "import planner.thermal.stack\n", "The base modules import no stage BROKEN"),
])
def test_an_import_that_runs_back_up_breaks_the_contract(tmp_path, module, line, broken):
    shutil.copytree(ROOT / "planner", tmp_path / "planner", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (tmp_path / "planner" / module).write_text(line)
    if module == "tracking_extra.py":  # a base module: one the second contract names
        tracking = tmp_path / "planner" / "tracking.py"
        tracking.write_text(tracking.read_text() + "\nfrom planner import tracking_extra  # noqa\n")
    proc = _lint(tmp_path, tmp_path)
    assert proc.returncode != 0
    assert broken in proc.stdout, proc.stdout
