"""Independent tasks (layout candidates, a study's builds) run through dask.distributed.

By default a local cluster of worker processes, one a core, one thread each (the NLPs and the
virtual machine are single-threaded; OPENBLAS_NUM_THREADS=1 is inherited from
:mod:`planner`); ``scheduler="tcp://HOST:PORT"`` submits to a running Dask cluster instead
(``dask scheduler`` and ``dask worker`` with planner installed, docs/layout.md); ``workers=0``
runs the tasks one after another in this process, the reference the others must equal.

A task is a module-level function and its arguments (pickled to the worker). A task that
raises is a :class:`TaskFailure` in the results, named by its label, and the others go on.
Results come back as they finish; :func:`run_tasks` hands each to ``on_done`` at once (so a
caller can cache it before the next arrives) and returns them in the order submitted.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from planner.errors import PlannerError

CONNECT_TIMEOUT_S = 5.0  # how long to wait for a --scheduler to answer


@dataclass(frozen=True)
class Task:
    label: str  # what a user calls it in a message: "totem, candidate 7"
    fn: Callable
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)


@dataclass(frozen=True)
class TaskFailure:
    label: str
    message: str

    def line(self) -> str:
        return f"{self.label}: failed: {self.message}"


def default_workers() -> int:
    """Worker processes of the default local cluster: the cores this process may run on."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return max(os.cpu_count() or 1, 1)


def _why(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    name = type(exc).__name__
    if isinstance(exc, PlannerError):
        return text[0] if text else name
    if name == "KilledWorker":
        return "its worker process died while running it (killed, or out of memory)"
    return f"{name}: {text[0]}" if text else name


class Executor:
    """Where tasks run; a context manager that starts (and stops) what it started.

    ``workers``: 0 runs in this process; None sizes a local cluster to the cores (or takes the
    scheduler's workers as they are); n > 0 starts a local cluster of n processes.
    """

    def __init__(self, scheduler: str | None = None, workers: int | None = None,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S):
        if workers is not None and workers < 0:
            raise PlannerError(f"--workers {workers}: expected 0 (serial, in this process) or more")
        if scheduler is not None and workers == 0:
            raise PlannerError(f"--scheduler {scheduler} with --workers 0: serial runs need no scheduler")
        if scheduler is not None and not scheduler.strip():
            raise PlannerError("--scheduler '': expected an address, e.g. tcp://127.0.0.1:8786")
        self.scheduler, self.workers, self.timeout_s = scheduler, workers, connect_timeout_s
        self.client = self._cluster = None

    @property
    def serial(self) -> bool:
        return self.workers == 0

    def describe(self) -> str:
        if self.serial:
            return "serial, in this process"
        if self.scheduler:
            if self.client is not None:
                self._workers_seen = len(self.client.scheduler_info().get("workers", {}))
            return f"Dask scheduler {self.scheduler} ({getattr(self, '_workers_seen', '?')} workers)"
        n = self.workers or default_workers()
        return f"local Dask cluster of {n} worker process{'es' if n != 1 else ''}"

    def __enter__(self) -> "Executor":
        if self.serial:
            return self
        import logging

        from distributed import Client, LocalCluster

        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout=self.timeout_s, set_as_default=False)
            except (OSError, TimeoutError, ValueError, TypeError) as exc:
                detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise PlannerError(f"--scheduler {self.scheduler}: no Dask scheduler answered within "
                                   f"{self.timeout_s:g} s ({detail}); start one with `dask scheduler` "
                                   "or leave --scheduler out for a local cluster") from None
            self.describe()
            return self
        import dask

        n = self.workers or default_workers()
        # Dask's nanny starts its workers with MALLOC_TRIM_THRESHOLD_ set, which turns off glibc's
        # adaptive mmap threshold: every camera frame and NLP array is then mapped and unmapped
        # anew, and a build costs twice its CPU time in a worker (docs/layout.md, "Running on Dask").
        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
            self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                                         host="127.0.0.1", silence_logs=logging.CRITICAL)
        self.client = Client(self._cluster, set_as_default=False)
        return self

    def __exit__(self, *exc) -> bool:
        for thing in (self.client, self._cluster):
            if thing is not None:
                try:
                    thing.close()
                except Exception:  # shutting down a cluster whose workers died: nothing left to keep
                    pass
        self.client = self._cluster = None
        return False

    def run(self, tasks: list[Task], on_done: Callable[[int, Any], None] = lambda i, r: None,
            progress: Callable[[dict], None] = lambda info: None) -> list:
        """Run every task; results (or TaskFailure) in the order of ``tasks``. ``on_done(i,
        result)`` is called as each finishes; ``progress`` gets {tasks_done, tasks_total,
        eta_s, label} after each."""
        results: list = [None] * len(tasks)
        start = time.perf_counter()

        def finished(i: int, result, done: int) -> None:
            results[i] = result
            on_done(i, result)
            elapsed = time.perf_counter() - start
            eta = elapsed / done * (len(tasks) - done)
            progress({"tasks_done": done, "tasks_total": len(tasks), "eta_s": eta, "label": tasks[i].label})

        if not tasks:
            return results
        if self.serial:
            for i, t in enumerate(tasks):
                try:
                    r = t.fn(*t.args, **t.kwargs)
                except Exception as exc:  # a failed task is named, the others go on (as on a cluster)
                    r = TaskFailure(t.label, _why(exc))
                finished(i, r, i + 1)
            return results
        from distributed import as_completed

        futures = [self.client.submit(t.fn, *t.args, **t.kwargs, pure=False) for t in tasks]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for done, fut in enumerate(as_completed(futures, loop=self.client.loop), 1):
                i = index[fut.key]
                try:
                    r = fut.result()
                except Exception as exc:
                    r = TaskFailure(tasks[i].label, _why(exc))
                finished(i, r, done)
        except BaseException:
            self.client.cancel(futures)
            raise
        return results
