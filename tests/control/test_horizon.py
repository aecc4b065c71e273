"""The receding horizon: its prediction, its condensed QP, and its agreement with the local controller."""

import casadi as ca
import numpy as np
import pytest

from hydrostat.control.controller import ControllerSettings, TrackingController
from hydrostat.control.criteria import MinMax
from hydrostat.control.horizon import CondensedQP, HorizonController, HorizonSettings, HorizonSolver
from hydrostat.control.prediction import horizon_response
from hydrostat.control.qp import SOLVERS
from hydrostat.control.stages import StageTerms
from hydrostat.control.targets import Targets
from hydrostat.control.terms import L2, ActivationRate, Bounds, Constraint, Effort, MotionTarget, Term
from hydrostat.errors import HydrostatError
from hydrostat.fe.step import Simulator, StepSettings
from hydrostat.output.run import track
from hydrostat.validate import ParameterError
from problems import get_model_with_exciters
from problems.beam import beam
from problems.tasks import controller_defaults, get_task

BEAM = ControllerSettings(w_a=1e-5)


def _beam():
    return beam(longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0)


@pytest.fixture(scope="module")
def beam_case():
    model = _beam()
    return model, get_task("upward-bending", model), BEAM


@pytest.fixture(scope="module")
def tongue_case():
    model = get_model_with_exciters("tongue", "bilateral")
    return model, get_task("protrusion", model), ControllerSettings(**controller_defaults(model))


def _local_run(case, solver, steps):
    model, task, settings = case
    settings = ControllerSettings(**{**settings.__dict__, "solver": solver, "fallbacks": ()})
    ctl = TrackingController.for_task(Simulator(model), task, settings=settings)
    return settings, [ctl.step(k).a for k in range(steps)]


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("case", ["beam_case", "tongue_case"])
def test_one_stage_horizon_reproduces_the_local_controller(case, solver, request):
    """N = 1 with the local controller's own terms is the same QP, built by another path (stage
    functions, numeric condensing, casadi.conic): activations agree step by step to 1e-8 for every
    solver (the solvers' own tolerances are 1e-10 on a problem scaled to unit Hessian)."""
    case = request.getfixturevalue(case)
    model, task, _ = case
    steps = 6
    settings, local = _local_run(case, solver, steps)
    terms = [MotionTarget(settings.w_m), L2(settings.w_a)]
    hz = HorizonController.for_task(Simulator(model), task, terms=terms, settings=settings,
                                    horizon=HorizonSettings(n_stages=1))
    for k in range(steps):
        step = hz.step(k)
        assert step.qp.solver == solver
        np.testing.assert_allclose(step.a, local[k], rtol=0, atol=1e-8, err_msg=f"step {k}")
    assert max(a.max() for a in local) > 1e-3  # muscles are active: the comparison is not trivial


def test_prediction_is_the_derivative_of_the_nonlinear_simulation_at_rest():
    """At rest the frozen linearisation is the exact first-order model of N nonlinear steps: a unit
    activation of muscle j in stage i moves the targets at stage l ≥ i by Hp[l − i] (Toeplitz), checked
    against Richardson-extrapolated one-sided differences of the full simulation (error O(δ²))."""
    model = beam(divisions=(6, 2, 2), longitudinal_force=0.3, transverse_force=0.3, vertical_force=0.3)
    sim = Simulator(model, StepSettings(fibre_stiffness="exact"))
    targets = Targets.of_nodes(model.node_sets["tip"][:3])
    J = targets.matrix(sim.disc.n_nodes)[:, sim.disc.free_dofs_full]
    N = 4
    ls = sim.linearise(stiffness_activation=np.zeros(sim.m))
    p0 = targets.measure(sim.state.x)
    R = horizon_response(ls, J, p0, N)
    rest = sim.state.copy()

    def simulate(i, j, delta):
        sim.state = rest.copy()
        out = []
        for s in range(N):
            a = np.zeros(sim.m)
            if s == i:
                a[j] = delta
            out.append(targets.measure(sim.step(a, stiffness_activation=np.zeros(sim.m)).x))
        return np.array(out)

    free = simulate(0, 0, 0.0)
    np.testing.assert_allclose(R.p_free, free, rtol=0, atol=1e-12)  # at rest nothing moves
    scale = np.abs(R.Hp).max()
    for i, j in [(0, 0), (1, 4), (2, 5)]:
        d = 1e-3
        D1 = (simulate(i, j, d) - free) / d
        D2 = (simulate(i, j, d / 2) - free) / (d / 2)
        fd = 2 * D2 - D1
        for l in range(i, N):
            np.testing.assert_allclose(fd[l], R.Hp[l - i][:, j], rtol=0, atol=1e-5 * scale, err_msg=f"{i},{j},{l}")
        assert np.abs(fd[:i]).max(initial=0) < 1e-12  # causality: nothing moves before the activation


