"""What the fit figure draws, rebuilt from model.json and the build log it names.

The fitted parameters and the MAPEs are model.json's own (no refit): the report shows the
numbers `planner fit` reported. The per-layer curves are not in model.json, so they are
recomputed with the functions `planner fit` uses: the identified G_k of every consecutive layer
pair (``g_from_ilt_pair``), each lumped fit's forward ILT prediction from the measured ILT at
the first fitted layer (``planner.thermal.predict.predict_log_forward``) and the layer-stack
model's from each part's first layer (``planner.thermal.stackfit.forward``).
The MAPE of that recomputed prediction is checked against model.json's; a difference is a note.

Not importing planner.thermal.fit keeps scipy.optimize (about 1 s of import) out of `planner
report`, which has to stay quick on a 1000-layer run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.artefacts.buildlog import BuildLog
from planner.thermal.loggeometry import log_geometry
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel, MODEL_PARAMS
from planner.thermal.inverse import g_from_ilt_pair
from planner.thermal.model import off_time_s
from planner.thermal.predict import predict_log_forward
from planner.thermal.stack import StackModel

KINDS = ("constant", "area", "linear")  # a model.json from before "linear" has no such fit: drawn as not converged


@dataclass(frozen=True)
class FitLine:
    """One fitted model: parameters (SI) and MAPEs from model.json, prediction per log row [K]."""

    kind: str
    params: dict[str, float]
    converged: bool
    mape_pct: float
    mape_in_pct: float
    ilt_pred_k: np.ndarray
    mape_recomputed_pct: float
    model: ConductanceModel | StackModel | None = None


@dataclass(frozen=True)
class FitView:
    """Per log row (sorted by part and layer): part, layer, area [m^2], measured ILT [K] and the
    G_k [W/K] identified for the pair (row, next layer), NaN where none."""

    source: str
    residual: str
    fit_layers: tuple[int, int]
    parts: tuple[str, ...]
    part: np.ndarray
    layer: np.ndarray
    area_m2: np.ndarray
    ilt_k: np.ndarray
    g_identified_w_per_k: np.ndarray
    fits: dict[str, FitLine]


def _num(v) -> float:
    return math.nan if v is None else float(v)


def _stack_line(data: dict, log: BuildLog, table, mat: ThermalConstants, first: int, pause_s: float) -> FitLine:
    """The layer-stack model's forward prediction of the log (from each part's first layer)."""
    from planner.thermal.stackfit import forward, part_runs

    body = data["stack"]
    model = StackModel.from_json_dict(body)
    pred = np.full(len(log), np.nan)
    for run in part_runs(log, table, mat, pause_s=pause_s):
        pred[run.rows] = forward(run, model, mat).ilt_k[:, 0]
    m = (log.layer > first) & np.isfinite(pred) & np.isfinite(log.ilt_k)
    mine = float(100 * np.mean(np.abs(log.ilt_k[m] - pred[m]) / log.ilt_k[m])) if m.any() else math.nan
    first_log = (body.get("logs") or [{}])[0]
    return FitLine("stack", dict(model.params.to_json_dict()), bool(body.get("converged")),
                   _num(first_log.get("mape_after_pct")), _num(first_log.get("mape_in_pct")), pred, mine, model)


def fit_view(data: dict, log: BuildLog, table, mat: ThermalConstants, pause_s: float = 0.0) -> FitView:
    """``data``: model.json as a dict; ``log``: its build log; ``table``: its layer table;
    pause_s: the machine's power-change pause [s] (the stack model counts it)."""
    parts = data.get("parts")
    if parts:
        log = log.select_rows(np.isin(log.part, list(parts)))
    first, last = (int(v) for v in data["fit_layers"])
    geo = log_geometry(log, table)
    off = off_time_s(log.idt_s, mat, geo.other_laser_s)
    n = len(log)
    has_next = np.zeros(n, dtype=bool)
    has_next[:-1] = (log.part[:-1] == log.part[1:]) & (log.layer[1:] == log.layer[:-1] + 1)
    i = np.nonzero(has_next)[0]
    g_id = np.full(n, np.nan)
    g_id[i] = g_from_ilt_pair(log.ilt_k[i], log.ilt_k[i + 1], geo.area_m2[i], log.power_w[i], geo.exposure_s[i],
                              off[i], mat).g_w_per_k
    fits = {}
    for kind in KINDS:
        d = data.get(kind) or {}
        names = MODEL_PARAMS[kind]
        params = {k: _num(d.get(k)) for k in names}
        ok = bool(d.get("converged")) and all(math.isfinite(v) for v in params.values())
        model = ConductanceModel(kind, **params) if ok else None
        pred = predict_log_forward(log, geo, model, mat, first) if ok else np.full(n, np.nan)
        m = (log.layer > first) & np.isfinite(pred) & np.isfinite(log.ilt_k)
        mine = float(100 * np.mean(np.abs(log.ilt_k[m] - pred[m]) / log.ilt_k[m])) if m.any() else math.nan
        fits[kind] = FitLine(kind, params, ok, _num(d.get("mape_pct")), _num(d.get("mape_in_pct")), pred, mine, model)
    if isinstance(data.get("stack"), dict):
        fits["stack"] = _stack_line(data, log, table, mat, first, pause_s)
    return FitView(log.source, str(data.get("residual", "")), (first, last), tuple(log.parts), log.part, log.layer,
                   geo.area_m2, log.ilt_k, g_id, fits)
