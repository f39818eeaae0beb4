r"""The ADMM solve of :mod:`hqp_jax.qp` as one native CPU kernel (an XLA FFI custom call).

On XLA:CPU a level-sized QP solved by :func:`hqp_jax.qp.solve` is ~730 small kernels (Ruiz
passes, 50 iterations, 3 polish rounds, residuals) at 0.25–1 µs each: its latency is kernel
launches, not arithmetic. :func:`solve` runs the **same algorithm** (the same canonical form,
settings, iterations, polish, residuals, infeasibility certificates and status codes; see
:mod:`hqp_jax.qp`'s module docstring for the math) as one C++ kernel, ``admm.cc`` beside this file:
one launch per call, batches looped inside it. Beside it, two kernels of the cascade's
real-time path: :func:`active_set_solve` (``active_set.cc``, the levels' warm active-set step)
and :func:`gram_schmidt` (``nullspace.cc``, the null spaces between levels).

* Same answers: the arithmetic is the same sequence of operations except that an iteration
  applies ``K⁻¹`` and ``A~`` as three mat-vecs where :func:`hqp_jax.qp.setup` folds them into one
  ``(n + m)``-square iteration matrix (on the CPU the folded form cost the same per iteration
  and 6 µs more to set up), and that sums run in a fixed order of their own (the mat-vecs of
  the iteration, the polish and the residuals as sums of matrix columns held in vector
  registers, the rest in four lanes), and that the polish stops early where
  :func:`hqp_jax.qp.solve` (fixed shapes under ``jit``) runs on to no effect: its refinement
  steps stop once a step left the stationarity residual ``δ|Δx|``, the active rows' ``A~Δx``,
  ``Δy`` and ``P~Δx`` at round-off (16 ε relative; the step is then the active set's KKT point
  to round-off), and its rounds once an accepted round's active set comes back with its
  refinement converged (a 15 × 30 rHQP level: ~2.5 µs of ~22; ``scripts/bench_qp.py``'s
  accuracy figures identical on all its kinds). The two agree to round-off amplified by the
  iteration (``tests/test_native.py`` compares them on the cascade's own level QPs and on the
  corpus).
* ``jit``, ``vmap`` (``vmap_method="broadcast_all"``: a batch is one call that loops over its
  problems) and ``grad``. Gradients are always the implicit mode of :mod:`hqp_jax.qp` (the
  ``custom_vjp`` through the KKT system of the identified active set), whatever
  ``ADMMSettings.grad`` says: there is no unrolled graph to differentiate through.
* float32 and float64; CPU only (on another backend lowering fails with XLA's "no registered
  implementation" error — use :func:`hqp_jax.qp.solve` there).
* Non-finite input: status ``NON_FINITE``, the sanitized warm start as output, zero gradients.

Building: the kernel is compiled on first use with the system C++ compiler (``$CXX``, else
``c++``/``g++``) with ``-O3 -march=native -fopenmp-simd -fno-math-errno`` (IEEE arithmetic, no
fast-math), C++17, against the XLA FFI headers that ship with jaxlib (~8 s), into
``$HQP_JAX_NATIVE_CACHE`` (default ``~/.cache/hqp_jax/native``), keyed by a hash of the source,
the flags, jaxlib's version and the CPU model; later processes load it. :func:`available` says
whether that worked; :func:`build` raises with the compiler's message.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hqp_jax import qp as qpmod

__all__ = ["NativeBuildError", "active_set_solve", "available", "build", "gram_schmidt",
           "packed_c", "settings_array", "solve", "solve_packed", "wanted"]

_SOURCES = tuple(Path(__file__).with_name(f) for f in ("admm.cc", "active_set.cc",
                                                        "nullspace.cc"))
_HEADERS = (Path(__file__).with_name("common.h"),)
# -mprefer-vector-width=256: on AVX-512 CPUs the 512-bit loops were slower on these short
# (15–45 element) vectors (dev box: 57 -> 45 µs per 15 x 30 solve); x86 only.
_FLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-fno-math-errno", "-std=c++17", "-shared",
          "-fPIC") + (("-mprefer-vector-width=256",) if platform.machine() in ("x86_64", "AMD64")
                      else ())
_TARGETS = {np.dtype(np.float64): "hqp_admm_f64", np.dtype(np.float32): "hqp_admm_f32"}


class NativeBuildError(RuntimeError):
    """The native kernel could not be compiled or loaded (no compiler, a compile error)."""


def _compiler() -> str:
    for c in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if c and shutil.which(c):
            return c
    raise NativeBuildError("no C++ compiler found (set $CXX, or install g++)")


def _library_path(cxx: str) -> Path:
    import jaxlib

    from hqp_jax import machine

    key = hashlib.sha256()
    for part in (*(f.read_bytes() for f in _SOURCES + _HEADERS), " ".join(_FLAGS).encode(),
                 cxx.encode(),
                 jaxlib.__version__.encode(), machine.cpu_model().encode()):
        key.update(part)
        key.update(b"\0")
    root = Path(os.environ.get("HQP_JAX_NATIVE_CACHE",
                               Path.home() / ".cache" / "hqp_jax" / "native"))
    return root / key.hexdigest()[:16] / "libhqp_admm.so"


@functools.cache
def build() -> Path:
    """Compile (once per source/flags/jaxlib/CPU, cached on disk), load and register the kernel.

    Returns:
        The shared library's path.

    Raises:
        NativeBuildError: no compiler, or the compiler failed (its output is in the message).
    """
    cxx = _compiler()
    lib = _library_path(cxx)
    if not lib.exists():
        lib.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
            out = Path(tmp) / lib.name
            cmd = [cxx, *_FLAGS, "-isystem", jax.ffi.include_dir(), *map(str, _SOURCES), "-o",
                   str(out)]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise NativeBuildError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
            os.replace(out, lib)  # atomic: a concurrent process sees all of it or nothing
    so = ctypes.cdll.LoadLibrary(str(lib))
    for name, sym in (("hqp_admm_f64", so.HqpAdmmF64), ("hqp_admm_f32", so.HqpAdmmF32),
                      ("hqp_active_set_f64", so.HqpActiveSetF64),
                      ("hqp_active_set_f32", so.HqpActiveSetF32),
                      ("hqp_null_basis_f64", so.HqpNullBasisF64),
                      ("hqp_null_basis_f32", so.HqpNullBasisF32),
                      ("hqp_admm_packed_f64", so.HqpAdmmPackedF64),
                      ("hqp_admm_packed_f32", so.HqpAdmmPackedF32)):
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(sym), platform="cpu")
    return lib


@functools.cache
def packed_c(dtype) -> ctypes._CFuncPtr:
    """The kernel's plain C entry for one packed problem (float64 or float32), via ctypes.

    ``f(buf, prev, out, n, m, settings)`` with the addresses of C-contiguous arrays ``buf``
    (``n n + n + m n + 2 m``), ``prev`` and ``out`` (``n + 2 m + 4``) of ``dtype`` and of
    :func:`settings_array`'s float64 vector; it returns 0, or 1 for ``n`` or ``m`` below 1. The
    same packing and numbers as :func:`solve_packed`, with no XLA dispatch; the GIL is
    released during the call. The caller owns the buffers' lengths: nothing checks them here
    (:class:`hqp_jax.realtime.RealtimeQP` does, once, at construction).
    """
    so = ctypes.CDLL(str(build()))
    name = {np.dtype(np.float64): "hqp_admm_packed_c_f64",
            np.dtype(np.float32): "hqp_admm_packed_c_f32"}[np.dtype(dtype)]
    f = getattr(so, name)
    f.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_int64] * 2 + [ctypes.c_void_p]
    f.restype = ctypes.c_int
    return f


def settings_array(settings: qpmod.ADMMSettings) -> np.ndarray:
    """The 16 settings of the C entry :func:`packed_c`, in the kernel's order, as float64."""
    return np.array(list(_attrs(settings).values()), np.float64)