class _SumCap(Term):
    """Σ_i a_i ≤ cap at every stage: an affine user constraint."""

    def __init__(self, cap):
        self.cap = cap

    def _constraints(self, ctx):
        return [Constraint(ca.sum1(ctx.a), np.array([-np.inf]), np.array([self.cap]))]


class _TotalActivation(Term):
    """(w/2) (Σ_j Σ_i a_ij)²: a whole-trajectory term (couples all stages)."""

    def __init__(self, weight):
        self.weight = weight

    def _trajectory(self, stages):
        s = sum(ca.sum1(c.a) for c in stages)
        return 0.5 * self.weight * s * s


def test_condensed_qp_is_the_terms_evaluated_on_the_prediction(beam_case):
    """Identity: ½AᵀQA + cᵀA + const equals the terms' objective evaluated directly on z_j = T_j A + t_j,
    at random activations, including an activation-rate, an effort, a terminal and a whole-trajectory term."""
    model, task, settings = beam_case
    sim = Simulator(model)
    ctl = HorizonController.for_task(sim, task, settings=settings, horizon=HorizonSettings(n_stages=5))
    for k in range(3):
        ctl.step(k)
    terms = [MotionTarget(3.0, quantity="position"), MotionTarget(0.5), ActivationRate(0.1), Effort(1e-3),
             MotionTarget(7.0, quantity="position", stages="terminal"), _TotalActivation(0.2), L2(0.01)]
    stages = StageTerms(terms, model.exciter_names, ctl.exciter_max_force(), ctl.targets, sim.settings.h, 5, "horizon")
    cqp = CondensedQP(stages)
    ls = sim.linearise(stiffness_activation=sim.state.a)
    R = horizon_response(ls, ctl.J, ctl.targets.measure(sim.state.x), 5)
    T, t = cqp.stage_maps(R, sim.state.a)
    V, P = ctl.stage_targets(sim.state.t, sim.state.x, 5)
    pi = stages.stage_data(V, P, sim.state.t)
    Q, c, const, *_ = cqp.assemble(T, t, pi)
    rng = np.random.default_rng(3)
    for _ in range(3):
        A = rng.uniform(0, 1, cqp.nx)
        Z = [T[j] @ A + t[j] for j in range(5)]
        direct = sum(float(stages.stage(j).objective(Z[j], pi[j])[0]) for j in range(5))
        direct += float(stages.trajectory(np.concatenate(Z), pi.ravel())[0])
        # and by hand for the paper's terms, independent of the stage functions
        m = sim.m
        a = A.reshape(5, m)
        assert np.allclose(Z[4][:m], a[4]) and np.allclose(Z[0][m:2 * m], sim.state.a)
        condensed = 0.5 * A @ Q @ A + c @ A + const
        assert condensed == pytest.approx(direct, rel=1e-10)


