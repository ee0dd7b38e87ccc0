"""`python -m planner.tools.precompile` (run by scripts/setup) compiles what the commands call:
afterwards, planning another part in the same process compiles no further kernel signature."""

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    from numba.core.registry import CPUDispatcher

    from planner.config import Config
    from planner.ocp.stage import options_from_config, plan_table
    from planner.thermal import stackkernel
    from planner.thermal.modelfile import DEFAULT_MODEL, read_model
    from planner.thermal.synthetic import square_layer_table, totem_table
    from planner.tools.precompile import precompile

    def signatures():
        return {n: len(f.signatures) for n in dir(stackkernel)
                if isinstance(f := getattr(stackkernel, n), CPUDispatcher)}

    assert sum(signatures().values()) == 0
    precompile()
    before = signatures()
    cfg, model = Config(), read_model(DEFAULT_MODEL)
    plan_table(totem_table(1000), model, cfg, options_from_config(cfg))
    plate = square_layer_table([30.0 + k for k in range(250)], part="a")
    plan_table(plate, model, cfg, options_from_config(cfg, t_ref_k={"": 893.15}))
    after = signatures()
    print(before)
    assert after == before, (before, after)
    for name in ("simulate", "side_rows", "modes_batch", "add_losses_batch", "radiation", "expose", "dwell"):
        assert before[name] >= 1, name
""")


def test_precompile_covers_what_a_plan_calls():
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