def available() -> bool:
    """True when the kernel is built (or could be built now) and registered."""
    try:
        build()
    except NativeBuildError:
        return False
    return True


def wanted(choice: str, formulation: str, backend: str) -> bool:
    """Whether a batched script's controller should use these kernels
    (``CascadeConfig(native=...)``), from its ``--native auto|on|off`` flag.

    ``off``: never. ``on``: yes, on the CPU backend only. ``auto``: on a CPU where the kernels
    build, for the formulations with a warm active set (``rhqp``, ``hqp``; ``osf`` has none).
    Measured on the 2-core dev box, float32: the gain sweep's rollout at 64 envs 6.5 → 9.8 ×
    10³ env-steps/s; the tuning gradient (8 envs, 100 steps) 0.84–1.09 → 0.59–0.68 s.

    Raises:
        ValueError: an unknown ``choice``, or ``on`` with a backend other than ``"cpu"``.
    """
    if choice not in ("auto", "on", "off"):
        raise ValueError(f"choice must be 'auto', 'on' or 'off', got {choice!r}")
    if choice == "off":
        return False
    if backend != "cpu":
        if choice == "on":
            raise ValueError(f"native 'on' needs the CPU backend, not {backend!r} (the "
                             "kernels are C++)")
        return False
    return choice == "on" or (formulation != "osf" and available())


