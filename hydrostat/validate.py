"""Checks at the boundaries: every number a user gives is checked where it enters.

Each check returns the value (converted) or raises :class:`ParameterError`
naming the parameter, the value, the allowed range and what the parameter
means, so a mistyped weight never becomes a plausible-looking run. Settings
dataclasses call these from ``__post_init__``, term constructors from
``__init__`` and the CLI before anything is built.
"""
from __future__ import annotations

import math
import numbers
import os
from typing import Iterable

import numpy as np

from .errors import HydrostatError


class ParameterError(HydrostatError, ValueError):
    """A parameter value is outside what it can mean."""

    def __init__(self, name: str, value, allowed: str, meaning: str = ""):
        self.name, self.value, self.allowed = name, value, allowed
        what = f" ({meaning})" if meaning else ""
        super().__init__(f"{name} = {value!r} is not allowed: {name}{what} must be {allowed}")


def real(name: str, value, meaning: str = "", *, minimum: float | None = None, maximum: float | None = None,
         strict_minimum: bool = False, allowed: str | None = None) -> float:
    """A finite real number within [minimum, maximum] (``strict_minimum``: > minimum)."""
    def fail():
        rng = allowed or _describe(minimum, maximum, strict_minimum)
        raise ParameterError(name, value, rng, meaning)

    if isinstance(value, bool) or not isinstance(value, (numbers.Real, np.floating, np.integer)):
        if isinstance(value, str):
            try:
                value_f = float(value)
            except ValueError:
                fail()
        else:
            fail()
    else:
        value_f = float(value)
    if not math.isfinite(value_f):
        fail()
    if minimum is not None and (value_f < minimum or (strict_minimum and value_f == minimum)):
        fail()
    if maximum is not None and value_f > maximum:
        fail()
    return value_f


def nonnegative(name: str, value, meaning: str = "", maximum: float | None = None) -> float:
    return real(name, value, meaning, minimum=0.0, maximum=maximum)


def positive(name: str, value, meaning: str = "", maximum: float | None = None) -> float:
    return real(name, value, meaning, minimum=0.0, strict_minimum=True, maximum=maximum)


def integer(name: str, value, meaning: str = "", *, minimum: int | None = None, maximum: int | None = None) -> int:
    """An integer (a float with an integral value is accepted) within [minimum, maximum]."""
    ok = isinstance(value, (numbers.Integral, np.integer)) and not isinstance(value, bool)
    if not ok and isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        ok = True
    if not ok or (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        rng = "an integer" + (f" ≥ {minimum}" if minimum is not None else "") + \
              (f" and ≤ {maximum}" if maximum is not None else "")
        raise ParameterError(name, value, rng, meaning)
    return int(value)


def environment_integer(variable: str, meaning: str = "", *, minimum: int | None = None) -> int | None:
    """The environment variable ``variable`` as an integer ≥ ``minimum``, or None when it is unset or empty."""
    raw = os.environ.get(variable, "").strip()
    if not raw:
        return None
    name = f"${variable}"
    try:
        value = int(raw)
    except ValueError:
        raise ParameterError(name, raw, "an integer" + (f" ≥ {minimum}" if minimum is not None else ""),
                             meaning) from None
    return integer(name, value, meaning, minimum=minimum)


def choice(name: str, value, options: Iterable[str], meaning: str = "") -> str:
    options = tuple(options)
    if value not in options:
        raise ParameterError(name, value, "one of " + ", ".join(repr(o) for o in options), meaning)
    return value


def reals(name: str, values, meaning: str = "", *, minimum: float | None = None, maximum: float | None = None,
          shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A finite float array (of ``shape`` if given) with every entry within [minimum, maximum]."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(name, values, "an array of real numbers", meaning) from None
    if shape is not None and arr.shape != shape:
        raise ParameterError(name, f"array of shape {arr.shape}", f"of shape {shape}", meaning)
    bad = ~np.isfinite(arr)
    if minimum is not None:
        bad |= arr < minimum
    if maximum is not None:
        bad |= arr > maximum
    if bad.any():
        i = np.unravel_index(int(np.flatnonzero(bad.ravel())[0]), arr.shape) if arr.ndim else ()
        where = f"{name}[{', '.join(map(str, i))}]" if arr.ndim else name
        raise ParameterError(where, arr[i].item() if arr.ndim else arr.item(),
                             "finite" + (" and " + _describe(minimum, maximum, False) if (minimum is not None or maximum is not None) else ""),
                             meaning)
    return arr


def _describe(minimum, maximum, strict_minimum) -> str:
    if minimum is not None and maximum is not None:
        return f"a finite number in {'(' if strict_minimum else '['}{minimum:g}, {maximum:g}]"
    if minimum is not None:
        return f"a finite number {'>' if strict_minimum else '≥'} {minimum:g}"
    if maximum is not None:
        return f"a finite number ≤ {maximum:g}"
    return "a finite number"


# -- command-line options of scripts (the studies): the same checks as argparse types -------------------------
def option_integer(minimum: int | None = None, maximum: int | None = None, meaning: str = ""):
    """An argparse ``type`` for an integer option within [minimum, maximum] (:func:`integer`): argparse then
    names the option and exits with status 2, as it does for a value it cannot parse."""
    def parse(text: str) -> int:
        import argparse

        try:
            return integer("value", int(text), meaning, minimum=minimum, maximum=maximum)
        except (ValueError, ParameterError) as e:
            raise argparse.ArgumentTypeError(_option_message(text, e)) from None
    parse.__name__ = "integer"
    return parse


def option_real(minimum: float | None = None, maximum: float | None = None, strict_minimum: bool = False,
                meaning: str = ""):
    """An argparse ``type`` for a finite real option within [minimum, maximum] (:func:`real`)."""
    def parse(text: str) -> float:
        import argparse

        try:
            return real("value", text, meaning, minimum=minimum, maximum=maximum, strict_minimum=strict_minimum)
        except ParameterError as e:
            raise argparse.ArgumentTypeError(_option_message(text, e)) from None
    parse.__name__ = "number"
    return parse


def _option_message(text: str, error: Exception) -> str:
    allowed = getattr(error, "allowed", None) or "an integer"
    return f"{text!r}: must be {allowed}"


def distinct_option():
    """An argparse ``action`` for a list option (nargs '+' or '*') that refuses a value given twice (a task
    or a horizon listed twice ran twice and was reported twice) and an empty list."""
    import argparse

    class Distinct(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            values = list(values)
            if not values:
                parser.error(f"argument {option_string}: give at least one value")
            twice = [v for i, v in enumerate(values) if v in values[:i]]
            if twice:
                parser.error(f"argument {option_string}: {twice[0]!r} is given twice")
            setattr(namespace, self.dest, values)

    return Distinct
