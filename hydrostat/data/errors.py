"""The error of every file reader here: it names the file, and the key or line where one applies."""
from __future__ import annotations

from pathlib import Path

from ..errors import ModelError


class DataFileError(ModelError):
    """A model, task, mesh or trajectory file that cannot be used as it is.

    ``file`` is the file's name, ``where`` the TOML key (``muscle[2].elements``)
    or ``line N`` (CSV), ``reason`` what is wrong.
    """

    def __init__(self, file: str | Path | None, where: str | None, reason: str):
        self.file = None if file is None else str(file)
        self.where, self.reason = where, reason
        head = ", ".join(p for p in (Path(self.file).name if self.file else None, where) if p)
        super().__init__(f"{head}: {reason}" if head else reason)

    def __reduce__(self):
        return (type(self), (self.file, self.where, self.reason))