def _attrs(settings: qpmod.ADMMSettings) -> dict:
    i, f = np.int64, np.float64
    return dict(
        iters=i(settings.iters), ruiz_iters=i(settings.ruiz_iters), polish=i(settings.polish),
        polish_iters=i(settings.polish_iters), polish_rounds=i(settings.polish_rounds),
        rho=f(settings.rho), rho_eq_scale=f(settings.rho_eq_scale), rho_min=f(settings.rho_min),
        sigma=f(settings.sigma), alpha=f(settings.alpha),
        polish_rho=f(-1.0 if settings.polish_rho is None else settings.polish_rho),
        polish_delta=f(-1.0 if settings.polish_delta is None else settings.polish_delta),
        eps_abs=f(settings.eps_abs), eps_rel=f(settings.eps_rel),
        eps_prim_inf=f(settings.eps_prim_inf), eps_dual_inf=f(settings.eps_dual_inf),
    )


def _solve_fwd_only(settings: qpmod.ADMMSettings, qp: qpmod.QP,
                    warm: qpmod.QPState | None) -> qpmod.QPSolution:
    build()
    (P, q, A, l, u), dtype, n, m = qpmod._one_qp(qp)
    if np.dtype(dtype) not in _TARGETS:
        raise ValueError(f"native.solve: float32 or float64 data only, got {np.dtype(dtype)}")
    x0, z0, y0 = qpmod._warm_arrays(warm, n, m, dtype)
    vec = lambda k: jax.ShapeDtypeStruct((k,), dtype)
    scal = jax.ShapeDtypeStruct((), dtype)
    i32 = jax.ShapeDtypeStruct((), jnp.int32)
    # vmap_method "broadcast_all": under vmap every operand gets the batch dims in front and the
    # kernel loops over them (one launch per batch).
    call = jax.ffi.ffi_call(_TARGETS[np.dtype(dtype)],
                            (vec(n), vec(m), vec(m), scal, scal, i32, i32),
                            vmap_method="broadcast_all")
    x, z, y, prim, dual, status, polished = call(P, q, A, l, u, x0, z0, y0, **_attrs(settings))
    return qpmod.QPSolution(x, z, y, prim, dual, status, polished != 0)


def _fwd(settings, qp, warm):
    sol = _solve_fwd_only(settings, qp, warm)
    return sol, (qp, sol, warm)


_solve = jax.custom_vjp(_solve_fwd_only, nondiff_argnums=(0,))
_solve.defvjp(_fwd, qpmod._solve_implicit_bwd)


_DEFAULT = qpmod.ADMMSettings()


def solve(qp: qpmod.QP, settings: qpmod.ADMMSettings = _DEFAULT,
          warm: qpmod.QPState | None = None) -> qpmod.QPSolution:
    """:func:`hqp_jax.qp.solve` as one native CPU kernel (same arguments, same result record).

    Args:
        qp: :class:`~hqp_jax.qp.QP`, ``P`` (n, n), ``q`` (n,), ``A`` (m, n), ``l``, ``u`` (m,):
            one problem (``vmap`` for batches, as with :func:`hqp_jax.qp.solve`).
        settings: static :class:`~hqp_jax.qp.ADMMSettings` (``grad`` is ignored: implicit).
        warm: optional :class:`~hqp_jax.qp.QPState` warm start.

    Returns:
        :class:`~hqp_jax.qp.QPSolution`, unscaled, OSQP's infinity-norm residuals.

    Raises:
        NativeBuildError: the kernel could not be built on this machine.
    """
    return _solve(settings, qp, warm)


