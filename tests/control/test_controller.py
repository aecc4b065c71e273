"""The tracking controller: its linear response, its QP, its terms and its tracking."""

import casadi as ca
import numpy as np
import pytest

from hydrostat.control.controller import ControllerSettings, TrackingController
from hydrostat.errors import HydrostatError
from hydrostat.control.qp import QP_SOLVERS, ActivationProblem, ActivationSolver, QPResult
from hydrostat.output.run import RunRecord, TrackingWarning, replay, track
from hydrostat.fe.step import Simulator, StepSettings
from hydrostat.fe.symbolic import step_residual
from hydrostat.control.targets import Targets
from hydrostat.control.terms import L1, L2, Bounds, Effort, MotionTarget, Paralysis, Term
from problems.beam import beam
from problems.tasks import get_task
from conftest import beam_tip_centre


@pytest.fixture(scope="module")
def moving():
    """A beam in motion with some muscles active (a realistic linearisation point)."""
    model = beam(divisions=(6, 2, 2), longitudinal_force=0.3, transverse_force=0.3, vertical_force=0.3)
    sim = Simulator(model, StepSettings(fibre_stiffness="exact"))  # the exact Newton linearisation
    a = np.array([0.4, 0.1, 0.0, 0.2, 0.3, 0.0, 0.1])
    for _ in range(4):
        sim.step(a)
    return sim


def _response(sim, a_prev):
    ls = sim.linearise(stiffness_activation=a_prev)
    return ls.activation_response()


def test_h_u_equals_finite_differences_of_the_step(moving):
    """Without the volume chord iterations the step is affine in a, so central
    differences (any δ) equal H_u up to rounding / δ."""
    sim = moving.with_settings(constraint_iterations=0)
    sim.state = moving.state.copy()
    a_prev = sim.state.a
    x0, H = _response(sim, a_prev)
    n, start = sim.disc.n, sim.state.copy()
    a = np.full(sim.m, 0.3)
    d = 1e-3
    for j in range(sim.m):
        u = []
        for s in (+1, -1):
            sim.state = start.copy()
            e = a.copy()
            e[j] += s * d
            u.append(sim.disc.reduce(sim.step(e, stiffness_activation=a_prev).u.ravel()))
        fd = (u[0] - u[1]) / (2 * d)
        assert np.abs(fd - H[:n, j]).max() <= 1e-8 * np.abs(H[:n]).max(), j
    sim.state = start


def test_volume_iterations_change_the_response_only_at_second_order(moving):
    """With the chord iterations on (the default), the full step's derivative
    differs from H_u by the curvature of the volume constraint, O(h|u⁺|/L)."""
    sim = moving
    start, a_prev = sim.state.copy(), sim.state.a
    _, H = _response(sim, a_prev)
    n, d, j = sim.disc.n, 1e-4, 0
    u = []
    for s in (+1, -1):
        sim.state = start.copy()
        e = np.full(sim.m, 0.3)
        e[j] += s * d
        u.append(sim.disc.reduce(sim.step(e, stiffness_activation=a_prev).u.ravel()))
    sim.state = start
    fd = (u[0] - u[1]) / (2 * d)
    rel = np.abs(fd - H[:n, j]).max() / np.abs(H[:n, j]).max()
    assert rel < 2e-2


def test_h_u_equals_ad_jacobian_of_the_symbolic_step(moving):
    """H_u = −(∂R/∂(u⁺, λ))⁻¹ ∂R/∂a at (u⁺, λ) = 0, a = a_prev, by CasADi AD of the
    symbolic residual: the controller's response is the implicit-function derivative."""
    sim = moving
    d = sim.disc
    a_prev = sim.state.a
    R = step_residual(d, sim.settings.h)
    q, u = d.reduce(sim.state.x.ravel()), d.reduce(sim.state.u.ravel())
    un, lm, a = ca.MX.sym("un", d.n), ca.MX.sym("lm", d.n_constraints), ca.MX.sym("a", d.m)
    r = ca.vertcat(*R(q, u, un, lm, a, np.zeros(d.n)))
    F = ca.Function("F", [un, lm, a], [ca.jacobian(r, ca.vertcat(un, lm)), ca.jacobian(r, a)])
    J, Ja = F(np.zeros(d.n), np.zeros(d.n_constraints), a_prev)
    H_ad = np.linalg.solve(np.asarray(J.full()), -np.asarray(Ja.full()))
    _, H = _response(sim, a_prev)
    n = d.n
    assert np.abs(H_ad[:n] - H[:n]).max() <= 1e-9 * np.abs(H[:n]).max()


