"""The one model of the physics: the lumped top element (docs/domain.md, "The planning model"),
one element per layer losing heat by conduction G_k into the part below and by convection from
its top, solved exactly per phase; every kernel takes numpy arrays or CasADi symbols, so the
fit, the prediction, the NLP and the controllers evaluate the same formula.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from planner.config import Machine, Material, out_of_range
from planner.errors import PlannerError

try:  # CasADi is a dependency, but the numpy path must not need it.
    import casadi as _ca

    _CASADI_TYPES: tuple[type, ...] = (_ca.SX, _ca.MX, _ca.DM)
except ImportError:  # pragma: no cover
    _ca = None
    _CASADI_TYPES = ()

# Below |x| = 1e-5 phi uses its Taylor series; truncation error x^4/120 < 1e-22.
_PHI_SERIES_BELOW = 1e-5

# Bracket of the conductance search in g_from_ilt_pair [W/K]. A 1 mm^2 element has
# C = 2.2e-3 J/K: G = 1e-10 is adiabatic for any layer time, 1e4 pins T to the plate.
G_SEARCH_MIN_W_PER_K = 1e-10
G_SEARCH_MAX_W_PER_K = 1e4


# --------------------------------------------------------------------------------------------
# numpy / CasADi dispatch
# --------------------------------------------------------------------------------------------


class _NumpyOps:
    name = "numpy"
    exp = staticmethod(np.exp)
    expm1 = staticmethod(np.expm1)
    log = staticmethod(np.log)
    fabs = staticmethod(np.abs)
    where = staticmethod(np.where)

    @staticmethod
    def asarg(x):
        return np.asarray(x, dtype=float)


class _CasadiOps:
    name = "casadi"

    @staticmethod
    def exp(x):
        return _ca.exp(x)

    @staticmethod
    def expm1(x):
        return _ca.expm1(x)

    @staticmethod
    def log(x):
        return _ca.log(x)

    @staticmethod
    def fabs(x):
        return _ca.fabs(x)

    @staticmethod
    def where(cond, a, b):
        return _ca.if_else(cond, a, b)

    @staticmethod
    def asarg(x):
        if isinstance(x, _CASADI_TYPES):
            return x
        arr = np.asarray(x, dtype=float)
        if arr.ndim == 0:
            return float(arr)
        if arr.ndim > 1:
            raise ValueError("CasADi evaluation takes scalars and 1-D arrays only")
        return _ca.DM(arr)


NUMPY = _NumpyOps()
CASADI = _CasadiOps()


def is_symbolic(x: Any) -> bool:
    """True for CasADi SX/MX/DM objects."""
    return bool(_CASADI_TYPES) and isinstance(x, _CASADI_TYPES)


def namespace(*args):
    """The primitive namespace for these arguments: CASADI if any is a CasADi object, else NUMPY.

    The namespace of primitives (exp, expm1, where, ...) is chosen from the arguments' types and
    every formula is written once over it. Mixed calls (numpy areas with a CasADi power vector)
    are converted to CasADi (numpy arrays become DM column vectors), so pass 1-D arrays of the
    same length as the symbol, or scalars.
    """
    return CASADI if any(is_symbolic(a) for a in args) else NUMPY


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


# --------------------------------------------------------------------------------------------
# Constants and the conductance model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ThermalConstants:
    """Material, setup and machine constants of the planning model, SI.

    Built from ``Config`` (sections ``material`` and ``machine.recoat_s``) by
    :meth:`from_config`; the defaults are the paper's 316L table.
    """

    specific_heat_j_per_kg_k: float = 468.0
    density_kg_per_m3: float = 8000.0
    convection_w_per_m2_k: float = 15.0
    absorptivity: float = 0.4
    plate_temperature_k: float = 473.15
    ambient_temperature_k: float = 293.15
    element_height_m: float = 0.0006
    initial_temperature_k: float = 473.15
    recoat_s: float = 10.5

    @classmethod
    def from_config(cls, cfg) -> "ThermalConstants":
        m = cfg.material
        return cls(
            specific_heat_j_per_kg_k=m.specific_heat_j_per_kg_k,
            density_kg_per_m3=m.density_kg_per_m3,
            convection_w_per_m2_k=m.convection_w_per_m2_k,
            absorptivity=m.absorptivity,
            plate_temperature_k=m.plate_temperature_k,
            ambient_temperature_k=m.ambient_temperature_k,
            element_height_m=m.element_height_m,
            initial_temperature_k=m.initial_temperature_k,
            recoat_s=cfg.machine.recoat_s,
        )

    @property
    def heat_capacity_j_per_m2_k(self) -> float:
        """c_p rho dl: the element's heat capacity per exposed area."""
        return self.specific_heat_j_per_kg_k * self.density_kg_per_m3 * self.element_height_m

    def to_json_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_json_dict(cls, data: dict, source: str = "model") -> "ThermalConstants":
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise PlannerError(f"{source}: unknown thermal constant(s) {', '.join(sorted(unknown))}")
        missing = [name for name in known if name not in data]
        if missing:
            raise PlannerError(f"{source}: thermal constant(s) {', '.join(sorted(missing))} missing")
        values = {}
        for f in fields(cls):
            v = data[f.name]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise PlannerError(f"{source}: constants.{f.name} = {v!r}: expected a finite number")
            lo, lo_open, hi = _CONSTANT_RANGES[f.name]
            if v < lo or (lo_open and v == lo) or (hi is not None and v > hi):
                want = f"{'>' if lo_open else '>='} {lo:g}" + (f" and <= {hi:g}" if hi is not None else "")
                raise PlannerError(f"{source}: constants.{f.name} = {v!r}: expected a number {want}")
            key, meta = _config_field(f.name)
            outside = out_of_range(meta, v)
            if outside:
                raise PlannerError(f"{source}: constants.{f.name} = {v!r} {outside} (as {key} in the config)")
            values[f.name] = float(v)
        return cls(**values)

    def differences(self, other: "ThermalConstants", rtol: float = 1e-9) -> list[str]:
        """Names of the constants that differ (a model is only valid with the constants it was fitted with)."""
        out = []
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if not math.isclose(a, b, rel_tol=rtol, abs_tol=0.0):
                out.append(f"{f.name} ({a:g} vs {b:g})")
        return out


