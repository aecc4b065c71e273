"""The built-in procedural tongue (problems/tongue.py): mesh, muscles, boundary, symmetry.

Axes as in the ArtiSynth tongue (SPEC §5): x posterior (tip at the smallest x),
left side at −y, z up. The expected names and forces are written out here, not
imported, so that a change in the module has to agree with SPEC §1/§4.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import cKDTree

from hydrostat.fe import element as hex8
from hydrostat.errors import MeshError, ModelError
from hydrostat.fe.mesh import HexMesh
from hydrostat.fe.step import Simulator
from problems import MODELS, get_model
from problems.tongue import tongue, tongue_mesh

BILATERAL = ["GGP", "GGM", "GGA", "STY", "GH", "MH", "HG", "VERT", "TRANS", "IL", "SL"]
GROUPS = [f"{b}_{s}" for b in BILATERAL for s in "LR"]
MAX_FORCE = {"GGA": 18, "GGM": 12, "GGP": 37, "STY": 24, "HG": 65, "VERT": 20,
             "TRANS": 50, "IL": 9, "SL": 19, "GH": 17.5, "MH": 39}
REFINED = (24, 14, 8)


@pytest.fixture(scope="module")
def model():
    return tongue()


@pytest.fixture(scope="module")
def refined():
    return tongue(resolution=REFINED)


def _grid_nodes(m) -> np.ndarray:
    """Nodes that belong to elements (all but the styloid insertions)."""
    return m.mesh.nodes[m.mesh.nodes_in_elements()]


def _mirror_map(X: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """perm[i] = the node at (x_i, −y_i, z_i); fails if some node has no partner within tol."""
    d, perm = cKDTree(X).query(X * [1.0, -1.0, 1.0])
    assert d.max() <= tol, f"node {int(d.argmax())} has no mirror partner within {tol} m (off by {d.max():.3g})"
    return perm


def _incidence(mesh: HexMesh) -> sp.csr_matrix:
    e = mesh.elements
    return sp.csr_matrix((np.ones(e.size), (e.ravel(), np.repeat(np.arange(len(e)), 8))),
                         shape=(mesh.n_nodes, len(e)))


def _check_geometry(m):
    """Valid hexes and a positive Jacobian at every Gauss point (the checks a refined grid must pass too)."""
    m.mesh.check()
    det = np.linalg.det(m.mesh.jacobians(hex8.gauss_points()[0]))
    assert (det > 0).all(), f"{int((det <= 0).sum())} Gauss points with det J ≤ 0"


# -- mesh ---------------------------------------------------------------------------------
def test_default_mesh_has_the_papers_size_and_a_tongues_proportions(model):
    assert 600 <= model.mesh.n_elements <= 1200
    X = _grid_nodes(model)
    length, width, height = np.ptp(X, axis=0)
    assert 0.065 <= length <= 0.075 and 0.050 <= width <= 0.065 and 0.045 <= height <= 0.060
    assert X[:, 0].min() == pytest.approx(0.057) and X[:, 2].min() == pytest.approx(0.058)


def test_landmarks_sit_where_the_artisynth_tongues_do(model):
    """Tip anterior-superior, jaw anterior-inferior, hyoid posterior-inferior, styloid outside
    (posterior, lateral, superior); centroids within 8 mm of the ArtiSynth ones (SPEC §5 frame)."""
    X = model.mesh.nodes
    c = {k: X[model.node_sets[k]].mean(axis=0) for k in ("tip", "jaw", "hyoid")}
    for k, ref in (("tip", (0.058, 0, 0.098)), ("jaw", (0.084, 0, 0.069)), ("hyoid", (0.115, 0, 0.062))):
        assert np.linalg.norm(c[k] - ref) < 0.008, (k, c[k])
    assert c["tip"][0] < c["jaw"][0] < c["hyoid"][0]
    assert c["tip"][2] > c["jaw"][2] > c["hyoid"][2]
    hi = _grid_nodes(model).max(axis=0)
    sty = X[model.node_sets["styloid"]]
    assert (sty[:, 0] > hi[0]).all() and (sty[:, 2] > hi[2]).all() and (np.abs(sty[:, 1]) > hi[1]).all()
    assert sty[0, 1] < 0 < sty[1, 1]


def test_every_element_is_valid_with_a_positive_jacobian_at_every_gauss_point(model):
    _check_geometry(model)
    flipped = HexMesh(model.mesh.nodes * [1.0, -1.0, 1.0], model.mesh.elements)  # mirror image: left-handed
    with pytest.raises(MeshError):
        flipped.check()


def test_the_mesh_is_exactly_mirror_symmetric(model):
    X = model.mesh.nodes
    perm = _mirror_map(X)
    assert (X[perm == np.arange(len(X)), 1] == 0.0).all()  # nodes on the septum lie exactly at y = 0
    assert np.array_equal(perm[perm], np.arange(len(X)))
    elements = {frozenset(e) for e in model.mesh.elements.tolist()}
    assert {frozenset(e) for e in perm[model.mesh.elements].tolist()} == elements
    for name in ("tip", "jaw", "hyoid", "styloid"):
        s = model.node_sets[name]
        assert set(perm[s].tolist()) == set(s.tolist()), name
    assert set(perm[model.fixed_nodes].tolist()) == set(model.fixed_nodes.tolist())


# -- muscles ------------------------------------------------------------------------------
def test_all_22_groups_exist_on_both_sides_with_the_spec_forces(model):
    groups = model.muscles.groups
    assert [g.name for g in groups] == GROUPS
    seg = model.muscles.segments(model.mesh)
    for gi, g in enumerate(groups):
        assert len(g.fascicles) > 0 and g.n_segments > 0 and len(g.elements) > 0, g.name
        assert g.max_force == pytest.approx(MAX_FORCE[g.name[:-2]] / 2), g.name
        mine = seg.group == gi
        assert (seg.max_force[mine] > 0).all(), f"{g.name} has segments without force"
        peaks = [seg.max_force[mine & (seg.fascicle == j)].max() for j in range(len(g.fascicles))]
        assert sum(peaks) == pytest.approx(g.max_force), g.name


def test_left_groups_lie_at_negative_y_and_right_groups_at_positive_y(model):
    X = model.mesh.nodes
    for g in model.muscles.groups:
        y = X[np.concatenate(g.fascicles), 1].mean()
        assert (y < -1e-3) if g.name.endswith("_L") else (y > 1e-3), (g.name, y)


def test_left_fascicles_are_the_mirror_images_of_the_right_ones(model):
    perm = _mirror_map(model.mesh.nodes)
    groups = {g.name: g for g in model.muscles.groups}
    for base in BILATERAL:
        left, right = groups[f"{base}_L"], groups[f"{base}_R"]
        assert len(left.fascicles) == len(right.fascicles), base
        for fl, fr in zip(left.fascicles, right.fascicles):
            assert np.array_equal(perm[fl], fr), base
        assert set(perm[model.mesh.elements[left.elements]].ravel()) == set(model.mesh.elements[right.elements].ravel())


def test_fibres_run_inside_the_mesh(model):
    """Fibre nodes belong to elements (the styloid insertions excepted, which are fixed
    and outside every element); each segment joins two nodes of one element, so its
    midpoint is inside the mesh; the styloid segments reach the styloid from the tongue."""
    mesh, styloid = model.mesh, set(model.node_sets["styloid"].tolist())
    assert styloid <= set(model.fixed_nodes.tolist())
    in_elements = mesh.nodes_in_elements()
    assert not in_elements[list(styloid)].any()
    inc = _incidence(mesh)
    seg = model.muscles.segments(mesh)
    for a, b in seg.nodes:
        if a in styloid or b in styloid:
            assert (a in styloid) != (b in styloid) and in_elements[a if b in styloid else b]
            continue
        assert in_elements[a] and in_elements[b]
        assert inc[a].multiply(inc[b]).nnz > 0, f"segment {a}–{b} does not lie in one element"
    sty = {g.name: g for g in model.muscles.groups if g.name.startswith("STY")}
    assert all(f[-1] in styloid for g in sty.values() for f in g.fascicles)


def test_fibres_are_anatomically_oriented(model):
    """Coarse anatomy: the genioglossus starts on the jaw attachment and its anterior part
    ends further forward than its posterior part; the superior longitudinal runs along x
    high up, the transverse along y, the vertical mostly along z, the hyoglossus starts on
    the hyoid attachment, the geniohyoid on the jaw."""
    X, groups = model.mesh.nodes, {g.name: g for g in model.muscles.groups}
    jaw, hyoid = set(model.node_sets["jaw"].tolist()), set(model.node_sets["hyoid"].tolist())

    def ends(name):
        return np.array([X[f[-1]] for f in groups[name].fascicles])

    for part in ("GGA_L", "GGM_L", "GGP_L", "GH_L"):
        assert all(f[0] in jaw for f in groups[part].fascicles), part
    assert ends("GGA_L")[:, 0].mean() < ends("GGM_L")[:, 0].mean() < ends("GGP_L")[:, 0].mean()
    assert all(f[0] in hyoid for f in groups["HG_L"].fascicles)

    def spread(name):
        pts = np.vstack([X[f[[0, -1]]] for f in groups[name].fascicles])
        d = np.abs(np.diff(pts.reshape(-1, 2, 3), axis=1)[:, 0]).mean(axis=0)
        return d / d.sum()

    assert spread("SL_L")[0] > 0.6 and spread("TRANS_L")[1] > 0.8 and spread("VERT_L")[2] > 0.5
    top = _grid_nodes(model)[:, 2].max()
    assert X[np.concatenate(groups["SL_L"].fascicles), 2].mean() > top - 0.015


# -- boundary, targets, exciters ----------------------------------------------------------
def test_attachments_are_fixed_and_the_tip_is_14_free_anterior_surface_nodes(model):
    sets, fixed = model.node_sets, set(model.fixed_nodes.tolist())
    assert len(sets["jaw"]) and len(sets["hyoid"]) and len(sets["styloid"]) == 2
    assert fixed == set(np.concatenate([sets["jaw"], sets["hyoid"], sets["styloid"]]).tolist())
    tip = sets["tip"]
    assert len(tip) == 14 and len(set(tip.tolist())) == 14
    assert set(tip.tolist()) <= set(model.mesh.surface_nodes().tolist())
    assert not set(tip.tolist()) & fixed
    X = _grid_nodes(model)
    x0, L = X[:, 0].min(), np.ptp(X[:, 0])
    assert (model.mesh.nodes[tip, 0] < x0 + 0.12 * L).all()
    assert (model.mesh.nodes[tip, 2] > X[:, 2].min() + 0.5 * np.ptp(X[:, 2])).all()


def test_the_mandible_holds_the_tongue_by_its_midline_origin_only(model):
    """The jaw attachment is the medial band of the genioglossus origin (the mental spines),
    under 2 cm wide, not the whole width of the attachment arc: the lateral arc is free."""
    X, jaw = model.mesh.nodes, model.node_sets["jaw"]
    width = np.ptp(_grid_nodes(model)[:, 1])
    assert 2 * np.abs(X[jaw, 1]).max() < min(0.02, 0.4 * width)
    assert (np.abs(X[jaw, 1]) < 1e-12).any()  # the septum's lower edge is held
    # the attachment arc (r = 0) continues laterally as free tissue
    _, grid = tongue_mesh()
    I, J = np.meshgrid(np.arange(grid.nx + 1), np.arange(grid.ny + 1), indexing="ij")
    arc = grid.node(I.ravel(), J.ravel(), 0)
    lateral = arc[np.abs(X[arc, 1]) > 0.5 * np.abs(X[arc, 1]).max()]
    assert len(lateral) and not set(lateral.tolist()) & set(model.fixed_nodes.tolist())


def test_the_blade_is_slender_and_the_tip_targets_a_compact_patch(model):
    """A tongue widest at the root that tapers along the oral blade (about 40 % of the full
    width 5 mm behind the tip, 70 % at 30 mm); the 14 target nodes lie within a few mm of
    each other, like a tip marker, so the tip's rotation in bending costs little error."""
    G = _grid_nodes(model)
    x0, width = G[:, 0].min(), np.ptp(G[:, 1])

    def width_at(d):
        near = np.abs(G[:, 0] - (x0 + d)) < 0.002
        return 2 * np.abs(G[near, 1]).max()

    assert width_at(0.005) < 0.5 * width and width_at(0.030) < 0.8 * width
    assert width_at(0.005) < width_at(0.010) < width_at(0.020) < width_at(0.030) < width
    tip = model.mesh.nodes[model.node_sets["tip"]]
    assert (np.ptp(tip, axis=0) < 0.009).all()
    assert np.sqrt(((tip - tip.mean(axis=0)) ** 2).sum(axis=1).mean()) < 0.004


