"""Common Layer Interface (CLI) files, ASCII, with Aconity's CLI+ parameter lines: the job
(:class:`CliJob` of :class:`CliLayer`), :func:`write_cli` and :func:`read_cli`.

The format is the *Common Layer Interface (CLI), version 2.0* of the Brite-EuRam project
"Rapid Prototyping Techniques" (the spec once hosted at cranfield.ac.uk/aero/rapid/CLI and now
at hmilch.net/downloads/cli_format.html). A file is a header (``$$HEADERSTART`` ...
``$$HEADEREND``) and a geometry section (``$$GEOMETRYSTART`` ... ``$$GEOMETRYEND``) of layers,
each layer a ``$$LAYER/z`` followed by the polylines and hatches of the parts ("labels") in it.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.errors import PlannerError

# Polyline directions, seen looking down the z axis (spec, command $$POLYLINE).
CLOCKWISE = 0  # an internal loop (hole)
COUNTERCLOCKWISE = 1  # an external loop
OPEN = 2  # an open line

VERSION = 200  # the spec's v / 100 = 2.00

# The largest rounding error write_cli allows on a coordinate [mm]: half this quantum.
_QUANTUM_MM = 1e-6


@dataclass(frozen=True, eq=False)
class CliPolyline:
    """One polyline of part ``label``; ``points_mm`` (n, 2) [mm].

    A closed loop (``direction`` CLOCKWISE or COUNTERCLOCKWISE) repeats its first point at the
    end, as the spec wants; an OPEN line does not.
    """

    label: int
    direction: int
    points_mm: np.ndarray

    def __post_init__(self):
        points = np.asarray(self.points_mm, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 2:
            raise ValueError(f"polyline of label {self.label}: points_mm is {points.shape}, not (n, 2)")
        object.__setattr__(self, "points_mm", points)


@dataclass(frozen=True, eq=False)
class CliHatches:
    """The hatch vectors of part ``label``; ``vectors_mm`` (m, 4) [mm]: x1 y1 x2 y2 per row."""

    label: int
    vectors_mm: np.ndarray

    def __post_init__(self):
        vectors = np.asarray(self.vectors_mm, dtype=np.float64)
        if vectors.ndim != 2 or vectors.shape[1] != 4:
            raise ValueError(f"hatches of label {self.label}: vectors_mm is {vectors.shape}, not (m, 4)")
        object.__setattr__(self, "vectors_mm", vectors)


@dataclass(frozen=True)
class CliParameters:
    """CLI+ laser parameters of one part in one layer.

    CLI+ is Aconity's extension, also written by PySLM's ``writeCLI(isCliPlus=True)``.
    ``$$POWER/<W>`` and ``$$SPEED/<mm/s>`` lines inside the geometry section set the laser
    parameters for the geometry that follows them; the machine holds them until the next
    such line (they are modal). ``write_cli`` writes both lines before the geometry of every
    label that has parameters in that layer (``CliLayer.parameters``), so no layer relies on
    a value set in an earlier one. ``read_cli`` attaches the values in force to the label
    whose geometry comes first after a ``$$POWER``/``$$SPEED`` line; a label whose geometry
    is not preceded by such a line gets no entry (the machine would use whatever was set
    last). A label given two different parameter sets within one layer (e.g. contour and
    hatch at different powers) is refused: the planner keeps one power and speed per part
    and layer.
    """

    power_w: float
    speed_mm_per_s: float


@dataclass(frozen=True, eq=False)
class CliLayer:
    """One layer at height ``z_mm`` [mm]; ``parameters`` maps a label to its CLI+ parameters."""

    z_mm: float
    polylines: list[CliPolyline] = field(default_factory=list)
    hatches: list[CliHatches] = field(default_factory=list)
    parameters: dict[int, CliParameters] = field(default_factory=dict)

    def labels(self) -> list[int]:
        """Labels with geometry in this layer, in order of first appearance (polylines first)."""
        seen = dict.fromkeys(p.label for p in self.polylines)
        seen.update(dict.fromkeys(h.label for h in self.hatches))
        return list(seen)


@dataclass(frozen=True, eq=False)
class CliJob:
    """A build: part names by label, the layers, the file's unit [mm] and date."""

    labels: dict[int, str]
    layers: list[CliLayer]
    units_mm: float = 1.0  # $$UNITS: one coordinate unit in mm
    date: dt.date | None = None  # $$DATE; write_cli writes today's date for None

    def bounds_mm(self) -> tuple[float, float, float, float, float, float]:
        """(x1, y1, z1, x2, y2, z2) [mm] of all geometry and layer heights; zeros if empty."""
        xy = [p.points_mm for layer in self.layers for p in layer.polylines]
        xy += [h.vectors_mm.reshape(-1, 2) for layer in self.layers for h in layer.hatches]
        xy = [a for a in xy if len(a)]
        if xy:
            allxy = np.concatenate(xy)
            (x1, y1), (x2, y2) = allxy.min(axis=0), allxy.max(axis=0)
        else:
            x1 = y1 = x2 = y2 = 0.0
        z = [layer.z_mm for layer in self.layers]
        z1, z2 = (min(z), max(z)) if z else (0.0, 0.0)
        return float(x1), float(y1), float(z1), float(x2), float(y2), float(z2)


