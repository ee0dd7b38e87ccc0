"""A CasADi function called on numpy arrays bound to it once (:class:`BoundFunction`): the
plate NLP's IPOPT call and the active-set Newton step both evaluate through it."""

from __future__ import annotations

import numpy as np


class BoundFunction:
    """A CasADi function with numpy argument and result arrays bound once (its FunctionBuffer).

    Calling a CasADi function with numpy arrays converts every number on the way in and out,
    ~0.1 us each: 3 ms of a totem's solve, 14 ms of a 4-totem plate's, for nothing. ``args``
    are the input arrays in the function's input order (written in place by the caller);
    ``res`` the output arrays (nonzeros), overwritten by every call.
    """

    def __init__(self, fn, args: list[np.ndarray]):
        self.fn = fn
        self.args = args
        self.res = [np.zeros(fn.sparsity_out(i).nnz()) for i in range(fn.n_out())]
        self.buffer, self.evaluate = fn.buffer()
        for i, a in enumerate(args):
            self.buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.res):
            self.buffer.set_res(i, memoryview(a))

    def __call__(self) -> list[np.ndarray]:
        self.evaluate()
        if self.buffer.ret():
            raise RuntimeError(f"{self.fn.name()}: the evaluation failed")
        return self.res
