"""Inverse identification: the conductance G_k [W/K] of each layer that takes its measured ILT_k
to the measured ILT_{k+1} through the lumped model's layer map (:func:`g_from_ilt_pair`), the
first step of `planner fit` and of the online estimator's "g" mode."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.thermal.constants import ThermalConstants
from planner.thermal.model import layer_map

# Bracket of the conductance search in g_from_ilt_pair [W/K]. A 1 mm^2 element has
# C = 2.2e-3 J/K: G = 1e-10 is adiabatic for any layer time, 1e4 pins T to the plate.
G_SEARCH_MIN_W_PER_K = 1e-10
G_SEARCH_MAX_W_PER_K = 1e4


@dataclass(frozen=True)
class Identified:
    """Conductances identified from ILT pairs: g_w_per_k (NaN where none) and why not."""

    g_w_per_k: np.ndarray
    reason: np.ndarray  # object array of str, "" where solved
    ambiguous: np.ndarray  # bool: a second, larger G also reproduces the pair (see g_from_ilt_pair)

    @property
    def ok(self) -> np.ndarray:
        return np.isfinite(self.g_w_per_k)


def g_from_ilt_pair(
    ilt_k,
    ilt_next_k,
    a_m2,
    power_w,
    exposure_s,
    off_s,
    mat: ThermalConstants,
    g_min: float = G_SEARCH_MIN_W_PER_K,
    g_max: float = G_SEARCH_MAX_W_PER_K,
) -> Identified:
    """The G_k [W/K] for which :func:`layer_map` takes ILT_k to the measured ILT_{k+1}.

    All arguments broadcast to one shape (numpy). The root is bracketed on a logarithmic grid of
    G over [g_min, g_max] (so a non-monotone case is still found), then refined in log G (Illinois) to
    rounding. Where the measured ILT_{k+1} is outside what any G in the bracket gives, the result
    is NaN with the reason: above the G -> 0 value (more heat than the laser power can explain)
    or below the lowest value any G gives.

    Uniqueness: the map is monotone in G (docs/domain.md, "Fitting G"), which holds while the
    element stays above the plate temperature: dT_{k+1}/dG = -int exp(-L (t - s) / C) (T(s) - T_s) / C ds < 0. If
    ILT_k >= T_s and ILT_{k+1} > T_s the whole layer stayed above T_s (each phase is monotone and
    the off phase heads below T_s), so every G giving ILT_{k+1} > T_s lies on that falling
    branch: the root is unique, and it is the one returned. An element that relaxes fully within the layer ends slightly BELOW
    T_s (convection pulls it toward T_e); there T_{k+1}(G) first falls and then rises back toward
    T_s as G grows, so an ILT_{k+1} < T_s can have two roots. We return the smaller one (the
    branch on which more conductance means a cooler layer, as above T_s) and flag ``ambiguous``.
    Such pairs are the least informative of a log (the first layers of a thin neck).
    """
    arrs = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (ilt_k, ilt_next_k, a_m2, power_w, exposure_s, off_s)))
    shape = arrs[0].shape
    t0, t1, a, p, te, off = (x.ravel() for x in arrs)
    n = t0.size
    g = np.full(n, np.nan)
    ambiguous = np.zeros(n, dtype=bool)
    finite, reason = _input_reasons(t0, t1, a, p, te, off)
    idx = np.nonzero(finite)[0]
    if idx.size:
        pairs = _IltPairs(*(x[idx] for x in (t0, t1, a, p, te, off)), mat)
        br = _grid_brackets(pairs, g_min, g_max)
        _bracket_dips(br, pairs)
        sol = _refined_roots(br, pairs)
        g[idx] = np.where(br.has, np.exp(sol), np.nan)
        ambiguous[idx] = br.two
        for k, why in _no_root_reasons(br, pairs.t1, g_min, g_max):
            reason[idx[k]] = why
    return Identified(g.reshape(shape), reason.reshape(shape), ambiguous.reshape(shape))


def _input_reasons(t0, t1, a, p, te, off) -> tuple[np.ndarray, np.ndarray]:
    """(n,) bool: the pairs whose inputs are finite with a positive area, and (n,) why not ("" where they are)."""
    reason = np.full(t0.size, "", dtype=object)
    finite = np.isfinite(t0) & np.isfinite(t1) & np.isfinite(a) & np.isfinite(p) & np.isfinite(te) & np.isfinite(off) & (a > 0)
    reason[~finite] = "missing or invalid input (ILT, area, power or time)"
    # Said apart: a layer the camera could not read (a section too small for its region of
    # interest, a camera fault) has no ILT in the log, and that is the usual reason (issue 17 item 11).
    unread = ~np.isfinite(t0) | ~np.isfinite(t1)
    reason[unread] = ("no measured ILT, missing (the camera could not read this layer or the next; see the run's "
                      "journal warnings)")
    return finite, reason


@dataclass(frozen=True)
class _IltPairs:
    """The pairs with usable inputs, (m,) each: ILT_k [K], ILT_k+1 [K], area [m^2], power [W],
    exposure [s], off time [s]."""

    t0: np.ndarray
    t1: np.ndarray
    a: np.ndarray
    p: np.ndarray
    te: np.ndarray
    off: np.ndarray
    mat: ThermalConstants

    def resid(self, log_g, sel=slice(None)) -> np.ndarray:
        """ILT_k+1 [K] that :func:`layer_map` gives at G = exp(log_g) minus the measured one, for the pairs ``sel``."""
        return layer_map(self.t0[sel], self.a[sel], self.p[sel], self.te[sel], self.off[sel], np.exp(log_g), self.mat) - self.t1[sel]


@dataclass
class _Brackets:
    """Per pair (m,), the bracket [lo, hi] of its root in log G and the residual at lo: ``has``
    (a bracket was found), ``two`` (a second root lies above it). ``f`` (n_grid, m): the residual
    [K] on the log-G ``grid``. :func:`_bracket_dips` adds brackets in place."""

    grid: np.ndarray
    f: np.ndarray
    has: np.ndarray
    two: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    f_lo: np.ndarray


def _grid_brackets(pairs: _IltPairs, g_min: float, g_max: float) -> _Brackets:
    """The first sign change of each pair's residual on a logarithmic grid of G over [g_min, g_max]."""
    m = pairs.t0.size
    cols = np.arange(m)
    grid = np.linspace(math.log(g_min), math.log(g_max), 57)  # 4 points per decade
    f = np.stack([pairs.resid(np.full(m, lg)) for lg in grid])  # (n_grid, m)
    change = (np.signbit(f[:-1]) != np.signbit(f[1:])) | (f[:-1] == 0.0)
    has = change.any(axis=0)
    j = np.argmax(change, axis=0)  # the first bracket from the low-G side
    lo, hi, f_lo = grid[j], grid[j + 1], f[j, cols]
    later = np.arange(change.shape[0])[:, None] > j[None, :]
    two = has & (change & later).any(axis=0)
    return _Brackets(grid, f, has, two, lo, hi, f_lo)


