"""The config as a file: read from TOML (the workspace's ``config.toml`` or ``--config FILE``)
and written back as TOML (``planner config show``)."""

from __future__ import annotations

import tomllib
from dataclasses import fields
from pathlib import Path
from typing import Any

from planner.config.keys import range_text
from planner.config.schema import Config, config_from_dict
from planner.errors import PlannerError


def read_config(path: Path) -> Config:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlannerError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlannerError(f"{path}: cannot read config ({exc.__class__.__name__})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PlannerError(f"{path}: not valid TOML: {exc}") from None
    return config_from_dict(data, source=str(path))


def load_config(work: Path, explicit: Path | None = None) -> tuple[Config, str]:
    """The effective config and where it came from (a path, or ``'built-in defaults'``)."""
    if explicit is not None:
        return read_config(explicit), str(explicit)
    candidate = Path(work) / "config.toml"
    if candidate.exists():
        return read_config(candidate), str(candidate)
    return Config(), "built-in defaults"


def _toml_value(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def to_toml(cfg: Config, commented: bool = False) -> str:
    """The config as TOML; with ``commented``, each key carries its meaning and range."""
    lines = []
    if commented:
        lines += [
            "# planner configuration. Every key names its unit; delete a key to use the default.",
            "# Built-in defaults: 316L on the machine of Kavas et al. (docs/domain.md).",
            "",
        ]
    for name, section in cfg.all_sections().items():
        cls = type(section)
        lines.append(f"[{name}]")
        if commented and cls.__doc__:
            lines.append("# " + " ".join(cls.__doc__.split()))
        for f in fields(cls):
            value = getattr(section, f.name)
            if commented and f.metadata.get("doc"):
                meta = f.metadata
                rng = range_text(meta) if (meta.get("lo") is not None or meta.get("hi") is not None) else ""
                lines.append(f"# {meta['doc']}" + (f"; allowed {rng}" if rng else ""))
            lines.append(f"{f.name} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)
