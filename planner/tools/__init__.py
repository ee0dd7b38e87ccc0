"""The recipes that chain stages: each slices, runs, exports, fits or identifies through the
stages' own functions, as a user would with the commands, and writes what it makes.

make_default_model.py   the shipped default model (planner/thermal/default_model.json), docs/calibration.md
make_heating_model.py   the shipped heating-law model (planner/runtime/default_heating_model.json)
virtual_calibration.py  the virtual machine's calibration cases and their figure (docs/virtual-machine.md)
builds.py               a study's builds on the virtual machine, as independent tasks
supports_study.py       `planner study supports`
control_study.py        `planner study control`

Above the report (a study tabulates its runs with planner.report.study) and below the CLI.
"""
