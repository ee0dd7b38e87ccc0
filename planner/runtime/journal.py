"""The run journal: one SQLite file per run (``runs/<id>/journal.sqlite``, WAL), everything a
run decides and measures, one transaction per layer, so a run killed at any instant leaves every
finished layer intact and nothing of the unfinished one. The machine's and the controller's
state after each layer is stored in the same transaction, which is what ``planner run
--resume`` continues from.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import sqlite3
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.errors import PlannerError
from planner.workspace import _UMASK

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS layers (
    layer INTEGER PRIMARY KEY, mode TEXT NOT NULL, power_changed INTEGER NOT NULL,
    idt_s REAL NOT NULL, snapshots INTEGER NOT NULL, t_start_s REAL NOT NULL,
    t_exposed_s REAL NOT NULL, t_recoated_s REAL NOT NULL, t_end_s REAL NOT NULL,
    warnings TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS part_layers (
    layer INTEGER NOT NULL, part TEXT NOT NULL, power_w REAL NOT NULL, ilt_k REAL,
    pre_idt_k REAL, exposure_s REAL NOT NULL, energy_j REAL NOT NULL, mode TEXT NOT NULL,
    fallback INTEGER NOT NULL DEFAULT 0, PRIMARY KEY (layer, part)
);
CREATE TABLE IF NOT EXISTS snapshots (
    layer INTEGER NOT NULL, seq INTEGER NOT NULL, part TEXT NOT NULL, time_s REAL NOT NULL,
    ilt_k REAL, fault TEXT NOT NULL DEFAULT '', PRIMARY KEY (layer, seq, part)
);
CREATE TABLE IF NOT EXISTS events (
    layer INTEGER, time_s REAL, level TEXT NOT NULL, message TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS state (layer INTEGER PRIMARY KEY, machine BLOB, controller TEXT);
CREATE TABLE IF NOT EXISTS policy_layers (layer INTEGER PRIMARY KEY, record TEXT NOT NULL);
"""


RESUMED_AFTER = "resumed after layer"  # the info event :meth:`Journal.resumed` writes


@dataclass
class LayerRecord:
    """What one plate layer adds to the journal; filled by the run loop, committed at once."""

    layer: int
    mode: str
    t_start_s: float
    power_changed: bool = False
    idt_s: float = 0.0
    t_exposed_s: float = float("nan")
    t_recoated_s: float = float("nan")
    t_end_s: float = float("nan")
    parts: dict[str, dict] = field(default_factory=dict)  # part -> power_w, ilt_k, pre_idt_k, exposure_s, energy_j, mode, fallback
    snapshots: list[tuple[int, str, float, float | None, str]] = field(default_factory=list)  # seq, part, t, ilt, fault
    events: list[tuple[float, str, str]] = field(default_factory=list)  # time, level, message
    policy: dict | None = None  # the policy's record of the layer (policy_layers), JSON-able
    camera_fault: str = ""  # the last failed camera read's reasons, "part: reason; ..." (also in its warning)

    def warn(self, time_s: float, message: str) -> None:
        self.events.append((time_s, "warning", message))


