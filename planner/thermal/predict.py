"""Predict the ILT of a layer table and the dwell each layer needs (the paper's "IDT prediction").

Two trajectories per part, both from T0 (``material.initial_temperature_k``) before its first
layer:

* the given schedule (``power_w``, ``idt_s``; default nominal power, no dwell): ``ilt_k`` and
  ``pre_idt_k`` (after recoat, before the dwell);
* the cooled trajectory at the same power: after each recoat the plate waits until every part
  is at or below T_ref (the paper's cooling mode, Algorithm 1), so ``idt_needed_s`` of a layer
  is the whole dwell it needs (not an addition to the given one) given that every earlier layer
  also got its dwell. A dwell is capped at ``max_idt_s`` (``machine.max_idt_s``); where T_ref is
  not reachable at all (at or below the off-phase asymptote) ``idt_needed_s`` is inf and the
  note says why. On a plate with several parts the dwell is shared: the plate waits for the
  slowest part (``plate_idt_s``), and every part cools during the other parts' exposure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.artefacts.buildlog import BuildLog
from planner.errors import PlannerError
from planner.thermal.loggeometry import LogGeometry
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel, effective_g, unserved
from planner.thermal.model import idt_reason, layer_affine, off_time_s, simulate, simulate_cooled
from planner.thermal.scan_order import table_other_laser_s
from planner.thermal.stack import StackModel, power_change_pauses, simulate_plate


@dataclass(frozen=True)
class Prediction:
    """Per table row (same order as the layer table); temperatures K, times s, G W/K."""

    part: np.ndarray
    layer: np.ndarray
    area_m2: np.ndarray
    exposure_s: np.ndarray
    other_laser_s: np.ndarray
    power_w: np.ndarray
    idt_s: np.ndarray
    g_w_per_k: np.ndarray
    ilt_k: np.ndarray
    pre_idt_k: np.ndarray
    t_ref_k: float
    idt_needed_s: np.ndarray
    ilt_cooled_k: np.ndarray
    plate_idt_s: np.ndarray
    note: np.ndarray
    recoat_s: float
    max_idt_s: float

    def __len__(self) -> int:
        return len(self.layer)

    def _plate(self, values) -> np.ndarray:
        """One value per plate layer (the first row of each layer; the values are plate-wide)."""
        _, first = np.unique(self.layer, return_index=True)
        return np.asarray(values)[first]

    def totals(self) -> dict:
        """Totals in minutes: the given dwell, the needed dwell (plate and per part), build time."""
        plate_laser = {}
        for k, e, o in zip(self.layer, self.exposure_s, self.other_laser_s):
            plate_laser[int(k)] = e + o  # own + other = the plate's laser time on that layer
        laser = sum(plate_laser.values())
        n_layers = len(plate_laser)
        given = float(np.sum(self._plate(self.idt_s)))
        out = {
            "layers": n_layers,
            "idt_given_min": given / 60.0,
            "build_time_given_min": float(laser + n_layers * self.recoat_s + given) / 60.0,
        }
        if math.isfinite(self.t_ref_k):
            needed = float(np.sum(self._plate(self.plate_idt_s)))
            by_part = {}
            for p in dict.fromkeys(self.part):
                m = self.part == p
                by_part[str(p)] = float(np.sum(np.minimum(self.idt_needed_s[m], self.max_idt_s))) / 60.0
            out.update(
                t_ref_k=self.t_ref_k,
                idt_needed_min=needed / 60.0,
                idt_needed_min_by_part=by_part,
                build_time_cooled_min=float(laser + n_layers * self.recoat_s + needed) / 60.0,
                layers_needing_dwell=int(np.sum(self._plate(self.plate_idt_s) > 0)),
                layers_capped=int(np.sum(self.idt_needed_s > self.max_idt_s)),
            )
        return out

    def to_csv_text(self) -> str:
        from planner.workspace import csv_text

        def col(values, fmt):
            return [format(float(v), fmt) if math.isfinite(v) else str(float(v)) for v in values]

        cols = {
            "part": [str(p) for p in self.part],
            "layer": [int(k) for k in self.layer],
            "ilt_k": col(self.ilt_k, ".4f"),
            "idt_needed_s": col(self.idt_needed_s, ".4f"),
            "pre_idt_k": col(self.pre_idt_k, ".4f"),
            "ilt_cooled_k": col(self.ilt_cooled_k, ".4f"),
            "plate_idt_s": col(self.plate_idt_s, ".4f"),
            "power_w": col(self.power_w, ".4f"),
            "idt_s": col(self.idt_s, ".4f"),
            "g_w_per_k": col(self.g_w_per_k, ".6e"),
            "note": [str(n) for n in self.note],
        }
        return csv_text(cols)

    @staticmethod
    def units() -> dict[str, str]:
        return {
            "ilt_k": "K", "idt_needed_s": "s", "pre_idt_k": "K", "ilt_cooled_k": "K", "plate_idt_s": "s",
            "power_w": "W", "idt_s": "s", "g_w_per_k": "W/K",
        }


def _grid(table):
    """Row index grid (n_layers, n_parts) of the table, -1 where a part has no such layer."""
    parts = table.parts
    layers = np.asarray(table.layer, dtype=np.int64)
    if layers.size == 0:
        raise PlannerError("layer table is empty; nothing to predict")
    k0, k1 = int(layers.min()), int(layers.max())
    col = {p: j for j, p in enumerate(parts)}
    grid = np.full((k1 - k0 + 1, len(parts)), -1, dtype=np.int64)
    for i, (p, k) in enumerate(zip(table.part, layers)):
        r, c = k - k0, col[str(p)]
        if grid[r, c] >= 0:
            raise PlannerError(f"layer table: part {p}, layer {k} appears more than once")
        grid[r, c] = i
    return grid, k0, parts


class _Cells:
    """Between the table's rows and the (n_layers, n_parts) grids of :func:`_grid`: ``present``
    marks the cells where a part has a layer."""

    def __init__(self, grid: np.ndarray):
        self.present = grid >= 0
        self._idx = np.where(self.present, grid, 0)
        self._order = grid[self.present]  # table row of each present cell, row-major
        self._n_rows = int(self.present.sum())

    def gridded(self, per_row, fill) -> np.ndarray:
        """A per-row array on the grid, ``fill`` where a part has no layer."""
        return np.where(self.present, np.asarray(per_row)[self._idx], fill)

    def rows_of(self, values) -> np.ndarray:
        """A grid (or a value broadcast to it) back as one value per table row."""
        out = np.empty(self._n_rows)
        out[self._order] = np.broadcast_to(values, self.present.shape)[self.present]
        return out


def _per_row(name, value, n_rows, plate_layer_of_row=None, n_layers=None):
    v = np.asarray(value, dtype=float)
    if v.ndim == 0:
        out = np.full(n_rows, float(v))
    elif v.shape == (n_rows,):
        out = v.copy()
    elif plate_layer_of_row is not None and v.shape == (n_layers,):
        out = v[plate_layer_of_row]
    else:
        shapes = f"a scalar, {n_rows} values (one per table row)" + (f" or {n_layers} (one per plate layer)" if n_layers else "")
        raise PlannerError(f"{name}: {v.shape[0] if v.ndim == 1 else v.shape} values given, expected {shapes}")
    if not np.all(np.isfinite(out)) or np.any(out < 0):
        raise PlannerError(f"{name}: values must be finite and >= 0")
    return out


def predict(
    table,
    model: ConductanceModel | StackModel,
    mat: ThermalConstants,
    power_w=150.0,
    idt_s=0.0,
    t_ref_k: float | None = None,
    max_idt_s: float = 600.0,
    pause_s: float = 0.0,
) -> Prediction:
    """Predicted ILT per row of ``table`` (a ``LayerTable``) and the dwell needed to reach ``t_ref_k``.

    power_w [W]: scalar (default: the nominal 150 W; pass ``process.power_nominal_w``) or one per
    table row. idt_s [s]: scalar, one per table row, or one per plate layer (the dwell is
    plate-wide; with several parts per-row values must agree on each layer). t_ref_k [K]: the
    reference; None skips the dwell prediction (NaN columns). pause_s [s]: the machine's pause
    before a layer whose power differs from the layer before (the stack model counts it).
    """
    d = _drive(table, power_w, idt_s)
    if isinstance(model, StackModel):
        return _predict_stack(table, model, mat, d, t_ref_k, max_idt_s, pause_s)
    return _predict_lumped(table, model, mat, d, t_ref_k, max_idt_s)


@dataclass(frozen=True)
class _Drive:
    """What drives a prediction of a table: its row grid (n_layers, n_parts) (:func:`_grid`); per
    table row (n_rows,) the power [W], the dwell [s], the area [m^2], the exposure [s] and the
    other parts' laser time [s]; per plate layer (n_layers,) the plate's dwell [s]."""

    grid: np.ndarray
    power: np.ndarray
    idt: np.ndarray
    idt_plate: np.ndarray
    area: np.ndarray
    exposure: np.ndarray
    other: np.ndarray


def _drive(table, power_w, idt_s) -> _Drive:
    """The table's :class:`_Drive` at ``power_w`` and ``idt_s`` (see :func:`predict`), checked."""
    grid, k0, parts = _grid(table)
    n_rows = len(table)
    n_layers = grid.shape[0]
    plate_row = np.asarray(table.layer, dtype=np.int64) - k0
    power = _per_row("power_w", power_w, n_rows)
    idt = _per_row("idt_s", idt_s, n_rows, plate_row, n_layers)
    area = np.asarray(table.area_mm2, dtype=float) * 1e-6
    if np.any(~(area > 0)):
        i = int(np.nonzero(~(area > 0))[0][0])
        raise PlannerError(f"layer table: part {table.part[i]}, layer {table.layer[i]} has area {table.area_mm2[i]:g} mm^2; cannot predict an empty layer")
    exposure = np.asarray(table.exposure_s, dtype=float)
    other = table_other_laser_s(table)
    # Dwell per plate layer: with several parts, per-row dwells must agree.
    idt_plate = np.zeros(n_layers)
    idt_plate[plate_row] = idt
    if len(parts) > 1 and not np.allclose(idt, idt_plate[plate_row]):
        raise PlannerError("idt_s: the dwell is plate-wide; give one value per plate layer")
    return _Drive(grid, power, idt, idt_plate, area, exposure, other)


