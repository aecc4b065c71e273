"""The hex element kernel: the B-matrix form (the default) against the AD form it replaced.

For the ArtiSynth tongue (if $HYDROSTAT_ARTISYNTH_DIR is set) and the built-in tongue, at a
deformed state x = c + A(X − c) + noise (A = I + 0.1·N(0, 1), noise 0.03 × mean edge):

* equality: ``Discretisation.tissue`` with either kernel, compiled, max relative difference per
  element and output (|Δ|_∞ / |old|_∞ of that element's f, K_upper, V, ∂V/∂x, E);
* wall time of ``Discretisation.tissue``: median of ``--calls`` calls of each, interleaved;
* compile time of each kernel with the project's flags (a cold, private cache);
* ``--callgrind``: instructions per element of the compiled single-element kernel, counted by
  valgrind on a small C driver that evaluates it over all elements (3 passes minus 1, divided by
  2 × elements). valgrind 3.19 decodes no AVX-512, so this build adds ``-mno-avx512f`` to the
  project's flags; the instruction mix is otherwise that of the real kernel.

Usage: python studies/bench_kernel.py [--calls 30] [--callgrind]
(set HYDROSTAT_THREADS=1 to time the serial map.)
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import casadi as ca
import numpy as np

from hydrostat.fe import jit, kernels
from hydrostat.fe.assembly import Discretisation, _Kernel
from hydrostat.validate import option_integer
from problems import get_model
from problems.artisynth import ENV_VAR

VARIANTS = {"ad": kernels._element_kernel_ad, "bform": kernels._element_kernel_bform}

DRIVER = r"""
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
typedef long long int casadi_int;
typedef int (*fn_t)(const double**, double**, casadi_int*, double*, int);
typedef int (*work_t)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);
/* driver SO NAME INPUTS NELEM PASSES: evaluate the kernel on every element, PASSES times */
int main(int argc, char** argv) {
  void* h = dlopen(argv[1], RTLD_NOW);
  if (!h) { fprintf(stderr, "%s\n", dlerror()); return 1; }
  char wn[256]; snprintf(wn, sizeof wn, "%s_work", argv[2]);
  fn_t f = (fn_t)dlsym(h, argv[2]); work_t wk = (work_t)dlsym(h, wn);
  int E = atoi(argv[4]), passes = atoi(argv[5]);
  casadi_int na, nr, niw, nw; wk(&na, &nr, &niw, &nw);
  double* in = malloc(sizeof(double) * E * 225);
  FILE* fp = fopen(argv[3], "rb");
  if (!fp || fread(in, sizeof(double), E * 225, fp) != (size_t)(E * 225)) return 2;
  fclose(fp);
  double* w = malloc(sizeof(double) * (nw + 1)); casadi_int* iw = malloc(sizeof(casadi_int) * (niw + 1));
  double* out = malloc(sizeof(double) * E * 350);
  const double* arg[16]; double* res[16];
  for (int p = 0; p < passes; p++)
    for (int e = 0; e < E; e++) {
      double* x = in + 225 * e; double* o = out + 350 * e;
      arg[0] = x; arg[1] = x + 24; arg[2] = x + 216; arg[3] = x + 224;
      res[0] = o; res[1] = o + 24; res[2] = o + 324; res[3] = o + 325; res[4] = o + 349;
      f(arg, res, iw, w, 0);
    }
  double s = 0; for (int i = 0; i < E * 350; i++) s += out[i];
  printf("%.17g\n", s);
  return 0;
}
"""


def deformed(model, seed=0):
    X = model.mesh.nodes
    rng = np.random.default_rng(seed)
    c = X.mean(axis=0)
    A = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    return c + (X - c) @ A.T + 0.03 * model.mesh.edge_length_scale().mean() * rng.standard_normal(X.shape)


def discretisation(model, variant):
    """A Discretisation whose element kernel is ``variant`` (its own compile key, so both coexist)."""
    d = Discretisation(model)
    mat, inc = model.material, model.incompressibility
    if variant != "bform":
        k = _Kernel(partial(VARIANTS[variant], mat, inc), (f"hex_{variant}", mat.key(), inc.key(mat)),
                    model.mesh.n_elements, True)
        for i, a in ((1, d.dNdX), (2, d.wdet), (3, d.V0[:, None])):
            k.set_arg(i, a)
        d.element_kernel = k
    return d


def max_rel_difference(a, b):
    """Per element and output, |a − b|_∞ / |a|_∞, maximised over both."""
    return max(float((np.abs(p - q).max(axis=1) / np.abs(p).max(axis=1)).max()) for p, q in zip(a, b))


def element_outputs(d, x):
    """(f_e, K_upper, V, ∂V/∂x, E_e) of every element, copied out of the kernel's buffers."""
    return [o.copy() for o in d.element_kernel(x[d.mesh.elements].reshape(d.n_elements, 24))]


