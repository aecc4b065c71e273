r"""Element kernels vectorised across elements: one compiled call evaluates L elements in SIMD lanes.

CasADi maps a kernel over elements by calling its compiled scalar code once per element; the C
compiler cannot vectorise across those calls, so a 740-hex kernel runs at about one operation per
cycle. An SX kernel's generated code is straight-line scalar code on local variables (loads from the
inputs, arithmetic, a few ``pow`` calls, stores). The same code with ``double`` replaced by a GCC/Clang
vector of L doubles (``__attribute__((vector_size(8 L)))``) evaluates L elements at once, lane by lane
the same IEEE operations in the same order: the results agree with the scalar kernel to rounding
(the compiler may contract a·b + c into one FMA differently; measured: ≤ 7e-16 relative on the
tongue's hex kernel). The compiled code reads its inputs and writes its outputs in the callers'
element-major arrays, lane by lane (a few thousand scalar moves per block against tens of thousands
of vector operations), so no layout copies are made.

This rewrite is done here because no library does it: CasADi's map has no cross-element SIMD mode.
The rewrite accepts only the statement forms it knows (listed in :data:`_RULES`) and refuses any other
with :class:`SimdUnsupported`, and the caller then uses CasADi's own map, so an unknown construct costs
speed, never correctness. Measured on the 740-hex tongue's hex kernel (B-matrix form, -O2, AVX-512):
1.1 ms against CasADi's serial map's 4.8 ms.

A block holds one vector register's worth of elements (:func:`native_lanes`). Wider vectors than the
hardware's are correct too (the compiler splits each operation) but spill: on an AVX2 machine (AMD EPYC,
no AVX-512) the hex kernel took 1.9 ms with 4 lanes against 2.5 ms with 8 and 3.8 ms with 2 (740 hexes,
medians of 100 calls, each count in its own process, twice in turn).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import re
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

#: the lane counts a vector kernel may be built with ($HYDROSTAT_SIMD_LANES)
LANE_COUNTS = (1, 2, 4, 8, 16)


def native_lanes() -> int:
    """Elements per vector block: $HYDROSTAT_SIMD_LANES (one of :data:`LANE_COUNTS`), else the doubles in one
    vector register of the compiler's native target (:func:`hydrostat.fe.jit.native_target`): 8 with AVX-512,
    4 with AVX/AVX2, 2 otherwise."""
    from ..validate import choice
    from .jit import native_target

    raw = os.environ.get("HYDROSTAT_SIMD_LANES", "").strip()
    if raw:
        return int(choice("$HYDROSTAT_SIMD_LANES", raw, tuple(str(n) for n in LANE_COUNTS),
                          "elements per vector block of the vectorised kernels"))
    return native_target().vector_bytes // 8

_A = r"a\d+"
_NUM = r"-?(?:\d+\.?\d*(?:e[+-]?\d+)?)"
_LOGIC = {"<": "lt", "<=": "le", "==": "eq", "!=": "ne", "&&": "and", "||": "or"}


def _operand(v: str) -> str:
    return v if v.startswith("a") else f"VC({v})"


def _arithmetic(m, lanes):
    if not (m[2].startswith("a") or m[4].startswith("a")):
        return None  # two constants: CasADi folds those, so this is not its code
    return f"  {m[1]}=({m[2]}{m[3]}{m[4]});"  # a vector op a scalar broadcasts


#: the statement forms of CasADi's SX code generation that the rewrite understands, each with its vector
#: form (None: refused); any other statement raises SimdUnsupported
_RULES = [
    (rf"casadi_real (?:{_A}, )*{_A};", lambda m, L: m[0].replace("casadi_real", "vreal", 1)),  # declarations
    (rf"({_A})=arg\[(\d+)\]\? arg\[\2\]\[(\d+)\] : 0;", lambda m, L: f"  {m[1]}=LD(arg[{m[2]}],IN{m[2]},{m[3]});"),
    (rf"if \(res\[(\d+)\]!=0\) res\[\1\]\[(\d+)\]=({_A});", lambda m, L: f"  ST(res[{m[1]}],OUT{m[1]},{m[2]},{m[3]});"),
    (rf"({_A})=\(({_A}|{_NUM})([-+*/])({_A}|{_NUM})\);", _arithmetic),
    (rf"({_A})=\(-({_A})\);", lambda m, L: m[0]),
    (rf"({_A})=({_NUM});", lambda m, L: f"  {m[1]}=VC({m[2]});"),
    (rf"({_A})=({_A});", lambda m, L: m[0]),
    (rf"({_A})=casadi_sq\(({_A})\);", lambda m, L: f"  {m[1]}=({m[2]}*{m[2]});"),
    # lane-wise math (CasADi's casadi_fabs/fmin/fmax are C99's fabs/fmin/fmax)
    (rf"({_A})=(?:casadi_(?=fabs))?(sqrt|exp|log|fabs|sin|cos|tan|tanh|floor|ceil)\(({_A})\);",
     lambda m, L: f"  {m[1]}=v_{m[2]}({m[3]});"),
    (rf"({_A})=(?:casadi_(?=fmin|fmax))?(pow|fmin|fmax|atan2)\(({_A}),({_A})\);",
     lambda m, L: f"  {m[1]}=v_{m[2]}({m[3]},{m[4]});"),
    (rf"({_A})=\(({_A})(<|<=|==|!=|&&|\|\|)({_A})\);", lambda m, L: f"  {m[1]}=v_{_LOGIC[m[3]]}({m[2]},{m[4]});"),
    (rf"({_A})=\(!({_A})\);", lambda m, L: f"  {m[1]}=v_not({m[2]});"),
    (rf"({_A})=\(({_A})\?({_A}|{_NUM}):({_A}|{_NUM})\);",  # if_else
     lambda m, L: f"  {m[1]}=v_sel({m[2]},{_operand(m[3])},{_operand(m[4])});"),
    (r"return 0;", lambda m, L: ""),
]
_RULES = [(re.compile(rf"^  {p}$"), rewrite) for p, rewrite in _RULES]
_HEADER = """#include <math.h>
#include <string.h>
typedef double vreal __attribute__((vector_size({bytes})));
/* element-major arrays (n, size): lane l holds element idx[l]; the last block's spare lanes repeat the
   last element on input and are not stored */
