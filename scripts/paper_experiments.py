"""Run the paper's five experiments in MuJoCo at 1 kHz and write plots + summary.json.

Usage:
    python scripts/paper_experiments.py --out out/paper [--steps-scale 1.0] [--only tracking]

Writes into --out: summary.json (the figures below), fig4_tracking_errors.png,
fig5_error_norms.png, fig8_wrist_pitch_torque.png, gravity.png, compliance.png, nullspace.png,
and one trace_<experiment>.npz per experiment (load with hqp_jax.trace.Trace.load, view with
scripts/visualize.py --trace).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hqp_jax import experiments  # noqa: E402


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tracking(traces, out):
    tr = traces["rhqp"]
    fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
    for j, arm in enumerate(tr.frame_names):
        err = 1e3 * (tr.ee_pos[:, j] - tr.ee_pos_des[:, j])
        for a, ax in enumerate("xyz"):
            axes[a, j].plot(tr.t, err[:, a])
            axes[a, j].set_ylabel(f"e_{ax} [mm]")
        axes[0, j].set_title(f"{arm} position error (rHQP)")
        axes[2, j].set_xlabel("time [s]")
    _save(fig, out / "fig4_tracking_errors.png")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
    for meth, trm in traces.items():
        for j, arm in enumerate(trm.frame_names):
            axes[j].plot(trm.t, 1e3 * trm.ee_err[:, j], label=meth)
            axes[j].set_title(f"{arm} ‖e‖")
    axes[0].set_ylabel("position error norm [mm]")
    for ax in axes:
        ax.set_xlabel("time [s]")
        ax.legend()
    _save(fig, out / "fig5_error_norms.png")


def plot_wrist(traces, out):
    lim, free = traces["limited"], traces["unlimited"]
    wp = [lim.dof_names.index(n) for n in ("left_wrist_pitch", "right_wrist_pitch")]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
    for ax, j in zip(axes, wp, strict=True):
        ax.plot(free.t, free.tau[:, j], "--", color="gray", label="without the limit")
        ax.plot(lim.t, lim.tau[:, j], label="rHQP with ±2.3 N m")
        ax.axhline(2.3, color="r", lw=0.8)
        ax.axhline(-2.3, color="r", lw=0.8)
        ax.set_title(lim.dof_names[j])
        ax.set_xlabel("time [s]")
        ax.legend()
    axes[0].set_ylabel("torque [N m]")
    _save(fig, out / "fig8_wrist_pitch_torque.png")


def plot_displacement(tr, out, name, title, extra=None):
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    dev = 1e3 * np.linalg.norm(tr.ee_pos - tr.ee_pos[0], axis=-1)
    for j, arm in enumerate(tr.frame_names):
        axes[0].plot(tr.t, dev[:, j], label=arm)
    axes[0].set_ylabel("hand displacement [mm]")
    axes[0].set_title(title)
    axes[0].legend()
    if extra is None:
        axes[1].plot(tr.t, np.degrees(tr.qpos[:, 1:] - tr.qpos[0, 1:]))
        axes[1].set_ylabel("joint displacement [deg]")
    else:
        extra(axes[1])
    for ax in axes:
        ax.set_xlabel("time [s]")
    _save(fig, out / f"{name}.png")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default="out/paper")
    ap.add_argument("--steps-scale", type=float, default=1.0,
                    help="scale every experiment's length (tests use short runs)")
    ap.add_argument("--only", nargs="*", choices=experiments.NAMES, default=list(experiments.NAMES))
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    s = args.steps_scale
    summary = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0],
                           "jax": jax.__version__, "cpu_count": os.cpu_count()}}
    t_all = time.perf_counter()

    def steps(n):
        return max(200, int(n * s))

    if "gravity" in args.only:
        tr, fig = experiments.gravity(steps=steps(4000))
        summary.update(fig)
        tr.save(out / "trace_gravity.npz")
        plot_displacement(tr, out, "gravity", "ẍ_d = 0, 10 N push on the left elbow")
    if "tracking" in args.only:
        traces, fig = experiments.tracking(steps=steps(4000))
        summary["tracking_max_err_mm"] = {m: {a: fig[f"tracking_max_err_mm/{m}/{a}"]
                                              for a in traces[m].frame_names} for m in traces}
        summary["tracking_rms_err_mm"] = {m: {a: fig[f"tracking_rms_err_mm/{m}/{a}"]
                                              for a in traces[m].frame_names} for m in traces}
        summary["rhqp_vs_hqp_max_rel_diff"] = fig.get("rhqp_vs_hqp_max_rel_diff")
        _, figc = experiments.tracking(steps=steps(4000), methods=("rhqp",), passive=True)
        summary["tracking_max_err_mm_passive_compensated"] = {
            a: figc[f"tracking_max_err_mm/rhqp/{a}"] for a in traces["rhqp"].frame_names}
        for m, tr in traces.items():
            tr.save(out / f"trace_tracking_{m}.npz")
        plot_tracking(traces, out)
    if "compliance" in args.only:
        tr, fig = experiments.compliance(steps=steps(3000))
        summary.update(fig)
        tr.save(out / "trace_compliance.npz")
        plot_displacement(tr, out, "compliance", "compliance: 15 N on the left elbow")
    if "nullspace" in args.only:
        # Always full length: the 0 → 45° reference takes 3 s, and a faster one would be a
        # different (harder) experiment.
        tr, fig = experiments.nullspace(steps=4000)
        summary.update(fig)
        tr.save(out / "trace_nullspace.npz")
        dofs = [tr.dof_names.index(n) for n in ("left_shoulder_yaw", "right_shoulder_yaw")]

        def yaw(ax):
            ax.plot(tr.t, np.degrees(tr.qpos[:, dofs] - tr.qpos[0, dofs]))
            ax.set_ylabel("shoulder yaw − start [deg]")
            ax.legend(["left", "right"])

        plot_displacement(tr, out, "nullspace", "null-space motion: hands hold", extra=yaw)
    if "torque_limit" in args.only:
        traces, fig = experiments.torque_limit(steps=steps(2000))
        summary.update(fig)
        traces["limited"].save(out / "trace_torque_limit.npz")
        plot_wrist(traces, out)
    summary["wall_s"] = time.perf_counter() - t_all
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "machine"}, indent=2))
    return summary


if __name__ == "__main__":
    main()