def test_exciter_sets_are_named_and_ordered_as_in_the_paper(model):
    assert model.exciter_names == BILATERAL and model.name == "tongue_bilateral"
    for ex in model.muscles.exciters:
        assert ex.targets == ((f"{ex.name}_L", None), (f"{ex.name}_R", None))
    uni = tongue(exciters="unilateral")
    assert uni.exciter_names == GROUPS and uni.name == "tongue_unilateral"
    with pytest.raises(ModelError):
        tongue(exciters="both")


def test_resolution_and_size_are_arguments(model, refined):
    assert refined.mesh.n_elements == int(np.prod(REFINED)) > model.mesh.n_elements
    _check_geometry(refined)
    _mirror_map(refined.mesh.nodes)
    assert all(len(g.fascicles) for g in refined.muscles.groups)
    assert sum(len(g.fascicles) for g in refined.muscles.groups) > sum(len(g.fascicles) for g in model.muscles.groups)
    assert len(refined.node_sets["tip"]) == 14
    small = tongue(length=0.06, width=0.05, height=0.045)
    assert np.allclose(np.ptp(_grid_nodes(small), axis=0), [0.06, 0.05, 0.045])
    _check_geometry(small)
    for bad in ((16, 9, 6), (4, 10, 6), (16, 10)):
        with pytest.raises(ModelError):
            tongue(resolution=bad)