def _problem_data(sim, targets, v_star):
    ls = sim.linearise(stiffness_activation=sim.state.a)
    x0, H = ls.activation_response()
    J = targets.matrix(sim.disc.n_nodes)[:, sim.disc.free_dofs_full]
    return J @ H[: sim.disc.n], v_star - J @ x0[: sim.disc.n]


@pytest.fixture(scope="module")
def qp_data(moving):
    sim = moving
    tip = sim.model.node_sets["tip"]
    targets = Targets.of_nodes(tip)
    rng = np.random.default_rng(7)
    H_m, v_bar = _problem_data(sim, targets, 0.05 * rng.standard_normal(len(targets)))
    return sim, targets, H_m, v_bar


def _solve(qp_data, terms, solver="qpoases"):
    sim, targets, H_m, v_bar = qp_data
    pb = ActivationProblem(terms, sim.model.exciter_names, np.ones(sim.m), targets, 0.01)
    return ActivationSolver(pb, solver, fallbacks=()).solve(H_m, v_bar, np.zeros(sim.m))


@pytest.mark.parametrize("solver", [s for s in QP_SOLVERS if s != "qpoases"] + ["ipopt"])
def test_qp_solvers_agree_with_qpoases(qp_data, solver):
    """Active-set (qpOASES, DAQP), ADMM (OSQP), proximal (proxQP), simplex-type
    (HiGHS) and interior point (Ipopt) reach the same minimiser to within their
    tolerances: 1e-6 in activation (tolerances set to 1e-10 in hydrostat.control.qp)."""
    terms = [MotionTarget(1.0), L2(1e-4)]
    ref = _solve(qp_data, terms)
    out = _solve(qp_data, terms, solver)
    assert ref.a.max() > 0.05  # the case is not trivial: some muscles active
    np.testing.assert_allclose(out.a, ref.a, rtol=0, atol=1e-6)


def test_quadratic_data_are_the_problem_the_terms_wrote(qp_data):
    """The QP solvers' numeric data (one evaluation per step) reproduce the symbolic problem: objective,
    constraints and the objective's scale at random points, identities to rounding (1e-12 relative)."""
    sim, targets, H_m, v_bar = qp_data
    terms = [MotionTarget(1.0), L2(1e-4), Effort(1e-6), MotionTarget(0.0, mode="constraint", lower=-1.0, upper=2.0)]
    pb = ActivationProblem(terms, sim.model.exciter_names, np.linspace(1.0, 3.0, sim.m), targets, 0.01)
    rng = np.random.default_rng(3)
    p = pb.parameters(H_m, v_bar, rng.uniform(size=sim.m), v0=rng.standard_normal(pb.k),
                      p0=rng.standard_normal(pb.k), p_star=rng.standard_normal(pb.k), t=0.3)
    data = pb.quadratic(p)
    g = ca.Function("g", [pb.nlp["x"], pb.nlp["p"]], [pb.nlp["g"]])
    assert pb.lbg.size == pb.k
    for _ in range(5):
        x = rng.uniform(size=pb.n_x)
        f = float(pb.objective(x, p))
        assert abs(data.objective(x) - f) <= 1e-12 * abs(f)
        gx = np.asarray(g(x, np.r_[p, 1.0])).ravel()
        np.testing.assert_allclose(np.asarray(data.C @ x).ravel() + data.g0, gx, rtol=1e-12,
                                   atol=1e-12 * np.abs(gx).max())
    assert data.scale == pytest.approx(pb.scale(p), rel=1e-12)


def test_qp_solvers_take_the_problem_as_data_and_ipopt_as_written(qp_data):
    """A QP solver solves the numeric data, Ipopt the symbolic problem: two independent paths to one
    minimiser (to 1e-6, the tolerances of hydrostat.control.qp), with the same objective value."""
    sim, targets, H_m, v_bar = qp_data
    free = _solve(qp_data, [MotionTarget(1.0), L2(1e-4)]).a
    bound = 0.9 * np.abs(H_m @ free - v_bar).max()  # a tracking-error bound that acts on the solution
    pb = ActivationProblem([MotionTarget(1.0), L2(1e-4), MotionTarget(0.0, mode="constraint", lower=-bound,
                            upper=bound)], sim.model.exciter_names, np.ones(sim.m), targets, 0.01)
    a_qp = ActivationSolver(pb, "qpoases", ()).solve(H_m, v_bar, np.zeros(sim.m))
    a_ip = ActivationSolver(pb, "ipopt", ()).solve(H_m, v_bar, np.zeros(sim.m))
    assert a_qp.a.max() > 0.05 and np.abs(a_qp.a - free).max() > 1e-3  # the constraint moved it
    np.testing.assert_allclose(a_qp.a, a_ip.a, rtol=0, atol=1e-6)
    assert a_qp.objective == pytest.approx(a_ip.objective, rel=1e-6)


