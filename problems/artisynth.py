"""Importer of the ArtiSynth / ANSYS 3D tongue (Buchaillard et al. 2009; Stavness et al. 2011/2012).

The data are not shipped with hydrostat: pass the directory of the
artisynth_models ``tongue3d`` geometry (see SPEC §5) to :func:`load_artisynth`
or set ``HYDROSTAT_ARTISYNTH_DIR``. Expected files::

    tongue.node  tongue.elem  CreateMuscles.mac  Fibers.mac  MuscleMaxForce.txt
    jawAttachments.txt  hyoidAttachments.txt  exciters/SL_L.art  exciters/SL_R.art

The individual parsers (:func:`read_nodes`, :func:`read_elements`,
:func:`read_groups`, :func:`read_fibres`, :func:`read_max_forces`,
:func:`read_index_list`, :func:`read_exciter`) return plain numpy arrays and
dicts in the files' own numbering (ANSYS ids). They read bytes as Latin-1,
accept CRLF, blank lines and ``!`` comments, and raise
:class:`ArtisynthFormatError` naming the file and the 1-based line of the first
malformed or inconsistent statement. Optional arguments (``node_ids``,
``element_ids``, …) let a parser check references into other files while it
still knows the line.

Conventions of the model: x points posterior, the ``_L`` groups lie at −y, and
the styloid insertions (ANSYS ids 4042 and 4037, not in ``tongue.node``) are
added as fixed nodes after the tongue's nodes.
"""
from __future__ import annotations

import os
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from hydrostat.errors import ModelError
from hydrostat.fe.mesh import HexMesh
from hydrostat.fe.model import Model
from hydrostat.fe.muscles import Exciter, MuscleGroup, MuscleSystem

#: environment variable naming the data directory when no path is given
ENV_VAR = "HYDROSTAT_ARTISYNTH_DIR"

#: zero-based indices of the 14 anterior surface target nodes (SPEC §4)
TIP_NODES = np.array([338, 339, 340, 341, 919, 359, 926, 361, 751, 752, 753, 754, 772, 774], dtype=np.int64)

#: styloid insertions used by STY_R (4042, +y) and STY_L (4037, −y), metres;
#: appended in this order after the nodes of ``tongue.node``
STYLOID_NODES: dict[int, tuple[float, float, float]] = {
    4042: (0.14984029, 0.035891287, 0.125),
    4037: (0.14984029, -0.035891287, 0.125),
}

#: largest integer accepted in a file (keeps ids inside int64 and ranges sane)
_MAX_INT = 2**31 - 1
#: largest ESEL range expanded when the element ids are not known
_MAX_RANGE = 10**6

_INT = re.compile(r"[+-]?[0-9]+", re.ASCII)
_FLOAT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*", re.ASCII)
_ASSIGN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)\s*(?:\(([^()]*)\))?\s*=\s*(.*?)\s*", re.ASCII)
_COMMAND = re.compile(r"[*/]?[A-Za-z][A-Za-z0-9_]*", re.ASCII)
_TARGET = re.compile(r"b/([0-9]+)/f/([0-9]+)", re.ASCII)
_SIDE = re.compile(r"(.+)_([LR])", re.ASCII)


# -- errors -------------------------------------------------------------------
class ArtisynthError(ModelError):
    """The ArtiSynth tongue data are missing or inconsistent across files."""


class ArtisynthFormatError(ArtisynthError):
    """A malformed or inconsistent statement in one file; names the file and 1-based line."""

    def __init__(self, file: str | Path, line: int | None, message: str):
        self.file = Path(file).name
        self.line = line
        self.reason = message
        where = self.file if line is None else f"{self.file} line {line}"
        super().__init__(f"{where}: {message}")

    def __reduce__(self):
        return (type(self), (self.file, self.line, self.reason))


def _show(text: str, limit: int = 80) -> str:
    """A line for an error message: repr, shortened."""
    return repr(text if len(text) <= limit else text[: limit - 1] + "…")


# -- reading lines --------------------------------------------------------------
def _strip_comment(text: str) -> str:
    """``text`` without an ANSYS ``!`` comment (a ``!`` inside '…' does not count)."""
    quoted = False
    for i, ch in enumerate(text):
        if ch == "'":
            quoted = not quoted
        elif ch == "!" and not quoted:
            return text[:i]
    return text


def _content_lines(path: Path, comments: bool = True) -> Iterator[tuple[int, str]]:
    """(1-based line number, stripped text) of the non-blank lines, ``!`` comments removed
    unless ``comments`` is False (ArtiSynth .art files have none).

    Bytes are decoded as Latin-1 (every byte decodes), lines split on LF only
    with a trailing CR dropped, so that line numbers match what an editor shows.
    """
    try:
        data = path.read_bytes().decode("latin-1")
    except OSError as exc:
        raise ArtisynthError(f"cannot read ArtiSynth data file {path}: {exc.strerror or exc}") from exc
    for number, raw in enumerate(data.split("\n"), start=1):
        text = raw.rstrip("\r")
        text = (_strip_comment(text) if comments else text).strip()
        if text:
            yield number, text


def _int(file: Path, line: int, token: str, what: str, minimum: int | None = None) -> int:
    """An integer token, or a format error naming ``what``."""
    token = token.strip()
    if not _INT.fullmatch(token):
        raise ArtisynthFormatError(file, line, f"{what} must be an integer, got {_show(token)}")
    value = int(token)
    if abs(value) > _MAX_INT:
        raise ArtisynthFormatError(file, line, f"{what} {value} is out of range")
    if minimum is not None and value < minimum:
        raise ArtisynthFormatError(file, line, f"{what} must be ≥ {minimum}, got {value}")
    return value


