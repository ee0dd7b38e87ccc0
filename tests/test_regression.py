"""The demo's chain on the inverted pyramid, byte for byte against stored SHA-256 hashes
(issue 16: a change of structure must not change an output).

The chain, through the real CLI: slice examples/stl/inverted_pyramid.stl (defaults), optimize
at 620 C with the shipped default model (no fit), build closed loop on the virtual machine
(seed 3) with the plan as feed-forward, build again closed loop with --mpc, export both runs.
layers.csv, plan.csv and the two exported build logs are hashed and compared with
tests/regression.sha256 (the format of ``sha256sum``).

A change that is meant to change these outputs (a faster or better optimizer, a recalibrated
virtual machine) updates the stored hashes with one command, and says why in its commit::

    PLANNER_UPDATE_HASHES=1 .venv/bin/python -m pytest -q tests/test_regression.py

The outputs do not depend on the BLAS thread count (planner/__init__.py sets one thread; checked
with OPENBLAS_NUM_THREADS=2 too) nor on the workspace's path. The MPC run is given a latency
budget far above any solve's time: at the default 0.5 s a loaded machine would let a solve run
late, that layer would take the feedback law, and the build log would depend on the load.
"""

import hashlib
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from planner.cli import app

pytestmark = pytest.mark.slow

STORED = Path(__file__).with_name("regression.sha256")
UPDATE = os.environ.get("PLANNER_UPDATE_HASHES") == "1"
# the files compared, relative to the workspace
OUTPUTS = ["layers.csv", "plan.csv", "runs/switched/build_log.csv", "runs/mpc/build_log.csv"]
T_REF = "620C"
SEED = "3"
BUDGET_S = "600"  # the MPC's wall-clock budget [s]: never reached, so the load cannot change a layer


def _cli(*args: str) -> None:
    res = CliRunner().invoke(app, list(args))
    assert res.exit_code == 0, f"planner {' '.join(args)}: {res.output}"


def _hashes(work: Path) -> dict[str, str]:
    return {name: hashlib.sha256((work / name).read_bytes()).hexdigest() for name in OUTPUTS}


def _read_stored() -> dict[str, str]:
    stored = {}
    for line in STORED.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            digest, name = line.split(maxsplit=1)
            stored[name] = digest
    return stored


def _write_stored(hashes: dict[str, str]) -> None:
    head = "# tests/test_regression.py: the demo's chain on the inverted pyramid. Update with\n" \
           "# PLANNER_UPDATE_HASHES=1 .venv/bin/python -m pytest -q tests/test_regression.py, and say why in the commit.\n"
    STORED.write_text(head + "".join(f"{digest}  {name}\n" for name, digest in hashes.items()))


@pytest.fixture(scope="module")
def chain(sliced_pyramid) -> Path:
    work = sliced_pyramid("regression")
    w = str(work)
    _cli("optimize", "--work", w, "--t-ref", T_REF)
    _cli("run", "--closed-loop", "--work", w, "--t-ref", T_REF, "--id", "switched", "--seed", SEED)
    _cli("run", "--closed-loop", "--mpc", "--mpc-budget", BUDGET_S, "--work", w, "--t-ref", T_REF,
         "--id", "mpc", "--seed", SEED)
    _cli("export", "switched", "--work", w)
    _cli("export", "mpc", "--work", w)
    return work


def test_the_demo_chain_writes_the_stored_outputs(chain):
    now = _hashes(chain)
    if UPDATE:
        _write_stored(now)
        return
    stored = _read_stored()
    changed = [f"{name}: {stored.get(name, 'not stored')} -> {digest}" for name, digest in now.items()
               if stored.get(name) != digest]
    assert not changed, (
        "the demo chain's outputs changed (if that is meant, rerun with PLANNER_UPDATE_HASHES=1 and "
        "say why in the commit):\n  " + "\n  ".join(changed))
    assert sorted(stored) == sorted(OUTPUTS), f"{STORED.name} lists {sorted(stored)}, the test compares {OUTPUTS}"


def test_the_mpc_run_solved_its_windows(chain):
    """The MPC run is an MPC run: its heating layers took the window's solution, none fell back
    for lateness (the budget above), so the hashes guard the window, not the feedback law."""
    from planner.runtime.journal import Journal

    with Journal(chain / "runs" / "mpc" / "journal.sqlite") as j:
        assert j.meta()["mpc"]["mpc"] is True
        solves = [r["mpc"] for r in j.policy_layers().values() if "mpc" in r]
    assert len(solves) > 10, f"{len(solves)} heating layers solved a window"
    late = [s["status"] for s in solves if s["fallback"]]
    assert not late, f"{len(late)} of {len(solves)} windows fell back: {late[:3]}"
