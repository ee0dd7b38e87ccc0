"""planner: interlayer-temperature planning and control for laser powder bed fusion.

The pipeline, one artefact per stage (see docs/architecture.md)::

    STL --slicing--> layer table --thermal--> model --ocp--> plan --runtime--> run journal --report--> figures
"""

import os

# The planner's linear algebra is many small matrices (a part's 5 x 5 stack, an MPC window of a
# few hundred layers), where BLAS threads only spin against each other and against the machine's
# other work (docs/benchmarks.md, "BLAS threads"). Set before numpy loads OpenBLAS; a user's own
# setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
