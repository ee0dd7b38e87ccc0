"""The predictive heating mode on the layer-stack model (issue 14: one physics in every stage).

Algorithm 1's switching is the switched controller's, whose heating law this is, and the
shaping of the window's power (snapping at the bounds, keep-heating, the power filter, P_high
kept just below T_ref, the feedback law while the model is far off) is
:class:`planner.runtime.mpc.MpcLaw`'s; what differs is the model the window predicts with:

* The build's state: every part's stack nodes (:class:`planner.thermal.stack.PlateStepper`)
  follow the build with what was applied (each layer's powers, the machine's power-change pause,
  the dwell the machine waited), the same simulation the plan was made with.
* Offset-free: the difference between each measured ILT and the state's top node, low-pass
  filtered (``bias_k``), is added to the window's ILTs, as the lumped MPC adds its one-step error.
* The window (:mod:`planner.ocp.stackwindow`): the next H layers' powers as a bounded least
  squares on the plan's own objective, with the later layers' dwells the plan's (the stack
  along the plan's trajectory); ``stays_low`` is whether the plan dwells after the next layer.
  Layers that no power can bring into the 1 % band are not tracked (they would only make the
  window overheat the layers before them), and a held power, which spares the machine's
  pause, is weighed against a changed one.
* Online model (``--online-model``): the stack's parameters refitted on the build's own readings
  every few dozen layers (:mod:`planner.runtime.stackrefit`); the state is then simulated again
  from layer 1 with the new parameters, and the window's maps rebuilt.

Per-layer record (``policy_layers``): ``mpc`` (status, solver ``projected-newton``, solve and total ms,
fallback, projected Newton iterations, ``held``: the parts whose window kept the last
power), ``bias_k``, ``ilt_model_k`` (the state's top node per part before the layer) and,
with the online model, ``model`` (the parameters) and ``refit`` on the layers it ran.
"""

from __future__ import annotations

import math
import time

import numpy as np

from planner.ocp.stackproblem import StackPlate
from planner.ocp.stackwindow import WindowMaps, solve_window_pair, window_maps
from planner.runtime.controller import PartState, SwitchedController, feedforward_at
from planner.runtime.mpc import _PLAN_DWELL_S, MpcLaw, MpcParams, window_layers
from planner.runtime.policy import Decision
from planner.runtime.stackrefit import PlateHistory, StackRefit
from planner.thermal import stack as st
from planner.tracking import WITHIN_REL