def _config_field(name: str):
    """The config key a thermal constant comes from (see from_config) and its metadata."""
    section, cls = ("machine", Machine) if name == "recoat_s" else ("material", Material)
    return f"{section}.{name}", {f.name: f for f in fields(cls)}[name].metadata


# What each constant read from a model file can be at all (lo, lo exclusive, hi); within that,
# it must also lie in its config key's range (_config_field).
_CONSTANT_RANGES = {
    "specific_heat_j_per_kg_k": (0.0, True, None),
    "density_kg_per_m3": (0.0, True, None),
    "convection_w_per_m2_k": (0.0, False, None),
    "absorptivity": (0.0, True, 1.0),
    "plate_temperature_k": (0.0, True, None),
    "ambient_temperature_k": (0.0, True, None),
    "element_height_m": (0.0, True, None),
    "initial_temperature_k": (0.0, True, None),
    "recoat_s": (0.0, False, None),
}

_KINDS = ("constant", "area", "linear")
# The parameters of each kind, and their units (A in m^2).
MODEL_PARAMS = {"constant": ("gamma",), "area": ("alpha", "beta"), "linear": ("beta", "kappa")}
PARAM_UNITS = {"gamma": "W/K", "alpha": "W m^2/K", "beta": "W/K", "kappa": "W/(m^2 K)"}


