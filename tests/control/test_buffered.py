"""BufferedFunction: a CasADi Function called through its buffers gives what a keyword call gives."""
import pickle

import casadi as ca
import numpy as np
import pytest

from hydrostat.control.buffered import BufferedFunction


@pytest.fixture(scope="module")
def fn():
    """A Function with a sparse matrix input, a dense one, a vector with a non-zero default and a sparse output."""
    S = ca.SX.sym("S", ca.Sparsity.lower(3))
    D = ca.SX.sym("D", 2, 3)
    v = ca.SX.sym("v", 3)
    out = ca.mtimes(D, ca.mtimes(S, v))
    return ca.Function("f", [S, D, v], [out, 2 * S, ca.sum1(v)], ["S", "D", "v"], ["y", "d", "s"],
                       {"default_in": [0.0, 0.0, 2.0]})


def _reference(fn, **inputs):
    return {k: np.asarray(ca.DM(val).nonzeros()) for k, val in fn(**inputs).items()}


def test_every_kind_of_input_gives_the_keyword_call_bit_for_bit(fn, rng):
    """DM (own sparsity, dense, row for a column), dense numpy (2-D, column-major 1-D), nonzeros, scalars: the
    same arithmetic on the same numbers, so equal to the last bit."""
    call = BufferedFunction(fn)
    S = ca.DM(ca.Sparsity.lower(3), rng.standard_normal(6))
    D = rng.standard_normal((2, 3))
    v = rng.standard_normal(3)
    ref = _reference(fn, S=S, D=D, v=v)
    variants = [
        dict(S=S, D=D, v=v),
        dict(S=ca.densify(S), D=ca.DM(D), v=ca.DM(v).T),
        dict(S=np.asarray(ca.densify(S)), D=D.ravel(order="F"), v=list(v)),
        dict(S=np.asarray(S.nonzeros()), D=D, v=v[:, None]),
    ]
    for inputs in variants:
        got = call(**inputs)
        assert set(got) == {"y", "d", "s"}
        for k in ref:
            np.testing.assert_array_equal(got[k], ref[k])
    np.testing.assert_array_equal(call(S=S, D=1.5, v=0.5)["y"], _reference(fn, S=S, D=1.5, v=0.5)["y"])


def test_an_input_left_out_takes_its_default_again(fn, rng):
    """As in a keyword call: v defaults to 2 even after a call that set it."""
    call = BufferedFunction(fn)
    S, D = ca.DM(ca.Sparsity.lower(3), rng.standard_normal(6)), rng.standard_normal((2, 3))
    call(S=S, D=D, v=rng.standard_normal(3))
    np.testing.assert_array_equal(call(S=S, D=D)["y"], _reference(fn, S=S, D=D)["y"])
    assert call(S=S, D=D)["s"][0] == 6.0


def test_outputs_are_copies_not_the_buffers(fn, rng):
    call = BufferedFunction(fn)
    S = ca.DM(ca.Sparsity.lower(3), rng.standard_normal(6))
    first = call(S=S, D=np.ones((2, 3)), v=np.ones(3))["y"]
    kept = first.copy()
    call(S=S, D=np.zeros((2, 3)), v=np.ones(3))
    np.testing.assert_array_equal(first, kept)


