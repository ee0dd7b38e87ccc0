"""The ``planner`` console script: help and version without importing the CLI.

Importing typer (and its click and pydantic) costs most of ``planner --help``'s time. The help
texts do not change between runs of one installed version, so the first ``planner ... --help``
renders through typer and keeps the text in a cache file; later ones print it straight away
(docs/benchmarks.md, "Start-up"). Anything else goes to :func:`planner.cli.main`.
"""

from __future__ import annotations

import os
import sys


def _cache_file() -> str | None:
    """One cache per installed CLI (planner version, cli.py's size and mtime) and terminal width."""
    import planner

    here = os.path.dirname(planner.__file__)
    try:
        st = os.stat(os.path.join(here, "cli.py"))
    except OSError:
        return None
    width = os.environ.get("COLUMNS") or ""
    if not width:
        try:
            width = str(os.get_terminal_size(sys.stdout.fileno()).columns)
        except (OSError, ValueError):
            width = "80"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    stamp = f"{planner.__version__}-{st.st_size}-{st.st_mtime_ns}-{width}"
    return os.path.join(base, "planner", f"help-{stamp}.txt")


def _help_request(argv: list[str]) -> bool:
    """``planner [COMMAND [SUBCOMMAND]] --help`` and nothing else."""
    return (1 <= len(argv) <= 3 and argv[-1] == "--help"
            and all(a.replace("-", "").isalnum() and not a.startswith("-") for a in argv[:-1]))


def main() -> None:
    argv = sys.argv[1:]
    if argv == ["--version"]:
        import planner

        print(f"planner {planner.__version__}")
        return
    if _help_request(argv):
        path = _cache_file()
        key = " ".join(argv)
        if path is not None:
            try:
                with open(path, encoding="utf-8") as fh:
                    for block in fh.read().split("\x1e")[1:]:
                        head, _, text = block.partition("\n")
                        if head == key:
                            sys.stdout.write(text)
                            return
            except OSError:
                pass
        _render_and_keep(argv, key, path)
        return
    from planner.cli import main as cli_main

    cli_main()


def _render_and_keep(argv: list[str], key: str, path: str | None) -> None:
    """Help through typer, written out as usual and appended to the cache file."""
    import io

    from planner.cli import main as cli_main

    out, real = io.StringIO(), sys.stdout
    sys.stdout = out
    code = 0
    try:
        cli_main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 0
    finally:
        sys.stdout = real
    text = out.getvalue()
    real.write(text)
    if code == 0 and path is not None and text:
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "a", encoding="utf-8") as fh:  # one block per help text; a torn block is skipped
                fh.write(f"\x1e{key}\n{text}")
        except OSError:
            pass
    sys.exit(code)
