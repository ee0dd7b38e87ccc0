"""The configuration: one TOML file, built-in defaults for 316L on the paper's machine.

Every key names its unit. Values are validated on load with a message that names the key,
the value and the allowed range. Stages receive the frozen :class:`Config` and read the
sections they need; nothing else parses TOML.

Resolution order (see :func:`load_config`): built-in defaults, then the workspace's
``config.toml`` if it exists, then an explicit ``--config FILE``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from planner.errors import PlannerError


def _key(default, doc: str, lo=None, hi=None, lo_open=False, hi_open=False, choices=None, why=None):
    """A config field with its documentation and allowed range (inclusive unless *_open);
    ``why`` says what a value outside the range would mean (it ends the error message)."""
    return field(
        default=default,
        metadata=dict(doc=doc, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, choices=choices, why=why),
    )


# Every temperature of a build (the plate, the chamber, the ILT and its reference: the
# material.*_temperature_k keys, optimize.t_ref_k, --t-ref) lies in this range [K]: nothing in an
# LPBF machine is below 0 C, and 2000 K is above the liquidus of the alloys it builds (316L
# ~1700 K, IN718 ~1610 K, Ti-6Al-4V ~1930 K): the part would be molten.
BUILD_T_MIN_K, BUILD_T_MAX_K = 273.15, 2000.0
_BUILD_T_WHY = "a build's temperatures lie between 0 C and 2000 K (above the melting range of LPBF alloys)"


@dataclass(frozen=True)
class Material:
    """Lumped top-element model constants (docs/domain.md, "The planning model"), 316L."""

    # The bounds keep c_p rho dl (the element's heat capacity) and h in what metals and a gas
    # flow can have, so that the model's exponentials neither overflow nor lose every digit.
    specific_heat_j_per_kg_k: float = _key(468.0, "specific heat c_p", 50.0, 5000.0,
                                           why="metals built by LPBF have 130 (W) .. 1000 (Al, Mg) J/(kg K)")
    density_kg_per_m3: float = _key(8000.0, "density rho", 500.0, 25000.0,
                                    why="metals built by LPBF have 1700 (Mg) .. 19300 (W) kg/m^3")
    convection_w_per_m2_k: float = _key(15.0, "top-surface convection coefficient h", 0.0, 1000.0,
                                        why="the shielding gas flow gives 5..100 W/(m^2 K)")
    absorptivity: float = _key(0.4, "laser absorptivity eta (planning model)", 0.0, 1.0, lo_open=True)
    plate_temperature_k: float = _key(473.15, "heated build plate T_s (200 C)", BUILD_T_MIN_K, BUILD_T_MAX_K,
                                      why=_BUILD_T_WHY)
    ambient_temperature_k: float = _key(293.15, "chamber gas T_e", BUILD_T_MIN_K, BUILD_T_MAX_K, why=_BUILD_T_WHY)
    element_height_m: float = _key(0.0006, "lumped element height dl", 1e-6, 0.1,
                                   why="the lumped top element is a few layers to a few mm deep (the key is in metres)")
    initial_temperature_k: float = _key(473.15, "ILT before the first layer T0", BUILD_T_MIN_K, BUILD_T_MAX_K,
                                        why=_BUILD_T_WHY)
    # The layer-stack model (planner.thermal.stack) takes these two from the datasheet: a static
    # calibration build cannot tell them apart from the losses it fits (docs/planning-model.md).
    conductivity_w_per_m_k: float = _key(22.0, "thermal conductivity of the solid part (stack model; 316L at 500..700 C)",
                                         1.0, 500.0, why="metals built by LPBF conduct 6 (Ti-6Al-4V) .. 400 (Cu) W/(m K)")
    emissivity: float = _key(0.3, "effective emissivity of the powder-covered top face toward the chamber (stack model)",
                             0.0, 1.0)


MAX_POWER_W = 20000.0  # one LPBF laser delivers up to a few kW
_POWER_WHY = "an LPBF laser delivers up to a few kW"


@dataclass(frozen=True)
class Process:
    """Scan strategy and process window (docs/domain.md, "Process parameters")."""

    layer_thickness_mm: float = _key(0.03, "powder layer thickness", 0.0, 1.0, lo_open=True)
    hatch_spacing_mm: float = _key(0.1, "distance between hatch vectors", 0.001, 10.0,
                                   why="LPBF hatches are 0.02..0.5 mm apart (a spacing near 0 fills a layer with vectors)")
    hatch_angle_deg: float = _key(0.0, "hatch angle of layer 1", -360.0, 360.0)
    hatch_rotation_deg: float = _key(90.0, "hatch angle added each layer", -360.0, 360.0)
    # Every exposure time is a length over this speed: 1e-300 made a layer of 1e300 s (a run at full
    # CPU for an hour), 1e300 one of no time and no energy (issue 18).
    scan_speed_mm_per_s: float = _key(800.0, "scan speed v (hatch and contour)", 1.0, 20000.0,
                                      why="LPBF scanners move the spot at 10..15000 mm/s")
    contour_passes: int = _key(1, "contour scans around each loop per layer", 0, 10)
    vector_delay_s: float = _key(0.0, "extra time per vector (jump, skywriting)", 0.0, 1.0)
    power_nominal_w: float = _key(150.0, "nominal laser power", 0.0, MAX_POWER_W, lo_open=True, why=_POWER_WHY)
    power_min_w: float = _key(140.0, "process window, lower bound P_low", 0.0, MAX_POWER_W, lo_open=True, why=_POWER_WHY)
    power_max_w: float = _key(200.0, "process window, upper bound P_high", 0.0, MAX_POWER_W, lo_open=True, why=_POWER_WHY)
    support_power_w: float = _key(150.0, "fixed laser power on supports", 0.0, MAX_POWER_W, lo_open=True, why=_POWER_WHY)


# Upper bound on a layer's dwell [s] (machine.max_idt_s, optimize --max-idt): a layer's top
# element cools to within a kelvin of the plate in minutes (c_p rho dl / G is seconds to minutes),
# so a longer cap is a typo, and in closed loop one that holds every layer for ever.
MAX_IDT_LIMIT_S = 3600.0


@dataclass(frozen=True)
class Machine:
    """Timings of the machine (docs/domain.md, "The switched controller")."""

    recoat_s: float = _key(10.5, "recoating time tau_c", 0.0, 3600.0,
                           why="a recoat takes seconds; more than an hour is a typo (minutes? milliseconds?)")
    # A cooling dwell takes a snapshot every snapshot_s up to max_idt_s: the lower bound keeps
    # that loop finite (a real camera cycle is 0.1..2 s).
    snapshot_s: float = _key(0.8, "thermal camera snapshot cycle", 0.01, 60.0,
                             why="a thermal camera cycles in 0.01..60 s")
    controller_pause_s: float = _key(2.0, "pause to upload a new power and restart", 0.0, 3600.0,
                                     why="uploading a power takes seconds; more than an hour is a typo")
    max_idt_s: float = _key(600.0, "cap on the dwell of one layer", 0.0, MAX_IDT_LIMIT_S, lo_open=True,
                            why="0 would allow no dwell, and no layer needs more than an hour to cool to the plate (a typo?)")
    plate_size_mm: float = _key(400.0, "side of the square build plate", 1.0, 5000.0,
                                why="LPBF build plates are 50..800 mm across")


@dataclass(frozen=True)
class Supports:
    """Breakaway line supports (docs/domain.md, "Test geometries")."""

    # Walls or gaps near 0 would fill the area under an overhang with ever more walls.
    wall_mm: float = _key(0.4, "thickness of one support wall", 0.01, 10.0,
                          why="line supports have walls of 0.05..1 mm")
    gap_mm: float = _key(0.8, "free gap between neighbouring walls", 0.01, 50.0,
                         why="line supports have gaps of 0.2..2 mm")
    overhang_deg: float = _key(
        50.0, "faces flatter than this (from the horizontal) get supports", 0.0, 90.0, lo_open=True
    )
    edge_gap_mm: float = _key(
        0.4, "gap left where regions under differently oriented faces meet", 0.0, 10.0
    )


@dataclass(frozen=True)
class Slicing:
    """Limits of the slicer."""

    max_memory_fraction: float = _key(
        0.5, "refuse meshes expected to need more than this share of free memory", 0.0, 1.0, lo_open=True
    )


@dataclass(frozen=True)
class Optimize:
    """The feed-forward plan (planner optimize): objective weights and solver limits."""

    t_ref_k: float = _key(923.15, "reference ILT (650 C, the totem's); --t-ref overrides", BUILD_T_MIN_K, BUILD_T_MAX_K,
                          why=_BUILD_T_WHY)
    buffer_layers: int = _key(100, "first layers at nominal power, no dwell, not tracked", 0, 100000)
    weight_track: float = _key(1.0, "weight of (ILT error / 1 %)^2 per tracked layer", 0.0, None)
    weight_idt_per_s: float = _key(1e-2, "weight of each second of dwell", 0.0, None)
    weight_energy_per_kj: float = _key(1e-3, "weight of each kJ of laser energy", 0.0, None)
    weight_dpower: float = _key(1e-4, "weight of (power change between layers / 10 W)^2", 0.0, None)
    max_iter: int = _key(300, "IPOPT iteration limit", 1, 100000)
    time_limit_s: float = _key(120.0, "wall-clock limit of one solve", 0.0, None, lo_open=True)


@dataclass(frozen=True)
class Controller:
    """The switched heating/cooling controller (planner run --closed-loop), docs/domain.md, "The switched controller"."""

    buffer_layers: int = _key(100, "layers at the feed-forward power before the controller starts", 0, 100000)
    # w = 1, alpha = 0.3: the same tracking as w = 3, alpha = 0.5 with less than half the power
    # swing (docs/control-study.md, "The switched law's defaults"); the camera's ROI mean is
    # already quiet, so averaging layers only adds delay.
    window_layers: int = _key(1, "w: ILT measurements in the moving average y_hat", 1, 1000)
    q_per_k2: float = _key(1.0, "Q: weight of the tracking error", 0.0, None, lo_open=True)
    r_per_w2: float = _key(1e-4, "R: weight of the power deviation from the feed-forward", 0.0, None)
    step: float = _key(0.3, "alpha: step of the feedback-optimisation law", 0.0, 2.0, lo_open=True)
    # A camera that read nothing for this many layers in a row is lost, not faulty: five layers
    # is a minute or two of build, longer than any camera fault the retries ride out.
    camera_loss_layers: int = _key(5, "layers in a row without a reading of a part before the camera counts as lost",
                                   1, 100000)
    on_camera_loss: str = _key("stop", "then: 'stop' the run (resumable) or build on the 'plan' until it reads again; "
                                       "--on-camera-loss overrides", choices=("stop", "plan"))


SECTIONS: dict[str, type] = {
    "material": Material,
    "process": Process,
    "machine": Machine,
    "supports": Supports,
    "slicing": Slicing,
    "optimize": Optimize,
    "controller": Controller,
}


def _runtime_sections() -> dict[str, type]:
    """Sections whose schema lives with the runtime (imported only when a config is loaded, so
    that ``planner --help`` stays light): the camera and the virtual machine's physics."""
    from planner.runtime.camera import CameraParams
    from planner.runtime.virtual.params import VirtualParams

    return {"camera": CameraParams, "virtual": VirtualParams}


