"""Model files: export → read reproduces the built-in models; fibres from directions; bad input named."""
from __future__ import annotations

import os

import meshio
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from hydrostat.data.errors import DataFileError
from hydrostat.data.fibres import chains
from hydrostat.data.modelfile import read_model
from hydrostat.errors import HydrostatError
from hydrostat.fe.mesh import box
from problems import get_model, get_model_with_exciters
from problems.files import export_model


def assert_same_model(a, b):
    assert a.name == b.name
    assert np.array_equal(a.mesh.nodes, b.mesh.nodes) and np.array_equal(a.mesh.elements, b.mesh.elements)
    for la, lb in ((a.mesh.node_labels, b.mesh.node_labels), (a.mesh.element_labels, b.mesh.element_labels)):
        assert (la is None and lb is None) or np.array_equal(la, lb)
    assert np.array_equal(a.fixed_nodes, b.fixed_nodes)
    assert a.node_sets.keys() == b.node_sets.keys()
    assert all(np.array_equal(a.node_sets[k], b.node_sets[k]) for k in a.node_sets)
    assert [g.name for g in a.muscles.groups] == [g.name for g in b.muscles.groups]
    for ga, gb in zip(a.muscles.groups, b.muscles.groups):
        assert ga.max_force == gb.max_force and len(ga.fascicles) == len(gb.fascicles)
        assert all(np.array_equal(f, g) for f, g in zip(ga.fascicles, gb.fascicles))
        assert (ga.elements is None) == (gb.elements is None)
        assert ga.elements is None or np.array_equal(ga.elements, gb.elements)
    assert a.muscles.exciters == b.muscles.exciters
    sa, sb = a.muscles.segments(a.mesh), b.muscles.segments(b.mesh)
    assert np.array_equal(sa.nodes, sb.nodes) and np.array_equal(sa.max_force, sb.max_force)
    for f in ("material", "incompressibility", "density", "damping", "mass", "passive_fibres", "gravity"):
        assert getattr(a, f) == getattr(b, f), f


@pytest.mark.parametrize("spec", ["beam", "tongue"])
def test_round_trip_builtin(tmp_path, spec):
    path = export_model(spec, tmp_path / f"{spec}.toml")
    assert (tmp_path / f"{spec}.vtu").is_file()
    if spec == "beam":
        assert_same_model(get_model("beam"), get_model(str(path)))
    else:
        for ex in ("bilateral", "unilateral"):
            assert_same_model(get_model(spec, exciters=ex), get_model_with_exciters(str(path), ex))


@pytest.mark.artisynth
def test_round_trip_artisynth(tmp_path, data_dir):
    spec = f"artisynth:{data_dir}"
    path = export_model(spec, tmp_path / "artisynth.toml")
    for ex in ("bilateral", "unilateral"):
        assert_same_model(get_model(spec, exciters=ex), read_model(path, exciters=ex))


def _block(tmp_path, cell_data=None, point_sets=None, cell_sets=None):
    m = box((0.04, 0.02, 0.02), (4, 2, 2))
    meshio.Mesh(m.nodes, [("hexahedron", m.elements)], cell_data=cell_data or {}, point_sets=point_sets or {},
                cell_sets=cell_sets or {}).write(tmp_path / "block.vtu" if not point_sets else tmp_path / "block.inp")
    return m


def _write(tmp_path, body: str, mesh="block.vtu"):
    p = tmp_path / "m.toml"
    p.write_text(f'mesh = "{mesh}"\n' + body)
    return p