def test_constraint_terms_hold_at_every_stage(beam_case):
    model, task, settings = beam_case
    ctl = HorizonController.for_task(Simulator(model), task, settings=settings,
                                     terms=[MotionTarget(1.0 / 0.01 ** 2, quantity="position"), L2(1e-5),
                                            _SumCap(0.05)], horizon=HorizonSettings(n_stages=4))
    for k in range(8):
        step = ctl.step(k)
        assert (step.qp.plan.sum(axis=1) <= 0.05 + 1e-8).all()
    assert step.qp.plan.sum(axis=1).max() == pytest.approx(0.05, abs=1e-6)  # the cap binds


def test_stride_applies_the_stored_plan_between_replans(beam_case):
    model, task, settings = beam_case
    ctl = HorizonController.for_task(Simulator(model), task, settings=settings,
                                     horizon=HorizonSettings(n_stages=5, stride=3))
    steps = [ctl.step(k) for k in range(7)]
    assert [s.qp.solver == "plan" for s in steps] == [False, True, True, False, True, True, False]
    np.testing.assert_array_equal(steps[1].a, steps[0].qp.plan[1])
    np.testing.assert_array_equal(steps[2].a, steps[0].qp.plan[2])


def test_near_the_end_the_horizon_holds_or_shrinks(beam_case):
    """'hold' keeps N stages whose targets past the movement's end are its final position; 'shrink'
    plans only the steps left."""
    model, task, settings = beam_case
    n_steps = 10
    hold = HorizonController.for_task(Simulator(model), task, settings=settings,
                                      horizon=HorizonSettings(n_stages=4), n_steps=n_steps)
    shrink = HorizonController.for_task(Simulator(model), task, settings=settings,
                                        horizon=HorizonSettings(n_stages=4, end="shrink"), n_steps=n_steps)
    assert [hold.stages_at(k) for k in range(6, 10)] == [4, 4, 4, 4]
    assert [shrink.stages_at(k) for k in range(6, 10)] == [4, 3, 2, 1]
    t_end = task.duration
    _, P = hold.stage_targets(t_end - 0.01, hold.sim.state.x, 4)
    final = np.asarray(task.position(t_end)).ravel()
    np.testing.assert_allclose(P, np.tile(final, (4, 1)), rtol=0, atol=1e-15)
    rec = track(shrink.sim, task, controller=shrink, steps=n_steps, progress=False, frames=False, warn_ratio=10)
    assert rec.n_steps == n_steps and rec.settings["method"]["end"] == "shrink"


def test_horizon_tracks_as_well_as_the_local_controller(beam_case):
    """Stage-wise position targets over 5 steps track the beam's task at least as closely (the plan
    anticipates the target's acceleration) at comparable effort."""
    model, task, settings = beam_case
    local = track(Simulator(model), task, settings=settings, progress=False, frames=False)
    hz = HorizonController.for_task(Simulator(model), task, settings=settings, horizon=HorizonSettings(n_stages=5))
    rec = track(hz.sim, task, controller=hz, progress=False, frames=False)
    assert rec.rms_tip_error <= 1.05 * local.rms_tip_error
    assert rec.settings["method"] == {"method": "horizon", "n_stages": 5, "stride": 1, "end": "hold",
                                      "position_weight": None}


@pytest.mark.parametrize("kw, name", [({"n_stages": 0}, "n_stages"), ({"n_stages": 2.5}, "n_stages"),
                                      ({"n_stages": 3, "stride": 4}, "stride"), ({"end": "wrap"}, "end"),
                                      ({"position_weight": float("nan")}, "position_weight")])
def test_bad_horizon_settings_name_the_value(kw, name):
    with pytest.raises(ParameterError, match=name):
        HorizonSettings(**kw)


def test_whole_float_horizon_lengths_are_stored_as_integers():
    """(10.0 passes the check, and a float could not size the horizon's arrays at the first step)"""
    hz = HorizonSettings(n_stages=3.0, stride=2.0)
    assert (type(hz.n_stages), type(hz.stride), hz.n_stages, hz.stride) == (int, int, 3, 2)


class _Cubic(Term):
    def _objective(self, ctx):
        return ca.sum1(ctx.a ** 3)


