"""The boundary checks: accepted values come back converted, refused ones name parameter, value and range."""
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from hydrostat import validate
from hydrostat.errors import HydrostatError
from hydrostat.validate import ParameterError

nasty = st.one_of(st.just(float("nan")), st.just(float("inf")), st.just(-float("inf")), st.text(max_size=3),
                  st.none(), st.booleans(), st.lists(st.floats(), max_size=2))


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_nonnegative_accepts_exactly_the_finite_nonnegative_floats(x):
    if math.isfinite(x) and x >= 0:
        assert validate.nonnegative("w_a", x) == x
    else:
        with pytest.raises(ParameterError, match=r"w_a = .* must be a finite number ≥ 0"):
            validate.nonnegative("w_a", x, "weight")


@given(nasty)
def test_non_numbers_are_refused_by_name(x):
    if isinstance(x, str):
        try:
            ok = math.isfinite(float(x)) and float(x) > 0
        except ValueError:
            ok = False
        if ok:
            return
    with pytest.raises(HydrostatError, match="h = "):
        validate.positive("h", x, "time step, s")


def test_message_names_meaning_and_range():
    with pytest.raises(ParameterError) as e:
        validate.real("feedback_time", -0.05, "time constant τ of the position feedback, s", minimum=0.0,
                      strict_minimum=True)
    msg = str(e.value)
    assert "feedback_time = -0.05" in msg and "> 0" in msg and "position feedback" in msg
    assert e.value.name == "feedback_time" and e.value.value == -0.05


def test_integer_bounds_and_integral_floats():
    assert validate.integer("steps", 5.0, minimum=1) == 5
    for bad in (-5, 0, 2.5, float("nan"), True, "3"):
        with pytest.raises(ParameterError, match="steps"):
            validate.integer("steps", bad, minimum=1)


def test_reals_names_the_first_bad_entry():
    with pytest.raises(ParameterError, match=r"a\[2\] = 3.0 .*\[0, 1\]"):
        validate.reals("a", [0.1, 0.5, 3.0, -1.0], "activations", minimum=0.0, maximum=1.0)
    np.testing.assert_array_equal(validate.reals("a", [0, 1], minimum=0, maximum=1), [0.0, 1.0])
    with pytest.raises(ParameterError, match="shape"):
        validate.reals("a", [0, 1], shape=(3,))


def test_choice_lists_the_options():
    with pytest.raises(ParameterError, match="'cost', 'constraint'"):
        validate.choice("mode", "soft", ("cost", "constraint"))


def test_environment_integer_names_the_variable(monkeypatch):
    from hydrostat import validate as v

    monkeypatch.delenv("HYDROSTAT_PROBE", raising=False)
    assert v.environment_integer("HYDROSTAT_PROBE", minimum=1) is None
    monkeypatch.setenv("HYDROSTAT_PROBE", " 3 ")
    assert v.environment_integer("HYDROSTAT_PROBE", minimum=1) == 3
    for bad in ("three", "0", "2.5", "nan"):
        monkeypatch.setenv("HYDROSTAT_PROBE", bad)
        with pytest.raises(v.ParameterError, match=r"\$HYDROSTAT_PROBE"):
            v.environment_integer("HYDROSTAT_PROBE", minimum=1)


def test_option_types_refuse_meaningless_values_by_option_name(capsys):
    """The studies' options: argparse names the option and exits with 2 for a value out of range, not an
    integer, not finite, given twice, or an empty list."""
    import argparse

    from hydrostat.validate import distinct_option, option_integer, option_real

    p = argparse.ArgumentParser(prog="study")
    p.add_argument("--steps", type=option_integer(minimum=1))
    p.add_argument("--weights", type=option_real(minimum=0.0), nargs="+", action=distinct_option())
    p.add_argument("--tol", type=option_real(minimum=0.0, strict_minimum=True))
    args = p.parse_args(["--steps", "3", "--weights", "0", "0.5", "--tol", "1e-6"])
    assert (args.steps, args.weights, args.tol) == (3, [0.0, 0.5], 1e-6)
    for argv, message in ((["--steps", "0"], "argument --steps: '0': must be an integer ≥ 1"),
                          (["--steps", "2.5"], "argument --steps: '2.5': must be an integer"),
                          (["--weights", "nan"], "argument --weights: 'nan': must be a finite number ≥ 0"),
                          (["--weights", "-1"], "argument --weights: '-1': must be a finite number ≥ 0"),
                          (["--weights", "1", "1.0"], "argument --weights: 1.0 is given twice"),
                          (["--tol", "0"], "argument --tol: '0': must be a finite number > 0")):
        with pytest.raises(SystemExit) as e:
            p.parse_args(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err
