"""The layer-stack model: a part as a few lumped thermal nodes that follow its top.

The lumped top element (:mod:`planner.thermal.model`) forgets everything below the layer being
built. In LPBF the heat of an exposure diffuses millimetres down within one layer time, so the
interlayer temperature (ILT) carries the history of the sections below. This model keeps that
memory with a fixed-size state per part: nodes over the part's own layer stack, the top one
``depths_m[0]`` deep, each further one thicker (:class:`StackLayout`; five by default), the last
(the bulk) everything below, standing on the build plate. The laser heats the top node, its face
loses heat to the chamber, every node's sides to the powder; the camera's ILT is the top node's
temperature.

Each node's heat capacity, its conduction resistance and its side face are exact sums over its
layers from the layer table (area, contour, layer thickness). Heat flows from node to node
through the part's conductivity, out of every node's side face into the powder (which warms as
it takes the heat: each layer's loss falls as e / sqrt(pi age)), out of the top face to the
chamber by convection and radiation, and into the plate through a constriction (spreading)
conductance ``4 k_plate sqrt(A_1 / pi)`` at the first layer's area A_1. When a layer is fused it
joins the top node (at the powder's temperature, the plate's) and the deepest layer of every
node above the bulk moves one node down, carrying its enthalpy. A node that holds no layer yet
(the first layers of a part) takes no part. docs/planning-model.md says why and how well.

Physical parameters (:class:`StackParams`, SI): effective absorptivity, the powder's
effusivity, top-face convection per area and the plate's spreading conductivity, fitted from
build logs (:mod:`planner.thermal.stackfit`); the part's conductivity and the top's emissivity
from the datasheet (the config). Nothing here knows of a virtual machine.

Within one phase of a layer (exposure, laser off, dwell, the machine's power-change pause) the geometry is fixed and the nodes
obey a linear ODE ``C dx/dt = -K x + q``, solved exactly through the eigen-decomposition of the
symmetric ``C^-1/2 K C^-1/2``::

    x(t) = x_inf + V exp(-lambda t) W (x(0) - x_inf),   x_inf = K^-1 q,   W = V^-1

so a layer is an affine map of the state, and a dwell tau enters only through
``exp(-lambda tau)`` (one exponential per node): the NLP takes it symbolically.

The time line of layer k of a part (as :mod:`planner.thermal.model`): ILT_k is read before its
exposure; the machine pauses if the power changed; the layer joins the stack (remap), is exposed for tau_e at power P, then the laser
spends the other laser time elsewhere and the recoater spreads the next layer (tau_o + tau_c),
the camera reads the pre-dwell temperature, and the dwell tau_idt leads to ILT_{k+1}.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from planner.errors import PlannerError
from planner.thermal.constants import ThermalConstants

def _kernel():
    """The compiled per-layer physics (:mod:`planner.thermal.stackkernel`), imported on first use:
    numba and the cached machine code take ~0.3 s to load, which commands that never evaluate
    the stack model need not pay."""
    from planner.thermal import stackkernel

    return stackkernel


# Dummy diagonal for a node that holds no layer yet: it relaxes to the plate in about a second
# and holds no heat, so it does not change the part; it keeps K invertible.
_EMPTY_RATE = 1.0


@dataclass(frozen=True)
class StackParams:
    """The fitted physical parameters of the stack model, SI units in the names."""

    absorptivity: float = 0.4
    conductivity_w_per_m_k: float = 15.0
    powder_effusivity_w_s05_per_m2_k: float = 400.0
    top_loss_w_per_m2_k: float = 15.0
    plate_conductivity_w_per_m_k: float = 20.0
    emissivity: float = 0.3
    support_joint_w_per_m2_k: float = 0.0

    def to_json_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in self.names()], dtype=float)

    @classmethod
    def from_vector(cls, v) -> "StackParams":
        return cls(**{n: float(x) for n, x in zip(cls.names(), v)})

    @classmethod
    def from_json_dict(cls, data: dict, source: str = "model.json") -> "StackParams":
        if not isinstance(data, dict):
            raise PlannerError(f"{source}: expected a JSON object for the stack model's parameters")
        values = {}
        for name in cls.names():
            v = data.get(name, OPTIONAL_PARAMS.get(name))
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise PlannerError(f"{source}: stack.{name} = {v!r}: expected a finite number")
            lo, hi = PARAM_RANGES[name]
            if not lo <= v <= hi:
                raise PlannerError(f"{source}: stack.{name} = {v!r}: expected a number in [{lo:g}, {hi:g}] ({PARAM_UNITS[name]})")
            values[name] = float(v)
        return cls(**values)


PARAM_UNITS = {
    "absorptivity": "1",
    "conductivity_w_per_m_k": "W/(m K)",
    "powder_effusivity_w_s05_per_m2_k": "W s^0.5/(m^2 K)",
    "top_loss_w_per_m2_k": "W/(m^2 K)",
    "plate_conductivity_w_per_m_k": "W/(m K)",
    "emissivity": "1",
    "support_joint_w_per_m2_k": "W/(m^2 K)",
}
# What each parameter can physically be: a fit that leaves these ranges has met data in other
# units or a log that is not a build; model files are held to them too.
PARAM_RANGES = {
    "absorptivity": (0.01, 1.0),
    "conductivity_w_per_m_k": (0.1, 500.0),
    "powder_effusivity_w_s05_per_m2_k": (0.0, 1e5),
    "top_loss_w_per_m2_k": (0.0, 2000.0),
    "plate_conductivity_w_per_m_k": (0.01, 5000.0),
    "emissivity": (0.0, 1.0),
    "support_joint_w_per_m2_k": (0.0, 1e6),
}


@dataclass(frozen=True)
class StackLayout:
    """Depths of the nodes above the bulk [m], from the top down (the bulk holds the rest): fixed
    numerics, not fitted. Each node below the top is thicker than the one above, as the heat of
    older layers has spread further.

    skin_faces: whether a layer's faces to the powder include, besides its side wall, the part
    of its underside that overhangs powder and the part of its top that the next layer leaves
    under powder (:func:`skin_faces_m2`). Model files written before these faces were counted
    say nothing and keep the side walls only."""

    depths_m: tuple[float, ...] = (0.5e-3, 1.5e-3, 4.0e-3, 10.0e-3)
    skin_faces: bool = True

    @property
    def n_nodes(self) -> int:
        return len(self.depths_m) + 1

    def to_json_dict(self) -> dict:
        return {"depths_m": list(self.depths_m), "skin_faces": self.skin_faces}

    @classmethod
    def from_json_dict(cls, data: dict, source: str = "model.json") -> "StackLayout":
        depths = data.get("depths_m") if isinstance(data, dict) else None
        if not isinstance(depths, list) or not depths or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and 1e-6 <= v <= 1.0 for v in depths
        ):
            raise PlannerError(f"{source}: layout.depths_m = {depths!r}: expected a list of depths in [1e-06, 1] m")
        skins = data.get("skin_faces", False)
        if not isinstance(skins, bool):
            raise PlannerError(f"{source}: layout.skin_faces = {skins!r}: expected true or false")
        return cls(tuple(float(v) for v in depths), skins)


# Parameters a model file may leave out, with the value that leaves the model as it was before
# they existed: no heat path through supports.
OPTIONAL_PARAMS = {"support_joint_w_per_m2_k": 0.0}
# The parameters a build log identifies; the others come from the datasheet (config.material).
FITTED = ("absorptivity", "powder_effusivity_w_s05_per_m2_k", "top_loss_w_per_m2_k", "plate_conductivity_w_per_m_k")
# Identified only by a log of a part standing on supports (support_area_mm2 > 0 under it).
SUPPORT_FITTED = ("support_joint_w_per_m2_k",)
# Where the fit starts it [W/(m^2 K)]: the order of a sintered contact's conductance, nothing
# more (the fit works in its logarithm).
SUPPORT_JOINT_START_W_PER_M2_K = 300.0
FROM_CONFIG = {"conductivity_w_per_m_k": "material.conductivity_w_per_m_k", "emissivity": "material.emissivity"}


@dataclass(frozen=True)
class StackModel:
    """A layer-stack model: its parameters, the node layout, and which parameters were fitted."""

    params: StackParams
    layout: StackLayout = StackLayout()
    fitted: tuple[str, ...] = FITTED

    @classmethod
    def from_config(cls, cfg, params: StackParams | None = None) -> "StackModel":
        """Default (or given) parameters with the datasheet's conductivity and emissivity."""
        base = params or StackParams()
        d = base.to_json_dict()
        d["conductivity_w_per_m_k"] = cfg.material.conductivity_w_per_m_k
        d["emissivity"] = cfg.material.emissivity
        return cls(StackParams(**d))

    @classmethod
    def for_logs(cls, cfg, stacks: list["PartStack"]) -> "StackModel":
        """The start of a fit to logs of parts with these stacks: :meth:`from_config`, and the
        support joint fitted too when a part stands on supports (else it stays 0: no log
        could tell it)."""
        model = cls.from_config(cfg)
        if not any(s.supported for s in stacks):
            return model
        d = model.params.to_json_dict()
        d["support_joint_w_per_m2_k"] = SUPPORT_JOINT_START_W_PER_M2_K
        return cls(StackParams(**d), model.layout, FITTED + SUPPORT_FITTED)

    @property
    def support_calibrated(self) -> bool:
        """Whether the heat path through supports was fitted (from a log of a supported part)."""
        return "support_joint_w_per_m2_k" in self.fitted

    def to_json_dict(self) -> dict:
        return {"family": "stack", "params": self.params.to_json_dict(), "units": dict(PARAM_UNITS),
                "layout": self.layout.to_json_dict(), "fitted": list(self.fitted)}

    @classmethod
    def from_json_dict(cls, data: dict, source: str = "model.json") -> "StackModel":
        if not isinstance(data, dict):
            raise PlannerError(f"{source}: stack: expected a JSON object")
        params = StackParams.from_json_dict(data.get("params"), source)
        layout = StackLayout.from_json_dict(data.get("layout"), source)
        fitted = data.get("fitted", list(FITTED))
        if not isinstance(fitted, list) or any(f not in StackParams.names() for f in fitted):
            raise PlannerError(f"{source}: stack.fitted = {fitted!r}: expected names of stack parameters")
        return cls(params, layout, tuple(fitted))

    def systems(self, table, mat: ThermalConstants, parts=None) -> list["StackSystem"]:
        """One :class:`StackSystem` per part of a ``LayerTable``, in ``parts`` order (default
        ``table.parts``)."""
        return [stack_system(PartStack.from_table(table, p), self.params, mat, self.layout)
                for p in (table.parts if parts is None else parts)]


