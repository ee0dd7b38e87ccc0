"""Fit the conductance model G(A) to a build log (docs/domain.md, "Fitting G"): inverse
identification of G_k, least-squares fits of the three families over a layer range, and the
forward prediction with its MAPE (:func:`fit_log`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from planner.artefacts.buildlog import BuildLog
from planner.errors import PlannerError
from planner.thermal.loggeometry import LogGeometry, log_geometry
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel, MODEL_PARAMS, PARAM_UNITS, conductance_problem
from planner.thermal.inverse import g_from_ilt_pair
from planner.thermal.model import layer_map, off_time_s
from planner.thermal.predict import predict_log_forward  # noqa: F401  (re-exported: its home before)

RESIDUALS = ("ilt", "g")
KINDS = ("constant", "area", "linear")  # the paper's two, and G = beta + kappa A
SELECT = (*KINDS, "best")


@dataclass(frozen=True)
class ParamFit:
    """One fitted conductance model and how well it predicts the log.

    ilt_pred_k: forward prediction per log row [K] (NaN before the first fitted layer);
    mape_*_pct: MAPE over all predicted layers, inside the fit range, after it (NaN if empty);
    rms_residual: RMS of the least-squares residual (K for "ilt", W/K for "g").
    """

    kind: str
    params: dict[str, float]
    se: dict[str, float]
    ilt_pred_k: np.ndarray
    mape_pct: float
    mape_in_pct: float
    mape_out_pct: float
    rms_residual: float
    n_residuals: int
    converged: bool
    message: str

    @property
    def model(self) -> ConductanceModel:
        return ConductanceModel(self.kind, **self.params)

    def to_json_dict(self) -> dict:
        out: dict = {}
        for k, v in self.params.items():
            out[k] = _num(v)
            out[f"{k}_se"] = _num(self.se[k])
        out.update(
            mape_pct=_num(self.mape_pct),
            mape_in_pct=_num(self.mape_in_pct),
            mape_out_pct=_num(self.mape_out_pct),
            rms_residual=_num(self.rms_residual),
            n_residuals=self.n_residuals,
            converged=self.converged,
            units={k: PARAM_UNITS[k] for k in self.params},
        )
        return out


@dataclass(frozen=True)
class FitResult:
    """Everything `planner fit` reports; per-row arrays are aligned with the (sorted) log."""

    fit_layers: tuple[int, int]
    residual: str
    parts: tuple[str, ...]
    part: np.ndarray
    layer: np.ndarray
    area_m2: np.ndarray
    ilt_k: np.ndarray
    g_identified_w_per_k: np.ndarray  # for the pair (this row, next layer); NaN if none
    reason: np.ndarray  # why g_identified is NaN ("" where solved or no next layer)
    in_fit: np.ndarray  # bool: this row's pair is in the least squares
    constant: ParamFit
    area: ParamFit
    linear: ParamFit
    mat: ThermalConstants
    source: str = "log"
    selected: str = "area"

    def fit(self, kind: str) -> ParamFit:
        return {"constant": self.constant, "area": self.area, "linear": self.linear}[kind]

    def model(self, kind: str | None = None) -> ConductanceModel:
        return self.fit(kind or self.selected).model

    def no_solution_layers(self) -> list[dict]:
        """Pairs (layer k -> k+1) whose G_k has no solution, with the reason."""
        has_next = np.zeros(len(self.layer), dtype=bool)
        has_next[:-1] = (self.part[:-1] == self.part[1:]) & (self.layer[1:] == self.layer[:-1] + 1)
        bad = np.nonzero(has_next & ~np.isfinite(self.g_identified_w_per_k))[0]
        return [{"part": str(self.part[i]), "layer": int(self.layer[i]), "reason": str(self.reason[i])} for i in bad]

    def to_json_dict(self) -> dict:
        return {
            "residual": {"ilt": "one-step ILT [K]", "g": "identified G_k [W/K] (paper)"}[self.residual],
            "residual_kind": self.residual,
            "fit_layers": [int(self.fit_layers[0]), int(self.fit_layers[1])],
            "parts": list(self.parts),
            "n_pairs": int(self.in_fit.sum()),
            # the areas the lumped fits were made on: model.json's G is checked over them at load
            "fit_area_m2": [float(np.min(self.area_m2[self.in_fit])), float(np.max(self.area_m2[self.in_fit]))],
            "constant": self.constant.to_json_dict(),
            "area": self.area.to_json_dict(),
            "linear": self.linear.to_json_dict(),
            "selected": self.selected,
            "model": self.model().to_json_dict(),
            "no_solution_layers": self.no_solution_layers(),
            "constants": self.mat.to_json_dict(),
            "mape_definition": "100/N sum |T - T_hat| / T, kelvin; in = layers FIRST+1..LAST, out = LAST+1..end, predicted from the measured ILT at FIRST",
        }


def _num(v):
    """JSON has no NaN or infinity: write null."""
    v = float(v)
    return v if math.isfinite(v) else None


def _mape(measured, predicted, mask) -> float:
    m = mask & np.isfinite(predicted) & np.isfinite(measured)
    if not m.any():
        return math.nan
    return float(100.0 * np.mean(np.abs(measured[m] - predicted[m]) / measured[m]))


def fit_log(
    log: BuildLog,
    table,
    mat: ThermalConstants,
    layers: tuple[int, int],
    residual: str = "ilt",
    parts: list[str] | None = None,
    select: str = "best",
) -> FitResult:
    """Identify G_k, fit both conductance models over ``layers`` (FIRST, LAST) and predict.

    ``table``: the ``LayerTable`` of the build (areas; exposure if the log has none; the other
    parts' laser time). ``parts``: restrict the fit to these parts (default: all in the log,
    fitted jointly: one material, one model).

    1. Inverse identification: G_k for every consecutive layer pair of every part of the log
       (:func:`planner.thermal.inverse.g_from_ilt_pair`); pairs without a solution are listed.
    2. Least squares (``scipy.optimize.least_squares(method="lm")``) over the pairs (k, k+1) with
       FIRST <= k < LAST (so ``--layers 100:300`` uses the 200 pairs whose two ILTs are both in
       100..300, the paper's "first 200 layers"), for G = gamma and G = alpha / A + beta (the
       paper's two) and for G = beta + kappa A (ours: docs/calibration.md shows a machine where
       neither of the paper's can follow a conductance that grows with the area).
    3. Forward prediction of the whole log from the first fitted layer, starting from the measured
       ILT there and driven by the log's power, dwell and exposure; MAPE (kelvin, as the paper)
       inside the fit range (layers FIRST+1..LAST) and after it (LAST+1..end).

    The residual. The paper minimises sum (G_k - G(A_k))^2 over the identified G_k. We minimise by
    default the one-step ILT residual r_k = T(ILT_k^meas; G(A_k)) - ILT_{k+1}^meas [K] instead
    (``residual="ilt"``), because (a) the camera's error is in kelvin and about the same on every
    layer (+-1.5 K), while the error of an identified G_k is that error divided by the layer's
    sensitivity dT/dG, which varies by orders of magnitude over a build, so unweighted G residuals
    let the least informative layers dominate; to first order the ILT residual IS the G residual
    weighted by that sensitivity, i.e. the maximum-likelihood fit for Gaussian ILT noise; and (b) it
    uses every pair, including those whose G_k has no solution (dropping them biases the fit toward
    the layers that happen to be invertible). ``residual="g"`` gives the paper's fit for comparison.
    Both agree exactly on noise-free logs. The identified G_k are used to start the least squares
    (a linear fit, closed form) and are reported.

    Standard errors: sqrt(diag((J^T J)^-1) * SSR / (m - p)) from the Jacobian at the solution.
    """
    first, last = _fit_range(residual, select, layers)
    log = _of_parts(log, parts)
    pairs = _layer_pairs(log, table, mat, first, last, residual)
    scale = _Scale.of(pairs)
    fits = {kind: _fit_kind(kind, pairs, scale, mat, residual) for kind in KINDS}
    select = _physical(fits, select, pairs.a_fit, log, (first, last))
    return FitResult(
        fit_layers=(first, last),
        residual=residual,
        parts=tuple(log.parts),
        part=log.part,
        layer=log.layer,
        area_m2=pairs.geo.area_m2,
        ilt_k=log.ilt_k,
        g_identified_w_per_k=pairs.g_id,
        reason=pairs.reason,
        in_fit=pairs.in_fit,
        constant=fits["constant"],
        area=fits["area"],
        linear=fits["linear"],
        mat=mat,
        source=log.source,
        selected=select,
    )


def _fit_range(residual: str, select: str, layers: tuple[int, int]) -> tuple[int, int]:
    """(FIRST, LAST) of ``--layers``, once the residual, the selection and the range are checked."""
    if residual not in RESIDUALS:
        raise PlannerError(f"fit residual {residual!r}: expected one of {', '.join(RESIDUALS)}")
    if select not in SELECT:
        raise PlannerError(f"fit: select {select!r}: expected one of {', '.join(SELECT)}")
    first, last = int(layers[0]), int(layers[1])
    if first < 1 or last <= first:
        raise PlannerError(f"--layers {first}:{last}: need 1 <= FIRST < LAST (a fit needs at least one layer pair)")
    return first, last


def _of_parts(log: BuildLog, parts: list[str] | None) -> BuildLog:
    """The log's rows of ``parts`` (all rows if None); a part the log does not hold is refused."""
    if parts is None:
        return log
    missing = [p for p in parts if p not in log.parts]
    if missing:
        raise PlannerError(f"{log.source}: no part(s) {', '.join(missing)} in the log (parts: {', '.join(log.parts)})")
    return log.select_rows(np.isin(log.part, list(parts)))


@dataclass(frozen=True)
class _LayerPairs:
    """The log's layer pairs (k, k+1) of each part, identified, and those the least squares uses.

    Per log row (n,): ``g_id`` [W/K] identified for the pair that starts there (NaN if none),
    ``reason`` why it is NaN, ``in_fit`` whether the pair is fitted. Per fitted pair (the rows
    ``f``): ``a_fit`` [m^2], ``args`` (ILT_k [K], ILT_k+1 [K], area [m^2], power [W], exposure
    [s], off time [s]) and ``g_ok`` (its G_k was identified).
    """

    log: BuildLog
    geo: LogGeometry
    first: int
    last: int
    g_id: np.ndarray
    reason: np.ndarray
    in_fit: np.ndarray
    f: np.ndarray
    a_fit: np.ndarray
    args: tuple
    g_ok: np.ndarray


def _layer_pairs(log: BuildLog, table, mat: ThermalConstants, first: int, last: int, residual: str) -> _LayerPairs:
    """Step 1 of :func:`fit_log`: G_k of every consecutive pair of the log, and the pairs FIRST <= k < LAST."""
    geo = log_geometry(log, table)
    off = off_time_s(log.idt_s, mat, geo.other_laser_s)
    n = len(log)
    has_next = np.zeros(n, dtype=bool)
    has_next[:-1] = (log.part[:-1] == log.part[1:]) & (log.layer[1:] == log.layer[:-1] + 1)  # rows are sorted
    i = np.nonzero(has_next)[0]
    ident = g_from_ilt_pair(log.ilt_k[i], log.ilt_k[i + 1], geo.area_m2[i], log.power_w[i], geo.exposure_s[i], off[i], mat)
    g_id = np.full(n, np.nan)
    reason = np.full(n, "", dtype=object)
    g_id[i] = ident.g_w_per_k
    reason[i] = ident.reason
    in_fit = has_next & (log.layer >= first) & (log.layer < last)
    if not in_fit.any():
        spans = ", ".join(f"{p} {log.layer[log.part == p].min()}..{log.layer[log.part == p].max()}" for p in log.parts)
        raise PlannerError(f"{log.source}: --layers {first}:{last} holds no layer pair of the log (layers: {spans})")
    f = np.nonzero(in_fit)[0]
    args = (log.ilt_k[f], log.ilt_k[f + 1], geo.area_m2[f], log.power_w[f], geo.exposure_s[f], off[f])
    g_ok = np.isfinite(g_id[f])
    if residual == "g" and g_ok.sum() < 1:
        raise PlannerError(
            f"{log.source}: no layer pair in {first}:{last} has an identifiable G (e.g. {reason[f][0]}); "
            f"use the ILT residual or another range"
        )
    return _LayerPairs(log, geo, first, last, g_id, reason, in_fit, f, args[2], args, g_ok)


@dataclass(frozen=True)
class _Scale:
    """The least squares' parameters scaled to O(1): ``g_ref`` [W/K] a typical conductance of the
    fitted pairs, ``a_ref`` [m^2] a typical area."""

    g_ref: float
    a_ref: float

    @classmethod
    def of(cls, pairs: _LayerPairs) -> "_Scale":
        g_ref = float(np.median(pairs.g_id[pairs.f][pairs.g_ok])) if pairs.g_ok.any() else 1e-3
        g_ref = g_ref if g_ref > 0 else 1e-3
        return cls(g_ref, float(np.median(pairs.a_fit)))

    def model(self, kind: str, u: np.ndarray) -> ConductanceModel:
        """The model of the scaled parameters ``u``."""
        if kind == "constant":
            return ConductanceModel.constant(self.g_ref * u[0])
        if kind == "linear":
            return ConductanceModel.linear(self.g_ref * u[0], self.g_ref / self.a_ref * u[1])
        return ConductanceModel.area(self.g_ref * self.a_ref * u[0], self.g_ref * u[1])

    def design(self, kind: str, a_m2: np.ndarray) -> np.ndarray:
        """(n, p): G / g_ref = design @ u at the areas ``a_m2``."""
        if kind == "constant":
            return np.ones((a_m2.size, 1))
        if kind == "linear":
            return np.column_stack([np.ones(a_m2.size), a_m2 / self.a_ref])
        return np.column_stack([self.a_ref / a_m2, np.ones(a_m2.size)])

    def se(self, kind: str, se_u: np.ndarray) -> dict[str, float]:
        """The standard errors of the scaled parameters in the model's units."""
        if kind == "constant":
            return {"gamma": self.g_ref * se_u[0]}
        if kind == "linear":
            return {"beta": self.g_ref * se_u[0], "kappa": self.g_ref / self.a_ref * se_u[1]}
        return {"alpha": self.g_ref * self.a_ref * se_u[0], "beta": self.g_ref * se_u[1]}


def _fit_kind(kind: str, pairs: _LayerPairs, scale: _Scale, mat: ThermalConstants, residual: str) -> ParamFit:
    """Steps 2 and 3 of :func:`fit_log` for one family: its least squares, its forward prediction."""
    n, a_fit, g_ok = len(pairs.log), pairs.a_fit, pairs.g_ok
    X = scale.design(kind, a_fit)
    if kind != "constant" and np.ptp(a_fit) <= 1e-9 * scale.a_ref:
        return _failed_fit(kind, n, f"all layers in the fit range have the same area; the {kind} model is not identifiable")
    if g_ok.sum() >= X.shape[1]:
        u0, *_ = np.linalg.lstsq(X[g_ok], pairs.g_id[pairs.f][g_ok] / scale.g_ref, rcond=None)
    else:
        u0 = np.array([1.0]) if kind == "constant" else (np.array([0.0, 1.0]) if kind == "area" else np.array([1.0, 0.0]))
    fun, m = _residual_of(X, pairs, scale.g_ref, mat, residual)
    if m < X.shape[1]:
        return _failed_fit(kind, n, f"{m} residual(s) for {X.shape[1]} parameter(s) in {pairs.first}:{pairs.last}")
    with np.errstate(over="ignore", invalid="ignore"):
        res = least_squares(fun, u0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000)
    mdl = scale.model(kind, res.x)
    pred = predict_log_forward(pairs.log, pairs.geo, mdl, mat, pairs.first)
    ilt, layer, first, last = pairs.log.ilt_k, pairs.log.layer, pairs.first, pairs.last
    return ParamFit(
        kind=kind,
        params=mdl.params,
        se=scale.se(kind, _standard_errors(res, m)),
        ilt_pred_k=pred,
        mape_pct=_mape(ilt, pred, layer > first),
        mape_in_pct=_mape(ilt, pred, (layer > first) & (layer <= last)),
        mape_out_pct=_mape(ilt, pred, layer > last),
        rms_residual=float(np.sqrt(np.mean(res.fun * res.fun))),
        n_residuals=m,
        converged=bool(res.success and np.all(np.isfinite(res.x))),
        message=str(res.message),
    )


def _residual_of(X: np.ndarray, pairs: _LayerPairs, g_ref: float, mat: ThermalConstants, residual: str):
    """(residual function of the scaled parameters, its length m): the one-step ILT residual [K]
    over every fitted pair, or the identified G residual [W/K] over those with a G_k."""
    if residual == "ilt":
        t0, t1, a, p, te, off = pairs.args

        def fun(u):
            g = g_ref * (X @ u)
            return layer_map(t0, a, p, te, off, g, mat) - t1

        return fun, pairs.f.size
    Xg, target = X[pairs.g_ok], pairs.g_id[pairs.f][pairs.g_ok] / g_ref

    def fun(u):
        return g_ref * (Xg @ u - target)

    return fun, int(pairs.g_ok.sum())


def _standard_errors(res, m: int) -> np.ndarray:
    """sqrt(diag((J^T J)^-1) * SSR / (m - p)) of the scaled parameters at the least squares' solution
    ``res``; NaN without a degree of freedom, with a non-finite or a singular Jacobian."""
    u, r = res.x, res.fun
    dof = m - u.size
    se_u = np.full(u.size, np.nan)
    if dof > 0 and np.all(np.isfinite(res.jac)):
        jtj = res.jac.T @ res.jac
        s2 = float(r @ r) / dof
        try:
            se_u = np.sqrt(np.abs(np.diag(np.linalg.inv(jtj))) * s2)
        except np.linalg.LinAlgError:
            pass
    return se_u


def _physical(fits: dict[str, ParamFit], select: str, a_fit: np.ndarray, log: BuildLog, layers) -> str:
    """The fit to plan with (_selected) among those whose G is a physical conductance over the fitted
    layers' areas ``a_fit`` [m^2]; none, or a named one that is not, is refused with the likely cause."""
    why = {k: conductance_problem(fits[k].model, a_fit) for k in KINDS if fits[k].converged}
    sound = {k: v if why.get(k) is None else replace(v, converged=False) for k, v in fits.items()}
    named = select != "best" and why.get(select) is not None
    if not named and any(why.get(k) is None for k in why):
        return _selected(sound, select) if select == "best" else _selected(fits, select)
    kind = select if named else next(iter(why), None)
    if kind is None:
        return _selected(fits, select)  # none converged: the summary says so (as before)
    others = [k for k in why if why[k] is None]
    way = f"--select {' or '.join(others)} fits a physical one" if others else _units_hint(log)
    raise PlannerError(f"{log.source}: fit on layers {layers[0]}:{layers[1]}: {why[kind]}; {way}; no model.json written")


def _units_hint(log: BuildLog) -> str:
    """The likely cause of an unphysical fit, from the log's own values."""
    p_max, t_max = float(np.max(log.power_w)), float(np.nanmax(log.ilt_k))
    if 0 < p_max < 10.0:
        return f"the log's power_w is at most {p_max:g} W: a log in kW? (power_w is in W)"
    if t_max < 373.15:
        return f"the log's ilt_k is at most {t_max:g} K: temperatures in C? (ilt_k is in K)"
    return ("check the log's units (power_w in W, ilt_k in K, idt_s in s) and that the layer table (--table) is the "
            "build's")


def _selected(fits: dict[str, ParamFit], select: str) -> str:
    """The fit model.json plans with: ``select`` if it converged, else the best converged one.

    "best": the converged fit whose forward prediction is closest inside the fit range (MAPE
    over the fitted layers only: the layers after the range are the test, not the choice).
    """
    ok = [k for k in KINDS if fits[k].converged and math.isfinite(fits[k].mape_in_pct)]
    if select != "best" and fits[select].converged:
        return select
    if not ok:
        return "area" if select == "best" else select
    return min(ok, key=lambda k: fits[k].mape_in_pct)


def _failed_fit(kind, n, why) -> ParamFit:
    names = MODEL_PARAMS[kind]
    nan = {k: math.nan for k in names}
    return ParamFit(kind, dict(nan), dict(nan), np.full(n, np.nan), math.nan, math.nan, math.nan, math.nan, 0, False, why)
