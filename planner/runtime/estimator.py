"""Online update of the conductance model during a build (issue 8, "Online model update"):
:class:`ConductanceEstimator`, a recursive least squares with forgetting on the parameters of
G(A), fed every measured ILT pair (and a cooling layer's readings while it waits), kept inside
a physical box, its state plain JSON for the journal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel
from planner.thermal.inverse import g_from_ilt_pair
from planner.thermal.model import layer_map, off_time_s, phase_end

A_REF_M2 = 1e-4  # 100 mm^2: scales alpha so that both parameters are W/K of the same order
# Relative step of the finite difference for dT/dG; the map is smooth (exponentials) in G.
_DG_REL = 1e-4
_DETA = 1e-3  # step in eta (the map is linear in it: any step is exact)


def _g_and_steps(g: float) -> tuple[np.ndarray, float]:
    """[g, g - dG, g + dG] (kept >= 0) and the span 2 dG [W/K]: one kernel call evaluates the
    map at g and its central difference in G."""
    dg = max(abs(g) * _DG_REL, 1e-8)
    lo = max(g - dg, 0.0)
    hi = lo + 2 * dg
    return np.array([g, lo, hi]), hi - lo


@dataclass(frozen=True)
class EstimatorParams:
    forgetting: float = 0.98  # lambda: memory of ~1 / (1 - lambda) = 50 layers
    method: str = "residual"  # "residual" or "g" (see ConductanceEstimator)
    noise_k: float = 1.5  # camera accuracy [K] (docs/domain.md, "The camera"): the measurement's scale
    prior_rel: float = 0.5  # initial standard deviation of each parameter, relative to |G| at A_REF
    # Box on the parameters [W/K, W m^2/K]: G of a few mm^2 to a few cm^2 of steel on steel is
    # 1e-4 .. 1e-1 W/K (the default model: 4.5e-3 at large areas).
    gamma_box: tuple[float, float] = (0.0, 0.1)
    alpha_box: tuple[float, float] = (-1e-5, 1e-5)
    beta_box: tuple[float, float] = (0.0, 0.1)
    kappa_box: tuple[float, float] = (0.0, 1000.0)  # W/(m^2 K), the linear model's area term
    min_area_m2: float = 1e-7  # layers below this (a 0.3 mm neck) say nothing reliable
    absorptivity: bool = False  # also estimate the absorbed fraction eta (residual method only)
    # Cooling-mode layers: the camera's readings during the wait are a cooling curve
    # (update_curve); the layer's pair then ends at its first reading, after the recoat.
    cooling_curves: bool = True
    eta_box: tuple[float, float] = (0.05, 1.0)


class ConductanceEstimator:
    """RLS with forgetting on the conductance model; :meth:`update` once per measured layer.

    Every layer k with a measured pair (ILT_k, ILT_k+1), the known power, exposure, laser-off time
    and dwell says something about G_k (docs/domain.md, "The planning model"). The model G(A) = alpha / A +
    beta (or G = gamma) is linear in its parameters, so a recursive least squares with exponential
    forgetting tracks them layer by layer:

        theta = (alpha / A_REF, beta)        phi_k = (A_REF / A_k, 1)      G_k = phi_k . theta
        linear: theta = (beta, kappa A_REF), phi_k = (1, A_k / A_REF)

    Two measurement equations, chosen by ``method``:

    * ``"residual"`` (default): the one-step ILT residual, linearised about the current estimate,
      y_k = ILT_k+1 - layer_map(..., G(theta)) = (dT_k+1/dG) phi_k . (theta_true - theta). The
      error is in kelvin, where the camera's noise is (about) the same on every layer; a layer
      whose ILT hardly depends on G (a large, slow element) gets a small regressor and so little
      weight, as it should.
    * ``"g"``: the inverse-identified G_k itself (:func:`planner.thermal.inverse.g_from_ilt_pair`),
      y_k = G_k = phi_k . theta. Simple, but 1 K of noise on a slow layer is a large error in G.

    Cooling curves (``cooling_curves``, on; residual method): in a cooling-mode layer the camera
    reads the part every cycle while it waits for T_ref, with the laser off. Those readings are a
    measured cooling curve, T(t) = T_inf + (T_0 - T_inf) exp(-t / tau) with T_inf and tau set by G
    (the model's off phase), and :meth:`ConductanceEstimator.update_curve` makes each reading after
    the first one more residual update, predicted from the reading before. The layer's pair then
    ends at its first reading (right after the recoat, before the wait), so that no reading is used
    twice. A layer without a wait has one reading, and its pair is the whole layer as before.

    With ``absorptivity`` (off by default; residual method only) the absorbed fraction eta of the
    laser power is a third parameter: the layer map is linear in eta, and a lumped element fitted at
    one dwell overstates the ILT's response to power (on the virtual machine about four times the
    identified heating model's: docs/control-study.md, "Why the MPC is not better here", 1.),
    which no conductance can correct. Power varies in heating mode and the dwell in cooling mode, which separates eta
    from G; its box keeps it in (0.05, 1]. It converges on data of the model itself
    (tests/test_estimator.py), but on the virtual machine, whose heat goes deeper than one
    element, the buffer layers (constant power) drive it to its floor and the MPC tracked worse
    with it (docs/control-study.md, "Why the MPC is not better here", 3.), hence off.

    With the MPC's gain correction (``MpcParams.dc_gain_k_per_w``, on with ``--online-model``) the
    estimator is given, as ``power_w``, the power at which the planning model's map responds as the
    corrected window does, so that the power gain's error is not read as a change of G
    (docs/control-study.md, "Gain correction").

    Bounds keep it physical: the parameters are projected on a box after every update, and onto
    G >= 0 over the areas seen so far (the planner floors G at 0 anyway, :func:`effective_g`).
    The state (theta, P, counters, the areas seen) is plain JSON for the journal and resume.
    """

    def __init__(self, model: ConductanceModel, mat: ThermalConstants, params: EstimatorParams = EstimatorParams()):
        if params.method not in ("residual", "g"):
            raise ValueError(f"estimator method {params.method!r}: expected 'residual' or 'g'")
        self.kind = model.kind
        self.mat = mat
        self.settings = params
        self.prior = model
        self.estimates_eta = params.absorptivity and params.method == "residual"
        self.theta = self._theta_of(model)
        g_ref = max(float(np.maximum(model.g_w_per_k(A_REF_M2), 0.0)), 1e-4)
        self.prior_var = np.full(self.theta.size, (params.prior_rel * g_ref) ** 2)
        if self.estimates_eta:
            self.theta = np.append(self.theta, mat.absorptivity)
            self.prior_var = np.append(self.prior_var, (params.prior_rel * mat.absorptivity) ** 2)
        self.cov = np.diag(self.prior_var)
        self.updates = 0
        self.curve_updates = 0  # residuals of cooling curves used (update_curve)
        self.skipped = 0
        self.area_seen = [math.inf, 0.0]  # smallest and largest area used [m^2]
        self.on_bound: dict[str, int] = {}  # parameter -> used layers in a row it ended on its box
        self._project()

    # -- parameters ------------------------------------------------------------------------

    def _theta_of(self, model: ConductanceModel) -> np.ndarray:
        if self.kind == "constant":
            return np.array([model.gamma], dtype=float)
        if self.kind == "linear":
            return np.array([model.beta, model.kappa * A_REF_M2], dtype=float)
        return np.array([model.alpha / A_REF_M2, model.beta], dtype=float)

    def _phi(self, area_m2: float) -> np.ndarray:
        if self.kind == "constant":
            return np.array([1.0])
        if self.kind == "linear":
            return np.array([1.0, area_m2 / A_REF_M2])
        return np.array([A_REF_M2 / area_m2, 1.0])

    @property
    def n_g(self) -> int:
        """How many of the parameters are the conductance model's (the rest: eta)."""
        return 1 if self.kind == "constant" else 2

    @property
    def absorptivity(self) -> float:
        """The estimated absorbed fraction of the laser power (the constant's without it)."""
        return float(self.theta[-1]) if self.estimates_eta else self.mat.absorptivity

    def constants(self) -> ThermalConstants:
        """The thermal constants with the estimated absorptivity."""
        return replace(self.mat, absorptivity=self.absorptivity) if self.estimates_eta else self.mat

    @property
    def model(self) -> ConductanceModel:
        """The current estimate as a conductance model."""
        if self.kind == "constant":
            return ConductanceModel.constant(float(self.theta[0]))
        if self.kind == "linear":
            return ConductanceModel.linear(float(self.theta[0]), float(self.theta[1] / A_REF_M2))
        return ConductanceModel.area(float(self.theta[0] * A_REF_M2), float(self.theta[1]))

    def params(self) -> dict[str, float]:
        """The model's parameters (SI) and, if estimated, the absorptivity [1]."""
        out = dict(self.model.params)
        if self.estimates_eta:
            out["absorptivity"] = self.absorptivity
        return out

    def _project(self) -> None:
        if self.estimates_eta:
            self.theta[-1] = float(np.clip(self.theta[-1], *self.settings.eta_box))
        if self.kind == "constant":
            self.theta[0] = float(np.clip(self.theta[0], *self.settings.gamma_box))
            return
        if self.kind == "linear":  # beta >= 0 and kappa >= 0 keep G >= 0 at every area
            self.theta[0] = float(np.clip(self.theta[0], *self.settings.beta_box))
            self.theta[1] = float(np.clip(self.theta[1], *(v * A_REF_M2 for v in self.settings.kappa_box)))
            return
        lo_a, hi_a = (v / A_REF_M2 for v in self.settings.alpha_box)
        self.theta[0] = float(np.clip(self.theta[0], lo_a, hi_a))
        self.theta[1] = float(np.clip(self.theta[1], *self.settings.beta_box))
        a_min = self.area_seen[0]
        if math.isfinite(a_min):
            # G(a_min) = theta0 A_REF / a_min + theta1 >= 0 (alpha < 0 is the binding case)
            self.theta[0] = max(self.theta[0], -self.theta[1] * a_min / A_REF_M2)

    # -- the update ------------------------------------------------------------------------

    def update(self, ilt_k: float | None, ilt_next_k: float | None, area_m2: float, power_w: float,
               exposure_s: float, other_laser_s: float, idt_s: float) -> bool:
        """One layer's measured pair (ILT before its exposure and before the next layer's [K])
        with its area [m^2], power [W], own exposure [s], other laser time [s] and dwell [s].
        Returns whether it was used (pairs with a missing reading or a tiny area are not)."""
        if (ilt_k is None or ilt_next_k is None or not math.isfinite(ilt_k) or not math.isfinite(ilt_next_k)
                or not area_m2 > self.settings.min_area_m2):
            self.skipped += 1
            return False
        off = off_time_s(idt_s, self.mat, other_laser_s)
        phi = self._phi(area_m2)
        if self.settings.method == "g":
            ident = g_from_ilt_pair(ilt_k, ilt_next_k, area_m2, power_w, exposure_s, off, self.mat)
            g = float(ident.g_w_per_k)
            if not math.isfinite(g) or bool(ident.ambiguous):
                self.skipped += 1
                return False
            y, h = g, phi
            # Noise in G: the camera's noise through the map's slope in G.
            g_now = max(float(phi @ self.theta), 1e-6)
            dtdg = self._dtdg(ilt_k, area_m2, power_w, exposure_s, off, g_now, self.mat)
            r = (self.settings.noise_k / max(abs(dtdg), 1e-9)) ** 2
        else:
            mat = self.constants()
            g_now = max(float(phi @ self.theta[: self.n_g]), 0.0)
            t_hat, dtdg = self._map_and_slope(ilt_k, area_m2, power_w, exposure_s, off, g_now, mat)
            # y = ILT_next - T_hat + h . theta_now  =  h . theta  (linearised about theta_now)
            h = dtdg * phi
            if self.estimates_eta:
                # the map is linear in eta: the difference quotient is its derivative
                eta = self.absorptivity
                t1 = float(layer_map(ilt_k, area_m2, power_w, exposure_s, off, g_now,
                                     replace(mat, absorptivity=eta + _DETA)))
                h = np.append(h, (t1 - t_hat) / _DETA)
            y = ilt_next_k - t_hat + h @ self.theta
            r = self.settings.noise_k ** 2
        self._rls(h, y, r, self.settings.forgetting)
        self._settle(area_m2)
        self.updates += 1
        self._count_bounds()
        return True

    def _boxes(self) -> dict[str, tuple[float, float, float, str]]:
        """Each parameter's value, box and unit, in the model's SI units."""
        if self.kind == "constant":
            out = {"gamma": (self.theta[0], *self.settings.gamma_box, "W/K")}
        elif self.kind == "linear":
            out = {"beta": (self.theta[0], *self.settings.beta_box, "W/K"),
                   "kappa": (self.theta[1] / A_REF_M2, *self.settings.kappa_box, "W/(m^2 K)")}
        else:
            out = {"alpha": (self.theta[0] * A_REF_M2, *self.settings.alpha_box, "W m^2/K"),
                   "beta": (self.theta[1], *self.settings.beta_box, "W/K")}
        if self.estimates_eta:
            out["absorptivity"] = (self.theta[-1], *self.settings.eta_box, "1")
        return out

    def _count_bounds(self) -> None:
        for name, (v, lo, hi, _) in self._boxes().items():
            tol = 1e-9 * max(abs(lo), abs(hi), 1e-12)
            at = abs(v - lo) <= tol or abs(v - hi) <= tol
            self.on_bound[name] = self.on_bound.get(name, 0) + 1 if at else 0

    def bound_warning(self, layers: int = 10) -> str | None:
        """A warning when a parameter has just sat on its box for more than ``layers`` used layers in
        a row (once per stay: at layers + 1); None otherwise."""
        for name, n in self.on_bound.items():
            if n == layers + 1:
                v, lo, hi, unit = self._boxes()[name]
                end = "lower" if abs(v - lo) <= abs(v - hi) else "upper"
                return (f"online model: {name} = {v:.4g} {unit} has sat on its {end} bound for {n} layers: the "
                        "estimate is held by its box, not by the data (the model cannot follow this part)")
        return None

    def _rls(self, h: np.ndarray, y: float, r: float, lam: float = 1.0) -> None:
        """One recursive-least-squares step: measurement y = h . theta with noise variance r,
        forgetting factor lam (1: none)."""
        ph = self.cov @ h
        gain = ph / (lam * r + h @ ph)
        self.theta = self.theta + gain * (y - h @ self.theta)
        self.cov = (self.cov - np.outer(gain, ph)) / lam

    def _settle(self, area_m2: float) -> None:
        """After a layer's updates: the covariance symmetric and capped, the area seen, the box."""
        self.cov = 0.5 * (self.cov + self.cov.T)
        # Forgetting inflates the covariance in directions the data do not excite; cap it at
        # the prior so a long run of uninformative layers cannot blow it up.
        over = np.max(np.diag(self.cov) / (100.0 * self.prior_var))
        if over > 1.0:
            self.cov /= over
        self.area_seen = [min(self.area_seen[0], area_m2), max(self.area_seen[1], area_m2)]
        self._project()

    def update_curve(self, times_s, ilt_k, area_m2: float, forget: bool = False) -> int:
        """One dwell's cooling curve: camera readings ilt_k [K] at times_s [s] with the laser off
        (after the recoat, while cooling mode waits for T_ref), area [m^2]. Each reading after
        the first is predicted from the one before through the model's off phase
        (:func:`planner.thermal.model.phase_end` at 0 W), and its residual is one RLS update of
        the same linearised form as :meth:`update` (residual method). Forgetting is the layer's,
        applied once by its pair update (:meth:`update`), or here with ``forget`` when the curve
        is all a layer gives; never per reading. The noise of a residual is that of two readings,
        noise_k^2 (1 + s^2), s the phase's decay over the interval. Readings that are missing
        or not later than the one before are left out. Returns how many residuals were used."""
        if self.settings.method != "residual" or not area_m2 > self.settings.min_area_m2:
            return 0
        t = np.asarray(times_s, dtype=float)
        y_all = np.asarray(ilt_k, dtype=float)
        ok = np.isfinite(t) & np.isfinite(y_all)
        t, y_all = t[ok], y_all[ok]
        if t.size < 2:
            return 0
        dt = np.diff(t)
        keep = dt > 0
        start, end, dt = y_all[:-1][keep], y_all[1:][keep], dt[keep]
        if dt.size == 0:
            return 0
        mat = self.constants()
        phi = self._phi(area_m2)
        g_now = max(float(phi @ self.theta[: self.n_g]), 0.0)
        g3, step = _g_and_steps(g_now)
        f = phase_end(start[None, :], area_m2, 0.0, dt[None, :], g3[:, None], mat)  # (3, n)
        t_hat, dtdg = f[0], (f[2] - f[1]) / step
        cap = mat.heat_capacity_j_per_m2_k * area_m2
        decay = np.exp(-(g_now + mat.convection_w_per_m2_k * area_m2) * dt / cap)
        theta0 = self.theta.copy()
        if forget:
            self.cov = self.cov / self.settings.forgetting
        for n in range(dt.size):
            h = dtdg[n] * phi
            if self.estimates_eta:
                h = np.append(h, 0.0)  # no laser in the off phase
            self._rls(h, end[n] - t_hat[n] + h @ theta0, self.settings.noise_k ** 2 * (1.0 + decay[n] ** 2))
        self._settle(area_m2)
        self.curve_updates += int(dt.size)
        return int(dt.size)

    def _dtdg(self, ilt_k, area_m2, power_w, exposure_s, off_s, g, mat: ThermalConstants) -> float:
        return self._map_and_slope(ilt_k, area_m2, power_w, exposure_s, off_s, g, mat)[1]

    @staticmethod
    def _map_and_slope(ilt_k, area_m2, power_w, exposure_s, off_s, g, mat: ThermalConstants) -> tuple[float, float]:
        """The layer map's ILT_k+1 [K] at G = g [W/K] and its slope in G [K/(W/K)] (a central
        difference), from one evaluation of the map over the three conductances."""
        g3, step = _g_and_steps(g)
        f = layer_map(ilt_k, area_m2, power_w, exposure_s, off_s, g3, mat)
        return float(f[0]), float((f[2] - f[1]) / step)

    # -- resume ----------------------------------------------------------------------------

    def state(self) -> dict:
        return {"kind": self.kind, "absorptivity": self.estimates_eta, "theta": self.theta.tolist(), "cov": self.cov.tolist(), "updates": self.updates,
                "curve_updates": self.curve_updates, "skipped": self.skipped, "area_seen": [None if not math.isfinite(v) else v for v in self.area_seen],
                "params": self.params(), "on_bound": dict(self.on_bound)}

    def restore(self, state: dict) -> None:
        if state.get("kind") != self.kind:
            raise ValueError(f"estimator state is for a {state.get('kind')!r} model, not {self.kind!r}")
        if bool(state.get("absorptivity", False)) != self.estimates_eta:
            raise ValueError("estimator state and estimator disagree on estimating the absorptivity")
        self.theta = np.asarray(state["theta"], dtype=float)
        self.cov = np.asarray(state["cov"], dtype=float)
        self.updates, self.skipped = int(state["updates"]), int(state["skipped"])
        self.curve_updates = int(state.get("curve_updates", 0))
        self.on_bound = {str(k): int(v) for k, v in (state.get("on_bound") or {}).items()}
        self.area_seen = [math.inf if state["area_seen"][0] is None else float(state["area_seen"][0]),
                          float(state["area_seen"][1])]
