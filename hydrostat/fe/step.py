r"""The linearised backward-Euler step with constraints (SPEC §1).

One step from (q, u) solves

    [ M̂  −Gᵀ ] [u⁺]   [ M u + h f_e(q) + h A(q) a + h f_ext ]
    [ G   0  ] [λ ] = [ (V₀ − V(q)) / h                      ]

with M̂ = (1 + hα) M + (hβ + h²) K_t + h² K_f(a_K), then q⁺ = q + h u⁺.
K_t is the tissue tangent stiffness, K_f the fibre stiffness (linear in the
activation a_K it is evaluated at), G the element-volume gradients and λ the
constraint impulses (pressure p_e = λ_e / h).

Why this right-hand side: it is exactly one Newton iteration, started from
(u⁺, λ) = (0, 0), on the fully implicit residual of :mod:`hydrostat.fe.symbolic`,

    R_u = M(u⁺ − u) − h[f_e(q + h u⁺) + A(q + h u⁺) a − D(q) u⁺ + f_ext] − G(q + h u⁺)ᵀ λ
    R_λ = (V(q + h u⁺) − V₀) / h,

so the numeric step and the symbolic transcription are one discretisation.
(It equals Baraff–Witkin's form M̂ Δu = h(f + h K u) with u⁺ = u + Δu; the
constraint row carries full position-drift correction.)
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .assembly import Discretisation
from .blas import one_blas_thread
from ..errors import HydrostatError, SimulationError
from .linsolve import make_solver


@dataclass(frozen=True)
class StepSettings:
    """Settings of the forward step."""

    h: float = 0.01
    """Time step, s (the paper: 10 ms)."""
    linear_solver: str = "auto"
    """Sparse direct solver: 'auto', 'superlu', 'mumps', 'ldl', 'pardiso'."""
    max_speed: float = 100.0
    """A nodal speed above this (m/s) is taken as divergence and stops the run."""
    volume_tolerance: float = 1e-9
    """Hard constraints: after the linearised step, chord iterations with the same
    factorisation drive every element volume to within this relative error of
    rest (the implicit constraint V(q + h u⁺) = V₀). The linearised step alone
    leaves an O((h u⁺/L)²) error; 0 iterations reproduce the paper's step."""
    constraint_iterations: int = 8
    """Maximum chord iterations for ``volume_tolerance`` (0 disables them)."""
    fibre_stiffness: str = "nonnegative"
    """'exact': M̂ holds the full fibre tangent (the step is one Newton iteration on
    the implicit residual). 'nonnegative': the negative axial stiffness of segments
    on a falling limb of f_L is left out of M̂ (a quasi-Newton step with the same
    right-hand side): stable when strongly activated fibres are stretched."""
    integrator: str = "linearised"
    """'linearised': the step above (the paper's: one Newton iteration of the implicit
    residual, plus the volume iterations). 'implicit': that residual solved to
    ``implicit_tol`` (:class:`hydrostat.fe.implicit.ImplicitStep`), from the linearised
    step's solution: the discrete map whole-movement optimisation optimises, so a
    controller run on it is scored on the same map. About 2–4× the cost of a step."""
    implicit_tol: float = 1e-11
    """With ``integrator='implicit'``: the relative residual ‖R‖∞/‖rhs‖∞ every step is solved to."""
    step_matrix: str = "current"
    """'current': M̂ and G of the step's own state (the step above). 'lagged': the previous step's
    matrix K_{k−1}, with the current right-hand side corrected by (K_{k−1} − K_k) x_p for the previous
    step's solution x_p: one chord iteration from x_p on the current step's system, whose factorisation
    then runs on a second thread while the previous step finishes, off the step's critical path
    (:mod:`hydrostat.fe.lagged`). It differs from the current step by O(h²) per step (a product of two
    one-step changes); the constraint iterations still drive the volumes to ``volume_tolerance``.
    Measured on the 740-hex tongue over the reference tasks: 10–30× below the step's own discretisation
    error (results/lagged_step/). A controller sees the lagged matrix's activation response, O(h) off
    (activations 4–50× below their own change from h to h/2 on those tasks; on a problem whose muscles
    the tracking does not determine, e.g. weak regularisation, it may choose other activations). The
    first step, and any step from a state set by hand (a replay's first), use their own matrix; a resumed
    run's first uses the saved one (:meth:`Simulator.resume`)."""
    constraint_predictor: str = "extrapolated"
    """Where the constraint iterations start. 'extrapolated': the step is solved with the volume shift
    those iterations will add to its constraint rows predicted from the last two steps', s_k ≈ 2 s_{k−1}
    − s_{k−2} (the nonlinear remainder of the volumes over a step, O(h u²), changes smoothly), in the
    same back-solves as the step itself. On the 740-hex tongue's three tasks it leaves 1/40 to 1/65 of the
    linearised step's volume error (medians; a tenth of the steps keep 1/4 or more), which saves about one
    chord iteration, a back-solve, per step (the step's finish 4.2–4.4 → 3.4–3.5 ms, interleaved; the
    README's performance section). 'none': they start from
    the linearised step. Both end at the same tolerances (``volume_tolerance`` and the solver's backward
    error), so the two differ by those alone; the first step, and any step from a state set by hand,
    have no history and start from the linearised step (a resumed run has its saved one,
    :meth:`Simulator.resume`)."""

    def __post_init__(self):
        from .. import validate as v

        set_ = object.__setattr__
        set_(self, "h", v.real("h", self.h, "time step of the forward step, s", minimum=1e-9, maximum=10.0))
        v.choice("linear_solver", self.linear_solver, ("auto", "pardiso", "superlu", "superlu-kkt", "mumps", "ldl", "csparse", "qr"),
                 "sparse direct solver of the step system")
        set_(self, "max_speed", v.positive("max_speed", self.max_speed,
                                           "nodal speed, m/s, above which a run is taken as diverging",
                                           maximum=1e6))
        set_(self, "volume_tolerance", v.real("volume_tolerance", self.volume_tolerance,
             "relative element-volume error the constraint iterations drive to", minimum=0.0, maximum=1.0))
        set_(self, "constraint_iterations", v.integer("constraint_iterations", self.constraint_iterations,
             "maximum chord iterations on the element volumes (0 disables them)", minimum=0, maximum=1000))
        v.choice("fibre_stiffness", self.fibre_stiffness, ("exact", "nonnegative"),
                 "fibre tangent in the step matrix")
        v.choice("integrator", self.integrator, ("linearised", "implicit"),
                 "time integrator: the linearised step, or the implicit residual solved to implicit_tol")
        set_(self, "implicit_tol", v.positive("implicit_tol", self.implicit_tol,
             "relative residual the implicit step is solved to", maximum=1e-3))
        v.choice("step_matrix", self.step_matrix, ("current", "lagged"),
                 "state the step matrix M̂ is assembled at: the step's own, or the previous step's")
        v.choice("constraint_predictor", self.constraint_predictor, ("extrapolated", "none"),
                 "start of the constraint iterations: the volume shift extrapolated from the last two steps, "
                 "or none")


