#!/usr/bin/env python
"""Cost of a rollout gradient vs the forward rollout (time ratio and memory), CPU or GPU.

For each batch size: the batched tracking loss of ``hqp_jax.tuning.batch_loss`` (MJX physics +
rHQP at 1 kHz, ``--steps`` steps) — forward only, and ``jax.value_and_grad`` w.r.t. the three
log-gains — compiled ahead of time (compile times reported separately, never in the timings),
then a warm-up run and the best of ``--repeats`` timed runs each. Memory: the compiled
programs' ``memory_analysis()`` (temporaries + arguments + outputs) and, on GPU, the device's
``peak_bytes_in_use`` after each. ``--no-remat`` measures the gradient without
``jax.checkpoint`` (memory then grows with the solvers' iterations).

    python scripts/bench_grad.py --batches 2 --steps 1000 --json out/grad_cpu.json   # dev CPU
    python scripts/bench_grad.py --batches 1024 --steps 1000 --json out/grad_gpu.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", default="2", help="comma-separated batch sizes")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-remat", action="store_true")
    p.add_argument("--no-warmup", action="store_true",
                   help="no untimed run before the timed ones (compilation is AOT anyway)")
    p.add_argument("--x64", action="store_true")
    p.add_argument("--json")
    a = p.parse_args(argv)
    a.batches = [int(b) for b in a.batches.split(",") if b.strip()]
    return a


def _mem(compiled) -> dict:
    try:
        m = compiled.memory_analysis()
        return dict(temp_bytes=int(m.temp_size_in_bytes), argument_bytes=int(
            m.argument_size_in_bytes), output_bytes=int(m.output_size_in_bytes))
    except Exception as e:  # noqa: BLE001 - backend-dependent
        return dict(error=str(e))


def _peak(dev):
    try:
        return int(dev.memory_stats().get("peak_bytes_in_use", -1))
    except Exception:  # noqa: BLE001 - CPU has no memory_stats
        return None


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from hqp_jax import controller, dynamics, sim, tuning
    from hqp_jax import robot as robot_mod

    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    ctrl = controller.paper_controller(robot, batch_axis=sim.BATCH_AXIS)
    dev = jax.devices()[0]
    remat = not a.no_remat
    theta = tuning.log_gains(100.0, 5.0, 10.0)
    results = []
    for b in a.batches:
        inputs = tuning.task_set(ctrl, mx, b, seed=0, duration=1.0)

        def loss(th, inp):
            return tuning.batch_loss(ctrl, mx, tuning.with_log_gains(inp, th), a.steps,
                                     remat=remat)[0]

        row = dict(batch=b, steps=a.steps, remat=remat)
        for name, fn in (("forward", loss), ("gradient", jax.value_and_grad(loss))):
            t0 = time.perf_counter()
            comp = jax.jit(fn).lower(theta, inputs).compile()
            row[f"{name}_compile_s"] = time.perf_counter() - t0
            row[f"{name}_memory"] = _mem(comp)
            if not a.no_warmup:
                jax.block_until_ready(comp(theta, inputs))
            ts = []
            for _ in range(a.repeats):
                t0 = time.perf_counter()
                out = jax.block_until_ready(comp(theta, inputs))
                ts.append(time.perf_counter() - t0)
            row[f"{name}_s"] = min(ts)
            row[f"{name}_peak_bytes"] = _peak(dev)
            leaves = jax.tree.leaves(out)
            row[f"{name}_finite"] = bool(all(np.all(np.isfinite(np.asarray(x))) for x in leaves))
            row[f"{name}_value"] = [np.asarray(x).tolist() for x in leaves]
        row["ratio"] = row["gradient_s"] / row["forward_s"]
        row["forward_env_steps_per_s"] = b * a.steps / row["forward_s"]
        results.append(row)
        print(f"batch {b:6d}: forward {row['forward_s']:.3f} s, gradient {row['gradient_s']:.3f} s"
              f" (x{row['ratio']:.2f}); temp memory fwd "
              f"{row['forward_memory'].get('temp_bytes', -1) / 2**20:.1f} MiB, grad "
              f"{row['gradient_memory'].get('temp_bytes', -1) / 2**20:.1f} MiB; compile "
              f"{row['forward_compile_s']:.0f} + {row['gradient_compile_s']:.0f} s", flush=True)
    summary = dict(machine=dict(platform=dev.platform, device=str(dev.device_kind),
                                cpu=platform.processor() or platform.machine(),
                                jax=jax.__version__, x64=bool(a.x64)), results=results)
    if a.json:
        pathlib.Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(a.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