# --- writing ---------------------------------------------------------------------------------


def write_cli(path: str | os.PathLike, job: CliJob) -> Path:
    """Write ``job`` to ``path`` as ASCII CLI with CLI+ parameter lines; return the path.

    The file appears complete or not at all: it is written to a temporary file beside
    ``path`` and renamed over it.

    What is written:
    ``$$HEADERSTART``, ``$$ASCII``, ``$$UNITS/u``, ``$$VERSION/200``, ``$$DATE/ddmmyy``,
    ``$$DIMENSION/x1,y1,z1,x2,y2,z2`` (bounding box of all geometry, in mm as the spec has it,
    not in units), ``$$LAYERS/n``, one ``$$LABEL/id,text`` per label, ``$$HEADEREND``; then
    ``$$GEOMETRYSTART``, per layer ``$$LAYER/z`` and, label by label in order of first
    appearance, that label's ``$$POLYLINE/id,dir,n,x1,y1,...`` and
    ``$$HATCHES/id,n,x1s,y1s,x1e,y1e,...``; finally ``$$GEOMETRYEND``. One command per line,
    LF line ends, ASCII. Coordinates and z are in units of ``u`` mm (``CliJob.units_mm``,
    1.0 by default) as decimals, with as many decimals as keep the rounding error at or below
    5e-7 mm (6 at u = 1 mm), so a written file reads back to within 1e-6 mm. Decimal
    coordinates are what the ASCII variant of the spec allows (REAL parameters) and what
    Aconity, EOS and Materialise import; the integer-times-units style of some writers is read
    but not written. Empty hatch blocks are not written.
    """
    path = Path(path)
    _check_job(job)
    digits = _decimals(job.units_mm)
    scale = 1.0 / job.units_mm

    date = job.date if job.date is not None else dt.date.today()
    x1, y1, z1, x2, y2, z2 = job.bounds_mm()
    lines = [
        "$$HEADERSTART",
        "$$ASCII",
        f"$$UNITS/{_units_text(job.units_mm)}",
        f"$$VERSION/{VERSION}",
        f"$$DATE/{date:%d%m%y}",
        f"$$DIMENSION/{x1:.6f},{y1:.6f},{z1:.6f},{x2:.6f},{y2:.6f},{z2:.6f}",
        f"$$LAYERS/{len(job.layers)}",
    ]
    lines += [f"$$LABEL/{label},{text}" for label, text in job.labels.items()]
    lines += ["$$HEADEREND", "$$GEOMETRYSTART"]

    z_below = -math.inf
    for layer in job.layers:
        z_text = _number(layer.z_mm * scale, digits)
        if not float(z_text) > z_below:  # layers closer than the written precision
            raise ValueError(f"CLI layer at z = {layer.z_mm} mm rounds onto the layer below it")
        z_below = float(z_text)
        lines.append(f"$$LAYER/{z_text}")
        for label in layer.labels():
            params = layer.parameters.get(label)
            if params is not None:
                lines.append(f"$$POWER/{_number(params.power_w, 6)}")
                lines.append(f"$$SPEED/{_number(params.speed_mm_per_s, 6)}")
            for poly in layer.polylines:
                if poly.label == label:
                    coords = _coordinates(poly.points_mm, scale, digits)
                    lines.append(f"$$POLYLINE/{label},{poly.direction},{len(poly.points_mm)},{coords}")
            for hatch in layer.hatches:
                if hatch.label == label and len(hatch.vectors_mm):
                    coords = _coordinates(hatch.vectors_mm, scale, digits)
                    lines.append(f"$$HATCHES/{label},{len(hatch.vectors_mm)},{coords}")
    lines.append("$$GEOMETRYEND")

    _write_atomic(path, ("\n".join(lines) + "\n").encode("ascii"))
    return path