def test_the_objective_is_computed_when_asked_from_the_terms_and_travels_as_a_value(qp_data):
    """QPResult.objective is the terms' own expression at the solution, evaluated at the first read (a step
    does not read it) and once; a value given as a number (or by keyword) is kept; a pickled result (a dask
    worker's) carries the value."""
    import pickle

    sim, targets, H_m, v_bar = qp_data
    pb = ActivationProblem([MotionTarget(1.0), L2(1e-4)], sim.model.exciter_names, np.ones(sim.m), targets, 0.01)
    r = ActivationSolver(pb, "qpoases", ()).solve(H_m, v_bar, np.zeros(sim.m))
    assert callable(r._objective)
    f = float(pb.objective(r.a, pb.parameters(H_m, v_bar, np.zeros(sim.m))))
    assert r.objective == f and r._objective == f
    calls = []
    lazy = QPResult(r.a, "qpoases", "ok", 0.0, [], lambda: calls.append(1) or 2.5)
    assert calls == [] and lazy.objective == 2.5 and lazy.objective == 2.5 and calls == [1]
    assert QPResult(r.a, "qpoases", "ok", 0.0, objective=1.5).objective == 1.5
    assert pickle.loads(pickle.dumps(ActivationSolver(pb, "qpoases", ()).solve(H_m, v_bar, np.zeros(sim.m)))).objective == f


def test_warm_starts_reach_each_kind_of_solver_in_its_own_terms(qp_data):
    """A constrained problem solved step after step: qpOASES (numeric data; warm start x0, lam_x0, lam_a0)
    never fails on its own warm start; when it fails, Ipopt (symbolic; lam_g0) takes over and hands back,
    and every answer is the minimiser (1e-6, their tolerances)."""
    sim, targets, H_m, v_bar = qp_data
    free = _solve(qp_data, [MotionTarget(1.0), L2(1e-4)]).a
    bound = 0.9 * np.abs(H_m @ free - v_bar).max()
    terms = [MotionTarget(1.0), L2(1e-4), MotionTarget(0.0, mode="constraint", lower=-bound, upper=bound)]
    pb = ActivationProblem(terms, sim.model.exciter_names, np.ones(sim.m), targets, 0.01)
    alone = ActivationSolver(pb, "qpoases", ())
    chained = ActivationSolver(pb, "qpoases", ("ipopt",))
    ref = []
    for step, scale in enumerate((1.0, 0.9, 1.1)):
        out = alone.solve(H_m, scale * v_bar, np.zeros(sim.m), step=step)
        assert out.solver == "qpoases" and not out.failures, out.failures
        ref.append(out.a)
    good = chained._function("qpoases")
    broken = ca.conic("broken", "osqp", pb.qp_structure, {"osqp": {"verbose": False, "max_iter": 1},
                                                          "error_on_fail": False})
    used = []
    for step, scale in enumerate((1.0, 0.9, 1.1)):
        chained._solvers["qpoases"] = broken if step == 1 else good
        out = chained.solve(H_m, scale * v_bar, np.zeros(sim.m), step=step)
        used.append(out.solver)
        # Ipopt stops at its tolerance where the active set's answer is exact: 5.6e-6 measured in the
        # activations, along directions only the weak regulariser (1e-4) holds; the objective agrees far better
        np.testing.assert_allclose(out.a, ref[step], rtol=0, atol=1e-6 if out.solver == "qpoases" else 2e-5)
        assert out.objective == pytest.approx(float(pb.objective(np.r_[ref[step]], pb.parameters(
            H_m, scale * v_bar, np.zeros(sim.m)))), rel=1e-8)
    assert used == ["qpoases", "ipopt", "qpoases"]
    assert set(chained._warm) == {"qpoases", "ipopt"} and "lam_g0" in chained._warm["ipopt"] \
        and "lam_a0" in chained._warm["qpoases"]


def test_qp_matches_the_kkt_conditions(qp_data):
    """Projected-gradient optimality of the box QP, independent of any solver:
    ∇f = 0 on free activations, ≥ 0 at the lower bound, ≤ 0 at the upper."""
    sim, targets, H_m, v_bar = qp_data
    w_a = 1e-4
    a = _solve(qp_data, [MotionTarget(1.0), L2(w_a)]).a
    grad = -H_m.T @ (v_bar - H_m @ a) + w_a * a
    scale = np.abs(H_m.T @ v_bar).max()
    free = (a > 1e-9) & (a < 1 - 1e-9)
    assert np.abs(grad[free]).max(initial=0) < 1e-8 * scale
    assert (grad[a <= 1e-9] > -1e-8 * scale).all()
    assert (grad[a >= 1 - 1e-9] < 1e-8 * scale).all()


