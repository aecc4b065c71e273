"""Whole-movement optimisation: the implicit step, its adjoint, the problem's checks."""
import casadi as ca
import numpy as np
import pytest

from hydrostat.control.controller import ControllerSettings
from hydrostat.control.terms import Bounds, MotionTarget
from hydrostat.control.trajectory import TrajectoryProblem, TrajectorySettings, grid_matrix
from hydrostat.errors import HydrostatError
from hydrostat.fe.implicit import ImplicitStep
from hydrostat.fe.step import Simulator
from hydrostat.fe.symbolic import step_residual
from hydrostat.validate import ParameterError
from problems.beam import beam
from problems.tasks import get_task

BEAM = ControllerSettings(w_a=1e-5)


@pytest.fixture(scope="module")
def small():
    model = beam(divisions=(4, 2, 2), longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0)
    return model, get_task("upward-bending", model)


def test_implicit_step_solves_the_symbolic_residual_with_its_exact_jacobian_and_adjoint(small, rng):
    model, _ = small
    sim = Simulator(model)
    a = rng.uniform(0, 1, sim.m)
    for _ in range(3):
        sim.step(a)
    d = sim.disc
    imp = ImplicitStep(d, sim.settings.h)
    x, u = sim.state.x, d.reduce(sim.state.u.ravel())
    sol = imp.solve(x, u, a)
    n, nc = d.n, d.n_constraints
    q = d.reduce(x.ravel())
    R = step_residual(d, sim.settings.h)
    un, lm, qq, uu, aa = (ca.MX.sym(s, k) for s, k in (("un", n), ("lm", nc), ("q", n), ("u", n), ("a", sim.m)))
    r = ca.vertcat(*R(qq, uu, un, lm, aa, np.zeros(n)))
    F = ca.Function("F", [qq, uu, un, lm, aa], [r] + [ca.jacobian(r, v) for v in (ca.vertcat(un, lm), qq, uu, aa)])
    r0, Jw, Jq, Ju, Ja = F(q, u, sol.w[:n], -sol.w[n:], a)
    r0 = np.asarray(r0).ravel()
    assert np.abs(r0).max() <= 1e-10 * sol.scale
    Jw, Jq, Ju, Ja = (np.asarray(ca.densify(v)) for v in (Jw, Jq, Ju, Ja))
    Jw[:, n:] *= -1  # unknowns (u⁺, ν = −λ)
    J, _ = imp.jacobian(sol)
    assert np.abs(J.toarray() - Jw).max() <= 1e-12 * np.abs(Jw).max()
    b = rng.standard_normal(n)
    mu = np.linalg.solve(Jw.T, -np.r_[b, np.zeros(nc)])
    for got, ref in zip(imp.adjoint(sol, b), (Jq.T @ mu, Ju.T @ mu, Ja.T @ mu)):
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9 * np.abs(ref).max())


def test_adjoint_gradient_matches_central_differences_of_the_simulation(small, rng):
    """10 steps on the beam. Central differences with step ε err by O(ε²) (truncation) plus
    O(δ/ε) from the step's residual tolerance δ = 1e-11 relative; at ε = 1e-5 both are ≲ 1e-7."""
    model = beam(divisions=(4, 2, 2))
    pb = TrajectoryProblem(Simulator(model), get_task("upward-bending", model), controller=BEAM, steps=10)
    alpha = rng.uniform(0.05, 0.4, pb.n_variables)
    ev = pb.evaluate(alpha)
    d = rng.standard_normal(pb.n_variables)
    eps = 1e-5
    fd = (pb.evaluate(alpha + eps * d, False).objective - pb.evaluate(alpha - eps * d, False).objective) / (2 * eps)
    assert abs(fd - ev.gradient @ d) <= 1e-6 * abs(fd)
    assert pb.forward_simulations == 3 and pb.adjoint_simulations == 1


