"""Atomic file output: a reader never sees a half-written file."""
from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def publish(tmp: str, path: Path) -> None:
    """Give the temporary file the mode a normally created file has (mkstemp makes it 0600), then rename."""
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, path)


def write_atomic(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    publish(tmp, path)


def save_figure(fig, path: Path, dpi: int = 100, close: bool = True, **savefig) -> Path:
    """Render a matplotlib figure to ``path`` (format from its suffix; png without one) atomically: an
    interrupted run leaves the previous figure, never a truncated one. ``close``: release the figure
    (pyplot keeps every open figure alive)."""
    import io

    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", dpi=dpi, **savefig)
    write_atomic(path, buf.getvalue())
    plt = sys.modules.get("matplotlib.pyplot")  # a figure made without pyplot has nothing to release
    if close and plt is not None:
        plt.close(fig)
    return path


def write_json(path: Path, obj) -> None:
    """Strict JSON: a non-finite number is refused (naming where it is) before anything is written."""
    write_atomic(path, (strict_json(obj, where=Path(path).name) + "\n").encode())


def partial_path(path: Path) -> Path:
    """Where :func:`write_progress` keeps a run's results until it completes: ``<stem>.partial<suffix>``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.partial{path.suffix}")


def write_progress(path: Path, obj: dict, complete: bool, writer=None) -> Path:
    """A long run's results after each finished piece, with ``complete`` in them: while it runs, in
    :func:`partial_path` (an interrupted run keeps what it finished and leaves the last complete results at
    ``path`` as they were); when complete, at ``path``, and the partial file goes. ``writer(path, obj)``:
    how to write (default :func:`write_json`). Returns the path written."""
    path = Path(path)
    target = path if complete else partial_path(path)
    (writer or write_json)(target, {**obj, "complete": bool(complete)})
    if complete:
        partial_path(path).unlink(missing_ok=True)
    return target


def strict_json(obj, where: str = "value", indent: int | None = 2) -> str:
    _refuse_non_finite(obj, where)
    return json.dumps(obj, indent=indent, default=_plain, allow_nan=False)


def _refuse_non_finite(obj, where: str) -> None:
    from ..errors import HydrostatError

    if isinstance(obj, dict):
        for k, v in obj.items():
            _refuse_non_finite(v, f"{where}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _refuse_non_finite(v, f"{where}[{i}]")
    elif isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc" and not np.isfinite(obj).all():
            raise HydrostatError(f"refusing to write {where}: it holds a non-finite number (JSON has none)")
    elif isinstance(obj, (float, np.floating)) and not np.isfinite(obj):
        raise HydrostatError(f"refusing to write {where} = {float(obj)}: JSON has no NaN or Infinity")


def read_json(path: Path):
    """Strict JSON reading: NaN/Infinity tokens are refused (ValueError)."""
    def bad(token):
        raise ValueError(f"non-finite number {token} (not JSON)")

    return json.loads(Path(path).read_text(encoding="utf-8"), parse_constant=bad)


def write_npz(path: Path, **arrays) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
    os.close(fd)
    np.savez_compressed(tmp, **arrays)
    publish(tmp, path)


def _plain(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"cannot write {type(o).__name__} as JSON")
