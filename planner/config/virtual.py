"""The ``[virtual]`` section: the virtual machine's physics (docs/virtual-machine.md, "Parameters").

One frozen dataclass, SI units named in every key, so that it maps one to one onto the
``[virtual]`` section of the config. Material data are 316L from Kim (1975); the values
marked *calibrated* were chosen so that the simulated builds show the paper's behaviour (the
calibration and its reasons are in docs/virtual-machine.md); the numerics at the end trade
speed for accuracy and are checked by tests/test_virtual_physics.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from planner.errors import PlannerError


@dataclass(frozen=True)
class VirtualParams:
    """The virtual machine's constants. Temperatures in K, lengths in m, times in s."""

    # --- laser (calibrated) ------------------------------------------------------------------
    absorptivity: float = 0.58
    """Share of the laser power absorbed by the layer, averaged over the layer (*calibrated*)."""
    absorptivity_noise_rel: float = 0.01
    """Relative standard deviation of the absorbed power from layer to layer (seeded)."""

    # --- 316L solid (Kim 1975, ANL-75-55) ------------------------------------------------------
    density_kg_per_m3: float = 7950.0
    """rho of the solid (Kim's correlation near 300 K); held constant, the mass of a layer is fixed."""
    specific_heat_j_per_kg_k: float = 458.98
    """c_p(T) = specific_heat_j_per_kg_k + specific_heat_slope_j_per_kg_k2 * T."""
    specific_heat_slope_j_per_kg_k2: float = 0.1328
    conductivity_w_per_m_k: float = 9.248
    """k(T) = conductivity_w_per_m_k + conductivity_slope_w_per_m_k2 * T."""
    conductivity_slope_w_per_m_k2: float = 0.01571

    # --- powder -----------------------------------------------------------------------------------
    powder_conductivity_w_per_m_k: float = 0.3
    """Effective conductivity of the 316L powder bed (Wei et al. 2018; rises with T)."""
    powder_packing: float = 0.55
    """Packing fraction: a freshly spread layer is layer_thickness / packing thick."""
    powder_loss_length_m: float = 0.015
    """Effective length over which a freshly fused layer loses heat sideways into the powder (*calibrated*)."""
    powder_diffusivity_m2_per_s: float = 3e-7
    """Thermal diffusivity of the powder bed beside the part (*calibrated*, within its physical
    range: k / (packing rho c_p) is 1.3e-7 m^2/s with the cold 0.3 W/(m K), 4e-7 with about
    1 W/(m K) near 500 C): a layer's side loss decays as the powder next to it warms,
    h = k_powder / sqrt(L^2 + pi D age), age since the layer was fused (a wall against a
    semi-infinite medium; 0: a constant k_powder / L at every depth, the first calibration)."""
    powder_far_temperature_k: float = 473.15
    """Temperature of the powder far from the part (the bed sits on the heated plate)."""
    recoat_powder_temperature_k: float = 373.15
    """Temperature of freshly spread powder (the dispenser is not heated)."""

    # --- top surface --------------------------------------------------------------------------------
    convection_w_per_m2_k: float = 15.0
    emissivity_powder: float = 0.4
    """Effective emissivity of the powder-covered top towards the chamber at ambient_temperature_k
    (*calibrated*; powder beds alone are 0.5..0.7, the part's top also sees the warm bed around it)."""
    emissivity_solid: float = 0.3
    """Emissivity of the bare, just-exposed top until the next recoat."""
    ambient_temperature_k: float = 293.15
    """Chamber gas and walls."""

    # --- build plate (plate contact calibrated) -----------------------------------------------------
    plate_temperature_k: float = 473.15
    plate_conductivity_w_per_m_k: float = 16.0
    """1.4301 (304) build plate near 200 C; sets the spreading resistance under a connection."""
    plate_spreading_factor: float = 9.0
    """Multiplies the ideal spreading resistance 1 / (4 k a) under a connection (*calibrated*)."""
    plate_contact_resistance_m2_k_per_w: float = 0.0
    """Contact resistance times area of a connection to the plate (first-layer bond)."""

    # --- supports (calibrated) ----------------------------------------------------------------------
    support_joint_w_per_m2_k: float = 100.0
    """Conductance per area of the support-to-part joint (*calibrated*)."""
    support_powder_loss_factor: float = 0.3
    """Support walls lose heat sideways as through this share of their perimeter: the powder
    in a 0.8 mm gap between two hot walls is itself warm."""

    # --- machine ----------------------------------------------------------------------------------
    recoat_s: float = 10.5

    # --- numerics -----------------------------------------------------------------------------------
    fine_layers: int = 12
    """Top layers that keep one node each."""
    merge_growth: float = 0.25
    """Below them a node may hold up to 1 + merge_growth * (depth - fine_layers) layers (0: never merge)."""
    first_step_s: float = 0.05
    """Time step after a discontinuity (laser on/off, recoat)."""
    step_growth: float = 2.5
    """Factor by which the step grows from one step to the next."""
    max_step_s: float = 1.0
    refreeze_k: float = 20.0
    """k(T), c_p(T) and the radiation are relinearised once a node has moved this far [K]."""
    max_change_k: float = 1000.0
    """A step that would move a node further than this [K] is retried at a quarter length."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise PlannerError(f"virtual.{f.name} = {value!r}: expected a finite number")
        positive = {
            "density_kg_per_m3", "specific_heat_j_per_kg_k", "conductivity_w_per_m_k",
            "powder_conductivity_w_per_m_k", "powder_loss_length_m", "plate_temperature_k",
            "plate_conductivity_w_per_m_k", "ambient_temperature_k", "powder_far_temperature_k",
            "recoat_powder_temperature_k", "first_step_s", "max_step_s", "refreeze_k", "max_change_k",
        }
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise PlannerError(f"virtual.{name} = {getattr(self, name)!r} must be > 0")
        nonneg = {
            "absorptivity_noise_rel", "convection_w_per_m2_k", "plate_contact_resistance_m2_k_per_w", "plate_spreading_factor",
            "support_joint_w_per_m2_k", "support_powder_loss_factor", "powder_diffusivity_m2_per_s", "recoat_s", "merge_growth",
            "specific_heat_slope_j_per_kg_k2", "conductivity_slope_w_per_m_k2",
        }
        for name in nonneg:
            if getattr(self, name) < 0.0:
                raise PlannerError(f"virtual.{name} = {getattr(self, name)!r} must be >= 0")
        for name in ("absorptivity", "powder_packing", "emissivity_powder", "emissivity_solid"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0 or (name in ("absorptivity", "powder_packing") and value == 0.0):
                raise PlannerError(f"virtual.{name} = {value!r} is outside the allowed range (0, 1]")
        if self.absorptivity_noise_rel > 0.2:
            raise PlannerError(f"virtual.absorptivity_noise_rel = {self.absorptivity_noise_rel!r} is above 0.2")
        if int(self.fine_layers) != self.fine_layers or self.fine_layers < 1:
            raise PlannerError(f"virtual.fine_layers = {self.fine_layers!r}: expected a whole number >= 1")
        if self.step_growth < 1.0:
            raise PlannerError(f"virtual.step_growth = {self.step_growth!r} must be >= 1")
        # The virtual machine steps through every layer: a step of 1e-9 s is 1e10 steps a layer
        # (an hour at full CPU for one layer, issue 18); a temperature far outside a build's is a
        # typo that overflows the radiation term.
        if not 1e-4 <= self.first_step_s <= 60.0 or not 1e-3 <= self.max_step_s <= 600.0:
            raise PlannerError(f"virtual.first_step_s = {self.first_step_s!r}, virtual.max_step_s = {self.max_step_s!r}: "
                               "expected 1e-4..60 s and 1e-3..600 s (a layer takes seconds to minutes)")
        for name in ("plate_temperature_k", "ambient_temperature_k", "powder_far_temperature_k",
                     "recoat_powder_temperature_k"):
            value = getattr(self, name)
            if not 273.15 <= value <= 2000.0:
                raise PlannerError(f"virtual.{name} = {value!r} is outside [273.15, 2000] K: a build's temperatures "
                                   "lie between 0 C and 2000 K")
        if self.first_step_s > self.max_step_s:
            raise PlannerError(
                f"virtual.first_step_s = {self.first_step_s!r} is above virtual.max_step_s = {self.max_step_s!r}"
            )

    def replace(self, **changes) -> "VirtualParams":
        """A validated copy with some keys changed; unknown keys are errors."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise PlannerError(f"unknown virtual machine key(s) {', '.join(unknown)}")
        return replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    # --- 316L properties, one place -------------------------------------------------------------

    def conductivity(self, t_k):
        """k [W/(m K)] of the solid at temperatures t_k [K] (array)."""
        return self.conductivity_w_per_m_k + self.conductivity_slope_w_per_m_k2 * t_k

    def specific_heat(self, t_k):
        """c_p [J/(kg K)] at temperatures t_k [K] (array)."""
        return self.specific_heat_j_per_kg_k + self.specific_heat_slope_j_per_kg_k2 * t_k

    def enthalpy(self, t_k):
        """Specific enthalpy [J/kg] relative to the plate temperature, the integral of c_p."""
        c0, c1, ts = self.specific_heat_j_per_kg_k, self.specific_heat_slope_j_per_kg_k2, self.plate_temperature_k
        return c0 * (t_k - ts) + 0.5 * c1 * (t_k * t_k - ts * ts)

    def temperature(self, h_j_per_kg):
        """Inverse of :meth:`enthalpy`: temperature [K] of specific enthalpy h [J/kg] (array)."""
        c0, c1, ts = self.specific_heat_j_per_kg_k, self.specific_heat_slope_j_per_kg_k2, self.plate_temperature_k
        x = h_j_per_kg + c0 * ts + 0.5 * c1 * ts * ts
        # Root of c1/2 T^2 + c0 T - x = 0 in the form without cancellation.
        return 2.0 * x / (c0 + (c0 * c0 + 2.0 * c1 * x) ** 0.5)