def test_paralysis_pins_a_muscle_at_zero(qp_data):
    sim = qp_data[0]
    free = _solve(qp_data, [MotionTarget(1.0), L2(1e-4)]).a
    j = int(np.argmax(free))
    name = sim.model.exciter_names[j]
    pinned = _solve(qp_data, [MotionTarget(1.0), L2(1e-4), Paralysis(name)]).a
    assert free[j] > 0.05 and pinned[j] == 0.0
    capped = _solve(qp_data, [MotionTarget(1.0), L2(1e-4), Bounds(upper={name: 0.5 * free[j]})]).a
    assert capped[j] <= 0.5 * free[j] + 1e-12


def test_larger_l2_weight_lowers_the_activation_norm(qp_data):
    norms = [np.linalg.norm(_solve(qp_data, [MotionTarget(1.0), L2(w)]).a) for w in (1e-6, 1e-4, 1e-2, 1.0)]
    assert all(b < a for a, b in zip(norms, norms[1:]))


def test_l1_and_effort_terms_act_as_defined(qp_data):
    sim = qp_data[0]
    base = _solve(qp_data, [MotionTarget(1.0), L2(1e-4)]).a
    j = int(np.argmax(base))
    name = sim.model.exciter_names[j]
    penalised = _solve(qp_data, [MotionTarget(1.0), L2(1e-4), L1({name: 1e-2})]).a
    assert penalised[j] < base[j]
    force = np.ones(sim.m)
    force[j] = 100.0  # a muscle that is expensive in force units
    sim_, targets, H_m, v_bar = qp_data
    pb = ActivationProblem([MotionTarget(1.0), Effort(1e-6)], sim.model.exciter_names, force, targets, 0.01)
    costly = ActivationSolver(pb).solve(H_m, v_bar, np.zeros(sim.m)).a
    pb0 = ActivationProblem([MotionTarget(1.0), Effort(1e-6)], sim.model.exciter_names, np.ones(sim.m), targets, 0.01)
    cheap = ActivationSolver(pb0).solve(H_m, v_bar, np.zeros(sim.m)).a
    assert costly[j] < cheap[j]


def test_a_user_term_in_a_few_lines_changes_the_solution(qp_data):
    """The README's example: a term written outside the library."""

    class Reward(Term):
        """Reward one exciter linearly (negative cost)."""

        def __init__(self, name, weight):
            self.name, self.weight = name, weight

        def _objective(self, ctx):
            return -self.weight * ctx.a[ctx.index(self.name)]

    sim = qp_data[0]
    base = _solve(qp_data, [MotionTarget(1.0), L2(1e-4)]).a
    j = int(np.argmin(base))
    name = sim.model.exciter_names[j]
    rewarded = _solve(qp_data, [MotionTarget(1.0), L2(1e-4), Reward(name, 1e-3)]).a
    assert rewarded[j] > base[j] + 1e-3


def test_unknown_exciter_name_lists_the_valid_ones(qp_data):
    with pytest.raises(HydrostatError, match="UL_L, UL_R"):
        _solve(qp_data, [MotionTarget(1.0), Paralysis("GGP")])


def test_unknown_solver_lists_the_valid_ones(qp_data):
    sim, targets, *_ = qp_data
    pb = ActivationProblem([MotionTarget()], sim.model.exciter_names, np.ones(sim.m), targets, 0.01)
    with pytest.raises(HydrostatError, match="qpoases.*ipopt"):
        ActivationSolver(pb, "cplex")


def test_failing_solver_falls_back_and_logs(qp_data, monkeypatch):
    sim, targets, H_m, v_bar = qp_data
    pb = ActivationProblem([MotionTarget(1.0), L2(1e-4)], sim.model.exciter_names, np.ones(sim.m), targets, 0.01)
    s = ActivationSolver(pb, "osqp", fallbacks=("qpoases",))
    broken = ca.conic("broken", "osqp", pb.qp_structure, {"osqp": {"verbose": False, "max_iter": 1},
                                                          "error_on_fail": False})
    s._solvers["osqp"] = broken
    out = s.solve(H_m, v_bar, np.zeros(sim.m), step=3)
    assert out.solver == "qpoases" and out.failures
    assert any("osqp failed" in m for m in s.log) and any("fell back to qpoases" in m for m in s.log)


