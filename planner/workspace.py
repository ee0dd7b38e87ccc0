"""The workspace folder that chains the commands (default ``./planner-work``).

Artefacts are plain files: a CSV table plus a JSON sidecar (units, inputs, config used,
package version, hashes). Writes are atomic: every file of an artefact is written to a
temporary name first and renamed into place only when all of them are complete, so a
killed or failed command never leaves a table that looks finished.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import planner
from planner.errors import PlannerError

DEFAULT_WORK = Path("planner-work")
LOCK_NAME = ".planner.lock"  # planner.locks: writers of artefacts exclusive, a run's inputs shared
LOCK_WAIT_S = 60.0  # the longest a command waits for the workspace's lock (a run reads for ~1 s)
_UMASK = os.umask(0)
os.umask(_UMASK)


@dataclass(frozen=True)
class Workspace:
    root: Path

    def path(self, name: str) -> Path:
        return self.root / name

    def ensure(self) -> "Workspace":
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise PlannerError(f"{self.root}: cannot create workspace ({exc.strerror})") from None
        return self

    @contextlib.contextmanager
    def reading(self) -> Iterator[None]:
        """Hold the workspace's lock shared: no command renames artefacts into place meanwhile,
        so what is read (and hashed) in the block is one consistent set of them."""
        with _locked(self.root / LOCK_NAME, exclusive=False):
            yield

    def require(self, name: str, made_by: str) -> Path:
        """Path of an artefact that an earlier command must have written."""
        p = self.path(name)
        if not p.exists():
            raise PlannerError(f"{p}: not found; run `{made_by}` first (or pass --work DIR)")
        return p


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def why_not_written(exc: OSError) -> str:
    """An OSError of a write in words a user acts on (disk full, read-only, a file size limit)."""
    import errno

    words = {errno.ENOSPC: "the disk is full", errno.EROFS: "the file system is read-only",
             errno.EACCES: "permission denied (a read-only folder?)", errno.EPERM: "not permitted",
             errno.EFBIG: "file too large (a file size limit: ulimit -f?)", errno.EDQUOT: "disk quota exceeded"}
    return words.get(exc.errno, exc.strerror or exc.__class__.__name__)


@contextlib.contextmanager
def atomic_files(*paths: Path) -> Iterator[list[Path]]:
    """Yield temporary paths to write; on success rename all of them into place.

    On an exception every temporary file is removed and the targets are untouched.
    """
    temps = []
    try:
        for p in paths:
            p = Path(p)
            # Checked before anything is written: a folder in the way would fail the rename
            # after the first file of a pair is already in place.
            if p.is_dir():
                raise PlannerError(f"{p}: is a folder, expected a file to write")
            try:
                p.parent.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
            except OSError as exc:
                raise PlannerError(f"{p}: cannot write: {why_not_written(exc)}") from None
            os.close(fd)
            os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; artefacts are ordinary files
            temps.append(Path(tmp))
        try:
            yield temps
        except OSError as exc:  # writing a temporary file: the disk is full, read-only, a size limit...
            named = {str(t): p for t, p in zip(temps, paths)}
            raise PlannerError(f"{named.get(str(exc.filename), paths[0])}: cannot write: {why_not_written(exc)}; "
                               "the previous file is kept") from None
        # The sidecar (last path) is renamed last: a table without its sidecar is incomplete. In a
        # workspace the renames hold its lock, so that two commands writing the same artefact
        # leave one's pair, never a table of one with the sidecar of the other, and a run reading
        # its inputs sees them all from before or all from after.
        folder = Path(paths[0]).parent
        workspace = any(Path(p).name == "layers.csv" for p in paths) or any(
            (folder / name).exists() for name in (LOCK_NAME, "layers.csv"))
        with _locked(folder / LOCK_NAME, exclusive=True) if workspace else contextlib.nullcontext():
            for tmp, p in zip(temps, paths):
                try:
                    os.replace(tmp, p)
                except OSError as exc:
                    raise PlannerError(f"{p}: cannot write: {why_not_written(exc)}") from None
        temps = []
    finally:
        for tmp in temps:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


@contextlib.contextmanager
def _locked(path: Path, exclusive: bool) -> Iterator[None]:
    from planner import locks

    try:
        release = locks.acquire(path, exclusive=exclusive, wait_s=LOCK_WAIT_S,
                                command="planner (writing artefacts)" if exclusive else "planner run (reading its inputs)")
    except locks.LockBusy as busy:
        raise PlannerError(f"{path.parent}: the workspace has been locked by {busy.who()} for {LOCK_WAIT_S:g} s; "
                           "try again when it is done") from None
    except OSError as exc:
        raise PlannerError(f"{path}: cannot lock the workspace ({exc.strerror or exc.__class__.__name__})") from None
    try:
        yield
    finally:
        release()


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_files(path) as (tmp,):
        tmp.write_text(text, encoding="utf-8")


def csv_text(columns: dict[str, list], formats: dict[str, str] | None = None) -> str:
    """CSV of equal-length columns; floats written with ``formats[name]`` or repr precision."""
    formats = formats or {}
    names = list(columns)
    n = len(columns[names[0]]) if names else 0
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(names)
    cols = []
    for name in names:
        fmt = formats.get(name)
        values = columns[name]
        if len(values) != n:
            raise ValueError(f"column {name} has {len(values)} rows, expected {n}")
        if fmt:
            cols.append([format(v, fmt) for v in values])
        else:
            cols.append([repr(float(v)) if isinstance(v, float) else str(v) for v in values])
    writer.writerows(zip(*cols))
    return buf.getvalue()


def read_csv_rows(path: Path, columns, what: str, make: str, rerun: str) -> tuple[list[str], list[list[str]]]:
    """Header and rows of an artefact CSV that must hold ``columns``, every row as wide as the
    header and at least one row; anything else is a one-line PlannerError naming the file.
    ``what`` names the artefact ("layer table"), ``make`` the command line that writes it
    (for a missing file), ``rerun`` the command (for a damaged one)."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:  # -sig: a spreadsheet's byte-order mark
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise PlannerError(f"{path}: not found; run `{make}` first") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlannerError(f"{path}: cannot read {what} ({exc.__class__.__name__})") from None
    if not rows:
        raise PlannerError(f"{path}: empty {what}")
    header, body = rows[0], rows[1:]
    missing = [c for c in columns if c not in header]
    if missing:
        raise PlannerError(f"{path}: missing column(s) {', '.join(missing)}")
    for line, r in enumerate(body, start=2):
        if len(r) != len(header):
            raise PlannerError(f"{path}: line {line}: {len(r)} fields, the header has {len(header)} "
                               f"(truncated or damaged; rerun `{rerun}`)")
    if not body:
        raise PlannerError(f"{path}: header but no rows (truncated or damaged; rerun `{rerun}`)")
    return header, body


