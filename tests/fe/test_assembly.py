"""The kernel maps: threads only where the work pays for them, and the same numbers either way."""
import numpy as np

from hydrostat.fe import assembly
from hydrostat.fe.assembly import Discretisation
from problems import get_model


import pytest


@pytest.mark.parametrize("simd", ["1", "0"])
def test_heavy_maps_run_on_threads_light_ones_serially_with_identical_results(monkeypatch, simd):
    """Vectorised (hydrostat.fe.simd) and as CasADi's map."""
    monkeypatch.setenv("HYDROSTAT_SIMD", simd)
    model = get_model("tongue")
    monkeypatch.setenv("HYDROSTAT_THREADS", "2")
    threaded = Discretisation(model)
    hexes, segments = threaded.element_kernel, threaded.segment_kernel
    assert hexes.threads == 2  # 960 hexes × 30k instructions per call
    assert segments.threads == 1  # 2206 segments × 0.5k: less than starting the threads costs
    monkeypatch.setattr(assembly, "THREADED_MIN_INSTRUCTIONS", 10**12)
    serial = Discretisation(model)
    assert serial.element_kernel.threads == 1 and serial.segment_kernel.threads == 1
    assert (threaded.element_kernel.simd is not None) == (simd == "1")
    rng = np.random.default_rng(3)
    x = model.mesh.nodes + 1e-4 * rng.standard_normal(model.mesh.nodes.shape)
    a, b = threaded.tissue(x), serial.tissue(x)
    # elements are independent: how they are split over threads cannot change a bit
    np.testing.assert_array_equal(a.K_upper, b.K_upper)
    np.testing.assert_array_equal(a.f, b.f)
    fa, fb = threaded.fibres(x), serial.fibres(x)
    np.testing.assert_array_equal(fa.Ka, fb.Ka)


def test_kernel_threads_default_to_serial_on_two_cores_and_all_cores_above(monkeypatch):
    monkeypatch.delenv("HYDROSTAT_THREADS", raising=False)
    monkeypatch.setattr(assembly.os, "cpu_count", lambda: 2)
    assert assembly.kernel_threads() == 1
    monkeypatch.setattr(assembly.os, "cpu_count", lambda: 8)
    assert assembly.kernel_threads() == 8
    monkeypatch.setenv("HYDROSTAT_THREADS", "2")
    assert assembly.kernel_threads() == 2
    for bad in ("many", "0", "-3"):  # (0 and negative counts were once taken as 1)
        monkeypatch.setenv("HYDROSTAT_THREADS", bad)
        with pytest.raises(ValueError, match="HYDROSTAT_THREADS"):
            assembly.kernel_threads()