@dataclass(frozen=True)
class PartStack:
    """One part's layer geometry, arrays of shape (n_layers,), SI.

    area_m2: fused cross-section; perimeter_m: its contour; thickness_m: layer thickness;
    joint_area_m2: the cross-section of the support walls that end under this layer (the
    support's section in the layer below less its own), where the part rests on them; None:
    no supports.
    """

    area_m2: np.ndarray
    perimeter_m: np.ndarray
    thickness_m: np.ndarray
    joint_area_m2: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.area_m2)

    @property
    def joints_m2(self) -> np.ndarray:
        """joint_area_m2, zeros without supports, (n_layers,) [m^2]."""
        return np.zeros(len(self)) if self.joint_area_m2 is None else np.asarray(self.joint_area_m2, dtype=float)

    @property
    def supported(self) -> bool:
        return bool(np.any(self.joints_m2 > 0))

    def head(self, n: int) -> "PartStack":
        """The first n layers."""
        j = None if self.joint_area_m2 is None else self.joint_area_m2[:n]
        return PartStack(self.area_m2[:n], self.perimeter_m[:n], self.thickness_m[:n], j)

    @classmethod
    def from_table(cls, table, part: str) -> "PartStack":
        """From a ``LayerTable``'s rows of ``part`` (layers in order)."""
        t = table.of_part(part)
        order = np.argsort(np.asarray(t.layer))
        z = np.asarray(t.z_mm, dtype=float)[order] * 1e-3
        area = np.asarray(t.area_mm2, dtype=float)[order] * 1e-6
        perim = np.asarray(t.contour_mm, dtype=float)[order] * 1e-3
        joints = support_joints_m2(np.asarray(t.support_area_mm2, dtype=float)[order] * 1e-6)
        return cls(area, perim, layer_thickness_m(z), joints)