def test_non_quadratic_term_is_refused_by_qp_solvers_and_named(beam_case):
    model, task, settings = beam_case
    with pytest.raises(HydrostatError, match=r"_Cubic.*not.*ipopt"):
        HorizonController.for_task(Simulator(model), task, settings=settings, terms=[MotionTarget(), _Cubic()],
                                   horizon=HorizonSettings(n_stages=3))


def test_contradictory_bounds_are_refused_by_name(beam_case):
    model, task, settings = beam_case
    name = model.exciter_names[0]
    with pytest.raises(HydrostatError, match=f"{name}.*empty"):
        HorizonController.for_task(Simulator(model), task, settings=settings,
                                   terms=[MotionTarget(), Bounds(lower={name: 0.6}), Bounds(upper={name: 0.2})],
                                   horizon=HorizonSettings(n_stages=3))


def test_local_only_context_fields_say_what_to_use_instead(beam_case):
    model, task, settings = beam_case

    class OldStyle(Term):
        def _objective(self, ctx):
            r = ctx.v_bar - ctx.H_m @ ctx.a
            return ca.dot(r, r)

    TrackingController.for_task(Simulator(model), task, settings=settings, terms=[OldStyle()])  # fine locally
    with pytest.raises(HydrostatError, match="velocity_error"):
        HorizonController.for_task(Simulator(model), task, settings=settings, terms=[OldStyle()],
                                   horizon=HorizonSettings(n_stages=2))


@pytest.mark.parametrize("stride", [1, 3])
def test_interrupted_horizon_run_continues_to_the_same_result(beam_case, tmp_path, stride):
    """Re-plans fall on steps k ≡ 0 (mod stride): a run stopped at step 12 and resumed re-plans where the
    uninterrupted one did, and ends in the same state (to rounding: the record keeps the simulator's
    continuation)."""
    model, task, settings = beam_case
    horizon = HorizonSettings(n_stages=4, stride=stride)

    def ctl():
        return HorizonController.for_task(Simulator(model), task, settings=settings, horizon=horizon, n_steps=20)

    c = ctl()
    full = track(c.sim, task, controller=c, steps=20, progress=False, frames=False, warn_ratio=10)
    out = tmp_path / "run"
    c = ctl()
    track(c.sim, task, controller=c, out=out, steps=12, progress=False, frames=False, warn_ratio=10)
    c = ctl()
    resumed = track(c.sim, task, controller=c, out=out, steps=20, progress=False, frames=False, resume=True,
                    warn_ratio=10)
    assert resumed.n_steps == 20
    P, Q = np.asarray(resumed.positions), np.asarray(full.positions)
    np.testing.assert_allclose(P, Q, rtol=0, atol=1e-14 * np.abs(Q).max())
    assert resumed.solvers == full.solvers  # the same steps were planned and the same applied the plan


MINMAX = dict(weight=1e-2, regularisation=1e-5)  # the beam's activations reach ~2 %: w·max a matters


# DAQP is refused (next test); HiGHS's QP solver cycles on the dense one-stage form of this problem
# (step 3: 1217 iterations, "Optimal" with an invalid basis) where it solves the local form
@pytest.mark.parametrize("solver", [s for s in SOLVERS if s not in ("daqp", "highs")])
def test_one_stage_horizon_with_min_max_reproduces_the_local_controller(beam_case, solver):
    """MinMax's auxiliary t carried by the condensed QP: with N = 1 the horizon solves the local problem
    (MotionTarget + MinMax, an LP part in t) by another path, so activations agree step by step to 1e-8
    (as for the quadratic terms above) and t is the largest activation."""
    model, task, settings = beam_case
    settings = ControllerSettings(**{**settings.__dict__, "solver": solver, "fallbacks": ()})
    local = TrackingController.for_task(Simulator(model), task, settings=settings,
                                        terms=[MotionTarget(settings.w_m), MinMax(**MINMAX)])
    hz = HorizonController.for_task(Simulator(model), task, settings=settings,
                                    terms=[MotionTarget(settings.w_m), MinMax(**MINMAX)],
                                    horizon=HorizonSettings(n_stages=1))
    for k in range(6):
        a_local, step = local.step(k).a, hz.step(k)
        assert step.qp.solver == solver
        np.testing.assert_allclose(step.a, a_local, rtol=0, atol=1e-8, err_msg=f"step {k}")
        assert step.qp.auxiliary == pytest.approx([step.a.max()], abs=1e-8)
    assert a_local.max() > 1e-2  # muscles are active: the comparison is not trivial


