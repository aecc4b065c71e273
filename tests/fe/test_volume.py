import numpy as np

from hydrostat.fe.step import Simulator
from problems.beam import beam


def test_hard_incompressibility_holds_every_element_volume():
    """100 steps of full activation of the upper longitudinal fibres and the
    transverse ones: the tip moves by millimetres while every element keeps
    its volume to 1e-6 (the constraint row's drift correction removes the
    O(h²u²) error of each linearised step)."""
    model = beam(divisions=(8, 2, 2), longitudinal_force=0.3, transverse_force=0.3)
    sim = Simulator(model)
    a = np.zeros(sim.m)
    a[[model.exciter_names.index(n) for n in ("UL_L", "UL_R", "TRANS")]] = 1.0
    V0 = model.mesh.element_volumes()
    worst = 0.0
    for _ in range(100):
        sim.step(a)
        worst = max(worst, np.abs(model.mesh.element_volumes(sim.state.x) / V0 - 1).max())
    tip = model.node_sets["tip"]
    moved = np.linalg.norm(sim.state.x[tip] - model.mesh.nodes[tip], axis=1).mean()
    assert moved > 2e-3
    assert worst < 1e-6