@dataclass(frozen=True)
class Config:
    material: Material = field(default_factory=Material)
    process: Process = field(default_factory=Process)
    machine: Machine = field(default_factory=Machine)
    supports: Supports = field(default_factory=Supports)
    slicing: Slicing = field(default_factory=Slicing)
    optimize: Optimize = field(default_factory=Optimize)
    controller: Controller = field(default_factory=Controller)
    camera_section: Any = None  # CameraParams; None: defaults (see .camera)
    virtual_section: Any = None  # VirtualParams; None: defaults (see .virtual)

    @property
    def camera(self):
        return self.camera_section if self.camera_section is not None else _runtime_sections()["camera"]()

    @property
    def virtual(self):
        return self.virtual_section if self.virtual_section is not None else _runtime_sections()["virtual"]()

    def all_sections(self) -> dict[str, Any]:
        out = {name: getattr(self, name) for name in SECTIONS}
        out["camera"] = self.camera
        out["virtual"] = self.virtual
        return out

    def to_dict(self) -> dict[str, dict[str, Any]]:
        out = {}
        for name, section in self.all_sections().items():
            d = dataclasses.asdict(section)
            out[name] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}
        return out

    def replace(self, section: str, **changes) -> "Config":
        """A copy with ``section`` fields changed, validated like a loaded file."""
        data = self.to_dict()
        data[section].update(changes)
        return config_from_dict(data, source="override")


