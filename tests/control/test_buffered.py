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
    return ca.Function("f", [S, D, v], [out, ca.diag(S) * v, ca.sum1(v)], ["S", "D", "v"], ["y", "d", "s"],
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


def test_refusals_name_the_input(fn):
    call = BufferedFunction(fn)
    with pytest.raises(KeyError, match="no input 'w'.*S, D, v"):
        call(w=1.0)
    with pytest.raises(ValueError, match="input D takes 6 values"):
        call(D=np.ones(5))
    with pytest.raises(ValueError, match=r"input D has shape \(2, 3\)"):
        call(D=ca.DM.ones(3, 3))


def test_a_failing_evaluation_raises_as_a_call_does():
    x = ca.SX.sym("x", 2)
    solver = ca.nlpsol("s", "ipopt", {"x": x, "f": ca.sumsqr(x)},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
    call = BufferedFunction(solver)
    with pytest.raises(RuntimeError, match="LBX"):
        call(lbx=1.0, ubx=0.0)
    out = call(lbx=-1.0, ubx=1.0, x0=[0.5, 0.5])  # and the next call works
    assert call.stats()["success"] and np.abs(out["x"]).max() < 1e-8


def test_it_pickles_as_its_function(fn, rng):
    call = pickle.loads(pickle.dumps(BufferedFunction(fn)))
    S, D, v = ca.DM(ca.Sparsity.lower(3), rng.standard_normal(6)), rng.standard_normal((2, 3)), rng.standard_normal(3)
    np.testing.assert_array_equal(call(S=S, D=D, v=v)["y"], _reference(fn, S=S, D=D, v=v)["y"])