def test_per_element_directions_build_grid_lines(tmp_path):
    m = box((0.04, 0.02, 0.02), (4, 2, 2))
    d = np.tile([[1.0, 0.05, -0.02]], (m.n_elements, 1))
    d[::2] *= -1  # fibres are axial: the sign does not matter
    _block(tmp_path, {"fibre": [d], "region": [np.arange(m.n_elements) % 2]})
    model = read_model(_write(tmp_path, '''
[fixed]
where = ["x < 1e-9"]
[[muscle]]
name = "LONG"
max_force = 1.0
elements = [%s]
fibres = { cell_data = "fibre" }
[[muscle]]
name = "UP"
max_force = 1.0
tag = "region"
value = 0
fibres = { direction = [0.0, 0.0, 2.0] }
''' % ", ".join(map(str, range(m.n_elements)))))
    long = model.muscles.group("LONG")
    X = m.nodes
    assert len(long.fascicles) == 3 * 3  # one per grid line along x
    for f in long.fascicles:
        assert len(f) == 5 and np.ptp(X[f, 1]) == 0 and np.ptp(X[f, 2]) == 0 and (np.diff(X[f, 0]) > 0).all()
    up = model.muscles.group("UP")
    assert np.array_equal(up.elements, np.arange(0, m.n_elements, 2))
    assert all(np.ptp(X[f, 0]) == 0 and np.ptp(X[f, 1]) == 0 for f in up.fascicles)
    assert np.array_equal(model.fixed_nodes, np.flatnonzero(X[:, 0] < 1e-9))


def test_circumferential_field_makes_rings(tmp_path):
    m = _block(tmp_path)
    model = read_model(_write(tmp_path, '''
[fixed]
where = ["x < 1e-9"]
[[muscle]]
name = "CIRC"
max_force = 1.0
elements = [%s]
fibres = { field = "circumferential", axis = [1.0, 0.0, 0.0], origin = [0.0, 0.01, 0.01] }
''' % ", ".join(map(str, range(m.n_elements)))))
    rings = model.muscles.group("CIRC").fascicles
    assert all(np.ptp(m.nodes[f, 0]) == 0 for f in rings)  # each in a cross-section
    assert chains(np.array([[0, 1], [1, 2], [2, 0]]))[0].tolist() == [0, 1, 2, 0]


def test_sets_from_abaqus(tmp_path):
    _block(tmp_path, point_sets={"ROOT": np.arange(0, 45, 5)}, cell_sets={"TOP": [np.array([8, 9, 10, 11])]})
    model = read_model(_write(tmp_path, '''
[node_sets]
root = { set = "ROOT" }
front = { where = "x > 0.039 and z >= 0.01" }
[fixed]
sets = ["root"]
[[muscle]]
name = "T"
max_force = 2.0
element_set = "TOP"
fibres = { direction = [1.0, 0.0, 0.0] }
[[exciter]]
name = "ALL"
groups = ["T"]
''', mesh="block.inp"))
    assert np.array_equal(model.fixed_nodes, np.arange(0, 45, 5))
    assert model.exciter_names == ["ALL"] and len(model.node_sets["front"]) == 6


GOOD = '''
[fixed]
where = ["x < 1e-9"]
[[muscle]]
name = "A"
max_force = 1.0
elements = [0, 1]
fibres = { direction = [1.0, 0.0, 0.0] }
'''


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.replace('mesh = "block.vtu"', 'mesh = "none.vtu"'), r"none\.vtu: mesh file does not exist"),
    (lambda s: s.replace('mesh = "block.vtu"\n', ""), r"m\.toml, mesh: missing key 'mesh'"),
    (lambda s: s.replace("max_force = 1.0\n", ""), r"m\.toml, muscle\[0\] \(line 5\): group A: missing key 'max_force'"),
    (lambda s: s.replace("elements = [0, 1]", 'tag = "region"\nvalue = 7'),
     r"muscle\[0\]\.tag \(line 8\): group A: cell data 'region' = 7 selects no element"),
    (lambda s: s.replace("[1.0, 0.0, 0.0]", "[0.0, 0.0, 0.0]"), r"muscle\[0\]\.fibres\.direction.*zero length"),
    (lambda s: s.replace('"x < 1e-9"', '"x < -1"'), r"fixed\.where\[0\] \(line 4\): selector 'x < -1' selects no node"),
    (lambda s: s.replace('"x < 1e-9"', '"x << 1"'), r"fixed\.where\[0\].*cannot read selector"),
    (lambda s: s + '[[exciter]]\nname = "E"\ngroups = ["B"]\n', r"exciter E names unknown group 'B'"),
    (lambda s: s.replace("elements = [0, 1]", "elements = [0, 99]"),
     r"muscle\[0\]\.elements\[1\] \(line 8\): element index 99 is not in the mesh"),
    (lambda s: s.replace("[fixed]", "[fixd]"), r"m\.toml, fixd \(line 3\): unknown key 'fixd'"),
    (lambda s: s.replace("max_force = 1.0", "max_force = 1.0 2"), r"m\.toml: not valid TOML.*line 7"),
    (lambda s: s.replace('fibres = { direction = [1.0, 0.0, 0.0] }', 'fibres = { cell_data = "fibre" }'),
     r"fibres.*element 1 has zero length"),
])
def test_bad_model_files_name_file_key_and_line(tmp_path, edit, match):
    m = box((0.04, 0.02, 0.02), (4, 2, 2))
    d = np.ones((m.n_elements, 3))
    d[1] = 0
    _block(tmp_path, {"region": [np.arange(m.n_elements) % 2], "fibre": [d]})
    p = _write(tmp_path, GOOD)
    read_model(p)
    p.write_text(edit(p.read_text()))
    with pytest.raises(DataFileError, match=match):
        read_model(p)


