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
    reads the ArtiSynth tongue; a path ending in ``.toml`` reads a model file."""
    if name.endswith(".toml"):  # a model file (hydrostat.data.modelfile)
        from hydrostat.data.modelfile import read_model

        return read_model(name, **options)
    key, sep, arg = name.partition(":")
    if key == "artisynth":
        try:
            from .artisynth import load_artisynth
        except ImportError as e:  # pragma: no cover - until the importer lands
            raise ModelError("the ArtiSynth importer is not available in this version") from e
        return load_artisynth(arg or None, **options)
    if key not in MODELS:
        raise ModelError(f"unknown model {name!r}; choose one of: {', '.join(sorted(MODELS))}, artisynth[:PATH]")
    if sep:
        raise ModelError(f"model {key!r} takes no argument, got {name!r}; only artisynth:PATH names a data folder")
    model = MODELS[key](**options)
    model.source = {"spec": key, **{k: v for k, v in model.source.items() if k != "spec"}}
    return model


def model_spec(name: str, artisynth_dir: str | None = None) -> str:
    """``name`` as get_model's spec: ``artisynth`` with a data folder becomes ``artisynth:PATH``."""
    return f"artisynth:{artisynth_dir}" if name == "artisynth" and artisynth_dir else name


def get_model_with_exciters(spec: str, exciters: str | None = None, **options):
    """The model ``spec`` with the exciter set a task asks for ('bilateral' or 'unilateral').

    The tongues build either set (a model file the sets it has); the beam has its one set, so ``exciters`` is
    not passed to it. ``options`` go to the model's builder (e.g. ``refine=1`` for the ArtiSynth tongue).
    """
    key = "file" if spec.endswith(".toml") else spec.partition(":")[0]
    if key in ("tongue", "artisynth", "file") and exciters is not None:
        return get_model(spec, exciters=exciters, **options)
    return get_model(spec, **options)