def skin_faces_m2(stack: "PartStack") -> np.ndarray:
    """Each layer's horizontal faces to the powder [m^2], (n,): the part of its underside that
    overhangs the layer below and does not rest on supports (the first layer stands on the
    plate), and the part of its top that the next layer leaves uncovered, which the recoater
    covers with powder (the last layer's top is the top face). From the sections' areas only,
    as layers.csv holds them: exact where each section contains the one below or lies inside
    it, a lower bound where they cross."""
    a = stack.area_m2
    if len(a) == 0:
        return np.zeros(0)
    grown = np.maximum(np.diff(a, prepend=a[0]), 0.0)
    under = np.maximum(grown - stack.joints_m2, 0.0)
    uncovered = np.maximum(-np.diff(a, append=a[-1]), 0.0)
    return under + uncovered


def support_joints_m2(support_area_m2: np.ndarray) -> np.ndarray | None:
    """Per layer, the section [m^2] of the support walls that end below it, from the supports'
    section in each layer (n,) [m^2]: walls stop where they meet the part, so what the layer
    below had and this one has not rests under this layer. None when there are no supports."""
    s = np.asarray(support_area_m2, dtype=float)
    if not np.any(s > 0):
        return None
    return np.maximum(np.concatenate([[0.0], s[:-1] - s[1:]]), 0.0)


def parts_on_uncalibrated_supports(planning, table) -> list[str]:
    """The parts of a ``LayerTable`` that rest on supports which the planning model has no heat
    path for (a lumped model, or a stack model whose support joint no log identified): their
    ILT over the supported layers is predicted too hot (docs/model-transfer.md)."""
    if isinstance(planning, StackModel) and planning.params.support_joint_w_per_m2_k > 0.0:
        return []
    return [p for p in table.parts if PartStack.from_table(table, p).supported]


def uncalibrated_supports_warning(parts: list[str]) -> str:
    """The one line predict and optimize show for :func:`parts_on_uncalibrated_supports`."""
    return (f"{', '.join(parts)} rest(s) on supports that the model has no heat path for (support_joint_w_per_m2_k "
            "not fitted): the ILT there is likely predicted too hot; fit a log of a supported build too "
            "(planner fit A.csv B.csv --table A_LAYERS.csv --table B_LAYERS.csv)")


def layer_thickness_m(z_m: np.ndarray) -> np.ndarray:
    """Layer thicknesses [m] from the layers' mid-plane heights z_m [m], shape (n,)."""
    z = np.asarray(z_m, dtype=float)
    if z.size == 1:
        return np.array([2.0 * z[0]])
    dz = np.diff(z)
    return np.concatenate([[2.0 * z[0] if z[0] > 0 else dz[0]], dz])


@dataclass(frozen=True)
class StackMaps:
    """Per-layer linear algebra of one part, arrays with a leading layer axis (n_layers).

    remap (n, nn, nn), remap_offset_k (n, nn): the state when layer k joins the stack, from the
    state before it. modes_v, modes_w (n, nn, nn), rates_per_s (n, nn): the phase propagator
    V exp(-lambda t) W. x_inf_k (n, nn): the laser-off asymptote; gain_k_per_w (n, nn): the
    laser-on asymptote's shift per W of laser power.
    """

    remap: np.ndarray
    remap_offset_k: np.ndarray
    modes_v: np.ndarray
    modes_w: np.ndarray
    rates_per_s: np.ndarray
    x_inf_k: np.ndarray
    gain_k_per_w: np.ndarray

    def __len__(self) -> int:
        return len(self.rates_per_s)

    def propagator(self, t_s) -> np.ndarray:
        """V exp(-lambda t) W per layer, (n, nn, nn), for durations t_s [s] of shape (n,) or scalar."""
        t = np.broadcast_to(np.asarray(t_s, dtype=float), (len(self),))
        decay = np.exp(-self.rates_per_s * t[:, None])
        return (self.modes_v * decay[:, None, :]) @ self.modes_w


def radiation_w_per_m2_k(emissivity: float, t_k, ambient_k: float):
    """Radiation from a face at t_k [K] to surroundings at ambient_k [K] as a conductance per
    area [W/(m^2 K)]: eps sigma (T^2 + T_e^2)(T + T_e), exact at t_k (the secant of T^4)."""
    return _kernel().radiation(float(emissivity), np.asarray(t_k, dtype=float), float(ambient_k))