@pytest.mark.parametrize("n_stages", [1, 3])
def test_min_max_is_refused_by_a_solver_that_needs_strict_convexity(beam_case, n_stages):
    """t enters the objective linearly: DAQP fails on such a problem, so it is refused up front, by name,
    with the solvers to use instead (locally and in the horizon alike)."""
    model, task, settings = beam_case
    settings = ControllerSettings(**{**settings.__dict__, "solver": "qpoases", "fallbacks": ("daqp",)})
    with pytest.raises(HydrostatError, match=r"daqp needs an objective strictly convex.*MinMax\(.*"
                                             r"solver='qpoases'"):
        HorizonController.for_task(Simulator(model), task, settings=settings, terms=[MotionTarget(), MinMax()],
                                   horizon=HorizonSettings(n_stages=n_stages))
    with pytest.raises(HydrostatError, match="daqp needs an objective strictly convex"):
        TrackingController.for_task(Simulator(model), task, settings=settings, terms=[MotionTarget(), MinMax()])


def _stacked_min_max(R, P, w_p, weight, eps, over):
    """min_x ½xᵀQx + cᵀx, x = (A, t), 0 ≤ x ≤ 1, a_ij ≤ t_j (or t), stacked by hand from the prediction
    p_{j+1} = p_free_j + Σ_{i≤j} Hp[j−i] a_i (independent of stages/CondensedQP): SLSQP finds the active set,
    then that active set's KKT system is solved directly and its multipliers checked (≥ 0), which makes
    the point optimal to rounding rather than to SLSQP's ~1e-6."""
    from scipy.optimize import minimize

    N, k, m = R.Hp.shape
    nt, na = (N if over == "stage" else 1), N * m
    M = np.zeros((N * k, na))
    for j in range(N):
        for i in range(j + 1):
            M[j * k:(j + 1) * k, i * m:(i + 1) * m] = R.Hp[j - i]
    r = (P - R.p_free).ravel()
    Q = np.zeros((na + nt, na + nt))
    Q[:na, :na] = w_p * M.T @ M + eps * np.eye(na)
    c = np.r_[-w_p * M.T @ r, np.full(nt, weight)]
    const = 0.5 * w_p * r @ r
    D = np.zeros((na, na + nt))  # rows a_ij − t_j(or t) ≤ 0
    for j in range(N):
        for i in range(m):
            D[j * m + i, j * m + i] = 1.0
            D[j * m + i, na + (j if over == "stage" else 0)] = -1.0
    s = 1.0 / np.abs(np.diag(Q)).max()
    res = minimize(lambda x: (s * (0.5 * x @ Q @ x + c @ x), s * (Q @ x + c)), np.full(na + nt, 0.5), jac=True,
                   method="SLSQP", bounds=[(0.0, 1.0)] * (na + nt),
                   constraints=[{"type": "ineq", "fun": lambda x: -D @ x, "jac": lambda x: -D}],
                   options={"ftol": 1e-16, "maxiter": 2000})
    assert res.success, res.message
    x = res.x
    active = np.vstack([-np.eye(na + nt)[x < 1e-5], D[D @ x > -1e-5]])  # ∇ of the active h(x) ≤ 0
    n, q = len(x), len(active)
    kkt = np.block([[Q, active.T], [active, np.zeros((q, q))]])
    sol = np.linalg.lstsq(kkt, np.r_[-c, np.zeros(q)], rcond=None)[0]
    x, nu = sol[:n], sol[n:]
    assert (nu >= -1e-9 * np.abs(nu).max(initial=1.0)).all()  # a KKT point of the convex QP: its optimum
    assert (x >= -1e-12).all() and (D @ x <= 1e-12).all()
    return x, 0.5 * x @ Q @ x + c @ x + const


