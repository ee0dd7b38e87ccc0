"""The one model of the physics: the lumped top element (docs/domain.md, "The planning model"),
one element per layer losing heat by conduction G_k into the part below and by convection from
its top, solved exactly per phase; every kernel takes numpy arrays or CasADi symbols
(:mod:`planner.thermal.backend`), so the fit, the prediction, the NLP and the controllers
evaluate the same formula. Its constants are :mod:`planner.thermal.constants`, its G(A)
:mod:`planner.thermal.conductance`, and G_k from measured ILT pairs :mod:`planner.thermal.inverse`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.thermal.backend import NUMPY, namespace
from planner.thermal.constants import ThermalConstants

# Below |x| = 1e-5 phi uses its Taylor series; truncation error x^4/120 < 1e-22.
_PHI_SERIES_BELOW = 1e-5


def _phi(x, ns):
    """phi(x) = (1 - exp(-x)) / x, with phi(0) = 1; exact to rounding for all x of either sign.

    The division is done on a guarded copy of x so that neither branch is ever 0/0: CasADi's
    if_else evaluates both branches, and a NaN in the unused one would still poison gradients.
    """
    if ns is NUMPY:
        # numpy evaluates only what is asked: the series only if some |x| is small (a layer
        # hardly cooling in its phase), which saves two thirds of this on the common path.
        x = np.asarray(x, dtype=float)
        small = np.abs(x) < _PHI_SERIES_BELOW
        if not small.any():
            return -np.expm1(-x) / x
    else:
        small = ns.fabs(x) < _PHI_SERIES_BELOW
    x_safe = ns.where(small, 1.0, x)
    series = 1.0 - x / 2.0 + x * x / 6.0 - x * x * x / 24.0
    return ns.where(small, series, -ns.expm1(-x_safe) / x_safe)


def phase_end(t0_k, a_m2, power_w, dt_s, g_w_per_k, mat: ThermalConstants):
    """Temperature [K] after dt_s [s] of one phase at constant absorbed power eta*power_w [W], exact.

    t0_k: start temperature [K]; a_m2: exposed area [m^2]; power_w: laser power [W] (0 for the
    off phase); g_w_per_k: conductance [W/K]. Arrays broadcast (e.g. layers x parts); any CasADi
    argument makes the result a CasADi expression.

    The element, of heat capacity C = c_p rho dl a [J/K]::

        C dT/dt = -G (T - T_s) - h a (T - T_e) + eta P      laser on, for the exposure
        C dT/dt = -G (T - T_s) - h a (T - T_e)              laser off

    Each phase is linear with constant coefficients: with L = G + h a, S = G T_s + h a T_e + eta P
    and x = L dt / C the exact solution is::

        T(dt) = T_inf + (T0 - T_inf) exp(-x),  T_inf = S / L
              = T0 + (S - L T0) (dt / C) phi(x),   phi(x) = (1 - exp(-x)) / x

    The second form is the one evaluated: it needs no division by L (finite for L -> 0, so the
    least-squares fit can wander through G <= 0 without NaN), and it is accurate for small x
    through expm1.
    """
    ns = namespace(t0_k, a_m2, power_w, dt_s, g_w_per_k)
    t0, a, p, dt, g = (ns.asarg(v) for v in (t0_k, a_m2, power_w, dt_s, g_w_per_k))
    h_a = mat.convection_w_per_m2_k * a
    cap = mat.heat_capacity_j_per_m2_k * a
    loss = g + h_a
    source = g * mat.plate_temperature_k + h_a * mat.ambient_temperature_k + mat.absorptivity * p
    tau = dt / cap
    return t0 + (source - loss * t0) * tau * _phi(loss * tau, ns)


def post_exposure_k(ilt_k, a_m2, power_w, exposure_s, g_w_per_k, mat: ThermalConstants):
    """Temperature [K] at the end of the layer's own exposure (laser on for exposure_s [s])."""
    return phase_end(ilt_k, a_m2, power_w, exposure_s, g_w_per_k, mat)


def pre_dwell_k(ilt_k, a_m2, power_w, exposure_s, g_w_per_k, mat: ThermalConstants, other_laser_s=0.0):
    """Temperature [K] after exposure, the other laser time [s] and the recoat: the "pre-dwell"
    (pre-IDT) temperature the camera sees before the dwell starts."""
    t_exp = post_exposure_k(ilt_k, a_m2, power_w, exposure_s, g_w_per_k, mat)
    return phase_end(t_exp, a_m2, 0.0, other_laser_s + mat.recoat_s, g_w_per_k, mat)