def node_layers(layout: StackLayout, thickness_m: np.ndarray) -> np.ndarray:
    """Layers per node above the bulk (n_nodes - 1,), from the layout's depths and the mean
    layer thickness; at least one each."""
    t = float(np.mean(thickness_m)) if len(thickness_m) else 1.0
    return np.maximum(1, np.round(np.asarray(layout.depths_m) / t)).astype(int)


@dataclass(frozen=True)
class StackSystem:
    """The linear system of every layer of one part without its state-dependent losses.

    conductance (n, nn, nn) [W/K] and source (n, nn) [W]: K and q of ``C dx/dt = -K x + q``
    with the laser off, through the part, into the plate and by convection from the top, but
    without the powder's loss (it depends on the layers' ages) and the top's radiation (on its
    temperature); capacity (n, nn) [J/K] (1 for a node without layers); top_area_m2 (n,);
    side_area_m2 (n,): each layer's faces to the powder (side wall, and the skins with
    ``layout.skin_faces``); node_start (nn,): the depth in layers
    at which each node starts; remap (n, nn, nn) and remap_offset_k (n, nn): the state when
    the layer joins the stack; absorbed (nn,): absorbed power per W of laser power [1].
    """

    conductance: np.ndarray
    source: np.ndarray
    capacity: np.ndarray
    top_area_m2: np.ndarray
    side_area_m2: np.ndarray
    node_start: np.ndarray
    remap: np.ndarray
    remap_offset_k: np.ndarray
    absorbed: np.ndarray
    params: StackParams
    plate_k: float
    ambient_k: float
    initial_k: float

    def __len__(self) -> int:
        return len(self.top_area_m2)

    @property
    def n_nodes(self) -> int:
        return len(self.node_start)


def powder_contact(age_s, params: StackParams):
    """The powder's loss per side area [W/(m^2 K)] next to a layer fused age_s [s] ago.

    The powder around a layer warms as it takes the layer's heat: a face held against a
    semi-infinite medium of effusivity e = sqrt(k rho c) loses e / sqrt(pi t) per kelvin after
    a time t in contact.
    """
    return _kernel().powder_contact(np.asarray(age_s, dtype=float), float(params.powder_effusivity_w_s05_per_m2_k))


def side_exposure(system: StackSystem, fused_at_s) -> np.ndarray:
    """Each node's side face weighted by its layers' contact time, sum s_j / sqrt(pi (age_j +
    t_c)) [m^2 s^-0.5], at every layer, (n, nn), for layers fused at fused_at_s (n,) [s]: the
    powder's loss is the effusivity times this (it depends on the schedule, not on the
    parameters, so a fit computes it once)."""
    unit = StackParams(powder_effusivity_w_s05_per_m2_k=1.0)
    return _side_sum(system.side_area_m2, system.node_start, fused_at_s, unit)


def side_loss_w_per_k(system: StackSystem, fused_at_s) -> np.ndarray:
    """Each node's loss to the powder [W/K] at every layer, (n, nn), for layers fused at the
    times fused_at_s (n,) [s] (layer i's loss evaluated when it is fused)."""
    return _side_sum(system.side_area_m2, system.node_start, fused_at_s, system.params)


def _side_sum(s, node_start, fused_at_s, params: StackParams, rows=None) -> np.ndarray:
    """Each node's sum of side face times :func:`powder_contact` at the layers' ages, (...,
    len(rows), nn), at the layers ``rows`` (default: every layer; layer i counts layers 0..i,
    fused at fused_at_s (n,) [s]); s: side faces [m^2], (n,) or (..., n) for several parts on
    one plate's clock (:func:`planner.thermal.stackkernel.side_row`, row by row)."""
    start = np.ascontiguousarray(fused_at_s, dtype=float)
    s = np.asarray(s, dtype=float)
    rows = np.arange(s.shape[-1]) if rows is None else np.asarray(rows)
    flat = np.ascontiguousarray(s.reshape(-1, s.shape[-1]))
    out = _kernel().side_rows(flat, np.ascontiguousarray(node_start, dtype=np.int64), start,
                              np.ascontiguousarray(rows, dtype=np.int64), float(params.powder_effusivity_w_s05_per_m2_k))
    return out.reshape(s.shape[:-1] + out.shape[1:])


def _with_losses(system: StackSystem, K, q, g_side, g_rad):
    """Copies of K and q (one layer's, or every layer's on a leading axis) with the powder's loss
    g_side (..., nn) [W/K] toward the plate's temperature and the top's radiation g_rad (...)
    [W/K] toward the chamber's added (:func:`planner.thermal.stackkernel.add_losses`)."""
    K, q = np.array(K, dtype=float), np.array(q, dtype=float)
    nn = system.n_nodes
    flat_k, flat_q = K.reshape(-1, nn, nn), q.reshape(-1, nn)
    gs = np.broadcast_to(np.asarray(g_side, float), q.shape).reshape(-1, nn)
    gr = np.broadcast_to(np.asarray(g_rad, float), q.shape[:-1]).reshape(-1)
    _kernel().add_losses_batch(flat_k, flat_q, np.ascontiguousarray(gs), np.ascontiguousarray(gr),
                               float(system.plate_k), float(system.ambient_k))
    return K, q


def support_joint_w_per_k(stack: PartStack, params: StackParams) -> np.ndarray:
    """Each layer's conductance [W/K] to the plate through the support walls it rests on, (n,):
    the joint (support_joint_w_per_m2_k per area of wall section) in series with the walls'
    own conduction down to the plate (the part's conductivity over the layer's height). The
    walls' heat capacity and their loss to the powder are left out: thin walls that the joint
    limits follow the plate closely."""
    h = params.support_joint_w_per_m2_k
    joints = stack.joints_m2
    if h <= 0.0 or not np.any(joints > 0):
        return np.zeros(len(stack))
    height = np.cumsum(stack.thickness_m) - stack.thickness_m  # from the plate to the layer's underside
    return joints * h / (1.0 + h * height / params.conductivity_w_per_m_k)