def _float(file: Path, line: int, token: str, what: str) -> float:
    """A finite real token, or a format error naming ``what``."""
    if not _FLOAT.fullmatch(token):
        raise ArtisynthFormatError(file, line, f"{what} must be a number, got {_show(token)}")
    value = float(token)
    if not np.isfinite(value):
        raise ArtisynthFormatError(file, line, f"{what} {token} is not finite")
    return value


# -- tongue.node / tongue.elem --------------------------------------------------
def read_nodes(path: str | Path, consecutive: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """ANSYS node file, lines ``id x y z`` (metres) → ids (n,) and coordinates (n, 3).

    With ``consecutive`` the ids must be 1, 2, …, n in file order, so that
    index = id − 1 (the convention of the attachment and target lists).
    """
    path = Path(path)
    ids: list[int] = []
    xyz: list[list[float]] = []
    seen: dict[int, int] = {}
    for line, text in _content_lines(path):
        tok = text.split()
        if len(tok) != 4:
            raise ArtisynthFormatError(path, line, f"expected 'id x y z', got {_show(text)}")
        nid = _int(path, line, tok[0], "node id", minimum=1)
        if nid in seen:
            raise ArtisynthFormatError(path, line, f"duplicate node id {nid} (first on line {seen[nid]})")
        if consecutive and nid != len(ids) + 1:
            raise ArtisynthFormatError(
                path, line, f"node ids must run 1, 2, … in order; expected {len(ids) + 1}, got {nid}")
        seen[nid] = line
        ids.append(nid)
        xyz.append([_float(path, line, t, "coordinate") for t in tok[1:]])
    if not ids:
        raise ArtisynthFormatError(path, None, "no nodes")
    return np.array(ids, dtype=np.int64), np.array(xyz, dtype=float)


def read_elements(path: str | Path, node_ids: Iterable[int] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ANSYS element file, lines of 8 node ids, 5 attributes, element id.

    Returns element ids (e,), connectivity (e, 8) as node ids in ANSYS corner
    order, and attributes (e, 5) (MAT, TYPE, REAL, SECNUM, ESYS). With
    ``node_ids`` every referenced node must be one of them.
    """
    path = Path(path)
    known = None if node_ids is None else set(int(i) for i in node_ids)
    ids: list[int] = []
    conn: list[list[int]] = []
    attrs: list[list[int]] = []
    seen: dict[int, int] = {}
    for line, text in _content_lines(path):
        tok = text.split()
        if len(tok) != 14:
            raise ArtisynthFormatError(
                path, line, f"expected 8 node ids, 5 attributes and an element id (14 integers), got {_show(text)}"
            )
        eid = _int(path, line, tok[13], "element id", minimum=1)
        if eid in seen:
            raise ArtisynthFormatError(path, line, f"duplicate element id {eid} (first on line {seen[eid]})")
        corners = [_int(path, line, t, "node id", minimum=1) for t in tok[:8]]
        _check_corners(path, line, eid, corners, known)
        seen[eid] = line
        ids.append(eid)
        conn.append(corners)
        attrs.append([_int(path, line, t, "attribute") for t in tok[8:13]])
    if not ids:
        raise ArtisynthFormatError(path, None, "no elements")
    return np.array(ids, dtype=np.int64), np.array(conn, dtype=np.int64), np.array(attrs, dtype=np.int64)


def _check_corners(path: Path, line: int, eid: int, corners: list[int], known: set[int] | None) -> None:
    """An element's corners are distinct and (if ``known``) existing node ids."""
    if known is not None:
        missing = [c for c in corners if c not in known]
        if missing:
            raise ArtisynthFormatError(path, line, f"element {eid} names node id {missing[0]}, which is not defined")
    if len(set(corners)) != 8:
        raise ArtisynthFormatError(path, line, f"element {eid} repeats a node: {corners}")


# -- ANSYS macros -----------------------------------------------------------------
@dataclass
class _Assign:
    """``name(index) = value`` (index 1-based or None); ANSYS names are case-insensitive."""

    line: int
    name: str
    index: tuple[int, ...] | None
    value: int | float | str

    @property
    def key(self) -> str:
        return self.name.lower()

    @property
    def label(self) -> str:
        """``NAME(i,j)`` as written, for messages."""
        return self.name if self.index is None else f"{self.name}({','.join(map(str, self.index))})"


@dataclass
class _Command:
    """``NAME,arg,arg,…`` (name upper-cased, arguments stripped)."""

    line: int
    name: str
    args: list[str]

    @property
    def text(self) -> str:
        """The command as written (fields stripped), for messages."""
        return _show(",".join([self.name, *self.args]))


def _macro_statements(path: Path) -> Iterator[_Assign | _Command]:
    """The statements of an ANSYS macro, one per non-blank line."""
    for line, text in _content_lines(path):
        m = _ASSIGN.fullmatch(text)
        if m:
            yield _parse_assign(path, line, m)
            continue
        fields = [f.strip() for f in text.split(",")]
        if "=" in text or not _COMMAND.fullmatch(fields[0]):
            raise ArtisynthFormatError(path, line, f"not an ANSYS command or assignment: {_show(text)}")
        yield _Command(line, fields[0].upper(), fields[1:])


def _parse_assign(path: Path, line: int, m: re.Match) -> _Assign:
    """Decode ``name(i, j) = value``; values are integers, reals or '…' strings."""
    name, index_text, value_text = m.group(1), m.group(2), m.group(3)
    index = None
    if index_text is not None:
        index = tuple(_int(path, line, t, f"index of {name}", minimum=1) for t in index_text.split(","))
    if len(value_text) >= 2 and value_text[0] == value_text[-1] == "'" and "'" not in value_text[1:-1]:
        value: int | float | str = value_text[1:-1]
    elif _INT.fullmatch(value_text):
        value = _int(path, line, value_text, f"value of {name}")
    elif _FLOAT.fullmatch(value_text):
        value = _float(path, line, value_text, f"value of {name}")
    else:
        raise ArtisynthFormatError(path, line, f"unsupported value for {name}: {_show(value_text)}")
    return _Assign(line, name, index, value)


@dataclass
class _Array:
    """An array declared by ``*DIM``: type, sizes (None = unknown), entries with their lines."""

    line: int
    kind: str
    dims: tuple[int | None, ...]
    entries: dict[tuple[int, ...], tuple[int | float | str, int]] = field(default_factory=dict)


@dataclass
class _Parameters:
    """Scalars and arrays of an ANSYS macro, checked as they are assigned."""

    path: Path
    scalars: dict[str, int | float | str] = field(default_factory=dict)
    arrays: dict[str, _Array] = field(default_factory=dict)

    def dim(self, st: _Command) -> None:
        """``*DIM,Par,Type,IMAX,JMAX,KMAX``; a size naming an unknown parameter stays unchecked."""
        if not st.args or not _IDENT.fullmatch(st.args[0]):
            raise ArtisynthFormatError(self.path, st.line, "*DIM needs an array name")
        name = st.args[0].lower()
        kind = (st.args[1] if len(st.args) > 1 else "").upper() or "ARRAY"
        if kind not in ("ARRAY", "CHAR", "STRING"):
            raise ArtisynthFormatError(self.path, st.line, f"unsupported *DIM type {kind}")
        if name in self.arrays:
            raise ArtisynthFormatError(
                self.path, st.line, f"array {name} declared twice (first on line {self.arrays[name].line})")
        sizes = st.args[2:5]
        while sizes and not sizes[-1]:
            sizes.pop()
        self.arrays[name] = _Array(st.line, kind, tuple(self._size(st.line, s) for s in sizes) or (1,))

    def _size(self, line: int, text: str) -> int | None:
        """One *DIM size: an integer, a known integer parameter, or None if unknown."""
        if not text:
            return 1
        if _INT.fullmatch(text):
            return _int(self.path, line, text, "array size", minimum=1)
        if not _IDENT.fullmatch(text):
            raise ArtisynthFormatError(
                self.path, line, f"array size must be an integer or a parameter, got {_show(text)}")
        value = self.scalars.get(text.lower())
        if value is None:
            return None
        if not isinstance(value, int) or value < 1:
            raise ArtisynthFormatError(self.path, line, f"array size {text} = {value!r} is not a positive integer")
        return value

    def assign(self, st: _Assign) -> None:
        """Store a scalar or an array entry; array entries are bounds-checked and set once."""
        if st.index is None:
            if st.key in self.arrays:
                raise ArtisynthFormatError(self.path, st.line, f"array {st.name} assigned without an index")
            self.scalars[st.key] = st.value
            return
        arr = self.arrays.get(st.key)
        if arr is None:
            raise ArtisynthFormatError(self.path, st.line, f"array {st.name} used before its *DIM")
        index = self._index(st, arr)
        if (arr.kind == "ARRAY") == isinstance(st.value, str):
            want = "a number" if arr.kind == "ARRAY" else "a '…' string"
            raise ArtisynthFormatError(self.path, st.line, f"{st.name} is {arr.kind}: value must be {want}")
        if index in arr.entries:
            first = arr.entries[index][1]
            raise ArtisynthFormatError(self.path, st.line, f"duplicate entry {st.label} (first on line {first})")
        arr.entries[index] = (st.value, st.line)

    def _index(self, st: _Assign, arr: _Array) -> tuple[int, ...]:
        """The full index of an entry (missing trailing indices are 1, as in ANSYS)."""
        if len(st.index) > len(arr.dims):
            raise ArtisynthFormatError(self.path, st.line, f"{st.label}: {st.name} has {len(arr.dims)} dimension(s)")
        index = st.index + (1,) * (len(arr.dims) - len(st.index))
        for i, n in zip(index, arr.dims):
            if n is not None and i > n:
                raise ArtisynthFormatError(self.path, st.line, f"{st.label} exceeds the size {arr.dims} of {st.name}")
        return index

    def array(self, name: str) -> _Array:
        """A declared array, or a file-level error."""
        arr = self.arrays.get(name)
        if arr is None:
            raise ArtisynthFormatError(self.path, None, f"array {name} is never declared (*DIM)")
        return arr


# -- CreateMuscles.mac ---------------------------------------------------------------
@dataclass
class _Selection:
    """ESEL state and the CM components of a CreateMuscles macro."""

    path: Path
    element_ids: set[int] | None
    current: set[int] = field(default_factory=set)
    components: dict[str, tuple[np.ndarray, int]] = field(default_factory=dict)

    def esel(self, st: _Command) -> None:
        """``ESEL,Type,ELEM,,VMIN[,VMAX[,VINC]]`` with Type S, R, A or U; or ``ESEL,NONE``."""
        kind = st.args[0].upper() if st.args else ""
        if kind == "NONE" and all(not a for a in st.args[1:]):
            self.current = set()
            return
        if kind not in ("S", "R", "A", "U"):
            raise ArtisynthFormatError(self.path, st.line, f"unsupported ESEL type {_show(kind)} (S, R, A, U, NONE)")
        if len(st.args) < 4 or st.args[1].upper() != "ELEM" or st.args[2] or len(st.args) > 6:
            raise ArtisynthFormatError(
                self.path, st.line, f"expected ESEL,{kind},ELEM,,VMIN[,VMAX[,VINC]], got {st.text}")
        ids = self._range(st)
        if kind == "S":
            self.current = ids
        elif kind == "R":
            self.current &= ids
        elif kind == "A":
            self.current |= ids
        else:
            self.current -= ids

    def _range(self, st: _Command) -> set[int]:
        """The element ids VMIN…VMAX step VINC, each checked against the known elements."""
        lo = _int(self.path, st.line, st.args[3], "VMIN", minimum=1)
        hi = _int(self.path, st.line, st.args[4], "VMAX", minimum=1) if len(st.args) > 4 and st.args[4] else lo
        step = _int(self.path, st.line, st.args[5], "VINC", minimum=1) if len(st.args) > 5 and st.args[5] else 1
        if hi < lo:
            raise ArtisynthFormatError(self.path, st.line, f"VMAX {hi} < VMIN {lo}")
        ids = range(lo, hi + 1, step)
        if self.element_ids is None and len(ids) > _MAX_RANGE:
            raise ArtisynthFormatError(self.path, st.line, f"range {lo}…{hi} is implausibly large")
        if self.element_ids is not None:
            missing = next((e for e in ids if e not in self.element_ids), None)
            if missing is not None:
                raise ArtisynthFormatError(self.path, st.line, f"element id {missing} is not defined")
        return set(ids)

    def cm(self, st: _Command) -> None:
        """``CM,Cname,ELEM``: the current selection becomes a component."""
        if len(st.args) != 2 or not _IDENT.fullmatch(st.args[0]) or st.args[1].upper() != "ELEM":
            raise ArtisynthFormatError(
                self.path, st.line, f"expected CM,name,ELEM, got {st.text}")
        name = st.args[0].upper()
        if name in self.components:
            raise ArtisynthFormatError(
                self.path, st.line, f"component {name} defined twice (first on line {self.components[name][1]})")
        self.components[name] = (np.array(sorted(self.current), dtype=np.int64), st.line)

    def cmgrp(self, st: _Command, groups: dict[str, int]) -> None:
        """``CMGRP,Aname,Cnam1,…``: every member must be a known component or assembly."""
        if len(st.args) < 2 or not all(_IDENT.fullmatch(a) for a in st.args):
            raise ArtisynthFormatError(
                self.path, st.line, f"expected CMGRP,name,component,…, got {st.text}")
        for member in st.args[1:]:
            if member.upper() not in self.components and member.upper() not in groups:
                raise ArtisynthFormatError(self.path, st.line, f"CMGRP names unknown component {member}")
        groups[st.args[0].upper()] = st.line


def read_groups(path: str | Path, element_ids: Iterable[int] | None = None) -> dict[str, np.ndarray]:
    """``CreateMuscles.mac`` → {muscle name: sorted element ids}, in ``muscleName`` order.

    Interprets ``name = value``, ``*DIM``, ``muscleName(i) = '…'``, ``ESEL``
    (S/R/A/U/NONE on ELEM), ``CM,name,ELEM`` and ``CMGRP``. Every muscle named
    in ``muscleName`` needs a component of that name. With ``element_ids``
    every selected element must exist.
    """
    path = Path(path)
    params = _Parameters(path)
    sel = _Selection(path, None if element_ids is None else set(int(e) for e in element_ids))
    assemblies: dict[str, int] = {}
    for st in _macro_statements(path):
        if isinstance(st, _Assign):
            params.assign(st)
        elif st.name == "*DIM":
            params.dim(st)
        elif st.name == "ESEL":
            sel.esel(st)
        elif st.name == "CM":
            sel.cm(st)
        elif st.name == "CMGRP":
            sel.cmgrp(st, assemblies)
        elif st.name not in ("/NOPR", "/GOPR"):
            raise ArtisynthFormatError(path, st.line, f"unsupported command {st.name}")
    names = _muscle_names(path, params)
    groups: dict[str, np.ndarray] = {}
    for name, line in names:
        comp = sel.components.get(name.upper())
        if comp is None:
            raise ArtisynthFormatError(path, line, f"muscle {name} has no CM component of that name")
        groups[name] = comp[0]
    return groups


def _muscle_names(path: Path, params: _Parameters) -> list[tuple[str, int]]:
    """(name, line) of muscleName(1…n): all set, distinct, identifiers."""
    arr = params.array("musclename")
    if arr.kind == "ARRAY" or len(arr.dims) != 1:
        raise ArtisynthFormatError(path, arr.line, "muscleName must be a one-dimensional CHAR array")
    n = arr.dims[0] if arr.dims[0] is not None else max((i[0] for i in arr.entries), default=0)
    out: list[tuple[str, int]] = []
    seen: dict[str, int] = {}
    for i in range(1, n + 1):
        if (i,) not in arr.entries:
            raise ArtisynthFormatError(path, arr.line, f"muscleName({i}) is never assigned")
        name, line = arr.entries[(i,)]
        if not _IDENT.fullmatch(name):
            raise ArtisynthFormatError(path, line, f"muscle name {_show(name)} is not a valid name")
        if name.upper() in seen:
            raise ArtisynthFormatError(path, line, f"duplicate muscle name {name} (first on line {seen[name.upper()]})")
        seen[name.upper()] = line
        out.append((name, line))
    if not out:
        raise ArtisynthFormatError(path, arr.line, "no muscles")
    return out


# -- Fibers.mac ------------------------------------------------------------------------
def read_fibres(path: str | Path, node_ids: Iterable[int] | None = None) -> list[list[np.ndarray]]:
    """``Fibers.mac`` → per muscle (file order), per fibre, the chain of ANSYS node ids.

    ``FIBER(k, j, i)`` is node k of fibre j of muscle i; ``NB_FIBERS(i)`` and
    ``NB_NODES_FIBER(j, i)`` give the counts, and every entry must be
    covered by them, and vice versa. With ``node_ids`` every node must exist.
    """
    path = Path(path)
    params = _Parameters(path)
    for st in _macro_statements(path):
        if isinstance(st, _Assign):
            params.assign(st)
        elif st.name == "*DIM":
            params.dim(st)
        elif st.name not in ("/NOPR", "/GOPR"):
            raise ArtisynthFormatError(path, st.line, f"unsupported command {st.name}")
    fiber, nodes, counts = (params.array(n) for n in ("fiber", "nb_nodes_fiber", "nb_fibers"))
    for arr, rank in ((fiber, 3), (nodes, 2), (counts, 1)):
        if len(arr.dims) != rank or arr.kind != "ARRAY":
            raise ArtisynthFormatError(path, arr.line, f"expected a numeric array with {rank} dimension(s)")
    known = None if node_ids is None else set(int(i) for i in node_ids)
    n_muscles = counts.dims[0] if counts.dims[0] is not None else max((i[0] for i in counts.entries), default=0)
    if n_muscles < 1:
        raise ArtisynthFormatError(path, counts.line, "no muscles")
    muscles = [_muscle_fibres(path, i, fiber, nodes, counts, known) for i in range(1, n_muscles + 1)]
    _refuse_extra(path, fiber, nodes, counts, muscles)
    return muscles


def _count(path: Path, arr: _Array, index: tuple[int, ...], what: str, minimum: int, line: int) -> int:
    """An integer count entry ≥ ``minimum``; a missing one is reported on ``line``."""
    if index not in arr.entries:
        raise ArtisynthFormatError(path, line, f"{what} is never assigned")
    value, at = arr.entries[index]
    if not isinstance(value, int) or value < minimum:
        raise ArtisynthFormatError(path, at, f"{what} must be an integer ≥ {minimum}, got {value!r}")
    return value


def _muscle_fibres(path: Path, i: int, fiber: _Array, nodes: _Array, counts: _Array,
                   known: set[int] | None) -> list[np.ndarray]:
    """The fibres of muscle ``i`` (1-based) as node-id chains."""
    n_f = _count(path, counts, (i,), f"NB_FIBERS({i})", 1, counts.line)
    at_count = counts.entries[(i,)][1]
    out = []
    for j in range(1, n_f + 1):
        n_k = _count(path, nodes, (j, i), f"NB_NODES_FIBER({j},{i})", 2, at_count)
        at_nodes = nodes.entries[(j, i)][1]
        chain = []
        for k in range(1, n_k + 1):
            nid = _count(path, fiber, (k, j, i), f"FIBER({k},{j},{i})", 1, at_nodes)
            line = fiber.entries[(k, j, i)][1]
            if known is not None and nid not in known:
                raise ArtisynthFormatError(
                    path, line, f"fibre {j} of muscle {i} passes through node id {nid}, which is not defined")
            if chain and chain[-1] == nid:
                raise ArtisynthFormatError(
                    path, line, f"fibre {j} of muscle {i} repeats node id {nid}: zero-length segment")
            chain.append(nid)
        out.append(np.array(chain, dtype=np.int64))
    return out


def _refuse_extra(path: Path, fiber: _Array, nodes: _Array, counts: _Array, muscles: list[list[np.ndarray]]) -> None:
    """Entries beyond the declared counts are errors on their line."""
    def n_fibres(i: int) -> int:
        return len(muscles[i - 1]) if 1 <= i <= len(muscles) else 0

    for (i,), (_, line) in counts.entries.items():
        if i > len(muscles):
            raise ArtisynthFormatError(path, line, f"NB_FIBERS({i}) beyond the {len(muscles)} muscles")
    for (j, i), (_, line) in nodes.entries.items():
        if j > n_fibres(i):
            raise ArtisynthFormatError(path, line, f"NB_NODES_FIBER({j},{i}) beyond NB_FIBERS({i}) = {n_fibres(i)}")
    for (k, j, i), (_, line) in fiber.entries.items():
        if j > n_fibres(i) or k > len(muscles[i - 1][j - 1]):
            raise ArtisynthFormatError(path, line, f"FIBER({k},{j},{i}) beyond the declared fibre/node counts")


# -- small text files --------------------------------------------------------------------
def read_max_forces(path: str | Path, groups: Iterable[str] | None = None) -> dict[str, float]:
    """``MuscleMaxForce.txt``: lines ``NAME newtons`` → {name: force}.

    With ``groups`` (the muscle group names), each name must be a group or the
    common base of an ``_L``/``_R`` pair.
    """
    path = Path(path)
    allowed = None if groups is None else set(groups) | {_base(g) for g in groups}
    out: dict[str, float] = {}
    lines: dict[str, int] = {}
    for line, text in _content_lines(path):
        tok = text.split()
        if len(tok) != 2 or not _IDENT.fullmatch(tok[0]):
            raise ArtisynthFormatError(path, line, f"expected 'NAME force', got {_show(text)}")
        name, force = tok[0], _float(path, line, tok[1], "force")
        if force < 0:
            raise ArtisynthFormatError(path, line, f"force must be ≥ 0, got {force}")
        if name in out:
            raise ArtisynthFormatError(path, line, f"duplicate entry {name} (first on line {lines[name]})")
        if allowed is not None and name not in allowed:
            raise ArtisynthFormatError(
                path, line, f"unknown muscle group {name}; groups are {', '.join(sorted(allowed))}")
        out[name], lines[name] = force, line
    return out


def read_index_list(path: str | Path, n_nodes: int | None = None) -> np.ndarray:
    """Whitespace-separated zero-based node indices (any line layout) → int array, file order.

    Duplicates are errors; with ``n_nodes`` every index must be below it.
    """
    path = Path(path)
    out: list[int] = []
    seen: dict[int, int] = {}
    for line, text in _content_lines(path):
        for tok in text.split():
            i = _int(path, line, tok, "node index", minimum=0)
            if n_nodes is not None and i >= n_nodes:
                raise ArtisynthFormatError(path, line, f"node index {i} is out of range 0…{n_nodes - 1}")
            if i in seen:
                raise ArtisynthFormatError(path, line, f"duplicate node index {i} (first on line {seen[i]})")
            seen[i] = line
            out.append(i)
    return np.array(out, dtype=np.int64)


# -- exciters/*.art ------------------------------------------------------------------------
_ART_TOKEN = re.compile(r'\s*(\[|\]|=|"[^"]*"|[^\s\[\]="]+)')


def _art_tokens(path: Path) -> list[tuple[str, int]]:
    """(token, line) of an ArtiSynth component file: brackets, '=', "strings", words."""
    out = []
    for line, text in _content_lines(path, comments=False):
        pos = 0
        while pos < len(text):
            m = _ART_TOKEN.match(text, pos)
            if m is None:
                raise ArtisynthFormatError(path, line, f"unreadable text {_show(text[pos:].strip())}")
            out.append((m.group(1), line))
            pos = m.end()
            while pos < len(text) and text[pos].isspace():
                pos += 1
    return out


def read_exciter(path: str | Path, segments_per_bundle: Sequence[int] | None = None) -> tuple[str, np.ndarray]:
    """An ArtiSynth ``MuscleExciter`` file → (name, targets (t, 2) of (bundle, fibre)).

    A target ``b/B/f/N`` is ArtiSynth's fibre N of muscle bundle B, both
    zero-based; an ArtiSynth bundle "fibre" is one two-node segment, numbered
    along the fascicles in ``Fibers.mac`` order. With ``segments_per_bundle``
    the targets are range-checked.
    """
    path = Path(path)
    tokens = _art_tokens(path)
    if len(tokens) < 3 or not re.fullmatch(r"[A-Za-z_$][\w.$]*", tokens[0][0], re.ASCII) or tokens[1][0] != "[":
        line = tokens[0][1] if tokens else None
        raise ArtisynthFormatError(path, line, "expected a class name followed by '['")
    props, end = _art_properties(path, tokens, 2)
    if end != len(tokens) - 1:
        line = tokens[min(end, len(tokens) - 1)][1]
        raise ArtisynthFormatError(path, line, "expected ']' closing the component, and nothing after it")
    if "name" not in props or not isinstance(props["name"][0], str) or not props["name"][0].startswith('"'):
        raise ArtisynthFormatError(path, None, 'no name="…" property')
    if "targets" not in props or not isinstance(props["targets"][0], list):
        raise ArtisynthFormatError(path, None, "no targets=[…] property")
    targets = _art_targets(path, props["targets"][0], segments_per_bundle)
    return props["name"][0][1:-1], targets


def _art_properties(path: Path, tokens: list[tuple[str, int]], pos: int) -> tuple[dict[str, tuple[object, int]], int]:
    """``key=value`` pairs from ``pos`` up to a closing ']'; values are words, strings or [lists]."""
    props: dict[str, tuple[object, int]] = {}
    while pos < len(tokens) and tokens[pos][0] != "]":
        key, line = tokens[pos]
        if not _IDENT.fullmatch(key) or pos + 2 >= len(tokens) or tokens[pos + 1][0] != "=":
            raise ArtisynthFormatError(path, line, f"expected 'property=value', got {_show(key)}")
        if key in props:
            raise ArtisynthFormatError(path, line, f"duplicate property {key}")
        pos += 2
        if tokens[pos][0] == "[":
            end = next((q for q in range(pos + 1, len(tokens)) if tokens[q][0] in "[]="), len(tokens))
            if end == len(tokens) or tokens[end][0] != "]":
                raise ArtisynthFormatError(path, tokens[min(end, len(tokens) - 1)][1], f"unterminated list in {key}")
            props[key] = (tokens[pos + 1 : end], line)
            pos = end + 1
        elif tokens[pos][0] in "[]=":
            raise ArtisynthFormatError(path, tokens[pos][1], f"missing value of {key}")
        else:
            props[key] = (tokens[pos][0], line)
            pos += 1
    return props, pos


def _art_targets(path: Path, items: list[tuple[str, int]], sizes: Sequence[int] | None) -> np.ndarray:
    """Decode ``b/B/f/N`` targets: distinct, and in range if ``sizes`` is given."""
    out: list[tuple[int, int]] = []
    seen: dict[tuple[int, int], int] = {}
    for text, line in items:
        m = _TARGET.fullmatch(text)
        if m is None:
            raise ArtisynthFormatError(path, line, f"expected a target 'b/<bundle>/f/<fibre>', got {_show(text)}")
        b = _int(path, line, m.group(1), "bundle index", minimum=0)
        f = _int(path, line, m.group(2), "fibre index", minimum=0)
        if sizes is not None and (b >= len(sizes) or f >= sizes[b]):
            have = f"bundle {b} has {sizes[b]} fibres" if b < len(sizes) else f"there are {len(sizes)} bundles"
            raise ArtisynthFormatError(path, line, f"target {text} does not exist: {have}")
        if (b, f) in seen:
            raise ArtisynthFormatError(path, line, f"duplicate target {text} (first on line {seen[(b, f)]})")
        seen[(b, f)] = line
        out.append((b, f))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


# -- the model ---------------------------------------------------------------------------
def data_dir(path: str | Path | None = None) -> Path:
    """The data directory: ``path``, else ``$HYDROSTAT_ARTISYNTH_DIR``; it must exist."""
    if path is None:
        env = os.environ.get(ENV_VAR, "").strip()
        if not env:
            raise ArtisynthError(
                f"no ArtiSynth tongue data directory: pass a path or set {ENV_VAR} "
                "to the tongue3d geometry folder (see SPEC §5)"
            )
        path = env
    root = Path(path).expanduser()
    if not root.is_dir():
        raise ArtisynthError(f"ArtiSynth tongue data directory {root} does not exist")
    return root


def _base(name: str) -> str:
    """``GGP_L`` → ``GGP``; an unpaired name stays as it is."""
    m = _SIDE.fullmatch(name)
    return m.group(1) if m else name


@dataclass
class _Mesh:
    """The imported mesh with the maps from ANSYS ids to indices."""

    mesh: HexMesh
    node_index: dict[int, int]
    element_index: dict[int, int]


def _read_mesh(root: Path) -> _Mesh:
    """tongue.node + styloid nodes + tongue.elem → checked HexMesh and id maps."""
    ids, xyz = read_nodes(root / "tongue.node")
    clash = sorted(set(STYLOID_NODES) & set(ids.tolist()))
    if clash:
        raise ArtisynthError(f"tongue.node defines node id {clash[0]}, reserved for a styloid insertion")
    ids = np.concatenate([ids, list(STYLOID_NODES)])
    xyz = np.vstack([xyz, list(STYLOID_NODES.values())])
    node_index = {int(n): i for i, n in enumerate(ids)}
    eids, conn, _ = read_elements(root / "tongue.elem", node_ids=node_index)
    elements = np.vectorize(node_index.__getitem__, otypes=[np.int64])(conn)
    mesh = HexMesh(xyz, elements, node_labels=ids, element_labels=eids).check()
    return _Mesh(mesh, node_index, {int(e): i for i, e in enumerate(eids)})


def _group_forces(root: Path, names: list[str]) -> dict[str, float]:
    """F_max per group: the file's value, split equally among the groups sharing its base name."""
    table = read_max_forces(root / "MuscleMaxForce.txt", groups=names)
    out = {}
    for name in names:
        key = name if name in table else _base(name)
        if key not in table:
            raise ArtisynthError(f"MuscleMaxForce.txt gives no force for muscle group {name}")
        share = 1 if key == name else sum(_base(n) == key for n in names)
        out[name] = table[key] / share
    return out


def _read_groups(root: Path, m: _Mesh) -> list[MuscleGroup]:
    """Groups of CreateMuscles.mac with the fibres of Fibers.mac and the forces of MuscleMaxForce.txt."""
    elements = read_groups(root / "CreateMuscles.mac", element_ids=m.element_index)
    fibres = read_fibres(root / "Fibers.mac", node_ids=m.node_index)
    if len(fibres) != len(elements):
        raise ArtisynthError(
            f"Fibers.mac defines {len(fibres)} muscles but CreateMuscles.mac names {len(elements)}; "
            "they must match one to one, in order"
        )
    forces = _group_forces(root, list(elements))
    groups = []
    for (name, eids), chains in zip(elements.items(), fibres):
        fascicles = [np.array([m.node_index[int(n)] for n in c], dtype=np.int64) for c in chains]
        els = np.array([m.element_index[int(e)] for e in eids], dtype=np.int64)
        groups.append(MuscleGroup(name, fascicles, forces[name], elements=els))
    return groups


def _bilateral(groups: list[MuscleGroup]) -> list[Exciter]:
    """One exciter per base name (GGP drives GGP_L and GGP_R), in group order."""
    bases: dict[str, list[str]] = {}
    for g in groups:
        bases.setdefault(_base(g.name), []).append(g.name)
    return [Exciter.of_groups(base, *members) for base, members in bases.items()]


def _unilateral(root: Path, groups: list[MuscleGroup]) -> list[Exciter]:
    """One exciter per paired group; an unpaired group G is split by exciters/G_L.art and G_R.art."""
    paired = {_base(g.name) for g in groups if _base(g.name) != g.name}
    sizes = [g.n_segments for g in groups]
    out: list[Exciter] = []
    for b, g in enumerate(groups):
        if g.name in paired or _base(g.name) != g.name:
            out.append(Exciter.of_groups(g.name, g.name))
            continue
        for side in ("L", "R"):
            out.append(_side_exciter(root / "exciters" / f"{g.name}_{side}.art", b, groups, sizes))
    return out


def _side_exciter(path: Path, b: int, groups: list[MuscleGroup], sizes: list[int]) -> Exciter:
    """An exciter of whole fascicles of group ``b`` from an ArtiSynth .art file of its segments."""
    if not path.is_file():
        raise ArtisynthError(f"unilateral exciters need {path}, which does not exist")
    name, targets = read_exciter(path, segments_per_bundle=sizes)
    if not len(targets):
        raise ArtisynthError(f"{path.name}: exciter {name!r} has no targets")
    if name != path.stem:
        raise ArtisynthError(f"{path.name} names its exciter {name!r}; expected {path.stem!r}")
    g = groups[b]
    if (targets[:, 0] != b).any():
        other = int(targets[targets[:, 0] != b][0, 0])
        raise ArtisynthError(
            f"{path.name}: targets bundle {other} ({groups[other].name}), expected only {b} ({g.name})")
    fasc = np.repeat(np.arange(len(g.fascicles)), [len(f) - 1 for f in g.fascicles])
    hit = np.zeros(len(fasc), dtype=bool)
    hit[targets[:, 1]] = True
    chosen = np.unique(fasc[hit])
    partial = [int(j) for j in chosen if not hit[fasc == j].all()]
    if partial:
        raise ArtisynthError(
            f"{path.name}: covers only part of fascicle {partial[0]} of {g.name}; "
            "exciters can only drive whole fascicles"
        )
    return Exciter(name, ((g.name, tuple(int(j) for j in chosen)),))


def load_artisynth(path: str | Path | None = None,
                   exciters: Literal["bilateral", "unilateral"] = "bilateral",
                   tip_nodes: Sequence[int] | None = None, refine: int = 0) -> Model:
    """The ArtiSynth tongue as a :class:`~hydrostat.fe.model.Model` (SPEC §5).

    ``path`` is the data directory (default ``$HYDROSTAT_ARTISYNTH_DIR``).
    ``exciters``: ``"bilateral"`` (11: GGP … SL, each pair driven together)
    or ``"unilateral"`` (22: GGP_L, GGP_R, …, SL_L, SL_R). Jaw, hyoid and
    styloid nodes are fixed; node sets ``tip`` (``tip_nodes``, default the
    14 targets of SPEC §4), ``jaw``, ``hyoid`` and ``styloid``.
    ``refine`` > 0 splits every hex into 8 that many times
    (:func:`hydrostat.fe.refine.refine_model`: fibres, muscle element groups,
    attachments and the tip nodes carried along; 740 → 5920 hexes once), and
    appends ``_refined{refine}`` to the model's name.
    """
    from hydrostat import validate as v

    refine = v.integer("refine", refine, "uniform refinements of the mesh (each splits every hex into 8)",
                       minimum=0, maximum=3)
    if exciters not in ("bilateral", "unilateral"):
        raise ModelError(f"exciters must be 'bilateral' or 'unilateral', got {exciters!r}")
    root = data_dir(path)
    m = _read_mesh(root)
    groups = _read_groups(root, m)
    ex = _bilateral(groups) if exciters == "bilateral" else _unilateral(root, groups)
    n = m.mesh.n_nodes
    jaw = read_index_list(root / "jawAttachments.txt", n_nodes=n)
    hyoid = read_index_list(root / "hyoidAttachments.txt", n_nodes=n)
    styloid = np.array([m.node_index[i] for i in STYLOID_NODES], dtype=np.int64)
    tip = np.array(TIP_NODES if tip_nodes is None else tip_nodes, dtype=np.int64)
    if len(tip) and (tip.min() < 0 or tip.max() >= n):
        raise ArtisynthError(f"tip nodes {tip.tolist()} are not all in the mesh's {n} nodes")
    fixed = np.unique(np.concatenate([jaw, hyoid, styloid]))
    sets = {"tip": tip, "jaw": jaw, "hyoid": hyoid, "styloid": styloid}
    root = root.resolve()
    files = sorted(["tongue.node", "tongue.elem", "CreateMuscles.mac", "Fibers.mac", "MuscleMaxForce.txt",
                    "jawAttachments.txt", "hyoidAttachments.txt"]
                   + ([f"exciters/{p.name}" for p in sorted((root / "exciters").glob("*.art"))]
                      if exciters == "unilateral" else []))
    from hydrostat.output.provenance import file_hash

    source = {"spec": f"artisynth:{root}", "data_dir": str(root), "files": {f: file_hash(root / f) for f in files},
              "exciters": exciters}
    model = Model(m.mesh, fixed_nodes=fixed, muscles=MuscleSystem(groups, ex),
                  name=f"artisynth_tongue_{exciters}", node_sets=sets, source=source)
    if refine:
        from hydrostat.fe.refine import refine_model

        model = refine_model(model, refine)
        model.name += f"_refined{refine}"
        model.source["spec"] += f"?refine={refine}"  # problems.split_spec: a replay rebuilds the refined tongue
    return model