def test_tongue_is_a_registered_model():
    assert "tongue" in MODELS
    m = get_model("tongue", exciters="unilateral")
    assert m.name == "tongue_unilateral" and len(m.exciter_names) == 22
    with pytest.raises(ModelError, match="tongue"):
        get_model("tongu")


# -- dynamics -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def simulator(model):
    return Simulator(model)


def _run(sim, exciter: str, activation: float, steps: int):
    """Hold one exciter at ``activation`` from rest; return the state."""
    s = sim.with_settings()  # fresh state, same compiled discretisation
    a = np.zeros(s.m)
    a[s.model.exciter_names.index(exciter)] = activation
    for _ in range(steps):
        s.step(a)
    return s.state


def test_zero_activation_keeps_the_tongue_at_rest(simulator, model):
    s = simulator.with_settings()
    for _ in range(3):
        state = s.step()
    assert np.abs(state.x - model.mesh.nodes).max() < 1e-12
    assert np.abs(state.u).max() < 1e-10


@pytest.mark.parametrize("exciter,axis,sign", [
    ("GGP", 0, -1),   # posterior genioglossus protrudes: tip forward
    ("SL", 2, +1),    # superior longitudinal curls the tip up …
    ("SL", 0, +1),    # … and back
    ("STY", 0, +1),   # styloglossus retracts
])
def test_single_muscles_move_the_tip_the_anatomical_way(simulator, model, exciter, axis, sign):
    tip = model.node_sets["tip"]
    d = (_run(simulator, exciter, 0.2, 12).x[tip] - model.mesh.nodes[tip]).mean(axis=0)
    assert sign * d[axis] > 0.3 * np.linalg.norm(d) and np.linalg.norm(d) > 1e-3, (exciter, d)


def test_transverse_narrows_and_lengthens_the_tongue(simulator, model):
    x, X = _run(simulator, "TRANS", 0.2, 12).x, model.mesh.nodes
    free = model.free_nodes
    assert np.ptp(x[free, 1]) < np.ptp(X[free, 1]) - 5e-4
    assert np.ptp(x[free, 0]) > np.ptp(X[free, 0]) + 1e-3
