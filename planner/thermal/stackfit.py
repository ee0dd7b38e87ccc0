"""Fit the layer-stack model (:mod:`planner.thermal.stack`) to one or more build logs.

The stack model has hidden states (the nodes below the top), so it is not fitted layer pair by
layer pair like the lumped element: every part of every log is simulated from its first layer,
driven by the log's own power, dwell and exposure, and the least squares
(``scipy.optimize.least_squares``, trust-region reflective, in the logarithms of the
parameters) minimises the difference to every measured ILT and pre-dwell temperature in the fit
range [K]. The pre-dwell readings matter: they hold each layer's cooling through its dwell,
which a static build does not otherwise vary.

Inside the fit the top's radiation is evaluated at the measured ILT of each layer (the log says
what the temperature was), so one residual evaluation is a vectorised map per layer and a loop
of matrix-vector products; the forward prediction reported afterwards is the model's own
(:func:`planner.thermal.stack.simulate_plate`, radiation at its own top).

Standard errors: sqrt(diag((J^T J)^-1) SSR / (m - p)) in the log-parameters, times the
parameter (first order).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from planner.artefacts.buildlog import BuildLog
from planner.errors import PlannerError
from planner.thermal import stack as st
from planner.thermal.loggeometry import log_geometry
from planner.thermal.constants import ThermalConstants


@dataclass
class PartRun:
    """One part of one log, ready to simulate: arrays over the part's layers 1..n."""

    label: str
    log: str
    part: str
    stack: st.PartStack
    layer: np.ndarray
    power_w: np.ndarray
    exposure_s: np.ndarray
    other_laser_s: np.ndarray
    idt_s: np.ndarray
    ilt_k: np.ndarray
    pre_idt_k: np.ndarray
    rows: np.ndarray  # the log's row of each layer
    pause_s: np.ndarray = field(default=None)  # the machine's power-change pause before each layer
    fused_at_s: np.ndarray = field(default=None)
    exposure_cache: dict = field(default_factory=dict)

    def in_range(self, layers) -> np.ndarray:
        if layers is None:
            return np.ones(len(self.layer), dtype=bool)
        return (self.layer >= layers[0]) & (self.layer <= layers[1])


def part_runs(log: BuildLog, table, mat: ThermalConstants, parts=None, pause_s: float = 0.0) -> list[PartRun]:
    """The parts of a log with their geometry from the layer table (checked: from layer 1 on).

    pause_s [s]: the machine's pause before a layer whose power differs from the layer before
    (machine.controller_pause_s: a build log does not record it).
    """
    geo = log_geometry(log, table)
    out = []
    for part in log.parts:
        if parts and part not in parts:
            continue
        idx = np.nonzero(log.part == part)[0]
        idx = idx[np.argsort(log.layer[idx])]
        layers = log.layer[idx]
        if layers[0] != 1:
            raise PlannerError(
                f"{log.source}: part {part} starts at layer {layers[0]}: the stack model simulates a part from its "
                f"first layer, so its log must start at layer 1"
            )
        stk = st.PartStack.from_table(table, part)
        n = int(layers[-1])
        stk = stk.head(n)
        run = PartRun(
            label=f"{log.source}:{part}", log=str(log.source), part=str(part), stack=stk, layer=layers, power_w=log.power_w[idx],
            exposure_s=geo.exposure_s[idx], other_laser_s=geo.other_laser_s[idx], idt_s=log.idt_s[idx],
            ilt_k=log.ilt_k[idx],
            pre_idt_k=log.pre_idt_k[idx] if log.pre_idt_k is not None else np.full(len(idx), np.nan), rows=idx,
        )
        run.pause_s = st.power_change_pauses(run.power_w, pause_s)
        run.fused_at_s = st.fused_times_s(run.exposure_s + run.other_laser_s + mat.recoat_s + run.idt_s
                                          + np.concatenate([run.pause_s[1:], [0.0]]))
        out.append(run)
    return out


def _measured_top(run: PartRun, mat: ThermalConstants) -> np.ndarray:
    """The top's temperature each layer's radiation is taken at inside the fit: the measured
    ILT, interpolated over unread layers (the plate's temperature before the first reading)."""
    ok = np.isfinite(run.ilt_k)
    if not ok.any():
        return np.full(len(run.layer), mat.initial_temperature_k)
    x = np.arange(len(run.layer))
    return np.interp(x, x[ok], run.ilt_k[ok], left=mat.initial_temperature_k)


