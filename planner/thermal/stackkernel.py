"""The layer-stack model's per-layer physics, compiled (numba): the one implementation that
:mod:`planner.thermal.stack` evaluates, layer by layer in a build and vectorised over layers.

A layer's exact simulation is sequential (its radiation is at the top's temperature when the
layer starts, its powder loss at the ages the schedule so far gives, a cooling-mode dwell is a
root of the state it reaches), so in numpy it cost ~40 array calls of a few microseconds per
layer on 5 x 5 matrices; compiled, one layer is a few microseconds (docs/benchmarks.md).

Shapes: nn nodes; a part's per-layer arrays have a leading layer axis, a plate's a leading part
axis before it. Units as in :mod:`planner.thermal.stack` (SI, kelvin).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


STEFAN_BOLTZMANN_W_PER_M2_K4 = 5.670374419e-8

# The contact time given to a layer as it is fused [s]: it bounds the 1/sqrt(age) loss of the
# newest layer (whose side face is a fraction of a percent of the top node's).
POWDER_CONTACT_S = 1.0

# Dwells are searched on this grid [s] (then refined); beyond its end a layer counts as
# unreachable within any dwell a machine allows.
DWELL_GRID_S = np.concatenate([[0.0], np.geomspace(1e-3, 1e5, 97)])

_opts = dict(cache=True, nogil=True)


@njit(**_opts)
def radiation(emissivity, t_k, ambient_k):
    """Radiation from a face at t_k [K] to surroundings at ambient_k [K] as a conductance per
    area [W/(m^2 K)]: eps sigma (T^2 + T_e^2)(T + T_e), exact at t_k (the secant of T^4)."""
    return emissivity * STEFAN_BOLTZMANN_W_PER_M2_K4 * (t_k * t_k + ambient_k * ambient_k) * (t_k + ambient_k)


@njit(**_opts)
def powder_contact(age_s, effusivity):
    """The powder's loss per side area [W/(m^2 K)] next to a layer fused age_s [s] ago: a face
    held against a semi-infinite medium of effusivity e loses e / sqrt(pi t) per kelvin after a
    time t in contact (t = age + POWDER_CONTACT_S)."""
    return effusivity / np.sqrt(math.pi * (age_s + POWDER_CONTACT_S))


@njit(**_opts)
def side_row(side_m2, node_start, fused_at_s, i, effusivity, out):
    """Each node's loss to the powder [W/K] at layer i into out (nn,): node k holds the layers
    i - depth, depth in [node_start[k], node_start[k + 1]) (the last node: every depth below)."""
    nn = len(node_start)
    out[:] = 0.0
    t_i = fused_at_s[i]
    for k in range(nn):
        lo = node_start[k]
        if lo > i:
            break
        hi = i + 1 if k == nn - 1 else min(node_start[k + 1], i + 1)
        acc = 0.0
        for depth in range(lo, hi):
            j = i - depth
            acc += side_m2[j] * powder_contact(max(t_i - fused_at_s[j], 0.0), effusivity)
        out[k] = acc


@njit(**_opts)
def side_rows(side_m2, node_start, fused_at_s, rows, effusivity):
    """:func:`side_row` at each of the layers ``rows`` for each of P parts on one clock: side_m2
    (P, n) [m^2]; returns (P, len(rows), nn) [W/K]."""
    n_p = side_m2.shape[0]
    out = np.empty((n_p, len(rows), len(node_start)))
    for j in range(n_p):
        for r in range(len(rows)):
            side_row(side_m2[j], node_start, fused_at_s, rows[r], effusivity, out[j, r])
    return out


@njit(**_opts)
def add_losses(K, q, g_side, g_rad, plate_k, ambient_k):
    """K (nn, nn) and q (nn,) of one layer with the powder's loss g_side (nn,) [W/K] toward the
    plate's temperature and the top's radiation g_rad [W/K] toward the chamber's, in place: the
    one place both losses enter the system."""
    for k in range(len(q)):
        K[k, k] += g_side[k]
        q[k] += g_side[k] * plate_k
    K[0, 0] += g_rad
    q[0] += g_rad * ambient_k


@njit(**_opts)
def add_losses_batch(K, q, g_side, g_rad, plate_k, ambient_k):
    """:func:`add_losses` on every layer of stacked (n, nn, nn), (n, nn), (n, nn), (n,) arrays."""
    for i in range(q.shape[0]):
        add_losses(K[i], q[i], g_side[i], g_rad[i], plate_k, ambient_k)


@njit(**_opts)
def modes(K, q, capacity, absorbed, V, W, rates, x_inf, gain):
    """The eigen-decomposition of C^-1 K for one layer, into V, W (nn, nn), rates, x_inf, gain
    (nn,): C^-1 K = V diag(rates) W, x_inf = K^-1 q, gain = K^-1 absorbed (through the
    symmetric C^-1/2 K C^-1/2 = Q diag(rates) Q^T: V = C^-1/2 Q, W = Q^T C^1/2, and K^-1 =
    V diag(1 / rates) Q^T C^-1/2, no second factorisation)."""
    nn = len(q)
    root = np.sqrt(capacity)
    sym = np.empty((nn, nn))
    for a in range(nn):
        for b in range(nn):
            sym[a, b] = K[a, b] / (root[a] * root[b])
    lam, Q = np.linalg.eigh(sym)
    for a in range(nn):
        rates[a] = lam[a]
        for b in range(nn):
            V[a, b] = Q[a, b] / root[a]
            W[a, b] = Q[b, a] * root[b]
    for m in range(nn):
        cq, ca = 0.0, 0.0
        for b in range(nn):
            cq += Q[b, m] * q[b] / root[b]
            ca += Q[b, m] * absorbed[b] / root[b]
        cq /= lam[m]
        ca /= lam[m]
        if m == 0:
            for a in range(nn):
                x_inf[a] = V[a, m] * cq
                gain[a] = V[a, m] * ca
        else:
            for a in range(nn):
                x_inf[a] += V[a, m] * cq
                gain[a] += V[a, m] * ca


@njit(**_opts)
def modes_batch(K, q, capacity, absorbed):
    """:func:`modes` of every layer of stacked (n, nn, nn), (n, nn), (n, nn) arrays; absorbed
    (nn,). Returns (V, W, rates, x_inf, gain)."""
    n, nn = q.shape
    V, W = np.empty((n, nn, nn)), np.empty((n, nn, nn))
    rates, x_inf, gain = np.empty((n, nn)), np.empty((n, nn)), np.empty((n, nn))
    for i in range(n):
        modes(K[i], q[i], capacity[i], absorbed, V[i], W[i], rates[i], x_inf[i], gain[i])
    return V, W, rates, x_inf, gain


@njit(**_opts)
def phase(V, W, rates, x_inf, shift, x, t):
    """x (nn,) in place after t [s] of one phase toward x_end = x_inf + shift (shift: the
    laser's asymptote shift P gain, zeros with the laser off): x <- x_end + V exp(-rates t) W
    (x - x_end)."""
    nn = len(x)
    c = np.empty(nn)
    for m in range(nn):
        acc = 0.0
        for b in range(nn):
            acc += W[m, b] * (x[b] - x_inf[b] - shift[b])
        c[m] = math.exp(-rates[m] * t) * acc
    for a in range(nn):
        acc = 0.0
        for m in range(nn):
            acc += V[a, m] * c[m]
        x[a] = x_inf[a] + shift[a] + acc


@njit(**_opts)
def dwell_to_reach(v0, coef, rates, y_inf, y_target):
    """The first dwell t >= 0 [s] at which y(t) = y_inf + sum_m v0_m coef_m exp(-rates_m t)
    falls to y_target [K]; 0 if y(0) <= y_target, inf if it never does (one layer)."""
    nn = len(rates)
    a = v0 * coef
    grid = DWELL_GRID_S
    prev_t, prev_f = 0.0, 0.0
    for g in range(len(grid)):
        t = grid[g]
        y = y_inf
        for m in range(nn):
            y += a[m] * math.exp(-rates[m] * t)
        f = y - y_target
        if f <= 0.0:
            if g == 0:
                return 0.0
            lo, hi, f_lo, f_hi = prev_t, t, prev_f, f
            for _ in range(60):  # regula falsi with bisection safeguard, on a bracket of one grid step
                s = lo - f_lo * (hi - lo) / (f_hi - f_lo) if f_hi != f_lo else 0.5 * (lo + hi)
                if not lo < s < hi:
                    s = 0.5 * (lo + hi)
                fs = y_inf - y_target
                for m in range(nn):
                    fs += a[m] * math.exp(-rates[m] * s)
                if abs(fs) < 1e-9 or hi - lo < 1e-9:
                    return s
                if fs > 0:
                    lo, f_lo = s, fs
                else:
                    hi, f_hi = s, fs
            return 0.5 * (lo + hi)
        prev_t, prev_f = t, f
    return math.inf


@njit(**_opts)
def expose(i, x, fused_at_s, clock_s, power_w, exposure_s, other_s, active, pause_s, recoat_s, k0, q0, capacity,
           remap, remap_offset, top_m2, side_m2, node_start, effusivity, emissivity, plate_k, ambient_k, absorbed,
           V, W, rates, x_inf, ilt, pre, with_gain, gain_k_per_w):
    """Plate layer i up to its dwell for every part (x (P, nn) [K] in place): the ILT read, the
    pause, the new layer, exposure, the rest of the scan and the recoat, the radiation at the
    top's temperature at the layer's start and the powder at the layers' ages. Per part the
    stacked system arrays (P, n_layers, ...) and parameters (P,); V, W, rates, x_inf (P, ...)
    receive the layer's laser-off modes (the dwell's); ilt, pre (P,) the readings (NaN without
    a layer); with ``with_gain``, gain_k_per_w (P, nn) the state's answer to the layer's power
    (the layer's maps do not depend on it, so the state is affine in it). Returns the layer's
    time before the dwell [s]."""
    n_p, nn = x.shape
    fused_at_s[i] = clock_s
    g_side = np.empty(nn)
    gain = np.empty(nn)
    shift = np.zeros(nn)
    K = np.empty((nn, nn))
    q = np.empty(nn)
    y = np.empty(nn)
    laser = 0.0
    for j in range(n_p):
        if not active[j]:
            ilt[j] = np.nan
            pre[j] = np.nan
            continue
        laser = max(laser, exposure_s[j] + other_s[j])
        xj = x[j]
        ilt[j] = xj[0]
        side_row(side_m2[j], node_start[j], fused_at_s, i, effusivity[j], g_side)
        g_rad = radiation(emissivity[j], xj[0], ambient_k[j]) * top_m2[j, i]
        K[:, :] = k0[j, i]
        q[:] = q0[j, i]
        add_losses(K, q, g_side, g_rad, plate_k[j], ambient_k[j])
        modes(K, q, capacity[j, i], absorbed[j], V[j], W[j], rates[j], x_inf[j], gain)
        shift[:] = 0.0
        if pause_s > 0.0:
            phase(V[j], W[j], rates[j], x_inf[j], shift, xj, pause_s)
        for a in range(nn):
            acc = remap_offset[j, i, a]
            for b in range(nn):
                acc += remap[j, i, a, b] * xj[b]
            y[a] = acc
        xj[:] = y
        phase(V[j], W[j], rates[j], x_inf[j], power_w[j] * gain, xj, exposure_s[j])
        phase(V[j], W[j], rates[j], x_inf[j], shift, xj, other_s[j] + recoat_s)
        pre[j] = xj[0]
        if with_gain:  # the same two phases from 0 toward gain, then toward 0: (P_off (I - P_exp)) gain
            dj = gain_k_per_w[j]
            dj[:] = 0.0
            phase(V[j], W[j], rates[j], shift, gain, dj, exposure_s[j])
            phase(V[j], W[j], rates[j], shift, shift, dj, other_s[j] + recoat_s)
    return pause_s + laser + recoat_s


@njit(**_opts)
def needs(x, active, V, W, rates, x_inf, t_ref_k, out):
    """Each exposed part's dwell [s] to fall to its T_ref from x (P, nn) after :func:`expose`:
    0 if it is there, inf if it never gets there, NaN without a layer (out (P,))."""
    n_p, nn = x.shape
    coef = np.empty(nn)
    for j in range(n_p):
        if not active[j]:
            out[j] = np.nan
            continue
        for m in range(nn):
            acc = 0.0
            for b in range(nn):
                acc += W[j, m, b] * (x[j, b] - x_inf[j, b])
            coef[m] = acc
        out[j] = dwell_to_reach(V[j, 0], coef, rates[j], x_inf[j, 0], t_ref_k[j])


@njit(**_opts)
def dwell(x, active, V, W, rates, x_inf, idt_s):
    """The dwell idt_s [s] with the laser off, x (P, nn) in place."""
    if idt_s > 0.0:
        shift = np.zeros(x.shape[1])
        for j in range(x.shape[0]):
            if active[j]:
                phase(V[j], W[j], rates[j], x_inf[j], shift, x[j], idt_s)


@njit(**_opts)
def simulate(x, power_w, exposure_s, other_s, active, pauses_s, recoat_s, k0, q0, capacity, remap, remap_offset,
             top_m2, side_m2, node_start, effusivity, emissivity, plate_k, ambient_k, absorbed, idt_s, given,
             t_ref_k, with_need, max_idt_s, history, ilt, pre, need, dwell_s, fused_at_s, sweep, power_min_w,
             power_max_w, sweep_from):
    """Every plate layer: :func:`expose`, each part's need to reach T_ref (``with_need``), then
    the given dwell idt_s[i] (``given``) or the cooling mode's: the longest of the needs, at most
    max_idt_s (0 without needs). Arrays (n_layers, P) for the schedule and the readings, history
    (P, n_layers + 1, nn). With ``sweep`` the powers are not given but chosen layer by layer
    (written into power_w): each part's power brings its temperature after the recoat to its
    T_ref, within [power_min_w, power_max_w], from layer ``sweep_from`` on (before it: power_min_w),
    and the plate dwells as in the cooling mode (the switched rule run on the model, without the
    machine's pauses of power changes)."""
    n_l = active.shape[0]
    n_p, nn = x.shape
    V, W = np.empty((n_p, nn, nn)), np.empty((n_p, nn, nn))
    rates, x_inf = np.empty((n_p, nn)), np.empty((n_p, nn))
    gain = np.zeros((n_p, nn))
    clock = 0.0
    for i in range(n_l):
        history[:, i] = x
        if sweep:
            power_w[i, :] = power_min_w
        laser = expose(i, x, fused_at_s, clock, power_w[i], exposure_s[i], other_s[i], active[i], pauses_s[i],
                       recoat_s, k0, q0, capacity, remap, remap_offset, top_m2, side_m2, node_start, effusivity,
                       emissivity, plate_k, ambient_k, absorbed, V, W, rates, x_inf, ilt[i], pre[i], sweep, gain)
        if sweep and i >= sweep_from:
            for j in range(n_p):
                if active[i, j] and gain[j, 0] > 0.0:
                    extra = min(max((t_ref_k[j] - x[j, 0]) / gain[j, 0], 0.0), power_max_w - power_min_w)
                    power_w[i, j] = power_min_w + extra
                    for a in range(nn):
                        x[j, a] += extra * gain[j, a]
                    pre[i, j] = x[j, 0]
        if with_need:
            needs(x, active[i], V, W, rates, x_inf, t_ref_k, need[i])
        if given:
            d = idt_s[i]
        else:
            d = 0.0
            for j in range(n_p):
                v = need[i, j]
                if not np.isnan(v) and v > d:
                    d = v
            d = min(d, max_idt_s)
        dwell_s[i] = d
        dwell(x, active[i], V, W, rates, x_inf, d)
        clock += laser + d
    history[:, n_l] = x
