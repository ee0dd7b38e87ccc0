"""The configuration: one TOML file, built-in defaults for 316L on the paper's machine.

Every key names its unit. Values are validated on load with a message that names the key,
the value and the allowed range. Stages receive the frozen :class:`Config` and read the
sections they need; nothing else parses TOML.

One module per section (``material.py`` ... ``camera.py``, ``virtual.py``), each key built with
:func:`planner.config.keys.key`; the whole in ``schema.py``, the file in ``files.py``.

Resolution order (see :func:`load_config`): built-in defaults, then the workspace's
``config.toml`` if it exists, then an explicit ``--config FILE``.
"""

from planner.config.bounds import BUILD_T_MAX_K, BUILD_T_MIN_K
from planner.config.controller import Controller
from planner.config.files import load_config, read_config, to_toml
from planner.config.keys import key, out_of_range, range_text
from planner.config.machine import MAX_IDT_LIMIT_S, Machine
from planner.config.material import Material
from planner.config.optimize import Optimize
from planner.config.process import MAX_POWER_W, Process
from planner.config.schema import SECTIONS, Config, config_from_dict
from planner.config.slicing import Slicing
from planner.config.supports import Supports

__all__ = ["BUILD_T_MAX_K", "BUILD_T_MIN_K", "MAX_IDT_LIMIT_S", "MAX_POWER_W", "SECTIONS", "Config", "Controller",
           "Machine", "Material", "Optimize", "Process", "Slicing", "Supports", "config_from_dict", "key",
           "load_config", "out_of_range", "range_text", "read_config", "to_toml"]
