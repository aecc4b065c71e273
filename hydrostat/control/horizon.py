r"""Receding-horizon control: plan N steps ahead, apply the first (SPEC §3).

At step k the step system is factorised once at the current state and the
target rows' response over the next N steps is predicted with that
linearisation frozen (:mod:`hydrostat.control.prediction`, N(m + 1)
back-solves). With A = (a_k … a_{k+N−1}) the stage quantities are affine,
z_j = T_j A + t_j, and the terms (the same objects as in the local QP) give
the condensed QP

    min_A  ½ Aᵀ Q A + cᵀ A   s.t.  lower ≤ A ≤ upper,  lba ≤ C A ≤ uba,
    Q = Σ_j T_jᵀ ∇²ℓ_j T_j,   c = Σ_j T_jᵀ ∇ℓ_j(t_j)

in N·m activations, solved by the same QP solvers by name (warm-started);
the first stage's activations are applied. Terms with auxiliary decision
variables (e.g. :class:`~hydrostat.control.criteria.MinMax`'s bound t) add
them to the unknowns, A = (a_0 … a_{N−1}, w_0 … w_{N−1}, w_H): each stage's
own copy of a stage-scoped variable and one copy of a horizon-scoped one
(terms.py, "Auxiliary variables"); T_j picks stage j's from A like its
activations. With N = 1 this is exactly the
local controller's problem. ``stride`` re-plans every ``stride`` steps and
applies the stored plan in between (open loop).

Terms with per-step data (terms.py, "Per-step data"; e.g.
:class:`~hydrostat.control.stiffness.StiffnessTarget`) get them from the same
factorised step, prepared once per re-plan by the local problem's code path
and given to every stage as parameters. Their models are thus first-order
about the current state and frozen over the horizon, like the motion
prediction: a stiffness at stage j is k_j ≈ k₀ + ∂k/∂a·(a_j − a_prev), with
k₀ and ∂k/∂a at the current state and a_prev its activations. Its error
grows along the horizon: the state moves (and the activations drift from
a_prev) over the plan, the model does not follow, so the later stages'
stiffness is the less exact; only the first stage's, which is applied, is
the local controller's model.

Near the end of the movement the horizon *holds* the final target by default
(stages past the end track the last target position, the QP keeps its size);
``end="shrink"`` shortens the horizon to the steps left instead.

Why condensed: the prediction is in the target rows, so the QP has N·m
variables and no state; a sparse (state-space) formulation would carry the
2n-dimensional FE state per stage (about 5000 per stage on the tongues), which
the structure-exploiting solvers (HPIPM, FATROP) factorise as dense nx × nx
blocks. ``studies/bench_horizon.py`` measures the alternatives.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .. import validate
from ..errors import HydrostatError
from ..fe.step import Simulator
from .controller import ControllerSettings, TrackingController
from .prediction import HorizonResponse, horizon_response
from .qp import QPResult, SolverChain
from .stages import StageTerms
from .terms import L2, MotionTarget, Term


@dataclass(frozen=True)
class HorizonSettings:
    """Settings of the receding horizon (the objective's terms and solver come from ControllerSettings)."""

    n_stages: int = 10
    """N, the number of steps planned at each re-plan (1 gives the local controller's problem)."""
    stride: int = 1
    """Re-plan every ``stride`` steps; the steps in between apply the stored plan open loop (≤ N)."""
    end: str = "hold"
    """Near the movement's end: 'hold' plans past it towards the final target (N fixed), 'shrink'
    shortens the horizon to the steps left."""
    position_weight: float | None = None
    """Weight w_p of the default stage-wise position target (w_p/2)‖p* − p‖²; None gives
    w_m / h², which weighs one stage like the local velocity term (position error = h × velocity error)."""

    def __post_init__(self):
        # (stored as ints: a whole float such as 10.0 passes the checks but cannot size the horizon)
        object.__setattr__(self, "n_stages", validate.integer("n_stages", self.n_stages, "horizon length N in steps",
                                                              minimum=1))
        object.__setattr__(self, "stride", validate.integer("stride", self.stride, "steps between re-plans",
                                                            minimum=1, maximum=self.n_stages))
        validate.choice("end", self.end, ("hold", "shrink"), "what the horizon does near the movement's end")
        if self.position_weight is not None:
            validate.nonnegative("position_weight", self.position_weight, "weight of the stage position target")


def default_horizon_terms(settings: ControllerSettings, horizon: HorizonSettings, h: float,
                          point_weights=None) -> list[Term]:
    """Stage-wise position tracking plus the L2 regulariser, weighted like the local controller (module doc);
    ``point_weights`` (target point id → weight) as a task gives them."""
    w_p = settings.w_m / h ** 2 if horizon.position_weight is None else horizon.position_weight
    return [MotionTarget(w_p, quantity="position", node_weights=point_weights), L2(settings.w_a)]


class CondensedQP:
    """The horizon's dense QP from the stage functions and the predicted response (module doc)."""

    def __init__(self, stages: StageTerms):
        self.stages = stages
        L = stages.layout
        N = stages.n_stages
        self.n_activations = N * L.m
        """The plan's activations, the first N·m unknowns."""
        self.nx = self.n_activations + N * L.n_stage_aux + L.n_horizon_aux
        """All unknowns: activations, then the terms' auxiliary variables (module doc)."""
        bounds = stages.bounds(), stages.variable_bounds()
        self.lower, self.upper = (np.concatenate([b[i] for b in bounds]) for i in (0, 1))
        self._obj = {kind: s.objective.map(N) for kind, s in (("interior", stages.interior),
                                                                 ("terminal", stages.terminal)) if s is not None}
        self.n_constraints = sum(stages.stage(j).n_constraints for j in range(N))

    def stage_maps(self, R: HorizonResponse, a_prev: np.ndarray):
        """T (N, nz, nx) and t (N, nz): z_j = T_j A + t_j."""
        L, N = self.stages.layout, self.stages.n_stages
        m, k = L.m, L.k
        ns, nh = L.n_stage_aux, L.n_horizon_aux
        own = self.n_activations  # stage j's own auxiliary variables start at own + j·ns
        v_free, Tv = R.condensed("velocity")
        p_free, Tp = R.condensed("position")
        T = np.zeros((N, L.nz, self.nx))
        t = np.zeros((N, L.nz))
        for j in range(N):
            T[j, :m, j * m:(j + 1) * m] = np.eye(m)
            if j:
                T[j, m:2 * m, (j - 1) * m:j * m] = np.eye(m)
            else:
                t[j, m:2 * m] = a_prev
            T[j, 2 * m:2 * m + k, :self.n_activations] = Tv[j * k:(j + 1) * k]
            T[j, 2 * m + k:2 * m + 2 * k, :self.n_activations] = Tp[j * k:(j + 1) * k]
            t[j, 2 * m:2 * m + k] = v_free[j * k:(j + 1) * k]
            t[j, 2 * m + k:2 * m + 2 * k] = p_free[j * k:(j + 1) * k]
            w = 2 * m + 2 * k
            T[j, w:w + ns, own + j * ns:own + (j + 1) * ns] = np.eye(ns)
            T[j, w + ns:, own + N * ns:] = np.eye(nh)
        return T, t

    def assemble(self, T: np.ndarray, t: np.ndarray, pi: np.ndarray):
        """Q, c, constant, C, lba, uba of the condensed QP for stage maps T, t and stage data π (N, npi).

        With all stages stacked, Q = Tᵀ blockdiag(∇²ℓ_j) T: the stage Hessians stay sparse (CasADi's
        sparsity) and the product is one dense GEMM rather than N small ones.
        """
        stages, N = self.stages, self.stages.n_stages
        nz = stages.layout.nz
        # each kind of stage evaluated for all stages by one mapped call; the rows used are picked below
        out = {kind: f(t.T, pi.T) for kind, f in self._obj.items()}
        kinds = ["interior"] * (N - 1) + ["terminal"]
        rows, cols, vals, g, const = [], [], [], np.zeros((N, nz)), 0.0
        for kind, (f, grad, H) in out.items():
            use = np.array([k == kind for k in kinds])
            r, c, v = _triplets(H)
            block = c // nz
            keep = use[block]
            rows.append(r[keep] + block[keep] * nz)
            cols.append(c[keep])
            vals.append(v[keep])
            g[use] = np.asarray(grad).T[use]
            const += float(np.asarray(f).ravel()[use].sum())
        Tall = T.reshape(N * nz, self.nx)
        Hall = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(N * nz, N * nz))
        # only the stage quantities some term weighs take part (e.g. no velocity rows under position tracking)
        used = np.unique(Hall.indices)
        Tu = Tall[used]
        Q = Tu.T @ (Hall[used][:, used] @ Tu)
        c = Tall.T @ g.ravel()
        if stages.trajectory is not None:
            f, grad, H = stages.trajectory(t.ravel(), pi.T.ravel(order="F"))
            Q += Tall.T @ (_sparse(H) @ Tall)
            c += Tall.T @ np.asarray(grad).ravel()
            const += float(f)
        C_rows, lba, uba = [], [], []
        for j in range(N):
            sf = stages.stage(j)
            if sf.n_constraints:
                cv, Cz = sf.constraints(t[j], pi[j])
                C_rows.append(_sparse(Cz) @ T[j])
                cv = np.asarray(cv).ravel()
                lba.append(sf.lbg - cv)
                uba.append(sf.ubg - cv)
        C = np.vstack(C_rows) if C_rows else np.zeros((0, self.nx))
        return 0.5 * (Q + Q.T), c, const, C, \
            (np.concatenate(lba) if lba else np.zeros(0)), (np.concatenate(uba) if uba else np.zeros(0))