def _reads(method):
    """A journal read that meets a damaged database says so in one line, naming the file."""
    @functools.wraps(method)
    def read(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except sqlite3.DatabaseError as exc:
            raise PlannerError(f"{self.path}: not a readable run journal ({exc})") from None

    return read


class Journal:
    """A run's journal, open for writing (or reading).

    Tables (times in s since the run's start, temperatures in K, powers in W):

    * ``meta(key, value)``: JSON values: run id, mode, seed, config, layer-table hash, parts...
    * ``layers(layer, mode, power_changed, idt_s, snapshots, t_start_s, t_exposed_s,
      t_recoated_s, t_end_s, warnings)``: one row per plate layer.
    * ``part_layers(layer, part, power_w, ilt_k, pre_idt_k, exposure_s, energy_j, mode,
      fallback)``: one row per part and layer; ``ilt_k`` is measured just before the layer's
      exposure, ``pre_idt_k`` after its recoat, before the dwell.
    * ``snapshots(layer, seq, part, time_s, ilt_k, fault)``: every camera reading.
    * ``events(layer, time_s, level, message)``: warnings and notes.
    * ``state(layer, machine, controller)``: state after the layer (blobs) for resume.
    * ``policy_layers(layer, record)``: what the policy says about the layer, JSON (the MPC's
      solve status, solve and total ms, fallback; the online model's parameters), for layers
      whose policy keeps such a record.
    """

    def __init__(self, path: Path, create: bool = False, readonly: bool = False):
        """``readonly``: for readers (export, report): never writes, so a journal in a read-only
        folder or on a read-only medium is read all the same."""
        self.path = Path(path)
        if not create and not self.path.exists():
            raise PlannerError(f"{self.path}: no such run journal")
        if readonly:
            self.db = _open_readonly(self.path)
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(self.path, isolation_level=None)  # explicit transactions
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable at each commit's checkpoint, fast
            if create:
                self.db.executescript(SCHEMA)
            else:
                self.db.execute("SELECT 1 FROM layers LIMIT 1")
        except sqlite3.DatabaseError as exc:
            raise PlannerError(f"{self.path}: not a readable run journal ({exc})") from None

    @classmethod
    def create(cls, path: Path, meta: dict) -> "Journal":
        """A new journal at ``path`` with its schema and ``meta``, complete or not at all.

        Both are written in one transaction to a temporary file beside ``path``, which is renamed
        into place: a run killed while it creates its journal leaves no journal (and at most a
        temporary file that the next start removes), never one without tables or meta, which
        `--resume` could not continue and a new start would not replace (issue 17, item 1).
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_leftovers(path)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            db = sqlite3.connect(tmp, isolation_level=None)
            try:
                db.execute("BEGIN IMMEDIATE")
                for statement in SCHEMA.split(";"):
                    if statement.strip():
                        db.execute(statement)
                db.executemany("INSERT INTO meta VALUES (?, ?)",
                               [(k, json.dumps(v, default=_json_default)) for k, v in meta.items()])
                db.execute("COMMIT")
            finally:
                db.close()
            with open(tmp, "rb+") as fh:  # the pages on disk before the name points at them
                os.fsync(fh.fileno())
            os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; a journal is an ordinary file
            os.replace(tmp, path)
        except sqlite3.DatabaseError as exc:
            raise PlannerError(f"{path}: cannot create the run journal ({exc})") from None
        except OSError as exc:
            raise PlannerError(f"{path}: cannot create the run journal ({exc.strerror or exc.__class__.__name__})") from None
        finally:
            remove_leftovers(path)
        return cls(path)

    def close(self) -> None:
        self.db.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # -- writing ---------------------------------------------------------------------------

    def set_meta(self, **items) -> None:
        with self._tx():
            for key, value in items.items():
                self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value, default=_json_default)))

    def commit_layer(self, rec: LayerRecord, machine_state: bytes | None, controller_state: dict | None) -> None:
        """Write one layer, its snapshots, events and the state after it, atomically."""
        with self._tx():
            self.db.execute(
                "INSERT INTO layers VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (rec.layer, rec.mode, int(rec.power_changed), rec.idt_s, len({s[0] for s in rec.snapshots}),
                 rec.t_start_s, rec.t_exposed_s, rec.t_recoated_s, rec.t_end_s,
                 "; ".join(m for _, lvl, m in rec.events if lvl == "warning")),
            )
            self.db.executemany(
                "INSERT INTO part_layers VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [(rec.layer, part, v["power_w"], _nullable(v.get("ilt_k")), _nullable(v.get("pre_idt_k")),
                  v["exposure_s"], v["energy_j"], v.get("mode", rec.mode), int(v.get("fallback", False)))
                 for part, v in rec.parts.items()],
            )
            self.db.executemany(
                "INSERT INTO snapshots VALUES (?, ?, ?, ?, ?, ?)",
                [(rec.layer, seq, part, t, _nullable(ilt), fault) for seq, part, t, ilt, fault in rec.snapshots],
            )
            self.db.executemany(
                "INSERT INTO events VALUES (?, ?, ?, ?)", [(rec.layer, t, lvl, msg) for t, lvl, msg in rec.events]
            )
            if rec.policy is not None:
                self.db.execute("INSERT INTO policy_layers VALUES (?, ?)",
                                (rec.layer, json.dumps(rec.policy, default=_json_default)))
            self.db.execute(
                "INSERT INTO state VALUES (?, ?, ?)",
                (rec.layer, machine_state, json.dumps(controller_state, default=_json_default) if controller_state is not None else None),
            )
            # Only the latest state is needed to resume; older ones would grow the file.
            self.db.execute("DELETE FROM state WHERE layer < ?", (rec.layer,))

    def finish(self, warnings: list[str], **items) -> None:
        """The end of a session in one transaction: ``warnings`` as events at the last layer, and
        the meta ``items`` (``finished``, ``metrics``, ``checks``): a kill leaves all or none."""
        last = self.last_layer()
        with self._tx():
            for message in warnings:
                self.db.execute("INSERT INTO events VALUES (?, ?, ?, ?)", (last, None, "warning", message))
            for key, value in items.items():
                self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value, default=_json_default)))

    def resumed(self, layer: int, time_s: float) -> None:
        """Mark that the run resumes after ``layer`` (an info event; :meth:`resumed_after`)."""
        self.event(layer, time_s, "info", f"{RESUMED_AFTER} {layer}")

    def event(self, layer: int | None, time_s: float | None, level: str, message: str) -> None:
        with self._tx():
            self.db.execute("INSERT INTO events VALUES (?, ?, ?, ?)", (layer, time_s, level, message))

    class _Tx:
        """One transaction; a write the disk refuses (full, read-only, a file size limit) is one line
        naming the journal, the transaction rolled back (the layers before it stay intact)."""

        def __init__(self, journal: "Journal"):
            self.journal = journal

        def __enter__(self):
            try:
                self.journal.db.execute("BEGIN IMMEDIATE")
            except sqlite3.DatabaseError as exc:
                raise self.journal._cannot_write(exc) from None

        def __exit__(self, exc_type, exc, tb):
            if exc_type is None:
                try:
                    self.journal.db.execute("COMMIT")
                    return False
                except sqlite3.DatabaseError as failed:
                    exc = failed
            with contextlib.suppress(sqlite3.Error):
                self.journal.db.execute("ROLLBACK")
            if isinstance(exc, sqlite3.DatabaseError):
                raise self.journal._cannot_write(exc) from None
            return False

    def _tx(self):
        return Journal._Tx(self)

    def _cannot_write(self, exc: Exception) -> PlannerError:
        hint = ": a full disk or a read-only folder?" if isinstance(exc, sqlite3.OperationalError) else ""
        return PlannerError(f"{self.path}: cannot write the run journal ({exc}{hint}); "
                            f"what it holds is intact: resume with `planner run --resume {self.path.parent.name}` "
                            "once it can be written", exit_code=4)

    # -- reading (a damaged file, e.g. cut short by a full disk, is a PlannerError: _reads) ----

    @_reads
    def meta(self) -> dict:
        meta = {k: json.loads(v) for k, v in self.db.execute("SELECT key, value FROM meta")}
        if "run" not in meta:  # every journal's meta names its run: without it, mode and config are gone too
            rid = self.path.parent.name
            raise PlannerError(f"{self.path}: the run's journal has no meta (its mode, settings and config are "
                               "gone: killed while an older planner created it, or damaged), so it cannot be resumed "
                               f"or reported; start the run again (`planner run ... --id {rid}` keeps this file as "
                               f"{WITHOUT_META})")
        return meta

    @_reads
    def last_layer(self) -> int:
        row = self.db.execute("SELECT MAX(layer) FROM layers").fetchone()
        return int(row[0]) if row and row[0] is not None else 0

    @_reads
    def last_state(self) -> tuple[int, bytes | None, dict | None]:
        row = self.db.execute("SELECT layer, machine, controller FROM state ORDER BY layer DESC LIMIT 1").fetchone()
        if row is None:
            return 0, None, None
        return int(row[0]), row[1], (json.loads(row[2]) if row[2] is not None else None)

    @_reads
    def layers(self) -> dict[str, np.ndarray]:
        cur = self.db.execute("SELECT * FROM layers ORDER BY layer")
        return _columns(cur)

    @_reads
    def part_layers(self, part: str | None = None) -> dict[str, np.ndarray]:
        if part is None:
            cur = self.db.execute("SELECT * FROM part_layers ORDER BY part, layer")
        else:
            cur = self.db.execute("SELECT * FROM part_layers WHERE part = ? ORDER BY layer", (part,))
        return _columns(cur)

    @_reads
    def snapshots(self) -> dict[str, np.ndarray]:
        return _columns(self.db.execute("SELECT * FROM snapshots ORDER BY layer, seq, part"))

    @_reads
    def policy_layers(self) -> dict[int, dict]:
        """layer -> the policy's record of it (empty for policies that keep none, or old journals)."""
        try:
            rows = self.db.execute("SELECT layer, record FROM policy_layers ORDER BY layer").fetchall()
        except sqlite3.OperationalError:  # a journal from before the table existed
            return {}
        return {int(k): json.loads(v) for k, v in rows}

    @_reads
    def events(self) -> list[tuple]:
        return list(self.db.execute("SELECT layer, time_s, level, message FROM events ORDER BY rowid"))

    @_reads
    def resumed_after(self) -> list[int]:
        """The layers after which the run was resumed (its sessions' boundaries)."""
        rows = self.db.execute("SELECT layer FROM events WHERE level = 'info' AND message = ? || ' ' || layer",
                               (RESUMED_AFTER,))
        return sorted({int(k) for (k,) in rows})

    @_reads
    def dump(self) -> dict:
        """Everything but the state blobs, for comparing two runs."""
        return {
            "layers": [tuple(r) for r in self.db.execute("SELECT * FROM layers ORDER BY layer")],
            "part_layers": [tuple(r) for r in self.db.execute("SELECT * FROM part_layers ORDER BY layer, part")],
            "snapshots": [tuple(r) for r in self.db.execute("SELECT * FROM snapshots ORDER BY layer, seq, part")],
            "events": [tuple(r) for r in self.db.execute(
                "SELECT layer, time_s, level, message FROM events WHERE level != 'info' ORDER BY layer, time_s, message")],
        }


def _open_readonly(path: Path) -> sqlite3.Connection:
    """A connection that never writes (a read-only folder or medium reads all the same). A closed
    journal has no write-ahead log beside it: opened as immutable, SQLite needs no -shm file either,
    which it could not create in a read-only folder. A journal with a log (a run going on, or killed)
    is opened read-only; that needs its -shm file, or a folder where SQLite can make one."""
    uri = path.resolve().as_uri()
    wal = Path(f"{path}-wal")
    live = wal.exists() and wal.stat().st_size > 0
    try:
        db = sqlite3.connect(f"{uri}?{'mode=ro' if live else 'immutable=1'}", uri=True, isolation_level=None)
        db.execute("SELECT 1 FROM layers LIMIT 1")
        return db
    except sqlite3.DatabaseError as exc:
        hint = ("" if not live or os.access(path.parent, os.W_OK) else
                ": the write-ahead log a killed run left needs its folder writable (copy the run folder elsewhere)")
        raise PlannerError(f"{path}: not a readable run journal ({exc}){hint}") from None


def is_stub(path: Path) -> bool:
    """Whether ``path`` is the journal of a run killed while it created it, by a planner from before
    journals were created whole (an empty file, or tables without meta or layers): nothing was built
    and the run can be started again. Read-only; a damaged file is not a stub."""
    try:
        con = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True)
        try:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            return not any(name in tables and con.execute(f"SELECT COUNT(*) FROM {name}").fetchone()[0]
                           for name in ("meta", "layers"))
        finally:
            con.close()
    except sqlite3.Error:
        return False


