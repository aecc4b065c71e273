"""ParaView export: one .vtu per state, a .pvd collection for a time series.

Each .vtu holds the hexahedra *and* the fibre segments of the model, as two
cell blocks of one unstructured grid (VTK_HEXAHEDRON and VTK_LINE cells),
so that one file per frame animates both and the fibres always sit on the
deformed mesh. In ParaView, *Threshold* on the cell array ``kind``
(0 = hex, 1 = fibre segment) separates them; colour the fibres by
``base_group`` (GGP_L and GGP_R share a value) or ``activation``.

VTK's hexahedron corner order is ANSYS's (hydrostat's): the bottom face
0–3 counter-clockwise seen from the top, then the top face 4–7 above
0–3, so connectivity is written unchanged (tests/test_vtk.py recomputes
the volume of every exported hex from the file with VTK's face list).

Arrays written:

=====================  ======  ===============================================
name                   on      meaning
=====================  ======  ===============================================
``displacement``       points  x − X, m
``fixed``              points  1 for fixed (attached) nodes, else 0
``target``             points  1 for the ``tip`` node set, else 0
``kind``               cells   0 hex, 1 fibre segment
``group``              cells   index into ``model.muscles.groups`` (−1 on hexes)
``base_group``         cells   index into the base names, _L/_R stripped (−1 on hexes)
``fascicle``           cells   fascicle index within its group (−1 on hexes)
``max_force``          cells   F_max of the segment, N (0 on hexes)
``activation``         cells   segment activation a_seg = E a (0 on hexes), if given
=====================  ======  ===============================================

Group names travel as field data: one array ``group:NAME`` and one
``base_group:NAME`` per group, each holding its index.

Beside the mesh, :class:`PointSeriesWriter` writes the tracked points (target
nodes or markers) and their targets as a point set per frame
(:func:`points_mesh`); a tracking run's ``points.pvd`` is one.
"""
from __future__ import annotations

import os
import re
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from pathlib import Path

import meshio
import numpy as np

from ..errors import HydrostatError, ModelError
from .io import publish, write_atomic
from ..fe.model import Model
from .summary import base_group_name

#: VTK's hexahedron faces (vtkHexahedron::GetFaceArray), outward normals for
#: corners in VTK order; used to check exported volumes
VTK_HEX_FACES = np.array([[0, 4, 7, 3], [1, 2, 6, 5], [0, 1, 5, 4], [3, 7, 6, 2], [0, 3, 2, 1], [4, 5, 6, 7]])


def _cell_array(name: str, value: np.ndarray, n_hex: int, n_seg: int, where: str) -> list[np.ndarray]:
    """User cell data → one array per block: (E,) on hexes, (S,) on segments, or (E + S,) for both."""
    value = np.asarray(value)
    if len(value) == n_hex + n_seg:
        return [value[:n_hex], value[n_hex:]]
    if len(value) == n_hex:
        fill = np.full((n_seg, *value.shape[1:]), np.nan if value.dtype.kind == "f" else 0, dtype=value.dtype)
        return [value, fill]
    raise ModelError(f"{where} {name!r} has length {len(value)}; expected {n_hex} (hexes) "
                     f"or {n_hex + n_seg} (hexes then fibre segments)")


