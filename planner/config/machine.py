"""The ``[machine]`` section: the machine's timings and plate."""

from __future__ import annotations

from dataclasses import dataclass

from planner.config.keys import key

# Upper bound on a layer's dwell [s] (machine.max_idt_s, optimize --max-idt): a layer's top
# element cools to within a kelvin of the plate in minutes (c_p rho dl / G is seconds to minutes),
# so a longer cap is a typo, and in closed loop one that holds every layer for ever.
MAX_IDT_LIMIT_S = 3600.0


@dataclass(frozen=True)
class Machine:
    """Timings of the machine (docs/domain.md, "The switched controller")."""

    recoat_s: float = key(10.5, "recoating time tau_c", 0.0, 3600.0,
                          why="a recoat takes seconds; more than an hour is a typo (minutes? milliseconds?)")
    # A cooling dwell takes a snapshot every snapshot_s up to max_idt_s: the lower bound keeps
    # that loop finite (a real camera cycle is 0.1..2 s).
    snapshot_s: float = key(0.8, "thermal camera snapshot cycle", 0.01, 60.0,
                            why="a thermal camera cycles in 0.01..60 s")
    controller_pause_s: float = key(2.0, "pause to upload a new power and restart", 0.0, 3600.0,
                                    why="uploading a power takes seconds; more than an hour is a typo")
    max_idt_s: float = key(600.0, "cap on the dwell of one layer", 0.0, MAX_IDT_LIMIT_S, lo_open=True,
                           why="0 would allow no dwell, and no layer needs more than an hour to cool to the plate (a typo?)")
    plate_size_mm: float = key(400.0, "side of the square build plate", 1.0, 5000.0,
                               why="LPBF build plates are 50..800 mm across")