def stack_system(stack: PartStack, params: StackParams, mat: ThermalConstants, layout: StackLayout = StackLayout()) -> StackSystem:
    """The per-layer linear system of one part for these parameters (numpy, vectorised over layers)."""
    n = len(stack)
    nn = layout.n_nodes
    a, per, t = stack.area_m2, stack.perimeter_m, stack.thickness_m
    rho_c = mat.specific_heat_j_per_kg_k * mat.density_kg_per_m3
    cap = rho_c * t * a  # [J/K] per layer
    res = t / np.maximum(a, 1e-18)  # [1/m]: resistance times conductivity
    zero = np.zeros(1)
    c_cum, r_cum = (np.concatenate([zero, np.cumsum(v)]) for v in (cap, res))

    i = np.arange(n)
    # Node j of layer i holds layers [lo_j, hi_j) (0-based; empty when lo >= hi); the last node
    # (the bulk) everything below the others.
    edges = np.concatenate([[0], np.cumsum(node_layers(layout, t))])  # (nn,): depth of each node's top, in layers
    hi = np.maximum(0, i[:, None] + 1 - edges[None, :])  # (n, nn)
    lo = np.concatenate([hi[:, 1:], np.zeros((n, 1), dtype=int)], axis=1)
    C = c_cum[hi] - c_cum[lo]
    R = (r_cum[hi] - r_cum[lo]) / params.conductivity_w_per_m_k
    present = hi > lo  # (n, nn)

    # Conductances [W/K]: between neighbours, and from the deepest present node to the plate
    # through its half node and the constriction into the plate.
    half = 0.5 * R
    with np.errstate(divide="ignore"):
        g_link = np.where(present[:, 1:], 1.0 / (half[:, :-1] + half[:, 1:]), 0.0)  # (n, nn - 1)
    r_plate = 1.0 / (4.0 * params.plate_conductivity_w_per_m_k * math.sqrt(max(a[0], 1e-18) / math.pi))
    deepest = present.sum(axis=1) - 1
    g_plate = 1.0 / (half[i, deepest] + r_plate)
    g_top = params.top_loss_w_per_m2_k * a
    u_cum = np.concatenate([zero, np.cumsum(support_joint_w_per_k(stack, params))])
    g_support = u_cum[hi] - u_cum[lo]  # (n, nn): through the supports under each node's layers

    K = np.zeros((n, nn, nn))
    diag = np.zeros((n, nn))
    diag[:, 0] += g_top
    diag += g_support
    diag[:, :-1] += g_link
    diag[:, 1:] += g_link
    diag[i, deepest] += g_plate
    K[:, np.arange(nn), np.arange(nn)] = diag
    K[:, np.arange(nn - 1), np.arange(1, nn)] = -g_link
    K[:, np.arange(1, nn), np.arange(nn - 1)] = -g_link
    t_s, t_e = mat.plate_temperature_k, mat.ambient_temperature_k
    q = np.zeros((n, nn))
    q[:, 0] += g_top * t_e
    q[i, deepest] += g_plate * t_s
    q += g_support * t_s
    # A node without layers: decoupled, relaxing to T_s, holding nothing that matters.
    empty = ~present
    idx_n, idx_j = np.nonzero(empty)
    K[idx_n, idx_j, idx_j] = _EMPTY_RATE
    q[empty] = _EMPTY_RATE * t_s
    C_eff = np.where(present, C, 1.0)

    # Remap: layer i joins the top at the powder's temperature (T_s); the deepest layer of every
    # node above the bulk moves one node down with its enthalpy.
    c_prev = np.vstack([np.zeros((1, nn)), C[:-1]])  # node capacities before layer i joined
    below = i[:, None] - edges[None, 1:]
    leaving = np.where(below >= 0, cap[np.maximum(below, 0)], 0.0)  # (n, nn - 1)
    leave_out = np.concatenate([leaving, np.zeros((n, 1))], axis=1)
    come_in = np.concatenate([cap[:, None], leaving], axis=1)
    M = np.zeros((n, nn, nn))
    M[:, np.arange(nn), np.arange(nn)] = np.where(present, (c_prev - leave_out) / C_eff, 1.0)
    M[:, np.arange(1, nn), np.arange(nn - 1)] = np.where(present[:, 1:], come_in[:, 1:] / C_eff[:, 1:], 0.0)
    m = np.zeros((n, nn))
    m[:, 0] = cap * t_s / C_eff[:, 0]
    absorbed = np.zeros(nn)
    absorbed[0] = params.absorptivity
    side = per * t + (skin_faces_m2(stack) if layout.skin_faces else 0.0)
    return StackSystem(K, q, C_eff, a, side, edges, M, m, absorbed, params, t_s, t_e, mat.initial_temperature_k)


def _modes(K, q, capacity, absorbed):
    """Eigen-decomposition of C^-1 K (stacked (..., nn, nn)) and the asymptotes: (V, W, rates,
    x_inf, gain) with C^-1 K = V diag(rates) W, x_inf = K^-1 q, gain = K^-1 absorbed
    (:func:`planner.thermal.stackkernel.modes`, layer by layer)."""
    q = np.asarray(q, float)
    shape, nn = q.shape[:-1], q.shape[-1]
    out = _kernel().modes_batch(np.ascontiguousarray(np.broadcast_to(K, shape + (nn, nn))).reshape(-1, nn, nn),
                                np.ascontiguousarray(q).reshape(-1, nn),
                                np.ascontiguousarray(np.broadcast_to(capacity, shape + (nn,))).reshape(-1, nn),
                                np.ascontiguousarray(absorbed, dtype=float))
    V, W, rates, x_inf, gain = out
    return (V.reshape(shape + (nn, nn)), W.reshape(shape + (nn, nn)), rates.reshape(shape + (nn,)),
            x_inf.reshape(shape + (nn,)), gain.reshape(shape + (nn,)))


