"""hydrostat.fe.simd: kernels vectorised across elements agree with CasADi's map, and refuse what they
cannot rewrite."""
import casadi as ca
import numpy as np
import pytest

from hydrostat.fe import simd
from hydrostat.fe.assembly import Discretisation
from hydrostat.fe.kernels import Incompressibility
from hydrostat.fe.materials import MooneyRivlin, NeoHookean
from hydrostat.fe.model import Model
from hydrostat.fe.mesh import box
from problems.beam import beam

from conftest import distorted_patch

#: the rewrite runs the same IEEE operations lane by lane; the compiler may contract a·b + c into an FMA
#: differently in the vector and the scalar code, so agreement is to a few rounding errors of the output
ROUNDING = 1e-14


def _discretisations(model, monkeypatch):
    monkeypatch.setenv("HYDROSTAT_SIMD", "0")
    plain = Discretisation(model)
    monkeypatch.setenv("HYDROSTAT_SIMD", "1")
    vector = Discretisation(model)
    return plain, vector


def _close(a, b):
    scale = max(np.abs(a).max(), np.abs(b).max(), 1e-300)
    return np.abs(a - b).max() <= ROUNDING * scale


@pytest.mark.parametrize("material, incomp, lanes", [
    (MooneyRivlin(), Incompressibility(), None),
    (MooneyRivlin(), Incompressibility(), "8"),
    (NeoHookean(), Incompressibility(formulation="displacement", bulk_modulus=2e4), "2"),
])
def test_hex_kernel_agrees_with_the_map_on_a_distorted_patch(material, incomp, lanes, rng, monkeypatch):
    """27 hexes (no multiple of 2, 4 or 8 lanes: the last block is padded), deformed non-affinely; with the
    machine's own lane count and with others (wider than the machine's registers is correct too)."""
    if lanes is not None:
        monkeypatch.setenv("HYDROSTAT_SIMD_LANES", lanes)
    mesh = distorted_patch(rng)
    model = Model(mesh, material=material, incompressibility=incomp)
    plain, vector = _discretisations(model, monkeypatch)
    assert vector.element_kernel.simd is not None and plain.element_kernel.simd is None
    assert vector.element_kernel.simd.lanes == simd.native_lanes()
    x = mesh.nodes + 0.05 * mesh.edge_length_scale().mean() * rng.standard_normal(mesh.nodes.shape)
    a, b = plain.tissue(x), vector.tissue(x)
    for name in ("f", "K_upper", "V", "dV"):
        assert _close(getattr(a, name), getattr(b, name)), name
    assert b.energy == pytest.approx(a.energy, rel=ROUNDING)


@pytest.mark.parametrize("lanes", [None, "1", "16"])
def test_segment_kernel_agrees_with_the_map(lanes, monkeypatch, rng):
    """The fibre segments' kernel (comparisons and if_else of the force-length curve, a structurally zero
    passive stiffness) on the beam, stretched and compressed so every branch of f_L is taken; from one lane
    to more segments than the beam has (one padded block). Only the segment kernel is built at the other
    lane counts (a Discretisation would compile its hex kernel at each too, ~1 min on a slow machine)."""
    from hydrostat.fe.assembly import segment_kernel

    model = beam(divisions=(4, 2, 2))
    plain, vector = _discretisations(model, monkeypatch)
    if lanes is not None:
        monkeypatch.setenv("HYDROSTAT_SIMD_LANES", lanes)
        vector.segment_kernel = segment_kernel(model.passive_fibres, vector.segments)
    assert vector.segment_kernel.simd is not None
    assert vector.segment_kernel.simd.lanes == simd.native_lanes()
    X = model.mesh.nodes
    for stretch in (0.5, 0.9, 1.0, 1.3, 1.7):
        x = X * np.array([stretch, 1.0, 1.0]) + 1e-4 * rng.standard_normal(X.shape)
        a, b = plain.fibres(x), vector.fibres(x)
        for name in ("fa", "Ka", "fp", "Kp", "length"):
            assert _close(getattr(a, name), getattr(b, name)), (stretch, name)


def test_one_element_and_outputs_are_fresh_arrays(monkeypatch):
    """A single hex (seven padded lanes); each call's outputs are new arrays, not overwritten by the next."""
    model = Model(box((0.01, 0.01, 0.01)))
    plain, vector = _discretisations(model, monkeypatch)
    x0 = model.mesh.nodes.copy()
    first = vector.tissue(x0 * 1.01)
    K_first = first.K_upper.copy()
    vector.tissue(x0 * 0.98)
    np.testing.assert_array_equal(first.K_upper, K_first)
    assert _close(first.K_upper, plain.tissue(x0 * 1.01).K_upper)


def _function(expr_of):
    x = ca.SX.sym("x", 3)
    return ca.Function("probe", [x], [expr_of(x)])


