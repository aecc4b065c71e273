"""Model plausibility checks: the built-in models and the real ArtiSynth tongue pass; each
corruption (made in a temporary copy of the real data) fails and names the item."""
import re
import shutil

import numpy as np
import pytest

from hydrostat.errors import HydrostatError, MeshError, ModelError
from hydrostat.fe.checks import check_model, check_task, require_plausible
from hydrostat.fe.model import Model
from problems import get_model_with_exciters
from problems.beam import beam
from problems.tasks import TASK_NAMES, get_task


@pytest.mark.parametrize("spec", ["beam", "tongue"])
def test_builtin_models_pass(spec):
    m = get_model_with_exciters(spec, "unilateral" if spec == "tongue" else None)
    assert all(c.status == "pass" for c in check_model(m)), [c.line() for c in check_model(m)]
    for name in TASK_NAMES:
        assert check_task(m, get_task(name, m)).status == "pass"


@pytest.mark.artisynth
def test_real_artisynth_tongue_passes(data_dir):
    from problems.artisynth import load_artisynth

    m = load_artisynth(data_dir, "unilateral")
    require_plausible(m, get_task("left-lateral-bending", m))
    assert all(c.status == "pass" for c in check_model(m))


def _edit_lines(path, fn):
    lines = path.read_text().splitlines()
    path.write_text("\n".join(fn(lines)) + "\n")


def _dup(d):
    def f(lines):
        tok = lines[0].split()
        tok[-1] = "741"
        return lines + ["  ".join(tok)]
    _edit_lines(d / "tongue.elem", f)


def _styloid(d):
    def f(lines):
        tok = lines[5].split()
        tok[0] = "4037"
        lines[5] = "  ".join(tok)
        return lines
    _edit_lines(d / "tongue.elem", f)


def _free(d):
    (d / "jawAttachments.txt").write_text("")
    (d / "hyoidAttachments.txt").write_text("")


def _moved(d):
    def f(lines):
        tok = lines[100].split()
        tok[1] = str(float(tok[1]) + 0.5)
        lines[100] = " ".join(tok)
        return lines
    _edit_lines(d / "tongue.node", f)


def _huge(d):
    p = d / "MuscleMaxForce.txt"
    p.write_text(p.read_text().replace("GGA 18", "GGA 1e12"))


def _zero(d):
    p = d / "MuscleMaxForce.txt"
    p.write_text(re.sub(r"(?m)^(\S+)\s+\S+", r"\1 0", p.read_text()))


def _far(d):
    def f(lines):
        tok = lines[3].split()
        tok[1] = str(float(tok[1]) + 1.0)
        lines[3] = " ".join(tok)
        return lines
    _edit_lines(d / "tasks" / "protrude_final.txt", f)


CORRUPTIONS = {
    "duplicated element": (_dup, ModelError, r"elements 740 \(id 741\) and 0 \(id 1\) have the same corner set"),
    "element on a styloid id": (_styloid, MeshError, r"element 5 \(id 6\) is inverted"),
    "empty attachments": (_free, ModelError, "no node of the mesh is fixed"),
    "node moved 0.5 m": (_moved, MeshError, "inverted or degenerate"),
    "forces 1e12 N": (_huge, ModelError, r"group GGA_L has F_max = 5e\+11 N"),
    "all forces zero": (_zero, ModelError, "every group has F_max = 0 N"),
    "target 1 m away": (_far, ModelError, r"target of node 338 \(id 339\) is 99\d.\d mm from its rest position"),
}


@pytest.mark.artisynth
@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_corrupted_copy_is_refused_naming_the_item(case, data_dir, tmp_path):
    from problems.artisynth import load_artisynth

    edit, err, pattern = CORRUPTIONS[case]
    d = tmp_path / "tongue3d"
    shutil.copytree(data_dir, d)
    edit(d)
    with pytest.raises(err, match=pattern):
        m = load_artisynth(d)
        require_plausible(m, get_task("protrusion", m))


@pytest.mark.artisynth
def test_show_prints_the_failing_check(data_dir, tmp_path, capsys):
    from hydrostat.cli import main

    d = tmp_path / "tongue3d"
    shutil.copytree(data_dir, d)
    _free(d)
    assert main(["show", f"artisynth:{d}"]) == 1
    out = capsys.readouterr().out
    assert "[FAIL] fixed nodes: no node of the mesh is fixed" in out and "[PASS] duplicate elements" in out
    assert main(["show", f"artisynth:{d}", "--allow-free"]) == 0


def _rebuilt(m, **kw):
    args = dict(mesh=m.mesh, fixed_nodes=m.fixed_nodes, muscles=m.muscles, name=m.name, node_sets=m.node_sets)
    args.update(kw)
    return Model(**args)


def test_element_size_outlier_is_named():
    m = beam()
    X = m.mesh.nodes.copy()
    corner = int(np.argmax(X.sum(axis=1)))  # the tip's top-left corner: moving it out inverts nothing
    X[corner] += [0.5, 0.0, 0.0]
    mesh = type(m.mesh)(X, m.mesh.elements)
    c = {c.name: c for c in check_model(_rebuilt(m, mesh=mesh))}
    assert c["element sizes"].status == "fail" and "outlier" in c["element sizes"].message
    assert c["fibre lengths"].status == "fail" and "group UL_L" in c["fibre lengths"].message


def test_no_fixed_nodes_or_one_line_of_them():
    m = beam()
    c = {c.name: c for c in check_model(_rebuilt(m, fixed_nodes=[]))}
    assert c["fixed nodes"].status == "fail"
    assert {c.name: c for c in check_model(_rebuilt(m, fixed_nodes=[]), allow_free=True)}["fixed nodes"].status == "warn"
    line = np.flatnonzero((np.abs(m.mesh.nodes[:, 0]) < 1e-12) & (np.abs(m.mesh.nodes[:, 2]) < 1e-12))
    c = {c.name: c for c in check_model(_rebuilt(m, fixed_nodes=line))}
    assert c["fixed nodes"].status == "fail" and "one line" in c["fixed nodes"].message


def test_disconnected_mesh_is_named():
    from hydrostat.fe.mesh import HexMesh, box

    a, b = box((0.01, 0.01, 0.01), (1, 1, 1)), box((0.01, 0.01, 0.01), (1, 1, 1), origin=(0.05, 0, 0))
    mesh = HexMesh(np.vstack([a.nodes, b.nodes]), np.vstack([a.elements, b.elements + a.n_nodes]))
    m = Model(mesh, fixed_nodes=np.arange(4))
    c = {c.name: c for c in check_model(m)}
    assert c["one connected piece"].status == "fail" and "2 pieces" in c["one connected piece"].message


def test_forces_warning_and_hard_bound():
    m = beam(longitudinal_force=4e4)  # 10 kN per quadrant: possible but odd
    c = {c.name: c for c in check_model(m)}
    assert c["maximum forces"].status == "warn"
    with pytest.warns(UserWarning, match="maximum forces"):
        require_plausible(m)
    with pytest.raises(ModelError, match="group UL_L has F_max = 5e\\+05 N"):
        require_plausible(beam(longitudinal_force=1e6))
