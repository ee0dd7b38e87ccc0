"""The receding-horizon window on the layer-stack model: next layers' powers as a bounded QP.

In Algorithm 1's heating mode the dwell is not a decision (the part is not waiting), so over a
window of H layers with the dwells held (none now, the plan's later) the stack model
(:mod:`planner.thermal.stack`) is affine in the powers: each layer is ``x' = A x + c + P g``
(:func:`planner.thermal.stack.layer_maps`) and the ILT is the top node. Stacking the layers gives
every ILT of the window as ``M P + m`` from the part's present state, and the plan's objective
(:mod:`planner.ocp.stackproblem`, the same weights and units) becomes a least-squares problem
with box bounds on P, solved by ``scipy.optimize.lsq_linear``: exact, no iterations to tune, no
warm start to go stale.

What the window holds fixed, and why:

* the radiation's secant and the powder's ages are taken along the plan's own trajectory (the
  part is held near T_ref, where the plan puts it);
* the machine pauses before a layer whose power changes, which no continuous power can say:
  the window is solved twice, once with this layer's power changed (and the pause before it)
  and once with it held (no pause), and the better of the two is taken; later layers are
  taken without a pause (they are solved again, each in its turn);
* parts do not interact once the dwells are fixed, so a plate is one QP per part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.ocp.problem import DPOWER_UNIT_W, ENERGY_UNIT_J, TRACK_UNIT, Weights
from planner.thermal import stack as st

# The power steps' weight is never quite zero: it keeps the least squares well posed (each
# layer's power appears in a step row) when the user's weight is 0.
_MIN_DPOWER_WEIGHT = 1e-9


@dataclass(frozen=True)
class WindowMaps:
    """One part's whole-layer maps ``x_next = a x + c + P g`` for every layer, (n, nn, nn) and
    (n, nn): ``now`` as a heating layer whose power changes (no dwell, the machine's pause
    before the exposure), ``hold`` as one that keeps the last power (no dwell, no pause),
    ``ahead`` as the window expects the later layers (the plan's dwell, no pause).

    The ahead maps' products, once for every window: rows (n, H + 1, nn), the top node's row of
    A_k A_k-1 ... A_k-d+1 (d = 0: the identity's); gain_k_per_w (n, H + 1): that row times
    g_(k-d); offset_cum_k (n, H + 1): the sum over d' < d of the row (d') times c_(k-d'). The
    ILT after layer k then answers to the power of layer k - d by gain_k_per_w[k, d]."""

    a_now: np.ndarray
    c_now: np.ndarray
    g_now: np.ndarray
    a_hold: np.ndarray
    c_hold: np.ndarray
    g_hold: np.ndarray
    a_ahead: np.ndarray
    c_ahead: np.ndarray
    g_ahead: np.ndarray
    rows: np.ndarray
    gain_k_per_w: np.ndarray
    offset_cum_k: np.ndarray

    def __len__(self) -> int:
        return len(self.c_now)

    @property
    def horizon(self) -> int:
        return self.rows.shape[1] - 1


def window_maps(system: st.StackSystem, ref: st.PlateTrajectory, part_index: int, exposure_s, off_s, idt_s,
                pause_s: float, horizon: int) -> WindowMaps:
    """The maps of one part's layers along a reference trajectory ``ref`` (the plan's exact
    simulation: radiation at its top temperatures, powder at its ages), for windows of up to
    ``horizon`` layers. exposure_s, off_s (other laser time + recoat), idt_s: (n,) [s] of the
    part's layers; pause_s [s]: the machine's pause when the power changes."""
    n = len(system)
    maps = st.stack_maps(system, ref.states_k[part_index][:n, 0], ref.fused_at_s[:n])
    te, off, idt = (np.asarray(v, float)[:n] for v in (exposure_s, off_s, idt_s))
    now = st.layer_maps(maps, te, off, 0.0, pause_s)
    hold = st.layer_maps(maps, te, off, 0.0, 0.0)
    ahead = st.layer_maps(maps, te, off, idt, 0.0)
    a, c, g = ahead.full, ahead.full_offset_k, ahead.full_gain_k_per_w
    nn = a.shape[1]
    band = max(int(horizon), 1)
    rows = np.zeros((n, band + 1, nn))
    rows[:, 0, 0] = 1.0
    gain = np.zeros((n, band + 1))
    cum = np.zeros((n, band + 1))
    k = np.arange(n)
    for d in range(band + 1):
        j = k - d  # the layer whose map the row (d) meets next
        ok = j >= 0
        gain[ok, d] = np.einsum("ki,ki->k", rows[ok, d], g[j[ok]])
        if d < band:
            cum[ok, d + 1] = cum[ok, d] + np.einsum("ki,ki->k", rows[ok, d], c[j[ok]])
            rows[ok, d + 1] = np.einsum("ki,kij->kj", rows[ok, d], a[j[ok]])
    return WindowMaps(now.full, now.full_offset_k, now.full_gain_k_per_w, hold.full, hold.full_offset_k,
                      hold.full_gain_k_per_w, a, c, g, rows, gain, cum)


@dataclass(frozen=True)
class WindowSolution:
    """power_w (h,) [W] for the window's layers; ilt_k (h,) [K]: the ILT each power leads to
    (the next layer's, with the bias); status; solve_s [s]; iterations of the active set."""

    power_w: np.ndarray
    ilt_k: np.ndarray
    status: str
    success: bool
    solve_s: float
    iterations: int = 0
    objective: float = float("nan")  # the plan's objective at power_w (its weights and units)


def window_response(maps: WindowMaps, first: int, h: int, x0, hold: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The ILTs after each of the h layers from layer index ``first`` as ``M P + m``: M (h, h)
    [K/W] (lower triangular), m (h,) [K], from the state x0 (nn,) [K] at the start of layer
    ``first`` (h <= the maps' horizon + 1). The first layer is a heating layer (the now map, or
    with ``hold`` the one that keeps the last power: no pause); the ILT after layer first + k
    answers to layer first + j's power through the ahead maps' products (:class:`WindowMaps`)."""
    if h > maps.horizon + 1:
        raise ValueError(f"window of {h} layers: the maps were built for at most {maps.horizon + 1}")
    k = np.arange(h)
    kk = first + k  # the layer each ILT comes after
    big_m = _skewed(maps.gain_k_per_w, first, h)
    # The first layer's power and free response go through its own (now) map, then the ahead
    # maps of the layers after it: the row d = k of the ILT after layer first + k.
    a, c, g = (maps.a_hold, maps.c_hold, maps.g_hold) if hold else (maps.a_now, maps.c_now, maps.g_now)
    x1 = a[first] @ np.asarray(x0, float) + c[first]
    to_first = maps.rows[kk, k]  # (h, nn)
    big_m[:, 0] = to_first @ g[first]
    m = to_first @ x1 + maps.offset_cum_k[kk, k]
    return big_m, m


def _skewed(gain: np.ndarray, first: int, h: int) -> np.ndarray:
    """M[k, j] = gain[first + k, k - j] for k >= j, else 0, (h, h): the window's response matrix.
    Along a column the entries are one row and one column further in ``gain`` (a fixed stride in
    memory), along a row one column back, so M is a strided view of ``gain`` masked to its lower
    triangle (the upper triangle of the view reads neighbouring rows' entries, never used)."""
    g = np.ascontiguousarray(gain)
    band = g.shape[1]
    item = g.itemsize
    view = np.lib.stride_tricks.as_strided(g[first:], shape=(h, h), strides=((band + 1) * item, -item),
                                           writeable=False)
    # the view's (0, j) entries start j elements before g[first, 0]: take it from a base that has them
    if first * band < h:
        pad = np.zeros((h // band + 2) * band + g.size)
        pad[-g.size:] = g.ravel()
        return _skewed(pad.reshape(-1, band), first + h // band + 2, h)
    return np.tril(view)


def solve_window(maps: WindowMaps, first: int, h: int, x0, t_ref_k: float, bias_k: float, last_power_w: float,
                 exposure_s, power_min_w: float, power_max_w: float, weights: Weights,
                 tracked=None, warm_power_w=None, hold: bool = False, band_rel: float | None = None) -> WindowSolution:
    """The powers [W] of the h layers from index ``first`` (h <= the part's layers left) that
    minimise the plan's objective on their ILTs (the model's plus ``bias_k`` [K]) within
    [power_min_w, power_max_w], from the state x0 (nn,) [K]. exposure_s (h,) [s]: the layers' own
    exposure (the energy term); last_power_w [W]: the power before the window (the first step's
    reference); tracked (h,) bool: which resulting ILTs count (default all); warm_power_w (h,):
    a start for the active set (e.g. the last layer's window, shifted); hold: the first layer
    keeps last_power_w (and the machine does not pause), the later ones are free. band_rel:
    with it, an ILT that stays below T_ref (1 - band_rel) even with every power of the window at
    power_max_w, after a layer that can reach the band, is not tracked: no power can bring it
    into the band, and tracking it would only overheat the layers before it (a part's top whose
    sections shrink faster than P_high replaces their heat)."""
    import time

    t0 = time.perf_counter()
    big_m, m = window_response(maps, first, h, x0, hold)
    problem = _WindowQP(t_ref_k, last_power_w, exposure_s, power_min_w, power_max_w, weights, tracked, band_rel)
    return problem.solve(big_m, m + bias_k, hold, warm_power_w, t0)


def solve_window_pair(maps: WindowMaps, first: int, h: int, x0, t_ref_k: float, bias_k: float, last_power_w: float,
                      exposure_s, power_min_w: float, power_max_w: float, weights: Weights, tracked=None,
                      warm_power_w=None, band_rel: float | None = None) -> tuple[WindowSolution, WindowSolution]:
    """:func:`solve_window` with the first layer's power changed and held, (change, hold), the
    two built together: they differ only in the first column of M and in m, so the gather and
    the Hessian's block of the later powers are made once. The hold solve starts from the
    change's solution."""
    import time

    t0 = time.perf_counter()
    big_m, m = window_response(maps, first, h, x0)
    k = np.arange(h)
    to_first = maps.rows[first + k, k]
    x = np.asarray(x0, float)
    x1_change = maps.a_now[first] @ x + maps.c_now[first]
    x1_hold = maps.a_hold[first] @ x + maps.c_hold[first]
    problem = _WindowQP(t_ref_k, last_power_w, exposure_s, power_min_w, power_max_w, weights, tracked, band_rel)
    change = problem.solve(big_m, m + bias_k, False, warm_power_w, t0)
    t1 = time.perf_counter()
    big_h = big_m.copy()
    big_h[:, 0] = to_first @ maps.g_hold[first]
    m_h = m + to_first @ (x1_hold - x1_change) + bias_k
    hold = problem.solve(big_h, m_h, True, change.power_w, t1)
    return change, hold


class _WindowQP:
    """The plan's objective on a window's ILTs ``M P + m`` as a box QP (see :func:`solve_window`);
    the Hessian's block of the later powers is kept between solves with the same tracked ILTs."""

    def __init__(self, t_ref_k, last_power_w, exposure_s, power_min_w, power_max_w, weights: Weights, tracked, band_rel):
        self.t_ref, self.last = float(t_ref_k), float(last_power_w)
        self.exposure = np.asarray(exposure_s, float)
        self.lo, self.hi = float(power_min_w), float(power_max_w)
        self.w = weights
        self.tracked = None if tracked is None else np.asarray(tracked, bool)
        self.band_rel = band_rel
        self._rest = None  # (tracked, W[:, 1:], W[:, 1:]' W[:, 1:])

    def solve(self, big_m, m, hold: bool, warm_power_w, t0: float) -> WindowSolution:
        import time

        h = len(m)
        t_ref, last, w = self.t_ref, self.last, self.w
        tracked = np.ones(h, bool) if self.tracked is None else self.tracked
        if self.band_rel is not None:
            hottest = big_m @ np.full(h, self.hi) + m
            if hold:
                hottest += big_m[:, 0] * (last - self.hi)
            reachable = hottest >= t_ref * (1.0 - self.band_rel)
            # Only after the first reachable layer: before it (the rise to T_ref) every layer asks
            # for all the heat there is, which is what reaches the band soonest.
            past = np.cumsum(reachable) > 0
            tracked = tracked & (reachable | ~past)
        s_track = np.where(tracked, np.sqrt(w.track) / (t_ref * TRACK_UNIT), 0.0)
        s_step = np.sqrt(max(w.dpower, _MIN_DPOWER_WEIGHT)) / DPOWER_UNIT_W
        # 0.5 P'HP + g'P, the objective's sum of squares expanded: tracking (M P + m - T_ref), the
        # power steps (P_k - P_k-1, the first from last_power_w) and the energy, linear in P.
        if self._rest is None or not np.array_equal(self._rest[0], tracked):
            w_rest = s_track[:, None] * big_m[:, 1:]
            self._rest = (tracked, w_rest, w_rest.T @ w_rest)
        _, w_rest, h_rest = self._rest
        w0 = s_track * big_m[:, 0]
        hess = np.empty((h, h))
        hess[1:, 1:] = h_rest
        hess[0, 1:] = hess[1:, 0] = w0 @ w_rest
        hess[0, 0] = w0 @ w0
        idx = np.arange(h)
        hess[idx, idx] += 2 * s_step**2
        hess[idx[1:], idx[:-1]] -= s_step**2
        hess[idx[:-1], idx[1:]] -= s_step**2
        hess[h - 1, h - 1] -= s_step**2  # the last power has one step, into it
        r = s_track * (m - t_ref)
        grad = np.empty(h)
        grad[0] = w0 @ r
        grad[1:] = w_rest.T @ r
        grad[0] -= s_step**2 * last
        energy = w.energy * self.exposure[:h] / ENERGY_UNIT_J
        grad += 0.5 * energy
        lo, hi = np.full(h, self.lo), np.full(h, self.hi)
        if hold:
            lo[0] = hi[0] = last
        p, iters, ok = box_qp(2 * hess, 2 * grad, lo, hi, x0=np.full(h, last) if warm_power_w is None else warm_power_w)
        ilt = big_m @ p + m
        steps = np.diff(np.concatenate([[last], p]))
        objective = float(np.sum((s_track * (ilt - t_ref)) ** 2) + s_step**2 * np.sum(steps**2) + energy @ p)
        status = "Solve_Succeeded" if ok else "box_qp: iteration limit"
        return WindowSolution(p, ilt, status, ok, time.perf_counter() - t0, iters, objective)


def box_qp(hess, grad0, lo, hi, x0=None, max_iter: int = 100, tol: float = 1e-9) -> tuple[np.ndarray, int, bool]:
    """min 0.5 x'Hx + g'x subject to lo <= x <= hi, H (n, n) symmetric positive definite, by
    Bertsekas' projected Newton method: the variables at a bound whose gradient pushes them
    out are held, a Newton step is taken in the others, and the step is projected on the box
    with an Armijo backtracking. The held set can change by many variables per iteration, so a
    window whose powers sit on P_low or P_high over long stretches settles in a few. Returns (x,
    iterations, converged: the projected gradient below ``tol`` relative to the gradient's
    scale, or a full step that moves no variable by more than ``tol`` [units of x])."""
    from scipy.linalg.lapack import dpotrf, dpotrs

    lo = np.broadcast_to(np.asarray(lo, float), grad0.shape)
    hi = np.broadcast_to(np.asarray(hi, float), grad0.shape)
    x = np.clip(lo if x0 is None else np.asarray(x0, float), lo, hi)
    room = hi - lo
    width = float(np.min(room[room > 0])) if np.any(room > 0) else 1.0

    def objective(v):
        return 0.5 * v @ (hess @ v) + grad0 @ v

    f = objective(x)
    factor = None  # (the free variables, the Cholesky factor of their Hessian block)
    g_scale = max(1.0, float(np.max(np.abs(grad0), initial=0.0)), float(np.max(np.abs(hess), initial=0.0)) * max(
        float(np.max(np.abs(hi), initial=0.0)), 1.0))
    for it in range(1, max_iter + 1):
        g = hess @ x + grad0
        pg = x - np.clip(x - g, lo, hi)
        if np.max(np.abs(pg), initial=0.0) <= tol * g_scale:
            return x, it, True
        eps = min(1e-3 * width, float(np.linalg.norm(pg)))
        held = ((x <= lo + eps) & (g > 0)) | ((x >= hi - eps) & (g < 0))
        free = np.nonzero(~held)[0]
        step = np.where(held, -g, 0.0)
        if free.size:
            # A QP's Newton step on an unchanged free set reuses its factorisation.
            if factor is None or not np.array_equal(factor[0], free):
                block = hess if free.size == len(x) else hess[free][:, free]
                chol, info = dpotrf(block, lower=1, clean=0)
                if info != 0:
                    raise np.linalg.LinAlgError("box_qp: the Hessian's free block is not positive definite")
                factor = (free, chol)
            step[free] = -dpotrs(factor[1], g[free], lower=1)[0]
        alpha = 1.0
        for _ in range(40):
            xn = np.clip(x + alpha * step, lo, hi)
            fn = objective(xn)
            if fn <= f + 1e-4 * (g @ (xn - x)):
                break
            alpha *= 0.5
        moved = float(np.max(np.abs(xn - x), initial=0.0))
        x, f = xn, fn
        if alpha == 1.0 and moved <= tol:
            return x, it, True
    return x, max_iter, False
