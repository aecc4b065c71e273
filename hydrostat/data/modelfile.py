r'''Model description files (TOML): a mesh file plus what makes it a muscular hydrostat.

A complete example (every key but ``mesh`` is optional; units SI)::

    format = "hydrostat-model 1"     # what write_model writes; another version is refused
    name = "arm"
    mesh = "arm.msh"                 # any hexahedral mesh meshio reads, relative to this file
    drop_orphan_nodes = false        # true: drop mesh nodes in no element (see below)
    density = 1040.0                 # kg/m³
    mass = "lumped"                  # or "consistent"
    gravity = [0.0, 0.0, 0.0]        # m/s²

    [material]
    law = "mooney-rivlin"            # or "neo-hookean" (c10 only)
    c10 = 1037.0                     # Pa; c01, c11, c20, c02 likewise (default: the tongue's)
    c20 = 486.0

    [incompressibility]
    hard = true                      # one volume constraint per hex
    bulk_modulus = 10370.0           # Pa of ½κ(J−1)²; omit for 10·c10
    formulation = "mixed"            # or "displacement"

    [damping]                        # Rayleigh, D = αM + βK
    alpha = 40.0                     # 1/s
    beta = 0.03                      # s

    [passive_fibres]                 # f_P = P1 (exp(P2 (r−1)) − 1), P1 ≥ 0, P2 > 0; off with P1 = 0
    P1 = 0.0
    P2 = 6.6

    [node_sets]                      # named non-empty sets: an index list, a mesh set, or a selector
    tip = [120, 121, 122]
    base = { set = "BASE" }          # a node set of the mesh file (Abaqus *NSET, Gmsh physical surface)
    front = { where = "x > 0.059" }

    [fixed]                          # the union of all of these
    nodes = [0, 1]
    sets = ["base"]                  # names of [node_sets] or of the mesh's node sets
    where = ["x < 1e-9"]             # selectors: "x|y|z <|<=|>|>= number", joined with "and"

    [[muscle]]
    name = "LONG_U"
    max_force = 2.0                  # N, the group's F_max (SPEC §1 distributes it by volume)
    element_set = "long_upper"       # elements: element_set | tag (+ value) | elements = [..]
    fibres = { direction = [1.0, 0.0, 0.0] }

    [[muscle]]
    name = "CIRC"
    max_force = 1.0
    tag = "gmsh:physical"            # elements whose cell data "gmsh:physical" equals value
    value = 3
    fibres = { field = "circumferential", axis = [1.0, 0.0, 0.0], origin = [0.0, 0.0, 0.0] }

    [[muscle]]
    name = "DTI"
    max_force = 1.0
    elements = [4, 5, 6]
    fibres = { cell_data = "fibre" } # per-element directions (e, 3) from the mesh file

    [[muscle]]
    name = "OWN"
    max_force = 1.0
    fascicles = [[0, 1, 2], [3, 4, 5]]   # explicit node chains (elements optional)

    [[exciter]]                      # activations; without any, one per muscle
    name = "LONG"
    groups = ["LONG_U"]
    [[exciter]]
    name = "HALF"
    targets = [{ group = "OWN", fascicles = [0] }]

Several exciter sets (e.g. a tongue's bilateral and unilateral sets) go in
``[[exciter_set]]`` tables with ``name``, optional ``model_name`` (the
model's name with that set) and their own ``[[exciter_set.exciter]]``;
``default_exciters`` names the one used when none is asked for. Set and
exciter names are unique, and a declared set or ``[[exciter]]`` list is not
empty (every set is read, whichever is asked for).

Node indices in the file (``[node_sets]`` lists, ``[fixed].nodes``,
``fascicles``) are the mesh file's point indices; an index list other than
a fascicle's chain (which may close a ring) names each node or element once,
as do an exciter's groups and fascicles. A node that belongs to no
element (Gmsh writes its geometry points, e.g. arc centres, as such nodes)
would have no mass: unless it is fixed (an attachment point outside the
body, as the tongue's styloid), the file is refused, naming the option
``drop_orphan_nodes = true``. With it such nodes are removed and the others
renumbered in file order (:meth:`~hydrostat.data.meshfile.MeshFile.drop_orphans`):
index lists are mapped to the new numbering, the mesh file's node sets keep
their kept members, selectors see only the kept nodes; an index list (fixed
nodes, a node set, a fascicle) naming a dropped node is refused, naming key
and node. The count dropped is warned (:class:`OrphanNodesWarning`) and
shown by ``hydrostat show`` (``model.source["dropped_nodes"]``).

Fibres given as cell data or a field are turned into fascicles along mesh
lines as :mod:`hydrostat.data.fibres` documents. Errors name the file, the
key (``muscle[2].tag``) and, where the key is found in the text, its line.
'''
from __future__ import annotations

