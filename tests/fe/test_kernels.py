"""The element kernel's B-matrix form against the twice-differentiated element energy (the AD form).

Both are exact, K_e = ∂²E_e/∂x², so they must agree to rounding on any hex, material and
formulation; evaluated uncompiled here (the identity is algebraic, the compiler only reorders).
"""
import numpy as np
import pytest

from hydrostat.fe import kernels
from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.kernels import Incompressibility
from hydrostat.fe.materials import MooneyRivlin, NeoHookean
from hydrostat.fe.model import Model

from conftest import distorted_patch

MATERIALS = [MooneyRivlin(), NeoHookean(), MooneyRivlin(c10=800.0, c01=237.0, c11=310.0, c20=486.0, c02=150.0)]
INCOMPRESSIBILITY = [Incompressibility(), Incompressibility(bulk_modulus=0.0), Incompressibility(bulk_modulus=1e6),
                     Incompressibility(formulation="displacement", bulk_modulus=2e4)]


def _deformed(mesh, rng, noise=0.03):
    """An affine map near the identity plus nodal noise (a fraction of the mean edge): non-affine, none inverted."""
    X = mesh.nodes
    c = X.mean(axis=0)
    A = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    return c + (X - c) @ A.T + noise * mesh.edge_length_scale().mean() * rng.standard_normal(X.shape)


def _max_difference(model, x):
    """max over elements and outputs of |B-form − AD form|_∞ / |AD form|_∞ of that element."""
    d = Discretisation(model, jit=False)
    E = d.n_elements
    args = (x[d.mesh.elements].reshape(E, 24).T, d.dNdX.T, d.wdet.T, d.V0[None, :])
    mat, inc = model.material, model.incompressibility
    ad = kernels._element_kernel_ad(mat, inc).map(E)(*args)
    bf = kernels.element_kernel_function(mat, inc).map(E)(*args)
    worst = 0.0
    for a, b in zip(ad, bf):
        a, b = np.asarray(a), np.asarray(b)
        assert np.isfinite(a).all()
        worst = max(worst, float((np.abs(a - b).max(axis=0) / np.abs(a).max(axis=0)).max()))
    return worst


@pytest.mark.parametrize("material", MATERIALS, ids=["MR", "neo-Hookean", "MR-all-terms"])
@pytest.mark.parametrize("incomp", INCOMPRESSIBILITY, ids=["mixed", "kappa0", "kappa1e6", "displacement"])
def test_bform_equals_ad_form_on_random_hexes(material, incomp, rng):
    mesh = distorted_patch(rng, 3, 0.03)
    model = Model(mesh, material=material, incompressibility=incomp)
    # measured up to 1.2e-15 (three seeds); the tongues below 1.2e-15
    assert _max_difference(model, _deformed(mesh, rng)) < 1e-11


def test_default_kernel_is_the_bform():
    f = kernels.element_kernel_function(MooneyRivlin(), Incompressibility())
    assert f.name() == "hex_kernel"
    # 29.7k against 49.1k operations of the AD form: the reason it is the default
    assert f.n_instructions() < 0.7 * kernels._element_kernel_ad(MooneyRivlin(), Incompressibility()).n_instructions()


def test_bform_equals_ad_form_on_the_builtin_tongue(rng):
    from problems import get_model

    model = get_model("tongue")
    assert _max_difference(model, _deformed(model.mesh, rng)) < 1e-11


@pytest.mark.artisynth
def test_bform_equals_ad_form_on_the_artisynth_tongue(data_dir, rng):
    from problems.artisynth import load_artisynth

    model = load_artisynth(data_dir)
    assert _max_difference(model, _deformed(model.mesh, rng)) < 1e-11