def model_mesh(model: Model, x: np.ndarray | None = None, activations: np.ndarray | None = None,
               point_data: Mapping[str, np.ndarray] | None = None,
               cell_data: Mapping[str, np.ndarray] | None = None) -> meshio.Mesh:
    """The :mod:`meshio` mesh :func:`write_vtu` writes (see the module docstring for its arrays).

    ``x`` (n, 3) current node positions (default: rest). ``activations``:
    exciter activations (m,) — mapped to segments by the excitation
    matrix — or segment activations (S,); a length equal to m is read as
    exciter activations. ``point_data``: extra (n, …) arrays;
    ``cell_data``: extra (E, …) arrays on the hexes (NaN/0 on segments) or
    (E + S, …) arrays on all cells.
    """
    mesh = model.mesh
    X = mesh.nodes
    x = X if x is None else np.asarray(x, dtype=float)
    if x.shape != X.shape:
        raise ModelError(f"positions must have shape {X.shape}, got {x.shape}")
    seg = model.muscles.segments(mesh)
    E, S = mesh.n_elements, len(seg)
    groups = model.muscles.groups
    bases = list(dict.fromkeys(base_group_name(g.name) for g in groups))
    base_of_group = np.array([bases.index(base_group_name(g.name)) for g in groups], dtype=np.int32)

    fixed = np.zeros(len(X), dtype=np.uint8)
    fixed[model.fixed_nodes] = 1
    target = np.zeros(len(X), dtype=np.uint8)
    if "tip" in model.node_sets:
        target[np.asarray(model.node_sets["tip"], dtype=np.int64)] = 1
    pdata: dict[str, np.ndarray] = {"displacement": x - X, "fixed": fixed, "target": target}
    for name, value in (point_data or {}).items():
        value = np.asarray(value)
        if len(value) != len(X):
            raise ModelError(f"point data {name!r} has length {len(value)}; the mesh has {len(X)} nodes")
        pdata[name] = value

    def both(hex_value, seg_value, dtype):
        return [np.full(E, hex_value, dtype=dtype), np.asarray(seg_value, dtype=dtype)]

    cdata: dict[str, list[np.ndarray]] = {
        "kind": [np.zeros(E, dtype=np.int32), np.ones(S, dtype=np.int32)],
        "group": both(-1, seg.group, np.int32),
        "base_group": both(-1, base_of_group[seg.group] if S else np.zeros(0), np.int32),
        "fascicle": both(-1, seg.fascicle, np.int32),
        "max_force": both(0.0, seg.max_force, np.float64),
    }
    if activations is not None:
        a = np.asarray(activations, dtype=float).ravel()
        m = len(model.exciter_names)
        if len(a) == m:
            a = model.muscles.excitation_matrix(seg) @ a
        elif len(a) != S:
            raise ModelError(f"activations must have {m} (exciters) or {S} (segments) entries, got {len(a)}")
        cdata["activation"] = both(0.0, a, np.float64)
    for name, value in (cell_data or {}).items():
        if name in cdata:
            raise ModelError(f"cell data {name!r} is written already; choose another name")
        cdata[name] = _cell_array(name, value, E, S, "cell data")

    field = {f"group:{g.name}": np.array([i], dtype=np.int32) for i, g in enumerate(groups)}
    field |= {f"base_group:{b}": np.array([i], dtype=np.int32) for i, b in enumerate(bases)}
    cells = [("hexahedron", mesh.elements.astype(np.int64)), ("line", seg.nodes.astype(np.int64).reshape(S, 2))]
    return meshio.Mesh(x, cells, point_data=pdata, cell_data=cdata, field_data=field)


def _field_data_xml(field: Mapping[str, np.ndarray]) -> bytes:
    """A VTK ``<FieldData>`` block of integer arrays, in ASCII (they are a few numbers)."""
    el = ET.Element("FieldData")
    for name, value in field.items():
        value = np.asarray(value, dtype=np.int32).ravel()
        da = ET.SubElement(el, "DataArray", type="Int32", Name=name, NumberOfTuples=str(len(value)),
                           format="ascii")
        da.text = " ".join(str(int(v)) for v in value)
    return ET.tostring(el, encoding="utf-8")


def write_vtu(path: str | Path, model: Model, x: np.ndarray | None = None,
              activations: np.ndarray | None = None,
              point_data: Mapping[str, np.ndarray] | None = None,
              cell_data: Mapping[str, np.ndarray] | None = None) -> Path:
    """Write the model (at positions ``x``) as one .vtu, atomically; arguments as :func:`model_mesh`."""
    path = Path(path)
    _write_atomic_mesh(path, model_mesh(model, x, activations, point_data, cell_data))
    return path


def _write_atomic_mesh(path: Path, mesh: meshio.Mesh) -> None:
    """meshio writes by file name: write a temporary file beside ``path``, then rename it.

    meshio's VTU writer drops field data, so the ``<FieldData>`` block is
    added to its output here (meshio and ParaView read it back).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".vtu")
    os.close(fd)
    try:
        meshio.write(tmp, mesh, file_format="vtu")
        if mesh.field_data:
            # meshio 5.3 reads VTU field data but does not write it: add the block
            data = Path(tmp).read_bytes()
            tag = b"<UnstructuredGrid>"
            if data.count(tag) != 1:
                raise HydrostatError(f"unexpected VTU layout from meshio {meshio.__version__}")
            Path(tmp).write_bytes(data.replace(tag, tag + b"\n" + _field_data_xml(mesh.field_data), 1))
        publish(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# -- .pvd collections --------------------------------------------------------------------
def write_pvd(path: str | Path, entries: Iterable[tuple[float, str | Path]]) -> Path:
    """Write a ParaView collection of (time, file) entries, files relative to the .pvd, atomically."""
    path = Path(path)
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for t, f in entries:
        f = Path(f)
        if f.is_absolute():
            try:
                f = f.relative_to(path.parent.resolve())
            except ValueError:
                f = Path(os.path.relpath(f, path.parent.resolve()))
        ET.SubElement(coll, "DataSet", timestep=repr(float(t)), group="", part="0", file=f.as_posix())
    ET.indent(root)
    write_atomic(path, ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n")
    return path


def read_pvd(path: str | Path) -> list[tuple[float, str]]:
    """(time, file) entries of a .pvd, files as written (relative to the .pvd)."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise HydrostatError(f"cannot read ParaView collection {path}: {exc}") from exc
    out = []
    for ds in root.iter("DataSet"):
        try:
            out.append((float(ds.attrib["timestep"]), ds.attrib["file"]))
        except (KeyError, ValueError) as exc:
            raise HydrostatError(f"{path}: DataSet entry without a valid timestep and file: {ds.attrib}") from exc
    return out


