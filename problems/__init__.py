"""Concrete models and tasks, reachable by name: ``problems.get_model("tongue")``."""
from __future__ import annotations

from pathlib import Path

from hydrostat.errors import ModelError


def _beam(**kw):
    from .beam import beam

    return beam(**kw)


def _tongue(**kw):
    from .tongue import tongue

    return tongue(**kw)


MODELS = {"beam": _beam, "tongue": _tongue}


#: builder options a model spec may carry after ``?`` (``artisynth:PATH?refine=1``), with their types
SPEC_OPTIONS = {"refine": int}


def split_spec(name: str) -> tuple[str, dict]:
    """``name`` without its ``?key=value&…`` tail, and that tail's builder options.

    A model's ``source["spec"]`` records the options that change the model (a refined tongue), so that a
    replay or a resumed run rebuilds the model it ran on, not the coarse one.
    """
    base, sep, query = name.partition("?")
    options = {}
    for item in query.split("&") if sep else ():
        key, eq, value = item.partition("=")
        if key not in SPEC_OPTIONS or not eq:
            raise ModelError(f"model spec {name!r}: unknown option {item!r}; a spec takes "
                             f"{', '.join(k + '=…' for k in SPEC_OPTIONS)} after '?'")
        try:
            options[key] = SPEC_OPTIONS[key](value)
        except ValueError:
            raise ModelError(f"model spec {name!r}: option {key} needs a {SPEC_OPTIONS[key].__name__}, "
                             f"got {value!r}") from None
    return base, options


def get_model(name: str, **options):
    """Build a model by name (``tongue``, the procedural default, or ``beam``); ``artisynth[:PATH]``
    reads the ArtiSynth tongue; a path ending in ``.toml`` reads a model file. Builder options may also
    come in the spec (``artisynth:PATH?refine=1``, :func:`split_spec`); they must agree with ``options``."""
    name, spec_options = split_spec(name)
    for key, value in spec_options.items():
        if options.setdefault(key, value) != value:
            raise ModelError(f"model spec {name!r} asks for {key}={value}, the caller for {key}={options[key]}")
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
    if has_exciter_sets(spec) and exciters is not None:
        return get_model(spec, exciters=exciters, **options)
    return get_model(spec, **options)


def has_exciter_sets(spec: str) -> bool:
    """Whether the model ``spec`` names is built with a choice of exciter sets (the tongues, a model file);
    the beam has one."""
    base = split_spec(spec)[0]
    return base.endswith(".toml") or base.partition(":")[0] in ("tongue", "artisynth")


def model_and_named_task(name: str, task_name: str, artisynth_dir: str | None = None):
    """(model, task): the model ``name`` (as :func:`model_spec` takes it) with the exciter set that the named
    task asks for, and that task (its ArtiSynth probe trajectories on the ArtiSynth tongue)."""
    from .tasks import TASK_EXCITERS, get_task

    model = get_model_with_exciters(model_spec(name, artisynth_dir), TASK_EXCITERS[task_name])
    return model, get_task(task_name, model, data_dir=artisynth_dir if name == "artisynth" else None)


def model_option(refined: bool = False):
    """An argparse ``type`` for a study's model names: the built-in models (beam, tongue), the ArtiSynth
    tongue (artisynth), with ``refined`` also ``<name>-refined`` (every hex split into 8), or a model file
    (.toml) that exists. A typo is refused by argparse with the names it takes, before any work."""
    import argparse

    names = [*MODELS, "artisynth"]
    if refined:
        names += ["tongue-refined", "artisynth-refined"]

    def parse(text: str) -> str:
        if text in names or (text.endswith(".toml") and Path(text).is_file()):
            return text
        raise argparse.ArgumentTypeError(f"{text!r} is not a model: choose from {', '.join(names)} "
                                         "or give an existing .toml model file")
    parse.__name__ = "model"
    return parse


def study_parser(doc: str, tasks):
    """A study's argument parser (described by its docstring's first line) with --artisynth, --model and
    --tasks, read back by :func:`chosen_model`."""
    import argparse
    import os

    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--artisynth", default=os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    parser.add_argument("--model", default=None, choices=("artisynth", "tongue", "beam"),
                        help="artisynth (default when its data are given), tongue or beam")
    from hydrostat.validate import distinct_option

    parser.add_argument("--tasks", nargs="+", default=list(tasks), choices=tasks, action=distinct_option())
    return parser


def chosen_model(parser, args) -> str:
    """The model a study's arguments ask for (:func:`study_parser`); a parser error when it is the
    ArtiSynth tongue and its data are not given."""
    model = args.model or ("artisynth" if args.artisynth else "tongue")
    if model == "artisynth" and not args.artisynth:
        parser.error("--model artisynth needs the model's data: pass --artisynth PATH or set HYDROSTAT_ARTISYNTH_DIR")
    return model
