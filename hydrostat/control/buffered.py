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


class BufferedFunction:
    """``fn`` evaluated into preallocated arrays: ``call(**inputs)`` → {output name: nonzeros}."""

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

    def _set(self, i: int, value) -> None:
        """Input i from a DM (any sparsity: projected onto the input's), a scalar (broadcast), the input's
        nonzeros (1-D, nnz long) or a dense array of its shape (column-major, as CasADi stores it)."""
        fn, out = self.fn, self._args[i]
        sp = fn.sparsity_in(i)
        if not isinstance(value, (np.ndarray, float, int)):
            dm = ca.DM(value)
            if dm.sparsity() != sp:
                if dm.is_scalar():
                    out.fill(float(dm))
                    return
                if dm.shape != sp.shape and dm.numel() == sp.numel():  # (a row for a column)
                    dm = ca.reshape(dm, *sp.shape)
                if dm.shape != sp.shape:
                    raise ValueError(f"{fn.name()}: input {fn.name_in(i)} has shape {sp.shape}, got {dm.shape}")
                dm = ca.project(dm, sp)
            out[:] = np.asarray(dm.nonzeros(), dtype=float)
            return
        a = np.asarray(value, dtype=float)
        if a.size == 1 and out.size != 1:
            out.fill(float(a.ravel()[0]))
        elif a.ndim <= 1 and a.size == out.size:
            out[:] = a
        elif a.size == sp.numel() and sp.is_dense():
            out[:] = a.reshape(sp.shape).ravel(order="F") if a.ndim == 2 else a.ravel()
        elif a.size == sp.numel():
            dense = a.reshape(sp.shape, order="F") if a.ndim <= 1 else a.reshape(sp.shape)
            rows, cols = sp.get_triplet()
            out[:] = dense[rows, cols]
        else:
            raise ValueError(f"{fn.name()}: input {fn.name_in(i)} takes {sp.numel()} values "
                             f"({sp.nnz()} nonzeros), got an array of shape {a.shape}")

    def __call__(self, **inputs) -> dict[str, np.ndarray]:
        """Evaluate with ``inputs`` by name (the rest at their defaults); the outputs' nonzeros, copied (the
        buffers are overwritten by the next call). A failed evaluation raises RuntimeError, as a call does."""
        given = set()
        for name, value in inputs.items():
            i = self._index.get(name)
            if i is None:
                raise KeyError(f"{self.fn.name()} has no input {name!r}; its inputs: {', '.join(self._index)}")
            self._set(i, value)
            given.add(i)
        for i in self._given - given:
            self._args[i].fill(self._defaults[i])
        self._given = given
        self._run()
        if self._buffer.ret():
            raise RuntimeError(f"{self.fn.name()} returned status {self._buffer.ret()}")
        return {name: r.copy() for name, r in zip(self._names_out, self._res)}

    def stats(self) -> dict:
        """The wrapped Function's statistics of the last call (return status, iterations, …)."""
        return self._buffer.stats()
