"""Thermal stage: layer table + build log -> thermal models (``model.json``) -> predicted ILT and
dwell. The one physics of planning lives here (docs/architecture.md, "Where the physics lives").

model.py       the lumped top element, exact per phase (numpy and CasADi)
affine.py      its layer map in coefficient form, for optimisers and controllers
stack.py       the layer-stack planning model (docs/planning-model.md); stackfit.py its fit
loggeometry.py a build log's rows in the layer table (the log's format: planner/artefacts/buildlog.py)
fit.py         inverse identification of G_k and the least-squares fits of G(A)
modelfile.py   model.json's models (its format: planner/artefacts/modeljson.py), the default model shipped for 316L
predict.py     ILT and needed dwell for a layer table; simulated logs
scan_order.py  the laser's time away from a part between two of its exposures
synthetic.py   a closed-form totem for tests and benchmarks
stage.py       `planner fit` and `planner predict` at the workspace's edge
default_model.json     the default model, made by planner/tools/make_default_model.py
"""
