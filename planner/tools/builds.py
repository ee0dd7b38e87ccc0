"""A study's builds on the virtual machine: each in a sub-workspace of WORK, run as independent
tasks (:mod:`planner.tasks`), with the config the study ran with copied beside it."""

from __future__ import annotations

import shutil
from pathlib import Path

from planner.config import Config
from planner.errors import PlannerError
from planner.workspace import Workspace, write_text_atomic


def _build(root: str, cfg: Config, config_source: str, opts) -> str:
    """One build of a study on the virtual machine (a task: planner.tasks); its journal's path."""
    from planner.runtime.stage import start_run

    return str(start_run(Workspace(Path(root)), cfg, config_source, opts, lambda info: None, lambda msg: None)["journal"])


def run_builds(builds: list[tuple], config_source: str, scheduler: str | None = None, workers: int | None = None,
               progress=lambda info: None, notify=lambda msg: None) -> list[Path]:
    """The builds (label, sub-workspace, config, RunOptions), each an independent task
    (:mod:`planner.tasks`: a local Dask cluster by default, ``workers=0`` one after another
    here, with each layer's progress); their journals in the order given. Each build is seeded
    by its RunOptions, so where it ran changes nothing in it. A build that fails is named in one
    line; the others finish and are kept, and the study is not tabulated."""
    from planner.runtime.stage import start_run
    from planner.tasks import Executor, Task, TaskFailure

    if workers == 0 and scheduler is None:
        out = []
        for label, sub, cfg, opts in builds:
            notify(label)
            out.append(Path(start_run(sub, cfg, config_source, opts, progress, notify)["journal"]))
        return out
    executor = Executor(scheduler, workers)
    with executor:
        notify(f"{len(builds)} builds on {executor.describe()}")
        res = executor.run([Task(label, _build, (str(sub.root.resolve()), cfg, config_source, opts))
                            for label, sub, cfg, opts in builds], progress=progress)
    failed = [r for r in res if isinstance(r, TaskFailure)]
    for f in failed:
        notify(f.line())
    if failed:
        raise PlannerError(f"study: {len(failed)} of {len(builds)} builds failed ({failed[0].line()}); the "
                           f"{len(builds) - len(failed)} finished runs are kept; no study table written", exit_code=5)
    return [Path(r) for r in res]


def copy_config(config_source: str, sub: Workspace) -> None:
    """The sub-workspace gets the config the study ran with, so commands run there later agree."""
    target = sub.path("config.toml")
    src = Path(config_source)
    if src.is_file():
        if src.resolve() != target.resolve():
            write_text_atomic(target, src.read_text(encoding="utf-8"))
    elif target.exists():
        target.unlink()  # an earlier study's copy; this one runs on the built-in defaults


def drop_run(sub: Workspace, run_id: str) -> None:
    """Remove an earlier build's run ``run_id`` from the sub-workspace (the study builds it again)."""
    run_dir = sub.path("runs") / run_id
    if run_dir.is_dir():
        shutil.rmtree(run_dir)
