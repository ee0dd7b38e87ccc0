"""planner.tasks: independent tasks, serial or on dask.distributed, with failures named."""

import os
import signal

import pytest

from planner.errors import PlannerError
from planner.tasks import Executor, Task, TaskFailure


def test_serial_results_in_order_a_failure_named_and_the_others_run():
    def square(x):
        if x == 3:
            raise PlannerError("three is refused")
        return x * x

    seen, progress = [], []
    with Executor(workers=0) as ex:
        out = ex.run([Task(f"item {i}", square, (i,)) for i in range(6)], lambda i, r: seen.append(i), progress.append)
    assert out[:3] == [0, 1, 4] and out[4:] == [16, 25]
    assert out[3] == TaskFailure("item 3", "three is refused")
    assert out[3].line() == "item 3: failed: three is refused"
    assert seen == list(range(6))
    assert [p["tasks_done"] for p in progress] == [1, 2, 3, 4, 5, 6]
    assert progress[-1]["eta_s"] == 0.0 and all(p["tasks_total"] == 6 for p in progress)


def _work(x):
    import numpy as np

    return float(np.sum(np.sin(np.arange(x * 1000.0))))


@pytest.mark.slow
def test_a_local_cluster_gives_the_serial_results_and_reruns_a_killed_workers_task(tmp_path):
    """Two worker processes; one task kills its worker (SIGKILL) the first time it runs: Dask
    runs it again on a worker that lives, and every result is the serial one, bit for bit."""
    marker = str(tmp_path / "killed-once")

    def die_once(x):
        if not os.path.exists(marker):
            open(marker, "w").close()
            os.kill(os.getpid(), signal.SIGKILL)
        return _work(x)

    tasks = [Task(f"item {i}", _work, (i,)) for i in range(8)]
    with Executor(workers=0) as ex:
        serial = ex.run(tasks + [Task("what the killer returns", _work, (3,))])
    with Executor(workers=2) as ex:
        assert ex.describe() == "local Dask cluster of 2 worker processes"
        done = []
        out = ex.run(tasks[:4] + [Task("the killer", die_once, (3,))] + tasks[4:], lambda i, r: done.append(i))
    assert os.path.exists(marker)
    assert out[:4] + out[5:] + [out[4]] == serial  # bit for bit
    assert sorted(done) == list(range(9))


@pytest.mark.slow
def test_a_task_whose_worker_dies_is_named_and_the_others_finish():
    """No retries allowed: the task that kills its worker fails in one line (so may any that
    shared that worker at the time), the rest return their serial results."""
    import dask

    def die(x):
        os.kill(os.getpid(), signal.SIGKILL)

    tasks = [Task(f"item {i}", _work, (i,)) for i in range(8)]
    with Executor(workers=0) as ex:
        serial = ex.run(tasks)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with Executor(workers=2) as ex:
            out = ex.run(tasks[:4] + [Task("the killer", die, (0,))] + tasks[4:])
    assert isinstance(out[4], TaskFailure) and out[4].label == "the killer"
    assert out[4].line() == "the killer: failed: its worker process died while running it (killed, or out of memory)"
    others = out[:4] + out[5:]
    for got, want in zip(others, serial):
        assert got == want or (isinstance(got, TaskFailure) and "worker process died" in got.message)
    assert sum(not isinstance(g, TaskFailure) for g in others) >= 4  # the other worker's went on


def test_an_unreachable_scheduler_is_one_line():
    ex = Executor("tcp://127.0.0.1:9", connect_timeout_s=1.0)
    with pytest.raises(PlannerError, match=r"--scheduler tcp://127.0.0.1:9: no Dask scheduler answered within 1 s"):
        ex.__enter__()


@pytest.mark.parametrize("kwargs, message", [
    ({"workers": -1}, "--workers -1: expected 0"),
    ({"scheduler": "tcp://127.0.0.1:8786", "workers": 0}, "serial runs need no scheduler"),
])
def test_bad_executor_options(kwargs, message):
    with pytest.raises(PlannerError, match=message):
        Executor(**kwargs)