#define LD(p, size, j) ld((p), (size), (j), idx)
#define ST(p, size, j, v) st((p), (size), (j), (v), idx, valid)
static inline vreal ld(const double* p, long size, long j, const long* idx) {{ vreal v; for (int l = 0; l < {lanes}; l++) v[l] = p[idx[l] * size + j]; return v; }}
static inline void st(double* p, long size, long j, vreal v, const long* idx, int valid) {{ for (int l = 0; l < valid; l++) p[idx[l] * size + j] = v[l]; }}
static inline vreal VC(double c) {{ vreal v; for (int l = 0; l < {lanes}; l++) v[l] = c; return v; }}
#define LANE1(fn) static inline vreal v_##fn(vreal a) {{ vreal r; for (int l = 0; l < {lanes}; l++) r[l] = fn(a[l]); return r; }}
#define LANE2(fn) static inline vreal v_##fn(vreal a, vreal b) {{ vreal r; for (int l = 0; l < {lanes}; l++) r[l] = fn(a[l], b[l]); return r; }}
LANE1(sqrt) LANE1(exp) LANE1(log) LANE1(fabs) LANE1(sin) LANE1(cos) LANE1(tan) LANE1(tanh) LANE1(floor) LANE1(ceil)
LANE2(pow) LANE2(fmin) LANE2(fmax) LANE2(atan2)
#define LOGIC(name, op) static inline vreal v_##name(vreal a, vreal b) {{ vreal r; for (int l = 0; l < {lanes}; l++) r[l] = (a[l] op b[l]) ? 1.0 : 0.0; return r; }}
LOGIC(lt, <) LOGIC(le, <=) LOGIC(eq, ==) LOGIC(ne, !=) LOGIC(and, &&) LOGIC(or, ||)
static inline vreal v_not(vreal a) {{ vreal r; for (int l = 0; l < {lanes}; l++) r[l] = a[l] ? 0.0 : 1.0; return r; }}
static inline vreal v_sel(vreal c, vreal a, vreal b) {{ vreal r; for (int l = 0; l < {lanes}; l++) r[l] = c[l] ? a[l] : b[l]; return r; }}
"""


class SimdUnsupported(Exception):
    """The kernel's generated code has a statement the rewrite does not know."""


def _body(f: ca.Function) -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator("k.c", {"with_header": False})
        cg.add(f)
        cg.generate(tmp + os.sep)
        src = Path(tmp, "k.c").read_text()
    start = src.find("static int casadi_f0(")
    if start < 0 or src.count("static int casadi_f") != 1:
        raise SimdUnsupported("the generated code is not one SX function")
    end = src.index("\n}\n", start)
    lines = src[start:end].splitlines()
    return lines[1:]


