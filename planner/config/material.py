"""The ``[material]`` section: the planning model's constants, 316L."""

from __future__ import annotations

from dataclasses import dataclass

from planner.config.bounds import BUILD_T_MAX_K, BUILD_T_MIN_K, BUILD_T_WHY
from planner.config.keys import key

@dataclass(frozen=True)
class Material:
    """Lumped top-element model constants (docs/domain.md, "The planning model"), 316L."""

    # The bounds keep c_p rho dl (the element's heat capacity) and h in what metals and a gas
    # flow can have, so that the model's exponentials neither overflow nor lose every digit.
    specific_heat_j_per_kg_k: float = key(468.0, "specific heat c_p", 50.0, 5000.0,
                                          why="metals built by LPBF have 130 (W) .. 1000 (Al, Mg) J/(kg K)")
    density_kg_per_m3: float = key(8000.0, "density rho", 500.0, 25000.0,
                                   why="metals built by LPBF have 1700 (Mg) .. 19300 (W) kg/m^3")
    convection_w_per_m2_k: float = key(15.0, "top-surface convection coefficient h", 0.0, 1000.0,
                                       why="the shielding gas flow gives 5..100 W/(m^2 K)")
    absorptivity: float = key(0.4, "laser absorptivity eta (planning model)", 0.0, 1.0, lo_open=True)
    plate_temperature_k: float = key(473.15, "heated build plate T_s (200 C)", BUILD_T_MIN_K, BUILD_T_MAX_K,
                                     why=BUILD_T_WHY)
    ambient_temperature_k: float = key(293.15, "chamber gas T_e", BUILD_T_MIN_K, BUILD_T_MAX_K, why=BUILD_T_WHY)
    element_height_m: float = key(0.0006, "lumped element height dl", 1e-6, 0.1,
                                  why="the lumped top element is a few layers to a few mm deep (the key is in metres)")
    initial_temperature_k: float = key(473.15, "ILT before the first layer T0", BUILD_T_MIN_K, BUILD_T_MAX_K,
                                       why=BUILD_T_WHY)
    # The layer-stack model (planner.thermal.stack) takes these two from the datasheet: a static
    # calibration build cannot tell them apart from the losses it fits (docs/planning-model.md).
    conductivity_w_per_m_k: float = key(22.0, "thermal conductivity of the solid part (stack model; 316L at 500..700 C)",
                                        1.0, 500.0, why="metals built by LPBF conduct 6 (Ti-6Al-4V) .. 400 (Cu) W/(m K)")
    emissivity: float = key(0.3, "effective emissivity of the powder-covered top face toward the chamber (stack model)",
                            0.0, 1.0)