def loaded_system(system: StackSystem, top_k, fused_at_s, exposure_m2_s05=None) -> tuple[np.ndarray, np.ndarray]:
    """K (n, nn, nn) and q (n, nn) of every layer with the powder's loss (layers fused at
    fused_at_s (n,) [s], or their :func:`side_exposure` if given) and the top's radiation at
    top_k (n,) [K] added."""
    n = len(system)
    if exposure_m2_s05 is None:
        exposure_m2_s05 = side_exposure(system, fused_at_s)
    g_side = system.params.powder_effusivity_w_s05_per_m2_k * exposure_m2_s05
    g_rad = radiation_w_per_m2_k(system.params.emissivity, np.broadcast_to(np.asarray(top_k, float), (n,)),
                                 system.ambient_k) * system.top_area_m2
    return _with_losses(system, system.conductance, system.source, g_side, g_rad)


def stack_maps(system: StackSystem, top_k, fused_at_s, exposure_m2_s05=None) -> StackMaps:
    """The per-layer maps with the top's radiation at top_k (n,) [K] (the secant of T^4 there)
    and the powder loss for layers fused at fused_at_s (n,) [s]: exact for that schedule and a
    top at those temperatures (what the fit and the NLP use; :func:`simulate_plate` evaluates
    both as it goes)."""
    K, q = loaded_system(system, top_k, fused_at_s, exposure_m2_s05)
    V, W, rates, x_inf, gain = _modes(K, q, system.capacity, system.absorbed)
    return StackMaps(system.remap, system.remap_offset_k, V, W, rates, x_inf, gain)


def fused_times_s(layer_time_s) -> np.ndarray:
    """When each layer is fused [s] from the layers' periods (n,) [s] (the first at 0)."""
    lt = np.asarray(layer_time_s, dtype=float)
    return np.concatenate([[0.0], np.cumsum(lt)[:-1]])


@dataclass(frozen=True)
class StackLayerMaps:
    """The whole layer as x_next = A x + a (+ P g), for fixed exposure, off time and dwell.

    Arrays (n, nn, nn) and (n, nn); the ILT of layer k is ``x[0]`` before layer k's map.
    ``pre`` / ``pre_offset_k`` / ``pre_gain_k_per_w`` give the pre-dwell state the same way.
    """

    pre: np.ndarray
    pre_offset_k: np.ndarray
    pre_gain_k_per_w: np.ndarray
    full: np.ndarray
    full_offset_k: np.ndarray
    full_gain_k_per_w: np.ndarray


def layer_maps(maps: StackMaps, exposure_s, off_s, idt_s, pause_s=0.0) -> StackLayerMaps:
    """Compose the pause before the exposure (pause_s: the machine's power change, after the ILT
    is read), remap, exposure (exposure_s), laser off (off_s: other laser time + recoat) and
    dwell (idt_s) of every layer into one affine map each; arrays (n,) [s]."""
    pe = maps.propagator(exposure_s)
    po = maps.propagator(off_s)
    pd = maps.propagator(idt_s)
    pp = maps.propagator(pause_s)
    eye = np.eye(maps.rates_per_s.shape[1])[None]
    xi, g = maps.x_inf_k, maps.gain_k_per_w

    def mv(A, x):
        return np.einsum("nij,nj->ni", A, x)

    # Pause: x_p = x_inf + pp (x - x_inf); then x_s = M x_p + m. Exposure: x_e = x_inf + P g +
    # pe (x_s - x_inf - P g); laser off: x_o = x_inf + po (x_e - x_inf). Together:
    # x_o = po pe M pp x + [po pe (M (I - pp) x_inf + m - x_inf) + x_inf] + P [po (I - pe) g].
    pope = po @ pe
    mpp = maps.remap @ pp
    a_pre = pope @ mpp
    c_pre = mv(pope, mv(maps.remap - mpp, xi) + maps.remap_offset_k - xi) + xi
    g_pre = mv(po @ (eye - pe), g)
    a_full = pd @ a_pre
    c_full = mv(pd, c_pre - xi) + xi
    g_full = mv(pd, g_pre)
    return StackLayerMaps(a_pre, c_pre, g_pre, a_full, c_full, g_full)


@dataclass(frozen=True)
class StackTrajectory:
    """A forward simulation of one part: ilt_k (n,) before each layer, pre_idt_k (n,) after its
    recoat, states_k (n + 1, nn) at the start of each layer (the last: after the last dwell)."""

    ilt_k: np.ndarray
    pre_idt_k: np.ndarray
    states_k: np.ndarray


def initial_state(mat: ThermalConstants, layout: StackLayout = StackLayout()) -> np.ndarray:
    """Every node at the part's initial temperature [K], (nn,)."""
    return np.full(layout.n_nodes, mat.initial_temperature_k)


def simulate_maps(maps: StackMaps, power_w, exposure_s, off_s, idt_s, x0, pause_s=0.0) -> StackTrajectory:
    """Forward simulation of one part through fixed maps from state x0 (nn,) [K] (numpy)."""
    n = len(maps)
    p = np.broadcast_to(np.asarray(power_w, dtype=float), (n,))
    lm = layer_maps(maps, exposure_s, off_s, idt_s, pause_s)
    c = lm.full_offset_k + p[:, None] * lm.full_gain_k_per_w
    cp = lm.pre_offset_k[:, 0] + p * lm.pre_gain_k_per_w[:, 0]
    x = np.asarray(x0, dtype=float).copy()
    states = np.empty((n + 1, len(x)))
    pre = np.empty(n)
    A, Ap0 = lm.full, lm.pre[:, 0, :]
    for k in range(n):
        states[k] = x
        pre[k] = Ap0[k] @ x + cp[k]
        x = A[k] @ x + c[k]
    states[n] = x
    return StackTrajectory(states[:n, 0].copy(), pre, states)


