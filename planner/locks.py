"""Locks that end with their process: ``fcntl.flock`` on a small lock file.

A run holds its journal's lock (``runs/<id>/journal.lock``) from before it creates or opens the
journal until it has closed it, so a second run with the same id, two resumes at once, or a
resume while the run goes on are refused, naming the holder. Commands that write a workspace's
artefacts hold the workspace's lock (``WORK/.planner.lock``) exclusively while they rename their
files into place, and a run holds it shared while it reads and hashes its inputs, so a run never
starts on half of a new plan or layer table (issue 18, row 1).

The kernel drops an flock when the process that holds it ends, however it ends (SIGKILL, a
crash, a power cut of the host): a lock is never stale. The file itself stays; its holder
writes its pid, host and command into it for the message of whoever finds the lock taken.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Callable, Iterator

_UMASK = os.umask(0)
os.umask(_UMASK)

# Locks this process holds: resolved path -> [fd, count]. A second acquisition of a lock the
# process already holds nests (a new open file description would conflict with our own flock).
_held: dict[str, list] = {}


class LockBusy(Exception):
    """The lock at ``path`` is held by another process; ``holder``: what it wrote (or None)."""

    def __init__(self, path: Path, holder: dict | None):
        super().__init__(str(path))
        self.path = path
        self.holder = holder

    def who(self) -> str:
        """'pid 1234 on host h (planner run ..., since ...)', or what is known of it."""
        h = self.holder
        if not h:
            return "another process (it has not said which yet)"
        since = f", since {h['since']}" if h.get("since") else ""
        command = f" ({h['command']}{since})" if h.get("command") else (f" (since {h['since']})" if since else "")
        return f"pid {h.get('pid', '?')} on host {h.get('host', '?')}{command}"


def acquire(path: Path, exclusive: bool = True, wait_s: float = 0.0, command: str | None = None) -> Callable[[], None]:
    """Take the lock at ``path`` (the file and its folder are made if missing); returns its release.

    ``exclusive``: one holder (who writes its pid, host and ``command`` into the file); else
    shared with other shared holders. Waits up to ``wait_s`` for it, then raises LockBusy.
    """
    path = Path(path)
    key = str(path.resolve())
    if key in _held:
        _held[key][1] += 1

        def release_nested():
            _held[key][1] -= 1

        return release_nested
    fd = _acquire(path, exclusive, wait_s)
    if exclusive:
        _write_holder(fd, command)
    _held[key] = [fd, 1]

    def release():
        if _held.pop(key, None) is not None:
            os.close(fd)  # drops the flock

    return release


@contextlib.contextmanager
def hold(path: Path, exclusive: bool = True, wait_s: float = 0.0, command: str | None = None) -> Iterator[None]:
    """The lock at ``path`` for the block (see acquire)."""
    release = acquire(path, exclusive, wait_s, command)
    try:
        yield
    finally:
        release()


def busy(path: Path) -> LockBusy | None:
    """Whether another process holds the lock at ``path`` (in any mode); never waits or creates."""
    path = Path(path)
    if str(path.resolve()) in _held:
        return None
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return LockBusy(path, read_holder(path))
    except OSError:
        return None
    finally:
        os.close(fd)
    return None


def read_holder(path: Path) -> dict | None:
    """What the lock's holder wrote into it; None if nothing readable (yet)."""
    for _ in range(10):  # the holder truncates, then writes: an empty read may be that instant
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
            if isinstance(data, dict):
                return data
        except (OSError, ValueError):
            pass
        time.sleep(0.005)
    return None


def _acquire(path: Path, exclusive: bool, wait_s: float) -> int:
    mode = (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB
    deadline = time.monotonic() + max(wait_s, 0.0)
    while True:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666 & ~_UMASK)
        try:
            while True:
                try:
                    fcntl.flock(fd, mode)
                    break
                except BlockingIOError:
                    if time.monotonic() >= deadline:
                        raise LockBusy(path, read_holder(path)) from None
                    time.sleep(0.02)
            # The file may have been removed (a run folder cleaned up) while we waited for it:
            # only the lock of the file that is in place counts.
            mine = os.fstat(fd)
            try:
                now = os.stat(path)
            except FileNotFoundError:
                now = None
            if now is not None and (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
                return fd
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)


def _write_holder(fd: int, command: str | None) -> None:
    record = {"pid": os.getpid(), "host": socket.gethostname(),
              "since": dt.datetime.now().isoformat(timespec="seconds"),
              "command": command or " ".join(["planner", *sys.argv[1:3]])}
    data = (json.dumps(record) + "\n").encode("utf-8")
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
    except OSError:
        pass  # the lock holds without its note (a full disk): the message says less
