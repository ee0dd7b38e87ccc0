"""``model.json`` read into the thermal stage's models (its format: :mod:`planner.artefacts.modeljson`),
and the default model shipped for 316L."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from planner.artefacts.modeljson import MODEL_JSON, model_family, read_model_json
from planner.errors import PlannerError
from planner.thermal.constants import ThermalConstants
from planner.thermal.conductance import ConductanceModel
from planner.thermal.stack import StackModel

DEFAULT_MODEL = Path(__file__).with_name("default_model.json")


@dataclass(frozen=True)
class ModelFile:
    """A read model.json. ``model``: the lumped element's fit (the heating law's MPC and the
    online estimator use it); ``stack``: the layer-stack model, if the file has one;
    ``family``: the model predict and optimize plan with."""

    model: ConductanceModel
    constants: ThermalConstants
    source: str
    provisional: bool
    data: dict
    stack: StackModel | None = None
    family: str = "lumped"

    @property
    def planning(self) -> ConductanceModel | StackModel:
        """The model that plans: the stack model when the file selects it, else the lumped fit."""
        return self.stack if self.family == "stack" and self.stack is not None else self.model


def read_model(path: Path) -> ModelFile:
    """The models of a model.json (the format: :mod:`planner.artefacts.modeljson`)."""
    path = Path(path)
    data = read_model_json(path)
    model = ConductanceModel.from_json_dict(data, source=str(path))
    _check_conductance(path, model, data.get("fit_area_m2"))
    if data.get("fit_area_m2") is not None:
        model = replace(model, fit_area_m2=(float(data["fit_area_m2"][0]), float(data["fit_area_m2"][1])))
    constants = ThermalConstants.from_json_dict(data["constants"], source=str(path))
    stack = StackModel.from_json_dict(data["stack"], source=str(path)) if data.get("stack") is not None else None
    family = model_family(path, data, model.kind)
    return ModelFile(model, constants, str(path), bool(data.get("provisional", False)), data, stack, family)


def _check_conductance(path: Path, model: ConductanceModel, fit_area_m2) -> None:
    """The file's lumped model must be a physical conductance where it was fitted (``fit_area_m2``,
    [smallest, largest] area [m^2]; G is monotone in A for every kind, so the ends tell); a file
    without the range (older fits, the built-in one) over a 1 mm^2 layer for G = gamma."""
    from planner.thermal.conductance import conductance_problem

    ok_range = (isinstance(fit_area_m2, list) and len(fit_area_m2) == 2
                and all(isinstance(a, (int, float)) and not isinstance(a, bool) and a > 0 for a in fit_area_m2))
    if fit_area_m2 is not None and not ok_range:
        raise PlannerError(f"{path}: fit_area_m2 = {fit_area_m2!r}: expected [smallest, largest] area in m^2, both > 0")
    areas = fit_area_m2 if ok_range else ([1e-6] if model.kind == "constant" else None)
    why = conductance_problem(model, areas) if areas is not None else None
    if why:
        raise PlannerError(f"{path}: {why}; run `planner fit` again (and check the log's units: power_w in W, ilt_k in K)")


def load_model(work: Path, explicit: Path | None = None) -> ModelFile:
    """``--model FILE``, else the workspace's model.json, else the built-in default."""
    if explicit is not None:
        return read_model(explicit)
    candidate = Path(work) / MODEL_JSON
    if candidate.exists():
        return read_model(candidate)
    return read_model(DEFAULT_MODEL)
