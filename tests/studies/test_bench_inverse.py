"""studies/bench_inverse.py: a row from repeated runs holds the medians, and its ratios are those of the medians;
the growth exponents pair the two sizes' runs repeat by repeat."""
import numpy as np
import pytest

from conftest import load_study


def _run(total, forward, h=3.0, qp=1.0, factorisation=8.0, own=11.0):
    fields = dict(forward_ms=forward, h_ms=h, qp_ms=qp, total_ms=total, assembly_ms=5.0, factor_ms=8.5,
                  finish_ms=4.0, factorisation_ms=factorisation, factorisation_pardiso_ordering_ms=own,
                  total_ms_p95=1.5 * total, total_ms_max=3.0 * total, late_step_share=min(1.0, total / 40.0))
    return {**fields, "time_step_ms": 10.0, "model": "artisynth", "rms_tip_error_m": 1e-3,
            "controller_over_forward": (h + qp) / forward, "total_over_forward": total / forward,
            "total_over_factorisation": total / factorisation, "realtime_factor": total / 10.0}


def test_median_row_takes_medians_and_forms_the_ratios_again():
    study = load_study("bench_inverse")
    runs = [_run(20.0, 18.0, h=3.0), _run(30.0, 14.0, h=5.0), _run(16.0, 20.0, h=4.0, factorisation=10.0)]
    row = study._median_row(runs)
    assert row["total_ms"] == 20.0 and row["forward_ms"] == 18.0 and row["h_ms"] == 4.0
    assert row["factorisation_ms"] == 8.0
    assert row["total_ms_runs"] == [20.0, 30.0, 16.0]
    # the ratio of the medians, 5/18; the median of the runs' own ratios (0.222, 0.429, 0.25) would be 0.25
    assert row["controller_over_forward"] == pytest.approx((4.0 + 1.0) / 18.0, rel=1e-15)
    assert row["total_over_factorisation"] == pytest.approx(20.0 / 8.0, rel=1e-15)
    assert row["total_over_factorisation_pardiso_ordering"] == pytest.approx(20.0 / 11.0, rel=1e-15)
    assert row["realtime_factor"] == pytest.approx(2.0, rel=1e-15)
    assert row["rms_tip_error_m"] == 1e-3 and runs[0]["total_ms"] == 20.0  # the first run's, left as it was
    assert row["total_over_forward"] == pytest.approx(20.0 / 18.0, rel=1e-15)
    assert row["total_ms_p95"] == 30.0 and row["total_ms_max"] == 60.0 and row["late_step_share"] == 0.5
    # without PARDISO there is no factorisation in its own ordering: no figure, not a failure
    row = study._median_row([_run(20.0, 18.0, own=None), _run(30.0, 14.0, own=None)])
    assert row["factorisation_pardiso_ordering_ms"] is None and row["total_over_factorisation_pardiso_ordering"] is None


def test_growth_pairs_the_runs_of_each_repeat():
    """p with cost ∝ hexes^p: from the medians, and per repeat from that repeat's two runs (which met the
    same load), here constructed with known exponents 1.0, 1.5 and 1.2 over a factor of 8 in size."""
    study = load_study("bench_inverse")
    small_runs = [_run(20.0, 18.0), _run(30.0, 14.0), _run(16.0, 20.0)]
    large_runs = [_run(r["total_ms"] * 8 ** p, f) for r, p, f in zip(small_runs, (1.0, 1.5, 1.2), (180.0, 150.0, 200.0))]
    small, large = study._median_row(small_runs), study._median_row(large_runs)
    for row, hexes in ((small, 740), (large, 5920)):
        row.update(hexes=hexes, activations=11, step_matrix="current")
    g = study._growth(small, large)
    np.testing.assert_allclose(g["total_exponent_runs"], [1.0, 1.5, 1.2], rtol=1e-12)
    # the medians (20 and 16·8^1.2 = 194.0 of 160, 678.8, 194.0) give another exponent (1.09) than any repeat
    assert g["total_exponent"] == pytest.approx(np.log(16.0 * 8 ** 1.2 / 20.0) / np.log(8), rel=1e-12)
    assert g["forward_exponent"] == pytest.approx(np.log(180.0 / 18.0) / np.log(8), rel=1e-12)
    assert g["hexes"] == [740, 5920] and g["activations"] == 11