# -- tracking -----------------------------------------------------------------------
def _beam_for_tracking():
    return beam(longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0)


#: the beam's muscles are 10× weaker and it has 3 target rows, not 42: its
#: regulariser weight is correspondingly smaller (problems.tasks.controller_defaults)
BEAM = ControllerSettings(w_a=1e-5)


class _CentreTask:
    """A task's motion applied to one node (a target that the beam can reach exactly)."""

    def __init__(self, task, node):
        self.task, self.name, self.duration = task, task.name, task.duration
        self.nodes = np.array([node])

    def position(self, t):
        return np.asarray(self.task.position(t)).mean(axis=-2, keepdims=True)


@pytest.mark.parametrize("name", ["upward-bending", "left-lateral-bending", "protrusion"])
def test_beam_tip_follows_the_target(name):
    """The tip centre follows each task's path with RMS error < 10 % of the
    peak displacement, and the controlled run is reproduced open loop."""
    model = _beam_for_tracking()
    task = _CentreTask(get_task(name, model), beam_tip_centre(model))
    sim = Simulator(model)
    rec = track(sim, task, settings=BEAM, progress=False, frames=False)
    assert rec.rms_tip_error < 0.10 * rec.peak_displacement
    A = np.asarray(rec.activations)
    assert (A >= 0).all() and (A <= 1).all()
    states = replay(Simulator(model), rec)
    worst = max(np.abs(s.x - x).max() for s, x in zip(states, rec.positions))
    assert worst < 1e-6


def test_rigid_tip_face_targets_leave_a_shape_error():
    """All 25 tip-face nodes asked to translate rigidly: the beam must deform
    its cross-section (incompressible), so the error is small but not zero —
    the paper's observation for the tongue tip."""
    model = _beam_for_tracking()
    task = get_task("protrusion", model)
    rec = track(Simulator(model), task, settings=BEAM, progress=False, frames=False, warn_ratio=1.0)
    assert 0.02 * rec.peak_displacement < rec.rms_tip_error < 0.25 * rec.peak_displacement


def test_unreachable_target_gives_bounded_activations_and_a_warning():
    model = _beam_for_tracking()
    node = beam_tip_centre(model)
    far = model.mesh.nodes[node] + np.array([0.0, 0.0, 0.10])  # 10 cm above the tip

    class Far:
        name, duration, nodes = "far", 0.2, np.array([node])

        def position(self, t):
            s = min(t / 0.2, 1.0)
            return (1 - s) * model.mesh.nodes[[node]] + s * far[None]

    with pytest.warns(TrackingWarning, match="RMS tip error"):
        rec = track(Simulator(model), Far(), settings=BEAM, progress=False, frames=False)
    A = np.asarray(rec.activations)
    assert (A >= 0).all() and (A <= 1).all() and np.isfinite(A).all()
    assert A.max() == pytest.approx(1.0)  # it tries as hard as the bounds allow


@pytest.mark.parametrize("step_matrix", ["current", "lagged"])
def test_interrupted_run_continues_to_the_same_result(tmp_path, step_matrix):
    """A run stopped at step 12 and resumed from its directory ends where the uninterrupted run does, to
    rounding: the record keeps the simulator's continuation (λ, the constraint predictor's history, a lagged
    run's next matrix), not only positions, velocities and activations."""
    model = _beam_for_tracking()
    task = _CentreTask(get_task("upward-bending", model), beam_tip_centre(model))
    st = StepSettings(step_matrix=step_matrix)
    full = track(Simulator(model, st), task, settings=BEAM, steps=30, progress=False, frames=False)
    out = tmp_path / "run"
    track(Simulator(model, st), task, settings=BEAM, out=out, steps=12, progress=False, checkpoint_every=5)
    assert RunRecord.load(out).continuation["constraint_shifts"].shape[0] == 2
    resumed = track(Simulator(model, st), task, settings=BEAM, out=out, steps=30, progress=False, resume=True)
    assert resumed.n_steps == 30
    P, Q = np.asarray(resumed.positions), np.asarray(full.positions)
    np.testing.assert_allclose(P, Q, rtol=0, atol=1e-14 * np.abs(Q).max())
    header = (out / "activations.csv").read_text().splitlines()[0]
    assert header == "time," + ",".join(model.exciter_names)
    assert len((out / "activations.csv").read_text().splitlines()) == 31
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["peak_activation"]) == set(model.exciter_names)
    assert all(0 <= v <= 1 for v in summary["peak_activation"].values())
    assert summary["rms_tip_error_m"] > 0
    from hydrostat.output.vtk import read_pvd

    assert len(read_pvd(out / "frames.pvd")) == 31


