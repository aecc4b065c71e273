"""ParaView export (hydrostat/vtk.py): .vtu round trip, corner order, .pvd time series."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest

from hydrostat.errors import ModelError
from hydrostat.fe.mesh import HexMesh
from hydrostat.fe.model import Model
from hydrostat.fe.muscles import MuscleGroup, MuscleSystem
from hydrostat.output.vtk import VTK_HEX_FACES, TimeSeriesWriter, read_pvd, write_pvd, write_vtu
from problems.artisynth import load_artisynth
from problems.beam import beam


def hex_volumes_vtk(points: np.ndarray, hexes: np.ndarray) -> np.ndarray:
    """Volumes from VTK's own face list by the divergence theorem, faces split into
    four triangles about their centroid: exact for planar faces, and negative
    if the corner order is not VTK's (independent of hydrostat's element code)."""
    vol = np.zeros(len(hexes))
    for face in VTK_HEX_FACES:
        q = points[hexes[:, face]]  # (e, 4, 3)
        c = q.mean(axis=1)
        for k in range(4):
            a, b = q[:, k], q[:, (k + 1) % 4]
            vol += np.einsum("ei,ei->e", c, np.cross(a, b)) / 6.0
    return vol


def _read(path):
    m = meshio.read(path)
    blocks = {b.type: b.data for b in m.cells}
    order = [b.type for b in m.cells]
    cd = {k: dict(zip(order, v)) for k, v in m.cell_data.items()}
    return m, blocks, cd


def test_vtu_round_trip(tmp_path):
    model = beam(divisions=(6, 2, 2))
    seg = model.muscles.segments(model.mesh)
    x = model.mesh.nodes + [0.001, 0.0, 0.002]
    a = np.linspace(0.0, 1.0, len(model.exciter_names))
    pressure = np.arange(model.mesh.n_elements, dtype=float)
    path = write_vtu(tmp_path / "beam.vtu", model, x, activations=a,
                     point_data={"speed": np.ones(model.mesh.n_nodes)}, cell_data={"pressure": pressure})
    m, blocks, cd = _read(path)
    np.testing.assert_allclose(m.points, x)
    np.testing.assert_array_equal(blocks["hexahedron"], model.mesh.elements)
    np.testing.assert_array_equal(blocks["line"], seg.nodes)
    np.testing.assert_allclose(m.point_data["displacement"], np.tile([0.001, 0.0, 0.002], (len(x), 1)))
    fixed = np.zeros(len(x))
    fixed[model.fixed_nodes] = 1
    np.testing.assert_array_equal(m.point_data["fixed"], fixed)
    assert m.point_data["target"].sum() == len(model.node_sets["tip"])
    np.testing.assert_array_equal(m.point_data["speed"], 1.0)
    np.testing.assert_array_equal(cd["kind"]["hexahedron"], 0)
    np.testing.assert_array_equal(cd["kind"]["line"], 1)
    np.testing.assert_array_equal(cd["group"]["line"], seg.group)
    np.testing.assert_array_equal(cd["group"]["hexahedron"], -1)
    np.testing.assert_array_equal(cd["fascicle"]["line"], seg.fascicle)
    np.testing.assert_allclose(cd["max_force"]["line"], seg.max_force)
    np.testing.assert_allclose(cd["activation"]["line"], model.muscles.excitation_matrix(seg) @ a)
    np.testing.assert_array_equal(cd["pressure"]["hexahedron"], pressure)
    assert np.isnan(cd["pressure"]["line"]).all()
    names = [g.name for g in model.muscles.groups]
    assert {k: int(v[0]) for k, v in m.field_data.items() if k.startswith("group:")} == {
        f"group:{n}": i for i, n in enumerate(names)}
    base = cd["base_group"]["line"]
    ul_l, ul_r = names.index("UL_L"), names.index("UL_R")
    assert base[seg.group == ul_l][0] == base[seg.group == ul_r][0]  # bilateral pair: one base group
    assert int(m.field_data["base_group:UL"][0]) == base[seg.group == ul_l][0]


def test_segment_activations_and_bad_lengths(tmp_path):
    model = beam(divisions=(4, 2, 2))
    S = len(model.muscles.segments(model.mesh))
    a = np.random.default_rng(1).uniform(size=S)
    _, _, cd = _read(write_vtu(tmp_path / "a.vtu", model, activations=a))
    np.testing.assert_allclose(cd["activation"]["line"], a)
    with pytest.raises(ModelError, match="activations"):
        write_vtu(tmp_path / "b.vtu", model, activations=np.ones(3))
    with pytest.raises(ModelError, match="cell data"):
        write_vtu(tmp_path / "c.vtu", model, cell_data={"p": np.ones(5)})
    with pytest.raises(ModelError, match="shape"):
        write_vtu(tmp_path / "d.vtu", model, x=np.zeros((3, 3)))


def test_exported_hexes_have_positive_volume(tmp_path, rng):
    """VTK_HEXAHEDRON order = ANSYS order: a wrong order gives negative or wrong volumes."""
    from conftest import distorted_patch

    mesh = distorted_patch(rng, n=3)
    model = Model(mesh, fixed_nodes=[0])
    _, blocks, _ = _read(write_vtu(tmp_path / "p.vtu", model))
    m = meshio.read(tmp_path / "p.vtu")
    vol = hex_volumes_vtk(m.points, blocks["hexahedron"])
    assert (vol > 0).all()
    assert vol.sum() == pytest.approx(0.03**3, rel=1e-12)  # outer faces are planar: total exact
    np.testing.assert_allclose(vol, mesh.element_volumes(), rtol=0.05)
    # the check notices a corner-order mistake: swapping the faces turns every volume negative
    assert (hex_volumes_vtk(m.points, blocks["hexahedron"][:, [4, 5, 6, 7, 0, 1, 2, 3]]) < 0).all()


def test_box_volumes_exact(tmp_path):
    model = beam(divisions=(6, 2, 2))
    m = meshio.read(write_vtu(tmp_path / "b.vtu", model))
    hexes = next(b.data for b in m.cells if b.type == "hexahedron")
    np.testing.assert_allclose(hex_volumes_vtk(m.points, hexes), model.mesh.element_volumes(), rtol=1e-12)


def test_pvd_lists_frames_with_times(tmp_path):
    model = beam(divisions=(4, 2, 2))
    w = TimeSeriesWriter(tmp_path / "run.pvd", model)
    for k in range(3):
        x = model.mesh.nodes + [0.0, 0.0, 0.001 * k]
        w.append(0.01 * k, x, activations=np.full(len(model.exciter_names), 0.1 * k))
    root = ET.parse(tmp_path / "run.pvd").getroot()
    ds = root.findall("./Collection/DataSet")
    assert root.get("type") == "Collection"
    assert [float(d.get("timestep")) for d in ds] == [0.0, 0.01, 0.02]
    assert [d.get("file") for d in ds] == [f"run/run_{k:06d}.vtu" for k in range(3)]
    for k, d in enumerate(ds):
        m = meshio.read(tmp_path / d.get("file"))
        assert m.point_data["displacement"][:, 2] == pytest.approx(0.001 * k)
    assert read_pvd(tmp_path / "run.pvd") == [(0.0, "run/run_000000.vtu"), (0.01, "run/run_000001.vtu"),
                                              (0.02, "run/run_000002.vtu")]
    assert not [p for p in tmp_path.rglob(".*")]  # atomic writes leave no temporaries


def test_time_series_resumes(tmp_path):
    model = beam(divisions=(4, 2, 2))
    w = TimeSeriesWriter(tmp_path / "run", model)
    w.append(0.0)
    w.append(0.01)
    w2 = TimeSeriesWriter(tmp_path / "run.pvd", model)  # a new process picking the run up
    assert w2.times == [0.0, 0.01]
    w2.append(0.02)
    assert read_pvd(tmp_path / "run.pvd") == [(0.0, "run/run_000000.vtu"), (0.01, "run/run_000001.vtu"),
                                              (0.02, "run/run_000002.vtu")]
    # a restart from t = 0.01 supersedes the frames from there on; files keep new numbers
    w3 = TimeSeriesWriter(tmp_path / "run.pvd", model)
    w3.append(0.01)
    assert read_pvd(tmp_path / "run.pvd") == [(0.0, "run/run_000000.vtu"), (0.01, "run/run_000003.vtu")]
    assert all((tmp_path / f).is_file() for _, f in read_pvd(tmp_path / "run.pvd"))


def test_write_pvd_relative_paths(tmp_path):
    (tmp_path / "f").mkdir()
    p = write_pvd(tmp_path / "c.pvd", [(0.5, tmp_path / "f" / "a.vtu"), (1.0, "f/b.vtu")])
    assert read_pvd(p) == [(0.5, "f/a.vtu"), (1.0, "f/b.vtu")]


def test_fibre_to_node_outside_elements(tmp_path):
    """Attachment nodes that belong to no hex (the ArtiSynth styloid) are exported as points."""
    mesh = HexMesh(np.vstack([beam(divisions=(1, 2, 2)).mesh.nodes, [[0.1, 0, 0]]]),
                   beam(divisions=(1, 2, 2)).mesh.elements)
    n = mesh.n_nodes
    g = MuscleGroup("STY", [np.array([n - 1, 1])], 1.0)
    model = Model(mesh, fixed_nodes=[0, n - 1], muscles=MuscleSystem([g]))
    m, blocks, _ = _read(write_vtu(tmp_path / "s.vtu", model))
    assert len(m.points) == n and blocks["line"].tolist() == [[n - 1, 1]]


@pytest.mark.artisynth
def test_artisynth_export(data_dir, tmp_path):
    model = load_artisynth(data_dir, "unilateral")
    m, blocks, cd = _read(write_vtu(tmp_path / "t.vtu", model, activations=np.ones(22)))
    assert blocks["hexahedron"].shape == (740, 8) and blocks["line"].shape == (1574, 2)
    vol = hex_volumes_vtk(m.points, blocks["hexahedron"])
    assert (vol > 0).all()
    np.testing.assert_allclose(vol, model.mesh.element_volumes(), rtol=0.05)
    seg = model.muscles.segments(model.mesh)
    a_seg = cd["activation"]["line"]
    np.testing.assert_allclose(a_seg, model.muscles.excitation_matrix(seg) @ np.ones(22))
    # SL's midline fascicles 10 and 11 are in both SL_L and SL_R: their segments get a_L + a_R
    sl = [g.name for g in model.muscles.groups].index("SL")
    both = (seg.group == sl) & np.isin(seg.fascicle, [10, 11])
    assert (a_seg[both] == 2).all() and (a_seg[~both] == 1).all()
    assert m.point_data["fixed"].sum() == 117


def test_a_run_writes_its_points_and_targets_beside_the_mesh(tmp_path):
    """points.pvd: per frame, the tracked points (kind 0) and their targets (kind 1) at the frames' times."""
    from hydrostat.control.controller import ControllerSettings
    from hydrostat.fe.step import Simulator
    from hydrostat.output.run import track
    from problems.tasks import get_task

    model = beam(divisions=(4, 2, 2))
    task = get_task("upward-bending", model)
    rec = track(Simulator(model), task, out=tmp_path, settings=ControllerSettings(w_a=1e-5), steps=3, progress=False,
                warn_ratio=np.inf)
    frames, points = read_pvd(tmp_path / "frames.pvd"), read_pvd(tmp_path / "points.pvd")
    assert [t for t, _ in points] == [t for t, _ in frames] == pytest.approx(rec.times)
    P = len(task.nodes)
    for k, (t, f) in enumerate(points):
        m = meshio.read(tmp_path / f)
        assert [b.type for b in m.cells] == ["vertex"] and len(m.points) == 2 * P
        kind, idx = m.point_data["kind"], m.point_data["point"]
        assert (kind[:P] == 0).all() and (kind[P:] == 1).all() and np.array_equal(idx, np.tile(np.arange(P), 2))
        np.testing.assert_allclose(m.points[:P], np.asarray(rec.actual[k]).reshape(P, 3), rtol=0, atol=1e-15)
        np.testing.assert_allclose(m.points[P:], task.position(t), rtol=0, atol=1e-15)
        np.testing.assert_allclose(m.point_data["error"][:P], np.linalg.norm(m.points[P:] - m.points[:P], axis=1))
    assert m.field_data[f"point:{task.nodes[1]}"].tolist() == [1]


def test_points_need_a_position_per_name():
    from hydrostat.output.vtk import points_mesh

    with pytest.raises(ModelError, match=r"points must have shape \(2, 3\) for 2 names"):
        points_mesh(np.zeros((2, 3)), np.zeros((3, 3)), ["a", "b"])