def fit_maps_trajectory(run: PartRun, model: st.StackModel, mat: ThermalConstants) -> st.StackTrajectory:
    """The fit's own simulation of one part (radiation at the measured ILT)."""
    system = st.stack_system(run.stack, model.params, mat, model.layout)
    key = model.layout
    if key not in run.exposure_cache:
        run.exposure_cache[key] = st.side_exposure(system, run.fused_at_s)
    maps = st.stack_maps(system, _measured_top(run, mat), run.fused_at_s, run.exposure_cache[key])
    return st.simulate_maps(maps, run.power_w, run.exposure_s, run.other_laser_s + mat.recoat_s, run.idt_s,
                            st.initial_state(mat, model.layout), run.pause_s)


def forward(run: PartRun, model: st.StackModel, mat: ThermalConstants) -> st.PlateTrajectory:
    """The model's forward prediction of one part of a log (its own radiation), as one plate."""
    system = st.stack_system(run.stack, model.params, mat, model.layout)
    col = (slice(None), None)
    return st.simulate_plate([system], run.power_w[col], run.exposure_s[col], run.other_laser_s[col], mat.recoat_s,
                             np.ones((len(run.layer), 1), dtype=bool), idt_s=run.idt_s, pause_s=run.pause_s)


@dataclass(frozen=True)
class LogStats:
    """How well the model's forward prediction follows one part of one log (kelvin, MAPE in %)."""

    label: str
    log: str
    part: str
    layers: int
    measured: int
    mape_pct: float
    mape_in_pct: float
    mape_out_pct: float
    mape_after_pct: float
    max_error_k: float
    bias_k: float

    def to_json_dict(self) -> dict:
        return {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class StackFit:
    model: st.StackModel
    se: dict
    rms_k: float
    n_residuals: int
    converged: bool
    message: str
    nfev: int
    fit_s: float
    layers: tuple[int, int] | None
    stats: list[LogStats]
    predictions: list[np.ndarray]  # per part run: forward ILT per layer [K]

    @property
    def at_bound(self) -> list[str]:
        """The fitted parameters that ended at an end of their physical range (stack.PARAM_RANGES)."""
        out = []
        for name in self.model.fitted:
            v = getattr(self.model.params, name)
            lo, hi = st.PARAM_RANGES[name]
            if v <= max(lo, 1e-6) * (1 + 1e-6) or v >= hi * (1 - 1e-6):
                out.append(name)
        return out

    def to_json_dict(self) -> dict:
        out = self.model.to_json_dict()
        out.update(
            se={k: self.se.get(k) for k in self.model.fitted},  # None: kept from the start, not fitted on these logs
            rms_residual_k=self.rms_k, n_residuals=self.n_residuals, converged=self.converged, message=self.message,
            nfev=self.nfev, fit_s=self.fit_s,
            fit_layers=None if self.layers is None else list(self.layers),
            mape_definition="100/N sum |T - T_hat| / T over the layers with a reading, kelvin; forward from the "
                            "part's first layer at the initial temperature; in / out: inside / outside the paper "
                            "fits' range FIRST+1..LAST",
            logs=[s.to_json_dict() for s in self.stats],
        )
        worst = [s.mape_pct for s in self.stats if math.isfinite(s.mape_pct)]
        out["mape_pct"] = max(worst) if worst else None
        return out


def _bounds(names):
    lo = np.array([math.log(max(st.PARAM_RANGES[n][0], 1e-6)) for n in names])
    hi = np.array([math.log(st.PARAM_RANGES[n][1]) for n in names])
    return lo, hi


def fit_stack(runs: list[PartRun], mat: ThermalConstants, start: st.StackModel, layers=None, report_layers=None,
              prior: tuple[float, float] | None = None) -> StackFit:
    """Least-squares fit of ``start``'s fitted parameters to the part runs (see the module doc).

    layers: (first, last) the layers whose readings count, both included; None: every layer.
    report_layers: the range the MAPE "in" and "out" refer to (default: ``layers``).
    prior: (sd_log, noise_k): ``start``'s parameters as a prior, each log-normal with standard
    deviation sd_log [1], weighed against readings of noise noise_k [K] (a refit during a build,
    whose data may leave a parameter undetermined); None: no prior.
    """
    report_layers = layers if report_layers is None else report_layers
    if not runs:
        raise PlannerError("no part to fit the stack model to")
    names = list(start.fitted)
    if not any(r.stack.supported for r in runs):  # no log can tell the support joint: it keeps its value
        names = [n for n in names if n not in st.SUPPORT_FITTED]
    base = start.params.to_json_dict()
    masks = [(r.in_range(layers) & np.isfinite(r.ilt_k), r.in_range(layers) & np.isfinite(r.pre_idt_k)) for r in runs]
    n_res = int(sum(a.sum() + b.sum() for a, b in masks))
    if n_res < len(names) + 1:
        raise PlannerError(
            f"the fit has {n_res} temperature readings in layers {layers or 'all'}; the stack model needs more than "
            f"{len(names)} (is the log's ilt_k column empty?)"
        )

    def model_of(u) -> st.StackModel:
        d = dict(base)
        d.update({n: float(math.exp(x)) for n, x in zip(names, u)})
        return st.StackModel(st.StackParams(**d), start.layout, start.fitted)

    def residuals(u):
        model = model_of(u)
        out = []
        for run, (m_ilt, m_pre) in zip(runs, masks):
            tr = fit_maps_trajectory(run, model, mat)
            out.append(tr.ilt_k[m_ilt] - run.ilt_k[m_ilt])
            out.append(tr.pre_idt_k[m_pre] - run.pre_idt_k[m_pre])
        if prior is not None:
            out.append(prior[1] * (u - u_prior) / prior[0])
        r = np.concatenate(out)
        return np.where(np.isfinite(r), r, 1e4)

    from scipy.optimize import least_squares  # here: `planner report` reads this module and must stay quick

    lo, hi = _bounds(names)
    u0 = np.clip(np.log([max(base[n], 1e-6) for n in names]), lo + 1e-9, hi - 1e-9)
    u_prior = u0.copy()
    t0 = time.perf_counter()
    sol = least_squares(residuals, u0, bounds=(lo, hi), method="trf", x_scale=1.0, diff_step=1e-4)
    fit_s = time.perf_counter() - t0
    model = model_of(sol.x)
    dof = max(n_res - len(names), 1)
    ssr = float(sol.fun @ sol.fun)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * ssr / dof
        se_log = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        se_log = np.full(len(names), np.inf)
    se = {n: float(getattr(model.params, n) * s) for n, s in zip(names, se_log)}
    stats, preds = [], []
    for run in runs:
        tr = forward(run, model, mat)
        pred = tr.ilt_k[:, 0]
        preds.append(pred)
        stats.append(log_stats(run.label, run, pred, report_layers))
    return StackFit(model, se, math.sqrt(ssr / n_res), n_res, bool(sol.success), str(sol.message), int(sol.nfev), fit_s,
                    None if layers is None else (int(layers[0]), int(layers[1])), stats, preds)


def log_stats(label: str, run: PartRun, pred: np.ndarray, layers=None) -> LogStats:
    """MAPE [%] of a forward prediction against one part run's readings: all, inside ``layers``,
    outside it and from its first layer on (NaN when there is none), the largest error and the
    mean error [K]."""
    ok = np.isfinite(run.ilt_k) & np.isfinite(pred)
    inside = run.in_range(layers)

    def mape(m):
        return _errors(run, pred, m)["mape_pct"]

    e = _errors(run, pred, np.ones_like(ok))
    return LogStats(label, run.log, run.part, len(run.layer), int(ok.sum()), e["mape_pct"], mape(inside),
                    mape(~inside) if layers is not None else math.nan,
                    mape(run.layer >= layers[0]) if layers is not None else math.nan, e["max_error_k"], e["bias_k"])


def _errors(run: PartRun, pred: np.ndarray, mask: np.ndarray) -> dict:
    """A prediction's errors against the readings on the layers of ``mask`` that were read:
    their count, MAPE [%], largest |error| [K] and mean error (bias) [K], NaN without any."""
    m = mask & np.isfinite(run.ilt_k) & np.isfinite(pred)
    err = pred[m] - run.ilt_k[m]
    if not err.size:
        return {"layers": 0, "mape_pct": math.nan, "max_error_k": math.nan, "bias_k": math.nan}
    return {"layers": int(m.sum()), "mape_pct": float(100.0 * np.mean(np.abs(err) / run.ilt_k[m])),
            "max_error_k": float(np.max(np.abs(err))), "bias_k": float(np.mean(err))}


def forward_errors(log: BuildLog, table, model: st.StackModel, mat: ThermalConstants, pause_s: float,
                   after_layer: int) -> dict[str, dict]:
    """How far the model's forward prediction of a build (each part from its first layer, with
    the build's own power and dwell) is from its camera, per part, over the layers after
    ``after_layer``: {part: {layers, mape_pct, max_error_k, bias_k}} (:func:`_errors`)."""
    out = {}
    for run in part_runs(log, table, mat, pause_s=pause_s):
        out[run.part] = _errors(run, forward(run, model, mat).ilt_k[:, 0], run.layer > after_layer)
    return out
