"""hydrostat.fe.blas: numpy's OpenBLAS keeps to one thread inside a lagged step and gets its count back after."""
import contextlib

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from hydrostat.fe.blas import one_blas_thread
from hydrostat.fe.step import Simulator, StepSettings
from problems.beam import beam


def _openblas_threads() -> list[int]:
    return [d["num_threads"] for d in threadpool_info() if d["internal_api"] == "openblas"]


@pytest.fixture
def two_blas_threads():
    if not _openblas_threads():
        pytest.skip("numpy is not linked to OpenBLAS here")
    with threadpool_limits(limits=2, user_api="blas"):
        yield


def _counts_inside_a_step(step_matrix: str) -> list[int]:
    sim = Simulator(beam(divisions=(4, 2, 2)), StepSettings(step_matrix=step_matrix))
    seen = []

    def solve():
        seen.append(_openblas_threads())
        ls = sim.linearise()
        return ls, ls.step_solution(np.zeros(sim.m)), np.zeros(sim.m)

    sim.guarded(solve)
    sim.wait_for_factorisation()
    return seen[0]


@pytest.mark.parametrize("step_matrix, inside", [("lagged", 1), ("current", 2)])
def test_a_lagged_step_runs_blas_on_one_thread_a_current_one_on_its_own_count(two_blas_threads, step_matrix,
                                                                             inside):
    assert all(n == inside for n in _counts_inside_a_step(step_matrix))
    assert all(n == 2 for n in _openblas_threads())  # (restored)


def test_the_count_is_restored_when_a_step_fails(two_blas_threads):
    sim = Simulator(beam(divisions=(4, 2, 2)), StepSettings(step_matrix="lagged"))

    def solve():
        raise FloatingPointError("a failure inside the step")

    with pytest.raises(Exception, match="a failure inside the step"):
        sim.guarded(solve)
    assert all(n == 2 for n in _openblas_threads())


def test_one_thread_already_is_left_alone():
    with threadpool_limits(limits=1, user_api="blas"):
        assert isinstance(one_blas_thread(), contextlib.nullcontext)


def test_a_lagged_step_in_another_thread_limits_blas_too(two_blas_threads):
    """A step run from a second Python thread (a threaded dask worker) after one from this thread still gets
    one BLAS thread: the limit is released after each step, not kept by the first thread that set it."""
    import threading

    _counts_inside_a_step("lagged")
    seen = []
    worker = threading.Thread(target=lambda: seen.append(_counts_inside_a_step("lagged")))
    worker.start()
    worker.join()
    assert seen and all(n == 1 for n in seen[0])
    assert all(n == 2 for n in _openblas_threads())
