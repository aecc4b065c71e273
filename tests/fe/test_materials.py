"""Mooney–Rivlin closed forms (c10 = 1037, c20 = 486 Pa) through the element kernel and assembly."""
import numpy as np
import pytest

from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.kernels import Incompressibility
from hydrostat.fe.materials import MooneyRivlin, cauchy_stress_function
from hydrostat.fe.mesh import box
from hydrostat.fe.model import Model

from conftest import distorted_patch

C10, C20 = 1037.0, 486.0


def closed_form(kind, s):
    """Incompressible MR (c01 = 0): W1 = c10 + 2 c20 (I1 − 3)."""
    if kind == "uniaxial":
        I1 = s**2 + 2 / s
        return 2 * (s**2 - 1 / s) * (C10 + 2 * C20 * (I1 - 3))
    if kind == "equibiaxial":
        I1 = 2 * s**2 + s**-4
        return 2 * (s**2 - s**-4) * (C10 + 2 * C20 * (I1 - 3))
    I1 = 3 + s**2
    return 2 * s * (C10 + 2 * C20 * (I1 - 3))


CASES = [
    ("uniaxial", 1.1, 640.571), ("uniaxial", 1.2, 1384.025), ("uniaxial", 1.5, 5079.333),
    ("equibiaxial", 1.1, 1198.503), ("equibiaxial", 1.2, 2660.832),
    ("shear", 0.1, 209.344), ("shear", 0.5, 1280.000), ("shear", 1.0, 4018.000),
]


def deformation(kind, s):
    if kind == "uniaxial":
        return np.diag([s, s**-0.5, s**-0.5])
    if kind == "equibiaxial":
        return np.diag([s, s, s**-2])
    F = np.eye(3)
    F[0, 1] = s
    return F


@pytest.mark.parametrize("kind,s,expected", CASES)
def test_closed_form_values(kind, s, expected):
    # the table is rounded to 3 decimals: agreement to 1e-6 relative
    assert closed_form(kind, s) == pytest.approx(expected, rel=1e-6)
    sigma = np.array(cauchy_stress_function(MooneyRivlin())(deformation(kind, s)))
    if kind == "shear":
        got = sigma[0, 1]
    else:
        lateral = 1 if kind == "uniaxial" else 2
        got = sigma[0, 0] - sigma[lateral, lateral]  # pressure chosen so the lateral stress vanishes
    assert got == pytest.approx(closed_form(kind, s), rel=1e-10)


def _face_resultant(mesh, kind, s, kappa):
    """Σ over the loaded face of the external nodal force, divided by its deformed area."""
    model = Model(mesh, incompressibility=Incompressibility(hard=True, bulk_modulus=kappa))
    disc = Discretisation(model)
    F = deformation(kind, s)
    x = mesh.nodes @ F.T
    t = disc.tissue(x)
    sig = np.array(cauchy_stress_function(model.material)(F))
    # pressure of the hard constraint that makes the lateral faces traction-free
    p = -sig[1, 1] if kind == "uniaxial" else (-sig[2, 2] if kind == "equibiaxial" else 0.0)
    dV = np.bincount(disc.el_dofs_full.ravel(), weights=t.dV.ravel(), minlength=3 * mesh.n_nodes)
    f_ext = (-t.f + p * dV).reshape(-1, 3)  # virtual work: δW = ∫(σ_dev + p I):δε dv
    X = mesh.nodes
    size = X.max()
    if kind == "shear":
        face, comp, area = np.abs(X[:, 1] - size) < 1e-12, 0, size**2
    else:
        face, comp = np.abs(X[:, 0] - size) < 1e-12, 0
        area = size**2 * (1 / s if kind == "uniaxial" else s * s**-2)
    interior = ((X > 1e-12) & (X < size - 1e-12)).all(axis=1)
    return f_ext[face, comp].sum() / area, np.abs(f_ext[interior]).max(initial=0.0)


@pytest.mark.parametrize("kind,s,expected", CASES)
@pytest.mark.parametrize("where", ["one element", "distorted patch"])
def test_stress_through_element_assembly(kind, s, expected, where, rng):
    mesh = box((0.01, 0.01, 0.01), (1, 1, 1)) if where == "one element" else distorted_patch(rng, 3, 0.03)
    # isochoric motion: the bulk term must contribute nothing, whatever κ
    for kappa in (0.0, 1e5):
        sigma, interior = _face_resultant(mesh, kind, s, kappa)
        assert sigma == pytest.approx(closed_form(kind, s), rel=1e-9)
        assert sigma == pytest.approx(expected, rel=1e-6)
        # patch test: a homogeneous stress leaves interior nodes in equilibrium
        assert interior <= 1e-10 * abs(sigma) * 0.01**2