def vector_source(f: ca.Function, lanes: int | None = None) -> str:
    """C source of ``f`` evaluated on ``lanes`` elements at once, exported as
    ``void run(long n, long first, long blocks, const double** arg, double** res)``: blocks
    first … first + blocks − 1 of ``lanes`` elements (default :func:`native_lanes`), of element-major (n, size)
    inputs and outputs."""
    lanes = native_lanes() if lanes is None else lanes
    if not all(f.sparsity_out(i).is_dense() for i in range(f.n_out())):
        if not f.is_a("SXFunction"):
            raise SimdUnsupported("a sparse output of a function that is not SX")
        # structural zeros (a stiffness that vanishes for these physics) become stored zeros, as CasADi's map
        # leaves them in its dense output buffer
        sx_in = f.sx_in()
        f = ca.Function(f.name(), sx_in, [ca.densify(o) for o in f.call(sx_in)], f.name_in(), f.name_out())
    n_in, n_out = f.n_in(), f.n_out()
    for i in range(n_in):
        if not f.sparsity_in(i).is_dense() or f.size2_in(i) != 1:
            raise SimdUnsupported(f"input {i} is not a dense column")
    for i in range(n_out):
        if not f.sparsity_out(i).is_dense() or f.size2_out(i) != 1:
            raise SimdUnsupported(f"output {i} is not a dense column")
    out = []
    for line in _body(f):
        vector = None
        for pattern, rewrite in _RULES:
            m = pattern.match(line)
            if m:
                vector = rewrite(m, lanes)
                break
        if vector is None:
            raise SimdUnsupported(f"statement {line.strip()!r}")
        if vector:
            out.append(vector)
    sizes = "".join(f"#define IN{i} {f.size1_in(i)}L\n" for i in range(n_in)) + \
        "".join(f"#define OUT{i} {f.size1_out(i)}L\n" for i in range(n_out))
    driver = f"""
void run(long n, long first, long blocks, const double** arg, double** res) {{
  long idx[{lanes}];
  for (long k = first; k < first + blocks; k++) {{
    for (int l = 0; l < {lanes}; l++) idx[l] = k * {lanes} + l < n ? k * {lanes} + l : n - 1;
    int valid = n - k * {lanes} < {lanes} ? (int) (n - k * {lanes}) : {lanes};
    block(arg, res, idx, valid);
  }}
}}
"""
    head = _HEADER.format(bytes=8 * lanes, lanes=lanes) + sizes
    return head + "static void block(const double** arg, double** res, const long* idx, int valid) {\n" + \
        "\n".join(out) + "\n}\n" + driver


def compile_vector_kernel(f: ca.Function, flags: tuple[str, ...], lanes: int | None = None) -> ctypes.CDLL:
    """The compiled, cached (:func:`hydrostat.fe.jit.cache_dir`) library of :func:`vector_source`."""
    from .jit import _compiler

    lanes = native_lanes() if lanes is None else lanes
    cc = _compiler()
    if cc is None:
        raise SimdUnsupported("no C compiler")
    src = vector_source(f, lanes)
    so = cache_path(f, flags, lanes, src)
    if so.exists() and so.stat().st_size > 0:
        try:
            return ctypes.CDLL(str(so))
        except OSError:
            so.unlink(missing_ok=True)  # damaged entry: build again
    with tempfile.TemporaryDirectory() as tmp:
        c = Path(tmp, "k.c")
        c.write_text(src)
        part = so.with_name(f".{so.name}.{os.getpid()}.tmp")
        res = subprocess.run([cc, *flags, str(c), "-o", str(part), "-lm"], capture_output=True, text=True)
        if res.returncode != 0:
            raise SimdUnsupported(f"the compiler refused the vector code: {res.stderr[-500:]}")
        os.replace(part, so)  # atomic: concurrent builders never see half a file
    return ctypes.CDLL(str(so))


def cache_path(f: ca.Function, flags: tuple[str, ...], lanes: int | None = None, source: str | None = None) -> Path:
    """Where the compiled vector kernel of ``f`` is cached: named by the hash of its source, the flags and,
    for ``-march=native``, the machine's native target (:func:`hydrostat.fe.jit.target_key`)."""
    from .jit import cache_dir, target_key

    lanes = native_lanes() if lanes is None else lanes
    src = vector_source(f, lanes) if source is None else source
    digest = hashlib.sha256(src.encode() + " ".join(flags).encode() + target_key(flags)).hexdigest()[:20]
    return cache_dir() / f"{f.name()}-simd{lanes}-{digest}.so"