def test_tangents_match_central_differences_without_stiffness_damping(rng):
    """With β = 0 the tangents of the implicit map are exact (R_q has no omitted term): central
    differences (ε = 1e-6: truncation O(ε²), residual noise O(1e-11/ε)) agree to 1e-6. With the
    beam's β they omit hβ ∂(K_t u⁺)/∂q, a bounded model error the Hessian tolerates (< 20 % here)."""
    import dataclasses

    from hydrostat.fe.model import RayleighDamping

    for beta, tol in ((0.0, 1e-6), (0.03, 0.2)):
        model = dataclasses.replace(beam(divisions=(4, 2, 2)), damping=RayleighDamping(40.0, beta))
        pb = TrajectoryProblem(Simulator(model), get_task("upward-bending", model), controller=BEAM,
                               settings=TrajectorySettings(grid=0.02), steps=10)
        alpha = rng.uniform(0.05, 0.4, pb.n_variables)
        Tv, Tp = pb.sensitivities(pb.simulate(pb.activations(alpha)))
        d, eps = rng.standard_normal(pb.n_variables), 1e-6

        def run(al):
            steps = pb.simulate(pb.activations(al))
            return (np.array([pb.J @ s.w[:pb.disc.n] for s in steps]),
                    np.array([pb.targets.measure(s.x_next) for s in steps]))

        (vp, pp), (vm, pm) = run(alpha + eps * d), run(alpha - eps * d)
        for fd, T in (((vp - vm) / (2 * eps), Tv), ((pp - pm) / (2 * eps), Tp)):
            assert np.abs(fd - T @ d).max() <= tol * np.abs(fd).max()


