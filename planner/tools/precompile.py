"""Compile the planning model's kernels into numba's cache before their first use.

    python -m planner.tools.precompile

The layer-stack model's per-layer physics (:mod:`planner.thermal.stackkernel`) is compiled by
numba the first time it runs after an install or a change of its source, about 20 s of CPU,
and cached beside the source; every command that evaluates the model (predict, fit, optimize,
layout, run --mpc) would pay that on its first call, without saying so. ``scripts/setup`` runs
this once instead, and says so. It plans a 300-layer synthetic totem in memory the way
``planner optimize`` does (nothing is written) and steps a build's state through two layers as
the MPC does, which calls every kernel with the argument types the commands pass.
"""

from __future__ import annotations

import time


def precompile() -> float:
    """Plan a short synthetic totem with the built-in model and config; the seconds it took."""
    from planner.config import Config
    from planner.ocp.stage import options_from_config, plan_table
    from planner.thermal.modelfile import DEFAULT_MODEL, read_model
    from planner.thermal.synthetic import totem_table

    import numpy as np

    from planner.thermal.stack import PlateStepper

    t0 = time.perf_counter()
    cfg = Config()
    model = read_model(DEFAULT_MODEL)
    table = totem_table(300)
    plan_table(table, model, cfg, options_from_config(cfg, buffer_layers=100))
    # a running build's state, as the MPC and the online model follow it layer by layer
    stepper = PlateStepper(model.stack.systems(table, model.constants, ["totem"]), model.constants.recoat_s, 3)
    for _ in range(2):
        stepper.expose(np.array([150.0]), np.array([1.0]), np.array([0.0]), np.array([True]), 0.0)
        stepper.dwell(1.0)
    return time.perf_counter() - t0


def main() -> None:
    seconds = precompile()
    print(f"precompile: the planning model's kernels are compiled and cached ({seconds:.1f} s)")


if __name__ == "__main__":
    main()