def test_direction_targets_are_projections_of_node_targets(moving):
    """J_m is general: a row along direction d equals d · (the x, y, z rows) — an identity."""
    sim = moving
    node = int(sim.model.node_sets["tip"][0])
    d = np.array([0.3, -0.5, 0.8])
    xyz = Targets.of_nodes([node])
    along = Targets.along([node], d)
    J_xyz = xyz.matrix(sim.disc.n_nodes)[:, sim.disc.free_dofs_full]
    J_d = along.matrix(sim.disc.n_nodes)[:, sim.disc.free_dofs_full]
    _, H = _response(sim, sim.state.a)
    Hn = H[: sim.disc.n]
    np.testing.assert_allclose((J_d @ Hn)[0], (d / np.linalg.norm(d)) @ (J_xyz @ Hn), rtol=0,
                               atol=1e-12 * np.abs(J_xyz @ Hn).max())
    assert along.measure(sim.state.x)[0] == pytest.approx(sim.state.x[node] @ d / np.linalg.norm(d), abs=1e-15)
    with pytest.raises(HydrostatError, match="not in the mesh"):
        Targets.of_nodes([10 ** 6]).matrix(sim.disc.n_nodes)


# -- velocity targets from a reference's own derivative --------------------------------------
#: the sine marker path: amplitude (m), angular frequency (rad/s), sampling interval (s)
_SINE = (5e-3, 2 * np.pi * 2.0, 0.005)
_SINE_DIRECTION = np.array([0.6, 0.0, 0.8])


def _sine_task(model):
    """A marker task sampled at 200 Hz from p(t) = X + A sin(ωt) d, whose velocity Aω cos(ωt) d is known."""
    from hydrostat.data.markers import locate
    from hydrostat.data.taskfile import MarkerTask

    A, w, dt = _SINE
    mesh = model.mesh
    X = mesh.nodes[mesh.elements[-1]].mean(axis=0)
    mk = locate(mesh, X, "m")
    times = np.arange(0.0, 0.6 + 1e-9, dt)
    samples = X + A * np.sin(w * times)[:, None, None] * _SINE_DIRECTION
    task = MarkerTask("sine", (mk,), mesh.elements[[mk.element]], mk.weights()[None], np.array([mesh.n_nodes]),
                      times, samples, 0.6, ("xyz",), np.ones(1))
    return task, lambda t: A * w * np.cos(w * np.asarray(t))[..., None] * _SINE_DIRECTION


def test_velocity_targets_are_the_spline_derivative_at_each_step_midpoint():
    """Local, horizon and whole-movement targets all take ṗ*(t + h/2) from the spline.

    Tolerance: the interpolating cubic spline's derivative error is about
    (1/24) Δ³ max|p⁗| = (1/24) Δ³ A ω⁴ (6.5e-7 m/s here; ×3 for the not-a-knot
    end conditions). Differencing the positions instead would be off by
    (h²/24) A ω³ ≈ 4e-5 m/s, so the check tells the two apart.
    """
    from hydrostat.control.horizon import HorizonController, HorizonSettings
    from hydrostat.control.trajectory import TrajectoryProblem

    model = beam(divisions=(6, 2, 2))
    task, v_exact = _sine_task(model)
    A, w, dt = _SINE
    tol = 3 * dt ** 3 * A * w ** 4 / 24
    settings = ControllerSettings(w_a=1e-5, feedback_time=None)
    sim = Simulator(model)
    h = sim.settings.h
    ctl = task.controller(sim, settings=settings)
    assert ctl.targets.point_names == ["m"]  # the marker as one 3-D point (ParaView's points.pvd)
    assert np.allclose(ctl.targets.points(model.mesh.nodes), task.rest_positions(model), rtol=0, atol=1e-15)
    for t in (0.1, 0.245, 0.37, 0.495):
        v = ctl.target_velocity(t, sim.state.x)
        assert np.abs(v - v_exact(t + h / 2)).max() < tol
    for t in (0.245, 0.495):  # midpoints where |p⃛| = Aω³ is largest
        mean = (task.reference(t + h) - task.reference(t)) / h
        assert np.abs(mean - v_exact(t + h / 2)).max() > 10 * tol  # what differencing would give
    hz = HorizonController.for_task(sim, task, settings=settings, horizon=HorizonSettings(n_stages=4))
    V, _ = hz.stage_targets(0.1, sim.state.x, 4)
    assert np.abs(V - v_exact(0.1 + h * (np.arange(4) + 0.5))).max() < tol
    pb = TrajectoryProblem(Simulator(model), task, controller=settings, steps=50)
    assert pb.targets.labels == ctl.targets.labels  # the markers' rows, not node rows
    assert np.abs(pb.stage_velocity[5:45] - v_exact(h * (np.arange(5, 45) + 0.5))).max() < tol