def _check_value(source: str, section: str, f: dataclasses.Field, value: Any) -> Any:
    key = f"{section}.{f.name}"
    meta = f.metadata
    if f.type in ("int", int):
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise PlannerError(f"{source}: {key} = {value!r}: expected a whole number")
    elif f.type in ("float", float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise PlannerError(f"{source}: {key} = {value!r}: expected a number")
        value = float(value)
        if not math.isfinite(value):
            raise PlannerError(f"{source}: {key} = {value!r}: expected a finite number")
    elif f.type in ("str", str):
        if not isinstance(value, str):
            raise PlannerError(f"{source}: {key} = {value!r}: expected a string")
    if meta.get("choices") and value not in meta["choices"]:
        raise PlannerError(f"{source}: {key} = {value!r}: expected one of {', '.join(meta['choices'])}")
    outside = out_of_range(meta, value)
    if outside:
        raise PlannerError(f"{source}: {key} = {value!r} {outside}")
    return value


def out_of_range(meta, value) -> str | None:
    """'is outside the allowed range ...: why' if ``value`` breaks the range in a config field's
    metadata (see _key), else None. model.json's constants are held to the same ranges."""
    lo, hi = meta.get("lo"), meta.get("hi")
    too_low = lo is not None and (value <= lo if meta["lo_open"] else value < lo)
    too_high = hi is not None and (value >= hi if meta["hi_open"] else value > hi)
    if not (too_low or too_high):
        return None
    why = f": {meta['why']}" if meta.get("why") else ""
    return f"is outside the allowed range {_range_text(meta)}{why}"


def _range_text(meta) -> str:
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta["lo_open"] else "["
    right = ")" if meta["hi_open"] else "]"
    if hi is None:
        return f"> {lo}" if meta["lo_open"] else f">= {lo}"
    if lo is None:
        return f"< {hi}" if meta["hi_open"] else f"<= {hi}"
    return f"{left}{lo}, {hi}{right}"


def _check_relations(source: str, cfg: Config) -> None:
    p = cfg.process
    if p.power_min_w > p.power_max_w:
        raise PlannerError(
            f"{source}: process.power_min_w = {p.power_min_w:g} is above process.power_max_w = {p.power_max_w:g}"
        )
    if not p.power_min_w <= p.power_nominal_w <= p.power_max_w:
        raise PlannerError(
            f"{source}: process.power_nominal_w = {p.power_nominal_w:g} is outside the window "
            f"[{p.power_min_w:g}, {p.power_max_w:g}] (process.power_min_w, process.power_max_w)"
        )
    m = cfg.material
    if m.initial_temperature_k < m.ambient_temperature_k:
        raise PlannerError(
            f"{source}: material.initial_temperature_k = {m.initial_temperature_k:g} is below "
            f"material.ambient_temperature_k = {m.ambient_temperature_k:g}"
        )


def config_from_dict(data: dict[str, Any], source: str = "config") -> Config:
    """Build and validate a :class:`Config` from nested dicts; unknown keys are errors."""
    sections = {}
    runtime = _runtime_sections() if any(n in data for n in ("camera", "virtual")) else {}
    known_sections = list(SECTIONS) + ["camera", "virtual"]
    for name, value in data.items():
        if name not in known_sections:
            raise PlannerError(f"{source}: unknown section [{name}] (known: {', '.join(known_sections)})")
        if not isinstance(value, dict):
            raise PlannerError(f"{source}: [{name}] must be a table of keys")
    for name, cls in runtime.items():
        if name not in data:
            continue
        known = {f.name: f for f in fields(cls)}
        values = {}
        for key, value in data[name].items():
            if key not in known:
                raise PlannerError(f"{source}: unknown key {name}.{key} (known: {', '.join(known)})")
            values[key] = _check_value(source, name, known[key], value) if known[key].metadata else value
        try:
            sections[f"{name}_section"] = cls(**values)
        except PlannerError as exc:
            raise PlannerError(f"{source}: {exc.message}") from None
        except (TypeError, ValueError) as exc:
            raise PlannerError(f"{source}: [{name}]: {exc}") from None
    for name, cls in SECTIONS.items():
        given = dict(data.get(name, {}))
        known = {f.name: f for f in fields(cls)}
        values = {}
        for key, value in given.items():
            if key not in known:
                raise PlannerError(f"{source}: unknown key {name}.{key} (known: {', '.join(known)})")
            values[key] = _check_value(source, name, known[key], value)
        sections[name] = cls(**values)
    cfg = Config(**sections)
    _check_relations(source, cfg)
    return cfg


def read_config(path: Path) -> Config:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlannerError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlannerError(f"{path}: cannot read config ({exc.__class__.__name__})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PlannerError(f"{path}: not valid TOML: {exc}") from None
    return config_from_dict(data, source=str(path))


def load_config(work: Path, explicit: Path | None = None) -> tuple[Config, str]:
    """The effective config and where it came from (a path, or ``'built-in defaults'``)."""
    if explicit is not None:
        return read_config(explicit), str(explicit)
    candidate = Path(work) / "config.toml"
    if candidate.exists():
        return read_config(candidate), str(candidate)
    return Config(), "built-in defaults"


def _toml_value(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def to_toml(cfg: Config, commented: bool = False) -> str:
    """The config as TOML; with ``commented``, each key carries its meaning and range."""
    lines = []
    if commented:
        lines += [
            "# planner configuration. Every key names its unit; delete a key to use the default.",
            "# Built-in defaults: 316L on the machine of Kavas et al. (docs/domain.md).",
            "",
        ]
    for name, section in cfg.all_sections().items():
        cls = type(section)
        lines.append(f"[{name}]")
        if commented and cls.__doc__:
            lines.append("# " + " ".join(cls.__doc__.split()))
        for f in fields(cls):
            value = getattr(section, f.name)
            if commented and f.metadata.get("doc"):
                meta = f.metadata
                rng = _range_text(meta) if (meta.get("lo") is not None or meta.get("hi") is not None) else ""
                lines.append(f"# {meta['doc']}" + (f"; allowed {rng}" if rng else ""))
            lines.append(f"{f.name} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)
