"""CPU single-instance path for a 1 kHz real-time loop.

C MuJoCo computes the dynamics terms (~10–20 µs), one ahead-of-time compiled cascade (float64,
``jit(...).lower(...).compile()``) computes the torque, and the warm start stays on the device
between calls. Per step the only Python work is copying the state into one preallocated buffer
and the torque out::

    rt = RealtimeController(ctrl, params, params_fn=None)   # compiles once
    for each tick:
        tau = rt.step(data)          # data: mujoco.MjData with the measured qpos, qvel
        data.ctrl[:] = robot.ctrl_from_tau(tau)

Run it pinned to one core: call :func:`pin_to_cpu` before the first JAX computation. XLA:CPU
sizes its thread pool from the CPUs the process may use, and with two or more it hands the
cascade's ~400 small kernels between threads, which costs more than they compute (measured on
the 2-core dev box, ``scripts/bench_cpu.py``: rHQP controller p50 495 → 347 µs, p99.9
1300–1500 → 540–570 µs).

Two compiled stages (interior-point levels with the warm active set, the default): the first
has no ``lax.cond`` — every level returns its warm active-set candidate and the step reports
whether all of them were certified KKT points; only when one was not does the second, the full
cascade with its interior-point fallbacks, run on the same input and warm start. The torque is
the full cascade's either way (the first stage computes exactly the branch the conditionals
would take); the conditionals alone cost ~60 µs of a ~340 µs step on the dev CPU even when
their fallback never runs. On a step that does need the interior point the first stage is
wasted (~270 µs): where active bounds change on many steps and the worst case matters more than
the median, ``RealtimeController(..., two_stage=False)`` compiles the full cascade only.

The levels' warm active-set step runs in the C++ kernel of
:func:`hqp_jax.native.active_set_solve` where it builds (``native=None``, the default;
``rt.native`` says which ran): one kernel per level instead of ~70 XLA:CPU kernels, rHQP p50
266 → 210 µs on the (EPYC) dev CPU, the same certificates and torques to 1e-10. With it the
null spaces between levels are the C++ Gram–Schmidt of :func:`hqp_jax.native.gram_schmidt`
instead of two ``eigh`` (``CascadeConfig.null_space="auto"``): rHQP p50 331 → 244 µs, HQP
559 → 367 µs (Xeon dev box, same session; ``scripts/bench_cpu.py --null-space eigh`` is the
baseline). Its bases differ from those of ``eigh`` (or of the XLA Gram–Schmidt) by a rotation
within the same subspaces, so the torques agree with ``jax.jit(ctrl.control)``'s to the
reduced QPs' round-off, not bit for bit (2.5e-8 relative in ``tests/test_realtime.py``'s loop),
and a status bit decided by a threshold on round-off (``CLIPPED``, a clip > 1e-6 N m) can
differ between them on a step.

``params_fn(params, t) -> Params`` (optional) evaluates time-varying references (e.g. the
tracking splines of :mod:`hqp_jax.scenarios`) *inside* the compiled function, so the per-step
input stays a single array ``(terms, t)``. New gains / targets / limits are set with
:meth:`RealtimeController.set_params` without recompiling.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.flatten_util import ravel_pytree

from hqp_jax import cascade, dynamics
from hqp_jax import native as native_mod
from hqp_jax import qp as qpmod
from hqp_jax.controller import Controller, Params

ParamsFn = Callable[[Params, jax.Array], Params]


def pin_to_cpu(cpu: int | None = None) -> int:
    """Pin the calling thread, and every thread it starts from now on (XLA's thread pools
    included), to one CPU; returns that CPU.

    Call it before the first JAX computation of the process: XLA:CPU sizes and starts its
    thread pools when the backend initializes, from the CPUs the process may then use, so one
    CPU means one thread and no hand-over between kernels. On a real robot pick a core kept
    free of other work (``isolcpus``); ``None`` takes the highest CPU this process may use.

    Raises:
        RuntimeError: a JAX backend is already initialized (its pools would keep their threads).
        ValueError: ``cpu`` is not one this process may use.
    """
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError("pin_to_cpu must run before the first JAX computation: the XLA "
                           "backend is initialized and its thread pools keep their threads")
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[-1] if cpu is None else int(cpu)
    if cpu not in allowed:
        raise ValueError(f"CPU {cpu} is not available to this process (allowed: {allowed})")
    os.sched_setaffinity(0, {cpu})
    return cpu


class StepInfo:
    """Diagnostics of the last step (numpy, filled in place): status bits, safety clip,
    per-level slack norms and primal residuals, and whether the full cascade had to run
    (``full_stage``: some level's warm candidate was not certified)."""

    def __init__(self, n_levels: int):
        self.status = 0
        self.full_stage = False
        self.clip = 0.0
        self.slack_norm = np.zeros(n_levels)
        self.prim_res = np.zeros(n_levels + 1)


class RealtimeController:
    """AOT-compiled single-instance controller fed by C MuJoCo terms.

    Args:
        ctrl: the controller (its config picks rhqp / hqp / osf).
        params: initial params — a :class:`Params`, or any pytree that ``params_fn`` maps to
            one (e.g. ``(Params, scenarios.Tracking)``); a template for shapes and dtypes.
        params_fn: optional ``(params, t) -> Params`` evaluated inside the compiled step.
        dtype: float dtype of the compiled cascade (float64 needs ``jax_enable_x64``).
        passive: also compensate the model's passive joint forces (see
            :func:`hqp_jax.dynamics.mujoco_terms`).
        two_stage: compile the conditional-free first stage too (see the module docstring;
            about 1.6× the compile time); ignored (one stage) unless every level uses the
            interior point with the warm active set.
        native: solve the levels' warm active-set candidates with the C++ kernel of
            :func:`hqp_jax.native.active_set_solve` (``CascadeConfig(native=True)`` for both
            stages; with ``null_space="auto"`` the null spaces too). ``None`` (default): where
            the kernels build on this machine and the config uses the warm active set;
            ``rt.native`` says which was chosen.
    """

    def __init__(
        self,
        ctrl: Controller,
        params,
        params_fn: ParamsFn | None = None,
        dtype=jnp.float64,
        passive: bool = False,
        two_stage: bool = True,
        native: bool | None = None,
    ):
        if dtype == jnp.float64 and not jax.config.jax_enable_x64:
            raise ValueError("float64 needs jax.config.update('jax_enable_x64', True) first")
        if native is None:
            native = (ctrl.config.warm_active_set and ctrl.config.formulation != "osf"
                      and native_mod.available())
        if native != ctrl.config.native:
            ctrl = dataclasses.replace(ctrl, config=dataclasses.replace(ctrl.config,
                                                                        native=bool(native)))
        self.native = bool(native)
        self.ctrl = ctrl
        self.robot = ctrl.robot
        self.dtype = dtype
        self.passive = passive
        self._buf = dynamics.TermsBuffer(self.robot)
        r = self.robot
        nv, nq, nf = r.nv, r.nq, r.nf
        # Layout of the per-step input vector: q, qd, M, h, J, Jdqd, pos, rot, vel, t.
        shapes = [(nq,), (nv,), (nv, nv), (nv,), (nf, 6, nv), (nf, 6), (nf, 3), (nf, 3, 3),
                  (nf, 6), ()]
        sizes = [int(np.prod(s)) for s in shapes]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)])
        self._shapes = shapes
        self._x = np.zeros(self._offsets[-1])
        p_flat, self._unravel_p = ravel_pytree(jax.tree.map(lambda a: jnp.asarray(a, dtype),
                                                            params))
        s_flat, self._unravel_s = ravel_pytree(jax.tree.map(lambda a: jnp.asarray(a, dtype),
                                                            ctrl.init_state()))
        self._params_fn = params_fn
        self.n_levels = len(ctrl.levels)
        self.info = StepInfo(self.n_levels)

        offs, shp = self._offsets, shapes

        def flat_step(ctrl, x, p, s):
            parts = [x[offs[i]:offs[i + 1]].reshape(shp[i]) for i in range(len(shp))]
            terms = dynamics.Terms(*parts[:9])
            t = parts[9]
            prm = self._unravel_p(p)
            if self._params_fn is not None:
                prm = self._params_fn(prm, t)
            tau, info, state = ctrl.control(terms, prm, self._unravel_s(s))
            slack = jnp.stack([jnp.linalg.norm(lv.slack) for lv in info.levels[: self.n_levels]]) \
                if info.levels else jnp.zeros(self.n_levels, dtype)
            prim = jnp.stack([lv.prim_res for lv in info.levels]) if info.levels else \
                jnp.zeros(self.n_levels + 1, dtype)
            certified = jnp.all(jnp.stack([lv.fast for lv in info.levels])) if info.levels \
                else jnp.asarray(True)
            diag = jnp.concatenate([jnp.stack([info.status.astype(dtype), info.clip]), slack,
                                    prim.astype(dtype), certified.astype(dtype)[None]])
            return tau, ravel_pytree(state)[0], diag

        x0 = jnp.asarray(self._x, dtype)
        t0 = time.perf_counter()
        self._compiled = jax.jit(functools.partial(flat_step, ctrl)).lower(
            x0, p_flat, s_flat).compile()
        self._first = None
        cfg = ctrl.config
        if two_stage and cfg.formulation != "osf" and cfg.fast_path_everywhere:
            first = dataclasses.replace(ctrl, config=dataclasses.replace(cfg, fallback=False))
            self._first = jax.jit(functools.partial(flat_step, first)).lower(
                x0, p_flat, s_flat).compile()
        self.compile_s = time.perf_counter() - t0
        # The first execution of a compiled XLA:CPU executable costs milliseconds (measured on
        # the dev box: 6–8 ms, then ~0.3 ms): run each stage once here, on the template input
        # (its outputs are discarded), so that the loop's first tick — and the first step that
        # needs the full stage — does not pay it.
        t0 = time.perf_counter()
        for exe in (self._compiled, self._first):
            if exe is not None:
                jax.block_until_ready(exe(x0, p_flat, s_flat))
        self.warmup_s = time.perf_counter() - t0
        self._p = p_flat
        self._s0 = s_flat
        self._s = s_flat

    def set_params(self, params) -> None:
        """Replace targets / gains / bounds (same structure; no recompilation)."""
        flat, _ = ravel_pytree(jax.tree.map(lambda a: jnp.asarray(a, self.dtype), params))
        if flat.shape != self._p.shape:
            raise ValueError(f"params have {flat.shape[0]} numbers, expected {self._p.shape[0]}")
        self._p = flat

    def reset(self) -> None:
        """Forget the warm start."""
        self._s = self._s0

    def pack(self, data: mujoco.MjData, t: float | None = None) -> np.ndarray:
        """Compute C MuJoCo terms of ``data`` and copy them into the input buffer."""
        terms = dynamics.mujoco_terms(self.robot, data, self._buf, self.passive)
        x, o = self._x, self._offsets
        for i, a in enumerate(terms[:9]):  # the packed arrays; no factor L from C MuJoCo
            x[o[i]:o[i + 1]] = a.ravel()
        x[-1] = data.time if t is None else t
        return x

    def solve(self, x: np.ndarray) -> np.ndarray:
        """Run the compiled cascade on a packed input; returns τ (nv,) as numpy.

        The first stage runs; when it reports a level whose warm candidate was not certified,
        the full cascade runs on the same input and warm start (``info.full_stage``)."""
        full = self._first is None
        if not full:
            tau, s, diag = self._first(x, self._p, self._s)
            d = np.asarray(diag)
            full = d[-1] < 0.5  # a level's warm candidate was not certified
        if full:
            tau, s, diag = self._compiled(x, self._p, self._s)
            d = np.asarray(diag)
        self._s = s
        tau = np.asarray(tau)
        info = self.info
        info.full_stage = bool(full and self._first is not None)
        info.status, info.clip = int(d[0]), float(d[1])
        k = self.n_levels
        info.slack_norm[:] = d[2:2 + k]
        info.prim_res[:] = d[2 + k:-1]
        return tau

    def step(self, data: mujoco.MjData, t: float | None = None) -> np.ndarray:
        """Full control step: state in (``data.qpos``, ``data.qvel``) → torque out (nv,)."""
        return self.solve(self.pack(data, t))