def _bracket_dips(br: _Brackets, pairs: _IltPairs) -> None:
    """Below the plate temperature the map can be non-monotone in G: a narrow dip between two grid
    points holds two roots. Find the extremum next to the grid point nearest zero by golden
    section; if it crosses zero, bracket the lower root with it. (Only below T_s: above it the map
    falls strictly with G, see :func:`g_from_ilt_pair`.)"""
    grid, f = br.grid, br.f
    miss = np.nonzero(~br.has & (pairs.t1 < pairs.mat.plate_temperature_k))[0]
    if miss.size:
        s = np.sign(f[0, miss])  # all grid values share this sign
        jm = np.clip(np.argmin(s * f[:, miss], axis=0), 1, grid.size - 2)
        x_ext = _golden_min(lambda x: s * pairs.resid(x, miss), grid[jm - 1], grid[jm + 1])
        f_ext = pairs.resid(x_ext, miss)
        found = s * f_ext < 0
        hit = miss[found]
        br.has[hit] = True
        br.two[hit] = True
        br.lo[hit], br.hi[hit], br.f_lo[hit] = grid[jm[found] - 1], x_ext[found], f[jm[found] - 1, hit]


def _refined_roots(br: _Brackets, pairs: _IltPairs) -> np.ndarray:
    """(m,) log G of each bracketed root, refined (Illinois) to rounding; NaN where none is bracketed."""
    sol = np.full(pairs.t0.size, np.nan)
    run = np.nonzero(br.has)[0]
    if run.size:

        def resid_run(x, sel):
            return pairs.resid(x, run[sel])

        sol[run] = _illinois(resid_run, br.lo[run], br.hi[run], br.f_lo[run], pairs.resid(br.hi[run], run),
                             f_tol=1e-13 * np.abs(pairs.t1[run]))
    return sol