def test_refusals_name_the_input_and_leave_nothing_behind(fn, rng):
    """Unknown names and shapes a keyword call refuses (a transposed matrix, a 1-D array that is neither the
    nonzeros nor a vector) are refused; the inputs of the refused call do not stay in the buffers."""
    call = BufferedFunction(fn)
    with pytest.raises(KeyError, match="no input 'w'.*S, D, v"):
        call(w=1.0)
    with pytest.raises(ValueError, match=r"input D has shape \(2, 3\) \(6 nonzeros\), got \(5,\)"):
        call(D=np.ones(5))
    with pytest.raises(ValueError, match=r"input D has shape \(2, 3\).*got \(3, 2\)"):
        call(D=np.ones((3, 2)))
    with pytest.raises(ValueError, match=r"input D has shape \(2, 3\).*got \(3, 2\)"):
        call(D=ca.DM.ones(3, 2))
    with pytest.raises(ValueError, match=r"input v has shape \(3, 1\).*got \(1, 1, 3\)"):
        call(v=np.ones((1, 1, 3)))
    with pytest.raises(ValueError, match=r"input S has shape \(3, 3\) \(6 nonzeros\), got \(9,\)"):
        call(S=np.ones(9))
    S, D = ca.DM(ca.Sparsity.lower(3), rng.standard_normal(6)), rng.standard_normal((2, 3))
    with pytest.raises(ValueError):
        call(v=[10.0, 10.0, 10.0], D=np.ones(5))
    assert call(S=S, D=D)["s"][0] == 6.0  # v back at its default, 2


def _infeasible_qp(error_on_fail):
    """x ∈ [0, 1]², x₁ + x₂ ≥ 3: qpOASES returns a non-zero status."""
    return ca.conic("infeasible", "qpoases", {"h": ca.Sparsity.diag(2), "a": ca.Sparsity.dense(1, 2)},
                    {"printLevel": "none", "error_on_fail": error_on_fail})


def test_a_failed_solve_raises_or_reports_as_the_function_was_built():
    """error_on_fail (CasADi's option): with it the buffered call raises as the keyword call does, without
    it both return and report the same status."""
    inputs = dict(h=np.ones(2), g=np.zeros(2), a=np.ones((1, 2)), lba=3.0, uba=np.inf, lbx=0.0, ubx=1.0)
    quiet = _infeasible_qp(False)
    quiet(**inputs)
    expected = quiet.stats()["return_status"]
    call = BufferedFunction(_infeasible_qp(False))
    call(**inputs)
    assert not call.stats()["success"] and call.stats()["return_status"] == expected
    loud = _infeasible_qp(True)
    with pytest.raises(RuntimeError):
        loud(**inputs)
    with pytest.raises(RuntimeError, match="conic process failed"):
        BufferedFunction(_infeasible_qp(True))(**inputs)


def test_warm_started_qp_solves_agree_with_keyword_calls_bit_for_bit(rng):
    """The chain's use: a sequence of qpOASES solves with a sparse Hessian and a constraint, each warm-started
    from the last; the buffered calls (one memory of their own) give the keyword calls' answers exactly."""
    m = 6
    structure = {"h": ca.Sparsity.banded(m, 1), "a": ca.Sparsity.dense(1, m)}
    kw = ca.conic("qp", "qpoases", structure, {"printLevel": "none"})
    call = BufferedFunction(ca.conic("qp", "qpoases", structure, {"printLevel": "none"}))
    A = rng.standard_normal((4, m))
    H = ca.project(ca.DM(A.T @ A + np.eye(m)), structure["h"])
    warm_kw, warm_buf = {}, {}
    for _ in range(4):
        inputs = dict(h=H, g=rng.standard_normal(m), a=np.ones((1, m)), lba=-0.5, uba=0.5, lbx=0.0, ubx=1.0)
        ref = {k: np.asarray(v).ravel() for k, v in kw(**inputs, **warm_kw).items()}
        got = call(**inputs, **warm_buf)
        for k in ("x", "lam_x", "lam_a", "cost"):
            np.testing.assert_array_equal(got[k], ref[k])
        warm_kw = {"x0": ref["x"], "lam_x0": ref["lam_x"], "lam_a0": ref["lam_a"]}
        warm_buf = {"x0": got["x"], "lam_x0": got["lam_x"], "lam_a0": got["lam_a"]}


def test_it_pickles_as_its_function(fn, rng):
    call = pickle.loads(pickle.dumps(BufferedFunction(fn)))
    S, D, v = ca.DM(ca.Sparsity.lower(3), rng.standard_normal(6)), rng.standard_normal((2, 3)), rng.standard_normal(3)
    np.testing.assert_array_equal(call(S=S, D=D, v=v)["y"], _reference(fn, S=S, D=D, v=v)["y"])
