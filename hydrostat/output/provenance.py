"""Where a run's model and task come from, as content hashes.

A run records the model's full spec (with the resolved data path), a hash of
the model's content (mesh, tissue, muscles, boundary conditions), a hash per
data file the model was read from, and a hash of the task's reference
trajectory sampled on the run's time grid. ``replay`` and ``--resume``
compare them and refuse a model or task that differs, saying what differs.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from ..errors import HydrostatError


def file_hash(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _update(h, *items) -> None:
    for it in items:
        if isinstance(it, np.ndarray):
            a = np.ascontiguousarray(it)
            h.update(str((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
        else:
            h.update(repr(it).encode())


def model_hash(model) -> str:
    """SHA-256 of everything about ``model`` that affects a simulation."""
    h = hashlib.sha256()
    m = model.mesh
    _update(h, m.nodes.astype(float), m.elements.astype(np.int64), np.asarray(model.fixed_nodes, dtype=np.int64),
            model.material.key(), model.incompressibility.key(model.material), float(model.density),
            (model.damping.alpha, model.damping.beta), model.mass, tuple(model.gravity), repr(model.passive_fibres))
    for g in model.muscles.groups:
        _update(h, g.name, float(g.max_force), *[np.asarray(f, dtype=np.int64) for f in g.fascicles],
                np.asarray(g.elements if g.elements is not None else [], dtype=np.int64))
    _update(h, repr(model.muscles.exciters) if hasattr(model.muscles, "exciters") else model.exciter_names)
    return h.hexdigest()


def reference_grid(duration: float, h: float) -> np.ndarray:
    n = int(np.ceil(float(duration) / h - 1e-9))
    return h * np.arange(n + 2)


def task_hash(task, h: float | None = None) -> str:
    """SHA-256 of the task's name, nodes, duration and reference positions at 201 times over its duration
    (independent of the step h, so that a changed h is reported as such)."""
    dig = hashlib.sha256()
    _update(dig, str(task.name), np.asarray(task.nodes, dtype=np.int64), float(task.duration))
    for t in np.linspace(0.0, float(task.duration), 201):
        _update(dig, np.round(np.asarray(task.position(float(t)), dtype=float), 15))
    return dig.hexdigest()


def check_reference(task, h: float, n_steps: int) -> None:
    """Refuse a reference that is not finite (or has the wrong size) at a time the run will ask for."""
    from ..validate import ParameterError

    n_nodes = len(np.asarray(task.nodes).ravel())
    times = h * np.arange(n_steps + 2)  # the times a run of n_steps asks for (the controller reads t_k + h)
    for t in times:
        p = np.asarray(task.position(float(t)), dtype=float)
        if p.size != 3 * n_nodes:
            raise ParameterError(f"reference at t = {t:g} s", f"{p.size} values", f"{3 * n_nodes} values "
                                 f"(x, y, z of {n_nodes} target nodes)", f"target positions of task {task.name}")
        if not np.isfinite(p).all():
            bad = float(p.ravel()[~np.isfinite(p.ravel())][0])
            raise ParameterError(f"reference at t = {t:g} s", bad, "finite", f"target position of task {task.name}")


def provenance(model, task, h: float, spec: str | None = None) -> dict:
    """What a run records about where its model and task come from."""
    src = dict(getattr(model, "source", {}) or {})
    out = {"model_spec": spec or src.get("spec") or model.name, "model_hash": model_hash(model),
           "model_files": src.get("files", {}), "task": str(task.name), "task_hash": task_hash(task, h),
           "task_source": str(getattr(task, "source", "")), "task_files": dict(getattr(task, "files", {}) or {})}
    if src.get("data_dir"):
        out["data_dir"] = src["data_dir"]
    return out


def differences(recorded: dict, now: dict, what: str) -> list[str]:
    """Human-readable differences between two provenance dicts (empty: the same)."""
    out = []
    for key, files in (("model_hash", "model_files"), ("task_hash", "task_files")):
        a, b = recorded.get(key), now.get(key)
        if a is not None and a != b:
            fa, fb = recorded.get(files) or {}, now.get(files) or {}
            changed = sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))
            detail = f" (files that differ: {', '.join(changed)})" if changed else ""
            out.append(f"{key.split('_')[0]} content hash differs: the run's {a[:12]}…, {what} {str(b)[:12]}…{detail}")
        elif recorded.get(files) and now.get(files) is not None:
            fa, fb = recorded[files], now[files]
            changed = sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))
            if changed:
                out.append(f"{key.split('_')[0]} data files differ from the run's (SHA-256): {', '.join(changed)}")
    # the spec locates the model (a file's path, the data folder); with equal content hashes the model
    # is the run's wherever it was read from (a moved folder, another machine, a relative path recorded)
    if (recorded.get("model_spec") and now.get("model_spec") and recorded["model_spec"] != now["model_spec"]
            and not same_model(recorded, now)):
        out.append(f"model spec differs: the run's {recorded['model_spec']!r}, {what} {now['model_spec']!r}")
    return out


def same_model(recorded: dict, now: dict) -> bool:
    """Whether two provenance dicts record one model: equal content hashes and data-file hashes."""
    a, b = recorded.get("model_hash"), now.get("model_hash")
    return a is not None and a == b and (recorded.get("model_files") or {}) == (now.get("model_files") or {})


def refuse_differences(recorded: dict | None, now: dict, action: str) -> None:
    if not recorded:
        return
    diff = differences(recorded, now, "now")
    if diff:
        raise HydrostatError(f"cannot {action}: the model or task is not the one the run used: " + "; ".join(diff))


def canonical(obj):
    """``obj`` as its JSON round trip (tuples → lists, numpy → plain), for comparing settings."""
    from .io import _plain

    return json.loads(json.dumps(obj, default=_plain))


def machine(load_start: tuple | None = None, **extra) -> dict:
    """What a benchmark's JSON records of the machine it ran on: CPU (architecture, model, the vector width
    the kernels are built for), cores, Python, and with ``load_start`` (``os.getloadavg()`` when the run
    began) the 1/5/15-minute load at its start and end. Figures from two machines differ by their CPUs
    (another model, AVX-512 or not) more than by anything a change does, so a reader must see which."""
    import os
    import platform

    from ..fe.jit import native_target

    out = {"cpu": platform.processor() or platform.machine(), "cpu_model": _cpu_model(),
           "vector_bits": 8 * native_target().vector_bytes, "cores": os.cpu_count(),
           "python": platform.python_version(), **extra}
    if load_start is not None:
        out["load_average_1_5_15min"] = {"start": list(load_start), "end": list(os.getloadavg())}
    return out


def _cpu_model() -> str | None:
    """The CPU's model name (Linux: /proc/cpuinfo), or None where the system does not say."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Model", "cpu model") and value.strip():
                    return value.strip()
    except OSError:
        pass
    return None
