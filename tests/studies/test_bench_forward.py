"""studies/bench_forward.py: a row from repeated runs holds the medians; the growth exponents pair the two
sizes' runs repeat by repeat."""
import numpy as np
import pytest

from conftest import load_study


def _run(total, factorisation=8.0, hexes=740, model="artisynth"):
    return {"model": model, "hexes": hexes, "assembly_ms": 4.0, "factor_ms": 8.0, "solve_ms": 3.0,
            "total_ms": total, "factorisation_ms": factorisation, "total_over_factorisation": total / factorisation,
            "setup_s": 1.0, "first_step_ms": 50.0, "peak_rss_mb": 100.0 + total, "steps": 3,
            "_step_totals": np.array([total - 1.0, total, total + 1.0])}


def test_median_row_and_growth_per_repeat():
    study = load_study("bench_forward")
    small = study.median_row([_run(20.0), _run(30.0, factorisation=10.0), _run(16.0)])
    assert small["total_ms"] == 20.0 and small["factorisation_ms"] == 8.0
    assert small["total_over_factorisation"] == pytest.approx(20.0 / 8.0, rel=1e-15)  # from the medians
    assert small["total_ms_runs"] == [20.0, 30.0, 16.0] and small["peak_rss_mb"] == 130.0
    assert "_step_totals" not in small
    assert small["total_ms_iqr"] == [np.percentile([15, 16, 17, 19, 20, 21, 29, 30, 31], 25),
                                     np.percentile([15, 16, 17, 19, 20, 21, 29, 30, 31], 75)]
    large = study.median_row([_run(t * 8 ** p, hexes=5920, model="artisynth-refined")
                              for t, p in ((20.0, 1.0), (30.0, 1.5), (16.0, 1.2))])
    g = study.growth(small, large)
    np.testing.assert_allclose(g["total_exponent_runs"], [1.0, 1.5, 1.2], rtol=1e-12)
    assert g["total_exponent"] == pytest.approx(np.log(16.0 * 8 ** 1.2 / 20.0) / np.log(8), rel=1e-12)
    assert g["models"] == ["artisynth", "artisynth-refined"] and g["assembly_exponent"] == pytest.approx(0.0, abs=1e-15)
