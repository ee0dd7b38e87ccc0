"""The build log: one row per part and layer, what `planner run` writes and `planner fit` reads.

Format and time line: docs/build-log.md. Columns (units in the names):

    part, layer, power_w, idt_s, ilt_k            required
    exposure_s, pre_idt_k, mode                   optional; other columns are ignored

ilt_k is measured just before the layer's exposure (empty where it was not measured, e.g. a
section too small for the camera); idt_s is the dwell after the layer's recoat
(so row k's power and dwell lead to row k+1's ilt_k); pre_idt_k is the temperature after the
layer's recoat, before that dwell (empty where not measured).

Every problem is a :class:`PlannerError` naming the file, the column and the line (or part and
layer) so that the user can fix the file.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from planner.errors import PlannerError

REQUIRED = ("part", "layer", "power_w", "idt_s", "ilt_k")
OPTIONAL = ("exposure_s", "pre_idt_k", "mode")
TEMPERATURE_COLUMNS = ("ilt_k", "pre_idt_k")
UNITS = {"power_w": "W", "idt_s": "s", "ilt_k": "K", "exposure_s": "s", "pre_idt_k": "K"}

# A measured surface on a part standing on the plate is never colder than the chamber; a
# column more than this below the ambient temperature is almost surely in Celsius.
_CELSIUS_MARGIN_K = 10.0
_DEFAULT_AMBIENT_K = 293.15


@dataclass(frozen=True)
class BuildLog:
    """A validated build log, rows sorted by part (first appearance) then layer.

    Arrays of shape (n_rows,): part (object), layer (int), power_w [W], idt_s [s], ilt_k [K];
    exposure_s [s] or None (take it from the layer table); pre_idt_k [K] (NaN where not
    measured) or None; mode (object, "" where empty) or None. ``line`` is each row's line in the
    source file (1 = header), or its 0-based index for logs built from arrays.
    """

    part: np.ndarray
    layer: np.ndarray
    power_w: np.ndarray
    idt_s: np.ndarray
    ilt_k: np.ndarray
    exposure_s: np.ndarray | None = None
    pre_idt_k: np.ndarray | None = None
    mode: np.ndarray | None = None
    line: np.ndarray | None = None
    source: str = "log"

    def __len__(self) -> int:
        return len(self.layer)

    @property
    def parts(self) -> list[str]:
        seen: dict[str, None] = {}
        for p in self.part:
            seen.setdefault(str(p), None)
        return list(seen)

    def of_part(self, part: str) -> "BuildLog":
        mask = self.part == part
        if not mask.any():
            raise PlannerError(f"{self.source}: no part {part!r} in the log (parts: {', '.join(self.parts)})")
        return self.select_rows(mask)

    def select_rows(self, mask) -> "BuildLog":
        """The rows where ``mask`` (bool, per row) is true; still sorted. Gaps are not re-checked."""
        changes = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                changes[f.name] = v[mask]
        return replace(self, **changes)

    # ---- construction ---------------------------------------------------------------------

    @classmethod
    def from_arrays(
        cls,
        part,
        layer,
        power_w,
        idt_s,
        ilt_k,
        exposure_s=None,
        pre_idt_k=None,
        mode=None,
        source: str = "log",
        ambient_k: float = _DEFAULT_AMBIENT_K,
    ) -> "BuildLog":
        """Validate and sort columns given as arrays (a simulated log, a test)."""
        n = len(layer)
        part_arr = np.asarray([str(p) for p in np.broadcast_to(np.asarray(part, dtype=object), (n,))], dtype=object)
        cols = {
            "layer": np.asarray(layer),
            "power_w": np.broadcast_to(np.asarray(power_w, dtype=float), (n,)).copy(),
            "idt_s": np.broadcast_to(np.asarray(idt_s, dtype=float), (n,)).copy(),
            "ilt_k": np.asarray(ilt_k, dtype=float).copy(),
        }
        if exposure_s is not None:
            cols["exposure_s"] = np.broadcast_to(np.asarray(exposure_s, dtype=float), (n,)).copy()
        if pre_idt_k is not None:
            cols["pre_idt_k"] = np.asarray(pre_idt_k, dtype=float).copy()
        mode_arr = None if mode is None else np.asarray([str(m) for m in np.broadcast_to(np.asarray(mode, dtype=object), (n,))], dtype=object)
        return cls._validated(source, part_arr, cols, mode_arr, np.arange(n), ambient_k, from_file=False)

    @classmethod
    def from_csv(cls, path, ambient_k: float = _DEFAULT_AMBIENT_K) -> "BuildLog":
        """Read and validate a build-log CSV; ``ambient_k`` is the chamber temperature used to
        recognise a temperature column written in Celsius."""
        path = Path(path)
        src = str(path)
        try:
            with open(path, newline="", encoding="utf-8-sig") as fh:
                rows = list(csv.reader(fh))
        except FileNotFoundError:
            raise PlannerError(f"{src}: build log not found") from None
        except IsADirectoryError:
            raise PlannerError(f"{src}: is a directory, expected a build-log CSV") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise PlannerError(f"{src}: cannot read build log ({exc.__class__.__name__})") from None
        rows = [r for r in rows if any(c.strip() for c in r)]
        if not rows:
            raise PlannerError(f"{src}: empty build log (expected a header: {', '.join(REQUIRED)})")
        header = [c.strip() for c in rows[0]]
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            hint = ""
            lower = {c.lower(): c for c in header}
            near = [lower[m] for m in missing if m in lower]
            if near:
                hint = f" (column names are case-sensitive: found {', '.join(near)})"
            elif any(c in header for c in ("ilt_c", "ilt", "temperature_c", "pre_idt_c")):
                hint = " (temperatures must be in kelvin, in a column named ilt_k)"
            raise PlannerError(f"{src}: missing column(s) {', '.join(missing)}{hint}")
        dup = sorted({c for c in header if header.count(c) > 1 and c in REQUIRED + OPTIONAL})
        if dup:
            raise PlannerError(f"{src}: column(s) {', '.join(dup)} appear more than once in the header")
        idx = {c: header.index(c) for c in REQUIRED + OPTIONAL if c in header}
        body = rows[1:]
        if not body:
            raise PlannerError(f"{src}: build log has a header but no rows")
        # Line numbers count the (non-blank) lines as the user's editor does, approximately:
        # csv.reader does not report them, blank lines are rare in machine-written logs.
        lines = np.arange(2, len(body) + 2)
        for r, ln in zip(body, lines):
            if len(r) < len(header):
                raise PlannerError(f"{src}: line {ln}: {len(r)} fields, the header has {len(header)}")

        def cell(r, name):
            return r[idx[name]].strip()

        parts = np.array([cell(r, "part") for r in body], dtype=object)
        for p, ln in zip(parts, lines):
            if p == "":
                raise PlannerError(f"{src}: column part, line {ln}: empty part id")
        cols: dict[str, np.ndarray] = {}
        for name in ("layer", "power_w", "idt_s", "ilt_k", "exposure_s", "pre_idt_k"):
            if name not in idx:
                continue
            values = np.empty(len(body))
            for i, (r, ln) in enumerate(zip(body, lines)):
                text = cell(r, name)
                if text == "" and name in ("pre_idt_k", "ilt_k"):
                    values[i] = np.nan  # not measured on this layer (e.g. a section too small for the camera)
                    continue
                if name in TEMPERATURE_COLUMNS and text.strip().lower() in ("nan", "+nan", "-nan", "inf", "+inf", "-inf"):
                    raise PlannerError(f"{src}: column {name}, line {ln} (part {parts[i]}): {text!r} is not a "
                                       "finite number (leave the cell empty where nothing was measured)")
                try:
                    values[i] = float(text)
                except ValueError:
                    where = f"line {ln} (part {parts[i]})"
                    what = "empty" if text == "" else f"{text!r} is not a number"
                    raise PlannerError(f"{src}: column {name}, {where}: {what}") from None
            cols[name] = values
        mode = np.array([cell(r, "mode") for r in body], dtype=object) if "mode" in idx else None
        return cls._validated(src, parts, cols, mode, lines, ambient_k, from_file=True)

    @classmethod
    def _validated(cls, src, parts, cols, mode, lines, ambient_k, from_file) -> "BuildLog":
        n = len(parts)
        if n == 0:
            raise PlannerError(f"{src}: build log has no rows")
        for name, arr in cols.items():
            if len(arr) != n:
                raise PlannerError(f"{src}: column {name} has {len(arr)} rows, expected {n}")
        where = _row_locator(parts, cols["layer"], lines, from_file)
        layer_f = np.asarray(cols["layer"], dtype=float)
        for name, bad, what, counted in _value_checks(cols, layer_f):
            if bad.size:
                more = f" ({bad.size} rows in all)" if counted and bad.size > 1 else ""
                raise PlannerError(f"{src}: column {name}, {where(bad[0])}: {what(bad[0])}{more}")
        for name in TEMPERATURE_COLUMNS:
            if name in cols:
                _check_kelvin(src, name, cols[name], ambient_k, where)

        layer = layer_f.astype(np.int64)
        # Sort by part (first appearance) then layer, keeping file order for the messages.
        order_of_part = {}
        for p in parts:
            order_of_part.setdefault(p, len(order_of_part))
        key = np.array([order_of_part[p] for p in parts])
        order = np.lexsort((layer, key))
        parts, layer, lines = parts[order], layer[order], np.asarray(lines)[order]
        cols = {k: v[order] for k, v in cols.items()}
        mode = None if mode is None else mode[order]
        for p in order_of_part:
            _check_every_layer(src, p, layer[parts == p], lines[parts == p], "line" if from_file else "row")
        return cls(
            part=parts,
            layer=layer,
            power_w=cols["power_w"],
            idt_s=cols["idt_s"],
            ilt_k=cols["ilt_k"],
            exposure_s=cols.get("exposure_s"),
            pre_idt_k=cols.get("pre_idt_k"),
            mode=mode,
            line=lines,
            source=src,
        )

    # ---- output ---------------------------------------------------------------------------

    def columns(self) -> dict[str, list]:
        out: dict[str, list] = {
            "part": [str(p) for p in self.part],
            "layer": self.layer.tolist(),
            "power_w": self.power_w.tolist(),
            "idt_s": self.idt_s.tolist(),
            "ilt_k": self.ilt_k.tolist(),
        }
        if self.exposure_s is not None:
            out["exposure_s"] = self.exposure_s.tolist()
        if self.pre_idt_k is not None:
            out["pre_idt_k"] = ["" if not np.isfinite(v) else repr(float(v)) for v in self.pre_idt_k]
        if self.mode is not None:
            out["mode"] = [str(m) for m in self.mode]
        return out

    def to_csv_text(self) -> str:
        """The log as CSV, floats at full precision (a round trip is exact)."""
        from planner.workspace import csv_text

        return csv_text(self.columns())

    def units(self) -> dict[str, str]:
        return {k: u for k, u in UNITS.items() if k in self.columns()}


def _row_locator(parts, layer, lines, from_file):
    """where(i): the row i of a log as its messages name it, "line 12 (part A, layer 3)"."""

    def where(i):
        ln = f"line {lines[i]}" if from_file else f"row {lines[i]}"
        lay = layer[i]
        lay_txt = f", layer {int(lay)}" if np.isfinite(lay) and float(lay).is_integer() else ""
        return f"{ln} (part {parts[i]}{lay_txt})"

    return where


def _value_checks(cols: dict[str, np.ndarray], layer_f: np.ndarray):
    """The checks of a log's values, one column at a time, in the order they are made: (column,
    the rows that fail it, what is wrong with row i, whether the message counts the rows)."""
    yield ("layer", np.flatnonzero(~np.isfinite(layer_f) | (layer_f != np.floor(layer_f)) | (layer_f < 1)),
           lambda i: f"{float(layer_f[i]):g} is not a layer number (1, 2, ...)", False)
    for name in ("power_w", "idt_s", "ilt_k", "exposure_s"):
        if name not in cols:
            continue
        arr = cols[name]
        # An ILT may be missing (NaN: not measured); it must not be infinite.
        yield (name, np.flatnonzero(np.isinf(arr) if name == "ilt_k" else ~np.isfinite(arr)),
               lambda i, arr=arr: f"{float(arr[i])!r} is not a finite number", True)
        yield name, np.flatnonzero(arr < 0), lambda i, arr=arr: f"{arr[i]:g} is negative", True
    from planner.config import MAX_POWER_W

    power = cols["power_w"]
    yield ("power_w", np.flatnonzero(power > MAX_POWER_W),
           lambda i: (f"{power[i]:g} W is above {MAX_POWER_W:g} W (an LPBF laser delivers up to a few kW): a power in "
                      "mW? (power_w is in W)"), True)
    if "pre_idt_k" in cols:
        pre = cols["pre_idt_k"]
        yield ("pre_idt_k", np.flatnonzero(np.isinf(pre) | (pre < 0)),
               lambda i: f"{float(pre[i])!r} is not a temperature in kelvin", False)


def _check_every_layer(src, part, layer: np.ndarray, lines: np.ndarray, row_word: str) -> None:
    """One part's sorted layer numbers must follow one another: no layer twice, none skipped
    (``lines``: each row's line or row number, named by ``row_word``)."""
    step = np.diff(layer)
    rep = np.nonzero(step == 0)[0]
    if rep.size:
        j = rep[0]
        raise PlannerError(
            f"{src}: part {part}: layer {layer[j]} appears more than once ({row_word}s {lines[j]} and {lines[j + 1]})"
        )
    gap = np.nonzero(step > 1)[0]
    if gap.size:
        j = gap[0]
        lo, hi = layer[j], layer[j + 1]
        missing = f"layer {lo + 1}" if hi - lo == 2 else f"layers {lo + 1}..{hi - 1}"
        raise PlannerError(f"{src}: part {part}: {missing} missing (layers jump from {lo} to {hi}); a log must have every layer")


def _check_kelvin(src, name, values, ambient_k, where) -> None:
    """Refuse a temperature column that looks like Celsius (or is not a temperature at all)."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return
    nonpos = np.nonzero(values <= 0)[0]
    if nonpos.size:
        raise PlannerError(f"{src}: column {name}, {where(nonpos[0])}: {values[nonpos[0]]:g} K is at or below absolute zero")
    median = float(np.median(v))
    low = float(v.min())
    if median < 273.15 or low < ambient_k - _CELSIUS_MARGIN_K:
        i = int(np.nanargmin(values))
        stat = f"median {median:.1f}" if median < 273.15 else f"minimum {low:.1f} at {where(i)}"
        raise PlannerError(
            f"{src}: column {name} looks like Celsius ({stat}, colder than the chamber at {ambient_k:.2f} K); "
            f"write kelvin (add 273.15)"
        )
