from pathlib import Path

import casadi as ca
import numpy as np

from hydrostat.fe import jit


def test_compiled_kernel_is_cached_outside_the_working_tree(tmp_path, monkeypatch):
    monkeypatch.setenv("HYDROSTAT_CACHE_DIR", str(tmp_path / "cache"))
    x = ca.SX.sym("x", 3)
    f = ca.Function("jit_probe", [x], [ca.sin(x) * ca.sumsqr(x)])
    g = jit.compile_function(f)
    files = list((tmp_path / "cache").glob("jit_probe-*.so"))
    assert len(files) == 1
    assert not list(Path.cwd().glob("jit_probe*"))
    v = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(np.asarray(g(v)).ravel(), np.asarray(f(v)).ravel(), rtol=1e-14)
    stamp = files[0].stat().st_mtime_ns
    jit.compile_function(f)  # second build: loaded from the cache, not recompiled
    assert files[0].stat().st_mtime_ns == stamp
    assert len(list((tmp_path / "cache").glob("*.so"))) == 1


def test_uncompiled_fallback_when_disabled(monkeypatch):
    monkeypatch.setenv("HYDROSTAT_NO_JIT", "1")
    x = ca.SX.sym("x")
    f = ca.Function("nojit_probe", [x], [2 * x])
    assert jit.compile_function(f) is f


def test_damaged_cached_kernel_is_rebuilt(tmp_path, monkeypatch):
    """A 0-byte (or garbage) cache entry is not loaded: it is rebuilt, with a warning."""
    import pytest

    monkeypatch.setenv("HYDROSTAT_CACHE_DIR", str(tmp_path / "cache"))
    real_load = jit._load
    for i, damage in enumerate((b"", b"not a shared library")):
        x = ca.SX.sym("x", 2)
        f = ca.Function(f"jit_damaged_probe{i}", [x], [ca.cos(x) + x * i])
        monkeypatch.setattr(jit, "_load", lambda name, so: "built")  # build the entry without loading it
        assert jit.compile_function(f) == "built"
        monkeypatch.setattr(jit, "_load", real_load)
        (so,) = (tmp_path / "cache").glob(f"jit_damaged_probe{i}-*.so")
        so.write_bytes(damage)
        with pytest.warns(UserWarning, match="does not load; rebuilding"):
            g = jit.compile_function(f)
        assert so.stat().st_size > 100
        v = np.array([0.1, 0.7])
        np.testing.assert_allclose(np.asarray(g(v)).ravel(), np.asarray(f(v)).ravel(), rtol=1e-14)


def test_hot_flags_build_their_own_cache_entry_with_the_same_numbers(tmp_path, monkeypatch):
    """The hot kernels' -O2 build is a separate cache entry (the flags are in the key), and optimisation
    reorders nothing that changes a result beyond rounding."""
    monkeypatch.setenv("HYDROSTAT_CACHE_DIR", str(tmp_path / "cache"))
    x = ca.SX.sym("x", 3)
    f = ca.Function("jit_flags_probe", [x], [ca.exp(x) * ca.sumsqr(x)])
    cold, hot = jit.compile_function(f), jit.compile_function(f, flags=jit.HOT_CFLAGS)
    assert jit.HOT_CFLAGS != jit.CFLAGS
    assert len(list((tmp_path / "cache").glob("jit_flags_probe-*.so"))) == 2
    v = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(np.asarray(hot(v)).ravel(), np.asarray(cold(v)).ravel(), rtol=1e-14)


def test_another_machines_native_build_is_not_loaded(tmp_path, monkeypatch):
    """A cache folder shared by machines with other instruction sets (a home folder on a cluster): the
    native target's digest is in the key, so a machine builds its own entry instead of loading a kernel
    made for another's instructions; flags without -march=native keep one entry for all."""
    monkeypatch.setenv("HYDROSTAT_CACHE_DIR", str(tmp_path / "cache"))
    x = ca.SX.sym("x", 2)
    f = ca.Function("jit_target_probe", [x], [ca.sqrt(x + 2) * x])
    here = jit.native_target()
    targets = iter([jit.NativeTarget("a" * 20, 64), jit.NativeTarget("b" * 20, 32)])
    for other in targets:
        monkeypatch.setattr(jit, "native_target", lambda other=other: other)
        jit.compile_function(f)
        jit.compile_function(f, flags=("-O1", "-fPIC", "-shared"))
    assert len(list((tmp_path / "cache").glob("jit_target_probe-*.so"))) == 3
    assert jit.target_key(jit.CFLAGS) == b"b" * 20 and jit.target_key(("-O2",)) == b""
    monkeypatch.setattr(jit, "native_target", lambda: here)
    assert jit.target_key(jit.HOT_CFLAGS) == here.digest.encode()


def test_vector_width_from_the_compilers_macros():
    avx512 = "#define __AVX__ 1\n#define __AVX2__ 1\n#define __AVX512F__ 1\n#define __SSE2__ 1"
    assert jit.vector_bytes_of(avx512) == 64
    assert jit.vector_bytes_of("#define __AVX2__ 1\n#define __AVX__ 1\n#define __FMA__ 1") == 32
    assert jit.vector_bytes_of("#define __SSE2__ 1\n#define __x86_64__ 1") == 16
    assert jit.vector_bytes_of("#define __ARM_NEON 1\n#define __aarch64__ 1") == 16
    assert jit.vector_bytes_of("#define __AVX512F_SOMETHING__ 1") == 16  # names match whole, not by prefix


def test_native_target_is_this_compilers(monkeypatch):
    """The digest follows the compiler (another $CC, another target); without a usable compiler the
    target is named as unknown, never an error."""
    t = jit.native_target()
    assert len(t.digest) == 20 and t.vector_bytes in (16, 32, 64)
    assert jit.native_target() is t  # asked once per compiler
    monkeypatch.setenv("CC", "/nonexistent/cc")
    missing = jit.native_target()
    assert missing.digest != t.digest and missing.vector_bytes == 16
