"""Time `fit` + `predict` on a 1000-layer log, against per-layer scipy peers.

    .venv/bin/python benchmarks/thermal.py [--repeat 7]

Prints medians over the repeats (wall clock, this machine) and ratios against two peers: the
inverse identification with ``scipy.optimize.brentq`` called once per layer (instead of the
vectorised bracket + bisection), and the forward prediction integrated with ``solve_ivp``
(instead of the closed form). No assertions: the numbers are for reading.
"""

from __future__ import annotations

import argparse
import math
import os

import numpy as np

from measure import median_time  # benchmarks/measure.py
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from planner.thermal.fit import fit_log
from planner.thermal.loggeometry import log_geometry
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel
from planner.thermal.inverse import g_from_ilt_pair
from planner.thermal.model import layer_map, off_time_s
from planner.thermal.predict import predict, simulated_log
from planner.thermal.synthetic import totem_table


def brentq_per_layer(t0, t1, a, p, te, off, mat):
    out = np.full(t0.size, np.nan)
    for i in range(t0.size):
        def f(lg):
            return float(layer_map(t0[i], a[i], p[i], te[i], off[i], math.exp(lg), mat)) - t1[i]
        try:
            out[i] = math.exp(brentq(f, math.log(1e-10), math.log(1e4), xtol=1e-15, rtol=1e-15))
        except ValueError:  # no sign change at the ends
            pass
    return out


def ivp_forward(t_start, a, p, te, off, g, mat):
    """The forward prediction by time stepping each phase with solve_ivp (LSODA)."""
    cap = mat.heat_capacity_j_per_m2_k * a
    h_a = mat.convection_w_per_m2_k * a
    out = np.empty(a.size)
    t = t_start
    for k in range(a.size):
        out[k] = t
        for power, dt in ((p[k], te[k]), (0.0, off[k])):
            def rhs(_s, y, k=k, power=power):
                return (-g[k] * (y - mat.plate_temperature_k) - h_a[k] * (y - mat.ambient_temperature_k) + mat.absorptivity * power) / cap[k]
            t = float(solve_ivp(rhs, (0.0, dt), [t], method="LSODA", rtol=1e-8, atol=1e-8).y[0, -1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    mat = ThermalConstants()
    table = totem_table(1000)
    truth = ConductanceModel.area(2e-8, 2.5e-3)
    log = simulated_log(table, truth, mat, idt_s=15.0, noise_k=0.75, seed=0)
    n = len(log)
    print(f"1000-layer synthetic totem log, static 15 s dwell, sigma 0.75 K; {os.cpu_count()} CPUs; median of {args.repeat}")

    t_fit, fit = median_time(lambda: fit_log(log, table, mat, (100, 300)), args.repeat, warmup=0)
    model = fit.model("area")
    t_pred, pred = median_time(lambda: predict(table, model, mat, t_ref_k=923.15), args.repeat, warmup=0)
    t_csv, _ = median_time(pred.to_csv_text, args.repeat, warmup=0)
    print(f"fit_log (identify 999 pairs, 2 LM fits, 2 forward predictions) {t_fit * 1e3:8.1f} ms")
    print(f"predict (open loop + cooled trajectory to 650 C)               {t_pred * 1e3:8.1f} ms")
    print(f"fit + predict                                                  {(t_fit + t_pred) * 1e3:8.1f} ms")
    print(f"Prediction.to_csv_text                                         {t_csv * 1e3:8.1f} ms")
    print(
        f"  area fit: alpha {fit.area.params['alpha']:.4e} (true 2e-8), beta {fit.area.params['beta']:.5e} (true 2.5e-3), "
        f"MAPE {fit.area.mape_pct:.3f} % (in {fit.area.mape_in_pct:.3f}, out {fit.area.mape_out_pct:.3f}); "
        f"constant MAPE {fit.constant.mape_pct:.3f} %"
    )

    geo = log_geometry(log, table)
    off = off_time_s(log.idt_s, mat, geo.other_laser_s)
    i = np.arange(n - 1)
    args_id = (log.ilt_k[i], log.ilt_k[i + 1], geo.area_m2[i], log.power_w[i], geo.exposure_s[i], off[i])
    t_vec, ident = median_time(lambda: g_from_ilt_pair(*args_id, mat), args.repeat, warmup=0)
    t_brq, g_brq = median_time(lambda: brentq_per_layer(*args_id, mat), max(1, args.repeat // 3), warmup=0)
    both = np.isfinite(ident.g_w_per_k) & np.isfinite(g_brq)
    agree = np.max(np.abs(ident.g_w_per_k[both] / g_brq[both] - 1.0)) if both.any() else float("nan")
    print(
        f"identify G_k, vectorised {t_vec * 1e3:7.1f} ms vs brentq per layer {t_brq * 1e3:7.1f} ms: "
        f"x{t_brq / t_vec:.0f} faster; max rel. difference {agree:.1e} "
        f"({int(np.sum(np.isfinite(ident.g_w_per_k)))} vs {int(np.sum(np.isfinite(g_brq)))} solved)"
    )

    g = model.g_w_per_k(geo.area_m2)
    t_ivp, ivp = median_time(lambda: ivp_forward(log.ilt_k[99], geo.area_m2[99:], log.power_w[99:], geo.exposure_s[99:], off[99:], g[99:], mat), 1)
    closed = fit.area.ilt_pred_k[99:]
    print(
        f"forward prediction from layer 100: closed form inside fit_log vs solve_ivp {t_ivp * 1e3:.0f} ms; "
        f"max rel. difference {np.max(np.abs(closed / ivp - 1.0)):.1e}"
    )


if __name__ == "__main__":
    main()
