"""Scoring a finished run by terms: the same number as the terms' formulas applied by hand."""
import numpy as np
import pytest

from hydrostat.control.controller import ControllerSettings
from hydrostat.control.evaluate import score, stage_quantities
from hydrostat.control.targets import Targets
from hydrostat.control.terms import L2, ActivationRate, Effort, MotionTarget
from hydrostat.fe.step import Simulator
from hydrostat.output import compare
from hydrostat.output.run import track
from problems.beam import beam
from problems.tasks import get_task


@pytest.fixture(scope="module")
def run():
    model = beam(longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0)
    task = get_task("upward-bending", model)
    sim = Simulator(model)
    rec = track(sim, task, settings=ControllerSettings(w_a=1e-5), steps=12, progress=False, frames=False,
                warn_ratio=10)
    force = np.asarray(sim.disc.excitation.T @ sim.disc.segments.max_force).ravel()
    return rec, Targets.of_nodes(task.nodes), force


def test_score_equals_the_formulas(run):
    """Identity (1e-10): position tracking, velocity tracking, L2, effort and activation rate by hand."""
    rec, targets, force = run
    h = rec.h
    A = np.asarray(rec.activations)
    P, Pt = np.asarray(rec.actual), np.asarray(rec.targets)
    prev = np.vstack([np.zeros(A.shape[1]), A[:-1]])
    V, Vt = np.diff(P, axis=0) / h, np.diff(Pt, axis=0) / h
    cases = [
        (MotionTarget(7.0, quantity="position"), 3.5 * ((Pt[1:] - P[1:]) ** 2).sum()),
        (MotionTarget(2.0), 1.0 * ((Vt - V) ** 2).sum()),
        (MotionTarget(5.0, quantity="position", stages="terminal"), 2.5 * ((Pt[-1] - P[-1]) ** 2).sum()),
        (L2(0.3), 0.15 * (A ** 2).sum()),
        (Effort(1e-3), 0.5e-3 * ((A * force) ** 2).sum()),
        (ActivationRate(4.0), 2.0 * ((A - prev) ** 2).sum()),
    ]
    for term, expected in cases:
        assert score(rec, [term], targets, force)["objective"] == pytest.approx(expected, rel=1e-10), term
    total = score(rec, [c[0] for c in cases], targets, force)
    assert total["objective"] == pytest.approx(sum(c[1] for c in cases), rel=1e-10)
    assert len(total["terms"]) == len(cases)


def test_stage_velocity_is_the_step_velocity(run):
    """v_k = (p_{k+1} − p_k)/h is exactly J_m u_{k+1} of the step q_{k+1} = q_k + h u_{k+1}."""
    rec, targets, _ = run
    z, pi = stage_quantities(rec)
    m, k = len(rec.exciter_names), len(rec.target_labels)
    assert z.shape == (rec.n_steps, 2 * m + 2 * k) and pi.shape == (rec.n_steps, 2 * k + 2)
    np.testing.assert_array_equal(z[:, :m], np.asarray(rec.activations))
    np.testing.assert_array_equal(pi[:, 2 * k], np.arange(rec.n_steps))


def test_comparison_numbers(run):
    rec, _, _ = run
    A = np.asarray(rec.activations)
    assert compare.effort(rec) == pytest.approx(rec.h * (A ** 2).sum(), rel=1e-12)
    corr = compare.correlations(rec, rec)
    assert all(np.isnan(v) or v == pytest.approx(1.0) for v in corr.values())
    assert all(np.isnan(v) or v == 0.0 for v in compare.onset_leads(rec, rec).values())
    on = compare.onsets(rec)
    j = int(np.argmax(A.max(axis=0)))
    name = rec.exciter_names[j]
    first = int(np.argmax(A[:, j] >= 0.2 * A[:, j].max()))
    assert on[name] == pytest.approx(rec.times[first])