def callgrind_counts(model, x, tmp: Path, cflags_extra=("-mno-avx512f",)) -> dict:
    if not shutil.which("valgrind"):
        print("no valgrind: skip instruction counts")
        return {}
    d = Discretisation(model, jit=False)
    xe = x[model.mesh.elements].reshape(-1, 24)
    E = len(xe)
    inputs = tmp / "inputs.bin"
    np.hstack([xe, d.dNdX, d.wdet, d.V0[:, None]]).astype(np.float64).tofile(inputs)
    cc = jit._compiler()
    subprocess.run([cc, "-O1", "-x", "c", "-", "-o", str(tmp / "driver"), "-ldl"], input=DRIVER, text=True, check=True)
    out = {}
    for name, factory in VARIANTS.items():
        f = factory(model.material, model.incompressibility)
        f = ca.Function(f"k_{name}", f.sx_in(), f.call(f.sx_in()), f.name_in(), f.name_out())
        cg = ca.CodeGenerator(f"k_{name}.c", {"with_header": False})
        cg.add(f)
        cg.generate(str(tmp) + os.sep)
        so = tmp / f"k_{name}.so"
        subprocess.run([cc, *jit.CFLAGS, *cflags_extra, str(tmp / f"k_{name}.c"), "-o", str(so), "-lm"], check=True)
        counts = []
        for passes in (1, 3):
            r = subprocess.run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", str(tmp / "driver"),
                                str(so), f"k_{name}", str(inputs), str(E), str(passes)], capture_output=True, text=True)
            line = next(l for l in r.stderr.splitlines() if "Collected" in l)
            counts.append(int(line.split()[-1]))
        out[name] = dict(instructions_per_element=(counts[1] - counts[0]) / (2 * E))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=option_integer(minimum=1), default=30, help="kernel calls timed per variant")
    p.add_argument("--callgrind", action="store_true")
    args = p.parse_args(argv)
    names = ["tongue"] + ([f"artisynth:{os.environ[ENV_VAR]}"] if os.environ.get(ENV_VAR) else [])
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["HYDROSTAT_CACHE_DIR"] = str(Path(tmp) / "cache")  # cold: time the builds
        built = set()
        for name in names:
            model = get_model(name)
            label = name.split(":")[0]
            mat, inc = model.material, model.incompressibility
            for v, factory in VARIANTS.items():
                if (v, mat.key(), inc.key(mat)) not in built:
                    built.add((v, mat.key(), inc.key(mat)))
                    t0 = time.perf_counter()
                    f = factory(mat, inc)
                    t1 = time.perf_counter()
                    jit.compile_function(f)
                    print(f"{label}: {v}: {f.n_instructions()} CasADi operations, built in {t1 - t0:.2f} s, "
                          f"compiled in {time.perf_counter() - t1:.1f} s")
            x = deformed(model)
            ds = {v: discretisation(model, v) for v in VARIANTS}
            diff = max_rel_difference(element_outputs(ds["ad"], x), element_outputs(ds["bform"], x))
            print(f"{label}: {model.mesh.n_elements} hexes; max over elements and outputs of "
                  f"|Δ|_∞/|ad|_∞: {diff:.1e}")
            times = {v: [] for v in VARIANTS}
            for _ in range(args.calls):
                for v, d in ds.items():
                    t0 = time.perf_counter()
                    d.tissue(x)
                    times[v].append(time.perf_counter() - t0)
            print(f"{label}: Discretisation.tissue, median of {args.calls} interleaved calls: "
                  + ", ".join(f"{v} {1e3 * np.median(t):.2f} ms" for v, t in times.items()))
            if args.callgrind:
                for v, r in callgrind_counts(model, x, Path(tmp)).items():
                    print(f"{label}: {v}: {r['instructions_per_element']:.0f} instructions per element")
    return 0


if __name__ == "__main__":
    sys.exit(main())
