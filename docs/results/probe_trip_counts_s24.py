"""Session 24: the work the trip-count-bounded GPU loops skip, estimated on the CPU.

A batched rollout of bench_gpu.py's controller and task (rHQP, the paper's tracking, random
initial poses; float32, as on a GPU) with the ``n_free`` / ``n_active`` traces, and from them
per control step: the KKT sweeps per level (``n_free + n_active``: the coupled indices of the
warm active-set step, against n + capacity = 30 before), the Gram–Schmidt row steps and
complement columns of the two null spaces (level 2 from scratch: 15 row steps and n_free(2)
columns; the regularization continued from level 2: n_free(2) row steps, n_free(reg)
columns; 15 + 15 each before).

    python docs/results/probe_trip_counts_s24.py --batch 64 --steps 100
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=100)
    a = p.parse_args()
    import jax

    from hqp_jax import controller, dynamics, sim
    from hqp_jax import robot as robot_mod

    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    ctrl = controller.paper_controller(robot, "rhqp", batch_axis=sim.BATCH_AXIS)
    ref = sim.home_tracking(ctrl, mx)
    inputs = sim.random_inputs(robot, a.batch, seed=0)
    out = sim.batched_rollout(ctrl, mx, inputs, a.steps, traces=("n_free", "n_active", "fast"),
                              ref=ref)
    nf = np.asarray(out.traces["n_free"])  # (B, T, 3)
    na = np.asarray(out.traces["n_active"])
    sweeps = np.minimum(nf + na, 30)
    res = {
        "device": str(jax.devices()[0]), "batch": a.batch, "steps": a.steps,
        "dtype": str(jax.numpy.zeros(()).dtype),
        "n_free_mean_per_level": nf.mean(axis=(0, 1)).round(3).tolist(),
        "n_active_mean_per_level": na.mean(axis=(0, 1)).round(3).tolist(),
        "kkt_sweeps_mean_per_level_of_30": sweeps.mean(axis=(0, 1)).round(3).tolist(),
        "kkt_sweeps_max_per_level": sweeps.max(axis=(0, 1)).tolist(),
        "null_space_level2_steps_mean_of_30": float(15 + nf[..., 1].mean()),
        "null_space_reg_steps_mean_of_30": float(nf[..., 1].mean() + nf[..., 2].mean()),
        "fast_frac": float(np.asarray(out.traces["fast"]).all(-1).mean()),
    }
    print(json.dumps(res))


if __name__ == "__main__":
    main()
