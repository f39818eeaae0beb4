"""Log a rollout of the hqp_jax controller to a rerun recording (``.rrd``) or a live viewer.

Usage:
    python scripts/visualize.py --trace out/rollout.npz --out out/rollout.rrd
    python scripts/visualize.py --experiment tracking --out out/tracking.rrd [--spawn]
    python scripts/visualize.py --bench-steps 10000        # time the logger on a synthetic run

Then open the file with ``rerun out/tracking.rrd``. ``--trace`` reads a saved
``hqp_jax.trace.Trace`` (``Trace.save``); ``--experiment`` runs ``hqp_jax.experiments.run``;
``--bench-steps N`` logs an N-step C-MuJoCo playback (``hqp_jax.viz.demo_trace``: gravity
compensation plus a sinusoidal excitation) and reports how long the logging took.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def run_experiment(name: str, robot):
    """Run the named experiment and return its ``Trace`` (``hqp_jax.experiments.run``)."""
    import jax

    jax.config.update("jax_enable_x64", True)  # the experiments run the float64 CPU path
    try:
        from hqp_jax import experiments
    except ImportError as e:
        raise SystemExit(
            f"--experiment {name!r} needs the module hqp_jax.experiments, which is not available "
            f"({e}); save a Trace with Trace.save and pass --trace PATH.npz instead"
        ) from e
    return experiments.run(name, robot=robot)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--trace", help="saved Trace (.npz)")
    src.add_argument("--experiment", help="experiment name for hqp_jax.experiments.run")
    src.add_argument("--bench-steps", type=int, help="synthetic N-step playback, timed")
    p.add_argument("--out", default="out/rollout.rrd", help="output .rrd (default %(default)s)")
    p.add_argument("--spawn", action="store_true", help="also open a rerun viewer")
    p.add_argument("--prefix", default="robot", help="entity-path prefix (default %(default)s)")
    args = p.parse_args(argv)
    if args.bench_steps is not None and args.bench_steps < 1:
        p.error(f"--bench-steps must be >= 1, got {args.bench_steps}")

    from hqp_jax import robot as robot_mod
    from hqp_jax import viz
    from hqp_jax.trace import Trace

    robot = robot_mod.load()
    t0 = time.perf_counter()
    if args.trace:
        trace = Trace.load(args.trace)
        source = args.trace
    elif args.experiment:
        trace = run_experiment(args.experiment, robot)
        source = f"experiment {args.experiment}"
    else:
        trace = viz.demo_trace(robot, args.bench_steps)
        source = f"synthetic playback ({args.bench_steps} steps)"
    t_make = time.perf_counter() - t0

    out_dir = os.path.dirname(os.path.abspath(args.out))
    os.makedirs(out_dir, exist_ok=True)
    import rerun  # noqa: F401  (imported here so the timing below excludes the import)

    rec = viz.new_recording(args.out, spawn=args.spawn)
    t1 = time.perf_counter()
    paths = viz.log_rollout(robot, trace, recording=rec, prefix=args.prefix)
    t_log = time.perf_counter() - t1
    rec.send_blueprint(viz.blueprint([args.prefix], tuple(trace.dof_names) or robot.dof_names))
    rec.flush()
    rec.disconnect()
    t_total = time.perf_counter() - t1
    size = os.path.getsize(args.out) if os.path.exists(args.out) else 0
    print(f"source:    {source} ({t_make:.2f} s to produce)")
    print(f"steps:     {len(trace.t)} (sim time {trace.t[-1] - trace.t[0]:.3f} s)")
    print(f"entities:  {len(paths)}")
    print(f"logging:   {t_log:.3f} s log_rollout, {t_total:.3f} s incl. flush to disk")
    print(f"file:      {args.out} ({size / 1e6:.2f} MB)")
    print(f"view:      rerun {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