import json
import math
import re
import tomllib
import warnings
from pathlib import Path

import numpy as np

from ..errors import HydrostatError
from ..fe.forcelength import PassiveExponential
from ..fe.kernels import Incompressibility
from ..fe.materials import MooneyRivlin, NeoHookean
from ..fe.model import Model, RayleighDamping
from ..fe.muscles import Exciter, MuscleGroup, MuscleSystem
from .errors import DataFileError
from .fibres import fascicles_from_directions, field_directions
from .meshfile import MeshFile, read_mesh, write_mesh

MATERIALS = {"mooney-rivlin": MooneyRivlin, "neo-hookean": NeoHookean}
LAW_COEFFICIENTS = {"mooney-rivlin": ("c10", "c01", "c11", "c20", "c02"), "neo-hookean": ("c10",)}
_TOP = {"name", "mesh", "drop_orphan_nodes", "density", "mass", "gravity", "material", "incompressibility", "damping", "passive_fibres",
        "node_sets", "fixed", "muscle", "exciter", "exciter_set", "default_exciters", "format"}
_MUSCLE = {"name", "max_force", "elements", "element_set", "tag", "value", "fascicles", "fibres"}
_SELECTOR = re.compile(r"\s*([xyz])\s*(<=|>=|<|>)\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*")
FORMAT = "hydrostat-model 1"


class OrphanNodesWarning(UserWarning):
    """Nodes in no element were dropped from a model file's mesh (``drop_orphan_nodes = true``)."""