class StackMpcLaw(MpcLaw):
    """Algorithm 1's heating law as a receding-horizon window on the stack model."""

    window = "stack"

    def __init__(self, base: SwitchedController, *, plate: StackPlate, stacks: list[st.PartStack], mat,
                 stack_model: st.StackModel, mpc: MpcParams = MpcParams(), max_idt_s: float = 600.0,
                 refit: StackRefit | None = None):
        self._take_base(base)
        self.sp = plate
        self._stacks = stacks  # the parts' geometry, plate order (the systems again for new parameters)
        self._mat = mat
        self.stack_model = stack_model
        self.mpc = mpc
        self.estimator = refit
        self.max_idt_s = max_idt_s
        n_p, n_l = plate.shape
        self.horizon_layers = window_layers(mpc.horizon, n_l - self.buffer_layers, least=1)
        self.stepper = st.PlateStepper(plate.systems, plate.recoat_s, n_l)
        self.history = PlateHistory.empty(plate.exposure_s.T.copy(), plate.other_laser_s.T.copy())
        self.pauses = np.zeros(n_l)  # the machine's pause before each plate layer [s] (applied)
        self._maps: list[WindowMaps] = []
        self._ahead_idt = np.zeros(n_l)
        self._build_maps()
        self._warm: dict[str, tuple[int, np.ndarray]] = {}  # part -> (layer, the window's powers [W])
        self._init_decision_state()

    # -- the model -------------------------------------------------------------------------

    def _feedforward(self) -> np.ndarray:
        n_p, n_l = self.sp.shape
        out = np.empty((n_p, n_l))
        for i, p in enumerate(self.parts):
            ff = np.asarray(self.feedforward[p], float)
            out[i] = ff[np.minimum(np.arange(n_l), len(ff) - 1)]
        return out

    def _build_maps(self) -> None:
        """The window's maps along the plan's trajectory (the nominal schedule's cooling mode
        without a plan), for the model in use."""
        sp = self.sp
        n_p, n_l = sp.shape
        ff = self._feedforward()
        if self.plan_dwell_s is not None:
            idt = np.zeros(n_l)
            k = min(n_l, len(self.plan_dwell_s))
            idt[:k] = self.plan_dwell_s[:k]
            ref = sp.simulate(ff, idt_s=idt)
        else:
            ref = sp.simulate(ff, t_ref=True, max_idt_s=self.max_idt_s)
        self._ahead_idt = np.asarray(ref.idt_s, float)
        off = sp.other_laser_s + sp.recoat_s
        self._maps = [window_maps(sys_, ref, j, sp.exposure_s[j], off[j], self._ahead_idt, sp.controller_pause_s,
                                  self.horizon_layers)
                      for j, sys_ in enumerate(sp.systems)]

    def _set_model(self, model: st.StackModel) -> None:
        """Use new parameters: the systems, the build's state again from layer 1, the maps."""
        from dataclasses import replace

        self.stack_model = model
        self.sp = replace(self.sp, systems=[st.stack_system(stk, model.params, self._mat, model.layout)
                                            for stk in self._stacks])
        done = self.stepper.layer
        stepper = st.PlateStepper(self.sp.systems, self.sp.recoat_s, self.sp.shape[1])
        for i in range(done):
            stepper.expose(self.history.power_w[i], self.history.exposure_s[i], self.history.other_laser_s[i],
                           self.sp.active[:, i], float(self.pauses[i]))
            stepper.dwell(float(self.history.idt_s[i]))
        self.stepper = stepper
        self._build_maps()

    def _advance(self, layer: int) -> None:
        """Step the build's state through the layer before ``layer`` with what was applied."""
        if self._prev is None or self._prev[0] != layer - 1 or self.stepper.layer != layer - 2:
            return
        i = layer - 2
        powers = np.array([float(self._prev[2][p]) for p in self.parts])
        self.history.power_w[i] = powers
        self.history.idt_s[i] = self._idt
        before = self.history.power_w[i - 1] if i > 0 else powers
        act = self.sp.active[:, i]
        prev_act = self.sp.active[:, i - 1] if i > 0 else act
        changed = i > 0 and bool(np.any(act & prev_act & (np.abs(powers - before) > 1e-9)))
        self.pauses[i] = self.sp.controller_pause_s if changed else 0.0
        self.stepper.expose(powers, self.history.exposure_s[i], self.history.other_laser_s[i], act, float(self.pauses[i]))
        self.stepper.dwell(self._idt)

    def _innovate(self, layer: int, ilt_k: dict[str, float | None]) -> None:
        """The build's state through the last layer, then the filtered difference of every
        measured ILT to it; with the online model, the readings kept and the refit when due."""
        self._advance(layer)
        i = layer - 1
        if i >= self.sp.shape[1]:
            return
        for j, part in enumerate(self.parts):
            y = ilt_k.get(part)
            if y is not None and math.isfinite(y) and self.sp.active[j, i]:
                self.history.ilt_k[i, j] = float(y)
        if self._curve is not None and self._curve[0] == layer - 1 and i >= 1:
            for j, part in enumerate(self.parts):
                c = self._curve[1].get(part)
                if c is not None and len(c[1]) >= 2:  # the first reading after the recoat, before the wait
                    self.history.pre_idt_k[i - 1, j] = float(c[1][0])
        model_ilt = {}
        for j, part in enumerate(self.parts):
            if not self.sp.active[j, i]:
                continue
            pred = float(self.stepper.states_k[j][0])
            model_ilt[part] = round(pred, 3)
            y = ilt_k.get(part)
            if y is not None and self.mpc.bias_gain > 0 and layer >= 2:
                self.bias[part] += self.mpc.bias_gain * ((float(y) - pred) - self.bias[part])
        self._record["ilt_model_k"] = model_ilt
        if self.estimator is not None:
            measured = int(np.isfinite(self.history.ilt_k[:i]).any(axis=1).sum())
            if self.estimator.due(layer, measured):
                t0 = time.perf_counter()
                changed = self.estimator.refit(layer, self.history, self.stepper.fused_at_s, self.pauses)
                if changed:
                    self._set_model(self.estimator.model)
                self._record["refit"] = {**self.estimator.last_fit, "changed": changed,
                                         "ms": round(1000 * (time.perf_counter() - t0), 1)}

    # -- the window ------------------------------------------------------------------------

    def _solve(self, layer: int, states: dict[str, PartState]) -> None:
        """This layer's window for every part with a layer (from their ``states``); set _power or _fell_back."""
        t0 = time.perf_counter()
        self._solved_layer = layer
        self._power, self._fell_back = {}, True
        i = layer - 1
        solve_s, status, ok, iters, held = 0.0, "no part to solve", True, 0, {}
        warm = any(w[0] == layer - 1 for w in self._warm.values())
        try:
            for j, part in enumerate(self.parts):
                n_own = len(self.sp.systems[j])
                if i >= n_own or not self.sp.active[j, i]:
                    continue
                h = min(self.horizon_layers, n_own - i)
                tracked = i + 1 + np.arange(h) < n_own
                if not tracked.any():  # the part's last layer: nothing after it to hold
                    self._power[part] = feedforward_at(self.feedforward[part], layer)
                    continue
                last = states[part].power_w
                last = feedforward_at(self.feedforward[part], layer) if last is None else float(last)
                args = (self._maps[j], i, h, self.stepper.states_k[j], float(self.t_ref_k[part]), float(self.bias[part]),
                        last, self.sp.exposure_s[j, i:i + h], self.power_min_w, self.power_max_w, self.mpc.weights, tracked,
                        self._warm_start(part, layer, h), False, WITHIN_REL)
                # A changed power costs the machine's pause before the exposure, a held one does not:
                # both are solved, the better taken.
                change, hold = solve_window_pair(*args[:-2], band_rel=WITHIN_REL)
                sol = hold if hold.success and not hold.objective > change.objective else change
                held[part] = sol is hold
                self._warm[part] = (layer, sol.power_w)
                solve_s += change.solve_s + hold.solve_s
                iters = max(iters, change.iterations, hold.iterations)
                status = sol.status
                ok = ok and sol.success
                self._power[part] = float(sol.power_w[0])
                nxt = self._ahead_idt[i + 1] if i + 1 < len(self._ahead_idt) else math.inf
                self._stays_low[part] = bool(nxt > _PLAN_DWELL_S)
        except Exception as exc:  # a failed solve must never stop the build: the law takes over
            ok, status = False, f"exception: {str(exc).splitlines()[0][:100]}"
        total = time.perf_counter() - t0
        if ok and total <= self.mpc.budget_s:
            self._fell_back = False
        else:
            self._power = {}
            if ok:
                status = f"late ({1000 * total:.0f} ms > budget {1000 * self.mpc.budget_s:.0f} ms): {status}"
        self.last_timing = {"solve_s": solve_s, "total_s": total, "iterations": iters, "status": status, "warm": warm,
                            "solver": "projected-newton"}
        self._record["mpc"] = {"status": status, "solver": "projected-newton", "solve_ms": round(1000 * solve_s, 3),
                               "total_ms": round(1000 * total, 3), "iterations": iters, "fallback": self._fell_back,
                               "warm": warm, "cold_retry": False, "held": held}

    def _warm_start(self, part: str, layer: int, h: int):
        """The last layer's window shifted to this one (its last power repeated), or None."""
        w = self._warm.get(part)
        if w is None or w[0] != layer - 1 or len(w[1]) < 2:
            return None
        p = w[1][1:]
        return np.concatenate([p, np.repeat(p[-1:], h - len(p))])[:h] if h > len(p) else p[:h]

    def observe(self, layer: int, decision: Decision) -> None:
        # The build's state follows what was built: the run may have replaced this policy's
        # powers (the plan's, while the camera was lost: planner.runtime.blind).
        if self._prev is not None and self._prev[0] == layer:
            self._prev = (layer, self._prev[1], {p: float(decision.power_w[p]) for p in self.parts})
        super().observe(layer, decision)

    # -- resume ------------------------------------------------------------------------------

    def state(self) -> dict:
        out = {"mpc": {"model": "stack", **self._decision_state(), "stepper": self.stepper.to_json_dict(),
                       "history": self.history.to_json_dict(self.stepper.layer + 1),
                       "pauses_s": self.pauses[: self.stepper.layer].tolist(),
                       "warm": {p: [k, w.tolist()] for p, (k, w) in self._warm.items()}}}
        if self.estimator is not None:
            out["estimator"] = self.estimator.state()
        return out

    def restore(self, state: dict) -> None:
        m = state["mpc"]
        self._restore_decision_state(m)
        self.history.restore(m["history"])
        self.pauses[:] = 0.0
        self.pauses[: len(m["pauses_s"])] = m["pauses_s"]
        self._warm = {p: (int(k), np.asarray(w, float)) for p, (k, w) in m.get("warm", {}).items()}
        if self.estimator is not None and "estimator" in state:
            self.estimator.restore(state["estimator"])
            self._set_model(self.estimator.model)
        self.stepper.restore(m["stepper"])


def stack_mpc_law(cfg, params: MpcParams, mf, table, plate, other_laser_s, online: bool,
                  base: SwitchedController) -> StackMpcLaw:
    """The heating law of `planner run --closed-loop --mpc` with a stack model (``mf``, a
    ModelFile): the plate as the optimize stage arranges it (``plate``, its ``other_laser_s``
    (P, N) [s]), for the switched controller ``base``."""
    parts = list(base.parts)
    stacks = [st.PartStack.from_table(table, p) for p in parts]
    systems = [st.stack_system(s, mf.stack.params, mf.constants, mf.stack.layout) for s in stacks]
    sp = StackPlate(systems, plate.exposure_s, other_laser_s, plate.active,
                    np.array([base.t_ref_k[p] for p in parts], float), base.params.buffer_layers, mf.constants.recoat_s,
                    cfg.machine.controller_pause_s)
    refit = StackRefit(mf.stack, mf.constants, stacks, parts) if online else None
    return StackMpcLaw(base, plate=sp, stacks=stacks, mat=mf.constants, stack_model=mf.stack, mpc=params,
                       max_idt_s=cfg.machine.max_idt_s, refit=refit)