def _triplets(M: ca.DM):
    """(rows, cols, values) of a CasADi matrix's structural nonzeros."""
    s = M.sparsity()
    colind = np.asarray(s.colind())
    cols = np.repeat(np.arange(s.size2()), np.diff(colind))
    return np.asarray(s.row(), dtype=np.int64), cols, np.asarray(M.nonzeros())


def _sparse(M: ca.DM) -> sp.csr_matrix:
    r, c, v = _triplets(M)
    return sp.csr_matrix((v, (r, c)), shape=M.shape)


class HorizonSolver(SolverChain):
    """Solves condensed horizon QPs (numeric Q, c, C) with a QP solver by name and its fallbacks."""

    def __init__(self, qp: CondensedQP, solver: str = "qpoases", fallbacks=("ipopt",)):
        super().__init__(solver, fallbacks, qp.stages.nonquadratic, qp.stages.flat)
        self.qp = qp

    def _build(self, name, opts):
        nx, nc = self.qp.nx, self.qp.n_constraints
        structure = {"h": ca.Sparsity.dense(nx, nx), "a": ca.Sparsity.dense(nc, nx)}
        if name == "ipopt":
            nlp_opts = {k: v for k, v in opts.items() if k.startswith("ipopt.") or k == "print_time"}
            return ca.conic(f"horizon_{name}", "nlpsol", structure,
                            {"nlpsol": "ipopt", "nlpsol_options": nlp_opts, "error_on_fail": False})
        return ca.conic(f"horizon_{name}", name, structure, opts)

    def _arguments(self, name, Q, c, C, lba, uba):
        qp = self.qp
        return dict(h=Q, g=c, a=C, lba=lba, uba=uba, lbx=qp.lower, ubx=qp.upper)

    def _warm_start(self, sol):
        warm = {"x0": sol["x"], "lam_x0": sol["lam_x"]}
        if self.qp.n_constraints:
            warm["lam_a0"] = sol["lam_a"]
        return warm

    def solve(self, Q, c, const, C, lba, uba, step=None) -> QPResult:
        t0 = time.perf_counter()
        top = np.abs(np.diag(Q)).max(initial=0.0)
        s = 1.0 / top if top > 0 else 1.0  # as in the local QP: tolerances are absolute, units are not
        name, sol, status, failures = self._solve_chain(step, s * Q, s * c, C, lba, uba)
        X = np.clip(np.asarray(sol["x"], dtype=float).ravel(), self.qp.lower, self.qp.upper)
        obj = 0.5 * X @ Q @ X + c @ X + const
        na = self.qp.n_activations
        return QPResult(X[:na], name, status, time.perf_counter() - t0, failures, float(obj), auxiliary=X[na:])


