r"""Sweeps: grids of independent cases run on dask.distributed, cached, written atomically per case.

A case is a JSON-able configuration dict; a case function maps it to a
JSON-able result dict. :func:`run_sweep` runs every case and returns one
record per case, in input order::

    {"key", "config", "code_version", "status": "ok" | "failed" | "lost",
     "result" | "error", "seconds"}

- Where: by default a ``LocalCluster`` on this machine, one worker process
  per core, each single-threaded, with ``MKL_NUM_THREADS=1``,
  ``OMP_NUM_THREADS=1`` and ``HYDROSTAT_THREADS=1`` in the workers (the
  cases are the parallelism; nested threads would oversubscribe the cores).
  ``scheduler=ADDRESS`` uses an existing cluster (``tcp://host:8786``);
  ``scheduler="serial"`` runs the cases in this process, one after another.
- Cache: each case's record is ``<out>/cases/<key>.json`` with key =
  a hash of the full configuration and the function's name. A rerun reuses
  a record only if it finished ("ok") under the same code version (a hash
  of the library's and the problems' files: sources and shipped task data);
  a record from other code is recomputed, and so are failed and lost cases.
  Before any case runs on a cluster, every worker is asked for its code
  version and whether the case function imports there: a worker running
  other code is refused by address (its results would be filed as this
  code's).
- Robustness: the client writes each record atomically as its case
  finishes (temporary file + rename), so a killed worker or an interrupted
  sweep never leaves a half-written record. An exception inside a case is
  caught on the worker and recorded with its traceback; the other cases go
  on. A case whose worker dies is resubmitted by dask (its
  ``allowed-failures``); if it keeps dying it is recorded as "lost".
- Progress: a bar advances as cases finish (any order).
"""
from __future__ import annotations

import hashlib
import importlib
import json
import os
import time
import traceback
from pathlib import Path
from typing import Callable, Iterable

from . import validate
from .errors import HydrostatError
from .output.io import _plain, strict_json, write_json

