"""The online model on the layer stack: the planning model refitted on the build's own readings.

The stack model has hidden states (the nodes below the top), so its parameters are not updated
layer pair by layer pair like the lumped element's (:mod:`planner.runtime.estimator`): every
``every`` layers, the build so far (the powers, dwells and pauses applied, every ILT read) is
fitted by the same least squares as ``planner fit`` (:func:`planner.thermal.stackfit.fit_stack`),
started from and held toward the parameters in use (a log-normal prior: a build under control
varies little, and what it leaves undetermined stays where the calibration put it). The fit's
ranges (:data:`planner.thermal.stack.PARAM_RANGES`) bound it; a parameter that ends on its range
for more than 10 layers is a warning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.thermal import stack as st
from planner.thermal.constants import ThermalConstants


@dataclass(frozen=True)
class RefitParams:
    every_layers: int = 50  # refit after this many new layers with readings
    min_layers: int = 50  # the first refit needs this many layers with readings
    prior_sd_log: float = 0.5  # the prior's standard deviation of each log-parameter [1]
    noise_k: float = 1.5  # the camera's accuracy [K]: the prior's weight against a reading
    bound_layers: int = 10  # warn when a parameter has sat on its range for more than this


class StackRefit:
    """The stack model's parameters refitted during a build (see the module)."""

    def __init__(self, model: st.StackModel, mat: ThermalConstants, stacks: list[st.PartStack], parts: list[str],
                 params: RefitParams = RefitParams()):
        self.model = model
        self.mat = mat
        self.stacks = stacks
        self.parts = parts
        self.settings = params
        self.refits = 0
        self.last_refit_layer = 0
        self.at_bound: dict[str, int] = {}  # parameter -> layer from which it has sat on its range
        self.layer = 0
        self.warned: set[str] = set()
        self.last_fit: dict = {}

    def params(self) -> dict[str, float]:
        """The parameters in use (SI), as the journal records them."""
        return {n: float(getattr(self.model.params, n)) for n in self.model.fitted}

    def due(self, layer: int, measured_layers: int) -> bool:
        self.layer = layer
        if measured_layers < self.settings.min_layers:
            return False
        return layer - self.last_refit_layer >= self.settings.every_layers

    def refit(self, layer: int, history: "PlateHistory", fused_at_s: np.ndarray, pause_s_each: np.ndarray) -> bool:
        """Refit on the build up to plate layer ``layer`` - 1 (1-based, complete with dwell);
        True when the parameters changed."""
        from planner.errors import PlannerError
        from planner.thermal.stackfit import PartRun, fit_stack

        self.last_refit_layer = layer
        n = layer - 1
        runs = []
        for j, part in enumerate(self.parts):
            own = min(n, len(self.stacks[j]))
            if own < 2:
                continue
            s = self.stacks[j]
            sl = slice(0, own)
            runs.append(PartRun(
                label=f"build:{part}", log="build", part=part,
                stack=s.head(own),
                layer=np.arange(1, own + 1), power_w=history.power_w[sl, j], exposure_s=history.exposure_s[sl, j],
                other_laser_s=history.other_laser_s[sl, j], idt_s=history.idt_s[sl], ilt_k=history.ilt_k[sl, j],
                pre_idt_k=history.pre_idt_k[sl, j], rows=np.arange(own), pause_s=pause_s_each[sl],
                fused_at_s=fused_at_s[sl]))
        try:
            fit = fit_stack(runs, self.mat, self.model, prior=(self.settings.prior_sd_log, self.settings.noise_k))
        except PlannerError:
            return False
        self.refits += 1
        old = self.model.params
        self.model = fit.model
        self.last_fit = {"layer": layer, "rms_k": round(fit.rms_k, 3), "n": fit.n_residuals}
        on = set(fit.at_bound)
        self.at_bound = {k: v for k, v in self.at_bound.items() if k in on}
        for k in on:
            self.at_bound.setdefault(k, layer)
        return fit.model.params != old

    def bound_warning(self) -> str | None:
        """A warning, once per stay, when a parameter has sat on its range for more than
        ``bound_layers`` layers; None otherwise."""
        for name, since in self.at_bound.items():
            if self.layer - since > self.settings.bound_layers and name not in self.warned:
                self.warned.add(name)
                lo, hi = st.PARAM_RANGES[name]
                v = float(getattr(self.model.params, name))
                end = "upper" if v >= hi * (1 - 1e-6) else "lower"
                return (f"online model: {name} = {v:.4g} {st.PARAM_UNITS[name]} has sat on its {end} bound for "
                        f"{self.layer - since} layers: the estimate is held by its range, not by the data")
        self.warned &= set(self.at_bound)
        return None

    def state(self) -> dict:
        return {"params": self.model.params.to_json_dict(), "refits": self.refits, "last_refit_layer": self.last_refit_layer,
                "at_bound": self.at_bound, "warned": sorted(self.warned), "last_fit": self.last_fit}

    def restore(self, state: dict) -> None:
        self.model = st.StackModel(st.StackParams.from_json_dict(state["params"], "the run journal"),
                                   self.model.layout, self.model.fitted)
        self.refits = int(state["refits"])
        self.last_refit_layer = int(state["last_refit_layer"])
        self.at_bound = {k: int(v) for k, v in state["at_bound"].items()}
        self.warned = set(state["warned"])
        self.last_fit = dict(state.get("last_fit") or {})


@dataclass
class PlateHistory:
    """What a build applied and read, plate layer by plate layer, arrays (n_layers, n_parts)
    unless said: power_w [W], exposure_s, other_laser_s [s] (the layer table's), idt_s
    (n_layers,) [s] the dwell applied, ilt_k and pre_idt_k [K] read (NaN where not)."""

    power_w: np.ndarray
    exposure_s: np.ndarray
    other_laser_s: np.ndarray
    idt_s: np.ndarray
    ilt_k: np.ndarray
    pre_idt_k: np.ndarray

    @classmethod
    def empty(cls, exposure_s: np.ndarray, other_laser_s: np.ndarray) -> "PlateHistory":
        n_l, n_p = exposure_s.shape
        nan = np.full((n_l, n_p), np.nan)
        return cls(np.zeros((n_l, n_p)), exposure_s, other_laser_s, np.zeros(n_l), nan, nan.copy())

    def to_json_dict(self, n: int) -> dict:
        def rows(a):
            return np.where(np.isfinite(a[:n]), a[:n], None).tolist() if a.ndim == 2 else a[:n].tolist()

        return {"n": n, "power_w": self.power_w[:n].tolist(), "idt_s": self.idt_s[:n].tolist(),
                "ilt_k": rows(self.ilt_k), "pre_idt_k": rows(self.pre_idt_k)}

    def restore(self, data: dict) -> None:
        n = int(data["n"])
        self.power_w[:n] = np.asarray(data["power_w"], float).reshape(n, -1) if n else 0.0
        self.idt_s[:n] = data["idt_s"]
        for name in ("ilt_k", "pre_idt_k"):
            getattr(self, name)[:n] = np.array(data[name], dtype=float).reshape(n, -1) if n else np.nan
