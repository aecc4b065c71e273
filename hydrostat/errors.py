"""Exceptions that name what is wrong and where."""
from __future__ import annotations


class HydrostatError(Exception):
    """Base class of every error hydrostat raises on purpose."""


class MeshError(HydrostatError, ValueError):
    """A mesh is unusable: inverted or degenerate elements, bad indices."""


class ModelError(HydrostatError, ValueError):
    """A model definition is inconsistent (muscles, boundary conditions, settings)."""


class SimulationError(HydrostatError, RuntimeError):
    """A time step failed; ``last_good_state`` holds the state before it.

    Attributes
    ----------
    step:
        Index of the step that failed.
    last_good_state:
        The :class:`hydrostat.state.State` at the start of the failed step.
    """

    def __init__(self, message: str, step: int, last_good_state):
        super().__init__(message)
        self.step = step
        self.last_good_state = last_good_state
