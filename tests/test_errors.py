import numpy as np
import pytest

from hydrostat.errors import HydrostatError, MeshError, ModelError, SimulationError
from hydrostat.fe.mesh import HexMesh, box
from hydrostat.fe.model import Model
from hydrostat.fe.step import Simulator
from problems.beam import beam


def test_inverted_element_refused_when_building_a_simulator():
    m = box((0.01, 0.01, 0.01), (3, 1, 1))
    E = m.elements.copy()
    E[2] = E[2][[1, 0, 3, 2, 5, 4, 7, 6]]  # mirrored: negative Jacobian
    with pytest.raises(MeshError, match=r"element 2 is inverted"):
        Simulator(Model(HexMesh(m.nodes, E)))


def test_fixed_node_out_of_range():
    m = box((0.01, 0.01, 0.01), (1, 1, 1))
    with pytest.raises(ModelError, match=r"fixed node index 8 is out of range: the mesh has nodes 0…7"):
        Model(m, fixed_nodes=[0, 8])


def test_node_without_element_must_be_fixed():
    m = box((0.01, 0.01, 0.01), (1, 1, 1))
    X = np.vstack([m.nodes, [[1.0, 1.0, 1.0]]])
    with pytest.raises(ModelError, match="node 8 belongs to no element"):
        Model(HexMesh(X, m.elements))
    Model(HexMesh(X, m.elements), fixed_nodes=[8])


def test_wrong_activation_length_lists_exciters():
    sim = Simulator(beam(divisions=(4, 2, 2)))
    with pytest.raises(HydrostatError, match=r"7 exciters: \['UL_L', 'UL_R'"):
        sim.step([1.0, 0.0])


def test_divergence_keeps_last_good_state():
    """A far too strong muscle inverts elements: the step that produces
    non-finite numbers raises, and the simulator keeps every finished step."""
    sim = Simulator(beam(divisions=(4, 2, 2), longitudinal_force=500.0))
    a = np.zeros(sim.m)
    a[0] = 1.0
    states = []
    with pytest.raises(SimulationError) as info:
        for _ in range(50):
            states.append(sim.step(a).copy())
    err = info.value
    assert err.step == len(states)
    assert sim.state.t == pytest.approx(err.last_good_state.t)
    assert np.isfinite(sim.state.x).all() and np.isfinite(sim.state.u).all()
    if states:
        np.testing.assert_array_equal(sim.state.x, states[-1].x)
    assert f"step {err.step}" in str(err)


def test_fully_fixed_element_and_bad_muscle_indices_are_refused_when_the_model_is_built():
    from hydrostat.errors import ModelError
    from hydrostat.fe.mesh import box
    from hydrostat.fe.model import Model
    from hydrostat.fe.muscles import MuscleGroup, MuscleSystem

    mesh = box((0.01, 0.01, 0.01), (2, 1, 1))
    with pytest.raises(ModelError, match="element 0 has all 8 nodes fixed"):
        Model(mesh, fixed_nodes=mesh.elements[0])
    with pytest.raises(ModelError, match="fascicle 0 passes through node index 99"):
        Model(mesh, muscles=MuscleSystem([MuscleGroup("G", [np.array([0, 99])], 1.0)]))
    with pytest.raises(ModelError, match="lists element index 5"):
        Model(mesh, muscles=MuscleSystem([MuscleGroup("G", [np.array([0, 1])], 1.0, elements=np.array([5]))]))
