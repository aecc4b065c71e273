"""hydrostat: muscle activations of finite-element muscular hydrostats (the tongue first).

Subpackages: :mod:`hydrostat.fe` (the engine), :mod:`hydrostat.control`
(targets, terms, controllers) and :mod:`hydrostat.output` (run records and
pictures). The public names are importable from here as well, e.g.
``from hydrostat import Simulator, TrackingController, MotionTarget``.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hydrostat")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

#: public name → the module that defines it (imported on first use, so that
#: ``import hydrostat`` stays cheap and CasADi loads only when needed)
_PUBLIC = {
    **dict.fromkeys(("HydrostatError", "MeshError", "ModelError", "SimulationError"), "hydrostat.errors"),
    **dict.fromkeys(("HexMesh",), "hydrostat.fe.mesh"),
    **dict.fromkeys(("Model", "RayleighDamping"), "hydrostat.fe.model"),
    **dict.fromkeys(("Simulator", "StepSettings", "State", "LinearisedStep"), "hydrostat.fe.step"),
    **dict.fromkeys(("Discretisation",), "hydrostat.fe.assembly"),
    **dict.fromkeys(("step_residual",), "hydrostat.fe.symbolic"),
    **dict.fromkeys(("Targets",), "hydrostat.control.targets"),
    **dict.fromkeys(("Term", "TermContext", "Constraint", "MotionTarget", "L2", "WeightedL2", "L1",
                     "ActivationRate", "Effort", "Bounds", "Paralysis"), "hydrostat.control.terms"),
    **dict.fromkeys(("StiffnessTarget",), "hydrostat.control.stiffness"),
    **dict.fromkeys(("stiffness", "max_stiffness"), "hydrostat.fe.stiffness"),
    **dict.fromkeys(("Cubic", "MinMax"), "hydrostat.control.criteria"),
    **dict.fromkeys(("feasible_ranges", "effectiveness"), "hydrostat.control.redundancy"),
    **dict.fromkeys(("ActivationProblem", "ActivationSolver", "QP_SOLVERS", "SOLVERS"), "hydrostat.control.qp"),
    **dict.fromkeys(("TrackingController", "ControllerSettings"), "hydrostat.control.controller"),
    **dict.fromkeys(("RunRecord", "track", "replay"), "hydrostat.output.run"),
}

#: modules of the flat layout before 0.2 → where they live now
_MOVED = {
    **{f"hydrostat.{m}": f"hydrostat.fe.{m}" for m in (
        "mesh", "element", "materials", "forcelength", "kernels", "jit", "assembly", "linsolve", "step",
        "static", "symbolic", "model", "muscles")},
    **{f"hydrostat.{m}": f"hydrostat.control.{m}" for m in ("targets", "terms", "qp", "controller")},
    **{f"hydrostat.{m}": f"hydrostat.output.{m}" for m in ("run", "figures", "plot", "vtk", "summary", "io")},
}


def __getattr__(name: str):
    if name in _PUBLIC:
        value = getattr(importlib.import_module(_PUBLIC[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'hydrostat' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_PUBLIC))


class _MovedModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``import hydrostat.step`` (the old flat layout) gives ``hydrostat.fe.step``, with a DeprecationWarning."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname in _MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        new = _MOVED[spec.name]
        warnings.warn(f"{spec.name} moved to {new}; import it from there", DeprecationWarning, stacklevel=3)
        return importlib.import_module(new)

    def exec_module(self, module):
        pass


if not any(isinstance(f, _MovedModuleFinder) for f in sys.meta_path):
    sys.meta_path.append(_MovedModuleFinder())
