r"""The discretised step as a CasADi Function, for horizons and trajectory optimisation.

``step_residual(disc)`` returns R(q, u, u⁺, λ, a, f_ext) = (R_u, R_λ) with

    q⁺  = q + h u⁺
    R_u = M(u⁺ − u) − h[f_e(q⁺) + f_f(q⁺, a) + f_ext − αM u⁺ − βK(q) u⁺] − G(q⁺)ᵀ λ
    R_λ = (V(q⁺) − V₀) / h                       (hard incompressibility only)

on the free degrees of freedom. It is built from the same element and
segment kernels as the numeric path (:mod:`hydrostat.fe.kernels`), mapped over
all elements inside one MX graph, so derivatives are exact AD; K(q) u⁺ is a
forward-mode directional derivative, never a stored matrix. The numeric
:class:`~hydrostat.fe.step.LinearisedStep` is one Newton iteration on R from
(u⁺, λ) = (0, 0): ``tests/test_symbolic.py`` checks that identity.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.sparse as sp

from . import kernels
from .assembly import Discretisation


def _dm(A: sp.spmatrix) -> ca.DM:
    A = sp.csc_matrix(A)
    A.sort_indices()
    return ca.DM(ca.Sparsity(A.shape[0], A.shape[1], A.indptr.tolist(), A.indices.tolist()), A.data)


class SymbolicModel:
    """MX expressions of forces and volumes of a discretised model."""

    def __init__(self, disc: Discretisation):
        self.disc = disc
        model = disc.model
        N, E, S = disc.n_nodes, disc.n_elements, disc.n_segments
        self.x_rest = model.mesh.nodes.ravel().copy()
        # free positions → all 3N positions: x = P q + x_fixed
        P = sp.csr_matrix((np.ones(disc.n), (disc.free_dofs_full, np.arange(disc.n))), shape=(3 * N, disc.n))
        self.P = _dm(P)
        self.x_fixed = ca.DM(np.where(np.isin(np.arange(3 * N), disc.free_dofs_full), 0.0, self.x_rest))
        # element gather (24E × 3N) and scatter-reduce (n × 24E) as sparse matrices
        cols = disc.el_dofs_full.ravel()
        Gth = sp.csr_matrix((np.ones(24 * E), (np.arange(24 * E), cols)), shape=(24 * E, 3 * N))
        self.gather_el = _dm(Gth)
        self.scatter_el = _dm(P.T @ Gth.T)
        self.el_force = kernels.element_force_function(model.material, model.incompressibility).map(E, "serial")
        self.dNdX = ca.DM(disc.dNdX.T)
        self.wdet = ca.DM(disc.wdet.T)
        self.V0 = ca.DM(disc.V0[None, :])
        if S:
            ci = disc.seg_dofs_full[:, :3].ravel()
            cj = disc.seg_dofs_full[:, 3:].ravel()
            self.gather_i = _dm(sp.csr_matrix((np.ones(3 * S), (np.arange(3 * S), ci)), shape=(3 * S, 3 * N)))
            self.gather_j = _dm(sp.csr_matrix((np.ones(3 * S), (np.arange(3 * S), cj)), shape=(3 * S, 3 * N)))
            Sg = sp.csr_matrix((np.ones(6 * S), (np.arange(6 * S), disc.seg_dofs_full.ravel())), shape=(6 * S, 3 * N))
            self.scatter_seg = _dm(P.T @ Sg.T)
            self.seg_force = kernels.segment_force_function(model.passive_fibres).map(S, "serial")
            self.lopt = ca.DM(disc.segments.rest_length[None, :])
            self.fmax = ca.DM(disc.segments.max_force[None, :])
            self.excitation = _dm(disc.excitation)
        self.M = _dm(disc.M)

    def positions(self, q):
        return ca.mtimes(self.P, q) + self.x_fixed

    def tissue(self, q):
        """Elastic force on free dofs (n), element volumes (1×E), gradients (24×E)."""
        E = self.disc.n_elements
        xe = ca.reshape(ca.mtimes(self.gather_el, self.positions(q)), 24, E)
        f, V, dV, _ = self.el_force(xe, self.dNdX, self.wdet, self.V0)
        return ca.mtimes(self.scatter_el, ca.vec(f)), V, dV

    def constraint_force(self, dV, lam):
        """G(q)ᵀ λ on free dofs."""
        return ca.mtimes(self.scatter_el, ca.vec(dV * ca.repmat(ca.reshape(lam, 1, -1), 24, 1)))

    def fibre_force(self, q, a):
        """Σ_s F_max,s (a_s f_L + f_P) n scattered to free dofs."""
        disc = self.disc
        if disc.n_segments == 0:
            return ca.MX.zeros(disc.n)
        S = disc.n_segments
        x = self.positions(q)
        xi = ca.reshape(ca.mtimes(self.gather_i, x), 3, S)
        xj = ca.reshape(ca.mtimes(self.gather_j, x), 3, S)
        fa, fp = self.seg_force(xi, xj, self.lopt)
        aseg = ca.reshape(ca.mtimes(self.excitation, a), 1, S)
        w = (self.fmax * aseg)
        total = fa * ca.repmat(w, 6, 1) + fp * ca.repmat(self.fmax, 6, 1)
        return ca.mtimes(self.scatter_seg, ca.vec(total))


def step_residual(disc: Discretisation, h: float) -> ca.Function:
    """R(q, u, u_next, lam, a, f_ext) → (R_u, R_lam): the fully implicit step (module doc)."""
    sm = SymbolicModel(disc)
    model = disc.model
    n, nc, m = disc.n, disc.n_constraints, disc.m
    q = ca.MX.sym("q", n)
    u = ca.MX.sym("u", n)
    un = ca.MX.sym("u_next", n)
    lam = ca.MX.sym("lam", nc)
    a = ca.MX.sym("a", m)
    fext = ca.MX.sym("f_ext", n)
    alpha, beta = model.damping.alpha, model.damping.beta
    qn = q + h * un
    f_n, V_n, dV_n = sm.tissue(qn)
    f_k, _, _ = sm.tissue(q)
    Ku = -ca.jtimes(f_k, q, un)  # K(q) u⁺ by forward AD
    f = f_n + sm.fibre_force(qn, a) + fext
    Mun = ca.mtimes(sm.M, un)
    Ru = ca.mtimes(sm.M, un - u) - h * (f - alpha * Mun - beta * Ku)
    if nc:
        Ru = Ru - sm.constraint_force(dV_n, lam)
        Rl = ca.reshape(V_n - sm.V0, nc, 1) / h
    else:
        Rl = ca.MX.zeros(0, 1)
    return ca.Function("step_residual", [q, u, un, lam, a, fext], [Ru, Rl],
                       ["q", "u", "u_next", "lam", "a", "f_ext"], ["R_u", "R_lam"])
