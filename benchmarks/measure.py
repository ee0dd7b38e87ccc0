"""What every benchmark measures the same way: wall times of repeated calls, and the CPU."""

from __future__ import annotations

import platform
import statistics
import time
from pathlib import Path


def timings(fn, reps: int, warmup: int = 1) -> tuple[list[float], object]:
    """(wall seconds of each of ``reps`` calls, the last result), after ``warmup`` untimed calls."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return times, out


def timings_cpu(fn, reps: int, warmup: int = 1) -> tuple[list[float], list[float], object]:
    """(wall seconds, process CPU seconds of each of ``reps`` calls, the last result) after
    ``warmup`` untimed calls: on a shared machine the CPU time says what the wall time would be
    without the other processes."""
    out = None
    for _ in range(warmup):
        out = fn()
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return wall, cpu, out


def median_time(fn, reps: int, warmup: int = 1) -> tuple[float, object]:
    """(median wall seconds over ``reps`` calls, the last result), after ``warmup`` untimed calls."""
    times, out = timings(fn, reps, warmup)
    return statistics.median(times), out


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
