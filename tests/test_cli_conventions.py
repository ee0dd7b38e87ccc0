"""CLI conventions (issue 17 item 8): value names in the help, errors as JSON with --json,
shell completion, SIGTERM at any instant of a run's start-up, --export-cli naming its files."""

import json
import signal
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from planner.cli import app

runner = CliRunner()
COMMANDS = [[], ["slice"], ["optimize"], ["run"], ["fit"], ["predict"], ["export"], ["identify"], ["report"],
            ["machine", "virtual"], ["study", "supports"], ["study", "control"], ["config", "init"],
            ["config", "show"]]


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "planner")
def test_help_shows_value_names_not_python_types(command):
    res = runner.invoke(app, [*command, "--help"])
    assert res.exit_code == 0, res.output
    for bad in ("<list[", "<str>", "<int>", "<float>", "<path>", "<Path>", "{parts}", "<bool>"):
        assert bad not in res.output, (bad, res.output)


def test_slice_help_names_its_values():
    out = runner.invoke(app, ["slice", "--help"]).output
    assert "slice [OPTIONS] PART.stl..." in out
    assert "--work DIR" in out and "--id NAME" in out and "--place center|keep|X,Y" in out


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "planner", *map(str, args)], capture_output=True, text=True, **kw)


@pytest.mark.parametrize("args, words, code", [
    (["slice", "missing.stl"], "missing.stl: file not found", 2),
    (["slice", "--bogus"], "No such option: --bogus", 2),
    (["run", "--static-idt", "abc"], "--static-idt", 2),
])
def test_errors_are_one_json_object_on_stdout_with_json(tmp_path, args, words, code):
    proc = _cli(*args, "--work", tmp_path, "--json", cwd=tmp_path)
    assert proc.returncode == code
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1, proc.stdout
    obj = json.loads(lines[0])
    assert words in obj["error"] and obj["exit_code"] == code
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_shell_completion_script():
    # --show-completion names the shell it is typed in (typer asks the parent process), so it is
    # typed in bash here, whatever launched the suite (a second command keeps bash from exec-ing it)
    proc = subprocess.run(["bash", "-c", f"'{sys.executable}' -m planner --show-completion; exit $?"],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and "_PLANNER_COMPLETE" in proc.stdout, proc.stderr


def test_export_cli_names_the_files_it_wrote(tmp_path, examples_dir):
    res = runner.invoke(app, ["slice", str(examples_dir / "totem.stl"), "--work", str(tmp_path),
                              "--export-cli", str(tmp_path / "totem.cli"), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout.strip().splitlines()[-1])["cli_files"] == [str(tmp_path / "totem.cli")]
    res = runner.invoke(app, ["slice", str(examples_dir / "totem.stl"), "--work", str(tmp_path),
                              "--export-cli", str(tmp_path / "totem.cli")])
    assert f"wrote {tmp_path / 'totem.cli'}" in res.output


@pytest.mark.slow
def test_sigterm_in_a_runs_first_seconds_stops_in_one_line(tmp_path, examples_dir):
    """SIGTERM before a run's layer loop killed it silently (exit -15), or, inside trimesh's
    imports (which catch BaseException), was lost and the run went on to its end."""
    work = tmp_path / "w"
    assert runner.invoke(app, ["slice", str(examples_dir / "inverted_pyramid.stl"), "--work", str(work)]).exit_code == 0
    for i, delay in enumerate([0.25, 0.6, 1.0, 1.6, 2.2, 3.0]):
        proc = subprocess.Popen([sys.executable, "-m", "planner", "run", "--static-idt", "2", "--work", str(work),
                                 "--id", f"t{i}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(delay)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
        if proc.returncode == 0 or "total dwell" in out + err:
            continue  # it finished first (a fast machine), or the signal came while it exited
        assert proc.returncode == 143, (delay, err[-2000:])
        assert "Traceback" not in err
        said = [line for line in err.replace("\r", "\n").splitlines() if "stopped safely" in line]
        assert len(said) == 1, (delay, err[-2000:])


# -- start-up (issue 17 item 7; the times are in docs/benchmarks.md, not asserted) ---------------

_PROBE = """
import atexit, sys
atexit.register(lambda: print(sorted(m for m in {mods} if m in sys.modules), file=sys.stderr))
sys.argv = ["planner", *{argv}]
from planner._entry import main
main()
"""


def _loaded(argv, mods, env):
    import os

    code = _PROBE.format(mods=repr(mods), argv=repr(argv))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, **env})
    return proc, proc.stderr.strip().splitlines()[-1]


def test_help_is_printed_from_the_cache_without_typer(tmp_path):
    env = {"XDG_CACHE_HOME": str(tmp_path), "COLUMNS": "100"}
    first, _ = _loaded(["slice", "--help"], ("typer",), env)
    again, loaded = _loaded(["slice", "--help"], ("typer", "numpy"), env)
    assert first.returncode == again.returncode == 0
    assert again.stdout == first.stdout and "PART.stl" in again.stdout
    assert loaded == "[]"


def test_slicing_a_clean_stl_imports_neither_trimesh_scipy_nor_pydantic(tmp_path, examples_dir):
    argv = ["slice", str(examples_dir / "totem.stl"), "--work", str(tmp_path)]
    proc, loaded = _loaded(argv, ("trimesh", "scipy", "pydantic", "matplotlib", "casadi"), {})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert loaded == "[]"