@pytest.mark.parametrize("over", ["stage", "horizon"])
def test_min_max_horizon_solves_the_stacked_problem(beam_case, over):
    """N = 4 stages of position tracking with MinMax (each stage's own t_j, or one t for the plan): the
    condensed QP's solution equals the optimum of the same problem stacked by hand (:func:`_stacked_min_max`),
    to qpOASES' tolerance (1e-10 on the unit-Hessian scaled problem: objective 1e-9 relative, activations
    1e-8), and t is the largest activation of its stage (or of the plan)."""
    model, task, settings = beam_case
    sim = Simulator(model)
    ctl = TrackingController.for_task(sim, task, settings=settings)
    for k in range(4):  # a moving, loaded state
        ctl.step(k)
    N, m, h = 4, sim.m, sim.settings.h
    w_p = settings.w_m / h ** 2
    weight, eps = MINMAX["weight"], MINMAX["regularisation"]
    term = MinMax(weight, regularisation=eps, over=over)
    stages = StageTerms([MotionTarget(w_p, quantity="position"), term], model.exciter_names,
                        ctl.exciter_max_force(), ctl.targets, h, N, "horizon")
    cqp = CondensedQP(stages)
    assert cqp.nx == N * m + (N if over == "stage" else 1)
    ls = sim.linearise(stiffness_activation=sim.state.a)
    R = horizon_response(ls, ctl.J, ctl.targets.measure(sim.state.x), N)
    T, t = cqp.stage_maps(R, sim.state.a)
    P = np.array([ctl.reference(sim.state.t + (j + 1) * h) for j in range(N)])
    pi = stages.stage_data(np.zeros_like(P), P, sim.state.t)
    qp = HorizonSolver(cqp, "qpoases", ()).solve(*cqp.assemble(T, t, pi))
    x_ref, f_ref = _stacked_min_max(R, P, w_p, weight, eps, over)
    plan = qp.a.reshape(N, m)
    assert qp.objective == pytest.approx(f_ref, rel=1e-9)
    np.testing.assert_allclose(qp.a, x_ref[:N * m], rtol=0, atol=1e-8)
    np.testing.assert_allclose(qp.auxiliary, x_ref[N * m:], rtol=0, atol=1e-8)
    top = plan.max(axis=1) if over == "stage" else [plan.max()]
    np.testing.assert_allclose(qp.auxiliary, top, rtol=0, atol=1e-9)
    assert plan.max() > 1e-2  # active: the criterion binds


def test_horizon_run_with_min_max_keeps_t_at_the_stage_maximum(beam_case):
    """A receding N = 3 run: every plan's t_j is its stage's largest activation (re-planned each step)."""
    model, task, settings = beam_case
    hz = HorizonController.for_task(Simulator(model), task, settings=settings,
                                    terms=[MotionTarget(settings.w_m / 0.01 ** 2, quantity="position"),
                                           MinMax(**MINMAX)], horizon=HorizonSettings(n_stages=3))
    for k in range(5):
        step = hz.step(k)
        np.testing.assert_allclose(step.qp.auxiliary, step.qp.plan.max(axis=1), rtol=0, atol=1e-9)


def _stiffness_case(beam_case, as_constraint, stages="all"):
    """The beam's tip stiffness along x held at 1.1× its passive value: as a constraint it binds from the
    first step (activations up to ~0.2 where the plain task needs < 0.01), as a cost (weight 0.1) it moves
    the activations by ~0.03."""
    from hydrostat.control.stiffness import StiffnessTarget
    from hydrostat.fe.stiffness import stiffness

    model, task, settings = beam_case
    tip, d = model.node_sets["tip"], (1.0, 0.0, 0.0)
    k_target = 1.1 * stiffness(Simulator(model), tip, d)
    return StiffnessTarget(tip, d, k_target, weight=0.1, as_constraint=as_constraint, stages=stages)