class _Series:
    """Stream frames to ParaView: ``<name>.pvd`` plus ``<name>/<name>_NNNNNN.vtu``.

    Each frame writes one .vtu and then rewrites the .pvd atomically, so the
    collection always lists complete frames only and a run can be watched (or
    killed) while it writes. Opening a series on an existing .pvd resumes it:
    earlier frames are kept, new frames get new numbers; a frame at time t
    replaces the frames at or after t (a run restarted from an earlier state
    supersedes what followed it).
    """

    def __init__(self, path: str | Path):
        path = Path(path)
        self.path = path if path.suffix == ".pvd" else path.with_suffix(".pvd")
        self.frame_dir = self.path.with_suffix("")
        self.entries: list[tuple[float, str]] = read_pvd(self.path) if self.path.exists() else []
        self._next = 1 + max((self._index(f) for _, f in self.entries), default=-1)

    def _index(self, file: str) -> int:
        m = re.fullmatch(rf"{re.escape(self.frame_dir.name)}/{re.escape(self.frame_dir.name)}_(\d+)\.vtu", file)
        return int(m.group(1)) if m else -1

    @property
    def times(self) -> list[float]:
        return [t for t, _ in self.entries]

    def _add(self, t: float, write) -> Path:
        """The frame at time ``t``, written by ``write(path)``; returns its .vtu path."""
        t = float(t)
        if not np.isfinite(t):
            raise HydrostatError(f"frame time must be finite, got {t}")
        name = f"{self.frame_dir.name}/{self.frame_dir.name}_{self._next:06d}.vtu"
        out = write(self.path.parent / name)
        self._next += 1
        self.entries = [e for e in self.entries if e[0] < t] + [(t, name)]
        write_pvd(self.path, self.entries)
        return out


class TimeSeriesWriter(_Series):
    """The model's mesh and fibres per frame (:func:`write_vtu`), as a resumable series (:class:`_Series`)."""

    def __init__(self, path: str | Path, model: Model):
        super().__init__(path)
        self.model = model

    def append(self, t: float, x: np.ndarray | None = None, activations: np.ndarray | None = None,
               point_data: Mapping[str, np.ndarray] | None = None,
               cell_data: Mapping[str, np.ndarray] | None = None) -> Path:
        """Write the frame at time ``t`` (arguments as :func:`write_vtu`); returns its .vtu path."""
        return self._add(t, lambda p: write_vtu(p, self.model, x, activations, point_data, cell_data))


# -- target points -------------------------------------------------------------------------
def points_mesh(actual: np.ndarray, target: np.ndarray, names: list[str]) -> meshio.Mesh:
    """The tracked points and their targets as one point set (a vertex cell per point).

    Points 0 … P−1 are where the body's target points are (nodes or markers,
    ``actual`` (P, 3)), points P … 2P−1 their targets (``target`` (P, 3)).
    Point data: ``kind`` (0 actual, 1 target), ``point`` (index into
    ``names``; field data ``point:NAME`` holds it), ``error`` (|target − actual|,
    m, on both). In ParaView, *Threshold* on ``kind`` splits the two; *Glyph*
    shows them as spheres beside the mesh of ``frames.pvd``.
    """
    actual, target = np.asarray(actual, dtype=float), np.asarray(target, dtype=float)
    P = len(names)
    if actual.shape != (P, 3) or target.shape != (P, 3):
        raise ModelError(f"points must have shape ({P}, 3) for {P} names, got {actual.shape} and {target.shape}")
    err = np.linalg.norm(target - actual, axis=1)
    pdata = {"kind": np.repeat(np.array([0, 1], dtype=np.uint8), P), "point": np.tile(np.arange(P, dtype=np.int32), 2),
             "error": np.concatenate([err, err])}
    field = {f"point:{n}": np.array([i], dtype=np.int32) for i, n in enumerate(names)}
    cells = [("vertex", np.arange(2 * P, dtype=np.int64)[:, None])]
    return meshio.Mesh(np.vstack([actual, target]), cells, point_data=pdata, field_data=field)


class PointSeriesWriter(_Series):
    """The target points and their targets per frame (:func:`points_mesh`), as a resumable series."""

    def __init__(self, path: str | Path, names: list[str]):
        super().__init__(path)
        self.names = list(names)

    def append(self, t: float, actual: np.ndarray, target: np.ndarray) -> Path:
        """Write the frame at time ``t``: positions (P, 3) of the points and of their targets, m."""
        return self._add(t, lambda p: write_points_vtu(p, actual, target, self.names))


def write_points_vtu(path: str | Path, actual: np.ndarray, target: np.ndarray, names: list[str]) -> Path:
    """Write :func:`points_mesh` as one .vtu, atomically."""
    path = Path(path)
    _write_atomic_mesh(path, points_mesh(actual, target, names))
    return path