def _t_ref(t_ref_k: float | None) -> float:
    """The reference [K] of a dwell prediction (NaN for none), checked."""
    t_ref = math.nan if t_ref_k is None else float(t_ref_k)
    if t_ref_k is not None and not (t_ref > 0 and math.isfinite(t_ref)):
        raise PlannerError(f"t_ref = {t_ref_k!r}: expected a temperature in kelvin")
    return t_ref


def _served_g(table, model: ConductanceModel, area: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n_rows,) the G [W/K] prediction uses, and a note on each row where that is not the model's own."""
    g_raw = model.g_w_per_k(area)
    g = effective_g(model, area)
    note = np.full(len(table), "", dtype=object)
    fitted = ("" if model.fit_area_m2 is None else
              f" (fitted on {model.fit_area_m2[0] * 1e6:.3g}..{model.fit_area_m2[1] * 1e6:.3g} mm^2)")
    for i in np.nonzero(unserved(model, area))[0]:
        note[i] = f"model G {g_raw[i]:.3g} W/K at {table.area_mm2[i]:.3g} mm^2{fitted}; used G = {g[i]:.3g} W/K"
    return g, note


def _predict_lumped(table, model: ConductanceModel, mat: ThermalConstants, d: _Drive, t_ref_k, max_idt_s) -> Prediction:
    """:func:`predict` with the lumped element (:func:`planner.thermal.model.simulate`)."""
    n_rows = len(table)
    g, note = _served_g(table, model, d.area)
    cells = _Cells(d.grid)
    present, gridded, rows_of = cells.present, cells.gridded, cells.rows_of
    a_g, p_g, te_g = gridded(d.area, 1.0), gridded(d.power, 0.0), gridded(d.exposure, 0.0)
    oth_g, g_g = gridded(d.other, 0.0), gridded(g, 0.0)
    t0 = mat.initial_temperature_k
    traj = simulate(t0, a_g, p_g, te_g, d.idt_plate[:, None], g_g, mat, other_laser_s=oth_g, active=present)
    ilt_rows, pre_rows = rows_of(traj.ilt_k), rows_of(traj.pre_dwell_k)
    t_ref = _t_ref(t_ref_k)
    need_rows = np.full(n_rows, np.nan)
    cooled_rows = np.full(n_rows, np.nan)
    plate_need_rows = np.full(n_rows, np.nan)
    if t_ref_k is not None:
        cool = simulate_cooled(t0, a_g, p_g, te_g, g_g, t_ref, mat, other_laser_s=oth_g, max_idt_s=max_idt_s, active=present)
        need_rows, cooled_rows = rows_of(cool.idt_needed_s), rows_of(cool.ilt_k)
        plate_need_rows = rows_of(cool.plate_idt_s[:, None])
        pre_cooled = rows_of(cool.pre_dwell_k)
        for i in np.nonzero(~np.isfinite(need_rows))[0]:
            note[i] = _join(note[i], str(idt_reason(pre_cooled[i], t_ref, d.area[i], g[i], mat).item()))
        _note_capped(note, need_rows, max_idt_s)
    return Prediction(
        part=np.asarray(table.part, dtype=object),
        layer=np.asarray(table.layer, dtype=np.int64),
        area_m2=d.area,
        exposure_s=d.exposure,
        other_laser_s=d.other,
        power_w=d.power,
        idt_s=d.idt,
        g_w_per_k=g,
        ilt_k=ilt_rows,
        pre_idt_k=pre_rows,
        t_ref_k=t_ref,
        idt_needed_s=need_rows,
        ilt_cooled_k=cooled_rows,
        plate_idt_s=plate_need_rows,
        note=note,
        recoat_s=mat.recoat_s,
        max_idt_s=float(max_idt_s),
    )


