"""hydrostat.fe.blas: numpy's OpenBLAS keeps to one thread inside a lagged step and gets its count back after."""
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
        with one_blas_thread():
            assert all(n == 1 for n in _openblas_threads())
        assert all(n == 1 for n in _openblas_threads())


def test_overlapping_limits_of_two_threads_hold_until_the_last_leaves(two_blas_threads):
    """OpenBLAS's count is process-wide: while any thread is inside, it stays one; the thread that leaves
    last (not the one that set it) restores it. (With one save and restore per thread, the first to leave
    restored two while the other was still inside.)"""
    import threading

    inside, leave = threading.Event(), threading.Event()

    def other():
        with one_blas_thread():
            inside.set()
            leave.wait(10)

    worker = threading.Thread(target=other)
    worker.start()
    assert inside.wait(10)
    with one_blas_thread():
        assert all(n == 1 for n in _openblas_threads())
        leave.set()
        worker.join()
        assert all(n == 1 for n in _openblas_threads())  # the other left; this one is still inside
    assert all(n == 2 for n in _openblas_threads())
    inside.clear(), leave.clear()
    with one_blas_thread():  # and the other way round: this thread leaves first
        worker = threading.Thread(target=other)
        worker.start()
        assert inside.wait(10)
    assert all(n == 1 for n in _openblas_threads())
    leave.set()
    worker.join()
    assert all(n == 2 for n in _openblas_threads())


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


def test_the_libraries_are_found_when_asked_before_numpy_is_imported():
    """numpy and scipy load their OpenBLAS at import: a first look before that found none, and the cached
    empty list left every later step unlimited."""
    import subprocess
    import sys

    if not _openblas_threads():
        pytest.skip("numpy is not linked to OpenBLAS here")
    code = "from hydrostat.fe.blas import _openblas\nprint(len(_openblas()))"  # (numpy not imported yet)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert int(out) == len(_openblas_threads())
