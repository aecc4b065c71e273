"""The ArtiSynth tongue importer (problems/artisynth.py, SPEC §5).

Tests marked ``artisynth`` read the real data from ``$HYDROSTAT_ARTISYNTH_DIR``:
they skip when it is unset and fail when it is set but the files are missing
or broken. The other tests use small synthetic files written to tmp_path.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from hydrostat.errors import HydrostatError, MeshError, ModelError
from hydrostat.fe.mesh import box
from problems.artisynth import (
    ENV_VAR,
    STYLOID_NODES,
    TIP_NODES,
    ArtisynthError,
    ArtisynthFormatError,
    load_artisynth,
    read_elements,
    read_exciter,
    read_fibres,
    read_groups,
    read_index_list,
    read_max_forces,
    read_nodes,
)

FILES = ("tongue.node", "tongue.elem", "CreateMuscles.mac", "Fibers.mac", "MuscleMaxForce.txt",
         "jawAttachments.txt", "hyoidAttachments.txt", "exciters/SL_L.art", "exciters/SL_R.art")

GROUP_ELEMENTS = {
    "GGP_L": 49, "GGP_R": 49, "GGM_L": 11, "GGM_R": 11, "GGA_L": 14, "GGA_R": 14,
    "STY_L": 16, "STY_R": 16, "GH_L": 12, "GH_R": 12, "MH_L": 24, "MH_R": 24,
    "HG_L": 20, "HG_R": 20, "VERT_L": 94, "VERT_R": 94, "TRANS_L": 132, "TRANS_R": 132,
    "IL_L": 14, "IL_R": 14, "SL": 102,
}
MAX_FORCE = {"GGA": 18, "GGM": 12, "GGP": 37, "STY": 24, "HG": 65, "VERT": 20,
             "TRANS": 50, "IL": 9, "SL": 19, "GH": 17.5, "MH": 39}
BILATERAL = ["GGP", "GGM", "GGA", "STY", "GH", "MH", "HG", "VERT", "TRANS", "IL", "SL"]
UNILATERAL = [f"{b}_{s}" for b in BILATERAL for s in "LR"]


def _base(name: str) -> str:
    return name[:-2] if name.endswith(("_L", "_R")) else name


# -- real data ------------------------------------------------------------------
@pytest.fixture(scope="module")
def bilateral(data_dir):
    return load_artisynth(data_dir, "bilateral")


@pytest.fixture(scope="module")
def unilateral(data_dir):
    return load_artisynth(data_dir, "unilateral")


@pytest.mark.artisynth
def test_data_files_present(data_dir):
    missing = [f for f in FILES if not (data_dir / f).is_file()]
    assert not missing, f"{ENV_VAR}={data_dir} lacks {missing}"


@pytest.mark.artisynth
def test_counts(bilateral):
    m = bilateral
    assert m.mesh.n_nodes == 946 + 2 and m.mesh.n_elements == 740
    assert [g.name for g in m.muscles.groups] == list(GROUP_ELEMENTS)
    assert sum(len(g.fascicles) for g in m.muscles.groups) == 308
    assert len(m.muscles.segments(m.mesh)) == 1574
    assert len(m.node_sets["jaw"]) == 59 and len(m.node_sets["hyoid"]) == 56
    expected_fixed = np.union1d(np.union1d(m.node_sets["jaw"], m.node_sets["hyoid"]), [946, 947])
    np.testing.assert_array_equal(m.fixed_nodes, expected_fixed)
    assert len(m.fixed_nodes) == 59 + 56 + 2  # jaw and hyoid are disjoint
    assert m.n_dof == 2493  # the paper's DOF count (SPEC §4)


@pytest.mark.artisynth
def test_group_element_counts(bilateral):
    got = {g.name: len(g.elements) for g in bilateral.muscles.groups}
    assert got == GROUP_ELEMENTS


@pytest.mark.artisynth
def test_mesh_checks_and_labels(bilateral):
    mesh = bilateral.mesh
    mesh.check()
    assert (mesh.element_volumes() > 0).all()
    np.testing.assert_array_equal(mesh.node_labels[:946], np.arange(1, 947))
    assert mesh.node_labels[946] == 4042 and mesh.node_labels[947] == 4037
    np.testing.assert_allclose(mesh.nodes[946], STYLOID_NODES[4042])
    np.testing.assert_allclose(mesh.nodes[947], (0.14984029, -0.035891287, 0.125))
    assert not mesh.nodes_in_elements()[946:].any() and mesh.nodes_in_elements()[:946].all()


@pytest.mark.artisynth
def test_styloid_nodes_used_by_their_side(bilateral):
    sty = {g.name: np.concatenate(g.fascicles) for g in bilateral.muscles.groups}
    assert 946 in sty["STY_R"] and 946 not in sty["STY_L"]
    assert 947 in sty["STY_L"] and 947 not in sty["STY_R"]
    others = np.concatenate([v for k, v in sty.items() if not k.startswith("STY")])
    assert not np.isin([946, 947], others).any()


@pytest.mark.artisynth
def test_max_forces_half_per_side(bilateral):
    m = bilateral
    seg = m.muscles.segments(m.mesh)
    assert (seg.max_force > 0).all()
    per_base: dict[str, float] = {}
    for gi, g in enumerate(m.muscles.groups):
        sel = seg.group == gi
        peak = np.zeros(len(g.fascicles))
        np.maximum.at(peak, seg.fascicle[sel], seg.max_force[sel])
        share = 1 if g.name == "SL" else 2
        assert peak.sum() == pytest.approx(MAX_FORCE[_base(g.name)] / share, rel=1e-12), g.name
        per_base[_base(g.name)] = per_base.get(_base(g.name), 0.0) + peak.sum()
    assert per_base == pytest.approx(MAX_FORCE, rel=1e-12)


@pytest.mark.artisynth
def test_left_groups_lie_at_negative_y(bilateral):
    X = bilateral.mesh.nodes
    for g in bilateral.muscles.groups:
        y = X[np.unique(bilateral.mesh.elements[g.elements])][:, 1].mean()
        yf = X[np.unique(np.concatenate(g.fascicles))][:, 1].mean()
        if g.name.endswith("_L"):
            assert y < 0 and yf < 0, g.name
        elif g.name.endswith("_R"):
            assert y > 0 and yf > 0, g.name
        else:
            assert abs(y) < 1e-3, g.name


@pytest.mark.artisynth
def test_bilateral_exciters(bilateral):
    m = bilateral
    assert m.exciter_names == BILATERAL
    for ex in m.muscles.exciters:
        want = [ex.name] if ex.name == "SL" else [f"{ex.name}_L", f"{ex.name}_R"]
        assert [g for g, _ in ex.targets] == want and all(f is None for _, f in ex.targets)
    E = m.muscles.excitation_matrix(m.muscles.segments(m.mesh))
    np.testing.assert_array_equal(np.asarray(E.sum(axis=1)).ravel(), 1.0)


@pytest.mark.artisynth
def test_unilateral_exciters_split_sl(unilateral):
    m = unilateral
    assert m.exciter_names == UNILATERAL
    ex = {e.name: e for e in m.muscles.exciters}
    (gl, left), = ex["SL_L"].targets
    (gr, right), = ex["SL_R"].targets
    assert gl == gr == "SL"
    assert left == tuple(range(12)) and right == tuple(range(10, 22))  # midline fascicles 10, 11 in both
    sl = m.muscles.group("SL")
    X = m.mesh.nodes
    y = [X[f][:, 1].mean() for f in sl.fascicles]
    assert all(y[j] < 0 for j in range(10)) and all(y[j] > 0 for j in range(12, 22))
    assert all(abs(y[j]) < 1e-9 for j in (10, 11))
    seg = m.muscles.segments(m.mesh)
    E = m.muscles.excitation_matrix(seg)
    assert E.shape == (1574, 22) and (np.asarray(E.sum(axis=1)).ravel() >= 1).all()


@pytest.mark.artisynth
def test_exciter_file_targets_are_sl_segments(data_dir, bilateral):
    sizes = [g.n_segments for g in bilateral.muscles.groups]
    name, t = read_exciter(data_dir / "exciters" / "SL_L.art", segments_per_bundle=sizes)
    assert name == "SL_L" and t.shape == (108, 2) and (t[:, 0] == 20).all()
    assert sizes[20] == 198


@pytest.mark.artisynth
def test_node_sets(bilateral):
    np.testing.assert_array_equal(bilateral.node_sets["tip"], TIP_NODES)
    np.testing.assert_array_equal(
        bilateral.node_sets["tip"], [338, 339, 340, 341, 919, 359, 926, 361, 751, 752, 753, 754, 772, 774]
    )
    assert set(bilateral.node_sets) >= {"tip", "jaw", "hyoid"}
    assert not np.isin(bilateral.node_sets["tip"], bilateral.fixed_nodes).any()


@pytest.fixture(scope="module")
def refined(data_dir):
    return load_artisynth(data_dir, "unilateral", refine=1)


@pytest.mark.artisynth
def test_refined_tongue(unilateral, refined):
    """refine=1: every hex split into 8 with volume and mass kept, the attachments refined with the mesh,
    a node inserted in every fibre segment that lies in a hex, the tip targets and exciters unchanged."""
    from hydrostat.fe.assembly import Discretisation
    from hydrostat.fe.mesh import refine_with_sources

    c, f = unilateral, refined
    assert f.name == c.name + "_refined1" and f.source["refine"] == 1
    assert f.mesh.n_elements == 8 * 740 and np.array_equal(f.mesh.nodes[:948], c.mesh.nodes)
    V0 = c.mesh.element_volumes().sum()
    assert abs(f.mesh.element_volumes().sum() - V0) <= 1e-12 * V0
    m0, m1 = Discretisation(c).nodal_mass.sum(), Discretisation(f).nodal_mass.sum()
    assert abs(m1 - m0) <= 1e-12 * m0
    # fixed: the coarse fixed nodes and exactly the new nodes all of whose sources are fixed
    _, _, sources = refine_with_sources(c.mesh)
    is_fixed = np.zeros(c.mesh.n_nodes + 1, dtype=bool)
    is_fixed[c.fixed_nodes] = is_fixed[-1] = True
    boundary = np.flatnonzero(is_fixed[sources].all(axis=1)[948:]) + 948
    assert len(boundary) > 0
    np.testing.assert_array_equal(f.fixed_nodes, np.union1d(c.fixed_nodes, boundary))
    for name in ("jaw", "hyoid"):
        assert np.isin(c.node_sets[name], f.node_sets[name]).all() and len(f.node_sets[name]) > len(c.node_sets[name])
        assert np.isin(f.node_sets[name], f.fixed_nodes).all()
    np.testing.assert_array_equal(f.node_sets["tip"], TIP_NODES)
    np.testing.assert_array_equal(f.node_sets["styloid"], [946, 947])
    assert f.exciter_names == c.exciter_names
    for g0, g1 in zip(c.muscles.groups, f.muscles.groups):
        assert len(g1.elements) == 8 * len(g0.elements) and len(g1.fascicles) == len(g0.fascicles)
        for f0, f1 in zip(g0.fascicles, g1.fascicles):
            assert np.array_equal(f1[np.isin(f1, f0)], f0)  # the old chain, in order, with nodes inserted
    segments = f.muscles.segments(f.mesh)
    assert len(segments) == 1574 + 1552  # 1502 edges, 40 face and 10 body diagonals split; 22 segments kept
    for gi, g in enumerate(f.muscles.groups):  # SPEC §1: Σ over fascicles of the largest segment force = F_max
        peak = [segments.max_force[(segments.group == gi) & (segments.fascicle == j)].max()
                for j in range(len(g.fascicles))]
        assert sum(peak) == pytest.approx(g.max_force, rel=1e-12)


@pytest.mark.artisynth
def test_refined_spec_rebuilds_the_refined_tongue(refined):
    """The spec a run records (``model.source["spec"]``) names the refinement, so a replay gets the same mesh."""
    from hydrostat.output.provenance import model_hash
    from problems import get_model_with_exciters

    spec = refined.source["spec"]
    assert spec.endswith("?refine=1")
    again = get_model_with_exciters(spec, "unilateral")
    assert again.name == refined.name and again.source["spec"] == spec
    assert model_hash(again) == model_hash(refined)
    with pytest.raises(ModelError, match="refine=1.*refine=2"):
        get_model_with_exciters(spec, "unilateral", refine=2)


def test_spec_options_are_parsed_and_checked():
    from problems import split_spec

    assert split_spec("artisynth:/data/tongue?refine=2") == ("artisynth:/data/tongue", {"refine": 2})
    assert split_spec("artisynth") == ("artisynth", {})
    for bad in ("artisynth?refin=1", "artisynth?refine", "artisynth?refine=one"):
        with pytest.raises(ModelError, match="model spec"):
            split_spec(bad)


@pytest.mark.artisynth
def test_refined_tongue_rest_is_static(refined):
    from hydrostat.fe.step import Simulator

    s = Simulator(refined).step()
    assert np.abs(s.u).max() <= 1e-12


@pytest.mark.artisynth
def test_load_from_env_var(data_dir, monkeypatch):
    monkeypatch.setenv(ENV_VAR, str(data_dir))
    assert load_artisynth().mesh.n_elements == 740


@pytest.mark.artisynth
def test_plain_parsers(data_dir):
    ids, xyz = read_nodes(data_dir / "tongue.node")
    assert ids.shape == (946,) and xyz.shape == (946, 3)
    eids, conn, attrs = read_elements(data_dir / "tongue.elem", node_ids=ids)
    assert eids.shape == (740,) and conn.shape == (740, 8) and attrs.shape == (740, 5)
    groups = read_groups(data_dir / "CreateMuscles.mac", element_ids=eids)
    assert {k: len(v) for k, v in groups.items()} == GROUP_ELEMENTS
    fibres = read_fibres(data_dir / "Fibers.mac")
    assert len(fibres) == 21 and sum(len(f) for f in fibres) == 308
    assert sum(len(c) - 1 for f in fibres for c in f) == 1574
    assert read_max_forces(data_dir / "MuscleMaxForce.txt", groups=groups) == MAX_FORCE
    assert len(read_index_list(data_dir / "jawAttachments.txt", n_nodes=948)) == 59


# -- corrupted copies of the real data --------------------------------------------
def _copy(src: Path, dst: Path) -> Path:
    """A writable copy of the data directory (the shared copy is read-only)."""
    for f in FILES:
        (dst / f).parent.mkdir(parents=True, exist_ok=True)
        (dst / f).write_bytes((src / f).read_bytes())
    return dst


def _edit(path: Path, pattern: bytes, new: bytes) -> int:
    """Replace the first line matching ``pattern`` (regex) by ``new``; return its 1-based number."""
    lines = path.read_bytes().split(b"\n")
    n = next(i for i, ln in enumerate(lines) if re.match(pattern, ln))
    lines[n] = new + (b"\r" if lines[n].endswith(b"\r") else b"")
    path.write_bytes(b"\n".join(lines))
    return n + 1


@pytest.mark.artisynth
def test_truncated_node_line(data_dir, tmp_path):
    d = _copy(data_dir, tmp_path)
    line = _edit(d / "tongue.node", rb"\s*17\s", b"17     0.1134")
    assert line == 17
    with pytest.raises(ArtisynthFormatError, match=r"^tongue\.node line 17: expected 'id x y z'"):
        load_artisynth(d)


@pytest.mark.artisynth
def test_element_naming_missing_node(data_dir, tmp_path):
    d = _copy(data_dir, tmp_path)
    line = _edit(d / "tongue.elem", rb"(\s*\d+){13}\s+5\s*$", b"9999 9 8 10 170 171 168 169 1 1 1 1 0 5")
    with pytest.raises(ArtisynthFormatError, match=rf"^tongue\.elem line {line}: element 5 names node id 9999"):
        load_artisynth(d)


@pytest.mark.artisynth
def test_unknown_group_name(data_dir, tmp_path):
    d = _copy(data_dir, tmp_path)
    _edit(d / "CreateMuscles.mac", rb"CM,SL,ELEM", b"CM,SLX,ELEM")
    name_line = _edit(d / "CreateMuscles.mac", rb"muscleName\(21\)", b"muscleName(21)= 'SL'")
    with pytest.raises(ArtisynthFormatError, match=rf"^CreateMuscles\.mac line {name_line}: muscle SL has no CM"):
        load_artisynth(d)
    d1 = _copy(data_dir, tmp_path / "a")
    _edit(d1 / "CreateMuscles.mac", rb"CM,GGP_L,ELEM", b"CM,GGX_L,ELEM")
    line = _edit(d1 / "CreateMuscles.mac", rb"CMGRP,GGP,", b"CMGRP,GGP,GGP_L,GGP_R")
    with pytest.raises(ArtisynthFormatError, match=rf"^CreateMuscles\.mac line {line}: CMGRP names unknown component GGP_L"):
        load_artisynth(d1)
    d2 = _copy(data_dir, tmp_path / "b")
    line = _edit(d2 / "MuscleMaxForce.txt", rb"GGM ", b"GGX 12")
    with pytest.raises(ArtisynthFormatError, match=rf"^MuscleMaxForce\.txt line {line}: unknown muscle group GGX"):
        load_artisynth(d2)
    d3 = _copy(data_dir, tmp_path / "c")
    line = _edit(d3 / "CreateMuscles.mac", rb"CMGRP,GH,", b"CMGRP,GH,GH_L,GH_X")
    with pytest.raises(ArtisynthFormatError, match=rf"^CreateMuscles\.mac line {line}: CMGRP names unknown component GH_X"):
        load_artisynth(d3)


@pytest.mark.artisynth
def test_fibre_through_missing_node(data_dir, tmp_path):
    d = _copy(data_dir, tmp_path)
    line = _edit(d / "Fibers.mac", rb"FIBER\(3,2,5\)=", b"FIBER(3,2,5)=99999")
    with pytest.raises(ArtisynthFormatError, match=rf"^Fibers\.mac line {line}: fibre 2 of muscle 5 passes through node id 99999"):
        load_artisynth(d)


@pytest.mark.artisynth
def test_element_selecting_missing_element(data_dir, tmp_path):
    d = _copy(data_dir, tmp_path)
    line = _edit(d / "CreateMuscles.mac", rb"ESEL,A,ELEM,,20\r?$", b"ESEL,A,ELEM,,741")
    with pytest.raises(ArtisynthFormatError, match=rf"^CreateMuscles\.mac line {line}: element id 741 is not defined"):
        load_artisynth(d)


@pytest.mark.artisynth
def test_missing_file_fails(data_dir, tmp_path):
    d = _copy(data_dir, tmp_path)
    (d / "Fibers.mac").unlink()
    with pytest.raises(ArtisynthError, match="Fibers.mac"):
        load_artisynth(d)


# -- no data needed ------------------------------------------------------------------
def test_unset_env_var_is_named(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    with pytest.raises(ModelError, match=ENV_VAR):
        load_artisynth()


def test_missing_directory(tmp_path):
    with pytest.raises(ArtisynthError, match="does not exist"):
        load_artisynth(tmp_path / "nowhere")


def test_bad_exciter_set(tmp_path):
    with pytest.raises(ModelError, match="bilateral"):
        load_artisynth(tmp_path, exciters="both")


# a small synthetic data set: a 2×2×1 box, groups M_L (−y), M_R (+y), SL (all)
CRLF = b"\r\n"


def _synthetic_texts() -> dict[str, bytes]:
    mesh = box((0.02, 0.02, 0.01), (2, 2, 1), origin=(0.0, -0.01, 0.0))
    node = b"".join(b"%d %.6f %.6f %.6f\n" % (i + 1, *x) for i, x in enumerate(mesh.nodes))
    elem = b"".join(b"%s 1 1 1 1 0 %d\n" % (b" ".join(b"%d" % (n + 1) for n in e), k + 1)
                    for k, e in enumerate(mesh.elements))
    groups = CRLF.join([
        b"! CreateMuscles: g\xe9nioglosse (Latin-1)", b"nb_muscles = 3", b"",
        b"*DIM, muscleName, CHAR, nb_muscles",
        b"muscleName(1) = 'M_L'", b"muscleName(2)= 'M_R'", b"muscleName(3) = 'SL'   ! sup\xe9rieur",
        b"ESEL,S,ELEM,,1,2", b"CM,M_L,ELEM ", b"ESEL,S,ELEM,,3", b"ESEL,A,ELEM,,4", b"CM,M_R,ELEM",
        b"ESEL,S,ELEM,,1,4,1", b"CM,SL,ELEM", b"CMGRP,M,M_L,M_R", b"ESEL,NONE", b"CM,NEW_TISSUE,ELEM\t! no flap",
    ])
    fib = {1: [[1, 2, 3], [10, 11, 12], [4, 4037]], 2: [[7, 8, 9], [16, 17, 18], [6, 4042]],
           3: [[10, 11, 12], [13, 14, 15], [16, 17, 18]]}
    lines = [b"! Fibers: d\xe9finition", b"/NOPR", b"nb_max_fibres = 3\t! max", b"nb_max_noeuds = 3",
             b"nb_muscles = 3", b"*DIM,FIBER,,nb_max_noeuds,nb_max_fibres,nb_muscles"]
    lines += [b"FIBER(%d,%d,%d)=%d" % (k + 1, j + 1, i, n) for i, fs in fib.items()
              for j, f in enumerate(fs) for k, n in enumerate(f)]
    lines += [b"*DIM,NB_NODES_FIBER,,nb_max_fibres,nb_muscles"]
    lines += [b"NB_NODES_FIBER(%d,%d)=%d" % (j + 1, i, len(f)) for i, fs in fib.items() for j, f in enumerate(fs)]
    lines += [b"*DIM,NB_FIBERS,,nb_muscles"] + [b"NB_FIBERS(%d)=%d" % (i, len(fs)) for i, fs in fib.items()]
    art = (b'artisynth.core.mechmodels.MuscleExciter\n[ targets=[\n%s\n  ]\n  name="%s"\n]\n')
    return {
        "tongue.node": node, "tongue.elem": elem, "CreateMuscles.mac": groups, "Fibers.mac": CRLF.join(lines),
        "MuscleMaxForce.txt": b"M 10\nSL 3\n", "jawAttachments.txt": b"0 1 2 ",
        "hyoidAttachments.txt": b"6\n7\n8\n",
        "exciters/SL_L.art": art % (b"\n".join(b"    b/2/f/%d" % s for s in (0, 1, 2, 3)), b"SL_L"),
        "exciters/SL_R.art": art % (b"\n".join(b"    b/2/f/%d" % s for s in (2, 3, 4, 5)), b"SL_R"),
    }


SYNTH = _synthetic_texts()


def _write(d: Path, texts: dict[str, bytes]) -> Path:
    for name, data in texts.items():
        (d / name).parent.mkdir(parents=True, exist_ok=True)
        (d / name).write_bytes(data)
    return d


def test_synthetic_model(tmp_path):
    d = _write(tmp_path, SYNTH)
    m = load_artisynth(d, "unilateral", tip_nodes=[2, 5])
    assert m.mesh.n_nodes == 18 + 2 and m.mesh.n_elements == 4
    assert [g.name for g in m.muscles.groups] == ["M_L", "M_R", "SL"]
    assert [len(g.elements) for g in m.muscles.groups] == [2, 2, 4]
    assert m.exciter_names == ["M_L", "M_R", "SL_L", "SL_R"]
    ex = {e.name: e for e in m.muscles.exciters}
    assert ex["SL_L"].targets == (("SL", (0, 1)),) and ex["SL_R"].targets == (("SL", (1, 2)),)
    assert [g.max_force for g in m.muscles.groups] == [5.0, 5.0, 3.0]
    assert m.muscles.group("M_L").fascicles[2].tolist() == [3, 19]  # 4037 → index 19 (−y)
    assert m.muscles.group("M_R").fascicles[2].tolist() == [5, 18]  # 4042 → index 18 (+y)
    np.testing.assert_array_equal(m.fixed_nodes, [0, 1, 2, 6, 7, 8, 18, 19])
    assert load_artisynth(d, tip_nodes=[2]).exciter_names == ["M", "SL"]


def test_synthetic_tolerates_crlf_latin1_comments(tmp_path):
    p = tmp_path / "tongue.node"
    p.write_bytes(b"\r\n! a comment \xb0\r\n\r\n1 0 0 0 ! trailing\r\n2 1e-3 -2.5E-3 .5\r\n\r\n")
    ids, xyz = read_nodes(p)
    assert ids.tolist() == [1, 2] and np.allclose(xyz[1], [1e-3, -2.5e-3, 0.5])


@pytest.mark.parametrize("name, find, new, message", [
    ("tongue.node", rb"3 ", b"3 0.01 0.0", r"expected 'id x y z'"),
    ("tongue.node", rb"3 ", b"2 0.01 0.0 0.0", r"duplicate node id 2 \(first on line 2\)"),
    ("tongue.node", rb"3 ", b"3 0.01 nan 0.0", r"coordinate must be a number"),
    ("tongue.elem", rb"1 2 ", b"1 4 5 2 10 13 14 11 1 1 1 1 0 1", None),
    ("tongue.elem", rb"2 3 ", b"2 3 6 5 11 12 15 99 1 1 1 1 0 2", r"element 2 names node id 99"),
    ("tongue.elem", rb"2 3 ", b"2 3 6 5 11 12 15 14 1 1 1 1 0 1", r"duplicate element id 1"),
    ("tongue.elem", rb"2 3 ", b"2 3 6 6 11 12 15 14 1 1 1 1 0 2", r"repeats a node"),
    ("CreateMuscles.mac", rb"ESEL,S,ELEM,,3", b"ESEL,S,ELEM,,30", r"element id 30 is not defined"),
    ("CreateMuscles.mac", rb"ESEL,S,ELEM,,3", b"ESEL,Q,ELEM,,3", r"unsupported ESEL type"),
    ("CreateMuscles.mac", rb"muscleName\(2\)", b"muscleName(2) = 'M_L'", r"duplicate muscle name M_L"),
    ("CreateMuscles.mac", rb"muscleName\(2\)", b"muscleName(4) = 'M_R'", r"muscleName\(4\) exceeds the size"),
    ("CreateMuscles.mac", rb"ESEL,A", b"ESEL,A,ELEM,,4 = 5", r"not an ANSYS command or assignment"),
    ("Fibers.mac", rb"FIBER\(2,1,2\)", b"FIBER(2,1,2)=77", r"fibre 1 of muscle 2 passes through node id 77"),
    ("Fibers.mac", rb"FIBER\(2,1,2\)", b"FIBER(2,1,2)=7", r"repeats node id 7"),
    ("Fibers.mac", rb"FIBER\(2,1,2\)", b"FIBER(1,1,2)=7", r"duplicate entry FIBER\(1,1,2\) \(first on line 15\)"),
    ("Fibers.mac", rb"NB_NODES_FIBER\(1,1\)", b"NB_NODES_FIBER(1,1)=1", r"NB_NODES_FIBER\(1,1\) must be an integer ≥ 2"),
    ("Fibers.mac", rb"NB_FIBERS\(3\)", b"NB_FIBERS(3)=4", r"NB_NODES_FIBER\(4,3\) is never assigned"),
    ("Fibers.mac", rb"NB_FIBERS\(3\)", b"NB_FIBERS(4)=3", r"NB_FIBERS\(4\) exceeds the size"),
    ("MuscleMaxForce.txt", rb"SL", b"SL 3 4", r"expected 'NAME force'"),
    ("MuscleMaxForce.txt", rb"SL", b"M 3", r"duplicate entry M"),
    ("hyoidAttachments.txt", rb"7", b"7 x", r"node index must be an integer"),
    ("hyoidAttachments.txt", rb"7", b"6", r"duplicate node index 6 \(first on line 1\)"),
    ("exciters/SL_L.art", rb"\s*b/2/f/1", b"    b/2/f/9", r"target b/2/f/9 does not exist"),
    ("exciters/SL_L.art", rb"\s*b/2/f/1", b"    b/2/g/1", r"expected a target"),
])
def test_synthetic_errors_name_file_and_line(tmp_path, name, find, new, message):
    d = _write(tmp_path, SYNTH)
    line = _edit(d / name, find, new)
    base = re.escape(Path(name).name)
    if message is None:  # well-formed but inverted element: the mesh check refuses it
        with pytest.raises(MeshError, match="inverted"):
            load_artisynth(d, "unilateral", tip_nodes=[2])
        return
    with pytest.raises(ArtisynthFormatError, match=rf"^{base} line {line}: .*({message})") as info:
        load_artisynth(d, "unilateral", tip_nodes=[2])
    assert info.value.file == Path(name).name and info.value.line == line


@pytest.mark.parametrize("cm, at, message", [
    (b"CM,SL", rb"muscleName\(3\)", "muscle SL has no CM component"),
    (b"CM,M_R", rb"CMGRP", "CMGRP names unknown component M_R"),
])
def test_synthetic_unknown_group_name(tmp_path, cm, at, message):
    d = _write(tmp_path, SYNTH)
    _edit(d / "CreateMuscles.mac", re.escape(cm), cm + b"X,ELEM")
    line = _edit(d / "CreateMuscles.mac", at, next(ln for ln in SYNTH["CreateMuscles.mac"].split(CRLF) if re.match(at, ln)))
    with pytest.raises(ArtisynthFormatError, match=rf"^CreateMuscles\.mac line {line}: {message}"):
        load_artisynth(d, tip_nodes=[2])


def test_fibre_entry_beyond_counts(tmp_path):
    d = _write(tmp_path, SYNTH)
    _edit(d / "Fibers.mac", rb"NB_NODES_FIBER\(1,1\)", b"NB_NODES_FIBER(1,1)=2")
    line = SYNTH["Fibers.mac"].split(b"\n").index(b"FIBER(3,1,1)=3\r") + 1
    with pytest.raises(ArtisynthFormatError, match=rf"^Fibers\.mac line {line}: FIBER\(3,1,1\) beyond"):
        read_fibres(d / "Fibers.mac")


def test_exciter_of_part_of_a_fascicle(tmp_path):
    d = _write(tmp_path, SYNTH)
    _edit(d / "exciters/SL_R.art", rb"\s*b/2/f/2", b"    b/2/f/1")
    with pytest.raises(ArtisynthError, match=r"SL_R\.art: covers only part of fascicle 0 of SL"):
        load_artisynth(d, "unilateral", tip_nodes=[2])


def test_format_error_pickles():
    import pickle

    e = pickle.loads(pickle.dumps(ArtisynthFormatError("a/b.mac", 3, "bad")))
    assert str(e) == "b.mac line 3: bad" and e.line == 3


# -- property test: random corruptions never escape as other exceptions ------------------
PARSERS = {
    "tongue.node": lambda p: read_nodes(p),
    "tongue.elem": lambda p: read_elements(p, node_ids=range(1, 19)),
    "CreateMuscles.mac": lambda p: read_groups(p, element_ids=range(1, 5)),
    "Fibers.mac": lambda p: read_fibres(p, node_ids=[*range(1, 19), 4037, 4042]),
    "MuscleMaxForce.txt": lambda p: read_max_forces(p, groups=["M_L", "M_R", "SL"]),
    "jawAttachments.txt": lambda p: read_index_list(p, n_nodes=20),
    "exciters/SL_L.art": lambda p: read_exciter(p, segments_per_bundle=[5, 5, 6]),
}
_SEP = rb"([\s,=()\[\]/']+)"
GARBAGE = st.one_of(
    st.sampled_from([b"", b"x", b"nan", b"inf", b"1e999", b"-1", b"0", b"99999999999999999999", b"1.5",
                     b"\xe9", b"'", b"!", b"(", b"]", b"=", b",", b"\x85", b"\r", b"b/2/f/"]),
    st.binary(max_size=6),
)


@st.composite
def corrupted(draw):
    name = draw(st.sampled_from(sorted(PARSERS)))
    lines = SYNTH[name].split(b"\n")
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["drop", "replace", "truncate", "insert", "duplicate"]))
        parts = re.split(_SEP, lines[i])
        words = [k for k, w in enumerate(parts) if k % 2 == 0 and w]
        if op == "drop" and words:
            parts[draw(st.sampled_from(words))] = b""
            lines[i] = b"".join(parts)
        elif op == "replace" and words:
            numbers = [k for k in words if re.fullmatch(rb"[0-9.eE+-]+", parts[k])] or words
            parts[draw(st.sampled_from(numbers))] = draw(GARBAGE)
            lines[i] = b"".join(parts)
        elif op == "truncate":
            lines[i] = lines[i][: draw(st.integers(0, max(len(lines[i]) - 1, 0)))]
        elif op == "insert":
            lines.insert(i, draw(st.one_of(GARBAGE, st.binary(max_size=20))))
        else:
            lines.insert(i, lines[i])
    return name, b"\n".join(lines)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(corrupted())
def test_parsers_raise_only_format_errors(tmp_path, case):
    name, data = case
    path = tmp_path / Path(name).name
    path.write_bytes(data)
    try:
        PARSERS[name](path)
    except ArtisynthFormatError as exc:
        assert str(exc).startswith(path.name)
        if exc.line is not None:
            assert str(exc).startswith(f"{path.name} line {exc.line}: ")
            assert 1 <= exc.line <= data.count(b"\n") + 1


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(corrupted())
def test_loader_raises_only_hydrostat_errors(tmp_path, case):
    name, data = case
    d = _write(tmp_path, {**SYNTH, name: data})
    try:
        load_artisynth(d, "unilateral", tip_nodes=[2])
    except HydrostatError:
        pass