def _note_capped(note: np.ndarray, need_rows: np.ndarray, max_idt_s: float) -> None:
    """Add to ``note`` on each row whose dwell needed [s] is above the cap, in place."""
    for i in np.nonzero(np.isfinite(need_rows) & (need_rows > max_idt_s))[0]:
        note[i] = _join(note[i], f"needs {need_rows[i]:.1f} s of dwell, capped at max_idt_s = {max_idt_s:g} s")


def _predict_stack(table, model: StackModel, mat: ThermalConstants, d: _Drive, t_ref_k, max_idt_s, pause_s) -> Prediction:
    """:func:`predict` with the layer-stack model (:func:`planner.thermal.stack.simulate_plate`)."""
    n_rows = len(table)
    cells = _Cells(d.grid)
    present, gridded, rows_of = cells.present, cells.gridded, cells.rows_of
    systems = model.systems(table, mat)
    p_g, te_g, oth_g = gridded(d.power, 0.0), gridded(d.exposure, 0.0), gridded(d.other, 0.0)
    pauses = power_change_pauses(p_g, pause_s, present)
    traj = simulate_plate(systems, p_g, te_g, oth_g, mat.recoat_s, present, idt_s=d.idt_plate, pause_s=pauses)
    note = np.full(n_rows, "", dtype=object)
    t_ref = _t_ref(t_ref_k)
    need_rows, cooled_rows, plate_need_rows = (np.full(n_rows, np.nan) for _ in range(3))
    if t_ref_k is not None:
        cool = simulate_plate(systems, p_g, te_g, oth_g, mat.recoat_s, present, t_ref_k=np.full(len(systems), t_ref),
                              max_idt_s=max_idt_s, pause_s=pauses)
        need_rows, cooled_rows = rows_of(cool.idt_needed_s), rows_of(cool.ilt_k)
        plate_need_rows = rows_of(cool.idt_s[:, None])
        for i in np.nonzero(~np.isfinite(need_rows))[0]:
            note[i] = f"T_ref {t_ref:.2f} K is not reached by any dwell: the layer's off-phase asymptote is above it"
        _note_capped(note, need_rows, max_idt_s)
    return Prediction(
        part=np.asarray(table.part, dtype=object), layer=np.asarray(table.layer, dtype=np.int64), area_m2=d.area,
        exposure_s=d.exposure, other_laser_s=d.other, power_w=d.power, idt_s=d.idt, g_w_per_k=np.full(n_rows, np.nan),
        ilt_k=rows_of(traj.ilt_k), pre_idt_k=rows_of(traj.pre_idt_k), t_ref_k=t_ref, idt_needed_s=need_rows,
        ilt_cooled_k=cooled_rows, plate_idt_s=plate_need_rows, note=note, recoat_s=mat.recoat_s, max_idt_s=float(max_idt_s),
    )


