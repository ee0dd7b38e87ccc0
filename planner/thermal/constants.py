"""The planning model's constants (:class:`ThermalConstants`): material, setup and machine
figures in SI, taken from the config's ``[material]`` section and ``machine.recoat_s`` and kept
in model.json beside the fits they belong to."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from planner.config import Machine, Material, out_of_range
from planner.errors import PlannerError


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
