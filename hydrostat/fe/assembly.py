"""Numeric assembly: compiled kernels over all elements and segments, scattered
into fixed sparse patterns.

Everything that does not change between steps — quadrature, degree-of-freedom
maps, the sparsity pattern of the step matrix and the scatter indices into it
— is computed once here. A step then costs two kernel calls (all hexes, all
segments, in compiled C) and a few ``np.bincount`` scatters: no Python loop
over elements or quadrature points.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import scipy.sparse as sp

from . import kernels
from .forcelength import blemker_active_slope
from .jit import CFLAGS, HOT_CFLAGS, compile_function, jit_disabled
from .model import Model


_COMPILED: dict[tuple, object] = {}


def _compiled(factory, key: tuple, jit: bool, flags: tuple[str, ...] = CFLAGS):
    """Build and compile a kernel once per process for each physics key and compiler flags: (function, SX
    instructions of one evaluation, the measure of its work that :class:`_Kernel` threads by)."""
    if (key, jit, flags) not in _COMPILED:
        f = factory()
        _COMPILED[key, jit, flags] = compile_function(f, enabled=jit, flags=flags), f.n_instructions()
    return _COMPILED[key, jit, flags]


#: a kernel map runs on threads only when it does at least this many SX instructions per call (n × one
#: evaluation's): below, starting the threads costs more than they save, and beside other processes a thread
#: waits for a time slice. Measured on the 740-hex tongue, two cores: the hex map (740 × 49k, AD form) 9.3 ms serial
#: against 5.4 ms on two threads; the fibre segments' (1574 × 0.5k) 0.33 ms serial against 0.70 ms threaded.
THREADED_MIN_INSTRUCTIONS = 2_000_000


def kernel_threads() -> int:
    """Threads for the element and segment kernels: $HYDROSTAT_THREADS, else all cores when there are more
    than two, else one.

    Why not two of two: the map's threads wake an idle core for every call, and the rest of a step
    (scatters, PARDISO on one thread, the QP) is serial, so the second core is rarely free when the map
    needs it. On the two-core machine, interleaved runs of the controlled step (protrusion on the 740-hex
    tongue, same process, results bit-identical), serial against two threads: at idle 33.1 against 32.2 and
    35.1 against 34.8 ms (lateral bending) in one window, 30.9 against 32.7 ms in another; beside one busy
    process 31.6 against 33.2 ms; beside two 47.6 against 60.3 ms. The 5920-hex refined tongue's assembly:
    66.5 against 67.9 ms. Timed alone, call after call, the hex map is 1.5× faster on two threads; in the
    loop that gain is gone, and under load it turns into a loss. (These are CasADi's map; the hot
    kernels now run vectorised, :mod:`hydrostat.fe.simd`, 4.4× faster on one thread, and split their
    blocks over the same number of threads.)
    """
    from ..validate import environment_integer

    env = environment_integer("HYDROSTAT_THREADS", "threads of the element and segment kernels", minimum=1)
    if env is not None:
        return env
    cores = os.cpu_count() or 1
    return cores if cores > 2 else 1


def _map_threads(n: int, instructions: int) -> int:
    """Threads for a kernel over ``n`` elements of ``instructions`` SX instructions each: :func:`kernel_threads`
    when the call is big enough to pay for them (:data:`THREADED_MIN_INSTRUCTIONS`), else one."""
    threads = kernel_threads()
    if threads > 1 and n >= 4 * threads and n * instructions >= THREADED_MIN_INSTRUCTIONS:
        return threads
    return 1


def simd_enabled() -> bool:
    """Whether hot kernels run vectorised across elements (:mod:`hydrostat.fe.simd`): $HYDROSTAT_SIMD is 1
    (the default, also when unset) or 0 (CasADi's map instead: the same numbers to rounding)."""
    from ..validate import choice

    raw = os.environ.get("HYDROSTAT_SIMD", "").strip() or "1"
    return choice("$HYDROSTAT_SIMD", raw, ("0", "1"), "vectorise the hot kernels across elements") == "1"


class _Kernel:
    """A mapped CasADi Function evaluated into preallocated numpy buffers."""

    def __init__(self, factory, key: tuple, n: int, jit: bool, hot: bool = False):
        """``hot``: evaluated on every step's path, so compiled with :data:`~hydrostat.fe.jit.HOT_CFLAGS`
        and, where its code allows, vectorised across elements (:mod:`hydrostat.fe.simd`)."""
        self.n = n
        self.simd = None
        """The vectorised kernel, when this kernel runs as one (else None: CasADi's map)."""
        if hot and jit and n > 0 and simd_enabled() and not jit_disabled():
            self.simd = _vectorised(factory, key, n)
        self.fresh_outputs = self.simd is not None
        """Each call returns new arrays (else buffers that the next call overwrites)."""
        if self.simd is not None:
            self.fn, self.threads, self.out = None, self.simd.threads, self.simd.out
            return
        # compile the one-element kernel (its cache entry serves every mesh size), map at run time;
        # elements are independent, so the map can run on threads (kernel_threads: HYDROSTAT_THREADS=1 keeps
        # it serial, e.g. in parallel sweeps), when the call is big enough to pay for them
        fn, instructions = _compiled(factory, key, jit, HOT_CFLAGS if hot else CFLAGS)
        self.threads = threads = _map_threads(n, instructions)
        """Threads the map runs on."""
        if n <= 0:
            self.fn = None
        elif self.threads > 1:
            self.fn = fn.map(n, "thread", threads)
        else:
            self.fn = fn.map(n, "serial")
        if self.fn is not None:
            self._buf, self._run = self.fn.buffer()
            self.out = [np.zeros((n, self.fn.size1_out(i))) for i in range(self.fn.n_out())]
            for i, o in enumerate(self.out):
                self._buf.set_res(i, memoryview(o))
            self._args = [None] * self.fn.n_in()

    def set_arg(self, i: int, a: np.ndarray):
        if self.simd is not None:
            return self.simd.set_arg(i, a)
        a = np.ascontiguousarray(a, dtype=float)
        self._args[i] = a  # keep alive: the buffer holds a raw pointer
        self._buf.set_arg(i, memoryview(a))

    def __call__(self, *args):
        if self.simd is not None:
            return self.simd(*args)
        for i, a in enumerate(args):
            if a is not None:
                self.set_arg(i, a)
        self._run()
        return self.out


_VECTORISED: dict[tuple, object] = {}  # (physics key, lanes) → VectorKernel, or the reason it was refused (str)


def _vectorised(factory, key: tuple, n: int):
    """The kernel vectorised across ``n`` elements, or None (the rewrite refused it: the reason is kept in
    ``_VECTORISED``). Built once per physics, lane count (:func:`~hydrostat.fe.simd.native_lanes`) and process."""
    from .simd import SimdKernel, SimdUnsupported, VectorKernel, native_lanes

    lanes = native_lanes()
    built = _VECTORISED.get((key, lanes))
    if built is None:
        try:
            built = _VECTORISED[key, lanes] = VectorKernel.build(factory(), HOT_CFLAGS, lanes)
        except SimdUnsupported as e:
            built = _VECTORISED[key, lanes] = str(e)
    if isinstance(built, str):
        return None
    return SimdKernel(built, n, threads=_map_threads(n, built.instructions))


def segment_kernel(passive, segments, jit: bool = True) -> _Kernel:
    """The fibre segments' kernel for passive law ``passive``, their rest lengths set (a hot kernel: built
    for the lane count :func:`~hydrostat.fe.simd.native_lanes` says now)."""
    kernel = _Kernel(partial(kernels.segment_kernel_function, passive), ("segment", passive.key()), len(segments),
                     jit, hot=True)
    if len(segments):
        kernel.set_arg(2, segments.rest_length[:, None])
    return kernel


@dataclass
class TissueState:
    """Tissue quantities at one configuration (free-dof ordering where reduced)."""

    f: np.ndarray
    """Internal elastic force on every node dof (3N,)."""
    K_upper: np.ndarray | None
    """Upper triangles of the element stiffness blocks (E, 300, :data:`~hydrostat.fe.kernels.UPPER_ROWS`);
    None from :meth:`Discretisation.tissue_forces`."""
    V: np.ndarray
    """Element volumes (E,)."""
    dV: np.ndarray
    """Element volume gradients (E, 24)."""
    energy: float
    """Total strain energy, J."""
    _K: np.ndarray | None = field(default=None, repr=False)

    @property
    def K(self) -> np.ndarray | None:
        """Element stiffness blocks (E, 576), row-major 24 × 24 (expanded from ``K_upper`` on first use)."""
        if self._K is None and self.K_upper is not None:
            self._K = kernels.full_blocks(self.K_upper)
        return self._K


@dataclass
class FibreState:
    fa: np.ndarray  # (S, 6) unit active forces
    Ka: np.ndarray  # (S, 36) unit active stiffness
    fp: np.ndarray
    Kp: np.ndarray
    length: np.ndarray
    direction: np.ndarray | None = None
    """Unit vectors n = (x_j − x_i)/l (S, 3)."""


class Discretisation:
    """Precomputed numeric structure of a :class:`~hydrostat.fe.model.Model`."""

    def __init__(self, model: Model, jit: bool = True):
        self.model = model
        mesh = model.mesh.check()
        self.mesh = mesh
        N, E = mesh.n_nodes, mesh.n_elements
        self.n_nodes, self.n_elements = N, E
        dNdX, wdet = mesh.quadrature()
        # per element: for each q the (8, 3) block ∂N/∂X in column-major order
        self.dNdX = np.ascontiguousarray(np.transpose(dNdX, (0, 1, 3, 2)).reshape(E, -1))
        self.wdet = np.ascontiguousarray(wdet)
        self.V0 = mesh.element_volumes()

        # degrees of freedom: node-major (x, y, z per node), fixed nodes removed
        free = np.ones(N, dtype=bool)
        free[model.fixed_nodes] = False
        self.free_nodes = np.flatnonzero(free)
        node_dof = np.full(N, -1, dtype=np.int64)
        node_dof[self.free_nodes] = np.arange(len(self.free_nodes))
        dof = np.full((N, 3), -1, dtype=np.int64)
        dof[self.free_nodes] = 3 * node_dof[self.free_nodes, None] + np.arange(3)
        self.dof = dof  # (N, 3) free dof index or −1
        self.n = 3 * len(self.free_nodes)
        self.free_dofs_full = (3 * self.free_nodes[:, None] + np.arange(3)).ravel()  # into 3N

        self.el_dofs_full = (3 * mesh.elements[:, :, None] + np.arange(3)).reshape(E, 24)
        self.el_dofs = dof[mesh.elements].reshape(E, 24)

        self.segments = model.muscles.segments(mesh)
        S = len(self.segments)
        self.n_segments = S
        seg_nodes = self.segments.nodes
        self.seg_dofs_full = (3 * seg_nodes[:, :, None] + np.arange(3)).reshape(S, 6)
        self.seg_dofs = dof[seg_nodes].reshape(S, 6)
        self.excitation = model.muscles.excitation_matrix(self.segments)  # (S, m)
        self.m = self.excitation.shape[1]
        self._activation_scatter = None

        mat, inc, pas = model.material, model.incompressibility, model.passive_fibres
        self.element_kernel = _Kernel(partial(kernels.element_kernel_function, mat, inc),
                                      ("hex", mat.key(), inc.key(mat)), E, jit, hot=True)
        self.element_kernel.set_arg(1, self.dNdX)
        self.element_kernel.set_arg(2, self.wdet)
        self.element_kernel.set_arg(3, self.V0[:, None])
        # forces only (no K_e): the implicit step's residual needs f, V, ∂V/∂x at every chord iterate
        self._force_kernel_args = (partial(kernels.element_force_function, mat, inc), ("hex_force", mat.key(),
                                                                                      inc.key(mat)), E, jit, True)
        self._force_kernel = None
        self.segment_kernel = segment_kernel(pas, self.segments, jit)

        self._geometry_kernel = _Kernel(kernels.hex_geometry_function, ("hex_geometry",), E, jit, hot=True)

        self._build_patterns()
        self._build_mass()

    # -- mass -------------------------------------------------------------------
    def _build_mass(self):
        from . import element as hex8

        xi, w = hex8.gauss_points()
        N = hex8.shape_functions(xi)  # (q, 8)
        rho = self.model.density
        Me = rho * np.einsum("eq,qa,qb->eab", self.wdet, N, N)  # (E, 8, 8) scalar blocks
        if self.model.mass == "lumped":
            nodal = np.zeros(self.n_nodes)
            np.add.at(nodal, self.mesh.elements.ravel(), Me.sum(axis=2).ravel())
            self.nodal_mass = nodal
            self.mass_diag = np.repeat(nodal, 3)[self.free_dofs_full]
            self.mass_blocks = None
        else:
            self.nodal_mass = None
            self.mass_diag = np.zeros(self.n)
            self.mass_blocks = np.einsum("eab,ij->eaibj", Me, np.eye(3)).reshape(len(Me), 576)
        self.mass_upper = None if self.mass_blocks is None else kernels.upper_blocks(self.mass_blocks)
        self.M = self.stiffness_matrix(
            self.mass_blocks if self.mass_blocks is not None else np.zeros((self.n_elements, 576)),
            diag=self.mass_diag,
        ).tocsr()

    # -- patterns ---------------------------------------------------------------
    def _build_patterns(self):
        """Fixed CSC pattern of K (n×n) and of the KKT matrix [[K, Gᵀ], [G, 0]]."""
        n, E = self.n, self.n_elements
        hard = self.model.incompressibility.hard
        nc = E if hard else 0
        self.n_constraints = nc
        er = np.repeat(self.el_dofs, 24, axis=1).ravel()
        ec = np.tile(self.el_dofs, (1, 24)).ravel()
        sr = np.repeat(self.seg_dofs, 6, axis=1).ravel()
        sc = np.tile(self.seg_dofs, (1, 6)).ravel()
        dr = np.arange(n)
        gr = np.repeat(n + np.arange(E), 24) if hard else np.zeros(0, dtype=np.int64)
        gc = self.el_dofs.ravel() if hard else np.zeros(0, dtype=np.int64)
        rows = [er, sr, dr, gr, gc]
        cols = [ec, sc, dr, gc, gr]
        self._valid = [(r >= 0) & (c >= 0) for r, c in zip(rows, cols)]
        R = np.concatenate([r[v] for r, v in zip(rows, self._valid)])
        C = np.concatenate([c[v] for c, v in zip(cols, self._valid)])
        size = n + nc
        key = C * size + R  # column-major: CSC order
        uniq, inv = np.unique(key, return_inverse=True)
        self.kkt_size = size
        self.kkt_nnz = len(uniq)
        self.kkt_indices = (uniq % size).astype(np.int32)
        colptr = np.zeros(size + 1, dtype=np.int64)
        np.add.at(colptr, (uniq // size) + 1, 1)
        self.kkt_indptr = np.cumsum(colptr).astype(np.int32)
        counts = np.cumsum([0] + [int(v.sum()) for v in self._valid])
        self._scatter = [inv[counts[i] : counts[i + 1]] for i in range(len(rows))]
        # the same scatter as sparse 0/1 matrices (one sparse product per part, no masked copies of the
        # blocks; G and Gᵀ summed into one): measured on the 740-hex tongue 11.7 → 7.5 ms per matrix
        def scatter_matrix(parts):
            cols = np.concatenate([np.flatnonzero(self._valid[i]) for i in parts])
            dst = np.concatenate([self._scatter[i] for i in parts])
            return sp.csr_matrix((np.ones(len(cols)), (dst, cols)), shape=(self.kkt_nnz, self._valid[parts[0]].size))

        self._scatter_matrices = [scatter_matrix([0]), scatter_matrix([1]), scatter_matrix([2]), scatter_matrix([3, 4])]
        # element blocks given as upper triangles (E, 300): entry (a, b) of the full block reads column
        # UPPER_OF_FULL[a·24 + b] of its element's triangle
        S = self._scatter_matrices[0].tocoo()
        upper_cols = (S.col // 576) * 300 + kernels.UPPER_OF_FULL[S.col % 576]
        self._upper_scatter = sp.csr_matrix((S.data, (S.row, upper_cols)), shape=(self.kkt_nnz, E * 300))
        # the stiffness-only pattern (upper-left block) shares positions with the KKT's
        self.kkt_in_K = (uniq % size < n) & (uniq // size < n)
        self._spd = None

    def kkt_matrix(self, diag, el_blocks, seg_blocks, dV, el_scale: float = 1.0, seg_scale: float = 1.0) -> sp.csc_matrix:
        """[[M̂, Gᵀ], [G, 0]] from diagonal, element and segment stiffness blocks (times ``el_scale`` and
        ``seg_scale``, applied after the scatter: no scaled copy of the blocks). Element blocks are
        (E, 576) full or (E, 300) upper triangles (:data:`~hydrostat.fe.kernels.UPPER_ROWS`).

        The constraint rows are entered with a + sign in both places, giving a
        symmetric matrix; the multiplier of this form is −λ of SPEC §1.
        """
        data = np.zeros(self.kkt_nnz)
        scatter = list(self._scatter_matrices)
        if np.shape(el_blocks)[-1] == 300:
            scatter[0] = self._upper_scatter
        for S, p, c in zip(scatter, (el_blocks, seg_blocks, diag, dV), (el_scale, seg_scale, 1.0, 1.0)):
            if S.nnz:
                part = S @ np.asarray(p, dtype=float).ravel()
                data += part if c == 1.0 else c * part
        return sp.csc_matrix((data, self.kkt_indices, self.kkt_indptr), shape=(self.kkt_size, self.kkt_size))

    # -- the SPD step matrix without the KKT matrix ------------------------------------------
    def _spd_plan(self) -> dict:
        """Scatter maps of element upper triangles, segment blocks and a diagonal straight into the upper
        triangle of the n × n stiffness pattern (CSR), and of the volume gradients into G (CSR).

        The pairs of one element's volume gradient, ∂V_e/∂x_a ∂V_e/∂x_b (a ≤ b), fall on the entries of its
        own stiffness block, so Gᵀ W G goes through the element map too.
        """
        if self._spd is not None:
            return self._spd
        n, E, S = self.n, self.n_elements, self.n_segments
        ra, rb = self.el_dofs[:, kernels.UPPER_ROWS], self.el_dofs[:, kernels.UPPER_COLS]  # (E, 300)
        sa, sb = np.repeat(self.seg_dofs, 6, axis=1), np.tile(self.seg_dofs, (1, 6))  # (S, 36)
        el_ok = ((ra >= 0) & (rb >= 0)).ravel()
        # a segment block is full: keep each entry once, in the upper triangle (its mirror lies below)
        seg_ok = ((sa >= 0) & (sb >= 0) & (sa <= sb)).ravel()
        er, ec = np.minimum(ra, rb).ravel()[el_ok], np.maximum(ra, rb).ravel()[el_ok]
        key = np.concatenate([er * n + ec, sa.ravel()[seg_ok] * n + sb.ravel()[seg_ok], np.arange(n) * (n + 1)])
        uniq, dst = np.unique(key, return_inverse=True)  # sorted keys: CSR order
        nnz = len(uniq)
        indptr = np.searchsorted(uniq // n, np.arange(n + 1)).astype(np.int32)
        n_el, n_seg = int(el_ok.sum()), int(seg_ok.sum())

        def scatter(src, part, width):
            return sp.csr_matrix((np.ones(len(src)), (part, src)), shape=(nnz, width))

        g_ok = self.el_dofs >= 0
        g_rows = np.broadcast_to(np.arange(E)[:, None], g_ok.shape)[g_ok]
        self._spd = dict(
            indptr=indptr, indices=(uniq % n).astype(np.int32), nnz=nnz,
            el=scatter(np.flatnonzero(el_ok), dst[:n_el], E * 300),
            seg=scatter(np.flatnonzero(seg_ok), dst[n_el:n_el + n_seg], S * 36),
            diag=dst[n_el + n_seg:],
            g_take=np.flatnonzero(g_ok.ravel()),
            g_indptr=np.searchsorted(g_rows, np.arange(E + 1)).astype(np.int32),
            g_indices=self.el_dofs[g_ok].astype(np.int32))
        return self._spd

    @property
    def spd_diagonal(self) -> np.ndarray:
        """Positions of the diagonal entries in the data of :meth:`spd_parts`'s H (its fixed pattern)."""
        return self._spd_plan()["diag"]

    def spd_parts(self, diag, el_upper, seg_blocks, dV, el_scale: float = 1.0, seg_scale: float = 1.0):
        """The step matrix's H = M̂ as its upper triangle (CSR, n × n), G (CSR, c × n) and the map
        w ↦ data of the upper triangle of Gᵀ diag(w) G in H's pattern (w > 0: the penalty weights D⁻¹): what
        :meth:`~hydrostat.fe.linsolve.SaddlePoint.factorize_split` takes. The same matrix as
        :meth:`kkt_matrix`, without forming the KKT matrix or the lower triangle."""
        plan = self._spd_plan()
        data = plan["el"] @ np.asarray(el_upper, dtype=float).ravel()
        if el_scale != 1.0:
            data *= el_scale
        if self.n_segments:
            data += seg_scale * (plan["seg"] @ np.asarray(seg_blocks, dtype=float).ravel())
        data[plan["diag"]] += diag
        H = sp.csr_matrix((data, plan["indices"], plan["indptr"]), shape=(self.n, self.n))
        if not self.n_constraints:
            return H, None, None
        dV = np.asarray(dV, dtype=float)
        G = sp.csr_matrix((dV.ravel()[plan["g_take"]], plan["g_indices"], plan["g_indptr"]),
                          shape=(self.n_constraints, self.n))

        def gram(w):
            # fixed dofs' gradient entries are outside the map, so they need no masking here; √w on the
            # gradients first and np.take rather than fancy indexing: 1.02 → 0.68 ms on the 740-hex tongue
            root = dV * np.sqrt(w)[:, None]
            pairs = np.take(root, kernels.UPPER_ROWS, axis=1)
            pairs *= np.take(root, kernels.UPPER_COLS, axis=1)
            return plan["el"] @ pairs.ravel()

        return H, G, gram

    def stiffness_matrix(self, el_blocks, seg_blocks=None, diag=None) -> sp.csc_matrix:
        """K (n×n) in the same pattern (used for tests and static solves)."""
        S = self.n_segments
        seg = np.zeros((S, 36)) if seg_blocks is None else seg_blocks
        d = np.zeros(self.n) if diag is None else diag
        dV = np.zeros((self.n_elements, 24))
        return self.kkt_matrix(d, el_blocks, seg, dV)[: self.n, : self.n]

    # -- evaluation ---------------------------------------------------------------
    def tissue(self, x: np.ndarray) -> TissueState:
        """Elastic forces and stiffness of the tissue at nodal positions x (N, 3)."""
        xe = x[self.mesh.elements].reshape(self.n_elements, 24)
        k = self.element_kernel
        f_e, K_upper, V, dV, W = k(xe)
        f = np.bincount(self.el_dofs_full.ravel(), weights=f_e.ravel(), minlength=3 * self.n_nodes)
        if not k.fresh_outputs:  # copies: the map's output buffers are overwritten by the next call
            K_upper, V, dV = K_upper.copy(), V.copy(), dV.copy()
        return TissueState(f, K_upper, V[:, 0], dV, float(W.sum()))

    def element_geometry(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(V (E,), det J (E, 8) at the 2×2×2 Gauss points) at nodal positions x (N, 3), in one compiled
        pass: :meth:`HexMesh.element_volumes` and :meth:`HexMesh.jacobian_determinants` to rounding."""
        V, detJ = self._geometry_kernel(x[self.mesh.elements].reshape(self.n_elements, 24))
        return V[:, 0], detJ

    def tissue_forces(self, x: np.ndarray) -> TissueState:
        """As :meth:`tissue` without the element stiffness (``K`` is None): a fraction of the cost."""
        if self._force_kernel is None:  # compiled on first use: only the implicit step needs it
            self._force_kernel = k = _Kernel(*self._force_kernel_args)
            k.set_arg(1, self.dNdX)
            k.set_arg(2, self.wdet)
            k.set_arg(3, self.V0[:, None])
        xe = x[self.mesh.elements].reshape(self.n_elements, 24)
        f_e, V, dV, W = self._force_kernel(xe)
        f = np.bincount(self.el_dofs_full.ravel(), weights=f_e.ravel(), minlength=3 * self.n_nodes)
        return TissueState(f, None, V[:, 0].copy(), dV.copy(), float(W.sum()))

    def fibres(self, x: np.ndarray) -> FibreState:
        if self.n_segments == 0:
            z = np.zeros((0, 6))
            return FibreState(z, np.zeros((0, 36)), z, np.zeros((0, 36)), np.zeros(0))
        s = self.segments.nodes
        k = self.segment_kernel
        fa, Ka, fp, Kp, l = k(x[s[:, 0]], x[s[:, 1]])
        if not k.fresh_outputs:  # the map's buffers are overwritten by the next call
            fa, Ka, fp, Kp, l = fa.copy(), Ka.copy(), fp.copy(), Kp.copy(), l.copy()
        length = l[:, 0]
        direction = (x[s[:, 1]] - x[s[:, 0]]) / length[:, None]
        return FibreState(fa, Ka, fp, Kp, length, direction)

    def scatter_full(self, seg_vals: np.ndarray) -> np.ndarray:
        """Sum per-segment 6-vectors into a 3N vector."""
        return np.bincount(self.seg_dofs_full.ravel(), weights=seg_vals.ravel(), minlength=3 * self.n_nodes)

    def activation_force_matrix(self, fib: FibreState) -> np.ndarray:
        """A (3N, m): column j = nodal forces of exciter j at full activation (a_j = 1)."""
        S, m = self.n_segments, self.m
        if S == 0 or m == 0:
            return np.zeros((3 * self.n_nodes, m))
        if self._activation_scatter is None:
            # each (segment, exciter) pair of the excitation matrix puts its 6 weighted values at fixed
            # positions of the dense (3N, m) result: one bincount per step instead of a sparse product
            E = sp.coo_matrix(self.excitation)
            self._activation_scatter = (E.row, E.data[:, None] * self.segments.max_force[E.row, None],
                                        (self.seg_dofs_full[E.row] * m + E.col[:, None]).ravel())
        seg, weight, dst = self._activation_scatter
        A = np.bincount(dst, (fib.fa[seg] * weight).ravel(), minlength=3 * self.n_nodes * m)
        return A.reshape(3 * self.n_nodes, m)

    def segment_activation(self, a: np.ndarray) -> np.ndarray:
        return self.excitation @ np.asarray(a, dtype=float)

    def fibre_force(self, fib: FibreState, a: np.ndarray) -> np.ndarray:
        """Σ_s F_max,s (a_s f_L n + f_P n) scattered to 3N."""
        if self.n_segments == 0:
            return np.zeros(3 * self.n_nodes)
        fm = self.segments.max_force
        aseg = self.segment_activation(a)
        return self.scatter_full((fm * aseg)[:, None] * fib.fa + fm[:, None] * fib.fp)

    def fibre_stiffness_blocks(self, fib: FibreState, a: np.ndarray, nonnegative: bool = False) -> np.ndarray:
        """Segment stiffness blocks (S, 36) at activations a.

        ``nonnegative`` drops the negative axial part −F_max a f_L'(r)/l_opt · n nᵀ
        that a segment on a falling limb of the force–length curve (r > 1, or
        r ≤ 0.4 … ) contributes: it makes M̂ indefinite and the semi-implicit
        step unstable, while the geometric part (F/l)(I − n nᵀ) stays.
        """
        if self.n_segments == 0:
            return np.zeros((0, 36))
        fm = self.segments.max_force
        aseg = self.segment_activation(a)
        K = (fm * aseg)[:, None] * fib.Ka + fm[:, None] * fib.Kp
        if nonnegative:
            lopt = self.segments.rest_length
            slope = blemker_active_slope(fib.length / lopt) / lopt
            drop = fm * aseg * np.maximum(-slope, 0.0)
            s = np.flatnonzero(drop > 0.0)  # active segments on a falling limb: usually a few
            if s.size:
                n = fib.direction[s]
                dnn = drop[s, None, None] * n[:, :, None] * n[:, None, :]
                Ks = K[s].reshape(-1, 6, 6)  # the block [[nn, −nn], [−nn, nn]] (symmetric: layout-independent)
                Ks[:, :3, :3] += dnn
                Ks[:, 3:, 3:] += dnn
                Ks[:, :3, 3:] -= dnn
                Ks[:, 3:, :3] -= dnn
                K[s] = Ks.reshape(-1, 36)
        return K

    def reduce(self, v_full: np.ndarray) -> np.ndarray:
        return v_full[self.free_dofs_full]

    def expand(self, v: np.ndarray, x_fixed: np.ndarray | None = None) -> np.ndarray:
        out = np.zeros(3 * self.n_nodes) if x_fixed is None else x_fixed.ravel().copy()
        out[self.free_dofs_full] = v
        return out
