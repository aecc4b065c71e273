"""Cook's-membrane-like bending of a nearly incompressible panel (κ = 10⁴ μ, ν ≈ 0.49995).

Panel corners (0, 0), (48, 44), (48, 60), (0, 44) mm, 10 mm thick, clamped at
x = 0, sheared upwards at x = 48. One pressure per hex (mean dilatation)
converges; the pure displacement hex (bulk energy at every Gauss point)
locks: 2.4× too stiff on the 2×2 mesh and 3.5× on 16×16.
"""
import numpy as np
import pytest

from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.kernels import Incompressibility
from hydrostat.fe.materials import NeoHookean
from hydrostat.fe.mesh import HexMesh, box
from hydrostat.fe.model import Model
from hydrostat.fe.static import solve_static

MU = 2074.0


def _cook_tip(n, formulation):
    unit = box((1, 1, 1), (n, n, 1))
    s, t, z = unit.nodes.T
    X = np.column_stack([48 * s, 44 * s + t * (44 - 28 * s), 10 * z]) * 1e-3
    mesh = HexMesh(X, unit.elements)
    fixed = np.flatnonzero(s < 1e-12)
    model = Model(mesh, material=NeoHookean(c10=MU / 2),
                  incompressibility=Incompressibility(hard=False, bulk_modulus=10000 * MU, formulation=formulation),
                  fixed_nodes=fixed)
    d = Discretisation(model)
    right = np.flatnonzero(s > 1 - 1e-12)
    f = np.zeros((mesh.n_nodes, 3))
    f[right, 1] = 1e-4 / len(right)  # 0.1 mN shear: the linear regime
    res = solve_static(d, f_ext=f.ravel())
    corner = np.flatnonzero((s > 1 - 1e-12) & (t > 1 - 1e-12))
    return (res.x[corner, 1] - X[corner, 1]).mean()


@pytest.fixture(scope="module")
def tips():
    levels = [2, 4, 8, 16]
    return levels, {f: [_cook_tip(n, f) for n in levels] for f in ("mixed", "displacement")}


def test_mixed_converges_at_a_rate(tips):
    levels, t = tips
    u = np.array(t["mixed"])
    diffs = np.abs(np.diff(u))
    assert (diffs[1:] < diffs[:-1]).all()
    rate = -np.polyfit(np.log(levels[1:]), np.log(diffs), 1)[0]
    assert rate > 1.0  # successive changes shrink at least linearly in the element size


def test_displacement_elements_lock(tips):
    levels, t = tips
    # measured: displacement/mixed tip deflection 0.41 on 2×2, 0.29 on 16×16 —
    # the locking element does not even converge towards the mixed answer
    ratio = t["displacement"][0] / t["mixed"][0]
    assert ratio < 0.5, ratio
    assert t["displacement"][-1] < 0.35 * t["mixed"][-1]
    assert t["displacement"][-1] / t["mixed"][-1] < ratio
