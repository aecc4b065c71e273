"""Built-in models as model files, and task files with their models (:mod:`hydrostat.data`).

Model and task files: ``export_model("tongue", "tongue.toml")`` writes the model, its mesh as
``tongue.vtu`` beside it, and for the tongues both exciter sets (bilateral,
the default, and unilateral), so that tasks of either kind run on the file.
"""
from __future__ import annotations

from pathlib import Path

from hydrostat.data.modelfile import write_model

from . import get_model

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


def model_and_task(task_file: str | Path, model: str | None = None):
    """The model and the marker task of a task file (:mod:`hydrostat.data.taskfile`).

    ``model`` (a spec for :func:`problems.get_model`, e.g. ``beam`` or a model
    file) overrides the model the task file names; the model is built with
    the exciter set the task file asks for, if any.
    """
    from hydrostat.data.errors import DataFileError
    from hydrostat.data.taskfile import read_task, task_file_info, task_model_spec

    from . import get_model_with_exciters

    spec = model or task_model_spec(task_file)
    if spec is None:
        raise DataFileError(task_file, "model", "the task file names no model: add model = \"…\" or pass --model")
    exciters = task_file_info(task_file).get("exciters")
    m = get_model_with_exciters(spec, exciters)
    return m, read_task(task_file, m)