# -- reading --------------------------------------------------------------------------------
class _Doc:
    """The parsed TOML and its text, to name keys and lines in errors."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise DataFileError(path, None, f"cannot read: {exc.strerror or exc}") from exc
        except UnicodeDecodeError as exc:
            raise DataFileError(path, None, f"not UTF-8 text: {exc}") from exc
        try:
            self.data = tomllib.loads(self.text)
        except tomllib.TOMLDecodeError as exc:
            raise DataFileError(path, None, f"not valid TOML: {exc}") from exc
        self.lines = self.text.split("\n")

    def line(self, key: str) -> int | None:
        """Best-effort 1-based line of ``key`` (``muscle[2].tag``, ``fixed.where[0]``): the n-th
        ``[[muscle]]`` header or ``[fixed]`` table, then the first ``tag =`` line after it."""
        start, end = 0, len(self.lines)
        for part in key.split("."):
            m = re.fullmatch(r"(\w+)(?:\[(\d+)\])?(?:\[\d+\])*", part)  # fascicles[0][1]: the fascicles line
            if not m:
                return None
            name, n = m.group(1), m.group(2)
            header = re.compile(rf"\s*\[\[?\s*(?:[\w.]+\.)?{re.escape(name)}\s*\]\]?\s*(#.*)?$")
            hits = [j for j in range(start, end) if header.match(self.lines[j])]
            k = int(n) if n is not None else 0
            if hits and k < len(hits):
                start = hits[k] + 1
                nxt = [j for j in range(start, len(self.lines)) if re.match(r"\s*\[", self.lines[j])
                       and not header.match(self.lines[j]) and "." not in self.lines[j].split("]")[0]]
                end = min([j for j in range(start, len(self.lines)) if header.match(self.lines[j])] + nxt +
                          [len(self.lines)])
                found = start
                continue
            assign = re.compile(rf"\s*{re.escape(name)}\s*=")
            rows = [j for j in range(start, end) if assign.match(self.lines[j])]
            if not rows:
                return None
            return rows[0] + 1
        return found if key else None

    def error(self, key: str | None, reason: str) -> DataFileError:
        line = self.line(key) if key else None
        where = key if line is None else f"{key} (line {line})"
        return DataFileError(self.path, where, reason)


def _table(doc: _Doc, data, key: str) -> dict:
    if not isinstance(data, dict):
        raise doc.error(key, f"must be a table, got {type(data).__name__}")
    return data


def _known(doc: _Doc, table: dict, allowed: set, key: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise doc.error(f"{key}.{extra[0]}" if key else extra[0],
                        f"unknown key {extra[0]!r}; allowed here: {', '.join(sorted(allowed))}")


def _num(doc: _Doc, value, key: str, minimum: float | None = None, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise doc.error(key, f"must be a finite number, got {value!r}")
    if minimum is not None and (value < minimum or (strict and value == minimum)):
        raise doc.error(key, f"must be {'>' if strict else '≥'} {minimum:g}, got {value!r}")
    return float(value)


def _str(doc: _Doc, value, key: str) -> str:
    if not isinstance(value, str) or not value:
        raise doc.error(key, f"must be a non-empty string, got {value!r}")
    return value


def _vec3(doc: _Doc, value, key: str) -> np.ndarray:
    if not (isinstance(value, list) and len(value) == 3):
        raise doc.error(key, f"must be a list of 3 numbers, got {value!r}")
    return np.array([_num(doc, v, f"{key}[{i}]") for i, v in enumerate(value)])


def _indices(doc: _Doc, value, key: str, n: int, what: str, unique: bool = True) -> np.ndarray:
    """``unique``: a repeat is refused, as it would weigh an element's volume or a target node twice
    (a fascicle's node chain passes ``False``: a ring closes on its first node)."""
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise doc.error(key, f"must be a list of integer {what} indices, got {str(value)[:80]}")
    arr = np.asarray(value, dtype=np.int64)
    bad = np.flatnonzero((arr < 0) | (arr >= n))
    if len(bad):
        raise doc.error(f"{key}[{int(bad[0])}]", f"{what} index {int(arr[bad[0]])} is not in the mesh ({what}s 0…{n - 1})")
    if unique:
        _no_repeats(doc, arr.tolist(), key, what)
    return arr


def _no_repeats(doc: _Doc, values: list, key: str, what: str) -> None:
    first: dict = {}
    for j, v in enumerate(values):
        if v in first:
            raise doc.error(f"{key}[{j}]", f"{what} {v!r} is listed twice (also {key}[{first[v]}]); list each once")
        first[v] = j


def _node_indices(doc: _Doc, mf: MeshFile, value, key: str, unique: bool = True) -> np.ndarray:
    """Node indices of the file's numbering → the model's (after dropped orphans, if any)."""
    arr = _indices(doc, value, key, mf.n_file_nodes, "node", unique)
    if mf.node_map is None:
        return arr
    new = mf.node_map[arr]
    bad = np.flatnonzero(new < 0)
    if len(bad):
        raise doc.error(f"{key}[{int(bad[0])}]", f"node {int(arr[bad[0]])} belongs to no element, and "
                        "drop_orphan_nodes = true drops it; a fixed attachment point outside the body (and the "
                        "fascicles ending there) needs drop_orphan_nodes = false, anything else a node of an element")
    return new


def _orphans(doc: _Doc, mf: MeshFile, drop: bool, fixed: np.ndarray) -> None:
    """Refuse nodes in no element that are not fixed (they would have no mass) unless dropped."""
    loose = np.setdiff1d(np.flatnonzero(~mf.mesh.nodes_in_elements()), fixed)
    if len(loose) and not drop:
        raise doc.error("mesh", f"{len(loose)} node(s) of the mesh belong to no element and are not fixed "
                                f"(first: node {mf.mesh.node_name(int(loose[0]))}), so they would have no mass; "
                                "set drop_orphan_nodes = true to drop them (e.g. Gmsh geometry points) or fix them")


def select(doc: _Doc, nodes: np.ndarray, selector, key: str) -> np.ndarray:
    """Nodes whose coordinates satisfy ``"x < 0.002 and z >= 0"``; nothing selected is an error."""
    text = _str(doc, selector, key)
    mask = np.ones(len(nodes), dtype=bool)
    for part in re.split(r"\band\b", text):
        m = _SELECTOR.fullmatch(part)
        if not m:
            raise doc.error(key, f"cannot read selector {text!r}: write conditions like 'x < 0.002', "
                                 "joined with 'and' (coordinates x, y, z in metres; <, <=, >, >=)")
        c = nodes[:, "xyz".index(m.group(1))]
        v = float(m.group(3))
        mask &= {"<": c < v, "<=": c <= v, ">": c > v, ">=": c >= v}[m.group(2)]
    if not mask.any():
        raise doc.error(key, f"selector {text!r} selects no node (the mesh spans "
                             f"x {nodes[:, 0].min():.4g}…{nodes[:, 0].max():.4g}, y {nodes[:, 1].min():.4g}…"
                             f"{nodes[:, 1].max():.4g}, z {nodes[:, 2].min():.4g}…{nodes[:, 2].max():.4g} m)")
    return np.flatnonzero(mask)


def _node_set(doc: _Doc, mf: MeshFile, value, key: str, named: dict) -> np.ndarray:
    if isinstance(value, list):
        if not value:
            raise doc.error(key, "an empty node set: list at least one node")
        return _node_indices(doc, mf, value, key)
    if isinstance(value, dict):
        _known(doc, value, {"set", "where"}, key)
        if len(value) != 1:
            raise doc.error(key, "give exactly one of 'set' or 'where'")
        if "set" in value:
            return _named_nodes(doc, mf, value["set"], f"{key}.set", named)
        return select(doc, mf.mesh.nodes, value["where"], f"{key}.where")
    raise doc.error(key, f"a node set is an index list, {{ set = NAME }} or {{ where = SELECTOR }}; got {value!r}")


def _named_nodes(doc: _Doc, mf: MeshFile, name, key: str, named: dict) -> np.ndarray:
    name = _str(doc, name, key)
    if name in named:
        return named[name]
    if name in mf.node_sets:
        return mf.node_sets[name]
    known = sorted(set(named) | set(mf.node_sets))
    raise doc.error(key, f"unknown node set {name!r}; known: {', '.join(known) or 'none'}")


def _elements(doc: _Doc, mf: MeshFile, m: dict, key: str, name: str) -> np.ndarray | None:
    given = [k for k in ("elements", "element_set", "tag") if k in m]
    if len(given) > 1:
        raise doc.error(f"{key}.{given[1]}", f"give the elements one way only, got {' and '.join(given)}")
    if "value" in m and "tag" not in m:
        raise doc.error(f"{key}.value", "'value' needs 'tag' (the cell data it compares)")
    if not given:
        return None
    ne = mf.mesh.n_elements
    if "elements" in m:
        els = _indices(doc, m["elements"], f"{key}.elements", ne, "element")
    elif "element_set" in m:
        s = _str(doc, m["element_set"], f"{key}.element_set")
        if s not in mf.element_sets:
            raise doc.error(f"{key}.element_set", f"the mesh has no element set {s!r}; it has: "
                                                  f"{', '.join(sorted(mf.element_sets)) or 'none'}")
        els = mf.element_sets[s]
    else:
        tag = _str(doc, m["tag"], f"{key}.tag")
        if tag not in mf.cell_data:
            raise doc.error(f"{key}.tag", f"the mesh has no cell data {tag!r}; it has: "
                                          f"{', '.join(sorted(mf.cell_data)) or 'none'}")
        data = np.asarray(mf.cell_data[tag])
        if data.ndim != 1:
            raise doc.error(f"{key}.tag", f"cell data {tag!r} has shape {data.shape}: a tag needs one value per element")
        if "value" in m:
            vals = m["value"] if isinstance(m["value"], list) else [m["value"]]
            for i, v in enumerate(vals):
                _num(doc, v, f"{key}.value")
            els = np.flatnonzero(np.isin(data, vals))
        else:
            els = np.flatnonzero(data != 0)
        if not len(els):
            present = np.unique(data)[:20].tolist()
            raise doc.error(f"{key}.tag", f"group {name}: cell data {tag!r} = {m.get('value', 'nonzero')!r} selects "
                                          f"no element (values present: {present})")
    if not len(els):
        raise doc.error(f"{key}.{given[0]}", f"group {name}: selects no element")
    return np.asarray(els, dtype=np.int64)


def _fascicles(doc: _Doc, mf: MeshFile, m: dict, key: str, name: str, els) -> list[np.ndarray]:
    if ("fascicles" in m) == ("fibres" in m):
        raise doc.error(key, f"group {name}: give either 'fascicles' (node chains) or 'fibres' (a direction)")
    if "fascicles" in m:
        fas = m["fascicles"]
        if not isinstance(fas, list) or not fas:
            raise doc.error(f"{key}.fascicles", "must be a non-empty list of node chains")
        out = []
        for j, f in enumerate(fas):
            chain = _node_indices(doc, mf, f, f"{key}.fascicles[{j}]", unique=False)
            if len(chain) < 2:
                raise doc.error(f"{key}.fascicles[{j}]", f"a fascicle needs at least two nodes, got {f!r}")
            out.append(chain)
        return out
    fib = _table(doc, m["fibres"], f"{key}.fibres")
    fkey = f"{key}.fibres"
    if els is None:
        raise doc.error(fkey, f"group {name}: fibres from directions need the group's elements "
                              "(elements, element_set or tag)")
    ways = [k for k in ("cell_data", "direction", "field") if k in fib]
    if len(ways) != 1:
        raise doc.error(fkey, "give exactly one of cell_data, direction or field")
    what = f"{doc.path.name}, {fkey} (group {name})"
    try:
        if "cell_data" in fib:
            _known(doc, fib, {"cell_data"}, fkey)
            cd = _str(doc, fib["cell_data"], f"{fkey}.cell_data")
            if cd not in mf.cell_data:
                raise doc.error(f"{fkey}.cell_data", f"the mesh has no cell data {cd!r}; it has: "
                                                     f"{', '.join(sorted(mf.cell_data)) or 'none'}")
            d = np.asarray(mf.cell_data[cd], dtype=float)
            if d.ndim != 2 or d.shape[1] != 3:
                raise doc.error(f"{fkey}.cell_data", f"cell data {cd!r} has shape {d.shape}, expected (elements, 3)")
            d = d[els]
        elif "direction" in fib:
            _known(doc, fib, {"direction"}, fkey)
            v = _vec3(doc, fib["direction"], f"{fkey}.direction")
            if not np.linalg.norm(v) > 0:
                raise doc.error(f"{fkey}.direction", "a fibre direction of zero length")
            d = field_directions(mf.mesh, els, "uniform", direction=v)
        else:
            _known(doc, fib, {"field", "axis", "origin"}, fkey)
            kind = _str(doc, fib["field"], f"{fkey}.field")
            if kind not in ("radial", "circumferential"):
                raise doc.error(f"{fkey}.field", f"unknown field {kind!r}; use 'radial' or 'circumferential'")
            axis = _vec3(doc, fib.get("axis", [1.0, 0.0, 0.0]), f"{fkey}.axis")
            origin = _vec3(doc, fib.get("origin", [0.0, 0.0, 0.0]), f"{fkey}.origin")
            d = field_directions(mf.mesh, els, kind, axis, origin)
        return fascicles_from_directions(mf.mesh, els, d, what)
    except DataFileError:
        raise
    except HydrostatError as exc:
        raise doc.error(fkey, str(exc)) from exc


def _exciters(doc: _Doc, items, key: str, groups: list[MuscleGroup]) -> list[Exciter]:
    if not isinstance(items, list):
        raise doc.error(key, "must be an array of tables [[...]]")
    if not items:
        # without exciters a run has no activation to choose; "one per muscle" is what omitting them gives
        raise doc.error(key, "declares no exciter; a run needs at least one (a file without [[exciter]] and "
                             "[[exciter_set]] gets one per muscle group)")
    n_fasc = {g.name: len(g.fascicles) for g in groups}
    out, seen = [], {}
    for i, ex in enumerate(items):
        k = f"{key}[{i}]"
        ex = _table(doc, ex, k)
        _known(doc, ex, {"name", "groups", "targets"}, k)
        name = _str(doc, ex.get("name"), f"{k}.name")
        if name in seen:
            raise doc.error(f"{k}.name", f"exciter {name!r} is named twice (also {seen[name]}.name); activations "
                                         "are stored and chosen by exciter name (activations.csv, --activate)")
        seen[name] = k
        if ("groups" in ex) == ("targets" in ex):
            raise doc.error(k, f"exciter {name}: give either 'groups' or 'targets'")
        if "groups" in ex:
            gs = ex["groups"]
            if not isinstance(gs, list) or not gs:
                raise doc.error(f"{k}.groups", "must be a non-empty list of group names")
            for j, g in enumerate(gs):
                _group_name(doc, g, f"{k}.groups[{j}]", name, n_fasc)
            _no_repeats(doc, gs, f"{k}.groups", "group")
            targets = tuple((g, None) for g in gs)
        else:
            if not isinstance(ex["targets"], list) or not ex["targets"]:
                raise doc.error(f"{k}.targets", "must be a non-empty list of { group = NAME, fascicles = [...] }")
            tl = []
            for j, t in enumerate(ex["targets"]):
                tk = f"{k}.targets[{j}]"
                t = _table(doc, t, tk)
                _known(doc, t, {"group", "fascicles"}, tk)
                g = _group_name(doc, t.get("group"), f"{tk}.group", name, n_fasc)
                fas = t.get("fascicles")
                if fas is not None:
                    if not (isinstance(fas, list) and fas and
                            all(isinstance(v, int) and not isinstance(v, bool) for v in fas)):
                        raise doc.error(f"{tk}.fascicles", f"must be a non-empty list of fascicle indices, got {fas!r}")
                    for m, v in enumerate(fas):
                        if not 0 <= v < n_fasc[g]:
                            raise doc.error(f"{tk}.fascicles[{m}]", f"group {g} has {n_fasc[g]} fascicle(s) "
                                                                    f"(0…{n_fasc[g] - 1}), not fascicle {v}")
                    _no_repeats(doc, fas, f"{tk}.fascicles", "fascicle")
                tl.append((g, None if fas is None else tuple(fas)))
            targets = tuple(tl)
        out.append(Exciter(name, targets))
    return out


def _group_name(doc: _Doc, value, key: str, exciter: str, n_fasc: dict) -> str:
    g = _str(doc, value, key)
    if g not in n_fasc:
        raise doc.error(key, f"exciter {exciter} names unknown group {g!r}; groups are: {', '.join(n_fasc) or 'none'}")
    return g


def read_model(path: str | Path, exciters: str | None = None) -> Model:
    """Build the :class:`~hydrostat.fe.model.Model` a model file describes (module docstring).

    ``exciters`` picks one of the file's ``[[exciter_set]]`` by name; a file
    without sets ignores it (as the beam has its one set).
    """
    path = Path(path)
    doc = _Doc(path)
    d = doc.data
    _known(doc, d, _TOP, "")
    if "format" in d and d["format"] != FORMAT:
        raise doc.error("format", f"unknown format {d['format']!r}: this version of hydrostat reads {FORMAT!r} "
                                  "(or a file without 'format')")
    if "mesh" not in d:
        raise doc.error("mesh", "missing key 'mesh': the mesh file (VTU, Gmsh .msh, Abaqus .inp, …)")
    mesh_path = (path.parent / _str(doc, d["mesh"], "mesh")).resolve()
    try:
        mf = read_mesh(mesh_path)
    except DataFileError as exc:
        raise doc.error("mesh", str(exc)) from exc
    drop = d.get("drop_orphan_nodes", False)
    if not isinstance(drop, bool):
        raise doc.error("drop_orphan_nodes", f"must be true or false, got {drop!r}")
    if drop:
        mf = mf.drop_orphans()
        if len(mf.dropped):
            warnings.warn(f"{path.name}: dropped {len(mf.dropped)} node(s) of {mesh_path.name} that belong to no "
                          f"element (drop_orphan_nodes = true; first: node {int(mf.dropped[0])} of the file)",
                          OrphanNodesWarning, stacklevel=2)
    mesh = mf.mesh
    kw: dict = {"name": _str(doc, d.get("name", path.stem), "name")}
    if "density" in d:
        kw["density"] = _num(doc, d["density"], "density", 0.0, strict=True)
    if "mass" in d:
        if d["mass"] not in ("lumped", "consistent"):
            raise doc.error("mass", f"must be 'lumped' or 'consistent', got {d['mass']!r}")
        kw["mass"] = d["mass"]
    if "gravity" in d:
        kw["gravity"] = tuple(_vec3(doc, d["gravity"], "gravity").tolist())
    mat = _table(doc, d.get("material", {}), "material")
    law = mat.get("law", "mooney-rivlin")
    if law not in MATERIALS:
        raise doc.error("material.law", f"unknown material {law!r}; choose one of: {', '.join(MATERIALS)}")
    coef = LAW_COEFFICIENTS["mooney-rivlin"]
    _known(doc, mat, {"law", *coef}, "material")
    values = {c: _num(doc, mat[c], f"material.{c}") for c in coef if c in mat}
    # a zero is accepted: it is the neo-Hookean's own value, and write_model used to write all five coefficients
    extra = [c for c in coef if c not in LAW_COEFFICIENTS[law] and values.get(c, 0.0) != 0.0]
    if extra:
        raise doc.error(f"material.{extra[0]}", f"law = {law!r} has only {', '.join(LAW_COEFFICIENTS[law])}; "
                                                f"{extra[0]} = {values[extra[0]]:g} is a Mooney–Rivlin term: "
                                                "use law = \"mooney-rivlin\" for it")
    kw["material"] = MATERIALS[law](**values)
    inc = _table(doc, d.get("incompressibility", {}), "incompressibility")
    _known(doc, inc, {"hard", "bulk_modulus", "formulation"}, "incompressibility")
    hard = inc.get("hard", True)
    if not isinstance(hard, bool):
        raise doc.error("incompressibility.hard", f"must be true or false, got {hard!r}")
    form = inc.get("formulation", "mixed")
    if form not in ("mixed", "displacement"):
        raise doc.error("incompressibility.formulation", f"must be 'mixed' or 'displacement', got {form!r}")
    kappa = inc.get("bulk_modulus")
    kappa = None if kappa is None else _num(doc, kappa, "incompressibility.bulk_modulus", 0.0)
    kw["incompressibility"] = Incompressibility(hard, kappa, form)
    dmp = _table(doc, d.get("damping", {}), "damping")
    _known(doc, dmp, {"alpha", "beta"}, "damping")
    kw["damping"] = RayleighDamping(**{k: _num(doc, dmp[k], f"damping.{k}", 0.0) for k in ("alpha", "beta") if k in dmp})
    pas = _table(doc, d.get("passive_fibres", {}), "passive_fibres")
    _known(doc, pas, {"P1", "P2"}, "passive_fibres")
    # one of P1, P2 negative pushes the fibre's ends apart, both negative give a tension that saturates, and
    # P2 = 0 silently switches a nonzero P1 off (P1 = 0 is the documented off switch)
    law_text = "f_P = P1 (exp(P2 (r−1)) − 1) is a tension growing with stretch"
    passive = {k: _num(doc, pas[k], f"passive_fibres.{k}") for k in ("P1", "P2") if k in pas}
    if passive.get("P1", 0.0) < 0:
        raise doc.error("passive_fibres.P1", f"must be ≥ 0 ({law_text}; P1 = 0 switches it off), "
                                             f"got {passive['P1']:g}")
    if passive.get("P2", 1.0) <= 0:
        raise doc.error("passive_fibres.P2", f"must be > 0 ({law_text}), got {passive['P2']:g}")
    kw["passive_fibres"] = PassiveExponential(**passive)
    named: dict[str, np.ndarray] = {}
    for name, value in _table(doc, d.get("node_sets", {}), "node_sets").items():
        named[name] = _node_set(doc, mf, value, f"node_sets.{name}", named)
    fixed_t = _table(doc, d.get("fixed", {}), "fixed")
    _known(doc, fixed_t, {"nodes", "sets", "where"}, "fixed")
    parts = [np.zeros(0, dtype=np.int64)]
    if "nodes" in fixed_t:
        parts.append(_node_indices(doc, mf, fixed_t["nodes"], "fixed.nodes"))
    for key in ("sets", "where"):
        vals = fixed_t.get(key, [])
        vals = vals if isinstance(vals, list) else [vals]
        for i, v in enumerate(vals):
            k = f"fixed.{key}[{i}]"
            parts.append(_named_nodes(doc, mf, v, k, named) if key == "sets" else select(doc, mesh.nodes, v, k))
    kw["fixed_nodes"] = np.unique(np.concatenate(parts))
    _orphans(doc, mf, drop, kw["fixed_nodes"])
    kw["node_sets"] = named
    groups = []
    muscles = d.get("muscle", [])
    if not isinstance(muscles, list):
        raise doc.error("muscle", "must be an array of tables [[muscle]]")
    for i, m in enumerate(muscles):
        key = f"muscle[{i}]"
        m = _table(doc, m, key)
        _known(doc, m, _MUSCLE, key)
        if "name" not in m:
            raise doc.error(key, "missing key 'name'")
        if "max_force" not in m:
            raise doc.error(key, f"group {m['name']}: missing key 'max_force' (N)")
        name = _str(doc, m["name"], f"{key}.name")
        fmax = _num(doc, m["max_force"], f"{key}.max_force", 0.0)
        els = _elements(doc, mf, m, key, name)
        groups.append(MuscleGroup(name, _fascicles(doc, mf, m, key, name, els), fmax, els))
    names = [g.name for g in groups]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise doc.error("muscle", f"two muscle groups are named {dup!r}")
    ex = None
    if "exciter_set" in d:
        if "exciter" in d:
            raise doc.error("exciter", "give [[exciter]] or [[exciter_set]], not both")
        sets = d["exciter_set"]
        if not isinstance(sets, list):
            raise doc.error("exciter_set", "must be an array of tables [[exciter_set]]")
        by_name = {}
        for i, s in enumerate(sets):
            s = _table(doc, s, f"exciter_set[{i}]")
            _known(doc, s, {"name", "model_name", "exciter"}, f"exciter_set[{i}]")
            name = _str(doc, s.get("name"), f"exciter_set[{i}].name")
            if name in by_name:
                raise doc.error(f"exciter_set[{i}].name", f"exciter set {name!r} is named twice (also "
                                                          f"exciter_set[{by_name[name][0]}].name)")
            # every set, not only the one asked for, so that a broken set is named whichever is used
            by_name[name] = (i, s, _exciters(doc, s.get("exciter", []), f"exciter_set[{i}].exciter", groups))
        want = exciters or d.get("default_exciters") or next(iter(by_name), None)
        if want not in by_name:
            raise doc.error("default_exciters" if exciters is None else "exciter_set",
                            f"no exciter set {want!r}; the file has: {', '.join(by_name)}")
        i, s, ex = by_name[want]
        if "model_name" in s:
            kw["name"] = _str(doc, s["model_name"], f"exciter_set[{i}].model_name")
    elif "exciter" in d:
        ex = _exciters(doc, d["exciter"], "exciter", groups)
    try:
        system = MuscleSystem(groups, ex)
        system.segments(mesh)  # zero-length segments and the like, named here rather than at the first step
        model = Model(mesh, muscles=system, **kw)
    except DataFileError:
        raise
    except HydrostatError as exc:
        raise DataFileError(path, None, str(exc)) from exc
    from ..output.provenance import file_hash

    # what a run records of where the model came from: replay and resume refuse changed files
    # resolved, so that a replay or a resumed run started from another directory finds the file
    model.source = {"spec": str(path.resolve()),
                    "files": {path.name: file_hash(path), mesh_path.name: file_hash(mesh_path)}}
    if mf.node_map is not None:
        model.source["dropped_nodes"] = int(len(mf.dropped))
    if "exciter_set" in d:
        model.source["exciters"] = want  # (a task file asking for a set is checked against it)
    return model


# -- writing --------------------------------------------------------------------------------
def _toml(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_toml(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _long_list(name: str, values, per_line: int = 20) -> str:
    vals = [int(v) for v in values]
    if len(vals) <= per_line:
        return f"{name} = {_toml(vals)}\n"
    rows = [", ".join(map(str, vals[i:i + per_line])) for i in range(0, len(vals), per_line)]
    return f"{name} = [\n" + "".join(f"  {r},\n" for r in rows) + "]\n"


def _exciter_lines(header: str, exs) -> str:
    out = ""
    for e in exs:
        out += f"\n[[{header}]]\nname = {_toml(e.name)}\n"
        if all(f is None for _, f in e.targets):
            out += f"groups = {_toml([g for g, _ in e.targets])}\n"
        else:
            items = [{"group": g} if f is None else {"group": g, "fascicles": [int(x) for x in f]}
                     for g, f in e.targets]
            out += "targets = [\n" + "".join(f"  {_toml(t)},\n" for t in items) + "]\n"
    return out


def write_model(model: Model, path: str | Path, mesh_file: str | None = None,
                exciter_sets: dict[str, tuple[str, list[Exciter]]] | None = None,
                default_exciters: str | None = None) -> Path:
    """Write ``model`` as a model file at ``path`` and its mesh next to it (``mesh_file``,
    default ``<stem>.vtu``), everything explicit (index lists, node chains) so that
    :func:`read_model` rebuilds the same model. ``exciter_sets`` (name → (model name,
    exciters)) writes several sets instead of the model's own; ``default_exciters`` names
    the set read by default."""
    path = Path(path)
    material = model.material
    law = {v: k for k, v in MATERIALS.items()}.get(type(material))
    if law is None:
        raise HydrostatError(f"cannot write material {type(material).__name__}: the model file knows "
                             f"{', '.join(MATERIALS)}")
    mesh_name = mesh_file or f"{path.stem}.vtu"
    group_of = np.full(model.mesh.n_elements, -1, dtype=np.int64)
    for gi, g in enumerate(model.muscles.groups):  # for ParaView only: the first group an element belongs to
        if g.elements is not None and len(g.elements):
            sel = np.asarray(g.elements)
            group_of[sel[group_of[sel] < 0]] = gi
    write_mesh(path.parent / mesh_name, model.mesh, cell_data={"muscle_group": group_of})
    inc = model.incompressibility
    out = [f"# hydrostat model file ({FORMAT}); read with hydrostat.data.read_model or "
           f"'hydrostat show {path.name}'\n",
           f"format = {_toml(FORMAT)}\n", f"name = {_toml(model.name)}\n", f"mesh = {_toml(mesh_name)}\n",
           f"density = {_toml(model.density)}\n", f"mass = {_toml(model.mass)}\n",
           f"gravity = {_toml([float(g) for g in model.gravity])}\n"]
    if exciter_sets:
        out.append(f"default_exciters = {_toml(default_exciters or next(iter(exciter_sets)))}\n")
    out.append(f"\n[material]\nlaw = {_toml(law)}\n")
    out += [f"{c} = {_toml(getattr(material, c))}\n" for c in LAW_COEFFICIENTS[law]]
    out.append(f"\n[incompressibility]\nhard = {_toml(inc.hard)}\n")
    if inc.bulk_modulus is not None:
        out.append(f"bulk_modulus = {_toml(float(inc.bulk_modulus))}\n")
    out.append(f"formulation = {_toml(inc.formulation)}\n")
    out.append(f"\n[damping]\nalpha = {_toml(model.damping.alpha)}\nbeta = {_toml(model.damping.beta)}\n")
    out.append(f"\n[passive_fibres]\nP1 = {_toml(model.passive_fibres.P1)}\nP2 = {_toml(model.passive_fibres.P2)}\n")
    out.append("\n[node_sets]\n")
    out += [_long_list(_key(k), v) for k, v in model.node_sets.items()]
    out.append("\n[fixed]\n" + _long_list("nodes", model.fixed_nodes))
    for g in model.muscles.groups:
        out.append(f"\n[[muscle]]\nname = {_toml(g.name)}\nmax_force = {_toml(float(g.max_force))}\n")
        if g.elements is not None:
            out.append(_long_list("elements", g.elements))
        out.append("fascicles = [\n" + "".join(f"  {_toml([int(v) for v in f])},\n" for f in g.fascicles) + "]\n")
    if exciter_sets:
        for name, (model_name, exs) in exciter_sets.items():
            out.append(f"\n[[exciter_set]]\nname = {_toml(name)}\nmodel_name = {_toml(model_name)}\n")
            out.append(_exciter_lines("exciter_set.exciter", exs))
    else:
        out.append(_exciter_lines("exciter", model.muscles.exciters))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(out), encoding="utf-8")
    return path