def test_tail_of_a_run_leaves_out_the_first_step_and_counts_steps_over_the_time_step():
    """The 95th percentile, the slowest step and the share of steps slower than h, from the run's own per-step
    totals after the first (its one-off analysis), against numpy on the same list."""
    from types import SimpleNamespace

    study = load_study("bench_inverse")
    totals = [500.0, 8.0, 9.5, 12.0, 7.0, 30.0, 9.9, 10.0, 10.1]
    rec = SimpleNamespace(h=0.01, timings=[{"total": t, "qp": 1.0} for t in totals])
    tail = study._tail(rec)
    assert tail["total_ms_max"] == 30.0  # not the first step's 500 ms
    assert tail["total_ms_p95"] == pytest.approx(np.percentile(totals[1:], 95), rel=1e-15)
    assert tail["late_step_share"] == pytest.approx(3 / 8, rel=1e-15)  # 12, 30 and 10.1; 10.0 is on time
    assert study._tail(SimpleNamespace(h=0.01, timings=[{"total": 5.0}])) == {
        "total_ms_p95": None, "total_ms_max": None, "late_step_share": None}


def test_the_readme_shows_the_committed_benchmark_as_its_table():
    """The README's performance table is ``--table`` of results/bench_inverse.json, row for row: a new JSON
    without the README's table redone (or a hand edit of a figure) fails here."""
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    table = load_study("bench_inverse").markdown_table(json.loads((root / "results" / "bench_inverse.json").read_text()))
    readme = (root / "README.md").read_text()
    assert table in readme


def test_the_table_bolds_the_fastest_artisynth_step_and_puts_the_paper_beside_it_only():
    study = load_study("bench_inverse")
    rows = []
    for model, hexes, sm, total in (("tongue", 960, "current", 30.0), ("artisynth", 740, "lagged", 13.8),
                                    ("artisynth", 740, "current", 21.8), ("artisynth-refined", 5920, "current", 296.5)):
        rows.append({**_run(total, 18.0), "model": model, "hexes": hexes, "dof": 3 * hexes, "activations": 11,
                     "step_matrix": sm, "total_ms_runs": [total - 1, total + 2]})
    lines = study.markdown_table({"cases": rows, "paper": {"forward_ms": 104.0, "controller_ms": {"11": 386.0}}})
    body = lines.splitlines()[2:]
    assert [line.split(" | ")[0] for line in body] == ["| ArtiSynth tongue (740, 2220)"] * 2 + [
        "| ArtiSynth tongue refined (5920, 17760)", "| built-in tongue (960, 2880)"]
    assert " current | 18.0 | 21.8 (5.0 / 8.5 / 3.0 / 1.00 / 4.0) | 20.8–23.8 | 2.7 | 104 / 490 |" in body[0]
    assert "| **13.8** (" in body[1] and "**" not in body[0] + body[2] + body[3]
    assert body[2].endswith("| – |") and body[3].endswith("| – |")


def test_a_case_the_paper_did_not_time_gets_a_dash_not_an_error():
    study = load_study("bench_inverse")
    rows = [{**_run(20.0, 18.0), "model": m, "hexes": 740, "dof": 2493, "activations": k, "step_matrix": "current"}
            for m, k in (("tongue", 14), ("artisynth", 14), ("artisynth", 11))]
    body = study.markdown_table({"cases": rows, "paper": {"forward_ms": 104.0,
                                                          "controller_ms": {"11": 386.0}}}).splitlines()[2:]
    assert [line.endswith("| – |") for line in body] == [False, True, True]  # artisynth 11, artisynth 14, tongue
    assert body[0].endswith("| 104 / 490 |")