@pytest.mark.parametrize("solver", ["qpoases", "osqp", "ipopt"])
@pytest.mark.parametrize("as_constraint", [False, True])
def test_one_stage_horizon_with_a_stiffness_target_reproduces_the_local_controller(beam_case, as_constraint,
                                                                                    solver):
    """Per-step data in the horizon: with N = 1 it prepares the stiffness and its gradient from the same
    factorised step as the local controller and solves the same QP by another path, so activations agree
    step by step to 1e-8 as for the quadratic terms above (measured: ≤ 4e-10 for all three, from the
    solvers' 1e-10 tolerances on the scaled problem; the constraint row is not scaled)."""
    model, task, settings = beam_case
    settings = ControllerSettings(**{**settings.__dict__, "solver": solver, "fallbacks": ()})

    def terms():
        return [MotionTarget(settings.w_m), L2(settings.w_a), ActivationRate(1e-3),
                _stiffness_case(beam_case, as_constraint)]

    local = TrackingController.for_task(Simulator(model), task, settings=settings, terms=terms())
    plain = TrackingController.for_task(Simulator(model), task, settings=settings, terms=terms()[:-1])
    hz = HorizonController.for_task(Simulator(model), task, settings=settings, terms=terms(),
                                    horizon=HorizonSettings(n_stages=1))
    moved = 0.0
    for k in range(6):
        a_local, step = local.step(k).a, hz.step(k)
        assert step.qp.solver == solver
        np.testing.assert_allclose(step.a, a_local, rtol=0, atol=1e-8, err_msg=f"step {k}")
        moved = max(moved, np.abs(a_local - plain.step(k).a).max())
    assert moved > 1e-2  # the stiffness target changes the activations: the comparison is not trivial


@pytest.mark.parametrize("stages", ["all", "terminal"])
def test_horizon_stiffness_constraint_holds_the_frozen_linear_model_at_its_stages(beam_case, stages):
    """N = 3, k_lin ≥ k* as a constraint: at every re-plan each stage j the term acts at satisfies the model
    about the current state, k₀ + g·(a_j − a_prev) ≥ k*, to solver tolerance (1e-8 of k*, the residual's
    unit; qpOASES's feasibility is ~1e-10), evaluated independently of the horizon's stage functions: k₀ and
    g prepared from a fresh factorisation of the step (k₀ checked against the measurement API), a_j from
    the plan. The constraint binds (the activations are its price); with ``stages="terminal"`` only the
    last stage carries it and the earlier ones fall below the target."""
    from hydrostat.fe.stiffness import stiffness

    model, task, settings = beam_case
    term = _stiffness_case(beam_case, as_constraint=True, stages=stages)
    N = 3
    hz = HorizonController.for_task(Simulator(model), task, settings=settings, horizon=HorizonSettings(n_stages=N),
                                    terms=[MotionTarget(settings.w_m / 0.01 ** 2, quantity="position"),
                                           L2(settings.w_a), ActivationRate(1e-3), term])
    assert hz.problem_for(N)[0].n_constraints == (N if stages == "all" else 1)
    sim, acting = hz.sim, range(N) if stages == "all" else [N - 1]
    tightest, interior = np.inf, np.inf
    for k in range(6):
        a_prev = sim.state.a.copy() if len(sim.state.a) == sim.m else np.zeros(sim.m)
        data = term.prepare(sim.linearise(stiffness_activation=a_prev), a_prev)
        k0, g = float(data["k"][0]), np.asarray(data["gradient"])
        assert k0 == pytest.approx(stiffness(sim, term.nodes, term.direction, a_prev), rel=1e-10)
        plan = hz.step(k).qp.plan
        r = (k0 + (plan - a_prev) @ g - term.k_target) / term.k_target
        assert (r[list(acting)] >= -1e-8).all(), (k, r)
        tightest = min(tightest, np.abs(r[list(acting)]).min())
        interior = min(interior, r[:N - 1].min())
    assert tightest < 1e-8  # it binds
    if stages == "terminal":
        assert interior < -1e-3


