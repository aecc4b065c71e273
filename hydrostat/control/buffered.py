"""A CasADi Function called through numpy arrays it holds, without a dict of DMs per call.

A keyword call ``fn(h=…, g=…)`` converts every argument to a DM, checks it, builds a
dict of DM results and converts them back: on the 740-hex tongue's activation
problem (22 activations, 42 target rows) that costs more than the QP solve itself
(0.42 against 0.14 ms for qpOASES with the same data, and 0.29 ms to evaluate the QP's
data, whose arithmetic takes a fraction of that). :class:`BufferedFunction` evaluates
the Function's :meth:`~casadi.Function.buffer` instead: its inputs and outputs are
numpy arrays of the nonzeros, set once as raw pointers, and one memory of the
Function (a QP solver's state between calls) stays checked out for the object's
life. An input not given in a call takes the Function's default, as in a keyword
call.
"""
from __future__ import annotations

import casadi as ca
import numpy as np


def _vectors(a: tuple, b: tuple) -> bool:
    return 1 in a and 1 in b


class BufferedFunction:
    """``fn`` evaluated into preallocated arrays: ``call(**inputs)`` → {output name: nonzeros}.

    A failure is what a keyword call makes of it: a Function built with CasADi's ``error_on_fail`` (a
    solver's default) raises RuntimeError, one built without it returns, and :meth:`stats` says how it went
    (``success``, ``return_status``). One object is one memory: not for calls from several threads at once
    (make one per thread).
    """

    def __init__(self, fn: ca.Function):
        self.fn = fn
        """The wrapped Function."""
        self._buffer, self._run = fn.buffer()
        self._index = {name: i for i, name in enumerate(fn.name_in())}
        self._defaults = [float(fn.default_in(i)) for i in range(fn.n_in())]
        self._args = [np.full(fn.nnz_in(i), self._defaults[i]) for i in range(fn.n_in())]
        self._res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._names_out = fn.name_out()
        for i, a in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buffer.set_res(i, memoryview(r))
        self._given: set[int] = set()

    def __getstate__(self):  # (a buffer holds raw pointers: it is rebuilt where it is unpickled)
        return {"fn": self.fn}

    def __setstate__(self, state):
        self.__init__(state["fn"])

    def _refuse(self, i: int, shape) -> ValueError:
        sp = self.fn.sparsity_in(i)
        return ValueError(f"{self.fn.name()}: input {self.fn.name_in(i)} has shape {sp.shape} ({sp.nnz()} "
                          f"nonzeros), got {shape}")

    def _set(self, i: int, value) -> None:
        """Input i from a DM of its shape (any sparsity: projected onto the input's), a scalar (broadcast), a
        numpy array of its shape, or its nonzeros (1-D, nnz long: column-major for a dense matrix, as CasADi
        stores it). A vector may come as a row or a column; any other shape is refused, as a call does."""
        fn, out = self.fn, self._args[i]
        sp = fn.sparsity_in(i)
        if not isinstance(value, (np.ndarray, float, int)):
            dm = ca.DM(value)
            if dm.sparsity() != sp:
                if dm.is_scalar():
                    out.fill(float(dm))
                    return
                if dm.shape != sp.shape and dm.numel() == sp.numel() and _vectors(dm.shape, sp.shape):
                    dm = ca.reshape(dm, *sp.shape)
                if dm.shape != sp.shape:
                    raise self._refuse(i, dm.shape)
                dm = ca.project(dm, sp)
            out[:] = np.asarray(dm.nonzeros(), dtype=float)
            return
        a = np.asarray(value, dtype=float)
        if a.size == 1 and out.size != 1:
            out.fill(float(a.ravel()[0]))
            return
        if a.ndim <= 1 and a.size == out.size:
            out[:] = a
            return
        if a.shape != sp.shape:
            if a.ndim > 2 or a.size != sp.numel() or not _vectors(a.shape if a.ndim == 2 else (a.size, 1),
                                                                    sp.shape):
                raise self._refuse(i, a.shape)
            a = a.reshape(sp.shape)
        if sp.is_dense():
            out[:] = a.ravel(order="F")
        else:
            rows, cols = sp.get_triplet()
            out[:] = a[rows, cols]

    def __call__(self, **inputs) -> dict[str, np.ndarray]:
        """Evaluate with ``inputs`` by name (the rest at their defaults); the outputs' nonzeros, copied (the
        buffers are overwritten by the next call). An input refused leaves none of this call's in place."""
        given = set()
        try:
            for name, value in inputs.items():
                i = self._index.get(name)
                if i is None:
                    raise KeyError(f"{self.fn.name()} has no input {name!r}; its inputs: {', '.join(self._index)}")
                given.add(i)
                self._set(i, value)
        except Exception:
            self._given |= given  # (reset to the defaults at the next call)
            raise
        for i in self._given - given:
            self._args[i].fill(self._defaults[i])
        self._given = given
        self._run()
        return {name: r.copy() for name, r in zip(self._names_out, self._res)}

    def stats(self) -> dict:
        """The wrapped Function's statistics of the last call (return status, iterations, …)."""
        return self._buffer.stats()
