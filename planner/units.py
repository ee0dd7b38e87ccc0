"""Parsing quantities the user types: temperatures with a unit, ranges of layers."""

from __future__ import annotations

import re
from typing import Mapping

from planner.errors import PlannerError

_TEMPERATURE = re.compile(r"^\s*([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)\s*(°?C|K|degC)\s*$")


def parse_temperature(text: str, what: str = "temperature") -> float:
    """Return kelvin for ``'650C'``, ``'650 °C'`` or ``'923.15K'``; a bare number is refused.

    A bare number is ambiguous (is 650 kelvin or Celsius?), so the unit is required.
    """
    match = _TEMPERATURE.match(str(text))
    if not match:
        raise PlannerError(
            f"{what} = {text!r}: expected a number with a unit, e.g. '650C' or '923.15K'"
        )
    value = float(match.group(1))
    kelvin = value + 273.15 if match.group(2) != "K" else value
    if kelvin <= 0.0:
        raise PlannerError(f"{what} = {text!r} is below absolute zero")
    return kelvin


def parse_t_ref(text: str, what: str = "--t-ref") -> float:
    """Kelvin for a reference ILT typed by the user (``--t-ref``): a temperature with a unit in
    the range optimize.t_ref_k allows (config.BUILD_T_MIN_K .. BUILD_T_MAX_K, why there)."""
    from planner.config import BUILD_T_MAX_K, BUILD_T_MIN_K

    kelvin = parse_temperature(text, what)
    if not BUILD_T_MIN_K <= kelvin <= BUILD_T_MAX_K:
        where = "above the melting range of LPBF alloys" if kelvin > BUILD_T_MAX_K else "colder than the chamber and the plate"
        raise PlannerError(
            f"{what} = {text!r}: {kelvin:.6g} K is {where}; expected a reference ILT in "
            f"[{BUILD_T_MIN_K:g}, {BUILD_T_MAX_K:g}] K ({BUILD_T_MIN_K - 273.15:g} to {BUILD_T_MAX_K - 273.15:g} °C)"
        )
    return kelvin


def check_t_ref_above_plate(t_ref_k: Mapping[str, float], plate_k: float, plate_source: str) -> None:
    """Refuse a reference ILT [K] at or below the plate temperature ``plate_k`` [K] (named by
    ``plate_source``): a part stands on the heated plate, no dwell cools it below it, and a plan or a
    controller chasing one dwells every layer to its cap (issue 18: 36 and 40 h pyramid builds).
    ``t_ref_k``: part (``""``: every part) -> kelvin."""
    for part, t in t_ref_k.items():
        if t is not None and t <= plate_k:
            flag = f"--t-ref {part}=" if part else "--t-ref "
            raise PlannerError(
                f"{flag}{t - 273.15:g}C: at or below the plate's {plate_k - 273.15:g} C ({plate_source}): a part "
                f"on the heated plate does not cool below it, so every layer would dwell to its cap; give "
                f"{flag}above {plate_k - 273.15:g}C (optimize.t_ref_k in the config for the default)"
            )


def parse_layer_range(text: str, what: str = "--layers") -> tuple[int, int]:
    """``'100:300'`` -> (100, 300), both inclusive, 1-based layer numbers."""
    match = re.match(r"^\s*(\d+)\s*:\s*(\d+)\s*$", str(text))
    if not match:
        raise PlannerError(f"{what} = {text!r}: expected FIRST:LAST, e.g. 100:300")
    first, last = int(match.group(1)), int(match.group(2))
    if first < 1 or last < first:
        raise PlannerError(f"{what} = {text!r}: need 1 <= FIRST <= LAST")
    return first, last