def whole_numbers(path: Path, name: str, values: list[str], arr, rerun: str):
    """Column ``name`` of an artefact CSV (its text ``values``, parsed as floats in ``arr``) as
    int64: a layer number or a count with a fraction is refused (astype would truncate 1.5 to 1),
    naming the file, the line and the column."""
    import numpy as np

    bad = np.flatnonzero(~np.isfinite(arr) | (arr != np.round(arr)) | (np.abs(arr) > 2.0**53))
    if bad.size:
        i = bad[0]
        raise PlannerError(f"{path}: line {i + 2}: {name} = {values[i]}: expected a whole number "
                           f"(damaged; rerun `{rerun}`)")
    return arr.astype(np.int64)


def shown_path(path, root: Path) -> str:
    """A path as an artefact records it, never absolute (issue 17 item 9): relative to the
    workspace ``root`` when inside it, ``planner/...`` for a file shipped with the planner (the
    built-in models), else relative to ``root`` (``../parts/x.stl``)."""
    if path is None:
        return None
    text = str(path)
    p = Path(text)
    if not p.is_absolute():
        return text
    package = Path(planner.__file__).resolve().parent
    for base, prefix in ((Path(root).resolve(), ""), (package, "planner/")):
        try:
            return prefix + p.resolve().relative_to(base).as_posix()
        except ValueError:
            pass
    return os.path.relpath(p.resolve(), Path(root).resolve())


def sidecar(kind: str, units: dict[str, str], **extra) -> dict:
    """The common head of every JSON sidecar."""
    return {"artefact": kind, "planner_version": planner.__version__, "units": units, **extra}


# Columns without a physical unit, and what they hold instead (issue 17 item 9: every column of
# every sidecar says its unit).
_UNITLESS = {"part": "text (part id)", "layer": "1 (layer number, from 1)", "mode": "text", "note": "text",
             "contours": "1 (count)", "hatch_vectors": "1 (count)", "support_hatch_vectors": "1 (count)",
             "fallback": "1 (0 or 1)"}
# A column's unit from its name's suffix (style.md: names carry units), longest first.
_SUFFIX_UNITS = (("_w_per_k", "W/K"), ("_k_per_w", "K/W"), ("_mm2", "mm^2"), ("_m2", "m^2"), ("_mm", "mm"),
                 ("_kj", "kJ"), ("_j", "J"), ("_w", "W"), ("_k", "K"), ("_s", "s"), ("_h", "h"), ("_min", "min"),
                 ("_deg", "deg"), ("_pct", "%"))


def column_units(columns, units: dict[str, str]) -> dict[str, str]:
    """``units`` completed for every column: the unitless ones said, the rest from the name's
    suffix; a column neither covers is a bug (ValueError)."""
    out = dict(units)
    for c in columns:
        if c in out:
            continue
        if c in _UNITLESS:
            out[c] = _UNITLESS[c]
            continue
        unit = next((u for suffix, u in _SUFFIX_UNITS if c.endswith(suffix)), None)
        if unit is None:
            raise ValueError(f"column {c!r} has no unit: name it with a unit suffix or add it to the sidecar's units")
        out[c] = unit
    return out


def write_artefact(csv_path: Path, table_text: str, meta: dict) -> None:
    """Write a CSV and its ``.json`` sidecar atomically, as a pair; the sidecar's ``units``
    name every column of the CSV."""
    json_path = csv_path.with_suffix(".json")
    meta = dict(meta)
    header = next(csv.reader(io.StringIO(table_text.split("\n", 1)[0])), [])
    meta["units"] = column_units(header, meta.get("units") or {})
    meta["table"] = csv_path.name
    meta["table_sha256"] = sha256_bytes(table_text.encode("utf-8"))
    with atomic_files(csv_path, json_path) as (tmp_csv, tmp_json):
        tmp_csv.write_text(table_text, encoding="utf-8")
        tmp_json.write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")


def read_sidecar(csv_path: Path) -> dict:
    json_path = Path(csv_path).with_suffix(".json")
    try:
        return json.loads(json_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PlannerError(f"{json_path}: sidecar missing; the table may be incomplete, rerun the command that wrote it") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise PlannerError(f"{json_path}: not valid JSON") from None