def test_gauss_newton_hessian_is_the_stage_hessians_through_the_tangents(small, rng):
    """Gauss–Newton equals Σ_j T_jᵀ ∇²ℓ_j T_j assembled independently (dense T from the tangents and
    the a-selectors), to rounding; it is symmetric positive semi-definite."""
    model, task = small
    pb = TrajectoryProblem(Simulator(model), task, controller=BEAM, settings=TrajectorySettings(grid=0.02),
                           steps=6)
    alpha = rng.uniform(0.05, 0.4, pb.n_variables)
    steps = pb.simulate(pb.activations(alpha))
    H = pb.gauss_newton(alpha, steps)
    Tv, Tp = pb.sensitivities(steps)
    Z = pb.stage_quantities(pb.activations(alpha), steps)
    m, K = pb.m, pb.n_steps
    ref = np.zeros_like(H)
    for j in range(K):
        Ta = np.kron(pb.B[j], np.eye(m))
        Tap = np.kron(pb.B[j - 1], np.eye(m)) if j else np.zeros_like(Ta)
        T = np.vstack([Ta, Tap, Tv[j], Tp[j]])
        fn = pb.stages.stage(j).objective
        Hj = np.asarray(ca.densify(fn(Z[j], pb.stage_pi[j])[2]))
        ref += T.T @ Hj @ T
    np.testing.assert_allclose(H, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    assert np.linalg.eigvalsh(H).min() >= -1e-12 * np.abs(H).max()


def test_control_grid_is_piecewise_linear_and_must_divide_the_movement():
    B = grid_matrix(10, 0.01, 0.05)
    assert B.shape == (10, 3)
    np.testing.assert_allclose(B.sum(axis=1), 1.0)
    np.testing.assert_allclose(B[:, 0], [1, 0.8, 0.6, 0.4, 0.2, 0, 0, 0, 0, 0])
    assert np.array_equal(grid_matrix(4, 0.01, None), np.eye(4))
    with pytest.raises(ParameterError, match="grid = 0.03"):
        grid_matrix(10, 0.01, 0.03)
    with pytest.raises(ParameterError, match="grid = 0.015"):
        grid_matrix(10, 0.01, 0.015)


def test_grid_not_dividing_the_movement_is_refused_by_the_problem(small):
    model, task = small
    with pytest.raises(HydrostatError, match="grid = 0.04"):
        TrajectoryProblem(Simulator(model), task, settings=TrajectorySettings(grid=0.04), controller=BEAM, steps=10)


@pytest.mark.parametrize("kw, name", [(dict(method="sqp"), "method"), (dict(tol=-1.0), "tol"), (dict(decrease_tol=-1e-6), "decrease_tol"),
                                      (dict(max_iter=-3), "max_iter"), (dict(grid=0.0), "grid"),
                                      (dict(hessian="exact"), "hessian"), (dict(warm_start="best"), "warm_start"),
                                      (dict(hessian="bfgs", method="full"), "hessian"),
                                      (dict(hessian="gauss-newton", optimiser="lbfgsb"), "hessian"),
                                      (dict(method="full", optimiser="lbfgsb"), "optimiser"),
                                      (dict(optimiser="lbfgsb", decrease_tol=1e-4), "decrease_tol"),
                                      (dict(method="full", decrease_tol=1e-4), "decrease_tol"),
                                      (dict(max_iter=2.5), "max_iter")])
def test_bad_settings_name_the_value(kw, name):
    with pytest.raises(ParameterError, match=name):
        TrajectorySettings(**kw)


def test_a_whole_float_iteration_limit_is_stored_as_an_integer():
    assert type(TrajectorySettings(max_iter=3.0).max_iter) is int
    assert TrajectorySettings(method="full", optimiser="ipopt").optimiser == "ipopt"


def test_infeasible_bounds_name_the_exciter_and_values(small):
    model, task = small
    terms = [MotionTarget(1.0, quantity="position"), Bounds(lower={"TRANS": 0.6}), Bounds(upper={"TRANS": 0.2})]
    with pytest.raises(HydrostatError, match="TRANS"):
        TrajectoryProblem(Simulator(model), task, terms=terms, controller=BEAM, steps=4)


def test_terms_with_per_step_data_are_refused_with_the_controllers_to_use(small):
    """A stiffness target is a first-order model about one factorised step; the whole movement has none per
    stage, so the problem refuses the term by name and says where it works."""
    from hydrostat.control.stiffness import StiffnessTarget

    model, task = small
    terms = [MotionTarget(1.0, quantity="position"), StiffnessTarget(model.node_sets["tip"], (0, 0, 1), 1.0)]
    with pytest.raises(HydrostatError, match=r"StiffnessTarget .*TrackingController.*HorizonController"):
        TrajectoryProblem(Simulator(model), task, terms=terms, controller=BEAM, steps=4)


def test_reduced_method_refuses_constraint_terms(small):
    model, task = small
    terms = [MotionTarget(1.0, quantity="position", mode="constraint", stages="terminal")]
    with pytest.raises(HydrostatError, match="method='full'"):
        TrajectoryProblem(Simulator(model), task, terms=terms, controller=BEAM, steps=4)


# -- the optimisation itself ------------------------------------------------------------------
from hydrostat.output.optimise import CHECKPOINT, optimise  # noqa: E402

SMALL_W = ControllerSettings(w_a=1e-3)


def _optimise(model, task, steps, **kw):
    out = kw.pop("out", None)
    settings = TrajectorySettings(**{"max_iter": 60, "tol": 1e-7, **kw})
    return optimise(Simulator(model), task, settings=settings, controller=SMALL_W, steps=steps, progress=False,
                    out=out, frames=False)


@pytest.fixture(scope="module")
def optimised(small, tmp_path_factory):
    model, task = small
    out = tmp_path_factory.mktemp("opt") / "run"
    return (*_optimise(model, task, 5, out=out), out)


def test_optimum_beats_its_local_warm_start_holds_bounds_and_is_stationary(optimised, small):
    """The local controller lags its target (velocity tracking with feedback), so the whole-movement
    optimum of the same objective is strictly lower than its warm start; the answer is inside the bounds
    and its projected gradient ‖α − Π(α − ∇Ĵ)‖∞ is below the stated tolerance."""
    record, result, _ = optimised
    assert result.status == "Solve_Succeeded" and result.success
    assert result.objective < 0.99 * result.objective_start
    assert result.stationarity <= result.tol == 1e-7
    A = np.asarray(record.activations)
    assert (A >= 0).all() and (A <= 1).all() and A.max() > 1e-3
    assert (A == 0).any()  # idle muscles stay exactly at their bound (an active-set step, no interior push)
    h = np.asarray(result.objective_history)
    assert h[0] == pytest.approx(1.0) and (np.diff(h) <= 1e-12).all()  # monotone: every step passed the line search


def test_optimisation_json_and_resume(optimised, small):
    import json

    record, result, out = optimised
    info = json.loads((out / "optimisation.json").read_text())
    for key in ("status", "iterations", "objective", "objective_start", "objective_history", "stationarity", "tol",
                "wall_time_s", "forward_simulations", "adjoint_simulations"):
        assert key in info, key
    assert info["iterations"] == result.iterations and info["forward_simulations"] >= 1
    assert (out / CHECKPOINT).is_file() and (out / "activations.csv").is_file()
    model, task = small
    again, res2 = optimise(Simulator(model), task, settings=TrajectorySettings(max_iter=60, tol=1e-7),
                           controller=SMALL_W, steps=5, progress=False, out=out, frames=False, resume=True)
    # resumed from the optimum: converged at once, same point
    assert res2.iterations - result.iterations <= 1
    np.testing.assert_allclose(np.asarray(again.activations), np.asarray(record.activations), rtol=0, atol=1e-9)


def test_resume_refuses_another_problem_of_the_same_size(optimised, small, tmp_path):
    """The checkpoint keeps its problem: another weight, another task or another model with as many
    variables is refused by name (it was continued, and its history mixed two objectives); how the problem
    is solved (optimiser, iterations, tolerances) may change."""
    import shutil

    from hydrostat.errors import HydrostatError

    model, task = small
    out = tmp_path / "run"
    shutil.copytree(optimised[2], out)

    def resume(controller=SMALL_W, task=task, model=model, **kw):
        settings = TrajectorySettings(**{"max_iter": 60, "tol": 1e-7, **kw})
        return optimise(Simulator(model), task, settings=settings, controller=controller, steps=5,
                        progress=False, out=out, frames=False, resume=True)

    with pytest.raises(HydrostatError, match=r"controller\.w_a: checkpoint 0\.001, now 0\.01.*drop --resume"):
        resume(controller=ControllerSettings(w_a=1e-2))
    with pytest.raises(HydrostatError, match=r"task content hash differs"):
        resume(task=get_task("protrusion", model))
    stiffer = beam(divisions=(4, 2, 2), longitudinal_force=3.0, transverse_force=2.0, vertical_force=2.0)
    with pytest.raises(HydrostatError, match=r"model content hash differs"):
        resume(model=stiffer, task=get_task("upward-bending", stiffer))
    with pytest.raises(HydrostatError, match=r"trajectory\.step_tol"):
        resume(step_tol=1e-9)
    _, res = resume(optimiser="lbfgsb", max_iter=70)  # the same problem, solved on: taken
    assert res.iterations - optimised[1].iterations <= 2
    from hydrostat.output.run import RunRecord

    assert RunRecord.load(out).settings["provenance"]["model_hash"] == optimised[0].settings["provenance"]["model_hash"]


def test_replay_of_an_optimised_run_follows_the_implicit_map(optimised, small):
    """An optimised record replays on the map it was optimised on: positions to the step tolerance
    (1e-11 relative residual ⇒ ≲ 1e-12 m on a 60 mm beam), not the linearised step's O(h²) drift."""
    from hydrostat.output.run import RunRecord, replay

    model, _ = small
    record = RunRecord.load(optimised[2])
    states = replay(Simulator(model), record)
    got = np.array([s.x for s in states])
    np.testing.assert_allclose(got, np.asarray(record.positions), rtol=0, atol=1e-10)


def test_model_decrease_stop_is_near_the_optimum(optimised, small):
    """The Newton-decrement stop: where the QP model predicts a decrease ≤ δ·J, J − J* ≈ that decrease for
    a model exact to second order, and Gauss–Newton's is close to it on this small-residual problem; checked
    at δ = 1e-6 against the projected-gradient optimum (tol 1e-7), with a factor 10 for the model's error."""
    model, task = small
    _, ref, _ = optimised
    _, res = _optimise(model, task, 5, tol=1e-12, decrease_tol=1e-6)
    assert res.status == "Solve_Succeeded" and res.model_decrease <= 1e-6
    assert res.iterations < ref.iterations
    assert ref.objective * (1 - 1e-9) <= res.objective <= ref.objective * (1 + 1e-5)


@pytest.mark.parametrize("optimiser", ["lbfgsb", "ipopt"])
def test_other_reduced_optimisers_reach_the_same_point(optimised, small, optimiser):
    model, task = small
    _, ref, _ = optimised
    # Ipopt's interior point, started on the bounds (bound_push 1e-8), reaches the SQP's objective to
    # ~1e-9 within ~120 iterations but then crawls towards its own tol: the objective is what is compared
    _, res = _optimise(model, task, 5, optimiser=optimiser, max_iter=150 if optimiser == "ipopt" else 300, tol=1e-6)
    assert res.objective <= ref.objective * (1 + 1e-4)
    assert res.objective >= ref.objective * (1 - 1e-9)  # the SQP point is the minimum
    if optimiser == "lbfgsb":  # its projected gradient is the stationarity measure: tol is its own stop
        assert res.success and res.stationarity <= res.tol  # 2.7e-6 while it ignored tol (scipy's name: gtol)


@pytest.mark.slow
def test_full_space_transcription_agrees_with_the_reduced_method():
    """Direct transcription of step_residual (Ipopt, exact Hessian) and the reduced method (simulation +
    adjoint, SQP) solve the same problem: objective to 1e-6 relative and activations to 1e-5 (both solved to
    a stationarity of 1e-7 or better; they agree to ~1e-9). On an 8-hex beam over 2 steps, whose second step
    depends on the first: the transcription's exact Hessian through CasADi's MX graph costs ~1.5 s an
    iteration here, and ~13 s on the 16-hex beam over 5 steps."""
    model = beam(divisions=(2, 2, 2), longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0)
    task = get_task("upward-bending", model)
    _, red = _optimise(model, task, 2)
    _, full = _optimise(model, task, 2, method="full", tol=1e-8, max_iter=100)
    assert red.success and full.success
    assert red.alpha.max() > 1e-3  # (4.2e-3: some muscle works, the agreement is not of two zeros)
    assert abs(full.objective - red.objective) <= 1e-6 * red.objective
    np.testing.assert_allclose(full.alpha, red.alpha, rtol=0, atol=1e-5)