class HorizonController(TrackingController):
    """Receding-horizon tracking: the local controller's step with an N-stage plan behind each choice.

    ``terms`` default to :func:`default_horizon_terms` (stage-wise position
    tracking + L2); the same term objects as for the local controller work.
    The position feedback of ``settings`` enters the first stage's target
    velocity exactly as in the local controller.
    """

    def __init__(self, sim: Simulator, targets, reference, terms: list[Term] | None = None,
                 settings: ControllerSettings = ControllerSettings(), horizon: HorizonSettings = HorizonSettings(),
                 n_steps: int | None = None, reference_velocity=None, point_weights=None):
        self.horizon = horizon
        h = sim.settings.h
        terms = list(terms) if terms is not None else default_horizon_terms(settings, horizon, h, point_weights)
        super().__init__(sim, targets, reference, terms, settings, reference_velocity)
        self.n_steps = n_steps
        """Steps of the movement (needed by end='shrink')."""
        self._problems: dict[int, tuple[CondensedQP, HorizonSolver]] = {}
        self.problem_for(horizon.n_stages)  # build (and check the terms) now, not at the first step
        self._plan: np.ndarray | None = None
        self._plan_start = -1

    def _build_local(self, terms):
        """The horizon builds its own problems; the local QP is not needed."""
        return None, None

    def _adjoint_response(self, mode: str) -> bool:
        """The horizon's stages propagate the whole state, so it always takes the direct response."""
        if mode == "adjoint":
            raise HydrostatError("target_response='adjoint' gives the first stage's target rows only; the horizon "
                                 "propagates the whole state through its stages: use target_response='direct' or "
                                 "'auto' (which is direct for a horizon)")
        return False

    def problem_for(self, N: int) -> tuple[CondensedQP, HorizonSolver]:
        if N not in self._problems:
            stages = StageTerms(self.terms, self.sim.model.exciter_names, self.exciter_max_force(), self.targets,
                                self.sim.settings.h, N, "horizon")
            qp = CondensedQP(stages)
            self._problems[N] = (qp, HorizonSolver(qp, self.settings.solver, self.settings.fallbacks))
        return self._problems[N]

    @property
    def solver_log(self) -> list[str]:
        return [line for _, s in self._problems.values() for line in s.log]

    def stages_at(self, step_index: int | None) -> int:
        N = self.horizon.n_stages
        if self.horizon.end == "shrink" and self.n_steps is not None and step_index is not None:
            return max(1, min(N, self.n_steps - step_index))
        return N

    def stage_targets(self, t: float, x: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
        """v*_j and p*(t_{j+1}) for j < N (N, k); feedback on the first stage's velocity, as locally.

        v*_j is the velocity over stage j's step as in the local controller: (p*(t_{j+1}) − p*(t_j))/h,
        or ṗ*(t_j + h/2) for a reference with a known velocity (:mod:`~hydrostat.control.controller`).
        A reference without a schedule (a dragged target, :class:`~hydrostat.control.live.MovableTargets`)
        has one position for every t; with a velocity estimate v̂ (read once) the stages extrapolate it,
        p*_j = p* + j h v̂, so that their positions agree with their velocities (held, the target would be
        asked to move at v̂ and to stay put); without one they hold it.
        """
        h = self.sim.settings.h
        if self.reference.time_independent and self.reference_velocity is not None:
            v = np.asarray(self.reference_velocity(t + 0.5 * h), dtype=float)
            P = self.reference(t) + h * np.arange(N + 1)[:, None] * v
            V = np.tile(v, (N, 1))
            V[0] = self.target_velocity(t, x)
            return V, P[1:]
        P = np.array([self.reference(t + j * h) for j in range(N + 1)])
        if self.reference_velocity is None:
            V = (P[1:] - P[:-1]) / h
        else:
            V = np.array([self.reference_velocity(t + (j + 0.5) * h) for j in range(N)], dtype=float)
        V[0] = self.target_velocity(t, x)
        return V, P[1:]

    def _choose(self, ls, a_prev, step_index):
        sim = self.sim
        s0, n, m = sim.state, sim.disc.n, sim.m
        t1 = time.perf_counter()
        # re-plans fall on the steps k ≡ 0 (mod stride), so a resumed run re-plans where the original did
        # (it starts with a fresh plan when resumed between two re-plans)
        done = None if step_index is None else step_index - self._plan_start
        if self._plan is not None and done is not None and 0 < done < len(self._plan) \
                and step_index % self.horizon.stride != 0:
            a = self._plan[done]
            x = ls.step_solution(a)  # guarded() refines the step taken
            qp = QPResult(a.copy(), "plan", f"stage {done} of the plan made at step {self._plan_start}", 0.0)
            return qp, x, self.J @ x[:n], time.perf_counter() - t1
        N = self.stages_at(step_index)
        cqp, solver = self.problem_for(N)
        stages = cqp.stages
        R = horizon_response(ls, self.J, self.targets.measure(s0.x), N, sensitive=bool(stages.step))
        V, P = self.stage_targets(s0.t, s0.x, N)
        T, t = cqp.stage_maps(R, a_prev)
        # per-step data from the step the prediction is frozen at: one model about the current state
        step = (stages.prepare(ls, a_prev), a_prev) if stages.step else ()
        data = cqp.assemble(T, t, stages.stage_data(V, P, s0.t, *step))
        t_response = time.perf_counter() - t1
        qp = solver.solve(*data, step=step_index)
        plan = qp.a.reshape(N, m)
        self._plan, self._plan_start = plan, (step_index if step_index is not None else 0)
        result = QPResult(plan[0].copy(), qp.solver, qp.status, qp.seconds, qp.failures, qp.objective, plan,
                          qp.auxiliary)
        x = R.first[:, 0] + R.first[:, 1:] @ plan[0]
        return result, x, self.J @ x[:n], t_response

    def describe(self) -> dict:
        return {"method": "horizon", **asdict(self.horizon)}
