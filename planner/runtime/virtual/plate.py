"""The virtual build plate: every part's stack on one time line, driven from outside like a
machine (:class:`VirtualPlate`): 1D finite-volume conduction through each part's layers and
supports into the plate and the powder, stepped by TR-BDF2 with an energy balance that closes
to round-off (docs/virtual-machine.md).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, fields
from typing import Mapping, Sequence

import numpy as np
from scipy.linalg import lapack

from planner.artefacts.layers import LayerTable
from planner.config.virtual import VirtualParams
from planner.errors import PlannerError
from planner.runtime.virtual.stack import FIELDS, Stack

_GAMMA = 2.0 - math.sqrt(2.0)
_BETA = _GAMMA / 2.0  # TR stage: C + beta h K; the BDF2 stage has the same matrix
_BDF_C = 1.0 / (_GAMMA * (2.0 - _GAMMA))
# Stage weights of the step's integral: int_0^h F dt = h (W_N F_n + W_G F_gamma + W_1 F_n+1).
_W_G = 1.0 / (2.0 * (2.0 - _GAMMA))
_W_1 = (1.0 - _GAMMA) / (2.0 - _GAMMA)
STEFAN_BOLTZMANN_W_PER_M2_K4 = 5.670374419e-8
_SIGMA = STEFAN_BOLTZMANN_W_PER_M2_K4
_MIN_STEP_S = 1e-7  # below this a step is taken whatever it does

# Energy channels kept per part [J], all integrated over the build.
CHANNELS = ("laser_j", "powder_in_j", "plate_j", "powder_loss_j", "convection_j", "radiation_j")


@dataclass(frozen=True)
class EnergyBalance:
    """Energy [J] of one part (and its supports) since the start of the build.

    laser_j (absorbed) + powder_in_j (enthalpy of the spread powder, relative to the plate
    temperature) = stored_change_j + plate_j + powder_loss_j + convection_j + radiation_j
    + residual_j; residual_j is round-off.
    """

    laser_j: float
    powder_in_j: float
    stored_change_j: float
    plate_j: float
    powder_loss_j: float
    convection_j: float
    radiation_j: float

    @property
    def residual_j(self) -> float:
        return (self.laser_j + self.powder_in_j) - (
            self.stored_change_j + self.plate_j + self.powder_loss_j + self.convection_j + self.radiation_j
        )


@dataclass(frozen=True)
class PlateState:
    """Everything a :class:`VirtualPlate` needs to continue bit for bit (plain arrays)."""

    arrays: dict[str, np.ndarray]
    fingerprint: str

    def to_bytes(self) -> bytes:
        """A JSON head (names, dtypes, shapes, fingerprint) and the arrays' raw bytes, no pickle;
        :meth:`from_bytes` restores it exactly. (An .npz per layer cost ~1.5 ms; this ~50 us.)"""
        head = {"fingerprint": self.fingerprint,
                "arrays": [[k, a.dtype.str, list(a.shape)] for k, a in self.arrays.items()]}
        raw = json.dumps(head).encode()
        body = b"".join(np.ascontiguousarray(a).tobytes() for a in self.arrays.values())
        return len(raw).to_bytes(8, "little") + raw + body

    @staticmethod
    def from_bytes(data: bytes) -> "PlateState":
        n = int.from_bytes(data[:8], "little")
        head = json.loads(data[8:8 + n].decode())
        arrays, at = {}, 8 + n
        for name, dtype, shape in head["arrays"]:
            dt = np.dtype(dtype)
            if dt.hasobject:
                raise PlannerError("virtual machine: corrupt saved state")
            size = dt.itemsize * int(np.prod(shape, dtype=np.int64))
            arrays[name] = np.frombuffer(data, dtype=dt, count=size // dt.itemsize if dt.itemsize else 0,
                                         offset=at).reshape(shape).copy()
            at += size
        return PlateState(arrays, head["fingerprint"])


def _part_geometry(table: LayerTable, part: str) -> dict[str, np.ndarray]:
    """Per-layer geometry of one part in SI, checked."""
    t = table.of_part(part)
    order = np.argsort(t.layer, kind="stable")
    layer = t.layer[order]
    n = len(layer)
    if not np.array_equal(layer, np.arange(1, n + 1)):
        raise PlannerError(f"virtual machine: part {part}: layers must run 1..{n} without gaps")
    area = t.area_mm2[order]
    bad = np.flatnonzero(~(area > 0.0))
    if bad.size:
        raise PlannerError(
            f"virtual machine: part {part} layer {int(layer[bad[0]])} has no cross-section "
            f"(area_mm2 = {area[bad[0]]:g}); the 1D stack needs every layer of a part to be solid"
        )
    cols = {}
    for name in ("contour_mm", "exposure_s", "support_area_mm2", "support_contour_mm", "support_exposure_s"):
        v = getattr(t, name)[order].astype(float)
        if not np.all(np.isfinite(v)) or np.any(v < 0.0):
            raise PlannerError(f"virtual machine: part {part}: column {name} has a negative or missing value")
        cols[name] = v
    z = t.z_mm[order]
    layer_mm = float(z[1] - z[0]) if n > 1 else float(2.0 * z[0])
    if not layer_mm > 0.0:
        raise PlannerError(f"virtual machine: part {part}: cannot tell the layer thickness from z_mm")
    return dict(
        area_m2=area * 1e-6,
        contour_m=cols["contour_mm"] * 1e-3,
        exposure_s=cols["exposure_s"],
        support_area_m2=cols["support_area_mm2"] * 1e-6,
        support_contour_m=cols["support_contour_mm"] * 1e-3,
        support_exposure_s=cols["support_exposure_s"],
        layer_m=layer_mm * 1e-3,
    )


def _drift(x: np.ndarray, ref: np.ndarray | None, watch: list[int]) -> float:
    """Largest |x - ref| over the watched nodes (a handful: Python beats a numpy reduction)."""
    if ref is None:
        return max(abs(v) for v in x[watch].tolist())
    return max(abs(a - b) for a, b in zip(x[watch].tolist(), ref[watch].tolist()))


@dataclass
class _LocalNodes:
    """One part's nodes as :meth:`VirtualPlate._build` gathers them (part and support nodes
    interleaved when it has supports): mass [kg]; the geometric resistance (thickness / area)
    [1/m] through the node and from its bottom to its centre; side face [m^2]; temperature [K];
    powder (bool)."""

    mass: np.ndarray
    rg: np.ndarray
    rl: np.ndarray
    side: np.ndarray
    t: np.ndarray
    powder: np.ndarray


@dataclass
class _Assembly:
    """The plate's nodes as :meth:`VirtualPlate._build` gathers them, part by part: each part's
    :class:`_LocalNodes`; the links (from, to, geometric resistance on the from side and on the
    to side [1/m], a joint's 1/G [K/W]); the plate contacts (node, :meth:`VirtualPlate._plate_resistance`);
    the top faces (node, area [m^2]); the band of the conduction matrix; the next part's first node."""

    arrays: list = field(default_factory=list)
    links: list = field(default_factory=list)
    plate: list = field(default_factory=list)
    top: list = field(default_factory=list)
    band: int = 1
    offset: int = 0


class Interrupted(Exception):
    """The plate's ``stop_check`` asked to stop while it was stepped; its state is mid-step."""


# Steps between two calls of VirtualPlate.stop_check (the first step of every advance is one).
STOP_CHECK_STEPS = 64


class VirtualPlate:
    """All parts of one layer table on one plate, advanced by the calls a machine driver makes.

    The build starts at time 0 with the plate, the first powder layer and everything else at
    the plate temperature. Per layer a driver calls :meth:`expose` (or :meth:`expose_layer`)
    for each part, then :meth:`recoat`, then :meth:`wait` for any dwell, pause or snapshot
    cycle, reading :meth:`surface_k` whenever its camera would take a frame.

    Physics (docs/virtual-machine.md): 1D finite-volume conduction along z through each part's
    solidified layers (each layer's own cross-section as its conduction and storage area, deep
    layers merged, see stack.py), its supports as a second region joined to it, the heated plate
    under the bottom connection, sideways losses into the powder, convection and radiation at the
    top, the laser's absorbed power in the layer being exposed, a powder layer added by each recoat.

    Time stepping: TR-BDF2 (gamma = 2 - sqrt 2), L-stable and second order, with the properties
    (k(T), c_p(T)) and the radiation linearised at the start of each step. Both stages have the
    same symmetric positive definite banded matrix C + (gamma h / 2) K, so it is factorised once per
    step with LAPACK's banded Cholesky (the routines behind scipy.linalg.solveh_banded: pttrf/pttrs
    when tridiagonal, pbtrf/pbtrs when supports widen the band to 3) and used for both stages; it
    is reused while the step length and the linearisation repeat (the dwell's snapshot cycles).
    Each step changes a node's energy by exactly C_f dT; at every relinearisation the temperatures
    are read through the exact enthalpy of c_p(T) (:meth:`VirtualPlate._true_t`), and the losses
    are integrated with the scheme's own stage weights, so the energy balance closes to round-off.

    Why not exact per-phase exponentials: with k(T), c_p(T) and radiation the system is only linear
    if frozen per phase, and a 15 s dwell changes the top temperature by tens of kelvin (k by ~5 %,
    T^3 by ~20 %); refreezing often enough costs more eigen-decompositions than TR-BDF2 costs solves.
    """

    def __init__(self, table: LayerTable, params: VirtualParams | None = None, seed: int = 0):
        self.params = p = params or VirtualParams()
        self.seed = int(seed)
        # Asked every STOP_CHECK_STEPS steps while the plate is stepped; true: raise Interrupted
        # (a stop request must not wait for a layer that takes minutes to compute).
        self.stop_check = None
        self.parts: list[str] = table.parts
        if not self.parts:
            raise PlannerError("virtual machine: the layer table has no parts")
        self._geo = [_part_geometry(table, part) for part in self.parts]
        self._index = {part: i for i, part in enumerate(self.parts)}
        rng = np.random.default_rng(self.seed)
        # Drawn once for every part and layer, so the noise of a layer does not depend on the
        # order or number of calls that lead to it (and needs no RNG in the saved state).
        self._eta = [
            p.absorptivity * np.clip(1.0 + p.absorptivity_noise_rel * rng.standard_normal(len(g["area_m2"])), 0.0, None)
            for g in self._geo
        ]
        self._stacks = [Stack(g, p) for g in self._geo]
        for stack in self._stacks:
            stack.add_layer(1, p.plate_temperature_k)
        self._done = np.zeros(len(self.parts), dtype=np.int64)  # layers exposed per part
        self._powder_top = np.ones(len(self.parts), dtype=bool)
        self._fused_s = [np.full(len(g["area_m2"]), np.nan) for g in self._geo]  # when each layer was fused [s]
        self.time_s = 0.0
        self._loss_clock_s = 0.0  # the time the powder side losses were last evaluated at [s]
        self._dt = p.first_step_s
        self._acc = np.zeros((len(CHANNELS), len(self.parts)))
        self.last_recoat_k: dict[str, float] = {}
        self._fingerprint = self._make_fingerprint(table)
        self._coef = None
        self._build()
        self._stored0 = self._stored_j()

    # ------------------------------------------------------------------------------------------
    # what a driver calls
    # ------------------------------------------------------------------------------------------

    def n_layers(self, part: str) -> int:
        return len(self._geo[self._part(part)]["area_m2"])

    def layers_done(self, part: str) -> int:
        """Layers of ``part`` exposed so far."""
        return int(self._done[self._part(part)])

    def finished(self) -> bool:
        return all(self._done[i] >= len(g["area_m2"]) for i, g in enumerate(self._geo))

    def expose(self, part: str, power_w: float, support_power_w: float = 150.0) -> float:
        """Expose the next layer of ``part`` at ``power_w`` [W], then its supports; returns the time [s].

        The part's layer takes its ``exposure_s`` from the table, its supports their
        ``support_exposure_s`` at ``support_power_w``; every other part cools meanwhile.
        """
        i = self._part(part)
        k = int(self._done[i]) + 1
        geo = self._geo[i]
        if k > len(geo["area_m2"]):
            raise PlannerError(f"virtual machine: part {part} is finished ({k - 1} layers)")
        if not self._powder_top[i]:
            raise PlannerError(f"virtual machine: part {part}: layer {k} has no powder yet; recoat first")
        for name, value in (("power_w", power_w), ("support_power_w", support_power_w)):
            if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value) and value >= 0.0):
                raise PlannerError(f"virtual machine: {name} = {value!r} must be a finite number >= 0")
        self._invalidate()
        self._powder_top[i] = False  # the laser fuses the powder: the top node is solid from now
        self._done[i] = k
        self._fused_s[i][k - 1] = self.time_s
        self._fuse_top(i)
        eta = float(self._eta[i][k - 1])
        t_part, t_sup = float(geo["exposure_s"][k - 1]), float(geo["support_exposure_s"][k - 1])
        if t_part > 0.0:
            self._advance(t_part, self._top_p[i], eta * float(power_w), i)
        if t_sup > 0.0 and self._top_s[i] >= 0:
            self._advance(t_sup, self._top_s[i], eta * float(support_power_w), i)
        self._dt = self.params.first_step_s  # the laser switches off
        return t_part + t_sup

    def expose_layer(
        self,
        power_w: Mapping[str, float] | float,
        order: Sequence[str] | None = None,
        support_power_w: float = 150.0,
    ) -> dict[str, float]:
        """Expose the next layer of every unfinished part, in ``order`` (default: table order).

        Returns each exposed part's surface temperature [K] just before its own exposure.
        """
        order = list(order) if order is not None else self.parts
        before = {}
        for part in order:
            i = self._part(part)
            if self._done[i] >= len(self._geo[i]["area_m2"]):
                continue
            power = power_w if isinstance(power_w, (int, float)) else power_w[part]
            before[part] = self.surface_k(part)
            self.expose(part, float(power), support_power_w)
        return before

    def recoat(self, duration_s: float | None = None) -> dict[str, float]:
        """Spread the next powder layer over every unfinished part, taking ``duration_s`` (default
        ``params.recoat_s``); returns (and keeps in ``last_recoat_k``) each part's surface
        temperature [K] at the end: the pre-dwell temperature."""
        p = self.params
        duration = p.recoat_s if duration_s is None else float(duration_s)
        self._check_duration(duration, "recoat duration_s")
        self._invalidate()
        self._sync()
        for i, stack in enumerate(self._stacks):
            k = int(self._done[i]) + 1
            if self._powder_top[i] or k > len(self._geo[i]["area_m2"]):
                continue  # already covered (recoat twice) or finished
            stack.add_layer(k, p.recoat_powder_temperature_k)
            nd = stack.nodes
            self._acc[1, i] += (nd["m_p"][-1] + nd["m_s"][-1]) * p.enthalpy(p.recoat_powder_temperature_k)
            self._powder_top[i] = True
            stack.merge()
        self._loss_clock_s = self.time_s
        self._build()
        self._dt = p.first_step_s
        self._advance(duration, -1, 0.0, -1)
        self.last_recoat_k = {part: self.surface_k(part) for part in self.parts}
        return dict(self.last_recoat_k)

    def wait(self, seconds: float) -> None:
        """Let the plate cool for ``seconds`` [s] (dwell, controller pause, snapshot cycle)."""
        self._check_duration(float(seconds), "wait seconds")
        self._advance(float(seconds), -1, 0.0, -1)

    def surface_k(self, part: str | None = None):
        """True top-surface temperature [K] of ``part`` now (all parts as a dict if None).

        The exact surface balance of the top node: conduction from its centre to the surface
        equals convection plus radiation (solved by Newton; a few iterations reach round-off).
        """
        if part is None:
            return {q: self.surface_k(q) for q in self.parts}
        i = self._part(part)
        j = self._top_p[i]
        p = self.params
        t_top = self._true_node(j)
        k = float(self._kpow[j]) if self._powder[j] else float(p.conductivity(t_top))
        g_half = k / float(self._rhi[j])
        a = float(self._area_top[self._top_row[j]])
        eps = p.emissivity_powder if self._powder[j] else p.emissivity_solid
        h, te = p.convection_w_per_m2_k, p.ambient_temperature_k
        ts = t_top
        for _ in range(6):
            f = g_half * (t_top - ts) - h * a * (ts - te) - eps * _SIGMA * a * (ts**4 - te**4)
            df = -g_half - h * a - 4.0 * eps * _SIGMA * a * ts**3
            step = f / df
            ts -= step
            if abs(step) < 1e-12 * ts:
                break
        return ts

    def energy(self, part: str) -> EnergyBalance:
        """Energy balance of ``part`` since the start (:class:`EnergyBalance`)."""
        i = self._part(part)
        acc = self._acc[:, i].copy()
        if self._coef is not None and self._tau > 0.0:
            acc[2:] += self._pending()[:, i]
        return EnergyBalance(
            laser_j=float(acc[0]),
            powder_in_j=float(acc[1]),
            stored_change_j=float(self._stored_j()[i] - self._stored0[i]),
            plate_j=float(acc[2]),
            powder_loss_j=float(acc[3]),
            convection_j=float(acc[4]),
            radiation_j=float(acc[5]),
        )

    def profile(self, part: str) -> dict[str, np.ndarray]:
        """The part region's nodes now: ``lo``/``hi`` layers, centre height ``z_m`` [m], ``t_k`` [K]."""
        self._sync()
        i = self._part(part)
        nd = self._stacks[i].arrays()
        t = self._geo[i]["layer_m"]
        t_k = self._true_t()[self._slices[i]][self._loc_p[i]]
        return dict(lo=nd["lo"], hi=nd["hi"], z_m=(nd["lo"] + nd["hi"] - 1) * t / 2.0, t_k=t_k)

    def node_count(self, part: str) -> int:
        return len(self._stacks[self._part(part)])

    # ------------------------------------------------------------------------------------------
    # state
    # ------------------------------------------------------------------------------------------

    def state(self) -> PlateState:
        """A copy of the complete state; :meth:`restore` continues from it bit for bit."""
        self._sync()
        arrays: dict[str, np.ndarray] = {
            "time_s": np.array(self.time_s),
            "dt_s": np.array(self._dt),
            "done": self._done.copy(),
            "powder_top": self._powder_top.copy(),
            "acc": self._acc.copy(),
            "stored0": self._stored0.copy(),
            "last_recoat_k": np.array([self.last_recoat_k.get(q, np.nan) for q in self.parts]),
            "has_recoat": np.array(bool(self.last_recoat_k)),
            "has_coef": np.array(self._coef is not None),
            "tf": self._coef["tf"].copy() if self._coef is not None else np.zeros(0),
            "S": self._t_integral_ks.copy(),
            "tau": np.array(self._tau),
            "loss_clock_s": np.array(self._loss_clock_s),
        }
        for i, fused in enumerate(self._fused_s):
            arrays[f"fused{i}"] = fused.copy()
        for i, stack in enumerate(self._stacks):
            for f, v in stack.arrays().items():
                arrays[f"s{i}.{f}"] = v
        return PlateState(arrays, self._fingerprint)

    def restore(self, state: PlateState) -> None:
        """Continue from ``state`` (taken from a plate of the same table, parameters and seed)."""
        if state.fingerprint != self._fingerprint:
            raise PlannerError(
                "virtual machine: the saved state belongs to another layer table, parameter set or seed"
            )
        a = state.arrays
        self.time_s = float(a["time_s"])
        self._dt = float(a["dt_s"])
        self._done = a["done"].astype(np.int64).copy()
        self._powder_top = a["powder_top"].astype(bool).copy()
        self._acc = a["acc"].astype(float).copy()
        self._stored0 = a["stored0"].astype(float).copy()
        self.last_recoat_k = (
            {q: float(v) for q, v in zip(self.parts, a["last_recoat_k"])} if bool(a["has_recoat"]) else {}
        )
        for i, stack in enumerate(self._stacks):
            stack.load({f: a[f"s{i}.{f}"] for f in FIELDS})
            self._fused_s[i] = a[f"fused{i}"].astype(float).copy()
        self._loss_clock_s = float(a["loss_clock_s"])
        self._coef = None
        self._build()
        if bool(a["has_coef"]):
            live = self.T
            self.T = a["tf"].astype(float).copy()
            self._freeze()  # the very coefficients the saved run was stepping with
            self.T = live
        self._t_integral_ks = a["S"].astype(float).copy()
        self._tau = float(a["tau"])

    # ------------------------------------------------------------------------------------------
    # internals
    # ------------------------------------------------------------------------------------------

    def _part(self, part: str) -> int:
        try:
            return self._index[part]
        except KeyError:
            raise PlannerError(f"virtual machine: no part {part!r} (parts: {', '.join(self.parts)})") from None

    @staticmethod
    def _check_duration(value: float, what: str) -> None:
        if not (math.isfinite(value) and value >= 0.0):
            raise PlannerError(f"virtual machine: {what} = {value!r} must be a finite number >= 0")

    def _make_fingerprint(self, table: LayerTable) -> str:
        h = hashlib.sha256()
        h.update(repr(sorted(self.params.to_dict().items())).encode())
        h.update(str(self.seed).encode())
        for part, g in zip(self.parts, self._geo):
            h.update(part.encode())
            for key in sorted(g):
                h.update(np.ascontiguousarray(g[key], dtype=float).tobytes())
        return h.hexdigest()[:16]

    def _stored_j(self) -> np.ndarray:
        """Enthalpy [J] relative to the plate temperature, per part."""
        e = self.mass * self.params.enthalpy(self._true_t())
        return np.bincount(self._owner, e, minlength=len(self.parts))

    def _sync(self) -> None:
        """Write the global temperature vector back into the stacks."""
        for i, stack in enumerate(self._stacks):
            sl = self._slices[i]
            stack.nodes["t_p"] = [float(x) for x in self.T[sl][self._loc_p[i]]]
            if stack.has_supports:
                stack.nodes["t_s"] = [float(x) for x in self.T[sl][self._loc_p[i] + 1]]

    def _build(self) -> None:
        """Assemble the plate-wide node arrays from the stacks (after any change of structure)."""
        self._slices, self._loc_p = [], []
        self._top_p = np.full(len(self.parts), -1, dtype=np.int64)
        self._top_s = np.full(len(self.parts), -1, dtype=np.int64)
        asm = _Assembly()
        for i, stack in enumerate(self._stacks):
            self._add_stack(asm, i, stack)
        self._set_nodes(asm)
        self._set_links(asm)
        self._set_boundaries(asm)
        self._watch = self._watched_nodes()
        if asm.band == 1:
            self._gfull_pos = self._e_pos
        self._coef = None
        self._fact = None
        self._t_integral_ks = np.zeros(self.n_nodes)  # the integral of T over time since the freeze [K s]: the losses are linear in it
        self._tau = 0.0

    def _add_stack(self, asm: "_Assembly", i: int, stack: Stack) -> None:
        """Part i's nodes (with its supports', interleaved) onto the assembly, at its offset."""
        nd = stack.arrays()
        m = len(nd["lo"])
        width = 2 if stack.has_supports else 1
        n_loc = m * width
        ip = np.arange(m) * width
        offset = asm.offset
        local = _LocalNodes(*(np.zeros(n_loc) for _ in range(5)), np.zeros(n_loc, dtype=bool))
        local.mass[ip], local.rg[ip], local.rl[ip], local.t[ip] = nd["m_p"], nd["rg_p"], nd["rl_p"], nd["t_p"]
        local.side[ip] = self._aged_side(i, nd, "contour_m", nd["sd_p"])
        if self._powder_top[i]:
            local.powder[ip[-1]] = True
        g = self._geo[i]
        top_layer = int(nd["hi"][-1])
        rg, rl = local.rg, local.rl
        # vertical links of the part region
        asm.links.append((offset + ip[:-1], offset + ip[1:], rg[ip[:-1]] - rl[ip[:-1]], rl[ip[1:]], np.zeros(m - 1)))
        asm.plate.append((offset + ip[0], self._plate_resistance(float(g["area_m2"][0]))))
        asm.top.append((offset + ip[-1], float(g["area_m2"][top_layer - 1])))
        self._top_p[i] = offset + ip[-1]
        if stack.has_supports:
            asm.band = 3
            self._add_supports(asm, i, nd, ip, local)
        asm.arrays.append(local)
        self._slices.append(slice(offset, offset + n_loc))
        self._loc_p.append(ip)
        asm.offset += n_loc

    def _add_supports(self, asm: "_Assembly", i: int, nd: dict, ip: np.ndarray, local: "_LocalNodes") -> None:
        """Part i's support nodes (each beside the part node ``ip`` of its layer) into ``local``,
        their links, joints, plate contact and top face onto the assembly."""
        p = self.params
        offset, g, top_layer = asm.offset, self._geo[i], int(nd["hi"][-1])
        js = ip + 1
        rg, rl = local.rg, local.rl
        local.mass[js], rg[js], rl[js], local.t[js] = nd["m_s"], nd["rg_s"], nd["rl_s"], nd["t_s"]
        local.side[js] = self._aged_side(i, nd, "support_contour_m", nd["sd_s"]) * p.support_powder_loss_factor
        if self._powder_top[i]:
            local.powder[js[-1]] = True
        present = nd["m_s"] > 0.0
        both = present[:-1] & present[1:]
        asm.links.append((offset + js[:-1][both], offset + js[1:][both], (rg[js] - rl[js])[:-1][both],
                          rl[js][1:][both], np.zeros(int(both.sum()))))
        if p.support_joint_w_per_m2_k > 0.0:
            solid_upto = ip.size - 1 if self._powder_top[i] else ip.size  # joints need fused layers
            for kind, frm, to in (("j_same", ip, js), ("j_down", js - 2, ip), ("j_up", ip - 2, js)):
                area = nd[kind].copy()
                area[solid_upto:] = 0.0
                if kind != "j_same":
                    area[0] = 0.0
                sel = np.flatnonzero(area > 0.0)
                if sel.size:
                    asm.links.append((offset + frm[sel], offset + to[sel], np.zeros(sel.size), np.zeros(sel.size),
                                      1.0 / (p.support_joint_w_per_m2_k * area[sel])))
        s1 = float(g["support_area_m2"][0])
        if s1 > 0.0 and nd["m_s"][0] > 0.0:
            asm.plate.append((offset + js[0], self._plate_resistance(s1)))
        if nd["m_s"][-1] > 0.0:
            asm.top.append((offset + js[-1], float(g["support_area_m2"][top_layer - 1])))
            self._top_s[i] = offset + js[-1]

    def _set_nodes(self, asm: "_Assembly") -> None:
        """The plate-wide per-node arrays: masses, resistances, temperatures, powder, side losses."""
        p = self.params
        h_pw = p.powder_conductivity_w_per_m_k / p.powder_loss_length_m
        self.n_nodes = asm.offset
        cat = lambda name: np.concatenate([getattr(a, name) for a in asm.arrays])  # noqa: E731
        self.mass, rg, rl, side, self.T, self._powder = (cat(f.name) for f in fields(_LocalNodes))
        self._present = self.mass > 0.0
        self._solid = self._present & ~self._powder
        self._owner = np.concatenate([np.full(a.mass.size, i) for i, a in enumerate(asm.arrays)])
        self._cdummy = np.where(self._present, 0.0, 1.0)  # absent support nodes: inert, unit capacity
        self._kpow = np.where(self._powder, p.powder_conductivity_w_per_m_k * p.powder_packing, 1.0)
        self._rl, self._rhi = rl, rg - rl
        self._gpw = np.where(self._solid, h_pw * side, 0.0)
        self._ns_idx = np.flatnonzero(~self._solid)
        self._ns_k = self._kpow[self._ns_idx]
        self._gpw_far = self._gpw * p.powder_far_temperature_k

    def _set_links(self, asm: "_Assembly") -> None:
        """The conduction links between nodes, and the band of the matrix they make."""
        links = asm.links
        ia = np.concatenate([l[0] for l in links]).astype(np.int64)
        ib = np.concatenate([l[1] for l in links]).astype(np.int64)
        self._link_from, self._link_to = ia, ib
        self._link_res_from = np.concatenate([l[2] for l in links])
        self._link_res_to = np.concatenate([l[3] for l in links])
        self._ginv = np.concatenate([l[4] for l in links])
        off = ib - ia
        self._band = asm.band
        self._band_sel = [(o, np.flatnonzero(off == o)) for o in range(1, asm.band + 1)]
        if asm.band == 1:
            self._e_pos = ia[self._band_sel[0][1]]

    def _set_boundaries(self, asm: "_Assembly") -> None:
        """The nodes on the plate and those under the top surface, with their areas and emissivities."""
        p = self.params
        self._plate_nodes = ip_ = np.array([q[0] for q in asm.plate], dtype=np.int64)
        self._rpl = np.array([q[1] for q in asm.plate])
        self._top_nodes = np.array([q[0] for q in asm.top], dtype=np.int64)
        self._area_top = np.array([q[1] for q in asm.top])
        self._top_row = {int(j): r for r, j in enumerate(self._top_nodes)}
        self._eps_top = np.where(self._powder[self._top_nodes], p.emissivity_powder, p.emissivity_solid)
        # plate and top entries are few (one or two per part): plain Python rows are cheaper
        self._plate_rows = [(int(j), float(r), float(self._rl[j]), int(self._owner[j])) for j, r in zip(ip_, self._rpl)]
        self._top_rows = [
            [int(j), float(a), float(e), float(self._rhi[j]), int(self._owner[j])]
            for j, a, e in zip(self._top_nodes, self._area_top, self._eps_top)
        ]

    def _watched_nodes(self) -> np.ndarray:
        """Nodes whose temperature swings within a layer: the top two of every region (laser,
        fresh powder). Deeper nodes move slowly and are refrozen at every layer's rebuild."""
        watch = set()
        for j in self._top_nodes.tolist():
            watch.add(j)
            below = j - (2 if self._stacks[int(self._owner[j])].has_supports else 1)
            if below >= 0 and self._owner[below] == self._owner[j]:
                watch.add(below)
        return np.array(sorted(watch), dtype=np.int64)

    def _aged_side(self, i: int, nd: dict, contour: str, plain: np.ndarray) -> np.ndarray:
        """Per node, the side face [m^2] weighted by how much its powder still draws: each layer's
        ``perimeter * t`` times L / sqrt(L^2 + pi D age), age since the layer was fused (at the
        loss clock). With D = 0 every weight is 1: the plain sums the stack keeps."""
        p = self.params
        if p.powder_diffusivity_m2_per_s == 0.0:
            return np.asarray(plain, dtype=float)
        g = self._geo[i]
        top = int(nd["hi"][-1])
        age = self._loss_clock_s - self._fused_s[i][:top]
        age = np.where(np.isnan(age), 0.0, np.maximum(age, 0.0))  # not fused yet: the powder top (no loss)
        length = p.powder_loss_length_m
        w = g[contour][:top] * g["layer_m"] * (length / np.sqrt(length * length + math.pi * p.powder_diffusivity_m2_per_s * age))
        c = np.concatenate([[0.0], np.cumsum(w)])
        return c[nd["hi"]] - c[nd["lo"] - 1]

    def _fuse_top(self, i: int) -> None:
        """The laser fused part i's powder top: its node (and support node) become solid."""
        if self._stacks[i].has_supports:
            self._sync()
            self._build()  # the joints of the new layer switch on
            return
        j = int(self._top_p[i])
        p = self.params
        self._powder[j] = False
        self._solid[j] = True
        self._kpow[j] = 1.0
        self._gpw[j] = p.powder_conductivity_w_per_m_k / p.powder_loss_length_m * self._stacks[i].nodes["sd_p"][-1]
        self._gpw_far[j] = self._gpw[j] * p.powder_far_temperature_k
        self._eps_top[self._top_row[j]] = p.emissivity_solid
        self._top_rows[self._top_row[j]][2] = p.emissivity_solid
        self._ns_idx = np.flatnonzero(~self._solid)
        self._ns_k = self._kpow[self._ns_idx]

    def _plate_resistance(self, area_m2: float) -> float:
        """Contact plus spreading resistance [K/W] of a connection of ``area_m2`` to the plate.

        Spreading: an isothermal disc of the same area on a half-space, 1 / (4 k a), a the
        disc's radius (Carslaw and Jaeger), times the calibrated plate_spreading_factor;
        contact: r_c / A.
        """
        p = self.params
        radius = math.sqrt(area_m2 / math.pi)
        spreading = p.plate_spreading_factor / (4.0 * p.plate_conductivity_w_per_m_k * radius)
        return p.plate_contact_resistance_m2_k_per_w / area_m2 + spreading

    def _advance(self, duration: float, node: int, watts: float, owner: int) -> None:
        """Step the plate ``duration`` [s] with ``watts`` [W] into global node ``node`` (-1: none)."""
        if duration <= 0.0:
            return
        if node >= 0:
            self._acc[0, owner] += watts * duration
        t_end = self.time_s + duration
        remaining = duration
        p = self.params
        steps = 0
        while remaining > 0.0:
            steps += 1
            if steps % STOP_CHECK_STEPS == 1 and self.stop_check is not None and self.stop_check():
                raise Interrupted()
            dt = self._dt
            last = remaining <= dt * (1.0 + 1e-9)
            h = remaining if last else (0.5 * remaining if remaining < 2.0 * dt else dt)
            if not self._step(h, node, watts):
                # A node would move more than max_change_k in one step: the frozen
                # linearisation would be meaningless there (the totem's first layers, 0.2 mm^2,
                # spike by thousands of kelvin during their milliseconds of exposure).
                self._dt = h / 4.0
                continue
            remaining = 0.0 if last else remaining - h
            self._dt = min(dt * p.step_growth, p.max_step_s)
        self.time_s = t_end

    # -- frozen coefficients ------------------------------------------------------------------------
    #
    # k(T), c_p(T) and the radiation are linearised at a reference temperature vector T_f and
    # kept until some node has moved more than params.refreeze_k from it (or the structure
    # changes). Frozen coefficients make each step a pair of triangular solves with a
    # factorisation reused while the step length repeats (the dwell's snapshot cycles). T_f is
    # part of the saved state, so a restored plate refreezes the very same coefficients.

    def _invalidate(self) -> None:
        self._flush()
        self._coef = None
        self._fact = None

    def _true_node(self, j: int) -> float:
        """:meth:`_true_t` of one node, in scalars."""
        c = self._coef
        c1 = self.params.specific_heat_slope_j_per_kg_k2
        t = float(self.T[j])
        if c is None or c1 == 0.0:
            return t
        tf, cpf = float(c["tf"][j]), float(c["cpf"][j])
        e = cpf * (t - tf)
        return tf + 2.0 * e / (cpf + math.sqrt(cpf * cpf + 2.0 * c1 * e))

    def _true_t(self) -> np.ndarray:
        """Temperatures [K] through the exact enthalpy of c_p(T).

        Within a frozen interval the scheme advances with the capacity C_f = m c_p(T_f), so
        its temperatures ``self.T`` carry the energy change C_f (T - T_f) exactly but read it
        with the frozen c_p. The true temperature has the same enthalpy change through
        c_p(T) = c0 + c1 T: c_p(T_f) d + c1 d^2 / 2 = c_p(T_f) (T - T_f). The difference is
        c1 dT^2 / (2 c_p), below 0.1 K for the refreeze tolerance; it is applied at every
        refreeze, so energy is conserved exactly and the dynamics lag by one interval at most.
        """
        c = self._coef
        c1 = self.params.specific_heat_slope_j_per_kg_k2
        if c is None or c1 == 0.0:
            return self.T
        tf, cpf = c["tf"], c["cpf"]
        e = cpf * (self.T - tf)
        return tf + (2.0 * e) / (cpf + np.sqrt(cpf * cpf + (2.0 * c1) * e))

    def _freeze(self) -> None:
        p = self.params
        tf = self.T.copy()
        k = p.conductivity_w_per_m_k + p.conductivity_slope_w_per_m_k2 * tf
        k[self._ns_idx] = self._ns_k
        C = self.mass * (p.specific_heat_j_per_kg_k + p.specific_heat_slope_j_per_kg_k2 * tf) + self._cdummy
        ia, ib, n = self._link_from, self._link_to, self.n_nodes
        G = 1.0 / (self._link_res_from / k[ia] + self._link_res_to / k[ib] + self._ginv)
        kd = self._gpw + np.bincount(ia, G, n) + np.bincount(ib, G, n)
        fb = self._gpw_far.copy()
        # Boundary rows: each loss is linear in its node temperature, loss = w T - b [W].
        ts_k = p.plate_temperature_k
        plate = []
        for j, rpl, rl, owner in self._plate_rows:
            g = 1.0 / (rl / float(k[j]) + rpl)
            kd[j] += g
            fb[j] += g * ts_k
            plate.append((j, g, g * ts_k, owner))
        te, hc = p.ambient_temperature_k, p.convection_w_per_m2_k
        te4 = te**4
        top = []
        for j, area, eps, rhi, owner in self._top_rows:
            tl = float(tf[j])
            es = eps * _SIGMA * area
            ghalf = float(k[j]) / rhi
            tl3 = tl**3
            b = hc * area + 4.0 * es * tl3
            a = -hc * area * te - es * (3.0 * tl3 * tl + te4)
            s_w, s_b = ghalf / (ghalf + b), a / (ghalf + b)
            # surface Ts = s_w T - s_b; convection hc A (Ts - te); radiation linearised at tl
            w_cv, b_cv = hc * area * s_w, hc * area * (s_b + te)
            w_rd = 4.0 * es * tl3 * s_w
            b_rd = 4.0 * es * tl3 * (s_b + tl) - es * (tl3 * tl - te4)
            kd[j] += w_cv + w_rd
            fb[j] += b_cv + b_rd
            top.append((j, w_cv, b_cv, w_rd, b_rd, owner))
        coef = dict(tf=tf, C=C, CB=_BDF_C * C, cpf=C / (self.mass + self._cdummy), G=G, kd=kd, fb=fb,
                    plate=plate, top=top)
        if self._band == 1:
            gf = np.zeros(max(n - 1, 0))
            gf[self._gfull_pos] = G
            coef["gf"] = gf
        self._coef = coef
        self._fact = None

    def _factor(self, h: float) -> None:
        c = self._coef
        bh = _BETA * h
        d = c["C"] + bh * c["kd"]
        G = c["G"]
        n = self.n_nodes
        if n <= self._band:  # the first layer: a 1x1 or 2x2 system
            mat = np.diag(d)
            for _, sel in self._band_sel:
                mat[self._link_to[sel], self._link_from[sel]] = mat[self._link_from[sel], self._link_to[sel]] = -bh * G[sel]
            self._fact = (h, "dense", np.linalg.inv(mat))
        elif self._band == 1:
            e = np.zeros(n - 1)
            e[self._e_pos] = -bh * G
            df, ef, info = lapack.dpttrf(d, e)
            if info != 0:
                raise PlannerError(f"virtual machine: conduction matrix not positive definite (pttrf {info})")
            self._fact = (h, "pt", (df, ef))
        else:
            ab = np.zeros((self._band + 1, n))
            ab[0] = d
            ia = self._link_from
            for o, sel in self._band_sel:
                ab[o, ia[sel]] = -bh * G[sel]
            cb, info = lapack.dpbtrf(ab, lower=1)
            if info != 0:
                raise PlannerError(f"virtual machine: conduction matrix not positive definite (pbtrf {info})")
            self._fact = (h, "pb", cb)

    def _solve(self, rhs: np.ndarray) -> np.ndarray:
        _, kind, f = self._fact
        if kind == "pt":
            return lapack.dpttrs(f[0], f[1], rhs)[0]
        if kind == "pb":
            return lapack.dpbtrs(f, rhs, lower=1)[0]
        return f @ rhs

    def _flush(self) -> None:
        """Book the losses integrated since the last freeze into the per-part accounts."""
        if getattr(self, "_coef", None) is not None:
            if self._tau > 0.0:
                self._acc[2:] += self._pending()
            self.T = self._true_t()
        self._t_integral_ks = np.zeros(self.n_nodes)
        self._tau = 0.0

    def _pending(self) -> np.ndarray:
        """Losses [J] per channel (plate, powder, convection, radiation) and part since the freeze."""
        c, S, tau, npart = self._coef, self._t_integral_ks, self._tau, len(self.parts)
        out = np.zeros((4, npart))
        for j, g, b, owner in c["plate"]:
            out[0, owner] += g * S[j] - b * tau
        out[1] = np.bincount(self._owner, self._gpw * S - self._gpw_far * tau, npart)
        for j, w_cv, b_cv, w_rd, b_rd, owner in c["top"]:
            out[2, owner] += w_cv * S[j] - b_cv * tau
            out[3, owner] += w_rd * S[j] - b_rd * tau
        return out

    def _step(self, h: float, node: int, watts: float) -> bool:
        """One TR-BDF2 step of length h [s], ``watts`` [W] into global ``node`` (-1: none).

        Returns False, changing nothing, if some node would move more than max_change_k.
        """
        p = self.params
        c = self._coef
        if c is None or _drift(self.T, c["tf"], self._watch) > p.refreeze_k:
            self._flush()
            self._freeze()
            c = self._coef
        T = self.T
        if self._fact is None or self._fact[0] != h:
            self._factor(h)
        # r = f - K T: the net heat flow [W] into each node at the step's start
        r = c["fb"] - c["kd"] * T
        if self._band == 1:
            gf = c["gf"]
            r[:-1] += gf * T[1:]
            r[1:] += gf * T[:-1]
        else:
            G, ia, ib = c["G"], self._link_from, self._link_to
            r += np.bincount(ia, G * T[ib], self.n_nodes) + np.bincount(ib, G * T[ia], self.n_nodes)
        if node >= 0:
            r[node] += watts
        bh = _BETA * h
        x1 = self._solve((2.0 * bh) * r)
        x2 = self._solve(c["CB"] * x1 + bh * r)
        if h > _MIN_STEP_S and _drift(x2, None, self._watch) > p.max_change_k:
            return False
        # losses are linear in T while frozen: integrate T with the scheme's stage weights
        S = self._t_integral_ks
        S += h * T
        S += (h * _W_G) * x1
        S += (h * _W_1) * x2
        self._tau += h
        T += x2  # the exact enthalpy is applied at the next refreeze (_true_t)
        return True