_token = st.sampled_from(['"A"', "1.0", "-1", "0", "[0, 1]", "[]", '"x < 0"', "true", '{ set = "Q" }', "[[0]]",
                          '{ direction = [0.0, 1.0, 0.0] }', '"region"', "nan", "1e400"])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(line=st.integers(0, 9), value=_token, drop=st.integers(0, 9))
def test_model_file_fuzz_raises_only_named_errors(tmp_path_factory, line, value, drop):
    tmp = tmp_path_factory.mktemp("fuzz")
    _block(tmp, {"region": [np.arange(16) % 2]})
    lines = (f'mesh = "block.vtu"' + GOOD).splitlines()
    keyed = [i for i, l in enumerate(lines) if " = " in l]
    i = keyed[line % len(keyed)]
    lines[i] = lines[i].split(" = ")[0] + " = " + value
    if drop % 3 == 0:
        del lines[keyed[drop % len(keyed)]]
    p = tmp / "m.toml"
    p.write_text("\n".join(lines) + "\n")
    try:
        read_model(p)
    except DataFileError as e:
        assert "toml" in str(e) or "vtu" in str(e)
    except HydrostatError as e:  # pragma: no cover - every error should come out named by the reader
        pytest.fail(f"unnamed error: {e}")


# -- meshes with nodes in no element (Gmsh geometry points) ----------------------------------
def _orphan_mesh(tmp_path):
    """A 3×1×1 block written as Gmsh 2.2 with three points in no element (first, among and after the
    body's nodes); returns the block and the file index of each of its nodes."""
    m = box((0.03, 0.01, 0.01), (3, 1, 1))
    orphans = {0: [0.015, 0.005, 0.02], 9: [-0.01, 0.0, 0.0], m.n_nodes + 2: [0.05, 0.0, 0.0]}
    n_file = m.n_nodes + len(orphans)
    file_index = np.array([i for i in range(n_file) if i not in orphans])
    points = np.zeros((n_file, 3))
    points[file_index] = m.nodes
    for i, p in orphans.items():
        points[i] = p
    cells = [("hexahedron", file_index[m.elements])]
    data = {"gmsh:physical": [np.ones(m.n_elements, int)], "gmsh:geometrical": [np.ones(m.n_elements, int)]}
    meshio.Mesh(points, cells, cell_data=data).write(tmp_path / "block.msh", file_format="gmsh22", binary=False)
    return m, file_index, sorted(orphans)


def _orphan_file(tmp_path, file_index, drop: bool | None, fixed: str, chain: str) -> os.PathLike:
    head = "" if drop is None else f"drop_orphan_nodes = {'true' if drop else 'false'}\n"
    return _write(tmp_path, head + f'''
[node_sets]
end = {[int(i) for i in file_index[[3, 7]]]}

[fixed]
{fixed}

[[muscle]]
name = "LONG"
max_force = 1.0
fascicles = [{chain}]
''', mesh="block.msh")


