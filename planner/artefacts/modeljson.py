"""``model.json``'s file format: the thermal stage's artefact, read as a JSON table.

Keys: ``constants`` (the material's thermal constants, required), the lumped element's fit
(``kind`` and its coefficients, ``fit_area_m2`` [m^2]), ``stack`` (the layer-stack model, if
fitted), ``family`` (the model that plans: one of :data:`FAMILIES`, default the lumped
``kind``) and ``provisional``. The models these keys hold are built by the thermal stage
(:mod:`planner.thermal.modelfile`), where their physics lives.
"""

from __future__ import annotations

import json
from pathlib import Path

from planner.errors import PlannerError

MODEL_JSON = "model.json"
FAMILIES = ("stack", "constant", "area", "linear")


def read_model_json(path: Path) -> dict:
    """The file's JSON object, which must hold a ``constants`` table; else the file's PlannerError."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PlannerError(f"{path}: model not found; run `planner fit LOG.csv` first") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PlannerError(f"{path}: not a readable model file ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or not isinstance(data.get("constants"), dict):
        raise PlannerError(f"{path}: model file has no 'constants' table")
    return data


def model_family(path: Path, data: dict, kind: str) -> str:
    """The family the file plans with (``kind``: its lumped fit's, the default), checked."""
    family = data.get("family", kind)
    if family not in FAMILIES:
        raise PlannerError(f"{path}: family {family!r}: expected one of {', '.join(FAMILIES)}")
    if family == "stack" and data.get("stack") is None:
        raise PlannerError(f"{path}: family 'stack' but the file has no 'stack' table; run `planner fit` again")
    return family
