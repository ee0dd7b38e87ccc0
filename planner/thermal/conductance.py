"""The conductance G(A) of the lumped model [W/K] as a function of a layer's area: the paper's
constant and alpha/A + beta fits and the linear beta + kappa A (:class:`ConductanceModel`), what
makes one physical (:func:`conductance_problem`), and the G that prediction uses outside the
fitted areas (:func:`effective_g`, :func:`unserved`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from planner.errors import PlannerError
from planner.thermal.backend import is_symbolic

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