def layer_map(ilt_k, a_m2, power_w, exposure_s, off_s, g_w_per_k, mat: ThermalConstants):
    """ILT_{k+1} [K] from ILT_k [K]: exposure_s [s] at power_w [W], then off_s [s] without laser.

    off_s is everything between the end of this part's exposure and the start of its next one:
    other laser time + recoat + dwell (see :func:`off_time_s`). The time line of layer k, from
    the part's point of view::

        ILT_k --[own exposure]--> post-exposure --[other laser time + recoat]--> pre-dwell
              --[dwell tau_idt,k]--> ILT_{k+1}

    "Other laser time" is the time the laser spends on this part's supports and on the other
    parts of the plate: the part cools meanwhile. For the part exposed first in a layer this
    time line is exact; for parts exposed later the camera's ILT (taken before the layer starts)
    is a few seconds earlier than "just before own exposure" (see docs/build-log.md).
    """
    t_exp = phase_end(ilt_k, a_m2, power_w, exposure_s, g_w_per_k, mat)
    return phase_end(t_exp, a_m2, 0.0, off_s, g_w_per_k, mat)


def off_time_s(idt_s, mat: ThermalConstants, other_laser_s=0.0):
    """Laser-off time of a layer [s] for one part: other laser time + recoat + dwell."""
    return other_laser_s + mat.recoat_s + idt_s


def layer_affine(a_m2, power_w, exposure_s, off_s, g_w_per_k, mat: ThermalConstants):
    """(slope, offset) with ILT_{k+1} = slope * ILT_k + offset, numpy arrays.

    The layer map is affine in the start temperature; the sequential loops use this so that each
    step is two float operations.
    """
    a, p, te, off, g = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (a_m2, power_w, exposure_s, off_s, g_w_per_k)))
    return layer_slope(a, te, off, g, mat), layer_map(0.0, a, p, te, off, g, mat)


def layer_slope(a_m2, exposure_s, off_s, g_w_per_k, mat: ThermalConstants) -> np.ndarray:
    """d ILT_{k+1} / d ILT_k of the layer map [1] (numpy): exp(-(G + h a) (tau_e + off) / C)."""
    a = np.asarray(a_m2, dtype=float)
    loss = np.asarray(g_w_per_k, dtype=float) + mat.convection_w_per_m2_k * a
    return np.exp(-loss * (np.asarray(exposure_s, dtype=float) + np.asarray(off_s, dtype=float))
                  / (mat.heat_capacity_j_per_m2_k * a))


def off_asymptote_k(a_m2, g_w_per_k, mat: ThermalConstants):
    """The temperature [K] a layer tends to without the laser: (G T_s + h a T_e) / (G + h a)."""
    ns = namespace(a_m2, g_w_per_k)
    a, g = ns.asarg(a_m2), ns.asarg(g_w_per_k)
    h_a = mat.convection_w_per_m2_k * a
    return (g * mat.plate_temperature_k + h_a * mat.ambient_temperature_k) / (g + h_a)