WITHOUT_META = "journal-without-meta.sqlite"  # where a new start with the same id keeps such a journal


def lacks_meta(path: Path) -> bool:
    """Whether the journal at ``path`` has layers but no meta (see Journal.meta); read-only."""
    try:
        con = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True)
        try:
            return con.execute("SELECT COUNT(*) FROM meta WHERE key = 'run'").fetchone()[0] == 0
        finally:
            con.close()
    except sqlite3.Error:
        return False


def set_aside(path: Path) -> Path:
    """Move a journal without meta (and its WAL) out of the way of a new start; returns where."""
    target = Path(path).with_name(WITHOUT_META)
    for suffix in ("", "-wal", "-shm"):
        src = Path(f"{path}{suffix}")
        if src.exists():
            os.replace(src, Path(f"{target}{suffix}"))
    return target


def remove(path: Path) -> None:
    """Remove a journal file with its WAL and shared-memory files."""
    for p in (Path(path), Path(f"{path}-wal"), Path(f"{path}-shm"), Path(f"{path}-journal")):
        try:
            p.unlink()
        except FileNotFoundError:
            pass


def remove_leftovers(path: Path) -> None:
    """Remove the temporary files of a journal creation that was killed (``.NAME.*.tmp*``)."""
    path = Path(path)
    for leftover in path.parent.glob(f".{path.name}.*.tmp*"):
        try:
            leftover.unlink()
        except OSError:
            pass


def _columns(cur) -> dict[str, np.ndarray]:
    names = [d[0] for d in cur.description]
    rows = cur.fetchall()
    out = {}
    for j, name in enumerate(names):
        values = [r[j] for r in rows]
        if values and all(isinstance(v, str) for v in values):
            out[name] = np.array(values, dtype=object)
        else:
            out[name] = np.array([np.nan if v is None else v for v in values], dtype=float)
    return out


def _nullable(v):
    if v is None:
        return None
    v = float(v)
    return v if np.isfinite(v) else None


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
