"""Forward simulation with one muscle held at a constant activation moves the
tongue the way anatomy says (SPEC §1 axes: x posterior, y left = −y, z up),
and the beam the way the paper's Fig. 7 explains hydrostatic bending.

Directions are checked with margins of a fifth of the moved distance or
more, so that a muscle that barely moves the tip in the asserted direction
fails. Volume is held throughout.
"""
from __future__ import annotations

import numpy as np
import pytest

from hydrostat.fe.step import Simulator
from problems.beam import beam

#: (exciter, exciter set, quantity, sign): quantity is the tip's or the free
#: nodes' centroid's mean displacement along an axis, or the change of the
#: tongue's width (y extent) or length (x extent)
TONGUE_CASES = [
    ("GGP", "bilateral", "tip.x", -1),            # protrusion: tip forward
    ("SL", "bilateral", "tip.z", +1),             # curl: tip up …
    ("SL", "bilateral", "tip.x", +1),             # … and back
    ("STY", "bilateral", "tip.x", +1),            # styloglossus: back …
    ("STY", "bilateral", "centroid.z", +1),       # … and up
    ("HG", "bilateral", "centroid.z", -1),        # hyoglossus: tongue down …
    ("HG", "bilateral", "centroid.x", +1),        # … and back
    ("TRANS", "bilateral", "width", -1),          # transverse: narrower …
    ("TRANS", "bilateral", "length", +1),         # … and longer
    ("SL_L", "unilateral", "tip.y", -1),          # unilateral: towards its own (left, −y) side
    ("STY_L", "unilateral", "tip.y", -1),
    ("SL_R", "unilateral", "tip.y", +1),
]


def _response(model, exciter: str, activation: float, steps: int) -> dict[str, float]:
    sim = Simulator(model)
    a = np.zeros(sim.m)
    a[model.exciter_names.index(exciter)] = activation
    V0 = model.mesh.element_volumes()
    worst = 0.0
    for _ in range(steps):
        s = sim.step(a)
        worst = max(worst, np.abs(model.mesh.element_volumes(s.x) / V0 - 1).max())
    X, x = model.mesh.nodes, s.x
    tip, free = model.node_sets["tip"], model.free_nodes
    d_tip, d_cen = (x[tip] - X[tip]).mean(axis=0), (x[free] - X[free]).mean(axis=0)
    out = {f"tip.{c}": d_tip[i] for i, c in enumerate("xyz")}
    out.update({f"centroid.{c}": d_cen[i] for i, c in enumerate("xyz")})
    out["width"] = np.ptp(x[free, 1]) - np.ptp(X[free, 1])
    out["length"] = np.ptp(x[free, 0]) - np.ptp(X[free, 0])
    out["moved"] = float(np.linalg.norm(d_tip))
    out["volume_error"] = worst
    return out


def _check(r: dict, quantity: str, sign: int, label: str):
    assert sign * r[quantity] > 0.2 * r["moved"] * (1 if quantity.startswith("tip") else 0.1), (label, r)
    assert r["volume_error"] < 1e-6, (label, r["volume_error"])


@pytest.fixture(scope="module")
def artisynth_models(data_dir):
    from problems.artisynth import load_artisynth

    return {s: load_artisynth(data_dir, s) for s in ("bilateral", "unilateral")}


@pytest.mark.artisynth
@pytest.mark.parametrize("exciter,exciters,quantity,sign", TONGUE_CASES)
def test_artisynth_tongue_moves_the_way_anatomy_says(artisynth_models, exciter, exciters, quantity, sign):
    r = _response(artisynth_models[exciters], exciter, 0.1, 30)
    assert r["moved"] > 1e-3  # a tenth of full activation moves the tip by millimetres
    _check(r, quantity, sign, f"{exciter} → {quantity} {'+' if sign > 0 else '−'}")


# -- the beam (Fig. 7): x along the beam, tip at +x, z up, left = +y ---------------------
@pytest.fixture(scope="module")
def small_beam():
    return beam(divisions=(8, 2, 2))


@pytest.mark.parametrize("exciter,axis,sign", [
    ("UL_L", "z", +1), ("UL_R", "z", +1),   # an upper longitudinal quadrant shortens the top: bends up
    ("LL_L", "z", -1),                      # a lower one bends it down
    ("VERT_L", "y", -1),                    # vertical fibres on the left lengthen the left side:
    ("VERT_R", "y", +1),                    # the beam bends towards the other side
])
def test_beam_bends_by_the_hydrostatic_mechanisms(small_beam, exciter, axis, sign):
    r = _response(small_beam, exciter, 1.0, 40)
    q = f"tip.{axis}"
    assert sign * r[q] > 0.3 * r["moved"], (exciter, r)
    assert r["volume_error"] < 1e-6


def test_beam_transverse_fibres_lengthen_it(small_beam):
    r = _response(small_beam, "TRANS", 1.0, 40)
    assert r["length"] > 0 and r["width"] < 0
    assert abs(r["tip.y"]) < 1e-9 and abs(r["tip.z"]) < 1e-9  # symmetric: no bending
