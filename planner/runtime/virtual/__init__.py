"""The virtual machine: a layer-resolved thermal simulation of the build (docs/virtual-machine.md).

Richer than the planning model on purpose (a 1D conduction stack per part with the real
cross-sections, supports, plate, powder, radiation and temperature-dependent 316L), so that
fitting and control are tested against physics the planner does not assume.
"""

from planner.config.virtual import VirtualParams

__all__ = ["EnergyBalance", "OpenLoopRun", "PlateState", "VirtualParams", "VirtualPlate", "simulate_open_loop"]

# The simulation (scipy.linalg) is imported on first use: the config's [virtual] section is
# only VirtualParams, and every command reads the config (planner slice's start-up).
_LAZY = {"OpenLoopRun": "openloop", "simulate_open_loop": "openloop", "EnergyBalance": "plate",
         "PlateState": "plate", "VirtualPlate": "plate"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"planner.runtime.virtual.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