def _check_job(job: CliJob) -> None:
    """Refuse a job the file cannot carry. Label texts come from the user; the rest is ours."""
    if not (math.isfinite(job.units_mm) and job.units_mm > 0):
        raise ValueError(f"CLI units_mm = {job.units_mm} must be a positive number")
    for label, text in job.labels.items():
        _check_label(label, "CLI labels")
        if not text.isascii() or not text.isprintable() or "$$" in text or "//" in text:
            raise PlannerError(
                f"part name {text!r} cannot be a CLI label: use printable ASCII without '$$' or '//'"
            )
    z_prev = -math.inf
    for k, layer in enumerate(job.layers, start=1):
        if not layer.z_mm > z_prev:
            raise ValueError(f"CLI layer {k}: z = {layer.z_mm} mm is not above the previous {z_prev} mm")
        z_prev = layer.z_mm
        for poly in layer.polylines:
            where = f"CLI layer {k}, label {poly.label}"
            _check_label(poly.label, where)
            if poly.direction not in (CLOCKWISE, COUNTERCLOCKWISE, OPEN):
                raise ValueError(f"{where}: direction {poly.direction} is not 0, 1 or 2")
            if len(poly.points_mm) < 2 or not np.isfinite(poly.points_mm).all():
                raise ValueError(f"{where}: a polyline needs 2 points or more, all finite")
            if poly.direction != OPEN and not np.array_equal(poly.points_mm[0], poly.points_mm[-1]):
                raise ValueError(f"{where}: closed polyline does not end at its first point")
        for hatch in layer.hatches:
            where = f"CLI layer {k}, label {hatch.label}"
            _check_label(hatch.label, where)
            if not np.isfinite(hatch.vectors_mm).all():
                raise ValueError(f"{where}: hatch coordinates are not finite")
        orphans = set(layer.parameters) - set(layer.labels())
        if orphans:
            # Written without geometry after them they would, being modal, apply to the next
            # part's geometry instead.
            raise ValueError(f"CLI layer {k}: parameters for labels {sorted(orphans)} without geometry")
        for label, p in layer.parameters.items():
            ok = p.power_w >= 0 and p.speed_mm_per_s > 0 and math.isfinite(p.power_w + p.speed_mm_per_s)
            if not ok:
                raise ValueError(f"CLI layer {k}, label {label}: bad parameters {p}")


def _check_label(label, where: str) -> None:
    if isinstance(label, bool) or not isinstance(label, (int, np.integer)) or label < 0:
        raise ValueError(f"{where}: label id {label!r} must be a non-negative integer")


def _decimals(units_mm: float) -> int:
    """Decimals of a coordinate in units so that one step is at most _QUANTUM_MM mm."""
    return max(0, math.ceil(math.log10(units_mm / _QUANTUM_MM) - 1e-9))


def _units_text(units_mm: float) -> str:
    """$$UNITS value: at least 6 decimals, as many as reproduce ``units_mm`` exactly (max 15)."""
    for d in range(6, 16):
        text = f"{units_mm:.{d}f}"
        if float(text) == units_mm:
            return text
    return text


def _number(value: float, digits: int) -> str:
    """A scalar with ``digits`` decimals, trailing zeros dropped: 0.03, 200, 812.5."""
    text = f"{value:.{digits}f}"
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    return "0" if text == "-0" else text


def _coordinates(values_mm: np.ndarray, scale: float, digits: int) -> str:
    """'x1,y1,x2,...' of an array in file units; one %-format over the whole block is ~2x
    faster than formatting value by value (measured: 0.29 s against 0.45 s for 800k values)."""
    flat = (values_mm * scale).ravel().tolist()
    return ((f"%.{digits}f," * len(flat))[:-1]) % tuple(flat)


