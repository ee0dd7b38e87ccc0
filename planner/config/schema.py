"""The whole config: its sections (:data:`SECTIONS`, and ``[camera]`` and ``[virtual]``), the
frozen :class:`Config` the stages receive, and its validation from nested dicts (a TOML file's)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any

from planner.config.controller import Controller
from planner.config.keys import check_value
from planner.config.machine import Machine
from planner.config.material import Material
from planner.config.optimize import Optimize
from planner.config.process import Process
from planner.config.slicing import Slicing
from planner.config.supports import Supports
from planner.errors import PlannerError

SECTIONS: dict[str, type] = {
    "material": Material,
    "process": Process,
    "machine": Machine,
    "supports": Supports,
    "slicing": Slicing,
    "optimize": Optimize,
    "controller": Controller,
}


def _lazy_sections() -> dict[str, type]:
    """The camera's and the virtual machine's sections, imported only when a config has them or
    is asked for them, so that ``planner --help`` stays light (the camera's imports numpy)."""
    from planner.config.camera import CameraParams
    from planner.config.virtual import VirtualParams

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
        return self.camera_section if self.camera_section is not None else _lazy_sections()["camera"]()

    @property
    def virtual(self):
        return self.virtual_section if self.virtual_section is not None else _lazy_sections()["virtual"]()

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
    lazy = _lazy_sections() if any(n in data for n in ("camera", "virtual")) else {}
    known_sections = list(SECTIONS) + ["camera", "virtual"]
    for name, value in data.items():
        if name not in known_sections:
            raise PlannerError(f"{source}: unknown section [{name}] (known: {', '.join(known_sections)})")
        if not isinstance(value, dict):
            raise PlannerError(f"{source}: [{name}] must be a table of keys")
    for name, cls in lazy.items():
        if name not in data:
            continue
        known = {f.name: f for f in fields(cls)}
        values = {}
        for key, value in data[name].items():
            if key not in known:
                raise PlannerError(f"{source}: unknown key {name}.{key} (known: {', '.join(known)})")
            values[key] = check_value(source, name, known[key], value) if known[key].metadata else value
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
            values[key] = check_value(source, name, known[key], value)
        sections[name] = cls(**values)
    cfg = Config(**sections)
    _check_relations(source, cfg)
    return cfg
