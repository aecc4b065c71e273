"""numpy's BLAS on one thread where a step's own threads already take the cores.

OpenBLAS (numpy's and scipy's BLAS from the wheels) splits a matrix product above ~2.6e5 multiply–adds
over every core, and its threads spin for a while after each call. On two cores the second BLAS thread
then takes the core that a lagged run's factorisation worker is using, and the product waits for it.
Measured beside a busy core: the adjoint response's 15 × 2493 by 2493 × 22 product took 88 ms with two
BLAS threads, where a 3 × 2493 by 2493 × 11 one, which OpenBLAS keeps on one thread, took 0.05 ms; in the
loop (22 activations, 5 target points, lagged, interleaved) the step took 50.7 against 27.8 ms, its QP and
finish slowed by the spinning thread too. (The step's matrix–vector products, e.g. 3233 × 11, run on one
thread anyway.) So a lagged run's step (:meth:`~hydrostat.fe.step.Simulator.guarded`)
and the adjoint response's product (small by construction) run numpy's BLAS on one thread; a step with
the current matrix, whose second core is free, and the receding horizon's larger condensing products
keep OpenBLAS's own count.

:func:`one_blas_thread` sets the count of every OpenBLAS library loaded (found by threadpoolctl, whatever
its build calls it) to one and restores it after. The count is process-wide (OpenBLAS's pthreads build):
other threads' numpy products run on one thread meanwhile too. A numpy linked to MKL is left alone
(PARDISO sets MKL's count per call, thread-locally). Without threadpoolctl the context does nothing.
"""
from __future__ import annotations

import contextlib
import os
import threading

_LIBRARIES: dict[int, list] = {}


def _openblas() -> list:
    """threadpoolctl's controllers of the OpenBLAS libraries loaded in this process (found once per process)."""
    pid = os.getpid()
    if pid not in _LIBRARIES:
        import numpy  # noqa: F401  (each loads its OpenBLAS: found before they are, it would never be limited)
        import scipy.linalg  # noqa: F401

        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # (an environment installed before it was a dependency)
            found = []
        else:
            found = list(ThreadpoolController().select(internal_api="openblas").lib_controllers)
        _LIBRARIES.clear()
        _LIBRARIES[pid] = found
    return _LIBRARIES[pid]


class _Limit:
    """The one-thread limit shared by every Python thread of the process: OpenBLAS's count is process-wide,
    so the first thread to enter sets it to one and the last to leave restores it (a threaded dask worker
    runs several lagged steps at once; with one save and restore per thread, the first to leave put the
    count back to two while the others were still inside)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.depth = 0
        self.saved: list[tuple[object, int]] = []

    def enter(self, libraries: list) -> None:
        with self.lock:
            if self.depth == 0:
                self.saved = [(lib, lib.get_num_threads()) for lib in libraries]
                _set(lib for lib, n in self.saved if n != 1)
            self.depth += 1

    def exit(self) -> None:
        with self.lock:
            self.depth -= 1
            if self.depth == 0:
                for lib, n in self.saved:
                    if n != 1:
                        _release(lib, force=True)
                        lib.set_num_threads(n)
                        _release(lib)
                self.saved = []


def _set(libraries) -> None:
    for lib in libraries:
        _release(lib, force=True)
        lib.set_num_threads(1)
        _release(lib)


def _release(lib, force: bool = False) -> None:
    # threadpoolctl ≥ 3.6 lets only the thread that last set the count set it until that thread releases it
    # (or ends), and ignores the others' calls: the limit is taken from whichever thread holds it (a user's
    # threadpool_limits in another thread) and released at once, so that the thread that leaves last,
    # maybe another, can restore the count
    release = getattr(lib, "clear_controlling_thread", None)
    if release is not None:
        release(force=force)


_LIMIT = _Limit()


@contextlib.contextmanager
def _limited(libraries: list):
    _LIMIT.enter(libraries)
    try:
        yield
    finally:
        _LIMIT.exit()


def one_blas_thread():
    """A context in which OpenBLAS runs on one thread (``contextlib.nullcontext()`` where it is absent)."""
    libraries = _openblas()
    if not libraries:
        return contextlib.nullcontext()
    return _limited(libraries)