@dataclass
class State:
    """Positions x (N, 3) and velocities u (N, 3, zero on fixed nodes) at time t."""

    t: float
    x: np.ndarray
    u: np.ndarray
    a: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Activations applied in the step that led here."""
    constraint_impulse: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """λ of that step, one per hard constraint."""

    def copy(self) -> "State":
        return State(self.t, self.x.copy(), self.u.copy(), self.a.copy(), self.constraint_impulse.copy())


@dataclass
class StepTimings:
    assembly: float = 0.0
    factor: float = 0.0
    solve: float = 0.0


def factorisation_finished(future) -> bool:
    """Wait for a background factorisation's ``future``; False when it failed (that matrix is then not
    used: the step that would have used it factorises its own, and reports the failure if it persists)."""
    try:
        future.result()
    except Exception:
        return False
    return True


@dataclass(frozen=True)
class StepMatrix:
    """The step matrix [[M̂, Gᵀ], [G, 0]] of one state, in the pieces the solvers take.

    ``parts`` are :meth:`Discretisation.kkt_matrix`'s arguments; ``split`` is
    :meth:`Discretisation.spd_parts` of them (H's upper triangle, G, the Gram callback) when the solver
    takes those (a :class:`~hydrostat.fe.linsolve.SaddlePoint`), else None.
    """

    parts: tuple
    split: tuple | None
    t: float
    """Time of the state it was assembled at."""

    def factorize(self, disc: Discretisation, solver) -> None:
        """Factorise this matrix into ``solver``, the fused SPD parts where it takes them."""
        if self.split is not None and hasattr(solver, "factorize_split"):
            solver.factorize_split(*self.split)
        else:
            solver.factorize(disc.kkt_matrix(*self.parts))


class LinearisedStep:
    """The factorised step system at one state, reusable for many right-hand sides.

    ``rhs0`` is the right-hand side at a = 0 and ``rhs_activation`` (n+c, m)
    the extra right-hand side per unit activation, so that the step's solution
    is affine in a: u⁺ = u₀ + H_u a (SPEC §2).
    """

    def __init__(self, disc: Discretisation, state: State, stiffness_activation: np.ndarray, h: float,
                 solver, f_ext: np.ndarray | None = None, fibre_stiffness: str = "exact",
                 matrix: StepMatrix | None = None, factorised: bool = False, pending=None):
        """``matrix``: the step matrix to use instead of this state's own (a lagged step,
        ``StepSettings.step_matrix = 'lagged'``); ``factorised``: ``solver`` holds it factorised already;
        ``pending``: a Future still factorising ``matrix`` into ``solver`` (a lagged run's worker), waited
        for once this step's own matrix and right-hand side are assembled, so that the assembly overlaps
        it; if it failed, the step takes its own matrix."""
        t0 = time.perf_counter()
        self.disc, self.state, self.h, self.f_ext = disc, state, h, f_ext
        model = disc.model
        alpha, beta = model.damping.alpha, model.damping.beta
        x = state.x
        self.tissue = tissue = disc.tissue(x)
        self.fib = fib = disc.fibres(x)
        self.stiffness_activation = aK = np.asarray(stiffness_activation, dtype=float)
        cM, cK = 1.0 + h * alpha, h * beta + h * h
        el_blocks, el_scale = tissue.K_upper, cK  # scaled inside the scatter
        if disc.mass_upper is not None:
            el_blocks, el_scale = cK * tissue.K_upper + cM * disc.mass_upper, 1.0
        self.fibre_blocks = disc.fibre_stiffness_blocks(fib, aK, nonnegative=fibre_stiffness == "nonnegative")
        hard = disc.n_constraints > 0
        dV = tissue.dV if hard else np.zeros((disc.n_elements, 24))
        parts = (cM * disc.mass_diag, el_blocks, self.fibre_blocks, dV, el_scale, h * h)
        # a solver that takes H's upper triangle and G (SaddlePoint) gets them straight from the blocks:
        # the KKT matrix and H's lower triangle are then never formed (``matrix`` builds them if asked)
        split = disc.spd_parts(*parts) if hasattr(solver, "factorize_split") else None
        self.own_matrix = StepMatrix(parts, split, state.t)
        """This state's step matrix (what the next step of a lagged run factorises)."""
        self.step_matrix = self.own_matrix if matrix is None else matrix
        """The step matrix this step solves with: its own, or the previous step's (lagged)."""
        self._matrix = self._G = None
        # right-hand side at a = 0
        f = tissue.f + disc.scatter_full(disc.segments.max_force[:, None] * fib.fp) if disc.n_segments else tissue.f
        if f_ext is not None:
            f = f + f_ext
        u = disc.reduce(state.u.ravel())
        Mu = disc.M @ u
        g = np.asarray(model.gravity, dtype=float)
        if g.any():
            f = f + self._gravity_force(g)
        rhs = np.zeros(disc.kkt_size)
        rhs[: disc.n] = Mu + h * disc.reduce(f)
        if hard:
            rhs[disc.n :] = (disc.V0 - tissue.V) / h
        waited = 0.0
        if pending is not None:
            t_wait = time.perf_counter()
            if not factorisation_finished(pending):  # the previous matrix could not be factorised: this step's own is
                self.step_matrix, matrix, factorised = self.own_matrix, None, False
            waited = time.perf_counter() - t_wait
        self.rhs0 = rhs if matrix is None else rhs + self._lag_correction()
        self._A = self._rhs_activation = None
        self._responses: dict[bool, tuple[np.ndarray, np.ndarray]] = {}
        self._target_response: tuple | None = None
        self.predicted_shift: np.ndarray | None = None
        """(c,) the volume shift the constraint iterations are predicted to add to the constraint rows
        (``StepSettings.constraint_predictor``; set by the simulator), or None."""
        self._shift_solution: np.ndarray | None = None
        self.timings = StepTimings(assembly=time.perf_counter() - t0 - waited)
        t1 = time.perf_counter()
        self.solver = solver
        if not factorised:
            self.step_matrix.factorize(disc, solver)
        self.timings.factor = time.perf_counter() - t1 + waited

    def _lag_correction(self) -> np.ndarray:
        """(K_lag − K) x_p, x_p = (u, −λ) of the state (the previous step's solution): with it on the
        right-hand side the lagged step K_lag x = b + (K_lag − K) x_p is one chord iteration from x_p on
        the current step's system K x = b, and differs from its solution by K_lag⁻¹ (K_lag − K)(x − x_p),
        a product of two one-step changes (:mod:`hydrostat.fe.lagged`)."""
        disc, st = self.disc, self.state
        lam = st.constraint_impulse if len(st.constraint_impulse) == disc.n_constraints else np.zeros(disc.n_constraints)
        xp = np.concatenate([disc.reduce(st.u.ravel()), -lam])
        lag, own = self.step_matrix.split, self.own_matrix.split
        same_plan = lag is not None and own is not None and lag[0].indptr is own[0].indptr and \
            (own[1] is None or lag[1].indptr is own[1].indptr)
        if not same_plan:  # (matrices from elsewhere: the two products)
            return disc.kkt_matrix(*self.step_matrix.parts) @ xp - disc.kkt_matrix(*self.own_matrix.parts) @ xp
        import scipy.sparse as sp

        # one symmetric product with the difference: the two steps' matrices share their pattern (one plan)
        n, H = disc.n, own[0]
        u, z = xp[:n], xp[n:]
        dH = sp.csr_matrix((lag[0].data - H.data, H.indices, H.indptr), shape=H.shape)
        top = dH @ u + dH.T @ u - dH.data[disc.spd_diagonal] * u  # (the upper triangle holds the diagonal)
        if own[1] is None:
            return top
        G = own[1]
        dG = sp.csr_matrix((lag[1].data - G.data, G.indices, G.indptr), shape=G.shape)
        return np.concatenate([top + dG.T @ z, dG @ u])

    @property
    def lagged(self) -> bool:
        """True when the step solves with another state's matrix (``step_matrix = 'lagged'``)."""
        return self.step_matrix is not self.own_matrix

    def refactorize(self, solver=None) -> None:
        """Factorise this step's matrix again, by the path the step took (the benchmarks' unit of cost).

        ``solver``: factorise into that solver (of the kind the step was made with; ``make_solver`` of the
        same name) instead of the step's own, which then keeps its factorisation: a study can hold the
        factorisations of several steps at once (``studies/factor_reuse.py``)."""
        solver = self.solver if solver is None else solver
        if self.step_matrix.split is not None and not hasattr(solver, "factorize_split"):
            raise HydrostatError(f"solver {solver.name!r} cannot take the step's SPD parts; pass a solver "
                                 f"of the kind the step was made with ({self.solver.name!r})")
        self.step_matrix.factorize(self.disc, solver)

    @property
    def matrix(self):
        """The KKT matrix [[M̂, Gᵀ], [G, 0]] the step solves with (CSC; assembled on first use when the
        solver did not need it)."""
        if self._matrix is None:
            self._matrix = self.disc.kkt_matrix(*self.step_matrix.parts)
        return self._matrix

    @property
    def constraint_matrix(self):
        """G (c × n, CSR): the rows of the hard constraints on the free dofs, of the matrix the step solves with."""
        if self._G is None:
            split = self.step_matrix.split
            if split is not None and split[1] is not None:
                self._G = split[1]
            else:
                self._G = self.matrix[self.disc.n:, : self.disc.n].tocsr()
        return self._G

    def stiffness(self):
        """K = K_t + K_f(a_K) (n × n) on the free dofs: the tangent stiffness inside M̂ (without h factors)."""
        return self.disc.stiffness_matrix(self.tissue.K_upper, self.fibre_blocks)

    def _gravity_force(self, g):
        disc = self.disc
        return disc.expand(disc.M @ np.tile(g, len(disc.free_nodes)))

    @property
    def activation_forces(self) -> np.ndarray:
        """A(q) (3N, m): nodal forces of each exciter at full activation."""
        if self._A is None:
            self._A = self.disc.activation_force_matrix(self.fib)
        return self._A

    @property
    def rhs_activation(self) -> np.ndarray:
        if self._rhs_activation is None:
            disc = self.disc
            out = np.zeros((disc.kkt_size, disc.m))
            out[: disc.n] = self.h * self.activation_forces[disc.free_dofs_full]
            out.flags.writeable = False  # shared by every caller of this step
            self._rhs_activation = out
        return self._rhs_activation

    def solve(self, rhs: np.ndarray, refine: bool = True) -> np.ndarray:
        """The step's solution (u⁺, −λ) for one or several right-hand sides (columns)."""
        t = time.perf_counter()
        sol = self.solver.solve(rhs, refine)
        self.timings.solve += time.perf_counter() - t
        return sol

    def activation_response(self, refine: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(x₀, H) with the step's solution x(a) = x₀ + H a exactly (SPEC §2).

        x = (u⁺, −λ) stacks velocities on the free dofs and constraint
        multipliers; x₀ (n + c,) solves the step at a = 0 and column j of H
        (n + c, m) the right-hand side (h A(q) e_j, 0). One multi-right-hand-side
        solve with this step's factorisation: m + 1 back-solves. ``refine=False``
        skips the solver's iterative refinement (relative error from the regularisation
        δ = 1e-8 of :class:`~hydrostat.fe.linsolve.SaddlePoint` times the constraints'
        conditioning: 2e-7 measured on the 740-hex tongue, 1e-7 on the beam): enough for
        choosing a when the step's solution x₀ + H a is refined afterwards, as
        :meth:`Simulator.guarded` does. Computed once per step and ``refine``: the
        controllers and the terms' step data share it.
        """
        cached = self._responses.get(refine)
        if cached is None:
            X = self._solve_with_shift([self.rhs0, self.rhs_activation], refine)
            X.flags.writeable = False  # shared by every caller of this step (controller, horizon, terms)
            cached = self._responses[refine] = (X[:, 0], X[:, 1:])
        return cached

    def target_response(self, J_free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r"""(x₀, H_m = J H_u) by k adjoint solves instead of m: for few target rows (k well below m).

        ``J_free`` (n, k): the target map's transpose on the free dofs, dense (a
        controller's ``J.T``). The step matrix K is symmetric and the activation
        columns (h A e_j, 0) have no constraint part, so with W the velocity rows of
        K⁻¹ [J_freeᵀ-columns; 0]

            H_m = J (K⁻¹)_uu B_u = ((K⁻¹)_uu Jᵀ)ᵀ B_u = Wᵀ B_u,    B_u = h A(q) on the free dofs,

        one back-solve per target row. The solver's regularised inverse is symmetric in
        its velocity block (:class:`~hydrostat.fe.linsolve.SaddlePoint`: P⁻¹; computed, to
        rounding), so W agrees with the direct H_m to the same unrefined accuracy
        (tests/fe/test_step.py). x₀ and the predicted shift's solution come in the
        same back-solves; the step taken then needs one more (:meth:`step_solution`).
        Unrefined, as :meth:`activation_response` with ``refine=False``; computed once
        per step and ``J_free`` (the same array).
        """
        cached = self._target_response
        if cached is not None and cached[0] is J_free:
            return cached[1:]
        J_free = np.asarray(J_free, dtype=float)
        disc = self.disc
        if J_free.ndim != 2 or J_free.shape[0] != disc.n:
            raise HydrostatError(f"the target map has shape {J_free.shape}; the step has {disc.n} free dofs "
                                 "(pass J.T on the free dofs, (n, k))")
        rows = np.zeros((disc.kkt_size, J_free.shape[1]))
        rows[: disc.n] = J_free
        X = self._solve_with_shift([self.rhs0, rows], refine=False)
        W = X[: disc.n, 1:]
        with one_blas_thread():  # (few rows: a small product, which two BLAS threads only slow down)
            H_m = W.T @ self.rhs_activation[: disc.n]
        x0 = X[:, 0].copy()
        x0.flags.writeable = H_m.flags.writeable = False  # shared by every caller of this step
        self._target_response = (J_free, x0, H_m)
        return x0, H_m

    def step_solution(self, a: np.ndarray) -> np.ndarray:
        """The step's unrefined solution (u⁺, −λ) for activations ``a``, one solve (with the predicted
        shift's in the same back-solves): what :meth:`Simulator.guarded` finishes."""
        return self._solve_with_shift([self.rhs(a)], refine=False)[:, 0]

    def _solve_with_shift(self, columns: list[np.ndarray], refine: bool) -> np.ndarray:
        """The step's solution for ``columns`` (vectors or blocks, side by side), with the predicted shift's
        column in the same back-solves when no solve of this step gave it yet (kept as
        :attr:`shift_solution`: the finish's predicted start)."""
        shift = self._shift_column() if self._shift_solution is None else None
        if shift is None:
            return self.solve(np.column_stack(columns), refine)
        X = self.solve(np.column_stack([*columns, shift]), refine)
        self._shift_solution = X[:, -1].copy()
        return X[:, :-1]

    def _shift_column(self) -> np.ndarray | None:
        if self.predicted_shift is None:
            return None
        column = np.zeros(self.disc.kkt_size)
        column[self.disc.n:] = self.predicted_shift
        return column

    def solve_predicted_shift(self) -> np.ndarray | None:
        """K⁻¹ [0; ŝ] solved on its own, when no solve of this step computed it yet (None without a
        prediction): :meth:`Simulator.guarded` calls it for a caller that solved the step itself (e.g.
        ``solve(rhs(a))``), so that such a controller keeps the prediction at one back-solve; the library's
        controllers get it in the same back-solves as the step (``tests/control/test_horizon.py``)."""
        if self._shift_solution is None and self.predicted_shift is not None:
            self._shift_solution = self.solve(self._shift_column(), refine=False)
        return self._shift_solution

    @property
    def shift_solution(self) -> np.ndarray | None:
        """K⁻¹ [0; ŝ] for the predicted shift ŝ, when a solve of this step computed it (else None):
        :meth:`Simulator.guarded` starts the constraint iterations from the step's solution plus it."""
        return self._shift_solution

    def rhs(self, a: np.ndarray) -> np.ndarray:
        """Right-hand side for activations a, from the fibre forces directly."""
        disc = self.disc
        r = self.rhs0.copy()
        if disc.m:
            fa = disc.scatter_full((disc.segments.max_force * disc.segment_activation(a))[:, None] * self.fib.fa)
            r[: disc.n] += self.h * disc.reduce(fa)
        return r

    def advance(self, sol: np.ndarray, a: np.ndarray) -> State:
        """The state after the step with solution ``sol`` = (u⁺, −λ)."""
        disc, h = self.disc, self.h
        u_full = disc.expand(sol[: disc.n]).reshape(-1, 3)
        x_new = self.state.x + h * u_full
        return State(self.state.t + h, x_new, u_full, np.asarray(a, dtype=float).copy(), -sol[disc.n :].copy())


class Simulator:
    """Forward dynamics of a model: ``step(a)`` advances the state by h.

    A step that produces non-finite numbers or a diverging speed raises
    :class:`SimulationError`; the simulator's state stays at the last good
    step (``error.last_good_state``), so nothing finished is lost.
    """

    def __init__(self, model, settings: StepSettings = StepSettings(), jit: bool = True,
                 discretisation: Discretisation | None = None):
        if settings.fibre_stiffness not in ("exact", "nonnegative"):
            raise HydrostatError(f"fibre_stiffness must be 'exact' or 'nonnegative', got {settings.fibre_stiffness!r}")
        self.settings = settings
        self.disc = discretisation or Discretisation(model, jit=jit)
        self.model = model
        # a lagged run has two threads of its own, the step's and the factorisation worker's, one core each:
        # its solvers keep to one MKL thread (lagged.py says what that measured)
        threads = 1 if settings.step_matrix == "lagged" else None
        self.solver = make_solver(settings.linear_solver, n=self.disc.n, threads=threads)
        N = self.disc.n_nodes
        self.state = State(0.0, model.mesh.nodes.copy(), np.zeros((N, 3)), np.zeros(self.disc.m),
                           np.zeros(self.disc.n_constraints))
        self.steps_taken = 0
        self.last_step: LinearisedStep | None = None
        self._implicit = None
        self._lagged = None
        self._committed = None  # (the step, the state it committed): what a lagged factorisation is for
        # (state stepped from, state committed, volume shift its constraint iterations ended at) of the last
        # two steps: the history ``constraint_predictor`` extrapolates
        self._shifts: list[tuple[State, State, np.ndarray]] = []

    @property
    def m(self) -> int:
        return self.disc.m

    def linearise(self, stiffness_activation=None, f_ext=None) -> LinearisedStep:
        """The step system at the current state, factorised (``step_matrix = 'lagged'``: the previous
        step's matrix, factorised while that step finished, where there is one for this state)."""
        aK = self.state.a if stiffness_activation is None else stiffness_activation
        if len(aK) != self.m:
            aK = np.zeros(self.m)
        if self.settings.step_matrix == "lagged":
            if self._lagged is None:
                from .lagged import LaggedFactorisation

                self._lagged = LaggedFactorisation(self)
            ls = self._lagged.linearise(self, aK, f_ext)
        else:
            ls = LinearisedStep(self.disc, self.state, aK, self.settings.h, self.solver, f_ext,
                                self.settings.fibre_stiffness)
        ls.predicted_shift = self.predicted_shift()
        return ls

    def predicted_shift(self) -> np.ndarray | None:
        """ŝ (c,): the volume shift the next step's constraint iterations are predicted to add to its
        constraint rows, 2 s_{k−1} − s_{k−2} from the last two steps (s_{k−1} after one), or None: no
        prediction (``constraint_predictor = 'none'``, no hard constraints, or no history for this state —
        the first step, a state set by hand, a failed step)."""
        s = self.settings
        if s.constraint_predictor == "none" or not self.disc.n_constraints or not s.constraint_iterations:
            return None
        shifts = self._shift_history()
        if not shifts:
            return None
        return 2.0 * shifts[1] - shifts[0] if len(shifts) == 2 else shifts[0].copy()

    def _shift_history(self) -> list[np.ndarray]:
        """The shifts of the last steps that led to the current state, linked by identity (0–2 of them,
        oldest first): what the predictor extrapolates and a continuation saves."""
        history = self._shifts
        if not history or history[-1][1] is not self.state:
            return []
        if len(history) > 1 and history[-2][1] is history[-1][0]:
            return [history[-2][2], history[-1][2]]
        return [history[-1][2]]

    def continuation(self) -> dict[str, np.ndarray]:
        """What the next step takes from the run beyond the state's positions, velocities and activations:
        saved with them (a run record's checkpoint), :meth:`resume` continues the run exactly as this
        simulator would, not at the tolerances' level (with ``integrator='implicit'``, whose factorisation
        carried from step to step is not saved, to its ``implicit_tol``). Arrays, each present only when
        the run has it for the current state:

        - ``constraint_impulse`` (c,): λ of the last step (the lagged step's x_p, the implicit step's guess);
        - ``constraint_shifts`` (1 or 2, c): the constraint predictor's history, oldest first;
        - ``matrix_positions`` (N, 3), ``matrix_stiffness_activation`` (m,), ``matrix_time`` (): the state of
          the matrix a lagged run's next step solves with (the last step's own), rebuilt and factorised on
          resuming.
        """
        out = {}
        st = self.state
        if len(st.constraint_impulse) == self.disc.n_constraints and self.disc.n_constraints:
            out["constraint_impulse"] = st.constraint_impulse.copy()
        shifts = self._shift_history()
        if shifts:
            out["constraint_shifts"] = np.array(shifts, dtype=float)
        matrix_step = self._lagged.next_matrix_step(self) if self._lagged is not None else None
        if matrix_step is not None:
            out["matrix_positions"] = matrix_step.state.x.copy()
            out["matrix_stiffness_activation"] = matrix_step.stiffness_activation.copy()
            out["matrix_time"] = np.array(matrix_step.state.t)
        return out

    def resume(self, state: State, continuation: dict | None = None) -> None:
        """Continue a run from ``state`` with what :meth:`continuation` saved there (λ from the continuation,
        else the state's own; None or {}: from the state alone, as a state set by hand: the constraint
        predictor without history, a lagged run's next step with its own matrix; the run then differs from
        an uninterrupted one at the volume tolerance, or, lagged, by one step's lag). An array that does not
        fit this model is refused; a saved matrix is not used by a current-matrix simulator (a lagged run
        continued with ``step_matrix='current'`` under ``--override``)."""
        arrays = self._continuation_arrays(continuation or {})
        nc, N, m = self.disc.n_constraints, self.disc.n_nodes, self.m
        own = np.asarray(state.constraint_impulse, dtype=float)
        impulse = arrays.get("constraint_impulse", own if own.shape == (nc,) else np.zeros(nc))
        self.wait_for_factorisation()
        self.state = State(state.t, np.asarray(state.x, dtype=float).copy(), np.asarray(state.u, dtype=float).copy(),
                           np.asarray(state.a, dtype=float).copy(), impulse.copy())
        self._committed, self.last_step = None, None
        self._implicit = None  # (its carried factorisation belongs to the run it was stepping)
        self._shifts = []
        if "constraint_shifts" in arrays:
            # the history's links are states by identity; the saved steps' own states are not needed
            starts = [object() for _ in arrays["constraint_shifts"]]
            ends = starts[1:] + [self.state]
            self._shifts = [(start, end, shift.copy())
                            for start, end, shift in zip(starts, ends, arrays["constraint_shifts"])]
        if "matrix_positions" in arrays and self.settings.step_matrix == "lagged":
            from .lagged import LaggedFactorisation

            if self._lagged is None:
                self._lagged = LaggedFactorisation(self)
            matrix_state = State(float(arrays["matrix_time"]), arrays["matrix_positions"].copy(),
                                 np.zeros((N, 3)), np.zeros(m), np.zeros(nc))
            self._lagged.prime(self, matrix_state, arrays["matrix_stiffness_activation"])

    _CONTINUATION_SHAPES = {"constraint_impulse": ("c",), "constraint_shifts": ("1 or 2", "c"),
                            "matrix_positions": ("N", 3), "matrix_stiffness_activation": ("m",), "matrix_time": ()}

    def _continuation_arrays(self, continuation: dict) -> dict[str, np.ndarray]:
        """:meth:`resume`'s continuation as float arrays, each checked against this model (finite, of the
        shape :meth:`continuation` gives), or a HydrostatError naming the entry."""
        from ..errors import HydrostatError

        unknown = sorted(set(continuation) - set(self._CONTINUATION_SHAPES))
        if unknown:
            raise HydrostatError(f"cannot resume: unknown continuation entries {unknown} (a record written by a "
                                 f"newer hydrostat?); this version knows {', '.join(self._CONTINUATION_SHAPES)}")
        sizes = {"c": self.disc.n_constraints, "N": self.disc.n_nodes, "m": self.m}
        arrays = {}
        for key, value in continuation.items():
            a = arrays[key] = np.asarray(value, dtype=float)
            want = tuple(sizes.get(d, d) for d in self._CONTINUATION_SHAPES[key])
            fits = a.ndim == len(want) and all(n in (1, 2) if w == "1 or 2" else n == w for n, w in zip(a.shape, want))
            if not fits:
                raise HydrostatError(f"cannot resume: the saved {key} has shape {a.shape}, this model needs "
                                     f"({', '.join(map(str, want))})")
            if not np.isfinite(a).all():
                raise HydrostatError(f"cannot resume: the saved {key} holds a non-finite number")
        missing = sorted({"matrix_stiffness_activation", "matrix_time"} - set(arrays))
        if "matrix_positions" in arrays and missing:
            raise HydrostatError(f"cannot resume: matrix_positions is saved without {' and '.join(missing)}")
        return arrays

    def wait_for_factorisation(self) -> None:
        """Return once a lagged run's background factorisation (of the last step's matrix, for the next
        step) has finished: before timing something else on the machine, or handing the solvers on.
        Nothing to wait for with ``step_matrix = 'current'``."""
        if self._lagged is not None:
            self._lagged.wait()

    def step(self, a=None, f_ext: np.ndarray | None = None, stiffness_activation=None) -> State:
        """Advance by one step with activations ``a`` (m,), default all zero.

        ``f_ext`` (3N,) are external nodal forces held over the step;
        ``stiffness_activation`` sets the activation at which the fibre
        stiffness enters M̂ (default: ``a``, the consistent linearisation; the
        tracking controller uses the previous step's activation, and replaying
        its run passes that to reproduce it).
        """
        a = self.check_activation(a)
        aK = a if stiffness_activation is None else stiffness_activation

        def solve():
            ls = self.linearise(aK, f_ext)
            return ls, ls.step_solution(a), a  # guarded() refines

        return self.guarded(solve)

    def check_activation(self, a) -> np.ndarray:
        """``a`` as a float vector of length m, or a clear error naming the exciters."""
        a = np.zeros(self.m) if a is None else np.asarray(a, dtype=float).ravel()
        if a.shape != (self.m,):
            raise HydrostatError(
                f"activation vector has {a.size} entries, the model has {self.m} exciters: {self.model.exciter_names}"
            )
        bad = ~np.isfinite(a) | (a < 0.0) | (a > 1.0)
        if bad.any():
            from ..validate import ParameterError

            j = int(np.flatnonzero(bad)[0])
            raise ParameterError(f"activation of exciter {self.model.exciter_names[j]}", float(a[j]),
                                 "a finite number in [0, 1]", "fraction of the exciter's maximum force")
        return a

    def guarded(self, solve) -> State:
        """Run ``solve() -> (LinearisedStep, solution, a)``, finish the step and commit it.

        ``solution`` solves the step for ``a``, rhs0 + rhs_activation a (``LinearisedStep.step_solution``,
        or x₀ + H a from its activation response); the predicted shift's solution
        (``LinearisedStep.shift_solution``, which those solves give in the same back-solves, or one more
        back-solve here for a caller that solved the step otherwise) is added, and the constraint iterations
        start from there. The solution may be unrefined (``refine=False``): finishing refines it
        against the step's right-hand side for ``a`` while it drives the element
        volumes to rest (:meth:`_project_volumes`). Any numerical failure (non-finite numbers, a singular system, an
        inverted element, a diverging speed) raises :class:`SimulationError`
        with the simulator left at the last good state. Callers that solve the
        step system themselves (the tracking controller) use this too.
        """
        good = self.state.copy()
        try:
            # (a lagged run's worker takes the second core: numpy's BLAS keeps to one, hydrostat.fe.blas)
            blas = one_blas_thread() if self.settings.step_matrix == "lagged" else contextlib.nullcontext()
            with np.errstate(divide="raise", over="raise", invalid="raise"), blas:
                ls, sol, a = solve()
                rhs = ls.rhs0 + ls.rhs_activation @ a if self.m else ls.rhs0.copy()
                shift = None
                if ls.solve_predicted_shift() is not None:  # start where the constraint iterations are predicted to end
                    sol = sol + ls.shift_solution
                    shift = ls.predicted_shift
                    rhs[self.disc.n:] += shift
                geometry = None
                if self.settings.integrator == "implicit":
                    try:
                        sol, shift, _ = self._project_volumes(ls, sol, rhs, shift)
                    except (FloatingPointError, ArithmeticError, np.linalg.LinAlgError, ValueError):
                        # one Newton iterate can overshoot where the root is still there (strongly activated
                        # fibres off the plateau): the implicit solve then starts from its own predictor
                        sol = shift = None
                    sol = self._solve_implicit(ls, sol, a)
                else:
                    sol, shift, geometry = self._project_volumes(ls, sol, rhs, shift)
            new = ls.advance(sol, a)
            self._check(new, geometry)
        except (FloatingPointError, ArithmeticError, RuntimeError, np.linalg.LinAlgError, ValueError) as e:
            self.state = good
            self._shifts = []
            raise SimulationError(
                f"step {self.steps_taken} (t = {good.t:.4f} s) failed: {e}; the simulator keeps the state at "
                f"t = {good.t:.4f} s", self.steps_taken, good) from e
        self.state = new
        self.last_step = ls
        self._committed = (ls, new)
        self._shifts = [] if shift is None else (self._shifts + [(ls.state, new, shift)])[-2:]
        self.steps_taken += 1
        return new

    def _solve_implicit(self, ls: LinearisedStep, sol: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The implicit residual's root (u⁺, −λ) from the linearised step's solution ``sol`` (None: from
        the state, i.e. the previous step's root (u⁺, −λ), the movement's predictor).

        The implicit step keeps its factorisation from step to step (it is refreshed when
        its iterations contract slowly), so a run's steps share it as a movement's do.
        """
        if self._implicit is None:
            from .implicit import ImplicitStep

            s = self.settings
            self._implicit = ImplicitStep(self.disc, s.h, s.linear_solver, tol=s.implicit_tol,
                                          fibre_stiffness=s.fibre_stiffness)
        st = ls.state
        u = self.disc.reduce(st.u.ravel())
        if sol is None and len(st.constraint_impulse) == self.disc.n_constraints:
            sol = np.concatenate([u, -st.constraint_impulse])
        return self._implicit.solve(st.x, u, a, st.t, guess=sol, f_ext=ls.f_ext).w

    def _project_volumes(self, ls: LinearisedStep, sol: np.ndarray, rhs: np.ndarray | None = None,
                         shift: np.ndarray | None = None):
        """Chord iterations on R_λ = (V(q + h u⁺) − V₀)/h = 0 with the step's factorisation:
        (solution, the volume shift s they added to the constraint rows, (V, det J) at the solution's
        positions or None).

        Each solves [M̂ Gᵀ; G 0] [δu; δμ] = [0; −R_λ]: the M̂-weighted smallest
        velocity correction that removes the remaining volume error. With
        ``rhs``, the step's right-hand side, ``sol`` may be unrefined: each
        iteration then also carries the residual rhs − A sol (iterative
        refinement), so refinement and chord iterations share their back-solves,
        and the result meets the solver's backward-error tolerance (a
        :class:`~hydrostat.fe.linsolve.SaddlePoint`'s, 1e-14) as a refined solve would.
        ``shift``: the predicted shift that ``rhs`` and ``sol`` already hold (``constraint_predictor``);
        s counts it. The geometry is the last evaluation's, when no correction followed it (the step's
        inversion check then needs no second one).
        """
        disc, h, solver = self.disc, self.settings.h, ls.solver
        chords = self.settings.constraint_iterations if disc.n_constraints else 0
        total = None  # the shift: the prediction plus every volume error added to the constraint rows
        if disc.n_constraints:
            total = np.zeros(disc.n_constraints) if shift is None else np.array(shift, dtype=float)
        if rhs is None and not chords:
            return sol, total, None
        V0, x0, n = disc.V0, self.state.x, disc.n
        b = None if rhs is None else np.array(rhs, dtype=float)
        refinements = getattr(solver, "max_refinements", 0)
        tolerance = getattr(solver, "tolerance", 0.0)
        err = 0.0
        geometry = None
        while True:
            volume_error = None
            if chords:
                geometry = disc.element_geometry(x0 + h * disc.expand(sol[:n]).reshape(-1, 3))
                e = V0 - geometry[0]
                if np.abs(e / V0).max() > self.settings.volume_tolerance:
                    volume_error, chords = e / h, chords - 1
                    total += volume_error
                else:
                    chords = 0  # converged: the volumes are not looked at again
            if b is None:
                if volume_error is None:
                    return sol, total, geometry
                R = np.zeros(disc.kkt_size)
                R[n:] = volume_error
            else:
                if volume_error is not None:
                    b[n:] += volume_error
                R, err = solver.backward_error(b, sol)
                if volume_error is None:
                    if err <= tolerance or refinements == 0:
                        break
                    refinements -= 1
            sol = sol + ls.solve(R, refine=False)
            geometry = None
        if err > 1e-9:
            raise np.linalg.LinAlgError(f"the step system did not converge under refinement (backward error "
                                        f"{err:.1e}): the constraints are (nearly) dependent or M̂ is not positive "
                                        "definite")
        return sol, total, geometry

    def _check(self, s: State, geometry: tuple[np.ndarray, np.ndarray] | None = None):
        """Raise FloatingPointError for a non-finite, inverted or diverging state ``s``; ``geometry``:
        :meth:`Discretisation.element_geometry` at ``s.x`` when already known."""
        if not (np.isfinite(s.x).all() and np.isfinite(s.u).all()):
            node = int(np.flatnonzero(~np.isfinite(s.u).all(axis=1) | ~np.isfinite(s.x).all(axis=1))[0])
            raise FloatingPointError(f"non-finite position or velocity at node {self.model.mesh.node_name(node)}")
        mesh = self.model.mesh
        det = (self.disc.element_geometry(s.x) if geometry is None else geometry)[1].min(axis=1)
        if (det <= 0).any():
            e = int(np.argmin(det))
            raise FloatingPointError(
                f"element {mesh.element_name(e)} inverted (det J = {det[e]:.3g} at a quadrature point, "
                f"nodes {mesh.elements[e].tolist()}): the step was too violent for the mesh; "
                "ramp the activations up or take a smaller step h")
        speed = np.linalg.norm(s.u, axis=1)
        if speed.max() > self.settings.max_speed:
            node = int(speed.argmax())
            raise FloatingPointError(
                f"node {self.model.mesh.node_name(node)} reached {speed.max():.3g} m/s "
                f"(limit max_speed = {self.settings.max_speed} m/s): the simulation diverges"
            )

    # -- energies ---------------------------------------------------------------
    def kinetic_energy(self, state: State | None = None) -> float:
        s = self.state if state is None else state
        u = self.disc.reduce(s.u.ravel())
        return 0.5 * float(u @ (self.disc.M @ u))

    def strain_energy(self, state: State | None = None) -> float:
        s = self.state if state is None else state
        return self.disc.tissue(s.x).energy

    def with_settings(self, **kw) -> "Simulator":
        return Simulator(self.model, replace(self.settings, **kw), discretisation=self.disc)
