"""`planner identify`: the heating law's LTI model from a build log with power excitation.

The ILT responds to the power of the layer before and, through the heat stored below, to the
ILT before that; geometry and dwell add a slowly varying drive d_k. An ARX model in levels,
y_{k+1} = a1 y_k + ... + b1 u_k + ... + d_k, is fitted by least squares with d_k a smooth
function of the layer (Legendre polynomials up to degree 6 on each stretch of measured ILT:
differencing instead would amplify the camera noise and bias a1), for orders 1 and 2; the
order with the lower BIC is kept. The
state-space form is the observable canonical one, so C B = b1: the one-layer gain of the ILT
to the power [K/W] that the heating law uses.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from planner.artefacts.buildlog import BuildLog
from planner.errors import PlannerError
from planner.workspace import Workspace, sha256_file, sidecar, write_text_atomic

HEATING_MODEL_JSON = "heating_model.json"


DRIFT_DEGREE = 6


def _regression(y: np.ndarray, u: np.ndarray, order: int):
    """Rows (lagged y, lagged u, drift basis) and targets y_{k+1} for one measured stretch."""
    n = len(y)
    k = np.arange(order - 1, n - 1)
    lag_y = np.column_stack([y[k - i] for i in range(order)])
    lag_u = np.column_stack([u[k - i] for i in range(order)])
    t = np.linspace(-1.0, 1.0, n)[k]
    drift = np.polynomial.legendre.legvander(t, DRIFT_DEGREE)
    return np.hstack([lag_y, lag_u, drift]), y[k + 1]


def _runs(mask: np.ndarray) -> list[slice]:
    """Contiguous stretches where mask is True."""
    out, start = [], None
    for i, m in enumerate(np.append(mask, False)):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append(slice(start, i))
            start = None
    return out


def identify(log: BuildLog, layers: tuple[int, int] | None = None, orders=(1, 2)) -> dict:
    fits = {}
    for n in orders:
        xs, ys = [], []
        for part in log.parts:
            rows = np.nonzero(log.part == part)[0]
            if layers is not None:
                rows = rows[(log.layer[rows] >= layers[0]) & (log.layer[rows] <= layers[1])]
            y = log.ilt_k[rows]
            u = log.power_w[rows]
            for run in _runs(np.isfinite(y)):
                if run.stop - run.start < 2 * n + DRIFT_DEGREE + 10:
                    continue
                x, t = _regression(y[run], u[run], n)
                xs.append(x)
                ys.append(t)
        if not xs:
            raise PlannerError(f"{log.source}: no stretch of measured ILT long enough to identify an order-{n} model")
        # Each stretch has its own drift columns: place them block-diagonally.
        width = 2 * n
        blocks = sum(xb.shape[1] - width for xb in xs)
        x = np.zeros((sum(len(t) for t in ys), width + blocks))
        row = col = 0
        for xb in xs:
            m_rows, extra = len(xb), xb.shape[1] - width
            x[row:row + m_rows, :width] = xb[:, :width]
            x[row:row + m_rows, width + col: width + col + extra] = xb[:, width:]
            row += m_rows
            col += extra
        t = np.concatenate(ys)
        if np.ptp(x[:, n]) == 0:
            raise PlannerError(f"{log.source}: the power never changes; record a log with `planner run --excite`")
        theta, *_ = np.linalg.lstsq(x, t, rcond=None)
        resid = t - x @ theta
        rss = float(resid @ resid)
        m = len(t)
        bic = m * math.log(max(rss / m, 1e-300)) + x.shape[1] * math.log(m)
        a_coef, b_coef = theta[:n], theta[n:2 * n]
        # observable canonical form: xi_{k+1} = A xi_k + B u_k, y = C xi
        a = np.zeros((n, n))
        a[:, 0] = a_coef
        a[:-1, 1:] = np.eye(n - 1)
        fits[n] = {"order": n, "a_coef": a_coef.tolist(), "b_coef": b_coef.tolist(), "rms_k": math.sqrt(rss / m),
                   "bic": bic, "rows": m, "model": {"a": a.tolist(), "b": b_coef.tolist(), "c": [1.0] + [0.0] * (n - 1)}}
    best = min(fits.values(), key=lambda f: f["bic"])
    cb = best["b_coef"][0]
    if not cb > 0:
        raise PlannerError(f"{log.source}: identified one-layer gain C B = {cb:.3g} K/W is not positive; "
                           "the log does not show power heating the part (more excitation or other layers)")
    return {"selected_order": best["order"], "cb_k_per_w": cb, "model": best["model"], "fits": list(fits.values())}


def run_identify(log_path: Path, workspace: Workspace, cfg, layers=None, out: Path | None = None) -> dict:
    log = BuildLog.from_csv(log_path, ambient_k=cfg.material.ambient_temperature_k)
    result = identify(log, layers)
    target = out or workspace.ensure().path(HEATING_MODEL_JSON)
    body = {**sidecar("heating model", {"u": "W", "y": "K", "cb_k_per_w": "K/W"}, source_log=str(log_path),
                      source_log_sha256=sha256_file(log_path), layers=list(layers) if layers else None), **result}
    write_text_atomic(Path(target), json.dumps(body, indent=2) + "\n")
    return {"heating_model": str(target), **{k: v for k, v in result.items() if k != "fits"},
            "fits": [{k: f[k] for k in ("order", "rms_k", "bic", "a_coef", "b_coef")} for f in result["fits"]]}
