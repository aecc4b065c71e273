"""Concrete models and tasks, reachable by name: ``problems.get_model("tongue")``."""
from __future__ import annotations

from hydrostat.errors import ModelError


def _beam(**kw):
    from .beam import beam

    return beam(**kw)


def _tongue(**kw):
    from .tongue import tongue

    return tongue(**kw)


MODELS = {"beam": _beam, "tongue": _tongue}


def get_model(name: str, **options):
    """Build a model by name (``tongue``, the procedural default, or ``beam``); ``artisynth[:PATH]``
    reads the ArtiSynth tongue."""
    key, _, arg = name.partition(":")
    if key == "artisynth":
        try:
            from .artisynth import load_artisynth
        except ImportError as e:  # pragma: no cover - until the importer lands
            raise ModelError("the ArtiSynth importer is not available in this version") from e
        return load_artisynth(arg or None, **options)
    if key not in MODELS:
        raise ModelError(f"unknown model {name!r}; choose one of: {', '.join(sorted(MODELS))}, artisynth[:PATH]")
    return MODELS[key](**options)