def solve_packed(buf: jax.Array, prev: jax.Array, n: int, m: int,
                 settings: qpmod.ADMMSettings = _DEFAULT) -> jax.Array:
    """:func:`solve` on one packed problem, for :class:`hqp_jax.realtime.RealtimeQP`.

    Args:
        buf: ``[P (n n), q (n), A (m n), l (m), u (m)]``, row-major, float32 or float64.
        prev: the warm start ``[x (n), z (m), y (m), …]`` of length ``n + 2 m + 4`` (what a
            previous call returned; its last four entries are not read).
        n, m: variables and constraint rows (static ints).
        settings: static :class:`~hqp_jax.qp.ADMMSettings`.

    Returns:
        ``[x (n), z (m), y (m), prim_res, dual_res, status, polished]`` (length ``n + 2 m + 4``,
        the status and the polished flag as values of the float dtype): the same numbers as
        :func:`solve` on the unpacked problem, with no XLA slicing or concatenation around the
        kernel. Forward only (no derivative rule), one problem per call (no ``vmap``).
    """
    build()
    buf, prev = jnp.asarray(buf), jnp.asarray(prev)
    k = n + 2 * m + 4
    if (buf.ndim != 1 or prev.shape != (k,) or buf.shape[0] != n * n + n + m * n + 2 * m
            or buf.dtype != prev.dtype or buf.dtype not in (jnp.float32, jnp.float64)):
        raise ValueError(f"solve_packed: buf ({n * n + n + m * n + 2 * m},) and prev ({k},) of "
                         f"one float dtype, got {buf.shape} {buf.dtype}, {prev.shape} "
                         f"{prev.dtype}")
    name = "hqp_admm_packed_f64" if buf.dtype == jnp.float64 else "hqp_admm_packed_f32"
    call = jax.ffi.ffi_call(name, jax.ShapeDtypeStruct((k,), buf.dtype))
    return call(buf, prev, n=np.int64(n), m=np.int64(m), **_attrs(settings))


def active_set_solve(
    qp: qpmod.QP, lower: jax.Array, upper: jax.Array, refine: int | None = None,
    delta: float = 1e-10, x_ref: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`hqp_jax.qp.active_set_solve` as one native CPU kernel (``active_set.cc``).

    Same arguments, defaults, results ``(x, y, certified)`` and certificate; the KKT system is
    factored over the x block and the held rows only (the other rows are decoupled: ``y = 0``),
    which changes round-off, not the solution. Forward only: it carries no derivative rule
    (the cascade's fast path wraps it in its own implicit VJP); ``vmap`` loops in the kernel.
    """
    build()
    (P, q, A, l, u), dtype, n, m = qpmod._one_qp(qp, lower, upper)
    f64 = jnp.finfo(dtype).bits >= 64
    if refine is None:
        refine = 1 if f64 else 3
    xr = jnp.zeros(n, dtype) if x_ref is None else jnp.asarray(x_ref, dtype)
    name = "hqp_active_set_f64" if f64 else "hqp_active_set_f32"
    call = jax.ffi.ffi_call(name, (jax.ShapeDtypeStruct((n,), dtype),
                                   jax.ShapeDtypeStruct((m,), dtype),
                                   jax.ShapeDtypeStruct((), jnp.int32)),
                            vmap_method="broadcast_all")
    x, y, ok = call(P, q, A, l, u, jnp.asarray(lower, jnp.int32), jnp.asarray(upper, jnp.int32),
                    xr, refine=np.int64(refine), delta=np.float64(delta))
    return x, y, ok != 0


def gram_schmidt(Rn: jax.Array, rank_tol: float):
    """:func:`hqp_jax.nullspace.gram_schmidt` as one native CPU kernel (``nullspace.cc``).

    Same argument (``Rn`` (r, n), unit or zero rows) and results ``(Z, free, Q, kept)``; equal
    pivots may be broken differently, so the spanned subspaces and the masks agree to
    round-off, the bases need not. Forward only (:mod:`hqp_jax.nullspace` carries the
    derivative rule); ``vmap`` loops in the kernel.
    """
    build()
    Rn = jnp.asarray(Rn)
    if Rn.ndim != 2 or Rn.dtype not in (jnp.float32, jnp.float64) or 0 in Rn.shape:
        raise ValueError(f"one non-empty (r, n) float32/float64 row stack per call (vmap for "
                         f"batches), got {Rn.shape} {Rn.dtype}")
    n = Rn.shape[1]
    name = "hqp_null_basis_f64" if Rn.dtype == jnp.float64 else "hqp_null_basis_f32"
    sq, vec = jax.ShapeDtypeStruct((n, n), Rn.dtype), jax.ShapeDtypeStruct((n,), Rn.dtype)
    call = jax.ffi.ffi_call(name, (sq, vec, sq, vec), vmap_method="broadcast_all")
    return call(Rn, rank_tol=np.float64(rank_tol))
