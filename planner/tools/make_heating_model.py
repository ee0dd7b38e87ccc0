"""Make the shipped heating-law model ``planner/runtime/default_heating_model.json``.

    python -m planner.tools.make_heating_model            # rewrite the file
    python -m planner.tools.make_heating_model --check    # recompute and compare, write nothing

What it does, through planner's own stages (as a user would with the CLI): slice the bundled
inverted pyramid into a temporary workspace, build it on the virtual machine with a PRBS of
the power in the process window (``planner run --excite``, seed 0, 15 s dwell), export the
build log and identify the model (``planner identify``, orders 1 and 2, BIC). The paper
identified its model the same way on a real build of a simple diverging part.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

from planner.config import Config
from planner.runtime.controller import DEFAULT_HEATING_MODEL

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "stl" / "inverted_pyramid.stl"


def build() -> dict:
    from planner.artefacts.buildlog import BuildLog
    from planner.runtime.export import export_run
    from planner.runtime.identify import identify
    from planner.runtime.stage import RunOptions, start_run
    from planner.slicing.stage import PartSpec, run_slice
    from planner.workspace import Workspace

    cfg = Config()
    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace(Path(tmp))
        run_slice([PartSpec(EXAMPLE)], ws, cfg, "built-in defaults")
        start_run(ws, cfg, "built-in defaults", RunOptions("excite", seed=0, static_idt_s=15.0, run_id="excite"))
        log_path = Path(tmp) / "excite.csv"
        export_run(ws, "excite", log_path)
        result = identify(BuildLog.from_csv(log_path))
    return {
        "artefact": "heating model",
        "how_made": "python -m planner.tools.make_heating_model: the inverted pyramid example on the virtual "
                    "machine with a PRBS power in the window (planner run --excite, seed 0, 15 s dwell), then "
                    "planner identify on its build log",
        **result,
    }


def _same(a: dict, b: dict) -> bool:
    x, y = a["model"], b["model"]
    flat = lambda m: [v for k in ("a", "b", "c") for v in (sum(m[k], []) if isinstance(m[k][0], list) else m[k])]
    return len(flat(x)) == len(flat(y)) and all(math.isclose(p, q, rel_tol=1e-6, abs_tol=1e-12)
                                                for p, q in zip(flat(x), flat(y)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="recompute and compare with the shipped file")
    ap.add_argument("--out", type=Path, default=DEFAULT_HEATING_MODEL)
    args = ap.parse_args(argv)
    made = build()
    if args.check:
        shipped = json.loads(DEFAULT_HEATING_MODEL.read_text())
        ok = _same(made, shipped)
        print(f"{'matches' if ok else 'DIFFERS from'} {DEFAULT_HEATING_MODEL}: C B = {made['cb_k_per_w']:.6g} K/W "
              f"(shipped {shipped['cb_k_per_w']:.6g})")
        return 0 if ok else 1
    args.out.write_text(json.dumps(made, indent=2) + "\n")
    print(f"wrote {args.out}: order {made['selected_order']}, C B = {made['cb_k_per_w']:.4g} K/W")
    return 0


if __name__ == "__main__":
    sys.exit(main())