def test_built_in_tasks_keep_differenced_velocity_targets():
    """A task without a velocity gets exactly (p*(t + h) − p*(t))/h, bit for bit."""
    model = beam(divisions=(6, 2, 2))
    sim = Simulator(model)
    ctl = TrackingController.for_task(sim, get_task("upward-bending", model),
                                      settings=ControllerSettings(feedback_time=None))
    assert ctl.reference_velocity is None
    h = sim.settings.h
    for t in (0.0, 0.13, 0.5, 0.99):
        assert np.array_equal(ctl.target_velocity(t, sim.state.x), (ctl.reference(t + h) - ctl.reference(t)) / h)


def _column_counts(sim, monkeypatch):
    """Columns of every solve of ``sim``'s linear solver, recorded as they happen."""
    counts = []
    solve = type(sim.solver).solve

    def recording(self, B, refine=True):
        counts.append(1 if np.ndim(B) == 1 else np.shape(B)[1])
        return solve(self, B, refine)

    monkeypatch.setattr(type(sim.solver), "solve", recording)
    return counts


@pytest.mark.parametrize("step_matrix", ["current", "lagged"])
def test_adjoint_response_tracks_as_the_direct_one_with_k_back_solves(monkeypatch, step_matrix):
    """One target row (the tip centre's z) and 7 activations: the adjoint response solves x₀ and the row
    (2 columns, with the predicted shift 3) and then the step taken (1), where the direct one solves m + 1;
    the runs differ by what the unrefined responses' ~1e-7 relative error moves: the activations (measured
    2e-7 of the largest) and through them the positions (4e-9 of the largest coordinate)."""
    model = _beam_for_tracking()
    task = get_task("upward-bending", model)
    node = beam_tip_centre(model)
    targets = Targets.of_nodes([node], axes="z")
    reference = lambda t: np.asarray(task.position(t)).mean(axis=-2)[2:3]  # noqa: E731
    runs = {}
    for mode in ("direct", "adjoint"):
        sim = Simulator(model, StepSettings(step_matrix=step_matrix))
        ctl = TrackingController(sim, targets, reference, settings=ControllerSettings(w_a=1e-5, target_response=mode))
        assert ctl.adjoint == (mode == "adjoint")
        for k in range(3):
            ctl.step(k)
        counts = _column_counts(sim, monkeypatch)
        steps = [ctl.step(k) for k in range(3, 15)]
        monkeypatch.undo()
        runs[mode] = (np.array([s.a for s in steps]), np.array([s.state.x for s in steps]), counts)
    a_direct, x_direct, c_direct = runs["direct"]
    a_adjoint, x_adjoint, c_adjoint = runs["adjoint"]
    m = len(model.exciter_names)
    assert max(c_direct) == m + 2 and max(c_adjoint) == 1 + 1 + 1  # x₀, the row, the predicted shift
    assert np.abs(a_adjoint - a_direct).max() < 1e-6 * max(np.abs(a_direct).max(), 1e-3)
    assert a_direct.max() > 0.01  # (the beam moves: the comparison is not between two rests)
    assert np.abs(x_adjoint - x_direct).max() < 1e-7 * np.abs(x_direct).max()


def test_the_adjoint_step_taken_is_the_direct_response_at_the_chosen_activations():
    """Before the finish refines it, the adjoint path's step (one solve at the chosen a) is x₀ + H a of the
    direct response, to the unrefined solves' accuracy; its prediction J_m u⁺ too."""
    model = _beam_for_tracking()
    task = get_task("upward-bending", model)
    node = beam_tip_centre(model)
    reference = lambda t: np.asarray(task.position(t)).mean(axis=-2)[2:3]  # noqa: E731
    sim = Simulator(model)
    ctl = TrackingController(sim, Targets.of_nodes([node], axes="z"), reference,
                             settings=ControllerSettings(w_a=1e-5, target_response="adjoint"))
    for k in range(4):
        ctl.step(k)
    a_prev = sim.state.a
    ls = sim.linearise(stiffness_activation=a_prev)
    qp, x, predicted, _ = ctl._choose(ls, a_prev, 4)
    x0, H = ls.activation_response(refine=False)
    direct = x0 + H @ qp.a
    assert qp.a.max() > 0.01
    assert np.abs(x - direct).max() <= 1e-6 * np.abs(direct).max()
    J_u = ctl.J @ direct[: sim.disc.n]
    assert np.abs(predicted - J_u).max() <= 1e-6 * np.abs(J_u).max()