def test_orphan_nodes_are_refused_by_default_naming_the_option(tmp_path):
    m, fi, orphans = _orphan_mesh(tmp_path)
    x0 = [int(i) for i in fi[np.flatnonzero(m.nodes[:, 0] < 1e-9)]]
    for drop in (None, False):
        path = _orphan_file(tmp_path, fi, drop, f"nodes = {x0}", str([int(i) for i in fi[[1, 2, 3]]]))
        with pytest.raises(DataFileError, match=r"m\.toml, mesh \(line 1\): 3 node\(s\) of the mesh belong to no "
                                                r"element.*first: node 0\).*set drop_orphan_nodes = true"):
            read_model(path)
    # fixed, a point outside the body stays (like the tongue's styloid), as before the option existed
    path = _orphan_file(tmp_path, fi, False, f"nodes = {x0 + orphans}", str([int(i) for i in fi[[1, 2, 3]]]))
    assert read_model(path).mesh.n_nodes == len(fi) + 3


def test_dropped_orphan_nodes_renumber_everything_consistently(tmp_path):
    from hydrostat.data.modelfile import OrphanNodesWarning
    from hydrostat.output.summary import model_summary, summary_markdown

    m, fi, orphans = _orphan_mesh(tmp_path)
    x0 = np.flatnonzero(m.nodes[:, 0] < 1e-9)
    chain = [1, 2, 3]  # along x at y = 0, z = 0 in the block's numbering (skips file point 9 between them)
    path = _orphan_file(tmp_path, fi, True, f'nodes = {[int(i) for i in fi[x0[:2]]]}\nwhere = ["x < 1e-9"]',
                        str([int(i) for i in fi[chain]]))
    with pytest.warns(OrphanNodesWarning, match=r"m\.toml: dropped 3 node\(s\) of block\.msh .*first: node 0 "):
        model = read_model(path)
    assert np.array_equal(model.mesh.nodes, m.nodes) and np.array_equal(model.mesh.elements, m.elements)
    # the selector sees only kept nodes: the dropped point at x = −0.01 would have matched it
    assert np.array_equal(model.fixed_nodes, x0)
    assert np.array_equal(model.node_sets["end"], [3, 7])
    assert np.array_equal(model.muscles.groups[0].fascicles[0], chain)
    assert model_summary(model)["dropped_nodes"] == 3
    assert "| orphan nodes dropped (in no element) | 3 |" in summary_markdown(model)


@pytest.mark.parametrize("where, text", [
    ("fixed", r"fixed\.nodes\[1\] \(line \d+\): node 9 belongs to no element, and drop_orphan_nodes = true drops"),
    ("fascicle", r"muscle\[0\]\.fascicles\[0\]\[1\] \(line \d+\): node 9 belongs to no element"),
])
def test_a_reference_to_a_dropped_node_is_refused(tmp_path, where, text):
    m, fi, orphans = _orphan_mesh(tmp_path)
    fixed = [int(fi[0]), 9] if where == "fixed" else [int(fi[0])]
    chain = [int(fi[1]), 9, int(fi[2])] if where == "fascicle" else [int(fi[1]), int(fi[2])]
    with pytest.raises(DataFileError, match=text), pytest.warns(Warning):
        read_model(_orphan_file(tmp_path, fi, True, f"nodes = {fixed}", str(chain)))


def test_drop_orphan_nodes_must_be_a_boolean(tmp_path):
    _, fi, _ = _orphan_mesh(tmp_path)
    path = _write(tmp_path, 'drop_orphan_nodes = "yes"\n', mesh="block.msh")
    with pytest.raises(DataFileError, match=r"drop_orphan_nodes \(line 2\): must be true or false"):
        read_model(path)


# -- input that used to be accepted silently -----------------------------------------------
_EXCITER = '[[exciter]]\nname = "E"\ntargets = [{ group = "A", fascicles = %s }]\n'
_SET = '[[exciter_set]]\nname = "%s"\n[[exciter_set.exciter]]\nname = "%s"\ngroups = ["A"]\n'