def test_stiffness_cost_over_a_horizon_is_the_frozen_model_at_every_stage(beam_case):
    """Identity: the condensed QP of a StiffnessTarget cost alone equals, at random plans, Σ_j (w/2)
    ((k₀ + g·(a_j − a_prev) − k*)/k*)² by hand with the data prepared once (to rounding, 1e-10); stage
    data without the step data, or with step activations of the wrong size, are refused by name."""
    model, task, settings = beam_case
    sim = Simulator(model)
    ctl = HorizonController.for_task(sim, task, settings=settings, horizon=HorizonSettings(n_stages=3))
    for k in range(3):
        ctl.step(k)
    term, N = _stiffness_case(beam_case, as_constraint=False), 4
    stages = StageTerms([term], model.exciter_names, ctl.exciter_max_force(), ctl.targets, sim.settings.h, N,
                        "horizon")
    cqp = CondensedQP(stages)
    a_prev = sim.state.a.copy()
    ls = sim.linearise(stiffness_activation=a_prev)
    R = horizon_response(ls, ctl.J, ctl.targets.measure(sim.state.x), N)
    T, t = cqp.stage_maps(R, a_prev)
    V, P = ctl.stage_targets(sim.state.t, sim.state.x, N)
    data = stages.prepare(ls, a_prev)
    Q, c, const, *_ = cqp.assemble(T, t, stages.stage_data(V, P, sim.state.t, data, a_prev))
    k0, g = float(data[term]["k"][0]), np.asarray(data[term]["gradient"])
    rng = np.random.default_rng(5)
    for _ in range(3):
        A = rng.uniform(0, 1, cqp.nx)
        r = (k0 + (A.reshape(N, sim.m) - a_prev) @ g - term.k_target) / term.k_target
        assert 0.5 * A @ Q @ A + c @ A + const == pytest.approx(0.5 * term.weight * r @ r, rel=1e-10)
    with pytest.raises(HydrostatError, match="step_activations"):
        stages.stage_data(V, P, sim.state.t, data)
    with pytest.raises(HydrostatError, match="no step data 'k' for StiffnessTarget"):
        stages.stage_data(V, P, sim.state.t, None, a_prev)
    with pytest.raises(HydrostatError, match=f"step_activations has {sim.m - 1} entries"):
        stages.stage_data(V, P, sim.state.t, data, a_prev[1:])


@pytest.mark.parametrize("controller", ["local", "horizon", "horizon-stride"])
def test_every_controller_solves_the_predicted_shift_in_its_own_back_solves(beam_case, monkeypatch, controller):
    """The constraint predictor's start K⁻¹ [0; ŝ] comes in the same back-solves as the step for the
    library's controllers (the activation response, or the plan's step solution): Simulator.guarded never has
    to solve it alone, and every step after the first two has it. A caller that solves the step itself gets it
    from guarded at one back-solve more (tests/fe/test_step.py)."""
    from hydrostat.fe.step import LinearisedStep

    model, task, settings = beam_case
    alone, with_prediction = [], []
    solve_alone = LinearisedStep.solve_predicted_shift

    def counted(ls):
        with_prediction.append(ls.predicted_shift is not None)
        alone.append(ls.predicted_shift is not None and ls.shift_solution is None)
        return solve_alone(ls)

    monkeypatch.setattr(LinearisedStep, "solve_predicted_shift", counted)
    sim = Simulator(model)
    if controller == "local":
        ctl = TrackingController.for_task(sim, task, settings=settings)
    else:
        horizon = HorizonSettings(n_stages=3, stride=1 if controller == "horizon" else 3)
        ctl = HorizonController.for_task(sim, task, settings=settings, horizon=horizon, n_steps=8)
    for k in range(8):
        ctl.step(k)
    assert len(alone) == 8 and not any(alone)
    assert all(with_prediction[2:])
