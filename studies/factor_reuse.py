r"""Factorisation reuse across steps (issue 10, "real time"): can a step use an older step's factorisation?

Each controlled step factorises its KKT matrix K = [[H, Gᵀ], [G, 0]] (H = M̂) afresh: the regularised
P = H + Gᵀ D⁻¹ G (D = δ·diag(Σ G²/H_kk), δ = 1e-8) by PARDISO, refined against the true K to backward error
1e-14 (:class:`hydrostat.fe.linsolve.SaddlePoint`). The lever studied here skips that factorisation: keep the
factorisation of a step ``age`` steps back and iterate on the *current* true K with it as the preconditioner.

Along a run of the tracking controller on each task (the fresh factorisation every step, as the library
does it), at every step k and for each age a ∈ ``--ages`` the factorisation of step k − a is used for

- ``refinement``: stationary iterative refinement X ← X + K̃_{k−a}⁻¹ (B − K_k X) (the library's own
  refinement loop with a stale inner solve); its rate per application is the spectral contraction
  ρ(I − K̃_{k−a}⁻¹ K_k);
- ``fgmres``: flexible GMRES on K_k, right preconditioned by K̃_{k−a}⁻¹, one Krylov space per column
  advanced in lock step, so that each iteration is one multi-column application (:func:`fgmres`);
- for the right-hand side of the step's response (m + 1 columns: a = 0, then one per activation) and for
  one column (the step's own right-hand side at the chosen activations).

An iteration count is the number of applications of the factorisation until the true normwise backward
error on K_k, max over columns of ‖B − K X‖∞ / (‖B‖∞ + ‖K‖∞ ‖X‖∞), is ≤ 1e-14 (the library's
tolerance); the fresh factorisation's count (1 + its refinements) is given alongside. The answers are
compared with the fresh factorisation's; so are FGMRES with the step's own factorisation and, every
``--detail-every`` steps, the stale FGMRES driven to 1e-15.

Where the contraction comes from: the relative changes of H, G and P between step k − a and k; and,
every ``--detail-every`` steps, the counts with only H or only G stale, block FGMRES (one Krylov space
for all columns), and preconditioned CG on the regularised P_k with P_{k−a} as preconditioner (the
tempting shortcut: P's penalty part Gᵀ D⁻¹ G moves with G 1/δ = 1e8 times as strongly as H does, so a
stale P is no preconditioner for the new one).

Wall time, measured in the same process at every step in a random order: ``fresh`` = numeric
factorisation (into a spare solver, by the step's path) + the refined multi-column solve + the refined
one-column solve, against ``reuse`` at each age = FGMRES for the same two right-hand sides to the same
tolerance (stopping on the residual from stored products, checked on the true K). The step's own
factorisation counts are also recorded (applications of the response solve and of the finish phase's chord
and refinement solves), for the estimate t_factor + n_fresh·t_apply against n_reuse·t_iteration.

Writes results/factor_reuse/factor_reuse.json and factor_reuse.png (iterations against step per age and
task; time per step fresh against reuse). Usage:
python studies/factor_reuse.py [--models artisynth tongue] [--tasks …] [--ages 1 2 5 10] [--steps N]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from hydrostat.fe.linsolve import make_solver
from hydrostat.output.io import save_figure, write_progress
from hydrostat.output.provenance import machine
from hydrostat.validate import distinct_option, option_integer, option_real
from problems import model_option
from problems.tasks import TASK_NAMES

TASKS = ("protrusion", "upward-bending", "left-lateral-bending")
AGES = (1, 2, 5, 10)
TOL = 1e-14
"""Backward error on the true KKT matrix every answer is driven to (SaddlePoint's default)."""
DEEP_TOL = 1e-15
"""A tighter tolerance, every ``--detail-every`` steps: how close the answers come when driven further."""
RESULTS = Path(__file__).resolve().parents[1] / "results" / "factor_reuse"


# -- iterations on the true KKT matrix with a (stale) factorisation as preconditioner -----------------------
def backward_error(A, norm_A: float, B: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R = B − A X, normwise backward error of each column ‖R‖∞ / (‖B‖∞ + ‖A‖∞ ‖X‖∞)):
    :meth:`hydrostat.fe.linsolve.LinearSolver.backward_error` for any A."""
    R = B - A @ X
    scale = np.abs(B).max(axis=0) + norm_A * np.abs(X).max(axis=0)
    return R, np.abs(R).max(axis=0) / np.where(scale > 0, scale, 1.0)


@dataclass
class Iterations:
    """An iterative solve: the answer and the backward error after each application of the preconditioner."""

    X: np.ndarray
    history: list = field(default_factory=list)
    """Max over columns of the true backward error after application 1, 2, … (``fgmres`` with
    ``true_residual=False``: the residual from stored products A z_i, the true one at the last entry)."""
    tol: float = TOL

    @property
    def converged(self) -> bool:
        return bool(self.history) and self.history[-1] <= self.tol

    @property
    def iterations(self) -> int | None:
        """Applications of the preconditioner to reach ``tol``; None if it was not reached."""
        return len(self.history) if self.converged else None

    @property
    def first_rate(self) -> float | None:
        """The contraction of the first refinement step (before the dominant part of the error takes over)."""
        return float(self.history[1] / self.history[0]) if len(self.history) > 1 and self.history[0] > 0 else None

    @property
    def rate(self) -> float | None:
        """Geometric mean contraction of the backward error per application (after the first)."""
        h = [e for e in self.history if e > 0]
        return float((h[-1] / h[0]) ** (1.0 / (len(h) - 1))) if len(h) > 1 else None


def refinement(A, norm_A: float, precond, B: np.ndarray, tol: float = TOL, max_iterations: int = 60) -> Iterations:
    """Stationary iterative refinement X ← X + M⁻¹(B − A X) from X = M⁻¹ B (``precond(R)`` = M⁻¹ R)."""
    X = precond(B)
    out = Iterations(X, tol=tol)
    for k in range(max_iterations):
        R, err = backward_error(A, norm_A, B, X)
        out.history.append(float(err.max()))
        if out.history[-1] <= tol or k == max_iterations - 1:
            break
        X = X + precond(R)
    out.X = X
    return out


def fgmres(A, norm_A: float, precond, B: np.ndarray, tol: float = TOL, max_iterations: int = 60,
           true_residual: bool = True) -> Iterations:
    """Flexible GMRES on A X = B from X = 0, right-preconditioned by ``precond`` (M⁻¹, may be inexact).

    Each column has its own Krylov space (Arnoldi with classical Gram–Schmidt, twice), all advanced in
    lock step, so an iteration is one application of ``precond`` and one product with A on the whole
    block, as a refinement step is. Stops when the normwise backward error of every column is ≤ ``tol``:
    with ``true_residual`` the true B − A X every iteration (one more product: for measuring), else
    the residual B − Σ (A z_i) y_i from the stored products, confirmed by the true one when it says stop
    (iterations continue if the true one disagrees).
    """
    B = np.asarray(B, dtype=float)
    one = B.ndim == 1
    B = B[:, None] if one else B
    N, k = B.shape
    m = max_iterations
    beta = np.linalg.norm(B, axis=0)
    live = beta > 0
    # V[i] (k, N): basis vector i of every column, contiguous; the solver and A get C-ordered (N, k) copies,
    # the layout the library's solves are fast on
    V = np.empty((m + 1, k, N))
    Z = np.empty((m, k, N))
    W = None if true_residual else np.empty((m, k, N))
    Rm = np.zeros((m + 1, m, k))  # the Hessenberg matrix, rotated into triangular form
    cs, sn = np.zeros((m, k)), np.zeros((m, k))
    g = np.zeros((m + 1, k))
    g[0] = beta
    V[0] = (B / np.where(live, beta, 1.0)).T
    out = Iterations(np.zeros_like(B), tol=tol)
    normB = np.abs(B).max(axis=0)
    for j in range(m):
        z = np.ascontiguousarray(precond(np.ascontiguousarray(V[j].T)))  # (N, k)
        Z[j] = z.T
        w = np.ascontiguousarray((A @ z).T)  # (k, N)
        if W is not None:
            W[j] = w
        Vj = V[: j + 1]
        h = np.zeros((j + 1, k))
        for _ in range(2):
            c = np.einsum("ikn,kn->ik", Vj, w)
            w -= np.einsum("ik,ikn->kn", c, Vj)
            h += c
        hn = np.linalg.norm(w, axis=1)
        V[j + 1] = w / np.where(hn > 0, hn, 1.0)[:, None]
        col = np.vstack([h, hn[None]])  # (j+2, k)
        for i in range(j):  # the earlier rotations
            a, b = col[i].copy(), col[i + 1]
            col[i], col[i + 1] = cs[i] * a + sn[i] * b, -sn[i] * a + cs[i] * b
        r = np.hypot(col[j], col[j + 1])
        rs = np.where(r > 0, r, 1.0)
        cs[j], sn[j] = np.where(r > 0, col[j] / rs, 1.0), np.where(r > 0, col[j + 1] / rs, 0.0)
        col[j], col[j + 1] = r, 0.0
        Rm[: j + 2, j] = col
        g[j + 1], g[j] = -sn[j] * g[j], cs[j] * g[j]
        y = np.zeros((j + 1, k))
        for i in range(j, -1, -1):  # back substitution, all columns at once
            d = Rm[i, i]
            rest = np.einsum("ik,ik->k", Rm[i, i + 1: j + 1], y[i + 1:])
            y[i] = np.where(d != 0, (g[i] - rest) / np.where(d != 0, d, 1.0), 0.0)
        y[:, ~live] = 0.0
        X = np.einsum("ik,ikn->nk", y, Z[: j + 1])
        if true_residual:
            _, err = backward_error(A, norm_A, B, X)
        else:
            R = B - np.einsum("ik,ikn->nk", y, W[: j + 1])
            scale = normB + norm_A * np.abs(X).max(axis=0)
            err = np.abs(R).max(axis=0) / np.where(scale > 0, scale, 1.0)
            if err.max() <= tol:  # confirm on the true residual
                _, err = backward_error(A, norm_A, B, X)
        out.history.append(float(err.max()))
        out.X = X
        if out.history[-1] <= tol:
            break
    if one:
        out.X = out.X[:, 0]
    return out


def block_gmres(A, norm_A: float, precond, B: np.ndarray, tol: float = TOL, max_iterations: int = 30) -> Iterations:
    """Block flexible GMRES: one Krylov space shared by all columns (block Arnoldi, QR of each new block,
    the block least-squares problem by lstsq). Each iteration is one application to the whole block, as in
    :func:`fgmres`, over a space k times larger; the true backward error every iteration."""
    B = np.asarray(B, dtype=float)
    N, k = B.shape
    Q, S = np.linalg.qr(B)
    V, Zs = [Q], []
    Hb = np.zeros(((max_iterations + 1) * k, max_iterations * k))
    out = Iterations(np.zeros_like(B), tol=tol)
    for j in range(max_iterations):
        Zs.append(np.asarray(precond(np.ascontiguousarray(V[j]))))
        Wj = A @ Zs[j]
        for _ in range(2):
            for i in range(j + 1):
                Hij = V[i].T @ Wj
                Hb[i * k:(i + 1) * k, j * k:(j + 1) * k] += Hij
                Wj = Wj - V[i] @ Hij
        Qj, Rj = np.linalg.qr(Wj)
        V.append(Qj)
        Hb[(j + 1) * k:(j + 2) * k, j * k:(j + 1) * k] = Rj
        E = np.zeros(((j + 2) * k, k))
        E[:k] = S
        Y = np.linalg.lstsq(Hb[:(j + 2) * k, :(j + 1) * k], E, rcond=None)[0]
        out.X = np.hstack(Zs) @ Y
        _, err = backward_error(A, norm_A, B, out.X)
        out.history.append(float(err.max()))
        if out.history[-1] <= tol:
            break
    return out


def penalised_pcg(P_upper: sp.csr_matrix, precond, b: np.ndarray, tol: float = TOL,
                  max_iterations: int = 100) -> list[float]:
    """Preconditioned CG on P x = b (P given by its upper triangle): the relative residual ‖r‖₂/‖b‖₂ after
    each application of ``precond`` (to show that a stale P is no preconditioner for the new one)."""
    P = P_upper + sp.triu(P_upper, 1).T
    x, r = np.zeros_like(b), b.copy()
    z = precond(r)
    p, rz, nb = z.copy(), r @ z, np.linalg.norm(b)
    hist = []
    for _ in range(max_iterations):
        Ap = P @ p
        alpha = rz / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        hist.append(float(np.linalg.norm(r) / nb))
        if hist[-1] <= tol or not np.isfinite(hist[-1]):
            break
        z = precond(r)
        rz, rz_old = r @ z, rz
        p = z + (rz / rz_old) * p
    return hist


# -- the factorisations of the last steps -----------------------------------------------------------------
class FactorHistory:
    """Factorisations of the last ``depth`` steps, each in its own solver (recycled, oldest first, so each
    keeps its symbolic analysis), with the step's H and G (for the relative changes and the mixed cases)."""

    def __init__(self, solver_name: str, n: int, depth: int):
        self.name, self.n, self.depth = solver_name, n, depth
        self.entries: list[dict] = []
        self.spare: list = []
        self.scratch = make_solver(solver_name, n=n)
        """A solver for the mixed cases (H of one step, G of another)."""

    def push(self, ls) -> None:
        solver = self.spare.pop() if self.spare else make_solver(self.name, n=self.n)
        ls.refactorize(solver)
        A = solver.A
        self.entries.append({"solver": solver, "H": A.H_upper, "G": A.G})
        while len(self.entries) > self.depth:
            self.spare.append(self.entries.pop(0)["solver"])

    def get(self, age: int) -> dict | None:
        return self.entries[-age] if 1 <= age <= len(self.entries) else None

    def solver(self, age: int):
        e = self.get(age)
        return None if e is None else e["solver"]


def stale_precond(solver):
    """M⁻¹ from a SaddlePoint factorisation: its first pass (regularised solve), no refinement against its
    own (old) matrix."""
    return lambda R: solver.solve(R, refine=False)


def _upper(solver) -> sp.csr_matrix:
    """The upper triangle of the regularised P a SaddlePoint factorised (its inner solver's matrix)."""
    inner = solver.inner
    if hasattr(inner, "upper"):
        return inner.upper
    A = solver.A  # SuperLUCholesky keeps only its factor: P again from H, G and the weights
    return sp.csr_matrix((A.H_upper.data + _penalised(A.H_upper, A.G, solver.w), A.H_upper.indices,
                          A.H_upper.indptr), shape=A.H_upper.shape)


def stiffness_over_mass(ls, sim) -> dict:
    """How much M̂ = (1 + hα)M + (hβ + h²)K is the mass: the largest eigenvalue of M̂ against (1 + hα)M
    (1 would be all mass) and the mass's share of vᵀM̂v for a random v."""
    import scipy.sparse.linalg as spla

    h, d = sim.settings.h, sim.model.damping
    cM, cK = 1.0 + h * d.alpha, h * d.beta + h * h
    M = sp.csr_matrix(sim.disc.M) * cM
    H = M + cK * sp.csr_matrix(ls.stiffness())
    m = M.diagonal()
    if M.nnz == np.count_nonzero(m) and (m > 0).all():  # lumped: scale symmetrically
        s = sp.diags(1.0 / np.sqrt(m))
        top = float(spla.eigsh(s @ H @ s, k=1, which="LA", return_eigenvectors=False, tol=1e-6)[0])
    else:
        top = float(spla.eigsh(H, k=1, M=M, which="LA", return_eigenvectors=False, tol=1e-6)[0])
    v = np.random.default_rng(0).normal(size=H.shape[0])
    return {"max_eigenvalue_over_mass": top, "mass_share_random": float(v @ (M @ v) / (v @ (H @ v))),
            "cM": cM, "cK": cK}


def _rel_change(new: sp.csr_matrix, old: sp.csr_matrix) -> float:
    d = (new - old).data
    return float(np.linalg.norm(d) / np.linalg.norm(new.data))


# -- one step ---------------------------------------------------------------------------------------------
def step_measurements(ls, a: np.ndarray, history: FactorHistory, ages, detail: bool, tol: float = TOL) -> dict:
    """Iteration counts and accuracy at the factorised step ``ls`` (its own solver holds the fresh
    factorisation) for each stale factorisation in ``history``."""
    fresh = ls.solver
    A, nA, n = fresh.A, fresh.norm_A, fresh.n
    B = np.column_stack([ls.rhs0, ls.rhs_activation])
    b1 = ls.rhs0 + ls.rhs_activation @ a
    Xf = fresh.solve(B)
    f12 = 1 + fresh.refinements
    fresh.solve(b1)  # counted only: how many refinements one column takes
    f1 = 1 + fresh.refinements
    # the floor of the comparison: the fresh answer refined once more (both at backward error ≤ 1e-14)
    Xf2 = Xf + fresh.solve(B - A @ Xf, refine=False)
    scale_u, scale_l = np.abs(Xf[:n]).max(), np.abs(Xf[n:]).max()

    def diff(X):
        return {"u": float(np.abs(X[:n] - Xf[:n]).max() / scale_u),
                "lambda": float(np.abs(X[n:] - Xf[n:]).max() / scale_l)}

    _, err_f = backward_error(A, nA, B, Xf)
    # FGMRES with the step's own factorisation: the same tolerance by another iteration, whose difference
    # from the refined answer is the spread any answer at backward error 1e-14 has
    own = fgmres(A, nA, stale_precond(fresh), B, tol)
    own1 = fgmres(A, nA, stale_precond(fresh), b1, tol)
    row = {"fresh": {"multi": f12, "one": f1, "backward_error": float(err_f.max()), "floor": diff(Xf2),
                     "fgmres": {"multi": own.iterations, "one": own1.iterations, "difference": diff(own.X)}},
           "ages": {}}
    H, G = A.H_upper, A.G
    for age in ages:
        e = history.get(age)
        if e is None:
            continue
        M = stale_precond(e["solver"])
        ref = refinement(A, nA, M, B, tol)
        gm = fgmres(A, nA, M, B, tol)
        gm1 = fgmres(A, nA, M, b1, tol)
        _, err = backward_error(A, nA, B, gm.X)
        r = {"refinement": {"multi": ref.iterations, "rate": ref.rate, "first_rate": ref.first_rate},
             "fgmres": {"multi": gm.iterations, "one": gm1.iterations, "history": gm.history,
                        "backward_error": float(err.max()), "difference": diff(gm.X)},
             "change": {"H": _rel_change(H, e["H"]), "G": _rel_change(G, e["G"]),
                        "P": _rel_change(_upper(fresh), _upper(e["solver"]))}}
        if detail:
            # only H stale (the old H with the current G), only G stale; and CG on the regularised P
            for label, (Hm, Gm) in {"H_stale": (e["H"], G), "G_stale": (H, e["G"])}.items():
                s = history.scratch
                s.factorize_split(Hm, Gm, lambda w, Hm=Hm, Gm=Gm: _penalised(Hm, Gm, w))
                r["refinement"][label] = refinement(A, nA, stale_precond(s), B, tol).iterations
            r["block_gmres"] = block_gmres(A, nA, M, B, tol).iterations
            # the same iteration driven further: its difference from the fresh answer shrinks with the
            # tolerance (the difference at 1e-14 is that tolerance's, not the stale factorisation's)
            deep = fgmres(A, nA, M, B, DEEP_TOL)
            r["fgmres"]["deep"] = {"tol": DEEP_TOL, "multi": deep.iterations, "difference": diff(deep.X)}
            rhs = b1[:n] + G.T @ (fresh.w * b1[n:])  # the regularised system's right-hand side for b1
            old = e["solver"].inner
            r["penalised_pcg"] = penalised_pcg(_upper(fresh), lambda v: old.solve(v[:, None])[:, 0], rhs, tol)
        row["ages"][str(age)] = r
    return row


def _penalised(H_upper: sp.csr_matrix, G: sp.csr_matrix, w: np.ndarray) -> np.ndarray:
    """The data of P = H + Gᵀ diag(w) G in H_upper's pattern, for a mixed pair (H of one step, G of another):
    ``gram`` for :meth:`~hydrostat.fe.linsolve.SaddlePoint.factorize_split` (Gᵀ W G lies inside H's
    pattern: an element's gradient pairs fall on its own stiffness block)."""
    Q = sp.triu(G.T @ sp.diags(w) @ G).tocsr()
    rows = np.repeat(np.arange(H_upper.shape[0]), np.diff(H_upper.indptr))
    values = np.asarray(Q[rows, H_upper.indices]).ravel()
    if not np.isclose(np.abs(values).sum(), np.abs(Q.data).sum(), rtol=1e-12, atol=0):
        raise ValueError("Gᵀ W G reaches outside H's pattern")
    return values


def step_timings(ls, a: np.ndarray, history: FactorHistory, ages, spare, rng, tol: float = TOL,
                 response_tol: float | None = None) -> dict:
    """Milliseconds of ``fresh`` (factorise into ``spare`` + refined multi-column solve + refined one-column
    solve) and of ``reuse`` at each age (FGMRES for the two with the stale factorisation), in random order.
    ``response_tol``: the m + 1 columns as the controller takes them instead, unrefined (fresh) or by FGMRES
    to this backward error (reuse); the one-column solve, the step taken, stays at ``tol``."""
    fresh_A = ls.solver.A
    nA = ls.solver.norm_A
    B = np.column_stack([ls.rhs0, ls.rhs_activation])
    b1 = ls.rhs0 + ls.rhs_activation @ a
    out = {}

    def run_fresh():
        t0 = time.perf_counter()
        ls.refactorize(spare)
        t1 = time.perf_counter()
        spare.solve(B, refine=response_tol is None)
        t2 = time.perf_counter()
        spare.solve(b1)
        t3 = time.perf_counter()
        out["fresh"] = {"total": 1e3 * (t3 - t0), "factor": 1e3 * (t1 - t0), "multi": 1e3 * (t2 - t1),
                        "one": 1e3 * (t3 - t2)}

    def run_reuse(age):
        M = stale_precond(history.solver(age))
        t0 = time.perf_counter()
        gm = fgmres(fresh_A, nA, M, B, tol if response_tol is None else response_tol, true_residual=False)
        t1 = time.perf_counter()
        gm1 = fgmres(fresh_A, nA, M, b1, tol, true_residual=False)
        t2 = time.perf_counter()
        out[str(age)] = {"total": 1e3 * (t2 - t0), "multi": 1e3 * (t1 - t0), "one": 1e3 * (t2 - t1),
                         "iterations": [gm.iterations, gm1.iterations]}

    jobs = [run_fresh] + [(lambda age=age: run_reuse(age)) for age in ages if history.get(age) is not None]
    for i in rng.permutation(len(jobs)):
        jobs[i]()
    return out


class _Counter:
    """Counts the applications of a SaddlePoint factorisation (its regularised solves) and their columns."""

    def __init__(self, solver):
        self.calls = []
        inner = solver._solve_regularised

        def counted(R):
            self.calls.append(R.shape[1])
            return inner(R)

        solver._solve_regularised = counted

    def take(self) -> list[int]:
        calls, self.calls = self.calls, []
        return calls


# -- a task ------------------------------------------------------------------------------------------------
def run_task(model_name: str, task_name: str, artisynth: str | None, ages, steps: int | None,
             detail_every: int, timing: bool, seed: int = 0, progress: bool = True,
             response_tol: float | None = None) -> dict:
    from problems import get_model_with_exciters, model_spec
    from problems.tasks import TASK_EXCITERS, controller_defaults, get_task
    from hydrostat.control.controller import ControllerSettings, TrackingController
    from hydrostat.fe.step import Simulator

    # "artisynth-refined": the tongue refined once (5920 hexes)
    refined = model_name.endswith("-refined")
    base = model_name.removesuffix("-refined")
    options = {"refine": 1} if refined else {}
    model = get_model_with_exciters(model_spec(base, artisynth), TASK_EXCITERS.get(task_name), **options)
    task = get_task(task_name, model, data_dir=artisynth if base == "artisynth" else None)
    sim = Simulator(model)
    ctl = TrackingController.for_task(sim, task, settings=ControllerSettings(**controller_defaults(model)))
    name = sim.solver.name
    history = FactorHistory(sim.settings.linear_solver, sim.disc.n, max(ages))
    spare = make_solver(sim.settings.linear_solver, n=sim.disc.n)
    counter = _Counter(sim.solver)
    rng = np.random.default_rng(seed)
    n_steps = int(np.ceil(task.duration / sim.settings.h - 1e-9)) if steps is None else steps
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, desc=f"{task_name} on {model.name}", unit="step")
    rows = []
    for k in range(n_steps):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cs = ctl.step(k)
        calls = counter.take()  # the step's own applications: the response's, then the finish's
        ls = sim.last_step
        if k == 0:
            balance = stiffness_over_mass(ls, sim)
        row = {"step": k, "t": float(cs.state.t), "step_ms": cs.timings,
               "own_applications": {"multi": sum(1 for c in calls if c > 1), "one": sum(1 for c in calls if c == 1)}}
        row.update(step_measurements(ls, cs.a, history, ages, detail=(k % detail_every == detail_every - 1)))
        if timing:
            row["timings"] = step_timings(ls, cs.a, history, ages, spare, rng, response_tol=response_tol)
        counter.take()  # the measurements' own solves with the step's solver
        rows.append(row)
        history.push(ls)
        if bar is not None:
            bar.update()
            r1 = row["ages"].get(str(min(ages)), {}).get("fgmres", {})
            bar.set_postfix_str(f"age {min(ages)}: {r1.get('multi')}/{r1.get('one')} it")
    if bar is not None:
        bar.close()
    return {"model": model_name, "model_name": model.name, "task": task_name, "dof": sim.disc.n,
            "constraints": sim.disc.n_constraints, "hexes": model.mesh.n_elements, "activations": sim.m,
            "solver": name, "step_matrix": balance, "steps": rows,
            "summary": summarise(rows, ages, timing, response_tol)}