@pytest.mark.parametrize("edit, match", [
    pytest.param(lambda s: s + '[material]\nlaw = "neo-hookean"\nc10 = 1037.0\nc20 = 486.0\n',
                 r"m\.toml, material\.c20 \(line 13\): law = 'neo-hookean' has only c10; c20 = 486 is a "
                 r"Mooney–Rivlin term", id="neo-hookean-c20"),
    pytest.param(lambda s: s + '[material]\nlaw = "neo-hookean"\nc01 = 300.0\n',
                 r"material\.c01 \(line 12\): law = 'neo-hookean' has only c10", id="neo-hookean-c01"),
    pytest.param(lambda s: s + _EXCITER % "[0, 99]",
                 r"m\.toml, exciter\[0\]\.targets\[0\]\.fascicles\[1\] \(line 12\): group A has 4 fascicle\(s\) "
                 r"\(0…3\), not fascicle 99", id="fascicle-out-of-range"),
    pytest.param(lambda s: s + _EXCITER % "[-1]", r"exciter\[0\]\.targets\[0\]\.fascicles\[0\].*not fascicle -1",
                 id="fascicle-negative"),
    pytest.param(lambda s: s + _EXCITER % "[1, 1]",
                 r"exciter\[0\]\.targets\[0\]\.fascicles\[1\].*fascicle 1 is listed twice", id="fascicle-twice"),
    pytest.param(lambda s: s + _EXCITER % "[]", r"exciter\[0\]\.targets\[0\]\.fascicles.*non-empty",
                 id="fascicles-empty"),
    pytest.param(lambda s: s.replace("elements = [0, 1]", "elements = [0, 1, 0]"),
                 r"m\.toml, muscle\[0\]\.elements\[2\] \(line 8\): element 0 is listed twice \(also "
                 r"muscle\[0\]\.elements\[0\]\)", id="element-twice"),
    pytest.param(lambda s: s.replace('where = ["x < 1e-9"]', 'where = ["x < 1e-9"]\nnodes = [0, 0]'),
                 r"fixed\.nodes\[1\] \(line 5\): node 0 is listed twice", id="fixed-node-twice"),
    pytest.param(lambda s: s + _SET % ("S", "FIRST") + _SET % ("S", "SECOND"),
                 r"m\.toml, exciter_set\[1\]\.name \(line 16\): exciter set 'S' is named twice \(also "
                 r"exciter_set\[0\]\.name\)", id="exciter-set-twice"),
    pytest.param(lambda s: s.replace("[fixed]", "[node_sets]\ntip = [12, 12, 25]\n[fixed]"),
                 r"m\.toml, node_sets\.tip\[1\] \(line 4\): node 12 is listed twice \(also node_sets\.tip\[0\]\)",
                 id="node-set-node-twice"),
    pytest.param(lambda s: s.replace("[fixed]", "[node_sets]\ntip = []\n[fixed]"),
                 r"m\.toml, node_sets\.tip \(line 4\): an empty node set",
                 id="node-set-empty"),
    pytest.param(lambda s: s + '[[exciter]]\nname = "E"\ngroups = ["A"]\n[[exciter]]\nname = "E"\ngroups = ["A"]\n',
                 r"m\.toml, exciter\[1\]\.name \(line 14\): exciter 'E' is named twice \(also exciter\[0\]\.name\)",
                 id="exciter-twice"),
    pytest.param(lambda s: s + '[[exciter]]\nname = "E"\ngroups = ["A", "A"]\n',
                 r"exciter\[0\]\.groups\[1\].*group 'A' is listed twice", id="exciter-group-twice"),
    pytest.param(lambda s: s + '[[exciter]]\nname = "E"\ntargets = []\n', r"exciter\[0\]\.targets.*non-empty",
                 id="exciter-targets-empty"),
    pytest.param(lambda s: s + '[[exciter_set]]\nname = "S"\n',
                 r"m\.toml, exciter_set\[0\]\.exciter: declares no exciter", id="exciter-set-empty"),
    pytest.param(lambda s: s + _SET % ("S", "E") + '[[exciter_set]]\nname = "T"\n',
                 r"exciter_set\[1\]\.exciter: declares no exciter", id="other-exciter-set-empty"),
    pytest.param(lambda s: "exciter = []\n" + s, r"m\.toml, exciter \(line 1\): declares no exciter",
                 id="exciter-list-empty"),
    pytest.param(lambda s: s + '[passive_fibres]\nP1 = -5.0\nP2 = 6.6\n',
                 r"passive_fibres\.P1 \(line 11\): must be ≥ 0 \(f_P = P1", id="passive-P1-negative"),
    pytest.param(lambda s: s + '[passive_fibres]\nP1 = 0.05\nP2 = -6.6\n',
                 r"passive_fibres\.P2 \(line 12\): must be > 0", id="passive-P2-negative"),
    pytest.param(lambda s: s + '[passive_fibres]\nP1 = 0.05\nP2 = 0.0\n', r"passive_fibres\.P2.*must be > 0",
                 id="passive-P2-zero"),
    pytest.param(lambda s: 'format = "hydrostat-model 99"\n' + s,
                 r"m\.toml, format \(line 1\): unknown format 'hydrostat-model 99': this version of hydrostat "
                 r"reads 'hydrostat-model 1'", id="format-unknown"),
])
def test_input_once_accepted_silently_is_refused_naming_key(tmp_path, edit, match):
    _block(tmp_path)
    p = _write(tmp_path, GOOD)
    assert len(read_model(p).muscles.group("A").fascicles) == 4
    p.write_text(edit(p.read_text()))
    with pytest.raises(DataFileError, match=match):
        read_model(p)