@pytest.mark.parametrize("expr_of", [
    lambda x: ca.vertcat(ca.sqrt(x[0] ** 2 + 1), ca.exp(x[1]), ca.log(1 + x[2] ** 2),
                         ca.power(ca.fabs(x[0]) + 1, x[1])),
    lambda x: ca.if_else(x[0] < x[1], x[2] * 3, -x[2]) + ca.if_else(ca.logic_and(x[0] <= 0.2, x[1] != 0), 1, 0),
    lambda x: ca.vertcat(ca.fmin(x[0], x[1]), ca.fmax(x[1], x[2]), ca.logic_not(x[0] == x[2])),
])
def test_supported_statements_evaluate_as_casadi_does(expr_of, rng):
    f = _function(expr_of)
    n = 21
    X = rng.uniform(-1, 1, (n, 3))
    X[3] = X[3, [1, 1, 1]]  # equal entries: the comparisons' edge
    k = simd.SimdKernel(f, n, ("-O1", "-fPIC", "-shared"))
    got = k(X)[0]
    want = np.asarray(f.map(n)(X.T)).T
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=1e-15)


def test_an_unknown_statement_is_refused_and_the_map_used_instead(monkeypatch):
    """A statement outside the known forms (here a call the rewrite has no lane-wise version of) raises
    SimdUnsupported; a hot _Kernel of such a function runs as CasADi's map, with its numbers."""
    f = _function(lambda x: ca.erf(x[0]) + x[1])
    with pytest.raises(simd.SimdUnsupported, match="erf"):
        simd.vector_source(f)
    from hydrostat.fe.assembly import _Kernel

    k = _Kernel(lambda: f, ("probe-erf",), 5, jit=True, hot=True)
    assert k.simd is None and not k.fresh_outputs
    X = np.linspace(0, 1, 15).reshape(5, 3)
    np.testing.assert_allclose(k(X)[0][:, 0], [float(f(r)) for r in X], rtol=1e-15)


def test_damaged_cache_entry_is_rebuilt(tmp_path, monkeypatch):
    """A cache entry that does not load (truncated, foreign) is replaced by a fresh build."""
    monkeypatch.setenv("HYDROSTAT_CACHE_DIR", str(tmp_path))
    flags = ("-O1", "-fPIC", "-shared")
    f = ca.Function("damaged_probe", [x := ca.SX.sym("x", 3)], [x[0] * x[1] + x[2]])
    entry = simd.cache_path(f, flags)
    entry.write_bytes(b"not a library")
    k = simd.SimdKernel(f, 3, flags)
    np.testing.assert_allclose(k(np.ones((3, 3)) * 2)[0][:, 0], 6.0)
    assert entry.stat().st_size > 1000


def test_element_geometry_is_the_meshs_volumes_and_jacobians(rng, monkeypatch):
    """Discretisation.element_geometry (one compiled pass, the step's volume iterations and inversion
    check) against HexMesh's numpy volumes and 2×2×2 Jacobian determinants, vectorised and not."""
    from hydrostat.fe.element import gauss_points

    mesh = distorted_patch(rng)
    model = Model(mesh)
    x = mesh.nodes + 0.05 * mesh.edge_length_scale().mean() * rng.standard_normal(mesh.nodes.shape)
    for d in _discretisations(model, monkeypatch):
        V, detJ = d.element_geometry(x)
        assert _close(V, mesh.element_volumes(x))
        assert _close(detJ, mesh.jacobian_determinants(gauss_points()[0], x))


@pytest.mark.parametrize("value", ["yes", "2", "-1", "nan", "on"])
def test_hydrostat_simd_takes_only_0_or_1(value, monkeypatch):
    from hydrostat.validate import ParameterError

    monkeypatch.setenv("HYDROSTAT_SIMD", value)
    with pytest.raises(ParameterError, match=r"\$HYDROSTAT_SIMD"):
        Discretisation(Model(box((0.01, 0.01, 0.01))))
    monkeypatch.setenv("HYDROSTAT_SIMD", " ")  # empty: the default, on
    assert Discretisation(Model(box((0.01, 0.01, 0.01)))).element_kernel.simd is not None


def test_lanes_follow_the_native_vector_width(monkeypatch):
    """One vector register's worth of doubles by default; $HYDROSTAT_SIMD_LANES overrides it, only with a
    lane count the rewrite builds; a built kernel runs only with its own lane count."""
    from hydrostat.fe import jit
    from hydrostat.validate import ParameterError

    monkeypatch.delenv("HYDROSTAT_SIMD_LANES", raising=False)
    assert simd.native_lanes() == jit.native_target().vector_bytes // 8
    monkeypatch.setattr(jit, "native_target", lambda: jit.NativeTarget("x" * 20, 64))
    assert simd.native_lanes() == 8
    monkeypatch.setenv("HYDROSTAT_SIMD_LANES", " 2 ")
    assert simd.native_lanes() == 2
    for bad in ("3", "0", "32", "four", "-4"):
        monkeypatch.setenv("HYDROSTAT_SIMD_LANES", bad)
        with pytest.raises(ParameterError, match=r"\$HYDROSTAT_SIMD_LANES"):
            simd.native_lanes()
    f = _function(lambda x: x * 2)
    built = simd.VectorKernel.build(f, ("-O1", "-fPIC", "-shared"), lanes=4)
    assert simd.SimdKernel(built, 5).lanes == 4
    with pytest.raises(ValueError, match="built for 4 lanes"):
        simd.SimdKernel(built, 5, lanes=8)