def _join(a: str, b: str) -> str:
    return b if not a else f"{a}; {b}"


def simulated_log(
    table,
    model: ConductanceModel,
    mat: ThermalConstants,
    power_w=150.0,
    idt_s=0.0,
    noise_k: float = 0.0,
    noise: str = "gaussian",
    seed: int | None = 0,
    mode: str = "static",
) -> BuildLog:
    """A build log of ``table`` simulated through the model at the given schedule.

    noise_k: measurement noise on ilt_k and pre_idt_k [K]: the standard deviation for
    ``noise="gaussian"``, the half-width for ``noise="uniform"`` (U(-noise_k, noise_k)).
    """
    pred = predict(table, model, mat, power_w=power_w, idt_s=idt_s)
    rng = np.random.default_rng(seed)
    n = len(pred)
    if noise == "gaussian":
        e1, e2 = rng.normal(0.0, noise_k, n), rng.normal(0.0, noise_k, n)
    elif noise == "uniform":
        e1, e2 = rng.uniform(-noise_k, noise_k, n), rng.uniform(-noise_k, noise_k, n)
    else:
        raise PlannerError(f"noise {noise!r}: expected gaussian or uniform")
    return BuildLog.from_arrays(
        part=pred.part,
        layer=pred.layer,
        power_w=pred.power_w,
        idt_s=pred.idt_s,
        ilt_k=pred.ilt_k + e1,
        exposure_s=pred.exposure_s,
        pre_idt_k=pred.pre_idt_k + e2,
        mode=mode,
        source="simulated log",
        ambient_k=mat.ambient_temperature_k,
    )


def predict_log_forward(log: BuildLog, geo: LogGeometry, model: ConductanceModel, mat: ThermalConstants, first_layer: int) -> np.ndarray:
    """ILT [K] per log row predicted from each part's measured ILT at ``first_layer`` onward.

    Rows before ``first_layer`` are NaN; a part whose log starts later starts at its first row.
    """
    off = off_time_s(log.idt_s, mat, geo.other_laser_s)
    g = effective_g(model, geo.area_m2)
    slope, offset = layer_affine(geo.area_m2, log.power_w, geo.exposure_s, off, g, mat)
    pred = np.full(len(log), np.nan)
    for p in log.parts:
        rows = np.nonzero(log.part == p)[0]
        rows = rows[log.layer[rows] >= first_layer]
        measured = np.nonzero(np.isfinite(log.ilt_k[rows]))[0]
        if measured.size == 0:
            continue
        rows = rows[measured[0]:]  # start from the first measured ILT at or after first_layer
        t = float(log.ilt_k[rows[0]])
        s, c = slope[rows].tolist(), offset[rows].tolist()
        out = np.empty(rows.size)
        for j in range(rows.size):
            out[j] = t
            t = s[j] * t + c[j]
        pred[rows] = out
    return pred