def dwell_to_reach(V0, coef, rates, y_inf, y_target) -> float:
    """The first dwell t >= 0 [s] at which y(t) = y_inf + sum_m V0_m coef_m exp(-rates_m t)
    falls to y_target [K]; 0 if y(0) <= y_target, inf if it never does (one layer;
    :func:`planner.thermal.stackkernel.dwell_to_reach`)."""
    return float(_kernel().dwell_to_reach(np.asarray(V0, float), np.asarray(coef, float), np.asarray(rates, float),
                                          float(y_inf), float(y_target)))


def power_change_pauses(power_w, pause_s: float, active=None, tol_w: float = 1e-9) -> np.ndarray:
    """The machine's pause before each plate layer [s], (n_layers,): ``pause_s`` where some
    part's power differs from its power on the layer before (as a machine pauses to upload a
    new power), else 0; none before the first layer. power_w: (n_layers, n_parts) [W]."""
    p = np.asarray(power_w, dtype=float)
    if p.ndim == 1:
        p = p[:, None]
    act = np.ones(p.shape, bool) if active is None else np.asarray(active, bool).reshape(p.shape)
    changed = np.zeros(p.shape[0], dtype=bool)
    changed[1:] = (act[1:] & act[:-1] & (np.abs(p[1:] - p[:-1]) > tol_w)).any(axis=1)
    return np.where(changed, float(pause_s), 0.0)


@dataclass(frozen=True)
class PlateTrajectory:
    """A forward simulation of a plate, arrays (n_layers, n_parts) unless said, NaN where a part
    has no layer: ilt_k before each layer, pre_idt_k after its recoat, idt_needed_s each part's
    own need to reach T_ref (NaN without one, inf if unreachable), idt_s (n_layers,) the dwell
    applied, fused_at_s (n_layers,) when the plate's layers started [s]; states_k: per part
    (n_layers + 1, nn), the nodes before each layer starts (the last: after the last dwell)."""

    ilt_k: np.ndarray
    pre_idt_k: np.ndarray
    idt_needed_s: np.ndarray
    idt_s: np.ndarray
    fused_at_s: np.ndarray
    states_k: list
    power_w: np.ndarray | None = None  # (n_layers, n_parts) [W]: the powers simulated