def test_accepted_neighbours_of_refused_input(tmp_path):
    """What the refusals above must leave alone: a neo-Hookean file listing zero higher terms (as write_model
    wrote them), the off switch P1 = 0, the current format, a ring fascicle closing on its first node."""
    _block(tmp_path)
    model = read_model(_write(tmp_path, 'format = "hydrostat-model 1"\n' + GOOD + '''
[[muscle]]
name = "RING"
max_force = 1.0
fascicles = [[0, 1, 6, 5, 0]]
[material]
law = "neo-hookean"
c10 = 500.0
c01 = 0.0
c20 = 0.0
[passive_fibres]
P1 = 0.0
P2 = 6.6
'''))
    assert model.material.c10 == 500.0 and model.material.c20 == 0.0 and model.passive_fibres.P1 == 0.0
    assert model.muscles.group("RING").fascicles[0].tolist() == [0, 1, 6, 5, 0]


def test_neo_hookean_is_written_with_c10_only_and_refuses_higher_terms(tmp_path):
    from dataclasses import replace

    from hydrostat.data.modelfile import write_model
    from hydrostat.fe.materials import NeoHookean
    from hydrostat.validate import ParameterError

    with pytest.raises(ParameterError, match=r"material\.c20 = 486\.0 is not allowed.*0 for a neo-Hookean"):
        NeoHookean(c20=486.0)
    model = replace(get_model("beam"), material=NeoHookean(c10=800.0))
    text = write_model(model, tmp_path / "neo.toml").read_text()
    assert "c10 = 800.0" in text and "c20" not in text and "c01" not in text
    assert read_model(tmp_path / "neo.toml").material == NeoHookean(c10=800.0)


def test_exciters_checked_in_muscle_system():
    from hydrostat.errors import ModelError
    from hydrostat.fe.muscles import Exciter, MuscleGroup, MuscleSystem

    g = MuscleGroup("A", [np.array([0, 1]), np.array([2, 3])], 1.0)
    with pytest.raises(ModelError, match=r"exciter E: group A has 2 fascicle\(s\) \(0…1\), not fascicle 2"):
        MuscleSystem([g], [Exciter("E", (("A", (0, 2)),))])
    with pytest.raises(ModelError, match=r"duplicate exciter names: \['E'\]"):
        MuscleSystem([g], [Exciter.of_groups("E", "A"), Exciter("E", (("A", (0,)),))])


def test_relative_model_path_is_recorded_resolved(tmp_path, monkeypatch):
    """A run records source["spec"]; replay and resume rebuild the model from it in any directory."""
    _block(tmp_path)
    _write(tmp_path, GOOD)
    monkeypatch.chdir(tmp_path)
    spec = read_model("m.toml").source["spec"]
    assert spec == str((tmp_path / "m.toml").resolve())
    monkeypatch.chdir(tmp_path.parent)
    again = get_model(spec)
    assert again.source["spec"] == spec and again.source["files"].keys() == {"m.toml", "block.vtu"}