WORKER_ENV = {"MKL_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "HYDROSTAT_THREADS": "1"}

_VERSION: dict[tuple, str] = {}
#: what an installed package holds: its sources and the package data pyproject.toml ships (a suffix hashed
#: here but not shipped would give an installed worker another version than a source tree; tested)
_VERSIONED = (".py", ".csv", ".toml")


def code_version(packages: Iterable[str] = ("hydrostat", "problems")) -> str:
    """Hash of the files of ``packages`` (sources and package data such as problems/examples' task files,
    by :data:`_VERSIONED` suffix; not bytecode) and hydrostat's version: changes with any change of the code
    or of the data it ships."""
    packages = tuple(packages)
    if packages not in _VERSION:
        from . import __version__

        h = hashlib.sha256(__version__.encode())
        for name in packages:
            try:
                mod = importlib.import_module(name)
            except ImportError:
                continue
            root = Path(mod.__file__).parent
            for f in sorted(root.rglob("*")):
                # what an installed package holds (its source and package data), not an editor's or a build's
                if f.suffix not in _VERSIONED or "__pycache__" in f.parts or not f.is_file():
                    continue
                h.update(str(f.relative_to(root)).encode())
                h.update(f.read_bytes())
        _VERSION[packages] = h.hexdigest()[:16]
    return _VERSION[packages]


def function_name(function) -> str:
    """``module:qualname`` of a case function (also accepted as a string)."""
    if isinstance(function, str):
        return function
    return f"{function.__module__}:{function.__qualname__}"


def resolve(function) -> Callable[[dict], dict]:
    if callable(function):
        return function
    module, _, attr = str(function).partition(":")
    if not attr:
        raise HydrostatError(f"case function {function!r} must be given as 'module:function'")
    return getattr(importlib.import_module(module), attr)


def case_key(function, config: dict) -> str:
    """Hash of the case function's name and the full configuration (sorted keys)."""
    text = json.dumps({"function": function_name(function), "config": config}, sort_keys=True, default=_plain)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def run_case(function, config: dict) -> dict:
    """Run one case, catching its errors: {"status", "result" | "error", "seconds"} (runs on a worker).

    The case runs with :data:`WORKER_ENV`'s variables set where the worker's environment lacks them (a
    cluster started by the user, whose workers hydrostat did not configure, still runs its kernels on one
    thread a case)."""
    for key, value in WORKER_ENV.items():
        os.environ.setdefault(key, value)
    t0 = time.perf_counter()
    try:
        result = resolve(function)(dict(config))
        # a result that cannot be written (a NaN, an object JSON has no form for) is the case's failure: the
        # record is written as the others are, not the sweep stopped at it
        strict_json(result, "result")
        return {"status": "ok", "result": result, "seconds": time.perf_counter() - t0}
    except Exception as e:  # noqa: BLE001 - a failed case is recorded, the sweep goes on
        return {"status": "failed", "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(),
                "seconds": time.perf_counter() - t0}


def worker_identity(function) -> dict:
    """What a worker runs a case with (runs on each worker before any case): its hydrostat's
    :func:`code_version` and, when ``function`` does not import there, why."""
    try:
        resolve(function)
        error = None
    except Exception as e:  # noqa: BLE001 - reported to the client, which refuses the cluster
        error = f"{type(e).__name__}: {e}"
    return {"code_version": code_version(), "error": error}


def check_workers(client, function) -> None:
    """Refuse a cluster whose workers cannot run ``function`` or run other code than this process: their
    records would be kept under this code's version, and a later sweep would take them as its own. A
    worker that fails the check for another reason (it is dying, its connection dropped) is passed over:
    its cases are lost or run elsewhere, as dask decides. Workers that join later are not asked."""
    import pickle
    import warnings

    answers = client.run(worker_identity, function, on_error="return")
    mine = code_version()
    for address, answer in sorted(answers.items()):
        if isinstance(answer, (ImportError, pickle.UnpicklingError)):  # no hydrostat there, or another one
            raise HydrostatError(f"the dask worker at {address} cannot run hydrostat's sweep "
                                 f"({type(answer).__name__}: {answer}); install this hydrostat (with its problems "
                                 "package) where the workers run")
        if isinstance(answer, BaseException):
            warnings.warn(f"the dask worker at {address} did not answer the sweep's check "
                          f"({type(answer).__name__}: {answer}); its cases may be lost", RuntimeWarning,
                          stacklevel=3)
            continue
        if answer["error"]:
            raise HydrostatError(f"the dask worker at {address} cannot import the case function "
                                 f"{function_name(function)!r}: {answer['error']}")
        if answer["code_version"] != mine:
            raise HydrostatError(
                f"the dask worker at {address} runs other hydrostat code (version {answer['code_version']}, this "
                f"process {mine}): its records would be filed as this code's; install the same version there")


def load_record(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def local_cluster(workers: int | None = None, **kw):
    """A LocalCluster with one single-threaded worker process per core (or ``workers``), WORKER_ENV set."""
    from dask.distributed import LocalCluster

    if workers is None:
        n = os.cpu_count() or 1
    else:
        n = validate.integer("workers", workers, "worker processes", minimum=1)
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, env=dict(WORKER_ENV),
                        dashboard_address=None, **kw)


def connect(scheduler: str, timeout: float = 10.0):
    """A dask Client on the scheduler at ``scheduler``, or a HydrostatError that says how to run locally."""
    from dask.distributed import Client

    if not isinstance(scheduler, str) or not scheduler.strip():
        raise validate.ParameterError("scheduler", scheduler, "an address such as tcp://host:8786",
                                      "dask scheduler of an existing cluster")
    try:
        return Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as e:
        raise HydrostatError(
            f"cannot reach the dask scheduler at {scheduler!r} ({type(e).__name__}: {e}); check the address, or "
            "drop --scheduler (scheduler=None) to run on a local cluster on this machine") from None


def run_sweep(function, cases: list[dict], out: str | Path, scheduler: str | None = None,
              workers: int | None = None, progress: bool = True, client=None, version: str | None = None,
              label: str = "cases") -> list[dict]:
    """Run ``function(config)`` for every config in ``cases`` (module doc); records in input order.

    ``function`` is a module-level callable or ``"module:function"`` that the
    workers can import. ``client`` reuses an existing dask Client.
    """
    out = Path(out)
    version = version or code_version()
    name = function_name(function)
    if workers is not None:
        if scheduler is not None or client is not None:
            where = "scheduler='serial'" if scheduler == "serial" else "an existing cluster"
            raise validate.ParameterError("workers", workers, "not given", f"local worker processes: with {where} "
                                          "the cluster's own workers run the cases; drop --workers")
        validate.integer("workers", workers, "local worker processes", minimum=1)
    # a config as its record keeps it (tuples → lists, numpy → plain): compared with a stored record as stored
    cases = [json.loads(json.dumps(c, default=_plain)) for c in cases]
    keys = [case_key(name, c) for c in cases]
    if len(set(keys)) != len(keys):
        dup = next(c for k, c in zip(keys, cases) if keys.count(k) > 1)
        raise HydrostatError(f"the sweep lists the same case twice: {dup}")
    paths = [out / "cases" / f"{k}.json" for k in keys]
    records: list[dict | None] = []
    todo = []
    for i, (path, config) in enumerate(zip(paths, cases)):
        old = load_record(path)
        if old and old.get("status") == "ok" and old.get("code_version") == version and old.get("config") == config:
            records.append(old)
        else:
            records.append(None)
            todo.append(i)

    def finish(i: int, outcome: dict) -> None:
        rec = {"key": keys[i], "function": name, "config": cases[i], "code_version": version, **outcome}
        try:
            write_json(paths[i], rec)
        except HydrostatError as e:  # (a record that cannot be written: the case fails, the others go on)
            rec = {**{k: v for k, v in rec.items() if k != "result"}, "status": "failed",
                   "error": f"its record could not be written: {e}", "seconds": None}
            write_json(paths[i], rec)
        records[i] = rec

    bar = _progress(len(cases), len(cases) - len(todo), label, progress)
    try:
        if not todo:
            pass
        elif scheduler == "serial":
            for i in todo:
                finish(i, run_case(function, cases[i]))
                bar.update(1)
        else:
            _run_distributed(function, cases, todo, finish, bar, scheduler, workers, client)
    finally:
        bar.close()
    return records  # type: ignore[return-value]


def _run_distributed(function, cases, todo, finish, bar, scheduler, workers, client):
    from dask.distributed import as_completed

    own = []
    if client is None:
        if scheduler is None:
            from dask.distributed import Client

            cluster = local_cluster(workers)
            own.append(cluster)
            client = Client(cluster)
        else:
            client = connect(scheduler)
        own.insert(0, client)
    try:
        check_workers(client, function)
        futures = {}
        for i in todo:
            f = client.submit(run_case, function, cases[i], key=f"case-{i}-{time.time_ns()}", pure=False)
            futures[f] = i
        for f in as_completed(futures):
            i = futures[f]
            try:
                outcome = f.result()
            except Exception as e:  # noqa: BLE001 - e.g. KilledWorker: the case's worker kept dying
                outcome = {"status": "lost", "error": f"{type(e).__name__}: {e}", "seconds": None}
            finish(i, outcome)
            bar.update(1)
    finally:
        for o in own:
            o.close()


def _progress(total: int, done: int, label: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=done, desc=label, unit="case", disable=not enabled, dynamic_ncols=True)


def failures(records: list[dict]) -> list[dict]:
    """The records that did not finish ("failed" or "lost")."""
    return [r for r in records if r.get("status") != "ok"]
