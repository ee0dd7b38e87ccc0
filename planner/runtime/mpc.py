"""Predictive heating mode (issue 8): :class:`MpcLaw`, the switched controller's heating law as
a receding-horizon solve of the optimize stage's NLP (:class:`planner.ocp.problem.PlateProblem`)
over the next H plate layers from the measured ILT, corrected for the model's offset, warm
started, and falling back to the feedback law when a solve fails or is late; how it fares on
the virtual machine is in docs/control-study.md.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from planner.ocp.problem import Bounds, PlateData, Weights, cached_problem
from planner.ocp.plate import WINDOW_TOL_W
from planner.thermal.affine import LayerCoefficients, next_ilt
from planner.runtime.controller import HeatingLaw, PartState, SwitchedController
from planner.runtime.estimator import ConductanceEstimator
from planner.runtime.policy import HEATING, Decision
from planner.runtime.options import MpcOptions
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel, effective_g

_PLAN_DWELL_S = 0.1  # a planned dwell above this counts as one [s] (IPOPT leaves ~1e-9 s where none is)
_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_GIVEN = MpcOptions()  # the defaults of the options the command line gives


@dataclass(frozen=True)
class MpcParams:
    horizon: int | None = _GIVEN.horizon  # window [layers]; None: the full remaining horizon
    budget_s: float = _GIVEN.budget_s  # latency budget of one layer's solve, wall clock [s]
    weights: Weights = Weights()
    plan_dwell: bool = True  # the window may plan dwell after its first layer (cooling ahead)
    replan_dwell: bool = False  # the window's dwells replace the remaining plan's expected dwell
    bias_gain: float = 0.5  # filter gain of the one-step model error (offset-free MPC); 0: off
    max_iter: int = 100
    # Steady-state power gain of the window's layer map [K/W]: each layer's gain is set to
    # dc_gain (1 - slope), so that gain / (1 - slope) (the ILT's settled response to a held power
    # change) is this, e.g. the identified heating model's C (I - A)^-1 B; None: the planning
    # model's own gain. The offset keeps the map's level at the feed-forward (MpcLaw._scaled).
    dc_gain_k_per_w: float | None = None
    # Algorithm 1 switches to cooling when the heating law gives P_low. The window says more: its
    # first power is P_low, but does its plan dwell next? With keep_heating, P_low itself (the
    # switch) is given only when the plan dwells in the next layer and the measured ILT is more
    # than keep_heating_margin_k above T_ref; otherwise heating continues just above P_low
    # (+2 mW). Cooling mode, once in, waits at least one camera cycle every layer until one
    # needs none, while a part a few kelvin above T_ref at P_low is still well inside the 1 %
    # band (docs/control-study.md, "What the MPC does now").
    keep_heating: bool = True
    keep_heating_margin_k: float = 4.0
    # The applied power moves from the last layer's by this fraction of the window's step
    # (1: the window's first power as it is). Not at P_low (Algorithm 1's switch) or P_high.
    # At a held power the ILT scatters from layer to layer (the absorptivity's scatter); a
    # window re-solved from each reading follows that scatter with the power
    # (docs/control-study.md, "What the MPC does now", 1.).
    power_filter_gain: float = 0.7
    # At P_high the switched law leaves it only once the part is measured above T_ref (its
    # integrator is clipped there). The window leaves it earlier, foreseeing the heat ahead, but
    # every power change costs the machine's pause (machine.controller_pause_s), which the
    # model has no term for (docs/control-study.md, "Why the colder pyramid loses 2 layers").
    # So while the part is measured below T_ref but within this fraction of it (the 1 % band),
    # P_high is kept. Further below (the rise after the buffer) the window's step stands: there
    # it is what keeps the rise from overshooting. 0: off.
    keep_high_within_rel: float = 0.01
    # While the model's one-step error (the offset) is above this [K], the heating mode uses
    # Algorithm 1's feedback law instead of the window: a plan from a model that far off is no
    # guide to the heat ahead (the inverted pyramid's offset: docs/control-study.md, "Against
    # the acceptance"). None: never.
    max_offset_k: float | None = _GIVEN.max_offset_k
    # Warm-started layers try the active-set Newton method (planner.ocp.newton) before IPOPT.
    newton: bool = True


def window_layers(horizon: int | None, after_buffer: int, least: int) -> int:
    """The window's length [layers]: ``horizon`` (None: the whole build after the buffer,
    ``after_buffer`` layers), never more than that and never fewer than ``least``."""
    remaining = max(after_buffer, least)
    return max(min(horizon, remaining) if horizon else remaining, least)


@dataclass(frozen=True)
class PlateGrid:
    """The plate's per-layer numbers, (n_parts, n_layers), in the controller's part order:
    area [m^2], own exposure [s], other laser time [s], active (bool)."""

    area_m2: np.ndarray
    exposure_s: np.ndarray
    other_laser_s: np.ndarray
    active: np.ndarray


class MpcLaw(HeatingLaw):
    """The switched controller's heating law as a receding-horizon solve.

    In HEATING mode the window's first power is applied; the switching (HEATING -> COOLING at
    P_low, back when no wait was needed) is the switched controller's and stays as it is. The
    law keeps its own state (the window's, the bias, the online model) and reads the
    controller's per-part state (the ILTs measured, the last power) without writing it.

    * One problem shape for the whole run: the window is always H layers; past the plate's last
      layer it is padded with cells without a layer (inactive: no dynamics, not tracked, no
      energy), so a shrinking horizon at the end costs no rebuild. ``horizon=None`` is the full
      remaining horizon (H = the layers after the buffer).
    * Warm start: the previous solution and its multipliers shifted by the layers since (last
      entry repeated), IPOPT's warm-start options (PlateProblem.solve with lam_x0/lam_g0).
    * Latency budget: IPOPT's max_wall_time; a solve that fails, or whose layer took longer than
      the budget, is not used: that layer takes the feedback law, and its part_layers row has
      ``fallback = 1`` in a heating layer (a camera fallback only happens in cooling layers).
    * Offset-free: the model's one-step error on the last measured pair (measured ILT minus the
      model's prediction from the ILT before, with the power and dwell applied), low-pass
      filtered, is added to every layer of the window (``PlateData.bias_k``). The planning model
      fitted at a 15 s dwell mispredicts a controlled build's layers by far (docs/control-study.md,
      "Why the MPC is not better here", 2.); without this the window's first power is biased the
      same way, whatever the measurement.
    * Online model: with an estimator (:mod:`planner.runtime.estimator`), every measured ILT pair
      updates the conductance model before the solve, and the window's G comes from it; a cooling
      layer's readings during its wait (``observe_curve``, from planner run's loop) update it as a
      cooling curve.
    * Gain correction (``dc_gain_k_per_w``, on with the online model): the lumped element's power
      gain is not the machine's (docs/control-study.md), and G cannot fix it. Each window layer's
      gain is set so that its settled response to a held power change, gain / (1 - slope), is the
      identified heating model's C (I - A)^-1 B, about the feed-forward power (the level there is
      the planning model's). The bias and the estimator are fed the power at which the planning
      model's own map responds the same (the map is affine in power), so the physics stays in
      :mod:`planner.thermal.model` and all three read one map.
    * ``keep_heating`` (on): Algorithm 1 is unchanged (it switches to cooling when the heating
      law gives P_low), but the MPC gives exactly P_low only when its plan dwells in the next
      layer and the part is measured more than ``keep_heating_margin_k`` (4 K) above T_ref; a
      window that wants P_low otherwise keeps the heating mode just above it.
    * ``power_filter_gain`` (0.7): the applied power moves that fraction of the way from the last
      layer's to the window's first power (not at P_low or P_high), so the power does not follow
      the ILT's layer-to-layer scatter.
    * ``keep_high_within_rel`` (1 %): the power stays at P_high while the part is measured below
      T_ref but within 1 % of it, as the switched law's does (a step off P_high costs the machine's
      power-change pause, which the model does not know).
    * ``max_offset_k`` (50 K): while the model's offset is larger, the heating mode uses
      Algorithm 1's feedback law (the record's ``law`` lists the parts); the solve still runs, so
      the warm start stays current.
    * Heating mode holds no dwell, so the window's first dwell is 0; later layers may plan dwell
      (``plan_dwell``: the part may be cooling then). ``replan_dwell``: the solved dwells become
      the remaining plan's expected dwell (what a cooling layer falls back on when the camera
      cannot tell, and what the dwell warning compares with).

    Built from the switched controller it is a part of (``base``: its parts, T_ref, feed-forward,
    plan, buffer and power window, and its feedback law, the fallback).

    Per-layer record (``Decision.record``, journaled in ``policy_layers``): the solve's status,
    solve and total milliseconds, iterations, warm start, fallback; the bias [K] per part; with
    the online model its parameters. A fallback is also a warning of the layer.
    """

    window = "lumped"  # the model the window predicts with
    has_state = True

    def __init__(self, base: SwitchedController, *, plate: PlateGrid, mat: ThermalConstants, model: ConductanceModel,
                 mpc: MpcParams = MpcParams(), power_nominal_w: float = 150.0, max_idt_s: float = 600.0,
                 estimator: ConductanceEstimator | None = None):
        self._take_base(base)
        self.plate = plate
        self.mat = mat
        self.base_model = model
        self.mpc = mpc
        self.estimator = estimator
        n_p, n_l = plate.area_m2.shape
        self.horizon_layers = window_layers(mpc.horizon, n_l - self.buffer_layers, least=2)
        self.problem = cached_problem(n_p, self.horizon_layers, mat, self.power_min_w, self.power_max_w, mpc.max_iter)
        self.bounds = Bounds(self.power_min_w, self.power_max_w, power_nominal_w, max_idt_s, no_dwell=not mpc.plan_dwell,
                             no_first_dwell=True)
        self.plan_idt = None  # the expected dwell [s] per plate layer the window replans (replan_dwell)
        if mpc.replan_dwell:
            planned = np.zeros(n_l)
            if self.plan_dwell_s is not None:
                planned[: min(n_l, len(self.plan_dwell_s))] = self.plan_dwell_s[:n_l]
            self.plan_idt = planned
        self._warm = None  # (layer, x, lam_x, lam_g) of the last successful solve
        self._padded = None  # the padded plate data (_geometry)
        self._coef = None  # (model key, first, stop, G, coefficients) of padded layers [first, stop) (_block)
        self._pad_coef = None  # G and coefficients of a padding column (_padding)
        self._init_decision_state()

    def _take_base(self, base: SwitchedController) -> None:
        """What the law reads of the controller it is a part of, and the fallback: its law."""
        self.parts, self.t_ref_k, self.feedforward = base.parts, base.t_ref_k, base.feedforward
        self.plan_dwell_s, self.buffer_layers = base.plan_dwell_s, base.params.buffer_layers
        self.power_min_w, self.power_max_w = base.power_min_w, base.power_max_w
        self.fallback = base.law  # the feedback law: heats when a solve fails or the model is far off

    def expected_idt_s(self, plan_idt_s: np.ndarray | None) -> np.ndarray | None:
        return self.plan_idt if self.mpc.replan_dwell else plan_idt_s

    def _init_decision_state(self) -> None:
        """What power and the decision's hooks carry from layer to layer, whatever the window's model."""
        self._solved_layer = -1
        self._power: dict[str, float] = {}
        self._stays_low: dict[str, bool] = {}
        self._fell_back = False
        self._fallback_parts: set[str] = set()
        self._prev = None  # (layer, {part: ilt [K]}, {part: power [W]}) of the last decision
        self._curve = None  # (layer, {part: (times [s], ILT [K])}) of the camera after the recoat
        self._idt = 0.0  # dwell of the last layer [s]
        self.bias = {p: 0.0 for p in self.parts}  # filtered model error per part [K]
        self._record: dict = {}
        self.last_timing: dict = {}
        self.name = "closed-loop-mpc" + ("-online" if self.estimator is not None else "")

    def _decision_state(self) -> dict:
        """:meth:`_init_decision_state`'s state for the journal (plain JSON)."""
        return {"horizon": self.horizon_layers, "prev": self._prev, "curve": self._curve, "idt_s": self._idt, "bias_k": self.bias,
                "stays_low": self._stays_low}

    def _restore_decision_state(self, m: dict) -> None:
        self._prev = None if m["prev"] is None else (int(m["prev"][0]), m["prev"][1], m["prev"][2])
        self._idt = float(m["idt_s"])
        c = m.get("curve")
        self._curve = None if c is None else (int(c[0]), {p: (list(t), list(v)) for p, (t, v) in c[1].items()})
        self.bias = {p: float(m["bias_k"].get(p, 0.0)) for p in self.parts}
        self._stays_low = {p: bool(v) for p, v in m.get("stays_low", {}).items()}

    # -- the model -------------------------------------------------------------------------

    def conductance_model(self) -> ConductanceModel:
        return self.estimator.model if self.estimator is not None else self.base_model

    def constants(self) -> ThermalConstants:
        """The thermal constants the window uses (the online model's absorptivity, if any)."""
        return self.estimator.constants() if self.estimator is not None else self.mat

    def _innovate(self, layer: int, ilt_k: dict[str, float | None]) -> None:
        """The pair (ILT of the layer before, ILT now) of every part: updates the estimate
        (online model), then the filtered one-step error of the (updated) model."""
        if self._prev is None or self._prev[0] != layer - 1:
            return
        prev_layer, prev_ilt, prev_power = self._prev
        j = prev_layer - 1
        pl = self.plate
        if j >= pl.area_m2.shape[1]:
            return
        for i, part in enumerate(self.parts):
            t0, t1 = prev_ilt.get(part), ilt_k.get(part)
            if not pl.active[i, j] or t0 is None or t1 is None:
                continue
            power = float(prev_power[part])
            # The estimator and the bias see the power at which the planning model responds as
            # the gain-corrected window does (the applied power without a correction): all three
            # read the same map; otherwise the estimator turns the gain's error into G.
            p_ref = float(self.feedforward[part][min(j, len(self.feedforward[part]) - 1)])
            if self.estimator is not None:
                area, te, other = float(pl.area_m2[i, j]), float(pl.exposure_s[i, j]), float(pl.other_laser_s[i, j])
                curve = self._curve[1].get(part) if self._curve and self._curve[0] == prev_layer else None
                if curve is not None and len(curve[0]) >= 2 and self.estimator.settings.cooling_curves:
                    # Exposure and recoat up to the first reading, then the wait's cooling curve.
                    self.estimator.update(t0, curve[1][0], area, self._model_power(i, j, power, p_ref), te, other, 0.0)
                    self.estimator.update_curve(curve[0], curve[1], area)
                else:
                    self.estimator.update(t0, t1, area, self._model_power(i, j, power, p_ref), te, other, self._idt)
            if self.mpc.bias_gain > 0:  # with the updated model
                pred = self._one_step(i, j, t0, self._model_power(i, j, power, p_ref), self._idt)
                self.bias[part] += self.mpc.bias_gain * ((t1 - pred) - self.bias[part])

    def _cell(self, i: int, j: int) -> LayerCoefficients:
        """The layer map's coefficients (no bias) of part i's plate layer index j, current model."""
        c = self._block(j, j + 1)[1]
        return c.map(lambda v: float(v[i, 0]))

    def _model_power(self, i: int, j: int, power_w: float, p_ref_w: float) -> float:
        """The power [W] at which the planning model's map of part i's layer index j equals the
        gain-corrected map (:meth:`_scaled`) at power_w [W]: p_ref + (gain' / gain) (power -
        p_ref), p_ref [W] the feed-forward. The map is affine in power, so this is exact;
        power_w itself when there is no correction."""
        if self.mpc.dc_gain_k_per_w is None:
            return power_w
        c = self._cell(i, j)
        new, _ = self._scaled(c.gain_k_per_w, c.offset_k, c.slope, p_ref_w)
        return float(p_ref_w + float(new) / c.gain_k_per_w * (power_w - p_ref_w))

    def _one_step(self, i: int, j: int, ilt_k: float, power_w: float, idt_s: float) -> float:
        """The planning model's map without bias: ILT_k+1 [K] of part i's layer index j from
        ILT_k [K] at power_w [W] (give :meth:`_model_power`'s power for the gain-corrected map)."""
        return float(next_ilt(self._cell(i, j), ilt_k, power_w, idt_s))

    # -- the window ------------------------------------------------------------------------

    def _geometry(self) -> PlateData:
        """The plate's data padded with H layers without a layer (no model in it yet)."""
        if self._padded is None:
            pl, n_p = self.plate, self.plate.area_m2.shape[0]
            pad = np.zeros((n_p, self.horizon_layers))

            def ext(v):
                return np.concatenate([v, pad], axis=1)

            self._padded = PlateData(
                area_m2=ext(pl.area_m2), exposure_s=ext(pl.exposure_s), other_laser_s=ext(pl.other_laser_s),
                g_w_per_k=ext(np.zeros_like(pl.area_m2)), active=ext(pl.active.astype(float)).astype(bool),
                t_ref_k=np.array([self.t_ref_k[p] for p in self.parts], float), ilt0_k=np.zeros(n_p),
                buffer_layers=0)
        return self._padded

    def _padding(self) -> tuple[np.ndarray, LayerCoefficients]:
        """G and the coefficients of one padding column (no layer), (n_parts, 1), computed once."""
        if self._pad_coef is None:
            geo = self._geometry()
            last = slice(geo.shape[1] - 1, geo.shape[1])
            one = PlateData(area_m2=geo.area_m2[:, last], exposure_s=geo.exposure_s[:, last],
                            other_laser_s=geo.other_laser_s[:, last], g_w_per_k=geo.g_w_per_k[:, last],
                            active=geo.active[:, last], t_ref_k=geo.t_ref_k, ilt0_k=geo.ilt0_k, buffer_layers=0)
            g = np.zeros_like(one.area_m2)  # what effective_g gives a cell without a layer does not matter
            self._pad_coef = (g, dataclasses.replace(one, g_w_per_k=g).coefficients(self.mat))
        return self._pad_coef

    def _block(self, start: int, stop: int) -> tuple[np.ndarray, LayerCoefficients]:
        """G [W/K] and the layer map's coefficients (no bias) of the padded plate layer indices
        [start, stop), for the current model. Computed for the whole plate once while the model
        stays as it is; with the online model (new parameters every layer) for H + 1 layers
        from ``start``, which covers the next layer's one-step prediction and window too."""
        model, mat = self.conductance_model(), self.constants()
        key = (*model.params.values(), mat.absorptivity)
        b = self._coef
        if b is None or b[0] != key or not (b[1] <= start and stop <= b[2]):
            geo = self._geometry()
            lo, hi = (0, geo.shape[1]) if self.estimator is None else (start, min(start + self.horizon_layers + 1, geo.shape[1]))
            hi = max(hi, stop)
            # Past the plate's last layer every cell is padding, whose coefficients do not
            # depend on the model: only the plate's own layers are computed.
            real = slice(lo, max(min(hi, self.plate.area_m2.shape[1]), lo))

            def cut(v):
                return v[:, real]

            part = PlateData(area_m2=cut(geo.area_m2), exposure_s=cut(geo.exposure_s),
                             other_laser_s=cut(geo.other_laser_s), g_w_per_k=cut(geo.g_w_per_k),
                             active=cut(geo.active), t_ref_k=geo.t_ref_k, ilt0_k=geo.ilt0_k, buffer_layers=0)
            g = effective_g(model, np.where(part.active, part.area_m2, 1e-6))
            c = dataclasses.replace(part, g_w_per_k=g).coefficients(mat)
            n_pad = hi - real.stop
            if n_pad:
                g_pad, c_pad = self._padding()
                g = np.concatenate([g, np.repeat(g_pad, n_pad, axis=1)], axis=1)
                c = LayerCoefficients(*(np.concatenate([v, np.repeat(w, n_pad, axis=1)], axis=1)
                                        for v, w in zip(c.arrays(), c_pad.arrays())))
            b = self._coef = (key, lo, hi, g, c)
        _, first, _, g, c = b
        w = slice(start - first, stop - first)
        return g[:, w], c.map(lambda v: v[:, w])

    def _window(self, layer: int, ilt0: np.ndarray) -> tuple[PlateData, LayerCoefficients]:
        """The NLP's data for the H plate layers from ``layer`` on, started from ilt0 [K]
        (n_parts,), and its layer coefficients (the plate's, sliced, with the bias added)."""
        geo = self._geometry()
        w = slice(layer - 1, layer - 1 + self.horizon_layers)
        g, c = self._block(w.start, w.stop)
        bias = np.array([self.bias[p] for p in self.parts], float)
        data = PlateData(area_m2=geo.area_m2[:, w], exposure_s=geo.exposure_s[:, w],
                         other_laser_s=geo.other_laser_s[:, w], g_w_per_k=g,
                         active=geo.active[:, w], t_ref_k=geo.t_ref_k, ilt0_k=ilt0, buffer_layers=0, bias_k=bias)
        act = data.active
        p_ref = np.stack([self._ff_window(p, layer) for p in self.parts])
        gain, offset = self._scaled(c.gain_k_per_w, c.offset_k, c.slope, p_ref, act)
        coef = LayerCoefficients(c.slope, np.where(act, offset + bias[:, None], 0.0), gain, c.t_inf_k, c.tau_s)
        return data, coef

    def _ff_window(self, part: str, layer: int) -> np.ndarray:
        """The feed-forward power [W] of the H layers from ``layer`` on (the last repeated)."""
        ff = np.asarray(self.feedforward[part], float)
        idx = np.minimum(np.arange(layer - 1, layer - 1 + self.horizon_layers), len(ff) - 1)
        return ff[idx]

    def _scaled(self, gain, offset, slope, p_ref_w, active=True):
        """The layer map's power gain [K/W] and offset [K] with the gain corrected to
        ``MpcParams.dc_gain_k_per_w`` (unchanged if None): gain' = dc_gain (1 - slope), slope [1]
        the map's d ILT_k+1 / d ILT_k, about the reference power p_ref_w [W] (the feed-forward):
        at p_ref_w the map is the planning model's, and a deviation dP from it moves the pre-dwell
        temperature by gain' dP. The window, the bias and the estimator all use this map (the
        last two through :meth:`_model_power`); arrays broadcast, ``active`` masks the cells
        without a layer (left as they are)."""
        if self.mpc.dc_gain_k_per_w is None:
            return gain, offset
        new = np.where(active, self.mpc.dc_gain_k_per_w * (1.0 - slope), gain)
        return new, offset + (gain - new) * p_ref_w

    def _shifted(self, layer: int):
        """The last solution and its multipliers moved to this layer's window (the tail
        repeated), or Nones (cold start) when there is none or it is a whole window old."""
        if self._warm is None:
            return None, None, None
        last, x, lam_x, lam_g = self._warm
        s = layer - last
        if s <= 0 or s >= self.horizon_layers - 1:
            return None, None, None
        n_p, h = self.plate.area_m2.shape[0], self.horizon_layers

        def shift(v, width):
            v = v.reshape(n_p, width) if v.ndim == 1 else v
            return np.concatenate([v[:, s:], np.repeat(v[:, -1:], s, axis=1)], axis=1)

        def split(v):
            u, d, xs = v[: n_p * h], v[n_p * h: n_p * h + h], v[n_p * h + h:]
            return np.concatenate([shift(u, h).ravel(), shift(d[None, :], h).ravel(), shift(xs, h - 1).ravel()])

        return split(x), split(lam_x), shift(lam_g, h - 1).ravel()

    def _solve(self, layer: int, states: dict[str, PartState]) -> None:
        """Solve this layer's window once (for all parts, from their ``states``); set _power or _fell_back."""
        t0 = time.perf_counter()
        self._solved_layer = layer
        self._power, self._fell_back = {}, True
        ilt0 = np.array([states[p].history[-1] if states[p].history else self.t_ref_k[p] for p in self.parts], float)
        data, coef = self._window(layer, ilt0)
        x0, lam_x, lam_g = self._shifted(layer)
        status, solve_s, iters, cold_retry, solver = "exception", 0.0, -1, False, "ipopt"
        try:
            sol = self.problem.solve(data, self.bounds, self.mpc.weights, x0=x0, lam_x0=lam_x, lam_g0=lam_g,
                                     time_limit_s=self.mpc.budget_s, profile="mpc", coefficients=coef,
                                     newton=self.mpc.newton)
            solve_s, iters, solver = sol.solve_s, sol.iterations, sol.solver
            left = self.mpc.budget_s - (time.perf_counter() - t0)
            if x0 is not None and not (sol.success or sol.status in _OK) and left > 0:
                # An interior-point warm start can stall when the data moved (a new bias, a
                # switch); the model's own rule is a start that rarely takes more than 10
                # iterations, so the rest of the budget goes to a cold solve.
                cold_retry = True
                sol = self.problem.solve(data, self.bounds, self.mpc.weights, time_limit_s=left, coefficients=coef)
                solve_s, iters = solve_s + sol.solve_s, iters + sol.iterations
            status = sol.status + (" (warm start failed, cold)" if cold_retry else "")
            total = time.perf_counter() - t0
            if (sol.success or sol.status in _OK) and total <= self.mpc.budget_s:
                self._power = {p: float(sol.power_w[i, 0]) for i, p in enumerate(self.parts)}
                # Whether the plan dwells after this layer (the plate's dwell: every part; see
                # power); a one-layer window has no next layer to tell
                nxt_dwell = float(sol.idt_s[1]) if sol.idt_s.size > 1 else math.inf
                self._stays_low = {p: nxt_dwell > _PLAN_DWELL_S for p in self.parts}
                self._fell_back = False
                self._warm = (layer, sol.x, sol.lam_x, sol.lam_g)
                if self.mpc.replan_dwell:
                    n = min(self.horizon_layers, len(self.plan_idt) - (layer - 1))
                    self.plan_idt[layer - 1: layer - 1 + n] = sol.idt_s[:n]
            else:
                self._warm = None  # a stale start would only get staler
                if total > self.mpc.budget_s:
                    status = f"late ({1000 * total:.0f} ms > budget {1000 * self.mpc.budget_s:.0f} ms): {status}"
        except Exception as exc:  # a failed solve must never stop the build: the law takes over
            self._warm = None
            status = f"exception: {str(exc).splitlines()[0][:100]}"
        total = time.perf_counter() - t0
        self.last_timing = {"solve_s": solve_s, "total_s": total, "iterations": iters, "status": status,
                            "warm": x0 is not None, "solver": solver}
        self._record["mpc"] = {"status": status, "solver": solver, "solve_ms": round(1000 * solve_s, 3),
                               "total_ms": round(1000 * total, 3), "iterations": iters,
                               "fallback": self._fell_back, "warm": x0 is not None, "cold_retry": cold_retry}

    # -- the law ------------------------------------------------------------------------------

    def power(self, part: str, layer: int, states: dict[str, PartState]) -> tuple[float, float]:
        if self._solved_layer != layer:
            self._solve(layer, states)
        if self._fell_back or part not in self._power:
            self._fallback_parts.add(part)
            return self.fallback.power(part, layer, states)
        if self.mpc.max_offset_k is not None and abs(self.bias[part]) > self.mpc.max_offset_k:
            self._record.setdefault("law", []).append(part)  # not a fallback: the solve was fine
            return self.fallback.power(part, layer, states)
        ff = float(self.feedforward[part][layer - 1])
        power = float(np.clip(self._power[part], self.power_min_w, self.power_max_w))
        hist, ref, last = states[part].history, self.t_ref_k[part], states[part].power_w
        # An interior point stops a hair inside its bounds: snap, or Algorithm 1 would not see
        # P_low (no switch to cooling) and every layer at P_high would cost the machine's pause.
        if power <= self.power_min_w + WINDOW_TOL_W:
            # P_low switches Algorithm 1 to cooling (see MpcParams.keep_heating)
            hot = not hist or hist[-1] > ref + self.mpc.keep_heating_margin_k
            cool = not self.mpc.keep_heating or (self._stays_low.get(part, True) and hot)
            power = self.power_min_w if cool else self.power_min_w + 2 * WINDOW_TOL_W
        elif power >= self.power_max_w - WINDOW_TOL_W:
            power = self.power_max_w
        if (last is not None and last >= self.power_max_w - 1e-9 and power < self.power_max_w and hist
                and ref * (1.0 - self.mpc.keep_high_within_rel) < hist[-1] < ref):
            power = self.power_max_w
        if last is not None and self.mpc.power_filter_gain < 1 and self.power_min_w < power < self.power_max_w:
            # (clipped above P_low: only the window's own P_low is Algorithm 1's switch)
            power = float(np.clip(last + self.mpc.power_filter_gain * (power - last), self.power_min_w + 2 * WINDOW_TOL_W,
                                  self.power_max_w))
        return power, power - ff  # the feedback law continues from here should a later layer fall back

    def begin(self, layer: int, ilt_k: dict[str, float | None]) -> None:
        self._record = {}
        self._innovate(layer, ilt_k)
        self._fallback_parts = set()

    def end(self, layer: int, ilt_k: dict[str, float | None], decision: Decision) -> None:
        for part in self._fallback_parts:
            if decision.mode.get(part) == HEATING:
                decision.fallback[part] = True
        if self._fallback_parts and "mpc" in self._record:
            decision.notes.append(f"MPC fell back to the feedback law ({self._record['mpc']['status']})")
        if self.estimator is not None:
            self._record["model"] = self.estimator.params()
            held = self.estimator.bound_warning()
            if held:
                decision.notes.append(held)
        if self.mpc.bias_gain > 0:
            self._record["bias_k"] = dict(self.bias)
        decision.record = {**(decision.record or {}), **self._record}  # (the feed-forward's, with a plan)
        self._prev = (layer, {p: ilt_k.get(p) for p in self.parts}, dict(decision.power_w))

    def observe_dwell(self, layer: int, idt_s: float) -> None:
        self._idt = float(idt_s)  # run_layers reports the dwell of every waiting layer here

    def observe_curve(self, layer: int, readings: dict[str, tuple[list, list]]) -> None:
        """The camera's readings of this layer after its recoat, per part: (times [s], ILT [K]),
        the first right after the recoat, the rest while cooling mode waited. Kept for the
        online model's update at the next layer (:meth:`_innovate`)."""
        if self.estimator is not None:
            self._curve = (layer, {p: (list(map(float, t)), list(map(float, v))) for p, (t, v) in readings.items()})

    def observe(self, layer: int, decision: Decision) -> None:
        if not decision.wait_for_t_ref:
            self._idt = float(decision.idt_s)

    def state(self) -> dict:
        """{"mpc": the window's state, "estimator": the online model's (if any)}, beside the
        controller's "parts" in the journal's policy state."""
        out = {"mpc": {**self._decision_state(),
                       "warm": None if self._warm is None else [self._warm[0]] + [v.tolist() for v in self._warm[1:]],
                       "plan_idt_s": None if not self.mpc.replan_dwell else self.plan_idt.tolist()}}
        if self.estimator is not None:
            out["estimator"] = self.estimator.state()
        return out

    def restore(self, state: dict) -> None:
        m = state["mpc"]
        self._restore_decision_state(m)
        w = m["warm"]
        self._warm = None if w is None else (int(w[0]), *(np.asarray(v, float) for v in w[1:]))
        if self.mpc.replan_dwell and m.get("plan_idt_s") is not None:
            self.plan_idt = np.asarray(m["plan_idt_s"], float)
        if self.estimator is not None and "estimator" in state:
            self.estimator.restore(state["estimator"])
