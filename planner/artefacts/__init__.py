"""The artefacts the stages pass each other through the workspace: their schemas and readers.

``layers.csv`` (:mod:`planner.artefacts.layers`), ``plan.csv`` (:mod:`planner.artefacts.plan`),
the build log (:mod:`planner.artefacts.buildlog`) and ``model.json``'s file format
(:mod:`planner.artefacts.modeljson`), over one CSV-table base (:mod:`planner.artefacts.table`).
A base package: it imports no stage, so every stage reads every artefact without importing
the stage that writes it.
"""