@dataclass(frozen=True)
class ConductanceModel:
    """The effective conductance G(A) of a layer [W/K] as a function of its area A [m^2].

    ``kind="constant"``: G = gamma [W/K]. ``kind="area"``: G = alpha / A + beta with alpha in
    W m^2/K and beta in W/K (the paper's K_k(A_i) with our sign). ``kind="linear"``: G = beta +
    kappa A with kappa in W/(m^2 K), not in the paper: a conductance that grows in proportion to
    the layer's area, as when the heat of a wide layer leaves through its own face (radiation,
    the stack right below it) rather than through a neck. Unused parameters are NaN.
    """

    kind: str
    gamma: float = math.nan
    alpha: float = math.nan
    beta: float = math.nan
    kappa: float = math.nan
    # [smallest, largest] area [m^2] of the layers the fit was made on (model.json's fit_area_m2);
    # None: unknown. Outside it, effective_g bounds G from below (layers the fit cannot serve).
    fit_area_m2: tuple[float, float] | None = None

    def __post_init__(self):
        if self.kind not in _KINDS:
            raise PlannerError(f"conductance model kind {self.kind!r}: expected one of {', '.join(_KINDS)}")

    @classmethod
    def constant(cls, gamma: float) -> "ConductanceModel":
        return cls("constant", gamma=float(gamma))

    @classmethod
    def area(cls, alpha: float, beta: float) -> "ConductanceModel":
        return cls("area", alpha=float(alpha), beta=float(beta))

    @classmethod
    def linear(cls, beta: float, kappa: float) -> "ConductanceModel":
        return cls("linear", beta=float(beta), kappa=float(kappa))

    @property
    def params(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in MODEL_PARAMS[self.kind]}

    def g_w_per_k(self, area_m2):
        """G [W/K] for areas [m^2] (array of any shape, or a CasADi expression); may be <= 0
        for an area model outside its range, see :func:`effective_g`."""
        if self.kind == "constant":
            if is_symbolic(area_m2):
                return 0.0 * area_m2 + self.gamma
            return np.full(np.shape(area_m2), self.gamma, dtype=float)
        if self.kind == "linear":
            if is_symbolic(area_m2):
                return self.beta + self.kappa * area_m2
            return self.beta + self.kappa * np.asarray(area_m2, dtype=float)
        if is_symbolic(area_m2):
            return self.alpha / area_m2 + self.beta
        area = np.asarray(area_m2, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.alpha / area + self.beta

    def to_json_dict(self) -> dict[str, Any]:
        units = {k: PARAM_UNITS[k] for k in MODEL_PARAMS[self.kind]}
        return {"kind": self.kind, **self.params, "units": units, "area_unit": "m^2"}

    @classmethod
    def from_json_dict(cls, data: dict, source: str = "model.json") -> "ConductanceModel":
        """Read a model dict; also accepts a whole model file (``{"model": {...}, ...}``)."""
        if not isinstance(data, dict):
            raise PlannerError(f"{source}: expected a JSON object for the conductance model")
        if "kind" not in data and isinstance(data.get("model"), dict):
            data = data["model"]
        kind = data.get("kind")
        if kind not in _KINDS:
            raise PlannerError(f"{source}: model kind {kind!r}: expected one of {', '.join(_KINDS)}")
        need = MODEL_PARAMS[kind]
        values = {}
        for key in need:
            value = data.get(key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise PlannerError(f"{source}: model.{key} = {value!r}: expected a finite number")
            values[key] = float(value)
        return cls(kind, **values)


# The most a layer's top element can conduct per m^2 of its face [W/(m^2 K)]: copper (400 W/(m K))
# across a single 30 um layer gives 1.3e7; the 316L element of 0.6 mm, 3.7e4. Above it, a fit
# has followed something other than heat (a log in other units).
G_PER_AREA_MAX_W_PER_M2_K = 1e8


def conductance_problem(model: ConductanceModel, area_m2) -> str | None:
    """Why ``model`` is no physical conductance over the areas ``area_m2`` [m^2] (G must be finite,
    > 0 and at most G_PER_AREA_MAX_W_PER_M2_K per m^2), or None."""
    area = np.atleast_1d(np.asarray(area_m2, dtype=float))
    with np.errstate(all="ignore"):
        g = np.asarray(model.g_w_per_k(area), dtype=float)
    params = ", ".join(f"{k} = {v:.4g} {PARAM_UNITS[k]}" for k, v in model.params.items())
    bad = np.flatnonzero(~np.isfinite(g) | (g <= 0.0))
    if bad.size:
        i = bad[np.argmin(g[bad])] if np.isfinite(g[bad]).any() else bad[0]
        return (f"the {model.kind} model ({params}) gives G = {g[i]:.4g} W/K at a {area[i] * 1e6:.4g} mm^2 layer: "
                "a conductance must be > 0")
    high = np.flatnonzero(g / area > G_PER_AREA_MAX_W_PER_M2_K)
    if high.size:
        i = high[0]
        return (f"the {model.kind} model ({params}) gives G = {g[i]:.4g} W/K at a {area[i] * 1e6:.4g} mm^2 layer, "
                f"{g[i] / area[i]:.3g} W/(m^2 K): more than any metal conducts "
                f"({G_PER_AREA_MAX_W_PER_M2_K:g} W/(m^2 K))")
    return None


# Outside the fitted areas a model's G per m^2 may drift (the fits are straight lines in A or 1/A).
# A layer thinner than the fitted ones conducts at least the thinnest fitted layer's G per m^2 (the
# area model's alpha / A + beta with alpha < 0 reaches G <= 0 there at once: issue 18's thin first
# layers); a wider one at least half the widest's (a line in A may flatten; half leaves a sound
# extrapolation alone).
G_FLOOR_SHARE_WIDE = 0.5


def g_floor_per_m2(model: ConductanceModel) -> tuple[float, float] | None:
    """The least conductance per m^2 of layer [W/(m^2 K)] the fit vouches for below and above its
    area range: G / A at the thinnest fitted layer, G_FLOOR_SHARE_WIDE of it at the widest; None
    without a range (or a range where the model is no conductance)."""
    if model.fit_area_m2 is None:
        return None
    lo, hi = model.fit_area_m2
    with np.errstate(all="ignore"):
        per = np.asarray(model.g_w_per_k(np.array([lo, hi])), dtype=float) / np.array([lo, hi])
    if not (np.all(np.isfinite(per)) and np.min(per) > 0):
        return None
    return float(per[0]), G_FLOOR_SHARE_WIDE * float(per[1])


def effective_g(model: ConductanceModel, area_m2) -> np.ndarray:
    """G used for prediction [W/K] for areas [m^2]: the model's value, never below 0, numpy only.

    An area model alpha/A + beta with alpha < 0 turns negative for small areas outside the range
    it was fitted on; a negative conductance would heat the part from nowhere, and G = 0 leaves a
    thin layer only its convection (an ILT of 4610 K, issue 18). With the fit's area range known,
    a layer outside it conducts at least what :func:`g_floor_per_m2` says per m^2: the layers the
    fit cannot serve are bounded by the ones it can (see :func:`unserved`).
    """
    g = np.maximum(model.g_w_per_k(area_m2), 0.0)
    floor = g_floor_per_m2(model)
    if floor is None:
        return g
    area = np.asarray(area_m2, dtype=float)
    lo, hi = model.fit_area_m2
    bound = np.where(area < lo, floor[0] * area, np.where(area > hi, floor[1] * area, 0.0))
    return np.maximum(g, bound)


def unserved(model: ConductanceModel, area_m2) -> np.ndarray:
    """Which areas [m^2] get another G than the model's own (effective_g): a bool array."""
    with np.errstate(all="ignore"):
        g_raw = np.asarray(model.g_w_per_k(area_m2), dtype=float)
    return ~(np.abs(effective_g(model, area_m2) - g_raw) <= 1e-12 * np.maximum(np.abs(g_raw), 1e-30))


# --------------------------------------------------------------------------------------------
# The kernels (numpy arrays broadcast; CasADi symbols accepted)
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Inverse identification
# --------------------------------------------------------------------------------------------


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
