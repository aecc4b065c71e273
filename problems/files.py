"""Built-in models as model files, and task files with their models (:mod:`hydrostat.data`).

Model and task files: ``export_model("tongue", "tongue.toml")`` writes the model, its mesh as
``tongue.vtu`` beside it, and for the tongues both exciter sets (bilateral,
the default, and unilateral), so that tasks of either kind run on the file.
"""
from __future__ import annotations

import tomllib
from pathlib import Path

from hydrostat.data.modelfile import write_model

from . import MODELS, get_model, split_spec

#: exciter sets of the models that have several, default first
EXCITER_SETS = {"tongue": ("bilateral", "unilateral"), "artisynth": ("bilateral", "unilateral")}


def export_model(spec: str, path: str | Path) -> Path:
    """Write model ``spec`` (``beam``, ``tongue``, ``artisynth[:PATH]``) as a model file at ``path``."""
    key = spec.partition(":")[0]
    sets = EXCITER_SETS.get(key)
    if not sets:
        return write_model(get_model(spec), path)
    models = {s: get_model(spec, exciters=s) for s in sets}
    base = models[sets[0]]
    return write_model(base, path, exciter_sets={s: (m.name, m.muscles.exciters) for s, m in models.items()},
                       default_exciters=sets[0])


def exciter_set_names(spec: str) -> tuple[str, ...] | None:
    """The names of the exciter sets model ``spec`` can be built with: () for a model with one unnamed set
    (the beam, a model file without ``[[exciter_set]]``); None when unknown, as for a model file that
    cannot be read, so that building the model says what is wrong with it."""
    base = split_spec(spec)[0]
    if base.endswith(".toml"):
        try:
            sets = tomllib.loads(Path(base).read_text(encoding="utf-8")).get("exciter_set", [])
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            return None
        names = [s.get("name") for s in sets if isinstance(s, dict)] if isinstance(sets, list) else []
        return tuple(names) if all(isinstance(n, str) for n in names) else None
    key = base.partition(":")[0]
    return EXCITER_SETS.get(key, () if key in MODELS else None)


def model_and_task(task_file: str | Path, model: str | None = None):
    """The model and the marker task of a task file (:mod:`hydrostat.data.taskfile`).

    ``model`` (a spec for :func:`problems.get_model`, e.g. ``beam`` or a model
    file) overrides the model the task file names; the model is built with
    the exciter set the task file asks for, if any: one of the model's set names
    (:func:`exciter_set_names`), none for a model with a single unnamed set.
    """
    from hydrostat.data.errors import DataFileError
    from hydrostat.data.taskfile import read_task, task_exciters, task_model_spec

    from . import get_model_with_exciters

    spec = model or task_model_spec(task_file)
    if spec is None:
        raise DataFileError(task_file, "model", "the task file names no model: add model = \"…\" or pass --model")
    exciters = task_exciters(task_file)
    sets = exciter_set_names(spec) if exciters is not None else None
    # the builders refuse an unknown set without naming the task file, and a one-set model ignores it
    if sets is not None and exciters not in sets:
        raise DataFileError(task_file, "exciters", f"no exciter set {exciters!r} on model {spec}; " + (
            f"it has: {', '.join(sets)}" if sets else "it has a single exciter set, which has no name: remove the key"))
    m = get_model_with_exciters(spec, exciters)
    return m, read_task(task_file, m)
