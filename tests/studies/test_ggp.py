"""studies/ggp.py: its ArtiSynth-normalised regulariser is ArtiSynth's normalised cost, checked in closed form."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from hydrostat.control.qp import ActivationProblem, ActivationSolver
from hydrostat.control.targets import Targets
from hydrostat.control.terms import MotionTarget

M = 5
NAMES = tuple(f"m{i}" for i in range(M))
TARGETS = Targets.of_nodes([0, 1])  # 6 rows


def _study():
    path = Path(__file__).resolve().parents[2] / "studies" / "ggp.py"
    spec = importlib.util.spec_from_file_location("ggp_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("seed", [0, 1])
def test_normalised_regulariser_gives_artisynths_normalised_minimiser(seed):
    """ArtiSynth with normalizeCostTerms: ½‖(H a − b)/‖H‖_F‖² + ½(w/m)‖a‖² + ½(d/m)‖a − a_prev‖². Its
    unconstrained minimiser (normal equations, interior of the box here) equals our MotionTarget(1) +
    NormalisedRegulariser(w/m) + NormalisedRegulariser(d/m, damping) solution to the QP tolerance."""
    ggp = _study()
    rng = np.random.default_rng(seed)
    H = 0.2 * rng.normal(size=(6, M))
    a_true = rng.uniform(0.2, 0.5, M)
    b = H @ a_true
    a_prev = rng.uniform(0.2, 0.5, M)
    w, d = 0.1, 0.1
    terms = [MotionTarget(1.0), ggp.NormalisedRegulariser(w / M), ggp.NormalisedRegulariser(d / M, damping=True)]
    pb = ActivationProblem(terms, NAMES, np.ones(M), TARGETS, 0.01)
    r = ActivationSolver(pb, "qpoases", ()).solve(H, b, a_prev)
    f2 = np.sum(H * H)
    Q = H.T @ H / f2 + (w + d) / M * np.eye(M)
    a_ref = np.linalg.solve(Q, H.T @ b / f2 + d / M * a_prev)
    assert ((a_ref > 0) & (a_ref < 1)).all()  # the box is inactive: the closed form is the QP's solution
    np.testing.assert_allclose(r.a, a_ref, rtol=0, atol=1e-9)
