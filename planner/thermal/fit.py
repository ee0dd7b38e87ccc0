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
from planner.thermal.loggeometry import log_geometry
from planner.thermal.model import (
    MODEL_PARAMS,
    PARAM_UNITS,
    ConductanceModel,
    ThermalConstants,
    conductance_problem,
    g_from_ilt_pair,
    layer_map,
    off_time_s,
)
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
       (:func:`planner.thermal.model.g_from_ilt_pair`); pairs without a solution are listed.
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
    if residual not in RESIDUALS:
        raise PlannerError(f"fit residual {residual!r}: expected one of {', '.join(RESIDUALS)}")
    if select not in SELECT:
        raise PlannerError(f"fit: select {select!r}: expected one of {', '.join(SELECT)}")
    first, last = int(layers[0]), int(layers[1])
    if first < 1 or last <= first:
        raise PlannerError(f"--layers {first}:{last}: need 1 <= FIRST < LAST (a fit needs at least one layer pair)")
    if parts is not None:
        missing = [p for p in parts if p not in log.parts]
        if missing:
            raise PlannerError(f"{log.source}: no part(s) {', '.join(missing)} in the log (parts: {', '.join(log.parts)})")
        log = log.select_rows(np.isin(log.part, list(parts)))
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
    a_fit = geo.area_m2[f]
    args = (log.ilt_k[f], log.ilt_k[f + 1], a_fit, log.power_w[f], geo.exposure_s[f], off[f])
    g_ok = np.isfinite(g_id[f])
    if residual == "g" and g_ok.sum() < 1:
        raise PlannerError(
            f"{log.source}: no layer pair in {first}:{last} has an identifiable G (e.g. {reason[f][0]}); "
            f"use the ILT residual or another range"
        )

    # Scale the parameters to O(1): G_ref a typical conductance, A_ref a typical area.
    g_ref = float(np.median(g_id[f][g_ok])) if g_ok.any() else 1e-3
    g_ref = g_ref if g_ref > 0 else 1e-3
    a_ref = float(np.median(a_fit))

    def model_of(kind, u):
        if kind == "constant":
            return ConductanceModel.constant(g_ref * u[0])
        if kind == "linear":
            return ConductanceModel.linear(g_ref * u[0], g_ref / a_ref * u[1])
        return ConductanceModel.area(g_ref * a_ref * u[0], g_ref * u[1])

    def design(kind):
        if kind == "constant":
            return np.ones((a_fit.size, 1))
        if kind == "linear":
            return np.column_stack([np.ones(a_fit.size), a_fit / a_ref])
        return np.column_stack([a_ref / a_fit, np.ones(a_fit.size)])

    fits = {}
    for kind in KINDS:
        X = design(kind)
        if kind != "constant" and np.ptp(a_fit) <= 1e-9 * a_ref:
            fits[kind] = _failed_fit(kind, n, f"all layers in the fit range have the same area; the {kind} model is not identifiable")
            continue
        if g_ok.sum() >= X.shape[1]:
            u0, *_ = np.linalg.lstsq(X[g_ok], g_id[f][g_ok] / g_ref, rcond=None)
        else:
            u0 = np.array([1.0]) if kind == "constant" else (np.array([0.0, 1.0]) if kind == "area" else np.array([1.0, 0.0]))
        if residual == "ilt":

            def fun(u, X=X):
                g = g_ref * (X @ u)
                return layer_map(args[0], args[2], args[3], args[4], args[5], g, mat) - args[1]

            m = f.size
        else:
            Xg, target = X[g_ok], g_id[f][g_ok] / g_ref

            def fun(u, Xg=Xg, target=target):
                return g_ref * (Xg @ u - target)

            m = int(g_ok.sum())
        if m < X.shape[1]:
            fits[kind] = _failed_fit(kind, n, f"{m} residual(s) for {X.shape[1]} parameter(s) in {first}:{last}")
            continue
        with np.errstate(over="ignore", invalid="ignore"):
            res = least_squares(fun, u0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000)
        u = res.x
        r = res.fun
        dof = m - u.size
        se_u = np.full(u.size, np.nan)
        if dof > 0 and np.all(np.isfinite(res.jac)):
            jtj = res.jac.T @ res.jac
            s2 = float(r @ r) / dof
            try:
                se_u = np.sqrt(np.abs(np.diag(np.linalg.inv(jtj))) * s2)
            except np.linalg.LinAlgError:
                pass
        mdl = model_of(kind, u)
        params = mdl.params
        if kind == "constant":
            se = {"gamma": g_ref * se_u[0]}
        elif kind == "linear":
            se = {"beta": g_ref * se_u[0], "kappa": g_ref / a_ref * se_u[1]}
        else:
            se = {"alpha": g_ref * a_ref * se_u[0], "beta": g_ref * se_u[1]}
        pred = predict_log_forward(log, geo, mdl, mat, first)
        layer = log.layer
        fits[kind] = ParamFit(
            kind=kind,
            params=params,
            se=se,
            ilt_pred_k=pred,
            mape_pct=_mape(log.ilt_k, pred, layer > first),
            mape_in_pct=_mape(log.ilt_k, pred, (layer > first) & (layer <= last)),
            mape_out_pct=_mape(log.ilt_k, pred, layer > last),
            rms_residual=float(np.sqrt(np.mean(r * r))),
            n_residuals=m,
            converged=bool(res.success and np.all(np.isfinite(u))),
            message=str(res.message),
        )
    select = _physical(fits, select, a_fit, log, (first, last))
    return FitResult(
        fit_layers=(first, last),
        residual=residual,
        parts=tuple(log.parts),
        part=log.part,
        layer=log.layer,
        area_m2=geo.area_m2,
        ilt_k=log.ilt_k,
        g_identified_w_per_k=g_id,
        reason=reason,
        in_fit=in_fit,
        constant=fits["constant"],
        area=fits["area"],
        linear=fits["linear"],
        mat=mat,
        source=log.source,
        selected=select,
    )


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