def _median(values):
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def _median_count(values):
    """Median of iteration counts, an unconverged one (None) counted as more than any: None if that is the median."""
    v = [np.inf if x is None else x for x in values]
    m = float(np.median(v)) if v else np.inf
    return m if np.isfinite(m) else None


def _max(values):
    """The largest value, None if any is None (an iteration that did not converge)."""
    v = list(values)
    return None if any(x is None for x in v) or not v else max(v)


def summarise(rows, ages, timing: bool, response_tol: float | None = None) -> dict:
    """Medians over the steps (and worst cases) per age; fresh alongside. ``response_tol``: the timings'
    m + 1 columns were taken as the controller takes them (:func:`step_timings`): one unrefined application
    fresh, FGMRES to that backward error with reuse."""
    out = {"fresh": {"multi": _median(r["fresh"]["multi"] for r in rows),
                     "one": _median(r["fresh"]["one"] for r in rows),
                     "own_multi": _median(r["own_applications"]["multi"] for r in rows),
                     "own_one": _median(r["own_applications"]["one"] for r in rows),
                     "floor_u_max": max(r["fresh"]["floor"]["u"] for r in rows),
                     "fgmres_multi": _median(r["fresh"]["fgmres"]["multi"] for r in rows),
                     "fgmres_one": _median(r["fresh"]["fgmres"]["one"] for r in rows),
                     "fgmres_difference_u_max": max(r["fresh"]["fgmres"]["difference"]["u"] for r in rows),
                     "fgmres_difference_lambda_max": max(r["fresh"]["fgmres"]["difference"]["lambda"] for r in rows)},
           "ages": {}}
    for age in ages:
        rs = [r["ages"][str(age)] for r in rows if str(age) in r["ages"]]
        if not rs:
            continue
        gm = [r["fgmres"] for r in rs]
        s = {"steps": len(rs),
             "fgmres_multi": _median_count(g["multi"] for g in gm), "fgmres_multi_max": _max(g["multi"] for g in gm),
             "fgmres_one": _median_count(g["one"] for g in gm), "fgmres_one_max": _max(g["one"] for g in gm),
             "unconverged": sum(g["multi"] is None or g["one"] is None for g in gm),
             "refinement_multi": _median_count(r["refinement"]["multi"] for r in rs),
             "refinement_unconverged": sum(r["refinement"]["multi"] is None for r in rs),
             "refinement_multi_max": _max(r["refinement"]["multi"] for r in rs),
             "contraction": _median(r["refinement"]["rate"] for r in rs),
             "contraction_first": _median(r["refinement"]["first_rate"] for r in rs),
             "backward_error_max": max(g["backward_error"] for g in gm),
             "difference_u_max": max(g["difference"]["u"] for g in gm),
             "difference_lambda_max": max(g["difference"]["lambda"] for g in gm),
             "change_H": _median(r["change"]["H"] for r in rs), "change_G": _median(r["change"]["G"] for r in rs),
             "change_P": _median(r["change"]["P"] for r in rs)}
        det = [r for r in rs if "penalised_pcg" in r]
        if det:
            s["block_gmres_multi"] = _median_count(r["block_gmres"] for r in det)
            deep = [r["fgmres"]["deep"] for r in det]
            s["deep"] = {"tol": DEEP_TOL, "multi": _median_count(d["multi"] for d in deep),
                         "unconverged": sum(d["multi"] is None for d in deep),
                         "difference_u_max": max(d["difference"]["u"] for d in deep),
                         "difference_lambda_max": max(d["difference"]["lambda"] for d in deep)}
            s["H_stale_refinement"] = _median_count(r["refinement"]["H_stale"] for r in det)
            s["G_stale_refinement"] = _median_count(r["refinement"]["G_stale"] for r in det)
            s["penalised_pcg_best_relres"] = _median(min(r["penalised_pcg"]) for r in det)
            s["penalised_pcg_converged"] = sum(min(r["penalised_pcg"]) <= TOL for r in det)
            s["penalised_pcg_steps"] = len(det)
        out["ages"][str(age)] = s
    if timing:
        tr = [r["timings"] for r in rows[1:]]  # the first step pays one-off analysis
        f = {k: _median(t["fresh"][k] for t in tr) for k in ("total", "factor", "multi", "one")}
        # the estimate from the fresh path's own cost per application (a GMRES iteration taken to cost one
        # refinement step): t_factor + n_fresh t_apply against n_reuse t_apply
        fresh_multi = out["fresh"]["multi"] if response_tol is None else 1
        t12, t1 = f["multi"] / fresh_multi, f["one"] / out["fresh"]["one"]
        reuse = {}
        for age in ages:
            ts = [t for t in tr if str(age) in t]
            if not ts:
                continue
            r = {k: _median(t[str(age)][k] for t in ts) for k in ("total", "multi", "one")}
            # a timed solve stopped unconverged (None) is slower than it looks: not counted as faster
            converged = [t for t in ts if None not in t[str(age)]["iterations"]]
            r.update(steps=len(ts), unconverged=len(ts) - len(converged),
                     faster_steps=sum(t[str(age)]["total"] < t["fresh"]["total"] for t in converged))
            # the timed solves' own counts (at response_tol for the m + 1 columns, when given)
            counts = [_median_count(t[str(age)]["iterations"][i] for t in ts) for i in (0, 1)]
            r["iterations"] = {"multi": counts[0], "one": counts[1]}
            if None not in counts:
                r["estimate"] = counts[0] * t12 + counts[1] * t1
            reuse[str(age)] = r
        # refactorising every r steps (ages 0 … r − 1 in turn), from the medians, where every age is measured
        cycle = {"1": f["total"]}
        for period in range(2, max(ages) + 2):
            parts = [f["total"]] + [reuse.get(str(a), {}).get("total") for a in range(1, period)]
            if all(p is not None for p in parts):
                cycle[str(period)] = float(np.mean(parts))
        # the most applications a stale factorisation may take on the m + 1 columns and still save time
        # (the one-column solve counted as free)
        break_even = fresh_multi + f["factor"] / t12
        out["timing_ms"] = {"fresh": f, "reuse": reuse, "response_tolerance": response_tol, "per_application": {"multi": t12, "one": t1},
                            "break_even_multi_applications": break_even,
                            "refactorise_every": cycle,
                            "controlled_step_total": _median(r["step_ms"]["total"] for r in rows[1:])}
    return out