def _dwell_core(t_pre, t_ref, t_inf, tau):
    """Dwell [s] from t_pre down to t_ref toward the asymptote t_inf, time constant tau = C / L.

    Inverts T(t) = t_inf + (t_pre - t_inf) exp(-t / tau), the off phase of :func:`phase_end`.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = tau * np.log((t_pre - t_inf) / (t_ref - t_inf))
    out = np.where(t_pre <= t_ref, 0.0, np.where(t_ref <= t_inf, np.inf, reach))
    nan = np.isnan(t_pre) | np.isnan(t_ref) | np.isnan(t_inf) | np.isnan(tau)
    return np.where(nan, np.nan, out)


def off_phase_k(t_pre_k, t_inf_k, tau_s, t_s):
    """The temperature [K] after t_s [s] of the laser-off phase from t_pre_k toward the asymptote
    t_inf_k with time constant tau_s [s] (:func:`phase_end` in its asymptote form; numpy or
    CasADi). :func:`_dwell_core` is its inverse in t_s."""
    ns = namespace(t_pre_k, t_inf_k, tau_s, t_s)
    return t_inf_k + (t_pre_k - t_inf_k) * ns.exp(-t_s / tau_s)


def _time_constant_s(a_m2, g_w_per_k, mat: ThermalConstants):
    """C / L = c_p rho dl a / (G + h a) [s]."""
    a = np.asarray(a_m2, dtype=float)
    return mat.heat_capacity_j_per_m2_k * a / (np.asarray(g_w_per_k, dtype=float) + mat.convection_w_per_m2_k * a)


def idt_to_cool(t_after_recoat_k, t_ref_k, a_m2, g_w_per_k, mat: ThermalConstants):
    """Dwell [s] that cools a layer from its pre-dwell temperature [K] to t_ref_k [K], exact.

    0 where the layer is already at or below t_ref_k; inf where t_ref_k is at or below the
    off-phase asymptote (:func:`off_asymptote_k`), which the layer only approaches (the reason:
    :func:`idt_reason`); NaN for NaN input. numpy arrays, broadcast; needs G + h a > 0.
    """
    t_inf = off_asymptote_k(np.asarray(a_m2, dtype=float), np.asarray(g_w_per_k, dtype=float), mat)
    out = _dwell_core(np.asarray(t_after_recoat_k, dtype=float), np.asarray(t_ref_k, dtype=float), t_inf,
                      _time_constant_s(a_m2, g_w_per_k, mat))
    return out if out.ndim else float(out)


def idt_reason(t_after_recoat_k, t_ref_k, a_m2, g_w_per_k, mat: ThermalConstants) -> np.ndarray:
    """Why :func:`idt_to_cool` is not finite, per element ("" where it is)."""
    t_pre, t_ref, a, g = np.broadcast_arrays(
        *(np.asarray(v, dtype=float) for v in (t_after_recoat_k, t_ref_k, a_m2, g_w_per_k))
    )
    t_inf = off_asymptote_k(a, g, mat)
    out = np.full(t_pre.shape, "", dtype=object)
    bad = ~(np.isfinite(t_pre) & np.isfinite(t_ref) & np.isfinite(t_inf))
    out[bad] = "missing input"
    never = ~bad & (t_pre > t_ref) & (t_ref <= t_inf)
    for i in np.ndindex(never.shape):
        if not never[i]:
            continue
        out[i] = (
            f"T_ref {t_ref[i]:.2f} K is at or below the off-phase asymptote {t_inf[i]:.2f} K "
            f"(G {g[i]:.3g} W/K, area {a[i] * 1e6:.3g} mm^2): no dwell reaches it"
        )
    return out


@dataclass(frozen=True)
class Trajectory:
    """A forward simulation; arrays of shape (n_layers,) or (n_layers, n_parts), kelvin.

    ilt_k[i]: before layer i's exposure; post_exposure_k[i]: at its end; pre_dwell_k[i]: after
    the other laser time and recoat; end_k[i]: after the dwell (= ilt_k[i + 1]).
    """

    ilt_k: np.ndarray
    post_exposure_k: np.ndarray
    pre_dwell_k: np.ndarray
    end_k: np.ndarray


def simulate(ilt0_k, a_m2, power_w, exposure_s, idt_s, g_w_per_k, mat: ThermalConstants, other_laser_s=0.0,
             active=None) -> Trajectory:
    """Forward simulation over layers (axis 0), vectorised over parts (axis 1, if any).

    ilt0_k: ILT before the first layer [K], scalar or (n_parts,); a_m2, power_w, exposure_s,
    idt_s, g_w_per_k, other_laser_s: per layer [m^2, W, s, s, W/K, s], broadcast to
    (n_layers[, n_parts]). ``active`` (bool, same shape): cells where a part has a layer;
    inactive cells keep the temperature. Sequential in k (the process is), each step affine.
    """
    a = np.asarray(a_m2, dtype=float)
    shape = np.broadcast_shapes(a.shape, *(np.shape(v) for v in (power_w, exposure_s, idt_s, g_w_per_k, other_laser_s)))
    if len(shape) == 0:
        raise ValueError("simulate needs at least one array over layers")
    a, p, te, idt, g, other = (np.broadcast_to(np.asarray(v, dtype=float), shape) for v in (a, power_w, exposure_s, idt_s, g_w_per_k, other_laser_s))
    act = np.ones(shape, dtype=bool) if active is None else np.broadcast_to(np.asarray(active, dtype=bool), shape)
    # Three affine steps per layer: exposure, other laser time + recoat, dwell.
    steps = []
    for power, dt in ((p, te), (0.0, other + mat.recoat_s), (0.0, idt)):
        slope, offset = layer_affine(a, power, dt, 0.0, g, mat)
        steps.append((np.where(act, slope, 1.0), np.where(act, offset, 0.0)))
    n_layers = shape[0]
    # Python floats in the loop: numpy's per-call overhead would dominate for a few parts.
    coef = [(s.reshape(n_layers, -1).tolist(), c.reshape(n_layers, -1).tolist()) for s, c in steps]
    t = np.broadcast_to(np.asarray(ilt0_k, dtype=float), shape[1:]).reshape(-1).tolist()
    out = [np.empty((n_layers, len(t))) for _ in range(4)]
    ilt, post, pre, end = out
    for k in range(n_layers):
        ilt[k] = t
        for (sl, of), dest in zip(coef, (post, pre, end)):
            t = [s * x + c for s, x, c in zip(sl[k], t, of[k])]
            dest[k] = t
    ilt, post, pre, end = (v.reshape(shape) for v in out)
    return Trajectory(ilt, post, pre, end)


@dataclass(frozen=True)
class CooledTrajectory:
    """The cooling-mode trajectory (docs/domain.md, "The switched controller"): after each recoat
    the plate waits until every part is at or below T_ref. Arrays (n_layers[, n_parts]); idt_needed_s is each part's
    own need (inf if unreachable), plate_idt_s the dwell applied (the largest need, capped)."""

    ilt_k: np.ndarray
    pre_dwell_k: np.ndarray
    idt_needed_s: np.ndarray
    plate_idt_s: np.ndarray
    end_k: np.ndarray


def simulate_cooled(ilt0_k, a_m2, power_w, exposure_s, g_w_per_k, t_ref_k, mat: ThermalConstants,
                    other_laser_s=0.0, max_idt_s=np.inf, active=None) -> CooledTrajectory:
    """Forward simulation with the dwell each layer needs to reach t_ref_k [K] (numpy).

    Arguments as :func:`simulate` (without idt_s). The dwell is plate-wide: with parts on axis 1
    the plate waits for the slowest, up to max_idt_s [s]. ``active`` (bool, same shape) marks
    the cells where a part has a layer; inactive cells keep their temperature and do not
    count for the dwell. Needs G + h a > 0 (use :func:`effective_g`).
    """
    a = np.asarray(a_m2, dtype=float)
    shape = np.broadcast_shapes(a.shape, *(np.shape(v) for v in (power_w, exposure_s, g_w_per_k, other_laser_s)))
    a, p, te, g, other = (np.broadcast_to(np.asarray(v, dtype=float), shape) for v in (a, power_w, exposure_s, g_w_per_k, other_laser_s))
    act = np.ones(shape, dtype=bool) if active is None else np.broadcast_to(np.asarray(active, dtype=bool), shape)
    # ILT -> pre-dwell is affine (exposure, other laser time, recoat); the dwell then follows
    # the off phase of phase_end in its asymptote form, inverted by _dwell_core.
    pre_time = other + mat.recoat_s
    s_pre, c_pre = layer_affine(a, p, te, pre_time, g, mat)
    s_pre, c_pre = np.where(act, s_pre, 1.0), np.where(act, c_pre, 0.0)
    t_inf = off_asymptote_k(a, g, mat)
    tau = _time_constant_s(a, g, mat)
    t_ref = float(t_ref_k)
    n_layers = shape[0]
    flat = (n_layers, -1)
    sp, cp, ti, ta = (v.reshape(flat) for v in (s_pre, c_pre, t_inf, np.broadcast_to(tau, shape)))
    ac = act.reshape(flat)
    t = np.broadcast_to(np.asarray(ilt0_k, dtype=float), shape[1:]).reshape(-1).copy()
    ilt, pre, end = (np.empty((n_layers, t.size)) for _ in range(3))
    plate = np.empty(n_layers)
    for k in range(n_layers):
        ilt[k] = t
        t = sp[k] * t + cp[k]
        pre[k] = t
        need = np.where(ac[k] & (t > t_ref), _dwell_core(t, t_ref, ti[k], ta[k]), 0.0)
        dwell = min(float(need.max(initial=0.0)), max_idt_s)
        if dwell > 0.0:
            t = np.where(ac[k], off_phase_k(t, ti[k], ta[k], dwell), t)
        plate[k] = dwell
        end[k] = t
    ilt, pre, end = (v.reshape(shape) for v in (ilt, pre, end))
    need = _dwell_core(pre, t_ref, t_inf, tau)
    return CooledTrajectory(ilt, pre, np.where(act, need, np.nan), plate, end)