def test_auto_target_response_takes_the_adjoint_for_few_rows_only():
    """The built-in tongue's 11 activations: k = m − ADJOINT_MARGIN = 3 rows (one point) take the adjoint
    response, 4 rows the direct one; 'direct' is kept as asked."""
    from hydrostat.control.controller import ADJOINT_MARGIN
    from problems import get_model_with_exciters

    sim = Simulator(get_model_with_exciters("tongue", "bilateral"))
    k = sim.m - ADJOINT_MARGIN
    assert k == 3

    def controller(targets, **kw):
        return TrackingController(sim, targets, lambda t: np.zeros(len(targets.labels)), **kw)

    assert controller(Targets.of_nodes([0])).adjoint
    assert not controller(Targets.of_nodes([0, 1], axes="xy")).adjoint
    assert not controller(Targets.of_nodes([0]), settings=ControllerSettings(target_response="direct")).adjoint


def test_adjoint_response_is_refused_where_the_full_response_is_needed():
    from hydrostat.control.horizon import HorizonController
    from hydrostat.control.stiffness import StiffnessTarget
    from hydrostat.validate import ParameterError

    model = _beam_for_tracking()
    node = beam_tip_centre(model)
    targets = Targets.of_nodes([node], axes="z")
    ref = lambda t: np.zeros(1)  # noqa: E731
    adjoint = ControllerSettings(target_response="adjoint")
    stiff = [MotionTarget(), L2(1e-5), StiffnessTarget([node], (0, 0, 1), 1.0)]
    with pytest.raises(HydrostatError, match="target_response='direct'"):
        TrackingController(Simulator(model), targets, ref, terms=stiff, settings=adjoint)
    assert not TrackingController(Simulator(model), targets, ref, terms=stiff).adjoint  # auto: direct
    with pytest.raises(HydrostatError, match="horizon"):
        HorizonController(Simulator(model), targets, ref, settings=adjoint)
    with pytest.raises(ParameterError, match="target_response"):
        ControllerSettings(target_response="adjiont")


def test_the_reference_is_read_once_per_time_and_step_and_afresh_each_step():
    """A step asks for p*(t_k) and p*(t_{k+1}) several times: each is evaluated once; a reference that
    changes between steps (a target dragged by a user) is read anew at the next step."""
    model = _beam_for_tracking()
    node = beam_tip_centre(model)
    calls = []
    offset = [0.0]

    def reference(t):
        calls.append(t)
        return model.mesh.nodes[node] + np.array([0.0, 0.0, offset[0]])

    sim = Simulator(model)
    ctl = TrackingController(sim, Targets.of_nodes([node]), reference, settings=BEAM)
    first = ctl.step(0)
    assert len(calls) == len(set(calls)) == 2  # t_0 and t_1
    offset[0] = 1e-3
    second = ctl.step(1)
    assert second.target[2] - first.target[2] == pytest.approx(1e-3, rel=1e-12)
    h = sim.settings.h
    assert sorted(calls) == pytest.approx([0.0, h, h, 2 * h])  # t_1 once in each step
    with pytest.raises(ValueError):
        second.target[0] = 0.0  # (the values are shared within the step: read-only)


def test_a_target_on_fixed_nodes_is_refused_by_its_label():
    """Nothing the muscles do moves a fixed node: tracking it would only end in a tracking warning."""
    model = beam()
    fixed = int(model.fixed_nodes[0])
    sim = Simulator(model)
    hold = lambda t: np.zeros(6)  # noqa: E731
    with pytest.raises(HydrostatError, match=rf"3 target row\(s\) cannot move: {fixed}\.x, {fixed}\.y, {fixed}\.z"):
        TrackingController(sim, Targets.of_nodes([beam_tip_centre(model), fixed]), hold)
    TrackingController(sim, Targets.of_nodes([beam_tip_centre(model)]), lambda t: np.zeros(3))


def test_a_model_without_exciters_is_refused_by_the_controller():
    """(a run of one once went through every step and died at saving its activations)"""
    import dataclasses

    from hydrostat.fe.muscles import MuscleSystem

    model = dataclasses.replace(beam(), muscles=MuscleSystem([]))
    with pytest.raises(HydrostatError, match="has no exciters"):
        TrackingController(Simulator(model), Targets.of_nodes([beam_tip_centre(model)]), lambda t: np.zeros(3))