def _write_atomic(path: Path, data: bytes) -> None:
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    except OSError as e:
        raise PlannerError(f"{path}: cannot write: {e.strerror}") from e
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(OSError):
            os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the file from the machine's share
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise PlannerError(f"{path}: cannot write: {e.strerror}") from e
        raise


# --- reading ---------------------------------------------------------------------------------

# '//comment//' on one line; an unclosed '//' runs to the end of the line.
_COMMENT = re.compile(r"//[^\n]*?//|//[^\n]*")
_NAME = re.compile(r"\s*([A-Za-z]+)\s*")


class _Source:
    """The text being parsed, to turn a command's offset into a line number for errors."""

    def __init__(self, path: Path, text: str):
        self.path = path
        self.text = text

    def error(self, offset: int, message: str) -> PlannerError:
        line = self.text.count("\n", 0, offset) + 1
        return PlannerError(f"{self.path}: line {line}: {message}")


def read_cli(path: str | os.PathLike) -> CliJob:
    """Read an ASCII CLI file (with or without CLI+ lines); coordinates come back in mm.

    The same commands, with the variants seen in the wild: any whitespace and line breaks
    around and inside commands (a command runs from its ``$$`` to the next ``$$``), CRLF,
    lower-case command names, ``//comment//`` anywhere (an unclosed ``//`` runs to the end of
    the line), integer coordinates scaled by ``$$UNITS`` (returned coordinates are in mm),
    a missing ``$$ASCII``, ``$$VERSION``, ``$$LABEL`` or ``$$LAYERS``. ``$$ALIGN``,
    ``$$USERDATA`` and geometry commands other than those above (``$$FOCUS``, ``$$PARAM``,
    ...) are skipped. A ``$$DATE`` that is not ddmmyy is read as no date; yy means 20yy.
    Refused, with the line: binary CLI, a missing ``$$HEADERSTART``, ``$$HEADEREND``,
    ``$$GEOMETRYSTART``, ``$$GEOMETRYEND`` or ``$$UNITS``, counts that disagree with the coordinates (or
    ``$$LAYERS`` with the layers), values that are not numbers, geometry outside a layer,
    layers whose z does not increase.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise PlannerError(f"{path}: cannot read: {e.strerror}") from e
    try:
        text = raw.decode("utf-8-sig")  # -sig: Windows tools may write a byte-order mark
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    if "//" in text:
        text = _COMMENT.sub("", text)  # comments hold no newline, so line numbers survive
    src = _Source(path, text)

    chunks = text.split("$$")
    if chunks[0].strip() or len(chunks) == 1:
        raise src.error(0, "not a CLI file: it does not start with $$HEADERSTART")
    commands = _commands(src, chunks)
    header, offset = _read_header(src, commands)
    layers = _read_geometry(src, commands, header["units"], offset)
    if header["layers"] is not None and header["layers"][0] != len(layers):
        n, at = header["layers"]
        raise src.error(at, f"$$LAYERS/{n} but the geometry has {len(layers)} layers")
    return CliJob(labels=header["labels"], layers=layers, units_mm=header["units"], date=header["date"])


def _commands(src: _Source, chunks: list[str]):
    """Yield (offset, NAME, args or None) per command; a command runs to the next '$$'."""
    offset = len(chunks[0])
    for chunk in chunks[1:]:
        at = offset
        offset += 2 + len(chunk)
        match = _NAME.match(chunk)
        if not match:
            raise src.error(at, f"'$$' is not followed by a command name: {chunk.strip()[:30]!r}")
        name = match.group(1).upper()
        rest = chunk[match.end():]
        if rest.startswith("/"):
            yield at, name, rest[1:].strip()
        elif rest.strip():
            raise src.error(at, f"unexpected text after $${name}: {rest.strip()[:30]!r}")
        else:
            yield at, name, None


def _read_header(src: _Source, commands) -> tuple[dict, int]:
    first = next(commands)
    if first[1] != "HEADERSTART":
        raise src.error(first[0], f"expected $$HEADERSTART, found $${first[1]}")
    header = {"units": None, "labels": {}, "date": None, "layers": None}
    at = first[0]
    for at, name, args in commands:
        if name == "HEADEREND":
            break
        if name == "BINARY":
            raise src.error(at, "binary CLI is not supported; export the file as ASCII CLI")
        if name in _GEOMETRY_COMMANDS or name == "GEOMETRYSTART":
            raise src.error(at, f"$${name} inside the header (no $$HEADEREND before it)")
        if name == "UNITS":
            units = _real(src, at, name, args)
            if not units > 0:
                raise src.error(at, f"$$UNITS/{args}: units must be positive")
            header["units"] = units
        elif name == "VERSION":
            _real(src, at, name, args)
        elif name == "LAYERS":
            header["layers"] = (_integer(src, at, name, args, "layer count"), at)
        elif name == "DIMENSION":
            values = _reals(src, at, name, args)
            if len(values) != 6:
                raise src.error(at, f"$$DIMENSION needs 6 numbers, found {len(values)}")
        elif name == "DATE":
            header["date"] = _date(args)
        elif name == "LABEL":
            ident, _, text = _need(src, at, name, args).partition(",")
            label = _integer(src, at, name, ident, "label id")
            if label in header["labels"]:
                raise src.error(at, f"$$LABEL {label} is declared twice")
            header["labels"][label] = text.strip()
        # $$ASCII, $$ALIGN, $$USERDATA and unknown header commands carry nothing we use.
    else:
        raise src.error(len(src.text), "no $$HEADEREND: the file is truncated or not CLI")
    if header["units"] is None:
        raise src.error(at, "the header has no $$UNITS, so the unit of the coordinates is unknown")
    return header, at


_GEOMETRY_COMMANDS = {"LAYER", "POLYLINE", "HATCHES", "POWER", "SPEED", "GEOMETRYEND"}


def _read_geometry(src: _Source, commands, units: float, header_end: int) -> list[CliLayer]:
    start = next(commands, None)
    if start is None or start[1] != "GEOMETRYSTART":
        found = f"$${start[1]}" if start else "the end of the file"
        at = start[0] if start else header_end
        raise src.error(at, f"expected $$GEOMETRYSTART after $$HEADEREND, found {found}")

    layers: list[CliLayer] = []
    layer: CliLayer | None = None
    power = speed = None  # modal CLI+ values
    pending = False  # a $$POWER/$$SPEED since the last geometry
    for at, name, args in commands:
        if name in ("POLYLINE", "HATCHES"):
            if layer is None:
                raise src.error(at, f"$${name} before the first $$LAYER")
            if name == "POLYLINE":
                geometry = _polyline(src, at, args, units)
                layer.polylines.append(geometry)
            else:
                geometry = _hatches(src, at, args, units)
                layer.hatches.append(geometry)
            if pending:
                if power is None or speed is None:
                    missing = "$$SPEED" if speed is None else "$$POWER"
                    raise src.error(at, f"CLI+ parameters for label {geometry.label} lack {missing}")
                params = CliParameters(power, speed)
                before = layer.parameters.setdefault(geometry.label, params)
                if before != params:
                    raise src.error(
                        at,
                        f"label {geometry.label} has two parameter sets in the layer at z = "
                        f"{layer.z_mm:g} mm ({before.power_w:g} W, {before.speed_mm_per_s:g} mm/s and "
                        f"{power:g} W, {speed:g} mm/s); planner keeps one per part and layer",
                    )
                pending = False
        elif name == "LAYER":
            z_mm = _real(src, at, name, args) * units
            if layers and not z_mm > layers[-1].z_mm:
                below = layers[-1].z_mm
                message = f"z = {z_mm:g} mm is not above the previous {below:g} mm"
                raise src.error(at, f"$$LAYER/{args}: {message}")
            layer = CliLayer(z_mm)
            layers.append(layer)
        elif name == "POWER":
            power = _real(src, at, name, args)
            if not power >= 0:
                raise src.error(at, f"$$POWER/{args}: power must not be negative")
            pending = True
        elif name == "SPEED":
            speed = _real(src, at, name, args)
            if not speed > 0:
                raise src.error(at, f"$$SPEED/{args}: speed must be positive")
            pending = True
        elif name == "GEOMETRYEND":
            break
        elif name in ("HEADERSTART", "HEADEREND", "GEOMETRYSTART"):
            raise src.error(at, f"$${name} inside the geometry section")
        # $$FOCUS, $$PARAM and other vendor lines are skipped.
    else:
        raise src.error(len(src.text), "no $$GEOMETRYEND: the file is truncated")
    after = next(commands, None)
    if after is not None:
        raise src.error(after[0], f"$${after[1]} after $$GEOMETRYEND")
    return layers


def _polyline(src: _Source, at: int, args: str | None, units: float) -> CliPolyline:
    tokens = _need(src, at, "POLYLINE", args).split(",")
    if len(tokens) < 3:
        raise src.error(at, "$$POLYLINE needs id,dir,n and the points")
    label = _integer(src, at, "POLYLINE", tokens[0], "label id")
    direction = _integer(src, at, "POLYLINE", tokens[1], "direction")
    if direction not in (CLOCKWISE, COUNTERCLOCKWISE, OPEN):
        raise src.error(at, f"$$POLYLINE: direction {direction} is not 0 (cw), 1 (ccw) or 2 (open)")
    n = _integer(src, at, "POLYLINE", tokens[2], "point count")
    if len(tokens) - 3 != 2 * n:
        found = len(tokens) - 3
        raise src.error(at, f"$$POLYLINE: n = {n} points need {2 * n} coordinates, found {found}")
    coords = _floats(src, at, "POLYLINE", tokens[3:])
    return CliPolyline(label, direction, (coords * units).reshape(-1, 2))


def _hatches(src: _Source, at: int, args: str | None, units: float) -> CliHatches:
    tokens = _need(src, at, "HATCHES", args).split(",")
    if len(tokens) < 2:
        raise src.error(at, "$$HATCHES needs id,n and the vectors")
    label = _integer(src, at, "HATCHES", tokens[0], "label id")
    n = _integer(src, at, "HATCHES", tokens[1], "hatch count")
    if len(tokens) - 2 != 4 * n:
        found = len(tokens) - 2
        raise src.error(at, f"$$HATCHES: n = {n} hatches need {4 * n} coordinates, found {found}")
    coords = _floats(src, at, "HATCHES", tokens[2:])
    return CliHatches(label, (coords * units).reshape(-1, 4))


def _need(src: _Source, at: int, name: str, args: str | None) -> str:
    if not args:
        raise src.error(at, f"$${name} has no parameters")
    return args


def _floats(src: _Source, at: int, name: str, tokens: list[str]) -> np.ndarray:
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise src.error(at, f"$${name}: {bad.strip()!r} is not a number") from None
    # One sum is cheaper than an elementwise test and is finite whenever every value is.
    if not math.isfinite(values.sum()) and not np.isfinite(values).all():
        raise src.error(at, f"$${name}: values must be finite")
    return values


def _reals(src: _Source, at: int, name: str, args: str | None) -> np.ndarray:
    return _floats(src, at, name, _need(src, at, name, args).split(","))


def _real(src: _Source, at: int, name: str, args: str | None) -> float:
    text = _need(src, at, name, args)
    if "," in text:
        raise src.error(at, f"$${name} takes one number, found {text.count(',') + 1}")
    try:
        value = float(text)
    except ValueError:
        raise src.error(at, f"$${name}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise src.error(at, f"$${name}: {text!r} is not finite")
    return value


def _integer(src: _Source, at: int, name: str, token: str | None, what: str) -> int:
    try:
        value = int(_need(src, at, name, token).strip())
    except ValueError:
        raise src.error(at, f"$${name}: {what} {token.strip()!r} is not an integer") from None
    if value < 0:
        raise src.error(at, f"$${name}: {what} {value} is negative")
    return value


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _date(args: str | None) -> dt.date | None:
    """ddmmyy, or None: writers disagree on this field and nothing here depends on it.

    yy is taken as 20yy (strptime would put 69-99 in the 1900s); few LPBF files predate 2000.
    """
    if args and re.fullmatch(r"\d{6}", args):
        with contextlib.suppress(ValueError):
            return dt.date(2000 + int(args[4:]), int(args[2:4]), int(args[:2]))
    return None
