"""Thermal stage: layer table + build log -> thermal models (``model.json``) -> predicted ILT and
dwell. The one physics of planning lives here (docs/architecture.md, "Where the physics lives").

model.py       the lumped top element, exact per phase (numpy and CasADi)
affine.py      its layer map in coefficient form, for optimisers and controllers
stack.py       the layer-stack planning model (docs/planning-model.md); stackfit.py its fit
log.py         the build-log format (docs/build-log.md)
fit.py         inverse identification of G_k and the least-squares fits of G(A)
modelfile.py   model.json, and the default model shipped for 316L
predict.py     ILT and needed dwell for a layer table; simulated logs
scan_order.py  the laser's time away from a part between two of its exposures
synthetic.py   a closed-form totem for tests and benchmarks
stage.py       `planner fit` and `planner predict` at the workspace's edge
make_default_model.py  how default_model.json is made
"""