class PlateStepper:
    """The plate's thermal state carried one layer at a time: what :func:`simulate_plate` loops
    over, and what a running build uses to follow its parts with the applied schedule.

    Each layer is :meth:`expose` (pause, the new layer, exposure, the rest of the scan and the
    recoat: the radiation at the top's temperature when the layer starts, the powder at the
    layers' true ages) then :meth:`dwell`, each one call of the compiled kernel
    (:mod:`planner.thermal.stackkernel`) for all parts. states_k: (n_parts, nn) [K]; fused_at_s
    (n_layers,): when each plate layer started [s]; layer: the next plate layer (0-based).
    """

    def __init__(self, systems: list[StackSystem], recoat_s: float, n_layers: int, x0=None):
        self.systems = systems
        self.recoat_s = float(recoat_s)
        n_parts, nn = len(systems), systems[0].n_nodes
        self.states_k = np.array([np.asarray(x0[j], float) if x0 is not None else np.full(nn, s.initial_k)
                                  for j, s in enumerate(systems)]).reshape(n_parts, nn)
        self.fused_at_s = np.zeros(n_layers)
        self.clock_s = 0.0
        self.layer = 0

        def stacked(name, shape):  # a per-layer array of every part, (n_parts, n_layers, *shape)
            out = np.ones((n_parts, n_layers) + shape)
            for j, s in enumerate(systems):
                v = getattr(s, name)[:n_layers]
                out[j, :len(v)] = v
            return out

        per_layer = (("conductance", (nn, nn)), ("source", (nn,)), ("capacity", (nn,)), ("remap", (nn, nn)),
                     ("remap_offset_k", (nn,)), ("top_area_m2", ()), ("side_area_m2", ()))
        # the kernel's arguments after the schedule's: the stacked systems, then the parameters per part
        self._system_args = tuple(stacked(k, sh) for k, sh in per_layer) + (
            np.array([s.node_start for s in systems], dtype=np.int64),
            np.array([s.params.powder_effusivity_w_s05_per_m2_k for s in systems], float),
            np.array([s.params.emissivity for s in systems], float),
            np.array([s.plate_k for s in systems], float),
            np.array([s.ambient_k for s in systems], float),
            np.array([s.absorbed for s in systems], float))
        # the laser-off modes of the layer in progress (its dwell's), and which parts it exposed
        self._V, self._W = np.empty((n_parts, nn, nn)), np.empty((n_parts, nn, nn))
        self._rates, self._x_inf = np.empty((n_parts, nn)), np.empty((n_parts, nn))
        self._active = np.zeros(n_parts, dtype=bool)
        self._laser_s = 0.0

    def expose(self, power_w, exposure_s, other_laser_s, active, pause_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Plate layer ``layer`` up to its dwell, from the parts' states at its start. power_w,
        exposure_s, other_laser_s, active: (n_parts,) [W, s, s, bool]; pause_s [s] before the
        exposure. Returns (ILT before, temperature after the recoat) [K], (n_parts,), NaN where
        a part has no layer."""
        n_parts = len(self.systems)
        self._active = np.array(active, dtype=bool).reshape(n_parts)
        ilt, pre = np.empty(n_parts), np.empty(n_parts)
        as_f = [np.ascontiguousarray(np.broadcast_to(np.asarray(v, float), (n_parts,))) for v in
                (power_w, exposure_s, other_laser_s)]
        self._laser_s = _kernel().expose(self.layer, self.states_k, self.fused_at_s, self.clock_s, *as_f, self._active,
                                         float(pause_s), self.recoat_s, *self._system_args, self._V, self._W,
                                         self._rates, self._x_inf, ilt, pre, False, self._x_inf)
        return ilt, pre

    def dwell_needed_s(self, t_ref_k) -> np.ndarray:
        """Each exposed part's dwell [s] to fall to its T_ref (t_ref_k (n_parts,) [K]) from the
        end of the recoat: 0 if it is there, inf if it never gets there; NaN without a layer."""
        need = np.empty(len(self.systems))
        t_ref = np.ascontiguousarray(np.broadcast_to(np.asarray(t_ref_k, float), need.shape))
        _kernel().needs(self.states_k, self._active, self._V, self._W, self._rates, self._x_inf, t_ref, need)
        return need

    def dwell(self, idt_s: float) -> None:
        """The layer's dwell [s] with the laser off; the next layer starts after it."""
        d = float(idt_s)
        _kernel().dwell(self.states_k, self._active, self._V, self._W, self._rates, self._x_inf, d)
        self.clock_s += self._laser_s + d
        self._active[:] = False
        self._laser_s = 0.0
        self.layer += 1

    def to_json_dict(self) -> dict:
        """The state between layers (after a :meth:`dwell`), plain JSON."""
        return {"states_k": self.states_k.tolist(), "fused_at_s": self.fused_at_s[: self.layer].tolist(),
                "clock_s": self.clock_s, "layer": self.layer}

    def restore(self, data: dict) -> None:
        self.states_k = np.asarray(data["states_k"], float).reshape(self.states_k.shape).copy()
        self.layer = int(data["layer"])
        self.fused_at_s[:] = 0.0
        self.fused_at_s[: self.layer] = data["fused_at_s"]
        self.clock_s = float(data["clock_s"])
        self._active[:] = False
        self._laser_s = 0.0


def simulate_plate(systems: list[StackSystem], power_w, exposure_s, other_laser_s, recoat_s: float, active,
                   idt_s=None, t_ref_k=None, max_idt_s: float = math.inf, x0=None, pause_s=None,
                   power_window_w=None, rule_from: int = 0) -> PlateTrajectory:
    """Forward simulation of every part of a plate layer by layer (:class:`PlateStepper`'s
    kernel, in one compiled loop), with each layer's radiation at its top temperature when the
    layer starts and the powder loss at the layers' true ages.

    power_w, exposure_s, other_laser_s, active: (n_layers, n_parts) [W, s, s, bool]; a part's
    layer i is plate layer i. The dwell is plate-wide: ``idt_s`` (n_layers,) [s] given, or,
    with ``t_ref_k`` (n_parts,) [K], the cooling mode: after each recoat the plate waits until
    every part is at or below its T_ref, at most ``max_idt_s``. x0: (n_parts, nn) start states.
    pause_s (n_layers,) [s]: the machine's pause before a layer's exposure, after its ILT is
    read (a power change: :func:`power_change_pauses`); it counts in the layers' time.
    power_window_w (P_low, P_high) [W], with ``t_ref_k`` and without ``idt_s``: the powers are
    chosen layer by layer (``power_w`` is ignored; :attr:`PlateTrajectory.power_w` says them),
    each part's bringing its temperature after the recoat to its T_ref within the window (from
    plate layer ``rule_from`` on, P_low before it), and the plate dwells as in the cooling mode:
    Algorithm 1's switched rule run on this model.
    """
    act = np.ascontiguousarray(np.asarray(active, dtype=bool))
    n_layers, n_parts = act.shape

    def table(v):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(v, dtype=float), (n_layers, n_parts)))

    stepper = PlateStepper(systems, recoat_s, n_layers, x0)
    ilt = np.empty((n_layers, n_parts))
    pre = np.empty((n_layers, n_parts))
    need = np.full((n_layers, n_parts), np.nan)
    dwell = np.zeros(n_layers)
    pauses = np.zeros(n_layers) if pause_s is None else np.ascontiguousarray(
        np.broadcast_to(np.asarray(pause_s, dtype=float), (n_layers,)))
    given = idt_s is not None
    idt = np.ascontiguousarray(np.broadcast_to(np.asarray(idt_s, dtype=float), (n_layers,))) if given else dwell
    t_ref = np.ascontiguousarray(np.broadcast_to(np.asarray(t_ref_k, dtype=float), (n_parts,))) if t_ref_k is not None \
        else np.zeros(n_parts)
    history = np.empty((n_parts, n_layers + 1, systems[0].n_nodes))
    sweep = power_window_w is not None and t_ref_k is not None and not given
    lo, hi = (float(v) for v in power_window_w) if sweep else (0.0, 0.0)
    power = table(0.0 if sweep else power_w).copy()
    _kernel().simulate(stepper.states_k, power, table(exposure_s), table(other_laser_s), act, pauses,
                       stepper.recoat_s, *stepper._system_args, idt, given, t_ref, t_ref_k is not None,
                       float(max_idt_s), history, ilt, pre, need, dwell, stepper.fused_at_s, sweep, lo, hi,
                       int(rule_from))
    return PlateTrajectory(ilt, pre, need, dwell, stepper.fused_at_s, list(history), power)
