"""The ``planner`` command line: parse, call one stage function, print.

Human output goes to stderr; with ``--json`` one JSON object goes to stdout. Heavy libraries
(numpy, trimesh, casadi) are imported inside the commands, so ``planner --help`` is quick.
"""

from __future__ import annotations

import functools
import json
import math
import signal
import sys
from pathlib import Path
from typing import Annotated, Optional

_TERM = {"pending": False, "armed": False}  # a SIGTERM not yet handled; main() has started


def _note_sigterm(signum, frame):
    _TERM["pending"] = True  # main() says it in one line


if __name__ in ("planner.cli", "__main__"):
    try:
        signal.signal(signal.SIGTERM, _note_sigterm)  # from the first import on (typer's takes ~0.2 s)
    except ValueError:  # imported outside the main thread
        pass

import typer  # noqa: E402

from planner.errors import PlannerError
from planner.runtime.options import MpcOptions

_MPC = MpcOptions()  # the --mpc-* flags' defaults

# What each option's value is, for the help (typer's default shows Python types: <list[str]>).
_VALUE_NAMES = {
    "work": "DIR", "config": "FILE", "out": "PATH", "model": "FILE", "frames": "DIR", "transcript": "FILE",
    "export_cli": "FILE", "table": "LAYERS.csv", "supports": "none|lines|FILE", "units": "mm|cm|m|in",
    "part_id": "NAME", "run_id": "NAME", "id": "NAME", "part": "NAME", "t_ref": "TEMP", "seed": "N", "seeds": "N",
    "resume": "RUN|latest", "machine": "virtual|exec:COMMAND", "family": "stack|constant|area|linear|best",
    "select": "constant|area|linear", "residual": "ilt|g", "layers": "FIRST:LAST", "order": "A,B,...",
    "weights": "NAME=W,...", "timeout": "OP=S", "camera_fault": "INDEX:KIND", "mpc_solver": "NAME",
    "buffer_layers": "N", "mpc_horizon": "N", "fail_at_layer": "N", "hang_at_layer": "N", "die_at_layer": "N",
    "power": "W", "power_min": "W", "power_max": "W", "idt": "S", "static_idt": "S", "max_idt": "S",
    "time_limit": "S", "heartbeat": "S", "latency_pause": "S", "latency_call": "S", "mpc_budget": "S",
    "mpc_max_offset": "W", "mismatch": "FRACTION",
    "orientations": "N", "rotations": "FILE", "plate_size": "MM", "spacing": "MM", "scheduler": "ADDRESS",
    "workers": "N",
}


def _value_names() -> None:
    """Show value names (DIR, TEMP, N) in the help instead of typer's Python types; arguments
    by their name alone. Only where this typer has the hooks (0.2x); older ones show click's."""
    from typer import core

    def option_value(self, ctx):
        if self.metavar is not None:
            return self.metavar
        return _VALUE_NAMES.get(self.name, (self.name or "value").upper())

    def argument_value(self, ctx):
        return None

    def usage_name(self):
        name = self.metavar or (self.name or "ARG").upper()
        name = name if self.required else f"[{name}]"
        return name + ("..." if self.nargs != 1 else "")

    if hasattr(core, "TyperOption") and hasattr(core.TyperOption, "display_type_rich"):
        core.TyperOption.display_type_rich = option_value
    if hasattr(core, "TyperArgument"):
        if hasattr(core.TyperArgument, "display_type_rich"):
            core.TyperArgument.display_type_rich = argument_value
        if hasattr(core.TyperArgument, "_usage_display_name"):
            core.TyperArgument._usage_display_name = usage_name


_value_names()


def _plain_coercion() -> None:
    """Coerce plain parameters (bool, str, int, float, Path and lists of them) without pydantic.

    typer 0.2x builds a pydantic TypeAdapter for every parameter it parses, and importing
    pydantic costs 0.1-0.2 s of every command's start-up (docs/benchmarks.md, "Start-up"); our
    parameters are all plain. Anything else keeps typer's own coercion."""
    try:
        from dataclasses import dataclass

        from typer import core
        from typer._click.exceptions import BadParameter
        from typer._coercion import RuntimeParam
    except ImportError:  # another typer: nothing to change
        return
    from typing import get_args, get_origin

    plain = {bool: None, str: str, int: int, float: float, Path: Path}
    names = {int: "integer", float: "number", Path: "path", str: "text", bool: "boolean"}

    @dataclass(frozen=True)
    class Plain(RuntimeParam):
        kind: type = str

        def _coerce_value(self, value, param, ctx):
            def one(v):
                if isinstance(v, self.kind) and not (self.kind is int and isinstance(v, bool)):
                    return v
                if self.kind is bool:
                    raise BadParameter(f"{v!r} is not a valid boolean.", ctx=ctx, param=param)
                try:
                    return plain[self.kind](v)
                except (TypeError, ValueError):
                    raise BadParameter(f"{v!r} is not a valid {names[self.kind]}.", ctx=ctx, param=param) from None
            if isinstance(value, (list, tuple)):
                return [one(v) for v in value]
            return one(value)

    original = core._TyperParameter.get_runtime_param

    def get_runtime_param(self):
        if self._runtime_param is None:
            d = self.type_descriptor
            ann = d.annotation
            item = get_args(ann)[0] if get_origin(ann) is list and len(get_args(ann)) == 1 else ann
            info = d.parameter_info
            if (item in plain and d.file_annotation is None and not d.is_choice and not d.is_ranged
                    and getattr(info, "parser", None) is None and getattr(info, "click_type", None) is None):
                self._runtime_param = Plain(annotation=ann, parameter_info=info, kind=item)
        return original(self)

    core._TyperParameter.get_runtime_param = get_runtime_param


_plain_coercion()

app = typer.Typer(
    help="Interlayer-temperature planning and control for laser powder bed fusion.",
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion [bash|zsh|fish|powershell]
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts carry units like [s] and [W]: print them as written
)
config_app = typer.Typer(help="Show or write the configuration.", no_args_is_help=True)
app.add_typer(config_app, name="config")


def _version(value: bool) -> None:
    if value:
        import planner

        print(f"planner {planner.__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", help="Print the planner version and exit.", callback=_version,
                                          is_eager=True)] = False,
) -> None:
    """Interlayer-temperature planning and control for laser powder bed fusion."""