def compact(obj, digits: int = 3):
    """``obj`` with every float rounded to ``digits`` significant digits (the results stay small)."""
    if isinstance(obj, dict):
        return {k: compact(v, digits) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [compact(v, digits) for v in obj]
    if isinstance(obj, float):
        return float(f"{obj:.{digits - 1}e}")
    return obj


def to_table(rows: list[dict]) -> dict:
    """Per-step rows as one table: ``columns`` (dotted paths of the rows' numbers) and ``rows`` (one list a
    step, null where a step has no such number). The FGMRES histories are left out (their lengths are the
    counts); the table is what :func:`from_table` turns back into rows."""
    flat = [_flatten(r) for r in rows]
    columns = list(dict.fromkeys(k for f in flat for k in f))
    return {"columns": columns, "rows": [[f.get(c) for c in columns] for f in flat]}


def from_table(table: dict) -> list[dict]:
    """The rows of :func:`to_table` (without the numbers that were null)."""
    out = []
    for values in table["rows"]:
        row: dict = {}
        for path, v in zip(table["columns"], values):
            if v is None:
                continue
            *parents, last = path.split(".")
            d = row
            for p in parents:
                d = d.setdefault(p, {})
            d[last] = v
        out.append(row)
    return out


def _flatten(obj, prefix: str = "") -> dict:
    out = {}
    for k, v in obj.items():
        key = f"{prefix}{k}"
        if k == "history":
            continue
        if k == "penalised_pcg" and isinstance(v, list):
            v = {"iterations": len(v), "best": min(v)}
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        elif isinstance(v, (list, tuple)):
            out.update({f"{key}.{i}": x for i, x in enumerate(v)})
        else:
            out[key] = v
    return out


def write_results(path: Path, record: dict) -> None:
    """Strict JSON, indented, but each step of a case's table on one line (the results stay small)."""
    from hydrostat.output.io import strict_json, write_atomic

    tables = []

    def hold(case):
        steps = case["steps"]
        tables.append(steps["rows"])
        return {**case, "steps": {"columns": steps["columns"], "rows": f"@rows{len(tables) - 1}@"}}

    text = strict_json({**record, "cases": [hold(c) for c in record["cases"]]}, where=path.name)
    for i, rows in enumerate(tables):
        lines = ",\n        ".join(strict_json(r, where=f"{path.name}.cases[{i}].steps", indent=None) for r in rows)
        text = text.replace(f'"@rows{i}@"', f"[\n        {lines}\n      ]")
    write_atomic(path, (text + "\n").encode())


def _get(d, *path):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


# -- figure ------------------------------------------------------------------------------------------------
def figure(cases: list[dict], path: Path) -> None:
    """Per model two rows, one column per task: FGMRES applications to 1e-14 against step for each age
    (solid: the m + 1 columns, dotted: one column; black: the fresh factorisation's own count), and the
    interleaved milliseconds of fresh factorisation + solves against reuse at each age (running median
    over 5 steps, log scale)."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    models = list(dict.fromkeys(c["model"] for c in cases))
    tasks = list(dict.fromkeys(c["task"] for c in cases))
    timed = any("timing_ms" in c["summary"] for c in cases)
    per = 2 if timed else 1
    fig = Figure(figsize=(max(6.4, 3.6 * len(tasks)), 2.3 * per * len(models) + 0.5), dpi=100,
                 layout="constrained")
    axes = fig.subplots(per * len(models), len(tasks), squeeze=False, sharex=True)
    run_ages = sorted({int(a) for c in cases for r in c["steps"] for a in r.get("ages", {})})
    # the usual ages keep their colours from figure to figure; any other takes a colour none of them has
    # (never black or grey, the fresh factorisation's and the legend's line styles)
    palette = {1: "tab:blue", 2: "tab:green", 3: "tab:purple", 5: "tab:orange", 10: "tab:red"}
    spare = iter(["tab:brown", "tab:pink", "tab:olive", "tab:cyan", "gold", "navy", "teal", "maroon"])
    for age in run_ages:
        if age not in palette:
            palette[age] = next(spare, "tab:cyan")

    def colour(age: int) -> str:
        return palette[age]

    tolerances = {c["summary"].get("timing_ms", {}).get("response_tolerance") for c in cases} - {None}
    for case in cases:
        i, j = per * models.index(case["model"]), tasks.index(case["task"])
        steps = case["steps"]
        ages = sorted({int(a) for r in steps for a in r.get("ages", {})})
        ax = axes[i, j]
        for age in ages:
            rs = [r for r in steps if str(age) in r.get("ages", {})]
            for key, style in (("multi", "-"), ("one", ":")):
                it = [_get(r, "ages", str(age), "fgmres", key) for r in rs]
                ax.plot([r["step"] for r in rs], [np.nan if v is None else v for v in it], color=colour(age),
                        ls=style, lw=1.2, label=f"age {age}" if key == "multi" else None)
        ax.plot([r["step"] for r in steps], [r["fresh"]["multi"] for r in steps], color="k", lw=1.2, label="fresh")
        ax.set_title(f"{case['model']} ({case['dof']} dof, m = {case['activations']}): {case['task']}", fontsize=8)
        ax.set_ylim(bottom=0)
        if j == 0:
            ax.set_ylabel("applications to 1e-14", fontsize=8)
        if timed and "timing_ms" in case["summary"]:
            ax = axes[i + 1, j]
            tr = [r for r in steps if "timings" in r][1:]
            ks = [r["step"] for r in tr]
            ax.plot(ks, _running_median([_get(r, "timings", "fresh", "total") for r in tr]), color="k", lw=1.2)
            for age in ages:
                ax.plot(ks, _running_median([_get(r, "timings", str(age), "total") for r in tr]),
                        color=colour(age), lw=1.0)
            ax.set_yscale("log")
            ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.yaxis.set_major_formatter(ScalarFormatter())
            ax.yaxis.set_minor_formatter(NullFormatter())
            ax.tick_params(axis="y", which="both", labelsize=7)
            if j == 0:
                ax.set_ylabel("ms per step, linear algebra\n(running median of 5)", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("step")
    timing = "timing: both solves" + (
        f"; timed to {', '.join(f'{t:g}' for t in sorted(tolerances))}" if tolerances else "")
    handles = [Line2D([], [], color=colour(a), label=f"age {a}") for a in run_ages] + [
        Line2D([], [], color="k", label="fresh factorisation"),
        Line2D([], [], color="grey", label=f"m + 1 columns ({timing})"),
        Line2D([], [], color="grey", ls=":", label="one column")]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 4 if len(tasks) > 1 else 3),
               fontsize=8)
    save_figure(fig, path, dpi="figure")


def _running_median(values, width: int = 5) -> np.ndarray:
    v = np.array([np.nan if x is None else x for x in values], dtype=float)
    h = width // 2
    return np.array([np.nanmedian(v[max(0, i - h): i + h + 1]) if np.isfinite(v[max(0, i - h): i + h + 1]).any()
                     else np.nan for i in range(len(v))])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artisynth", default=os.environ.get("HYDROSTAT_ARTISYNTH_DIR"))
    p.add_argument("--models", nargs="+", default=["artisynth", "tongue"], action=distinct_option(),
                   type=model_option(refined=True), help="artisynth, tongue, or artisynth-refined (the ArtiSynth tongue with every hex split into 8)")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASK_NAMES, action=distinct_option())
    p.add_argument("--ages", nargs="+", type=option_integer(minimum=1), default=list(AGES), action=distinct_option(),
                   help="steps a factorisation is kept before it is renewed (each ≥ 1)")
    p.add_argument("--steps", type=option_integer(minimum=1), default=None,
                   help="steps per task (default: the whole task)")
    p.add_argument("--detail-every", type=option_integer(minimum=1), default=10,
                   help="every so many steps: H or G stale alone, CG on the regularised P")
    p.add_argument("--no-timing", action="store_true", help="skip the interleaved wall-time measurement")
    p.add_argument("--response-tolerance", type=option_real(minimum=0.0, strict_minimum=True), default=None,
                   help="time the m + 1 columns as the controller takes them: fresh unrefined against FGMRES "
                        "to this backward error (default: both refined to 1e-14)")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--plot-only", action="store_true", help="redraw the figure from the JSON written before")
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.plot_only:
        import json

        cases = json.loads((out / "factor_reuse.json").read_text())["cases"]
        figure([{**c, "steps": from_table(c["steps"])} for c in cases], out / "factor_reuse.png")
        return
    load_start = os.getloadavg()
    cases = []

    def save(complete: bool):  # after every case: an interrupted study keeps the cases it finished
        write_progress(out / "factor_reuse.json", {
            "tolerance": TOL, "ages": args.ages,
            "cases": compact([{**c, "steps": to_table(c["steps"])} for c in cases]),
            "command": " ".join(["python studies/factor_reuse.py", *(argv if argv is not None else sys.argv[1:])]),
            "machine": machine(load_start, threads={k: os.environ.get(k) for k in ("HYDROSTAT_THREADS",
                                                                                    "MKL_NUM_THREADS")})},
                       complete, writer=write_results)

    for name in args.models:
        if name.partition("-")[0] == "artisynth" and not args.artisynth:
            print("skipping the ArtiSynth tongue: pass --artisynth PATH or set HYDROSTAT_ARTISYNTH_DIR")
            continue
        for task in args.tasks:
            case = run_task(name, task, args.artisynth, args.ages, args.steps, args.detail_every,
                            timing=not args.no_timing, response_tol=args.response_tolerance)
            cases.append(case)
            s = case["summary"]
            print(f"{case['model_name']} {task}: fresh {s['fresh']['multi']:.0f}/{s['fresh']['one']:.0f} "
                  "applications; " + ", ".join(
                      f"age {a}: FGMRES {v['fgmres_multi']}/{v['fgmres_one']}, refinement {v['refinement_multi']}"
                      for a, v in s["ages"].items()), flush=True)
            if "timing_ms" in s:
                t = s["timing_ms"]
                print("  ms per step: fresh {:.1f}; reuse ".format(t["fresh"]["total"]) +
                      ", ".join(f"age {a} {v['total']:.1f}" for a, v in t["reuse"].items()), flush=True)
            save(complete=False)
    save(complete=True)
    figure(cases, out / "factor_reuse.png")


if __name__ == "__main__":
    main()
