"""The ``[virtual]`` section: the virtual machine's physics (docs/virtual-machine.md, "Parameters").

One frozen dataclass, SI units named in every key, so that it maps one to one onto the
``[virtual]`` section of the config. Material data are 316L from Kim (1975); the values
marked *calibrated* were chosen so that the simulated builds show the paper's behaviour (the
calibration and its reasons are in docs/virtual-machine.md); the numerics at the end trade
speed for accuracy and are checked by tests/test_virtual_physics.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from planner.errors import PlannerError


def _ranged(default: float, lo: float, hi: float, why: str):
    """A key with the range a physical machine never leaves, held against the ``[virtual]``
    section of a config (planner.config checks a field's lo/hi metadata as for its own keys;
    issue 18 row 6: a density of 1e-300 gave a NaN traceback, a loss length of 1e-300 a build
    with no dwell and rc 0). Direct construction (the tests' idealised bars) is not held to it."""
    return field(default=default, metadata=dict(doc=None, lo=lo, hi=hi, lo_open=False, hi_open=False,
                                                choices=None, why=why))


# A layer takes seconds to minutes; the stepping of one simulated minute may take this many
# steps (~40..100 us each: seconds of CPU). The defaults take ~64, the bounds of the step keys
# alone (1e-4 s first, 1e-3 s max, growth 2.5) ~60,000; a step that never grows (growth 1
# from 1e-4 s) 600,000: 7.6 s a layer, the pyramid's run the better part of an hour (issue 18).
MAX_STEPS_PER_MINUTE = 100_000


def steps_per_minute(first_s: float, growth: float, max_s: float, span_s: float = 60.0) -> float:
    """Steps the virtual machine takes over ``span_s`` [s] after a discontinuity: from
    ``first_s`` growing by ``growth`` a step up to ``max_s``."""
    first_s = min(first_s, max_s)
    if growth <= 1.0 or first_s >= max_s:
        return span_s / first_s
    growing = (max_s - first_s) / (growth - 1.0)  # time covered while the step grows to max_s
    if growing >= span_s:
        return math.log1p(span_s * (growth - 1.0) / first_s) / math.log(growth)
    return math.log(max_s / first_s) / math.log(growth) + (span_s - growing) / max_s


@dataclass(frozen=True)
class VirtualParams:
    """The virtual machine's constants. Temperatures in K, lengths in m, times in s."""

    # --- laser (calibrated) ------------------------------------------------------------------
    absorptivity: float = 0.58
    """Share of the laser power absorbed by the layer, averaged over the layer (*calibrated*)."""
    absorptivity_noise_rel: float = 0.01
    """Relative standard deviation of the absorbed power from layer to layer (seeded)."""

    # --- 316L solid (Kim 1975, ANL-75-55) ------------------------------------------------------
    density_kg_per_m3: float = _ranged(7950.0, 500.0, 25000.0,
                                       "metals built by LPBF have 1700 (Mg) .. 19300 (W) kg/m^3")
    """rho of the solid (Kim's correlation near 300 K); held constant, the mass of a layer is fixed."""
    specific_heat_j_per_kg_k: float = _ranged(458.98, 50.0, 5000.0,
                                              "metals built by LPBF have 130 (W) .. 1000 (Al, Mg) J/(kg K)")
    """c_p(T) = specific_heat_j_per_kg_k + specific_heat_slope_j_per_kg_k2 * T."""
    specific_heat_slope_j_per_kg_k2: float = _ranged(0.1328, 0.0, 2.0,
                                                     "c_p of a metal rises by well under 1 J/(kg K) per K (316L: 0.13)")
    conductivity_w_per_m_k: float = _ranged(9.248, 1.0, 500.0,
                                            "metals built by LPBF conduct 6 (Ti-6Al-4V) .. 400 (Cu) W/(m K)")
    """k(T) = conductivity_w_per_m_k + conductivity_slope_w_per_m_k2 * T."""
    conductivity_slope_w_per_m_k2: float = _ranged(0.01571, 0.0, 0.5,
                                                   "k of a metal changes by well under 0.1 W/(m K) per K (316L: 0.016)")

    # --- powder -----------------------------------------------------------------------------------
    powder_conductivity_w_per_m_k: float = _ranged(0.3, 0.01, 10.0,
                                                   "metal powder beds conduct 0.1..1 W/(m K)")
    """Effective conductivity of the 316L powder bed (Wei et al. 2018; rises with T)."""
    powder_packing: float = 0.55
    """Packing fraction: a freshly spread layer is layer_thickness / packing thick."""
    powder_loss_length_m: float = _ranged(0.015, 0.0001, 1.0,
                                          "the side loss acts across 0.1 mm to 1 m of powder (the key is in metres)")
    """Effective length over which a freshly fused layer loses heat sideways into the powder (*calibrated*)."""
    powder_diffusivity_m2_per_s: float = _ranged(3e-7, 0.0, 0.0001,
                                                 "powder beds diffuse heat at ~1e-7 m^2/s, solid metals at up to 1e-4")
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
    convection_w_per_m2_k: float = _ranged(15.0, 0.0, 1000.0,
                                           "the shielding gas flow gives 5..100 W/(m^2 K)")
    emissivity_powder: float = 0.4
    """Effective emissivity of the powder-covered top towards the chamber at ambient_temperature_k
    (*calibrated*; powder beds alone are 0.5..0.7, the part's top also sees the warm bed around it)."""
    emissivity_solid: float = 0.3
    """Emissivity of the bare, just-exposed top until the next recoat."""
    ambient_temperature_k: float = 293.15
    """Chamber gas and walls."""

    # --- build plate (plate contact calibrated) -----------------------------------------------------
    plate_temperature_k: float = 473.15
    plate_conductivity_w_per_m_k: float = _ranged(16.0, 1.0, 500.0,
                                                  "build plates conduct 15 (steel) .. 400 (Cu) W/(m K)")
    """1.4301 (304) build plate near 200 C; sets the spreading resistance under a connection."""
    plate_spreading_factor: float = _ranged(9.0, 0.0, 1000.0,
                                            "a factor on the ideal spreading resistance (calibrated: 9)")
    """Multiplies the ideal spreading resistance 1 / (4 k a) under a connection (*calibrated*)."""
    plate_contact_resistance_m2_k_per_w: float = _ranged(0.0, 0.0, 1.0,
                                                           "a fused first layer's contact is 1e-5..1e-3 m^2 K/W")
    """Contact resistance times area of a connection to the plate (first-layer bond)."""

    # --- supports (calibrated) ----------------------------------------------------------------------
    support_joint_w_per_m2_k: float = _ranged(100.0, 0.0, 10000000.0,
                                              "a joint conducts no better than a layer of solid metal")
    """Conductance per area of the support-to-part joint (*calibrated*)."""
    support_powder_loss_factor: float = _ranged(0.3, 0.0, 1.0,
                                                  "a share of the support walls' perimeter")
    """Support walls lose heat sideways as through this share of their perimeter: the powder
    in a 0.8 mm gap between two hot walls is itself warm."""

    # --- machine ----------------------------------------------------------------------------------
    recoat_s: float = _ranged(10.5, 0.0, 3600.0,
                              "a recoat takes seconds; more than an hour is a typo (minutes? milliseconds?)")

    # --- numerics -----------------------------------------------------------------------------------
    fine_layers: int = 12
    """Top layers that keep one node each."""
    merge_growth: float = _ranged(0.25, 0.0, 100.0,
                                  "nodes hold a few layers more per layer of depth")
    """Below them a node may hold up to 1 + merge_growth * (depth - fine_layers) layers (0: never merge)."""
    first_step_s: float = 0.05
    """Time step after a discontinuity (laser on/off, recoat)."""
    step_growth: float = _ranged(2.5, 1.0, 100.0,
                                 "a step grows by a small factor (2.5) after each")
    """Factor by which the step grows from one step to the next."""
    max_step_s: float = 1.0
    refreeze_k: float = _ranged(20.0, 0.01, 500.0,
                                "the properties are relinearised every few kelvin (20)")
    """k(T), c_p(T) and the radiation are relinearised once a node has moved this far [K]."""
    max_change_k: float = _ranged(1000.0, 1.0, 10000.0,
                                  "a step that moves a node by more is retried shorter; under a kelvin every step is "
                                  "retried and the run never ends")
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
        steps = steps_per_minute(self.first_step_s, self.step_growth, self.max_step_s)
        if steps > MAX_STEPS_PER_MINUTE:
            raise PlannerError(
                f"virtual.first_step_s = {self.first_step_s!r}, virtual.step_growth = {self.step_growth!r}, "
                f"virtual.max_step_s = {self.max_step_s!r}: {steps:,.0f} steps to simulate one minute of a build "
                f"(at most {MAX_STEPS_PER_MINUTE:,}: a layer takes seconds to minutes, and each step some 50 us); "
                "raise virtual.step_growth or virtual.first_step_s"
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