def _no_root_reasons(br: _Brackets, t1: np.ndarray, g_min: float, g_max: float):
    """(k, why) for each pair k without a bracket: its ILT_k+1 [K] is out of what any G gives."""
    f_top, f_bot = br.f.max(axis=0), br.f.min(axis=0)
    for k in np.nonzero(~br.has)[0]:
        if f_top[k] < 0:
            yield k, (
                f"ILT_next {t1[k]:.2f} K is above the {t1[k] + f_top[k]:.2f} K the model reaches even "
                f"without conduction (G -> 0): more heat than the laser power explains"
            )
        else:
            yield k, (
                f"ILT_next {t1[k]:.2f} K is below the {t1[k] + f_bot[k]:.2f} K the model reaches at any "
                f"conductance in [{g_min:g}, {g_max:g}] W/K"
            )


def _illinois(resid, lo, hi, f_lo, f_hi, f_tol, max_iter: int = 100):
    """Vectorised Illinois (regula falsi with halving) on brackets [lo, hi] of resid(x, sel) = 0.

    ``resid(x, sel)`` evaluates the elements ``sel`` (an index array) at x. Stops per element
    when |resid| <= f_tol or the bracket is below 1e-14 (x is log G: 1e-14 relative in G), and
    evaluates only the elements still running; returns the best point seen. Superlinear:
    ~10 evaluations where bisection to rounding takes 64.
    """
    lo, hi, f_lo, f_hi = lo.copy(), hi.copy(), f_lo.copy(), f_hi.copy()
    best = 0.5 * (lo + hi)
    f_best = np.full(lo.shape, np.inf)
    side = np.zeros(lo.shape, dtype=np.int8)
    act = np.arange(lo.size)
    for _ in range(max_iter):
        if act.size == 0:
            break
        a, b, fa, fb = lo[act], hi[act], f_lo[act], f_hi[act]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = (a * fb - b * fa) / (fb - fa)
        x = np.where(np.isfinite(x) & (x > a) & (x < b), x, 0.5 * (a + b))
        fx = resid(x, act)
        better = np.abs(fx) < f_best[act]
        best[act[better]], f_best[act[better]] = x[better], np.abs(fx[better])
        left = np.signbit(fx) == np.signbit(fb)  # the root is in [a, x]
        sd = side[act]
        # Illinois: when the same end moves twice running, halve the other end's value.
        hi[act] = np.where(left, x, b)
        f_hi[act] = np.where(left, fx, np.where(sd == -1, 0.5 * fb, fb))
        lo[act] = np.where(left, a, x)
        f_lo[act] = np.where(left, np.where(sd == 1, 0.5 * fa, fa), fx)
        side[act] = np.where(left, 1, -1)
        done = (np.abs(fx) <= f_tol[act]) | (hi[act] - lo[act] <= 1e-14)
        act = act[~done]
    return best


def _golden_min(fun, lo, hi, iterations: int = 60):
    """Vectorised golden-section search for a minimum of fun on [lo, hi] (arrays)."""
    r = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = lo.copy(), hi.copy()
    c, d = b - r * (b - a), a + r * (b - a)
    fc, fd = fun(c), fun(d)
    for _ in range(iterations):
        left = fc < fd
        b = np.where(left, d, b)
        a = np.where(left, a, c)
        c_new = b - r * (b - a)
        d_new = a + r * (b - a)
        # Reuse the surviving interior point, evaluate the other.
        c, d = np.where(left, c_new, d), np.where(left, c, d_new)
        f_eval = fun(np.where(left, c, d))
        fc, fd = np.where(left, f_eval, fd), np.where(left, fc, f_eval)
    return 0.5 * (a + b)