WorkOpt = Annotated[
    Path, typer.Option("--work", help="Workspace folder that chains the commands.", show_default=True)
]
ConfigOpt = Annotated[
    Optional[Path],
    typer.Option("--config", help="TOML config file (default: WORK/config.toml, else built-in 316L defaults)."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object with the result on stdout.")]
DEFAULT_WORK = Path("planner-work")
SchedulerOpt = Annotated[Optional[str], typer.Option(
    "--scheduler", help="A running Dask scheduler, tcp://HOST:PORT, for the independent tasks (default: a local cluster).")]
WorkersOpt = Annotated[Optional[int], typer.Option(
    "--workers", help="Worker processes of the local cluster (default: one a core); 0: one after another, in this process.")]


def _console():
    from rich.console import Console

    # Not a terminal (a log file, CI): wide enough that tables are not squeezed.
    width = None if sys.stderr.isatty() else 120
    return Console(stderr=True, highlight=False, markup=False, width=width)


def _notifier(console, as_json: bool):
    """Where a stage's progress messages go: the console, or nowhere with --json."""
    return (lambda msg: None) if as_json else console.print


def _command(fn):
    """Turn PlannerError (and Ctrl-C) into one line on stderr and a non-zero exit; with
    --json also one JSON object on stdout (``{"error": ..., "exit_code": ...}``)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        as_json = bool(kwargs.get("as_json"))
        try:
            return fn(*args, **kwargs)
        except PlannerError as exc:
            _fail(exc.message, exc.exit_code, as_json)
        except KeyboardInterrupt as exc:
            _fail(*_interrupted(exc, fn.__name__, kwargs.get("work"), kwargs.get("run_id")), as_json)

    return wrapper


class Terminated(KeyboardInterrupt):
    """SIGTERM outside a run's layer loop (which stops after the current layer instead)."""


def _on_sigterm(signum, frame):
    """Raise Terminated, and again every 0.2 s until it is handled: some libraries' optional
    imports catch BaseException (trimesh's do), which swallowed a single one, and the run went
    on to its end. Once a run's loop has its own handler, it gets one SIGTERM (stop after the
    layer) and no more. Before main() (the imports of this module) it is only noted."""
    first = not _TERM["pending"]
    _TERM["pending"] = True
    if not _TERM["armed"]:
        return
    if first:
        import threading

        threading.Thread(target=_redeliver, args=(threading.main_thread().ident,), daemon=True).start()
    raise Terminated()


def _redeliver(main_thread: int) -> None:
    import time

    while True:
        time.sleep(0.2)
        if not _TERM["pending"]:
            return
        handler = signal.getsignal(signal.SIGTERM)
        if handler is not _on_sigterm:  # the run's GracefulStop has it now: one SIGTERM for it
            # unless the last one sent already reached it (the handler changed between the check
            # and the send): a second would be its "stop now", exit 130 instead of 143
            if not getattr(getattr(handler, "__self__", None), "requested", False):
                signal.pthread_kill(main_thread, signal.SIGTERM)
            _TERM["pending"] = False
            return
        signal.pthread_kill(main_thread, signal.SIGTERM)


EXIT_CODES = {0: "done", 1: "a bug (a traceback; please report it)", 2: "bad input or usage: the message says which",
              3: "the optimisation failed (no plan written)", 4: "the machine failed during a run (stopped, laser off, "
              "journal intact, resumable)", 130: "stopped by Ctrl-C (a run: after a complete layer, resumable)",
              143: "stopped by SIGTERM (a run: after a complete layer, resumable)",
              5: "a task of a layout or study failed (named; the finished ones kept)"}


def _fail(message: str, exit_code: int, as_json: bool):
    print(f"planner: {message}", file=sys.stderr)
    if as_json:
        sys.stdout.write(json.dumps({"error": message, "exit_code": exit_code}) + "\n")
    raise typer.Exit(exit_code) from None


def _emit(as_json: bool, payload: dict) -> None:
    if as_json:
        sys.stdout.write(json.dumps(payload, indent=None, default=float) + "\n")


def _load(work: Path, config: Optional[Path]):
    from planner.config import load_config

    return load_config(work, config)


@app.command("slice")
@_command
def slice_cmd(
    parts: Annotated[list[Path], typer.Argument(metavar="PART.stl", help="Mesh file(s) of the part(s) on one plate "
                                                "(.stl, .3mf, .obj, .ply, .off).")],
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
    supports: Annotated[
        str, typer.Option(help="'none', 'lines' (generate breakaway line supports) or an STL of the supports.")
    ] = "none",
    offset: Annotated[
        Optional[list[str]], typer.Option(metavar="X,Y", help="Shift X,Y [mm] added to each part's STL x, y, in the order given.")
    ] = None,
    place: Annotated[
        Optional[list[str]],
        typer.Option(metavar="center|keep|X,Y", help="Where each part goes (one for all, or one per part): 'center' "
                     "on the plate, 'keep' its STL x, y, or its centre at X,Y [mm]. Default: keep, and centre a part "
                     "that does not fit where it is (said)."),
    ] = None,
    part_id: Annotated[Optional[list[str]], typer.Option("--id", help="Part id of each part (default: file stem).")] = None,
    units: Annotated[
        Optional[str], typer.Option(help="Unit of the STL coordinates: mm, cm, m or in (default mm, checked).")
    ] = None,
    export_cli: Annotated[
        Optional[Path], typer.Option("--export-cli", help="Also write contours and hatches as a CLI file (ASCII, mm).")
    ] = None,
):
    """Slice parts into per-layer areas, scan-vector lengths and exposure times (layers.csv)."""
    from planner.slicing.stage import PartSpec, parse_offset, parse_place, run_slice
    from planner.workspace import Workspace

    cfg, source = _load(work, config)
    offsets = [parse_offset(o) for o in (offset or [])]
    places = [parse_place(p) for p in (place or [])]
    ids = list(part_id or [])
    if len(offsets) > len(parts) or len(ids) > len(parts) or len(places) > len(parts):
        raise PlannerError(f"got {len(offsets)} --offset, {len(places)} --place and {len(ids)} --id "
                           f"for {len(parts)} part(s)")
    if len(places) == 1:
        places = places * len(parts)
    specs = [
        PartSpec(path, ids[i] if i < len(ids) else None, offsets[i] if i < len(offsets) else (0.0, 0.0),
                 places[i] if i < len(places) else None)
        for i, path in enumerate(parts)
    ]
    console = _console()
    quiet = as_json
    notify = (lambda msg: None) if quiet else (lambda msg: console.print(msg, markup=False))
    with console.status("slicing ...", spinner="dots") if not quiet else _nothing():
        summary = run_slice(specs, Workspace(work), cfg, source, supports, units, export_cli, notify)
    if not quiet:
        _print_slice(console, summary)
        if "cli" in summary:
            console.print(f"wrote {summary['cli']} (contours and hatches, CLI ASCII, mm)")
    if "cli" in summary:
        summary["cli_files"] = [summary["cli"]]
    _emit(as_json, summary)


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _print_slice(console, summary: dict) -> None:
    from rich.table import Table

    table = Table(title=f"layer table -> {summary['layers_csv']}", title_justify="left")
    for col in ("part", "layers", "height [mm]", "max area [mm²]", "hatch [m]", "exposure [s]", "energy [kJ]", "support exposure [s]"):
        table.add_column(col, justify="right" if col != "part" else "left")
    for p in summary["parts"]:
        table.add_row(
            p["part"], str(p["layers"]), f"{p['height_mm']:.3f}", f"{p['max_area_mm2']:.2f}",
            f"{p['hatch_m']:.2f}", f"{p['exposure_s']:.1f}", f"{p['energy_kj']:.2f}", f"{p['support_exposure_s']:.1f}",
        )
    console.print(table)


def _t_ref_map(values: Optional[list[str]], default_k: float) -> dict[str, float]:
    """``--t-ref 650C`` (every part) or ``--t-ref PART=620C`` (repeatable) -> {part: kelvin}."""
    from planner.units import parse_t_ref

    out = {"": default_k}
    for v in values or []:
        if "=" in v:
            part, temp = v.split("=", 1)
            out[part.strip()] = parse_t_ref(temp, f"--t-ref {part.strip()}")
        else:
            out[""] = parse_t_ref(v)
    return out


def _check_seed(seed: int, name: str = "--seed") -> None:
    """A seed of numpy's generators: a whole number >= 0."""
    if seed < 0:
        raise PlannerError(f"{name} {seed}: expected a whole number >= 0")


def _weights(text: Optional[str], cfg):
    from planner.ocp.problem import Weights

    o = cfg.optimize
    w = {"track": o.weight_track, "idt": o.weight_idt_per_s, "energy": o.weight_energy_per_kj, "dpower": o.weight_dpower}
    for item in (text.split(",") if text else []):
        key, _, value = item.partition("=")
        key = key.strip()
        if key not in w:
            raise PlannerError(f"--weights {text!r}: unknown weight {key!r} (known: {', '.join(w)})")
        try:
            w[key] = float(value)
        except ValueError:
            raise PlannerError(f"--weights {text!r}: {key} needs a number, e.g. {key}=0.01") from None
        if not 0 <= w[key] < float("inf"):
            raise PlannerError(f"--weights {text!r}: {key} must be a finite number >= 0")
    return Weights(**w)


@app.command("optimize")
@_command
def optimize_cmd(
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
    t_ref: Annotated[
        Optional[list[str]], typer.Option("--t-ref", help="Reference ILT with a unit, e.g. 650C; PART=620C for one part.")
    ] = None,
    buffer_layers: Annotated[Optional[int], typer.Option("--buffer-layers", help="Layers run at nominal power first.")] = None,
    max_idt: Annotated[Optional[float], typer.Option("--max-idt", help="Cap on one layer's dwell [s].")] = None,
    idt_only: Annotated[bool, typer.Option("--idt-only", help="Keep the power at nominal; plan only the dwell.")] = False,
    power_only: Annotated[bool, typer.Option("--power-only", help="No dwell; plan only the power.")] = False,
    weights: Annotated[
        Optional[str], typer.Option(help="Objective weights, e.g. track=1,idt=0.001,energy=0.001,dpower=0.001.")
    ] = None,
    order: Annotated[Optional[str], typer.Option(help="Exposure order of the parts in a layer, e.g. a,b,c.")] = None,
    time_limit: Annotated[Optional[float], typer.Option("--time-limit", help="Wall-clock limit of the solve [s].")] = None,
    model: Annotated[
        Optional[Path], typer.Option(help="Thermal model (default: WORK/model.json, else the built-in 316L model).")
    ] = None,
    cold: Annotated[bool, typer.Option("--cold", help="Do not warm-start from the workspace's previous plan.")] = False,
    export_cli: Annotated[
        Optional[Path], typer.Option("--export-cli", help="Also write the job as CLI+ with the planned powers, and the dwell schedule.")
    ] = None,
):
    """Plan the laser power and dwell of every layer (CasADi + IPOPT): plan.csv, plan.json."""
    from dataclasses import replace

    from planner.ocp.stage import options_from_config, run_optimize
    from planner.thermal.modelfile import load_model
    from planner.workspace import Workspace

    cfg, source = _load(work, config)
    o = cfg.optimize
    given = {k: v for k, v in (("buffer_layers", buffer_layers), ("max_idt_s", max_idt), ("time_limit_s", time_limit))
             if v is not None}  # the config's where not given
    opts = options_from_config(cfg, idt_only=idt_only, power_only=power_only, warm_start=not cold,
                               order=tuple(s.strip() for s in order.split(",")) if order else None, **given)
    opts.validate()  # before --t-ref and --weights are read (the order of the checks)
    opts = replace(opts, t_ref_k=_t_ref_map(t_ref, o.t_ref_k), weights=_weights(weights, cfg))
    console = _console()
    notify = _notifier(console, as_json)
    mfile = load_model(work, model)
    ws = Workspace(work)
    with console.status("optimizing ...", spinner="dots") if not as_json else _nothing():
        summary = run_optimize(ws, cfg, source, mfile, opts, notify)
        if export_cli is not None:
            from planner.ocp.export import export_plan_cli

            from planner.ocp.export import dwell_paths

            summary["cli"] = export_plan_cli(ws, cfg, export_cli)
            summary["cli_files"] = [summary["cli"], *(str(p) for p in dwell_paths(Path(summary["cli"])))]
    if not as_json:
        _print_plan(console, summary)
        if "cli_files" in summary:
            console.print(f"wrote {', '.join(summary['cli_files'])} (the job as CLI+, its dwell schedule beside it)")
    _emit(as_json, summary)


def _print_plan(console, s: dict) -> None:
    from rich.table import Table

    sol = s["solver"]
    console.print(
        f"plan -> {s['plan_csv']}: IPOPT {sol['status']} in {sol['iterations']} iterations, "
        f"{sol['solve_s'] * 1000:.0f} ms solve ({'warm' if sol['warm_start'] else 'cold'} start)"
    )
    table = Table()
    for col in ("part", "T_ref [°C]", "within 1 %", "max error [%]", "energy [kJ]"):
        table.add_column(col, justify="left" if col == "part" else "right")
    for p in s["parts"]:
        table.add_row(p["part"], f"{p['t_ref_k'] - 273.15:.1f}", f"{p['layers_within_1pct']}/{p['layers_tracked']}",
                      f"{p['max_tracking_error_pct']:.2f}", f"{p['energy_kj']:.1f}")
    console.print(table)
    r = s["switched_rule"]
    console.print(
        f"build {s['build_time_h']:.2f} h, dwell {s['total_idt_min']:.1f} min "
        f"(ideal switched rule: {r['total_idt_min']:.1f} min), energy {s['energy_kj']:.1f} kJ"
    )
    if "sequential" in s:
        q = s["sequential"]
        console.print(f"one part after another: {q['build_time_h']:.2f} h; on one plate: {q['plate_build_time_h']:.2f} h")
    if s.get("plan_status") == "misses":
        shown = ", ".join(f"{o['part']}:{o['layer']} ({o['ilt_pred_k'] - 273.15:.0f} °C)" for o in s["outside_layers"][:8])
        more = " ..." if s["layers_outside_1pct"] > 8 else ""
        cold = s.get("layers_outside_1pct_window_limited", 0)
        why = (f"; {cold} of them too cold with the layer before at P_high, out of the power window's reach"
               if cold else "")
        console.print(f"warning: the plan misses T_ref: {s['layers_outside_1pct']} tracked layer(s) predicted "
                      f"outside the 1 % band by its own model: {shown}{more} (plan.json: outside_layers){why}",
                      style="yellow")


def _layout_misses(summary: dict) -> str:
    """The line that says where the laid-out plate's plan misses T_ref, part by part."""
    per_part = ", ".join(f"{p['part']} {p['plate_layers_tracked'] - p['plate_layers_within_1pct']} of "
                         f"{p['plate_layers_tracked']}" for p in summary["parts"])
    cold = sum(p["plate_layers_outside_cold_at_p_high"] for p in summary["parts"])
    return (f"the plate's plan misses T_ref: {summary['layers_outside_1pct']} tracked layer(s) predicted outside "
            f"the 1 % band by its own model ({per_part}); {cold} of them too cold with the layer before at P_high, "
            "out of the power window's reach (a lower --t-ref PART=... holds those)")


@app.command("layout")
@_command
def layout_cmd(
    parts: Annotated[list[Path], typer.Argument(metavar="PART.stl", help="Mesh file(s) of the part(s) to lay out on one plate.")],
    orientations: Annotated[int, typer.Option("--orientations", help="Candidate orientations per part spread over the sphere (besides the file's own).")] = 24,
    rotations: Annotated[Optional[Path], typer.Option("--rotations", help="More candidates: a file with one rotation a line (9 numbers, row by row) or a direction to point up (3).")] = None,
    plate_size: Annotated[Optional[float], typer.Option("--plate-size", help="Side of the square plate [mm] (default: machine.plate_size_mm).")] = None,
    spacing: Annotated[float, typer.Option("--spacing", help="Least distance between two parts' footprints [mm].")] = 5.0,
    t_ref: Annotated[
        Optional[list[str]], typer.Option("--t-ref", help="Reference ILT with a unit, e.g. 650C; PART=620C for one part.")
    ] = None,
    supports: Annotated[str, typer.Option(metavar="none|lines", help="'none' or 'lines' (breakaway line supports under overhangs).")] = "none",
    units: Annotated[Optional[str], typer.Option(help="Unit of the STL coordinates: mm, cm, m or in (default mm, checked).")] = None,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
    model: Annotated[
        Optional[Path], typer.Option(help="Thermal model (default: WORK/model.json, else the built-in 316L model).")
    ] = None,
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
):
    """Choose each part's orientation and place on the plate for the least build time at T_ref: layout.csv, layout.json."""
    from planner.layout.stage import LayoutOptions, run_layout
    from planner.ocp.stage import options_from_config
    from planner.thermal.modelfile import load_model
    from planner.workspace import Workspace

    cfg, source = _load(work, config)
    if plate_size is not None:
        if not (plate_size > 0 and plate_size < float("inf")):
            raise PlannerError(f"--plate-size {plate_size:g}: expected the plate's side in mm, > 0")
        cfg = cfg.replace("machine", plate_size_mm=plate_size)
    opts = options_from_config(cfg, _t_ref_map(t_ref, cfg.optimize.t_ref_k))
    lopts = LayoutOptions(orientations=orientations, rotations_file=rotations, spacing_mm=spacing, supports=supports,
                          units=units, scheduler=scheduler, workers=workers)
    mfile = load_model(work, model)
    console = _console()
    notify = _notifier(console, as_json)
    with _progress(console, as_json) as progress:
        summary = run_layout(parts, Workspace(work), cfg, source, mfile, opts, lopts, progress, notify)
    if not as_json:
        from rich.table import Table

        table = Table(title=f"layout -> {summary['layout_csv']}", title_justify="left")
        for col in ("part", "candidate", "up (file frame)", "turn z [deg]", "centre [mm]", "order",
                    "build alone [h]", "supports [mm³]"):
            table.add_column(col, justify="left" if col == "part" else "right")
        for p in summary["parts"]:
            up = p["rotation"][2]
            table.add_row(p["part"], f"{p['candidate']} ({p['origin']})", " ".join(f"{v:+.2f}" for v in up),
                          f"{p['turn_about_z_deg']:g}", f"{p['centre_mm'][0]:.1f}, {p['centre_mm'][1]:.1f}",
                          str(p["order"]), f"{p['build_time_alone_h']:.3f}", f"{p['support_volume_mm3']:.0f}")
        console.print(table)
        console.print(f"plate: {summary['build_time_h']:.3f} h predicted (one after another: "
                      f"{summary['sequential_build_time_h']:.3f} h), dwell {summary['total_idt_min']:.1f} min, "
                      f"scan order {','.join(summary['order'])}{_orders_compared(summary['orders'])}; "
                      f"{summary['evaluated']} candidates evaluated "
                      f"({summary['where']}), {summary['cached']} cached, {summary['seconds']:.1f} s")
        if summary["plan_status"] == "misses":
            console.print(f"warning: {_layout_misses(summary)}", style="yellow")
        console.print(f"workspace ready: {summary['layers_csv']}; next: planner optimize --work {work} "
                      f"--order {','.join(summary['order'])}")
    _emit(as_json, summary)


def _orders_compared(orders: list[dict]) -> str:
    """' (of N scan orders ranked by the switched rule on the model, K planned)', or '' for one."""
    if len(orders) < 2:
        return ""
    planned = sum(o["planned"] for o in orders)
    return f" (of {len(orders)} scan orders ranked by the switched rule on the model, {planned} planned)"


@app.command("fit")
@_command
def fit_cmd(
    log: Annotated[list[Path], typer.Argument(help="Build log CSV(s) (docs/build-log.md), e.g. from `planner export`.", metavar="LOG.csv [MORE.csv ...]")],
    layers: Annotated[str, typer.Option(help="Fit range FIRST:LAST of the lumped element's fits (layer pairs k -> k+1 with FIRST <= k < LAST); the stack model fits every layer.")] = "100:300",
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
    residual: Annotated[str, typer.Option(help="'ilt' (one-step ILT error, K) or 'g' (identified G_k, the paper's).")] = "ilt",
    select: Annotated[str, typer.Option(help="Which lumped fit the heating MPC uses: 'constant', 'area', 'linear', or 'best' (closest forward prediction inside the fit range).")] = "best",
    part: Annotated[Optional[list[str]], typer.Option(help="Fit only these parts of the log.")] = None,
    table: Annotated[Optional[list[Path]], typer.Option(help="Layer table of each log, in order (default: WORK/layers.csv).")] = None,
    family: Annotated[str, typer.Option(help="Model that predict and optimize plan with: 'stack' (layer-stack model), 'constant', 'area', 'linear', or 'best' (closest forward prediction after FIRST).")] = "stack",
):
    """Fit the thermal models to build logs (the layer-stack model; the lumped G(A): constant, alpha/A + beta, beta + kappa A): WORK/model.json."""
    from planner.thermal.stage import run_fit
    from planner.units import parse_layer_range
    from planner.workspace import Workspace

    cfg, source = _load(work, config)
    first_last = parse_layer_range(layers)
    summary = run_fit(log, Workspace(work), cfg, source, first_last, residual, select, part, table, family)
    if not as_json:
        console = _console()
        c, a = summary["constant"], summary["area"]
        console.print(f"model -> {summary['model_json']} (plans with the {summary['family']} model; the heating MPC uses the {summary['selected']} fit)")
        sk = summary["stack"]
        pars = ", ".join(f"{k} = {_fmt(sk['params'][k])} ± {_fmt(sk['se'][k])} {sk['units'][k]}" for k in sk["fitted"])
        console.print(f"stack:    {pars}; {'converged' if sk['converged'] else 'NOT converged: ' + sk['message']}")
        for lg in sk["logs"]:
            console.print(f"          {lg['label']}: MAPE {_fmt(lg['mape_pct'])} % over {lg['measured']} readings "
                          f"(in range {_fmt(lg['mape_in_pct'])} %, outside {_fmt(lg['mape_out_pct'])} %), max error {_fmt(lg['max_error_k'])} K")
        console.print(f"constant: gamma = {_fmt(c.get('gamma'))} W/K, MAPE {_fmt(c.get('mape_pct'))} % "
                      f"(in range {_fmt(c.get('mape_in_pct'))} %, outside {_fmt(c.get('mape_out_pct'))} %)")
        console.print(f"area:     alpha = {_fmt(a.get('alpha'))} W m²/K, beta = {_fmt(a.get('beta'))} W/K, "
                      f"MAPE {_fmt(a.get('mape_pct'))} % (in range {_fmt(a.get('mape_in_pct'))} %, outside {_fmt(a.get('mape_out_pct'))} %)")
        li = summary["linear"]
        console.print(f"linear:   beta = {_fmt(li.get('beta'))} W/K, kappa = {_fmt(li.get('kappa'))} W/(m² K), "
                      f"MAPE {_fmt(li.get('mape_pct'))} % (in range {_fmt(li.get('mape_in_pct'))} %, outside {_fmt(li.get('mape_out_pct'))} %)")
        bad = summary["no_solution_layers"]
        if bad:
            by_reason: dict[str, list[dict]] = {}
            for b in bad:
                by_reason.setdefault(b.get("reason") or "no reason recorded", []).append(b)
            for why, rows in by_reason.items():
                shown = _layer_ranges(rows)
                console.print(f"{len(rows)} layer(s) without a G solution: {shown}: {why} (see model.json)")
    _emit(as_json, summary)


def _layer_ranges(rows: list[dict], most: int = 6) -> str:
    """``totem:1..41, totem:97`` from [{part, layer}, ...] in order."""
    spans: list[list] = []
    for r in rows:
        if spans and spans[-1][0] == r["part"] and spans[-1][2] == r["layer"] - 1:
            spans[-1][2] = r["layer"]
        else:
            spans.append([r["part"], r["layer"], r["layer"]])
    text = [f"{p}:{a}" if a == b else f"{p}:{a}..{b}" for p, a, b in spans[:most]]
    return ", ".join(text) + (" ..." if len(spans) > most else "")


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    return f"{v:.4g}"


@app.command("predict")
@_command
def predict_cmd(
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
    t_ref: Annotated[Optional[str], typer.Option("--t-ref", help="Reference ILT with a unit, e.g. 650C.")] = None,
    power: Annotated[Optional[float], typer.Option(help="Laser power on every layer [W] (default: nominal).")] = None,
    idt: Annotated[Optional[float], typer.Option("--idt", help="Dwell after every layer's recoat [s] (default 0).")] = None,
    plan: Annotated[bool, typer.Option("--plan", help="Use the power and dwell of WORK/plan.csv.")] = False,
    model: Annotated[Optional[Path], typer.Option(help="Thermal model (default: WORK/model.json, else built-in).")] = None,
):
    """Predict the ILT of every layer and the dwell each needs to cool to T_ref: prediction.csv."""
    from planner.thermal.modelfile import load_model
    from planner.thermal.stage import run_predict
    from planner.units import parse_t_ref
    from planner.workspace import Workspace

    cfg, source = _load(work, config)
    if plan and (power is not None or idt is not None):
        raise PlannerError("--plan takes power and dwell from plan.csv; drop --power/--idt")
    if idt is not None and not 0 <= idt < float("inf"):
        raise PlannerError(f"--idt {idt}: must be >= 0 seconds and finite")
    if power is not None and not 0 <= power < float("inf"):
        raise PlannerError(f"--power {power}: must be >= 0 W and finite")
    t_ref_k = parse_t_ref(t_ref) if t_ref is not None else cfg.optimize.t_ref_k
    summary = run_predict(Workspace(work), cfg, source, load_model(work, model), t_ref_k, power, idt, plan)
    if not as_json:
        console = _console()
        console.print(f"prediction -> {summary['prediction_csv']} ({summary['schedule']}, model {summary['model']})")
        if summary.get("unserved_layers"):
            first = ", ".join(f"{u['part']} {u['layer']}" for u in summary["unserved_first"])
            console.print(f"warning: {summary['unserved_layers']} layers lie outside the areas the fit can "
                          f"serve (first: {first}); their G is bounded by the fitted layers' (see the note column)",
                          style="yellow")
        if summary["supports_uncalibrated"]:
            from planner.thermal.stack import uncalibrated_supports_warning

            console.print(f"warning: {uncalibrated_supports_warning(summary['supports_uncalibrated'])}", style="yellow")
        console.print(
            f"dwell needed to cool every layer to {t_ref_k - 273.15:.1f} °C: {summary['idt_needed_min']:.1f} min "
            f"({summary['layers_needing_dwell']} layers); build {summary['build_time_cooled_min'] / 60:.2f} h"
        )
    _emit(as_json, summary)


@app.command("run")
@_command
def run_cmd(
    ctx: typer.Context,
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
    closed_loop: Annotated[bool, typer.Option("--closed-loop", help="Switched heating/cooling controller (Algorithm 1).")] = False,
    heating_only: Annotated[bool, typer.Option("--heating-only", help="Controller's heating law only, no cooling mode.")] = False,
    open_loop: Annotated[bool, typer.Option("--open-loop", help="Apply WORK/plan.csv as it is.")] = False,
    uncontrolled: Annotated[bool, typer.Option("--uncontrolled", help="Nominal power, no dwell.")] = False,
    static_idt: Annotated[Optional[float], typer.Option("--static-idt", help="Nominal power and this dwell [s] every layer.")] = None,
    excite: Annotated[bool, typer.Option("--excite", help="PRBS power in the window (data for `planner identify`).")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the virtual machine and camera (bit-for-bit repeatable).")] = 0,
    t_ref: Annotated[Optional[list[str]], typer.Option("--t-ref", help="Reference ILT, e.g. 650C; PART=620C for one part.")] = None,
    buffer_layers: Annotated[Optional[int], typer.Option("--buffer-layers", help="Layers before the controller starts: the plan's power and dwell (nominal power, no dwell without a plan).")] = None,
    resume: Annotated[Optional[str], typer.Option("--resume", help="Continue a stopped or killed run (id; 'latest' for the last).")] = None,
    machine: Annotated[str, typer.Option(help="'virtual' (in process) or 'exec:COMMAND' (docs/machine-protocol.md).")] = "virtual",
    run_id: Annotated[Optional[str], typer.Option("--id", help="Name of the run (default: time stamp and mode).")] = None,
    mpc: Annotated[bool, typer.Option("--mpc", help="With --closed-loop: heating mode re-solves a receding window of the plan's NLP every layer.")] = False,
    mpc_horizon: Annotated[int, typer.Option("--mpc-horizon", help="MPC window [layers]; 0: the full remaining horizon.")] = _MPC.horizon,
    mpc_budget: Annotated[float, typer.Option("--mpc-budget", help="Latency budget of one MPC solve [s] (wall clock); a later or failed solve falls back to the feedback law.")] = _MPC.budget_s,
    mpc_replan_dwell: Annotated[bool, typer.Option("--mpc-replan-dwell", help="With --mpc: the MPC's planned dwells [s] replace the remaining plan's expected dwell.")] = _MPC.replan_dwell,
    online_model: Annotated[bool, typer.Option("--online-model", help="With --mpc: update the conductance model G(A) [W/K] from every measured layer (RLS); the window's power gain is corrected to the heating model's steady-state gain [K/W].")] = _MPC.online_model,
    mpc_model_gain: Annotated[bool, typer.Option("--mpc-model-gain", help="With --online-model: plan with the planning model's own power gain (no correction to the heating model's).")] = _MPC.model_gain,
    mpc_solver: Annotated[str, typer.Option("--mpc-solver", help="With --mpc: 'newton' (an active-set Newton method from the last layer's solution, IPOPT when it does not converge) or 'ipopt' (IPOPT every layer).")] = _MPC.solver,
    mpc_max_offset: Annotated[float, typer.Option("--mpc-max-offset", help="With --mpc: while the model's one-step error is above this [K], heating uses the feedback law instead of the window; inf: never.")] = _MPC.max_offset_k,
    mpc_model: Annotated[str, typer.Option("--mpc-model", help="With --mpc: the window's model: 'stack' (the layer-stack planning model), 'lumped' (the conductance model G(A)) or 'auto' (model.json's planning family).")] = _MPC.model,
    on_camera_loss: Annotated[Optional[str], typer.Option("--on-camera-loss", help="After controller.camera_loss_layers layers in a row without a reading: 'stop' the run (resumable) or build on the 'plan' until the camera reads again (default: controller.on_camera_loss).")] = None,
):
    """Build on the virtual (or an external) machine, layer by layer; journal in WORK/runs/<id>/."""
    from dataclasses import replace

    from planner.runtime.stage import RunOptions, resume_run, start_run
    from planner.workspace import Workspace

    cfg, source = _load(work, config)
    console = _console()
    notify = _notifier(console, as_json)
    ws = Workspace(work)
    if on_camera_loss not in (None, "stop", "plan"):
        raise PlannerError(f"--on-camera-loss {on_camera_loss}: expected 'stop' or 'plan'")
    m = MpcOptions(horizon=mpc_horizon or None, budget_s=mpc_budget, solver=mpc_solver,
                   max_offset_k=None if mpc_max_offset == math.inf else mpc_max_offset, model=mpc_model,
                   replan_dwell=mpc_replan_dwell, model_gain=mpc_model_gain, online_model=online_model)
    with _progress(console, as_json) as progress:
        if resume is not None:
            # The run's settings given again: resume_run refuses those that differ from its journal.
            values = {"--closed-loop": closed_loop, "--heating-only": heating_only, "--open-loop": open_loop,
                      "--uncontrolled": uncontrolled, "--static-idt": static_idt, "--excite": excite,
                      "--seed": seed, "--t-ref": (t_ref, _t_ref_map(t_ref, None)), "--buffer-layers": buffer_layers,
                      "--machine": machine, "--id": run_id, "--mpc": mpc, "--mpc-horizon": m.horizon,
                      "--mpc-budget": m.budget_s, "--mpc-replan-dwell": m.replan_dwell,
                      "--online-model": m.online_model, "--mpc-model-gain": m.model_gain, "--mpc-solver": m.solver,
                      "--mpc-max-offset": None if math.isinf(mpc_max_offset) else mpc_max_offset,
                      "--mpc-model": m.model, "--on-camera-loss": on_camera_loss}
            summary = resume_run(ws, cfg, None if resume == "latest" else resume, progress, notify,
                                 config_source=source, given=_given(ctx, values))
        else:
            opts = RunOptions(mode=_run_mode(closed_loop, heating_only, open_loop, uncontrolled, static_idt, excite),
                              seed=seed, static_idt_s=RunOptions.static_idt_s if static_idt is None else static_idt,
                              buffer_layers=buffer_layers, machine=machine, run_id=run_id, mpc=mpc, mpc_options=m,
                              on_camera_loss=on_camera_loss)
            opts.validate(cfg.machine.max_idt_s)  # before --t-ref is read (the order of the checks)
            opts = replace(opts, t_ref_k=_t_ref_map(t_ref, cfg.optimize.t_ref_k))
            summary = start_run(ws, cfg, source, opts, progress, notify)
    if not as_json:
        _print_run(console, summary)
    _emit(as_json, summary)
    if not summary["finished"]:  # stopped after a complete layer; resumable
        raise typer.Exit(143 if summary.get("stopped_by") == "SIGTERM" else 130)


def _given(ctx: typer.Context, values: dict) -> dict:
    """The options of ``values`` (CLI spelling -> value) given on the command line or in the environment."""
    return {opt: value for opt, value in values.items()
            if ctx.get_parameter_source(opt[2:].replace("-", "_") if opt != "--id" else "run_id").name
            in ("COMMANDLINE", "ENVIRONMENT")}


def _run_mode(closed_loop: bool, heating_only: bool, open_loop: bool, uncontrolled: bool, static_idt: float | None,
              excite: bool) -> str:
    """The one mode of `planner run` its flags give."""
    modes = [m for m, on in (("closed-loop", closed_loop), ("heating-only", heating_only), ("open-loop", open_loop),
                             ("uncontrolled", uncontrolled), ("static-idt", static_idt is not None), ("excite", excite))
             if on]
    if len(modes) != 1:
        raise PlannerError("give one mode: --closed-loop, --heating-only, --open-loop, --uncontrolled, "
                           "--static-idt SECONDS or --excite")
    return modes[0]


def _interrupted(exc: BaseException, command: str | None, work: Path | None, run_id: str | None) -> tuple[str, int]:
    """The one line and exit code of a stop request (Ctrl-C, SIGTERM) outside a run's layer
    loop (which stops after its layer and says so): for a run, nothing was exposed yet."""
    _TERM["pending"] = False
    how, code = ("SIGTERM", 143) if isinstance(exc, Terminated) else ("Ctrl-C", 130)
    if command not in ("run_cmd", "run"):
        return f"interrupted ({how})", code
    runs = Path(work or DEFAULT_WORK) / "runs"
    started = run_id if run_id and (runs / run_id / "journal.sqlite").exists() else None
    if run_id is None and runs.exists():
        import time

        journals = sorted(runs.glob("*/journal.sqlite"), key=lambda p: p.stat().st_mtime)
        if journals and time.time() - journals[-1].stat().st_mtime < 120:
            started = journals[-1].parent.name
    resume = (f"resume with `planner run --resume {started}` (it starts at layer 1)" if started
              else "nothing was started; run the same command again")
    return f"stopped safely before layer 1 ({how}), laser never on; {resume}", code


class _progress:
    """A live line on stderr: layer, ILT, power, dwell, simulated time left."""

    MAX_WARNINGS = 20  # the journal keeps every one; the terminal the first ones

    def __init__(self, console, quiet: bool):
        self.console, self.quiet = console, quiet
        self._progress = None
        self._warned = 0

    def __enter__(self):
        if not self.quiet:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

            self._progress = Progress(TextColumn("layer"), MofNCompleteColumn(), BarColumn(), TextColumn("{task.fields[info]}"),
                               console=self.console, transient=True)
            self._progress.__enter__()
            self._task = self._progress.add_task("run", total=None, info="")
        return self

    def __call__(self, info: dict) -> None:
        if not self.quiet:
            for msg in info.get("warnings", ()):
                self._warned += 1
                if self._warned <= self.MAX_WARNINGS:
                    self.console.print(f"layer {info['layer']}: warning: {msg}", style="yellow")
                elif self._warned == self.MAX_WARNINGS + 1:
                    self.console.print("more warnings: see the journal (planner report)", style="yellow")
        if self._progress is None:
            return
        if "tasks_done" in info:  # planner.tasks: candidates or builds run as independent tasks
            k, n, eta = info["tasks_done"], info["tasks_total"], info["eta_s"]
            self._progress.update(self._task, completed=k, total=n,
                           info=f"tasks done, ETA {int(eta // 60)}:{int(eta % 60):02d}  (last: {info['label']})")
            return
        k, n = info["layer"], info["layers"]
        parts = info["parts"]
        ilts = ", ".join(f"{v['ilt_k'] - 273.15:.0f}" for v in parts.values() if v.get("ilt_k") is not None)
        powers = ", ".join(f"{v['power_w']:.0f}" for v in parts.values())
        eta_h = (n - k) * info["time_s"] / max(k, 1) / 3600
        self._progress.update(self._task, completed=k, total=n,
                       info=f"ILT {ilts} °C  P {powers} W  dwell {info['idt_s']:.1f} s  {info['mode']}  "
                            f"sim. {info['time_s'] / 3600:.2f} h, {eta_h:.2f} h to go")

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.__exit__(*exc)
        return False


def _print_run(console, s: dict) -> None:
    from rich.table import Table

    console.print(f"run {s['run']} ({s['mode']}): {s['last_layer']} layers{'' if s['finished'] else ' (stopped)'} "
                  f"-> {s['journal']}")
    table = Table()
    cols = ("part", "within 1 %", "rise [layers]", "heating", "cooling", "max ILT [°C]", "energy [kJ]")
    for col in cols:
        table.add_column(col, justify="left" if col == "part" else "right")
    for part, m in s.get("parts", {}).items():
        table.add_row(part, str(m["layers_within_1pct"]), str(m["rise_time_layers"] if m["rise_time_layers"] is not None else "-"),
                      str(m["heating_layers"]), str(m["cooling_layers"]),
                      f"{m['max_ilt_k'] - 273.15:.1f}" if m["max_ilt_k"] is not None else "-", f"{m['energy_kj']:.1f}")
    console.print(table)
    pauses = f" (+ {s['pause_min']:.2f} min of power-change pauses)" if s.get("pause_min") else ""
    console.print(f"total dwell {s['total_idt_min']:.2f} min{pauses}, energy {s['energy_kj']:.1f} kJ, "
                  f"build {s['build_time_h']:.2f} h (simulated)")
    if s.get("blind_layers"):
        lost = f", {s['camera_lost_layers']} of them built on the plan (camera lost)" if s.get("camera_lost_layers") else ""
        console.print(f"{s['blind_layers']} of {s['last_layer']} layers ran blind (no camera reading of a "
                      f"part after the recoat){lost}", style="yellow")


@app.command("identify")
@_command
def identify_cmd(
    log: Annotated[Path, typer.Argument(help="Build log with power excitation (from `planner run --excite`, then export).")],
    layers: Annotated[Optional[str], typer.Option(help="Use only layers FIRST:LAST.")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Where to write (default: WORK/heating_model.json).")] = None,
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
):
    """Identify the heating law's LTI model (ARX order 1 or 2 by BIC) from an excitation log."""
    from planner.runtime.identify import run_identify
    from planner.units import parse_layer_range
    from planner.workspace import Workspace

    cfg, _ = _load(work, config)
    rng = parse_layer_range(layers) if layers else None
    summary = run_identify(log, Workspace(work), cfg, rng, out)
    if not as_json:
        for f in summary["fits"]:
            print(f"order {f['order']}: rms {f['rms_k']:.3f} K, BIC {f['bic']:.1f}", file=sys.stderr)
        print(f"heating model (order {summary['selected_order']}, C B = {summary['cb_k_per_w']:.4g} K/W) -> "
              f"{summary['heating_model']}", file=sys.stderr)
    _emit(as_json, summary)


@app.command("export")
@_command
def export_cmd(
    run: Annotated[Optional[str], typer.Argument(help="Run id (default: the latest run).")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Build log CSV to write (default: WORK/runs/<id>/build_log.csv).")] = None,
    work: WorkOpt = DEFAULT_WORK,
    as_json: JsonOpt = False,
):
    """Write a run's journal as a build log (docs/build-log.md), for `planner fit`."""
    from planner.runtime.export import export_run
    from planner.workspace import Workspace

    summary = export_run(Workspace(work), run, out)
    if not as_json:
        print(f"build log of run {summary['run']} -> {summary['build_log']} ({summary['rows']} rows)", file=sys.stderr)
    _emit(as_json, summary)


@config_app.command("show")
@_command
def config_show(work: WorkOpt = DEFAULT_WORK, config: ConfigOpt = None, as_json: JsonOpt = False):
    """Print the effective configuration (defaults, then WORK/config.toml, then --config)."""
    from planner.config import to_toml

    cfg, source = _load(work, config)
    if as_json:
        _emit(True, {"source": source, "config": cfg.to_dict()})
        return
    print(f"# effective config, from {source}", file=sys.stderr)
    sys.stdout.write(to_toml(cfg))


@config_app.command("init")
@_command
def config_init(
    work: WorkOpt = DEFAULT_WORK,
    out: Annotated[Optional[Path], typer.Option(help="Where to write (default: WORK/config.toml).")] = None,
    force: Annotated[bool, typer.Option(help="Overwrite an existing file.")] = False,
    as_json: JsonOpt = False,
):
    """Write a commented config template with the built-in defaults."""
    from planner.config import Config, to_toml
    from planner.workspace import write_text_atomic

    target = out or work / "config.toml"
    if target.exists() and not force:
        raise PlannerError(f"{target}: exists; pass --force to overwrite")
    write_text_atomic(target, to_toml(Config(), commented=True))
    if not as_json:
        print(f"wrote {target}", file=sys.stderr)
    _emit(as_json, {"config": str(target)})


machine_app = typer.Typer(help="Serve a machine over the external protocol (docs/machine-protocol.md).",
                          no_args_is_help=True)
app.add_typer(machine_app, name="machine")


@machine_app.command("virtual")
@_command
def machine_virtual_cmd(
    stdio: Annotated[bool, typer.Option("--stdio", help="Speak the protocol on stdin/stdout (the only transport).")] = False,
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of the virtual machine and camera; default: the run's (`planner run --seed`, sent with the job's start), 0 if it sends none.")] = None,
    latency_pause: Annotated[float, typer.Option("--latency-pause", help="Pause -> resume round trip in seconds: a floor under every dwell.")] = 0.0,
    latency_call: Annotated[float, typer.Option("--latency-call", help="Real seconds slept before each reply.")] = 0.0,
    heartbeat: Annotated[float, typer.Option(help="Heartbeat interval in seconds while a request is in progress; 0: none.")] = 1.0,
    frames: Annotated[Optional[Path], typer.Option(help="Folder for the frame files (default: a temporary one).")] = None,
    fail_at_layer: Annotated[Optional[int], typer.Option("--fail-at-layer", help="Error reply to run_layer N (tests).")] = None,
    hang_at_layer: Annotated[Optional[int], typer.Option("--hang-at-layer", help="No reply from run_layer N on (tests).")] = None,
    die_at_layer: Annotated[Optional[int], typer.Option("--die-at-layer", help="Exit at run_layer N (tests).")] = None,
    camera_fault: Annotated[Optional[list[str]], typer.Option("--camera-fault", help="INDEX:KIND, e.g. 11:dropped (tests).")] = None,
    power_min: Annotated[Optional[float], typer.Option("--power-min", help="Lowest power in W the machine takes (default: the config's).")] = None,
    power_max: Annotated[Optional[float], typer.Option("--power-max", help="Highest power in W the machine takes (default: the config's).")] = None,
    timeout: Annotated[Optional[list[str]], typer.Option("--timeout", help="OP=SECONDS advertised to the planner, e.g. run_layer=900.")] = None,
    transcript: Annotated[Optional[Path], typer.Option(help="Append every request received to this file.")] = None,
):
    """Serve the workspace's virtual machine over the protocol, for `planner run --machine exec:...`."""
    from planner.runtime.machines.server import ServerOptions, parse_camera_faults, parse_timeouts, serve_stdio

    if not stdio:
        raise PlannerError("machine virtual: give --stdio (the protocol runs over stdin/stdout)")
    if seed is not None:
        _check_seed(seed)
    for name, v in (("--latency-pause", latency_pause), ("--latency-call", latency_call), ("--heartbeat", heartbeat)):
        if not v >= 0:
            raise PlannerError(f"{name} {v}: must be >= 0 seconds")
    opts = ServerOptions(
        work=work, config=config, seed=seed, latency_pause_s=latency_pause, latency_call_s=latency_call,
        heartbeat_s=heartbeat, frames_dir=frames, fail_at_layer=fail_at_layer, hang_at_layer=hang_at_layer,
        die_at_layer=die_at_layer, camera_faults=parse_camera_faults(camera_fault or []), power_min_w=power_min,
        power_max_w=power_max, timeouts_s=parse_timeouts(timeout or []), transcript=transcript,
    )
    raise typer.Exit(serve_stdio(opts))


@app.command("report")
@_command
def report_cmd(
    runs: Annotated[Optional[list[str]], typer.Argument(metavar="RUN", help="Run ids or journal paths (default: the latest run).")] = None,
    all_runs: Annotated[bool, typer.Option("--all", help="Every run in WORK/runs.")] = False,
    out: Annotated[Optional[Path], typer.Option(help="Folder to write (default: WORK/report).")] = None,
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
):
    """Figures (PNG), metrics table (Markdown, JSON) and one HTML page of runs, plan and fit."""
    from planner.report.stage import run_report
    from planner.report.tables import table_rows
    from planner.workspace import Workspace

    cfg, _ = _load(work, config)
    summary = run_report(Workspace(work), cfg, runs, all_runs, out)
    if not as_json:
        from rich.table import Table

        console = _console()
        header, body = table_rows(summary["columns"])
        table = Table(title=f"metrics -> {summary['metrics_md']}", title_justify="left")
        for i, col in enumerate(header):
            table.add_column(col, justify="left" if i == 0 else "right")
        for row in body:
            table.add_row(*row)
        console.print(table)
        for f in summary["figures"]:
            console.print(f"figure -> {f['path']}")
        for note in summary["notes"]:
            console.print(f"note: {note}")
        console.print(f"report -> {summary['html']} ({summary['seconds']:.1f} s)")
    _emit(as_json, summary)


study_app = typer.Typer(help="Studies: several builds on the virtual machine, compared.", no_args_is_help=True)
app.add_typer(study_app, name="study")


def _study_start(work: Path, config: Path | None, seed: int, t_ref: str | None, as_json: bool):
    """A study command's start: (config, its source, T_ref [K] or None, console, notifier)."""
    from planner.units import parse_t_ref

    cfg, source = _load(work, config)
    _check_seed(seed)
    console = _console()
    return cfg, source, parse_t_ref(t_ref) if t_ref is not None else None, console, _notifier(console, as_json)


@study_app.command("supports")
@_command
def study_supports_cmd(
    part: Annotated[Path, typer.Argument(help="STL of the part, built once without and once with line supports.")],
    t_ref: Annotated[Optional[str], typer.Option("--t-ref", help="Reference ILT with a unit, e.g. 620C (default: config).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the virtual machine and camera (both builds).")] = 0,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
):
    """Supports against dwell: slice with and without line supports, run both closed-loop, compare."""
    from planner.report.tables import table_rows
    from planner.tools.supports_study import run_supports_study
    from planner.workspace import Workspace

    cfg, source, t_ref_k, console, notify = _study_start(work, config, seed, t_ref, as_json)
    with _progress(console, as_json) as progress:
        summary = run_supports_study(part, Workspace(work), cfg, source, t_ref_k, progress, notify, seed, scheduler,
                                     workers)
    if not as_json:
        header, body = table_rows(summary["columns"])
        _print_table(console, f"supports against dwell -> {summary['md']}", header, body, left_columns=1)
        for note in summary["notes"]:
            console.print(f"note: {note}")
        console.print(f"figure -> {summary['figure']['path']}; page -> {summary['html']}")
    _emit(as_json, summary)


@study_app.command("control")
@_command
def study_control_cmd(
    part: Annotated[Path, typer.Argument(help="STL of the part, built six times: three controllers, two machines.")],
    t_ref: Annotated[Optional[str], typer.Option("--t-ref", help="Reference ILT with a unit, e.g. 620C (default: config).")] = None,
    mismatch: Annotated[float, typer.Option("--mismatch", help="Mismatch case: virtual powder conductivity lower and absorptivity higher by this fraction [1] (0.3 = 30 %).")] = 0.3,
    mpc_horizon: Annotated[int, typer.Option("--mpc-horizon", help="MPC window [layers]; 0: the full remaining horizon.")] = _MPC.horizon,
    seed: Annotated[int, typer.Option(help="Seed of the virtual machine and camera (every build).")] = 0,
    seeds: Annotated[int, typer.Option("--seeds", help="Seeds per build, from --seed on: every build runs once per seed, the table gives each and the MPC + online minus switched spread [1].")] = 1,
    supports: Annotated[str, typer.Option(help="'none', 'lines' (generate breakaway line supports) or an STL of the supports; results in WORK/study-control/<part>-supported/.")] = "none",
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
    work: WorkOpt = DEFAULT_WORK,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
):
    """Switched vs switched + MPC vs switched + MPC + online model, on the virtual machine and a mismatched one."""
    from planner.tools.control_study import run_control_study
    from planner.workspace import Workspace

    cfg, source, t_ref_k, console, notify = _study_start(work, config, seed, t_ref, as_json)
    with _progress(console, as_json) as progress:
        summary = run_control_study(part, Workspace(work), cfg, source, t_ref_k, mismatch, mpc_horizon, progress,
                                    notify, seed, seeds, supports, scheduler, workers)
    if not as_json:
        # The terminal gets the acceptance's numbers; all columns are in the CSV and study.md.
        keep = [summary["header"].index(h) for k in _STUDY_TERMINAL for h in summary["header"] if h.split(" [")[0] == k]
        _print_table(console, f"control study -> {summary['csv']} (all columns: {summary['md']})",
                     [summary["header"][i].replace("_", " ") for i in keep],
                     [[row[i] for i in keep] for row in summary["table"]], left_columns=3)
        n = summary["seeds"]
        for case, a in summary["acceptance"].items():
            held = {k: sum(bool(v[k]) for v in summary["acceptance_by_seed"][case].values()) for k in a}
            verdict = ", ".join(f"{k.replace('_', ' ')}: {'yes' if v else 'no'}" + (f" ({held[k]} of {n} seeds)" if n > 1 else "")
                                for k, v in a.items())
            console.print(f"{case}, MPC + online model vs switched: {verdict}")
            if n > 1:
                spread = ", ".join(f"{label} {v}" for label, v in summary["paired"][case].items())
                console.print(f"  MPC + online minus switched, median [min, max]: {spread}")
        for note in summary["notes"]:
            console.print(f"note: {note}")
        console.print(f"figure -> {summary['figure']['path']}; table -> {summary['md']}")
    _emit(as_json, summary)


_STUDY_TERMINAL = ("case", "controller", "seed", "layers_within_1pct", "rise_time", "total_dwell", "energy",
                   "build_time", "mpc_fallbacks", "mpc_law_layers")


def _print_table(console, title: str, header: list[str], rows: list[list[str]], left_columns: int) -> None:
    """A study's table on the terminal: the first ``left_columns`` columns are labels (never cut)."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    for i, col in enumerate(header):
        table.add_column(col, justify="left" if i < left_columns else "right", no_wrap=i < left_columns)
    for row in rows:
        table.add_row(*row)
    console.print(table)


def _say_interrupted(exc: BaseException, argv: list[str]) -> None:
    message, rc = _interrupted(exc, argv[0] if argv else None, None, None)
    print(f"planner: {message}", file=sys.stderr)
    if "--json" in argv:
        sys.stdout.write(json.dumps({"error": message, "exit_code": rc}) + "\n")
    sys.exit(rc)


def main() -> None:
    """The console script: a usage error (exit 2) is one line too, and JSON with --json;
    SIGTERM stops as Ctrl-C does (exit 143), from the first instant."""
    argv = sys.argv[1:]
    if _TERM["pending"]:  # SIGTERM during the imports
        _say_interrupted(Terminated(), argv)
    _TERM["armed"] = True
    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:
        pass
    try:
        rc = app(standalone_mode=False, prog_name="planner")
    except typer.Exit as exc:
        rc = getattr(exc, "exit_code", getattr(exc, "code", 0))
        if isinstance(exc.__cause__, KeyboardInterrupt):  # typer's own: Exit(130), silent
            _say_interrupted(exc.__cause__, argv)
    except (typer.Abort, KeyboardInterrupt) as exc:  # before a command's own handler took over
        _say_interrupted(exc, argv)
    except Exception as exc:
        # click's (or typer's own click's) UsageError: the class moved between typer versions
        if not (hasattr(exc, "format_message") and hasattr(exc, "exit_code")):
            raise
        if type(exc).__name__ == "NoArgsIsHelpError":
            print(exc.format_message(), file=sys.stderr)
            sys.exit(exc.exit_code)  # as click: 2, help shown for a bare command
        ctx = getattr(exc, "ctx", None)
        where = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
        message = f"{exc.format_message()}{where}"
        print(f"planner: {message}", file=sys.stderr)
        if "--json" in sys.argv[1:]:
            sys.stdout.write(json.dumps({"error": message, "exit_code": exc.exit_code}) + "\n")
        rc = exc.exit_code
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