_PTR = ctypes.POINTER(ctypes.c_double)
_POOLS: dict = {}


def _pool(workers: int):
    from concurrent.futures import ThreadPoolExecutor

    key = (workers, os.getpid())  # a forked child inherits the pools but not their threads: new ones
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="hydrostat-simd")
    return _POOLS[key]


@dataclass(frozen=True)
class VectorKernel:
    """A compiled vector kernel (:func:`compile_vector_kernel`) and what calling it needs: built once per
    physics and process, shared by every :class:`SimdKernel` of that physics (any element count)."""

    lib: ctypes.CDLL
    in_sizes: tuple[int, ...]
    out_sizes: tuple[int, ...]
    instructions: int
    """SX instructions of one element's evaluation (the measure threads are chosen by)."""
    lanes: int
    """Elements per block, as the code was generated (the caller's blocks must be of this many)."""

    @classmethod
    def build(cls, f: ca.Function, flags: tuple[str, ...], lanes: int | None = None) -> "VectorKernel":
        lanes = native_lanes() if lanes is None else lanes
        lib = compile_vector_kernel(f, flags, lanes)
        lib.run.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_long, ctypes.POINTER(_PTR), ctypes.POINTER(_PTR)]
        lib.run.restype = None
        return cls(lib, tuple(f.size1_in(i) for i in range(f.n_in())),
                   tuple(f.size1_out(i) for i in range(f.n_out())), int(f.n_instructions()), lanes)


class SimdKernel:
    """A :class:`VectorKernel` over n elements: the interface of the CasADi map's kernel (``set_arg``,
    call with the changing inputs, returning one (n, size) array per output), except that each call
    returns new arrays (``fresh_outputs``: a caller need not copy them). Inputs and outputs are
    element-major (n, size) arrays, read and written in place by the compiled code (no layout copies);
    the call releases the GIL."""

    fresh_outputs = True

    def __init__(self, kernel: "VectorKernel | ca.Function", n: int, flags: tuple[str, ...] = ("-O2", "-fPIC", "-shared"),
                 lanes: int | None = None, threads: int = 1):
        """``kernel``: a built :class:`VectorKernel`, or a CasADi Function to build one from (with ``flags``,
        ``lanes``, default :func:`native_lanes`; a built kernel has its own); ``threads``: split the blocks
        over that many threads (the call releases the GIL; elements are independent, so the split changes
        no bit)."""
        if not isinstance(kernel, VectorKernel):
            kernel = VectorKernel.build(kernel, flags, lanes)
        elif lanes is not None and lanes != kernel.lanes:
            raise ValueError(f"the kernel was built for {kernel.lanes} lanes, not {lanes}")
        lanes = kernel.lanes
        self.kernel, self.n, self.lanes = kernel, n, lanes
        self.blocks = (n + lanes - 1) // lanes
        self._lib = kernel.lib
        self.in_sizes, self.out_sizes = list(kernel.in_sizes), list(kernel.out_sizes)
        self._in: list[np.ndarray | None] = [None] * len(self.in_sizes)
        self._argv = (_PTR * len(self.in_sizes))()
        self.out = [np.zeros((n, s)) for s in self.out_sizes]
        self.threads = max(1, min(int(threads), self.blocks))
        bounds = np.linspace(0, self.blocks, self.threads + 1).round().astype(int)
        self._chunks = [(int(a), int(b - a)) for a, b in zip(bounds[:-1], bounds[1:])]

    def set_arg(self, i: int, a: np.ndarray) -> None:
        a = np.ascontiguousarray(a, dtype=float).reshape(self.n, self.in_sizes[i])
        self._in[i] = a  # kept alive: the compiled code reads it through a raw pointer
        self._argv[i] = a.ctypes.data_as(_PTR)

    def __call__(self, *args):
        for i, a in enumerate(args):
            if a is not None:
                self.set_arg(i, a)
        if any(a is None for a in self._in):
            raise ValueError(f"kernel input {self._in.index(None)} was never set")
        out = [np.empty((self.n, s)) for s in self.out_sizes]
        resv = (_PTR * len(out))(*[o.ctypes.data_as(_PTR) for o in out])
        if self.threads == 1:
            self._lib.run(self.n, 0, self.blocks, self._argv, resv)
        else:
            pool = _pool(self.threads - 1)
            futures = [pool.submit(self._lib.run, self.n, a, b, self._argv, resv) for a, b in self._chunks[1:]]
            self._lib.run(self.n, *self._chunks[0], self._argv, resv)
            for fut in futures:
                fut.result()
        self.out = out
        return out
