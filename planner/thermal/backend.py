"""numpy or CasADi: the primitives (exp, expm1, log, fabs, where) every kernel of the planning
model is written over once. :func:`namespace` picks them from the arguments' types, so the fit and
the prediction evaluate a formula on arrays and the NLP and the controllers on CasADi symbols."""

from __future__ import annotations

from typing import Any

import numpy as np

try:  # CasADi is a dependency, but the numpy path must not need it.
    import casadi as _ca

    _CASADI_TYPES: tuple[type, ...] = (_ca.SX, _ca.MX, _ca.DM)
except ImportError:  # pragma: no cover
    _ca = None
    _CASADI_TYPES = ()


class _NumpyOps:
    name = "numpy"
    exp = staticmethod(np.exp)
    expm1 = staticmethod(np.expm1)
    log = staticmethod(np.log)
    fabs = staticmethod(np.abs)
    where = staticmethod(np.where)

    @staticmethod
    def asarg(x):
        return np.asarray(x, dtype=float)


class _CasadiOps:
    name = "casadi"

    @staticmethod
    def exp(x):
        return _ca.exp(x)

    @staticmethod
    def expm1(x):
        return _ca.expm1(x)

    @staticmethod
    def log(x):
        return _ca.log(x)

    @staticmethod
    def fabs(x):
        return _ca.fabs(x)

    @staticmethod
    def where(cond, a, b):
        return _ca.if_else(cond, a, b)

    @staticmethod
    def asarg(x):
        if isinstance(x, _CASADI_TYPES):
            return x
        arr = np.asarray(x, dtype=float)
        if arr.ndim == 0:
            return float(arr)
        if arr.ndim > 1:
            raise ValueError("CasADi evaluation takes scalars and 1-D arrays only")
        return _ca.DM(arr)


NUMPY = _NumpyOps()
CASADI = _CasadiOps()


def is_symbolic(x: Any) -> bool:
    """True for CasADi SX/MX/DM objects."""
    return bool(_CASADI_TYPES) and isinstance(x, _CASADI_TYPES)


def namespace(*args):
    """The primitive namespace for these arguments: CASADI if any is a CasADi object, else NUMPY.

    The namespace of primitives (exp, expm1, where, ...) is chosen from the arguments' types and
    every formula is written once over it. Mixed calls (numpy areas with a CasADi power vector)
    are converted to CasADi (numpy arrays become DM column vectors), so pass 1-D arrays of the
    same length as the symbol, or scalars.
    """
    return CASADI if any(is_symbolic(a) for a in args) else NUMPY
