"""A failed machine start leaves no log file behind in the temporary folder (issue 17 item 4):
the machine's stderr goes to a log named planner-machine-*.log there, which a run that never
started has no use for; its last line is quoted in the one-line message instead."""

import shlex
import subprocess
import sys
import tempfile

import pytest

from planner.config import Config
from planner.errors import PlannerError
from planner.runtime.machines.external import ExternalMachine
from planner.artefacts.layers import LayerTable


@pytest.fixture(scope="module")
def work(sliced_pyramid):
    return sliced_pyramid("startlog")


@pytest.fixture
def tmpdir_(tmp_path, monkeypatch):
    """A private temporary folder, so that other processes' logs do not count."""
    d = tmp_path / "tmp"
    d.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(d))
    return d


def _py(code: str) -> str:
    return shlex.join([sys.executable, "-c", code])


@pytest.mark.parametrize("command, words", [
    ("/bin/false", "exited with code 1 during hello"),
    ("/nonexistent/machine-bridge", "cannot start /nonexistent/machine-bridge"),
    (_py("import sys; sys.stderr.write('bridge: no license for this machine\\n'); sys.exit(3)"),
     "exited with code 3 during hello: bridge: no license for this machine"),
    (_py("import sys; sys.stdin.readline(); print('garbage', flush=True); sys.stdin.read()"),
     "a line that breaks the protocol"),
])
def test_a_failed_start_leaves_no_log_behind(work, tmpdir_, command, words):
    table = LayerTable.from_csv(work / "layers.csv")
    with pytest.raises(PlannerError) as err:
        ExternalMachine(command, Config(), table)
    msg = err.value.message
    assert words in msg and "\n" not in msg, msg
    assert "machine log" not in msg  # it names no file it removed
    assert list(tmpdir_.iterdir()) == []


def test_planner_run_with_a_machine_that_does_not_start_leaves_no_log(work, tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**__import__("os").environ, "TMPDIR": str(tmp)}
    proc = subprocess.run([sys.executable, "-m", "planner", "run", "--closed-loop", "--work", str(work), "--id", "f",
                           "--machine", "exec:/bin/false"], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "exited with code 1 during hello" in proc.stderr
    assert sorted(p.name for p in tmp.iterdir()) == []