class RealtimeQP:
    """One QP shape prepared once for a real-time loop: one array in and one out.

    A jitted call's Python dispatch grows with its arrays: on the dev CPU ~7 µs for five
    inputs and one output, ~15 µs for the seven outputs of a :class:`~hqp_jax.qp.QPSolution`,
    paid on every standalone solve. Here the problem is copied into one preallocated input
    vector ``[P (n n), q (n), A (m n), l (m), u (m)]`` and the solve returns one vector
    ``[x (n), z (m), y (m), prim_res, dual_res, status, polished]``, which also warm starts
    the next call (``warm_start=True``)::

        rt = RealtimeQP(n, m)                  # builds / compiles once (float64)
        for each tick:
            sol = rt.solve(P, q, A, l, u)      # numpy views, valid until the next solve
            use(sol.x)

    Args:
        n, m: variables and constraint rows (Python ints >= 1).
        settings: static :class:`~hqp_jax.qp.ADMMSettings`.
        solver: which solve runs; all three give the answers of :func:`hqp_jax.qp.solve`'s
            algorithm (to round-off), the first two bit for bit the same:

            * ``"direct"``: the C++ kernel's plain C entry (:func:`hqp_jax.native.packed_c`)
              through ctypes, on numpy buffers: no XLA dispatch (~10 µs less per solve on
              the dev CPU: 18–20 vs 28–30 µs for a 15 x 30 level QP).
            * ``"native"``: the same kernel as an XLA custom call, AOT-compiled with
              :func:`jax.jit` (:func:`hqp_jax.native.solve_packed`): the output stays a JAX
              array on the device between solves.
            * ``"xla"``: :func:`hqp_jax.qp.solve` AOT-compiled (no native kernel needed).
            * ``"auto"`` (default): ``"direct"`` where the kernel builds, else ``"xla"``.
        dtype: float64 (needs ``jax_enable_x64`` except for ``"direct"``) or float32.
        warm_start: start each solve from the previous answer (zeros after :meth:`reset`);
            ``False``: every solve starts cold, as ``qp.solve(problem, settings)``.

    Returns of :meth:`solve`: a :class:`~hqp_jax.qp.QPSolution` whose ``x, z, y`` are numpy
    views of the output, ``prim_res``, ``dual_res`` floats, ``status`` an int, ``polished`` a
    bool. Bounds are as in :mod:`hqp_jax.qp` (``±inf`` or magnitude ``>= 1e20``: none);
    non-finite data gives ``status == NON_FINITE`` and a finite output, never NaN.
    """

    SOLVERS = ("auto", "direct", "native", "xla")

    def __init__(self, n: int, m: int, settings=None, solver: str = "auto",
                 dtype=np.float64, warm_start: bool = True):
        for name, v in (("n", n), ("m", m)):
            if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < 1:
                raise ValueError(f"RealtimeQP: {name} must be an int >= 1, got {v!r}")
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float64):
            raise ValueError(f"RealtimeQP: dtype must be float32 or float64, got {dtype}")
        if solver not in self.SOLVERS:
            raise ValueError(f"RealtimeQP: solver must be one of {self.SOLVERS}, got {solver!r}")
        if solver == "auto":
            solver = "direct" if native_mod.available() else "xla"
        if dtype == np.float64 and solver != "direct" and not jax.config.jax_enable_x64:
            raise ValueError("float64 needs jax.config.update('jax_enable_x64', True) first")
        settings = qpmod.ADMMSettings() if settings is None else settings
        self.n, self.m, self.dtype, self.solver = int(n), int(m), dtype, solver
        self.warm_start = bool(warm_start)
        n, m = self.n, self.m
        sizes = np.array([n * n, n, m * n, m, m])
        o = np.concatenate([[0], np.cumsum(sizes)])
        self._in = np.zeros(int(o[-1]), dtype)
        self._views = [self._in[o[i]:o[i + 1]].reshape(s) for i, s in
                       enumerate([(n, n), (n,), (m, n), (m,), (m,)])]
        k = n + 2 * m + 4
        t0 = time.perf_counter()
        if solver == "direct":
            self._c = native_mod.packed_c(dtype)
            self._settings = native_mod.settings_array(settings)
            # out and the warm start alternate between two buffers (the answer of one solve
            # warm starts the next); a third stays zero for cold starts (kept alive here).
            self._bufs = [np.zeros(k, dtype), np.zeros(k, dtype)]
            self._zeros = np.zeros(k, dtype)
            self._addr = [b.ctypes.data for b in (self._in, self._settings, *self._bufs)]
            k0 = n + 2 * m
            self._parts = [(b[:n], b[n:n + m], b[n + m:k0], b[k0:]) for b in self._bufs]
        else:
            def packed_xla(buf, prev):
                qp = qpmod.QP(*(buf[o[i]:o[i + 1]].reshape(v.shape)
                                for i, v in enumerate(self._views)))
                warm = qpmod.QPState(prev[:n], prev[n:n + m], prev[n + m:n + 2 * m])
                s = qpmod.solve(qp, settings, warm)
                tail = jnp.stack([s.prim_res, s.dual_res, s.status.astype(buf.dtype),
                                  s.polished.astype(buf.dtype)])
                return jnp.concatenate([s.x, s.z, s.y, tail])

            packed = (functools.partial(native_mod.solve_packed, n=n, m=m, settings=settings)
                      if solver == "native" else packed_xla)
            self._zeros = jnp.zeros(k, dtype)
            self._exe = jax.jit(packed).lower(jnp.asarray(self._in), self._zeros).compile()
            jax.block_until_ready(self._exe(self._in, self._zeros))  # first run costs ms
        self.compile_s = time.perf_counter() - t0
        self.reset()

    def reset(self) -> None:
        """Forget the warm start (the next solve starts from zeros)."""
        # The warm start: its buffer's address (direct) or the JAX array itself.
        self._prev = self._zeros.ctypes.data if self.solver == "direct" else self._zeros
        self._next = 0  # direct: the buffer the next answer goes to

    def solve(self, P, q, A, l, u):
        """Solve ``min ½xᵀPx + qᵀx  s.t.  l ≤ A x ≤ u`` (shapes (n, n), (n,), (m, n), (m,),
        (m,); numpy broadcasting applies). Raises ValueError on a shape that does not fit."""
        v = self._views  # item assignment: a third of np.copyto's cost
        v[0][...] = P
        v[1][...] = q
        v[2][...] = A
        v[3][...] = l
        v[4][...] = u
        if self.solver == "direct":
            a_in, a_set, *a_out = self._addr
            i = self._next
            self._c(a_in, self._prev, a_out[i], self.n, self.m, a_set)
            if self.warm_start:
                self._prev, self._next = a_out[i], 1 - i
            x, z, y, tail = self._parts[i]  # views made once
        else:
            out = self._exe(self._in, self._prev)
            if self.warm_start:
                self._prev = out
            o = np.asarray(out)
            n, m = self.n, self.m
            k = n + 2 * m
            x, z, y, tail = o[:n], o[n:n + m], o[n + m:k], o[k:]
        prim, dual, status, polished = tail.tolist()
        return qpmod.QPSolution(x, z, y, prim, dual, int(status), bool(polished))


def status_ok(status: int) -> bool:
    """True when a step's status has no bit set other than none."""
    return status == cascade.OK
