#!/usr/bin/env python
"""Gradient-based tuning of the controller gains (kp, kv, kvj) on batched differentiable rollouts.

Task distribution (``hqp_jax.tuning.task_set``): the paper's tracking loop of both hands
(level 1, 6-D pose; level 2 joint damping; rHQP at 1 kHz in MJX), started from a randomized
pose (home ± ``--noise``), with a randomized loop size (5–15 cm) and rotation (0.2–0.6 rad),
``--duration`` seconds per loop (default 1 s: 4× the paper's pace), ``--steps`` control steps
of it. Loss per env: the mean over steps of the summed squared hand position
error [mm²] (``tuning.tracking_cost``, optional ``--effort`` weight on the normalized torque).

1. **Tune**: Adam (optax) on θ = log(kp, kv, kvj), starting from the paper's gains, one fresh
   minibatch of ``--batch`` tasks per iteration (seeded by the iteration: a rerun sees the same
   ones), gradients through MJX and the cascade (``jax.checkpoint`` per step), θ projected into
   the sweep's box (``tuning.GainBox``) after each step.
2. **Grid baseline**: a log-spaced ``--grid``³ grid over the same box, every point on the same
   ``--grid-reps`` training tasks (forward rollouts), best by the same score.
3. **Held-out evaluation**: ``--eval`` tasks from another seed, for the paper's gains, the
   tuned ones, the grid's best and (``--sweep DIR``) the best row of a ``gain_sweep.py`` table.
   Score = mean over envs of the worst arm's RMS position error [mm], inf when an env went
   non-finite or got the fallback torque. (gain_sweep's score differs: per arm the RMS pooled
   over its poses, then the worst arm; every method here is scored by this script's.)

Outputs in ``--out``: ``state.npz`` (θ, optimizer state, history; written atomically after
every iteration — a rerun after a kill resumes there), ``grid.csv``, ``loss_curve.png``,
``tuned_gains.json``, ``summary.json``. Rollout counts of each method are reported next to the
scores (a gradient rollout costs more than a forward one: both are in the summary).

    python scripts/tune_gains.py --quick --out /tmp/tune              # CPU smoke (minutes)
    python scripts/tune_gains.py --out out/tune                       # GPU setting
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import pathlib
import platform
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hqp_jax import checkpoint  # noqa: E402

QUICK = dict(iters=3, batch=2, steps=60, grid=2, grid_reps=1, eval=2, chunk=2)
FULL = dict(iters=40, batch=64, steps=1000, grid=10, grid_reps=4, eval=256, chunk=None)
PAPER = (100.0, 5.0, 10.0)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out/tune_gains")
    p.add_argument("--quick", action="store_true", help="tiny CPU-sized run")
    p.add_argument("--iters", type=int, help="Adam iterations")
    p.add_argument("--batch", type=int, help="tasks per iteration")
    p.add_argument("--steps", type=int, help="control steps per rollout (dt = 1 ms)")
    p.add_argument("--grid", type=int, help="grid points per gain of the baseline (0: none)")
    p.add_argument("--grid-reps", type=int, help="training tasks per grid point")
    p.add_argument("--eval", type=int, help="held-out evaluation tasks")
    p.add_argument("--chunk", type=int, help="envs per chunk of the forward rollouts")
    p.add_argument("--lr", type=float, default=0.1, help="Adam step size (in log-gain units)")
    p.add_argument("--effort", type=float, default=0.0, help="weight of the torque effort")
    p.add_argument("--noise", type=float, default=0.05, help="initial pose noise [rad | m]")
    p.add_argument("--duration", type=float, default=1.0,
                   help="tracking loop duration [s] (the rollout covers --steps of it)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sweep", help="a gain_sweep.py --out folder: add its best row")
    p.add_argument("--formulation", default="rhqp", choices=("rhqp", "hqp", "osf"))
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--native", choices=("auto", "on", "off"), default="auto",
                   help="the levels' warm active-set steps and null spaces in the C++ kernels "
                        "(hqp_jax.native; CPU only; the gradient through their implicit rules): "
                        "auto = on a CPU where they build, for rhqp / hqp (not part of the "
                        "pinned config: same results to round-off)")
    p.add_argument("--sleep-after-iter", type=float, default=0.0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    for k, v in (QUICK if a.quick else FULL).items():
        if getattr(a, k) is None:
            setattr(a, k, v)
    if min(a.iters, a.batch, a.steps, a.grid_reps, a.eval) < 1 or a.grid < 0:
        p.error("--iters, --batch, --steps, --grid-reps, --eval must be >= 1, --grid >= 0")
    if a.chunk is not None and a.chunk < 1:
        p.error(f"--chunk must be >= 1, got {a.chunk}")
    for name in ("lr", "duration"):
        if not (np.isfinite(getattr(a, name)) and getattr(a, name) > 0):
            p.error(f"--{name} must be a finite number > 0, got {getattr(a, name)}")
    for name in ("effort", "noise"):
        if not (np.isfinite(getattr(a, name)) and getattr(a, name) >= 0):
            p.error(f"--{name} must be a finite number >= 0, got {getattr(a, name)}")
    if a.sweep is not None and not (pathlib.Path(a.sweep) / "results.csv").exists():
        p.error(f"--sweep {a.sweep}: no results.csv there (run scripts/gain_sweep.py first)")
    if pathlib.Path(a.out).exists() and not pathlib.Path(a.out).is_dir():
        p.error(f"--out {a.out} exists and is not a folder")
    return a


def run_config(a) -> dict:
    keys = ("iters", "batch", "steps", "grid", "grid_reps", "eval", "lr", "effort", "noise",
            "duration", "seed", "x64", "formulation")
    return {k: getattr(a, k) for k in keys}


def progress(it: int, total: int, loss: float, gains, t0: float) -> None:
    w = 30
    fill = int(w * it / max(total, 1))
    el = time.time() - t0
    sys.stderr.write(f"\r[{'#' * fill}{'.' * (w - fill)}] {it}/{total}  loss {loss:9.4f} mm²  "
                     f"kp {gains[0]:7.2f} kv {gains[1]:6.2f} kvj {gains[2]:6.2f}  {el:6.1f} s")
    if it == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def sweep_best(folder: pathlib.Path) -> tuple[float, float, float] | None:
    """Best (kp, kv, kvj) of a gain_sweep.py results table (lowest finite score)."""
    path = folder / "results.csv"
    if not path.exists():
        raise SystemExit(f"error: {path} not found (run scripts/gain_sweep.py --out {folder})")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    rows = [r for r in rows if np.isfinite(float(r["score"]))]
    if not rows:
        return None
    r = min(rows, key=lambda r: float(r["score"]))
    return float(r["kp"]), float(r["kv"]), float(r["kvj"])


def main(argv=None) -> int:
    a = parse_args(argv)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = run_config(a)
    old = checkpoint.pin_config(out / "config.json", cfg)
    if old is not None:
        print(f"error: {out} holds a run with another config:\n  {old}\nvs\n  {cfg}",
              file=sys.stderr)
        return 2

    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import optax

    from hqp_jax import dynamics, sim, tuning
    from hqp_jax import robot as robot_mod

    robot = robot_mod.load()
    mx = dynamics.put_model(robot)
    try:
        ctrl = sim.batched_paper_controller(robot, a.formulation, a.native)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    box = tuning.GainBox()
    dt = float(robot.model.opt.timestep)
    duration = a.duration
    weights = tuning.LossWeights(pos=1.0, effort=a.effort)
    dev = jax.devices()[0]
    print(f"[tune_gains] {a.iters} iterations x {a.batch} tasks, {a.steps} steps "
          f"({a.steps * dt:.2f} s of {duration:.2f} s loops), "
          f"{'float64' if a.x64 else 'float32'}, {a.formulation}, {dev.platform}, native "
          f"kernels {'on' if ctrl.config.native else 'off'}",
          file=sys.stderr)

    def tasks(n, seed):
        return tuning.task_set(ctrl, mx, n, seed, qpos_noise=a.noise, duration=duration)

    # --- 1. tune ---------------------------------------------------------------------------
    opt = optax.adam(a.lr)
    theta0 = box.project(tuning.log_gains(*PAPER))
    state0 = dict(theta=theta0, opt=opt.init(theta0), loss=np.full(a.iters, np.nan),
                  gains=np.full((a.iters + 1, 3), np.nan), seconds=np.zeros(a.iters))
    state_path = out / "state.npz"
    it0 = 0
    if state_path.exists():
        state, meta = checkpoint.load_tree(state_path, state0)
        it0 = int(meta["iter"])
        print(f"[tune_gains] resuming at iteration {it0} from {state_path}", file=sys.stderr)
    else:
        state = state0
        state["gains"][0] = np.exp(np.asarray(theta0))

    def loss_fn(theta, inputs):
        return tuning.batch_loss(ctrl, mx, tuning.with_log_gains(inputs, theta), a.steps,
                                 weights=weights)

    grad_fn = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    t0 = time.time()
    compile_s = None
    if it0 < a.iters:
        batch0 = tasks(a.batch, seed=1000 * a.seed + it0)
        tc = time.time()
        grad_c = grad_fn.lower(state["theta"], batch0).compile()
        compile_s = time.time() - tc
        print(f"[tune_gains] gradient compiled in {compile_s:.1f} s", file=sys.stderr)
        for it in range(it0, a.iters):
            batch = batch0 if it == it0 else tasks(a.batch, seed=1000 * a.seed + it)
            ts = time.time()
            (loss, _), g = grad_c(state["theta"], batch)
            if bool(jnp.all(jnp.isfinite(g))):
                upd, opt_state = opt.update(g, state["opt"], state["theta"])
                theta = box.project(optax.apply_updates(state["theta"], upd))
            else:  # a non-finite gradient (some env diverged) never moves θ: no Adam step
                theta, opt_state = state["theta"], state["opt"]  # (its momentum would)
                print(f"[tune_gains] iteration {it}: non-finite gradient, step skipped",
                      file=sys.stderr)
            jax.block_until_ready(theta)
            state["theta"], state["opt"] = theta, opt_state
            state["loss"][it] = float(loss)
            state["gains"][it + 1] = np.exp(np.asarray(theta))
            state["seconds"][it] = time.time() - ts
            checkpoint.save_tree(state_path, state, meta={"iter": it + 1})
            progress(it + 1, a.iters, float(loss), state["gains"][it + 1], t0)
            if a.sleep_after_iter and it + 1 < a.iters:
                time.sleep(a.sleep_after_iter)
    tuned = tuple(float(v) for v in np.exp(np.asarray(state["theta"])))

    # --- forward evaluation of gain sets on a task set ----------------------------------------
    def evaluate(gain_rows: np.ndarray, env: sim.EnvInputs) -> dict:
        """Per gain row: score (mean over envs of the worst arm's RMS [mm]; inf when an env
        went non-finite or got the fallback torque), mean RMS, max error [mm], saturation
        fraction, non-finite envs."""
        n_env = env.qpos0.shape[0]
        rows = np.repeat(gain_rows, n_env, axis=0)
        inputs = jax.tree.map(lambda x: jnp.tile(x, (len(gain_rows),) + (1,) * (x.ndim - 1)),
                              env)
        dtype = inputs.qpos0.dtype
        inputs = inputs._replace(kp=jnp.asarray(rows[:, 0], dtype),
                                 kv=jnp.asarray(rows[:, 1], dtype),
                                 kvj=jnp.asarray(rows[:, 2], dtype))
        res = sim.batched_rollout(ctrl, mx, inputs, a.steps, chunk=a.chunk)
        m = jax.tree.map(np.asarray, res.metrics)
        g = len(gain_rows)
        rms = m.rms_err.reshape(g, n_env, -1)
        bad = m.nonfinite.reshape(g, n_env)
        fallback = m.n_nonfinite_input.reshape(g, n_env) > 0
        worst = np.where(bad | fallback, np.inf, rms.max(axis=-1))
        return dict(score=worst.mean(axis=1), rms_mean=rms.mean(axis=(1, 2)),
                    max_err=m.max_err.reshape(g, n_env, -1).max(axis=(1, 2)),
                    sat_frac=m.sat_frac.reshape(g, n_env).mean(axis=1),
                    nonfinite=bad.sum(axis=1))

    # --- 2. grid baseline ------------------------------------------------------------------
    grid_best, n_grid = None, 0
    grid_path = out / "grid.csv"
    if a.grid:
        axes = [np.exp(np.linspace(np.log(lo), np.log(hi), a.grid))
                for lo, hi in (box.kp, box.kv, box.kvj)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        n_grid = len(grid) * a.grid_reps
        if grid_path.exists():
            with open(grid_path, newline="") as f:
                g_rows = list(csv.DictReader(f))
            scores = np.asarray([float(r["score"]) for r in g_rows])
        else:
            tg = time.time()
            ev = evaluate(grid, tasks(a.grid_reps, seed=1000 * a.seed + 999_999))
            scores = ev["score"]
            buf = io.StringIO()
            w = csv.writer(buf)
            w.writerow(["kp", "kv", "kvj", "score", "rms_mean", "max_err", "sat_frac",
                        "nonfinite"])
            for i, gr in enumerate(grid):
                w.writerow([*gr, ev["score"][i], ev["rms_mean"][i], ev["max_err"][i],
                            ev["sat_frac"][i], ev["nonfinite"][i]])
            checkpoint.write_text(grid_path, buf.getvalue())
            print(f"[tune_gains] grid of {len(grid)} x {a.grid_reps} rollouts in "
                  f"{time.time() - tg:.1f} s", file=sys.stderr)
        grid_best = tuple(float(v) for v in grid[int(np.argmin(scores))])

    # --- 3. held-out evaluation -------------------------------------------------------------
    cands = {"paper": PAPER, "tuned": tuned}
    if grid_best is not None:
        cands["grid_best"] = grid_best
    if a.sweep:
        sb = sweep_best(pathlib.Path(a.sweep))
        if sb is not None:
            cands["sweep_best"] = sb
    names = list(cands)
    te = time.time()
    ev = evaluate(np.asarray([cands[n] for n in names]),
                  tasks(a.eval, seed=1000 * a.seed + 500_000))
    eval_s = time.time() - te
    held_out = {n: dict(kp=cands[n][0], kv=cands[n][1], kvj=cands[n][2],
                        score_mm=float(ev["score"][i]), rms_mean_mm=float(ev["rms_mean"][i]),
                        max_err_mm=float(ev["max_err"][i]), sat_frac=float(ev["sat_frac"][i]),
                        nonfinite_envs=int(ev["nonfinite"][i]))
                for i, n in enumerate(names)}

    # --- outputs ------------------------------------------------------------------------------
    loss = np.asarray(state["loss"])
    figs = []
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
        ax[0].plot(np.arange(1, a.iters + 1), loss, "o-")
        ax[0].set_xlabel("iteration")
        ax[0].set_ylabel("training loss [mm²]")
        ax[0].set_yscale("log")
        ax[0].set_title("tuning loss (fresh minibatch per iteration)")
        gains = np.asarray(state["gains"])
        for i, n in enumerate(("kp", "kv", "kvj")):
            ax[1].plot(gains[:, i], label=n)
        ax[1].set_yscale("log")
        ax[1].set_xlabel("iteration")
        ax[1].legend()
        ax[1].set_title("gains")
        fig.tight_layout()
        fig.savefig(out / "loss_curve.png", dpi=120)
        plt.close(fig)
        figs.append(str(out / "loss_curve.png"))
    except ImportError:
        print("[tune_gains] matplotlib not installed: no figure", file=sys.stderr)
    checkpoint.write_text(out / "tuned_gains.json", json.dumps(
        dict(kp=tuned[0], kv=tuned[1], kvj=tuned[2]), indent=1))
    secs = np.asarray(state["seconds"])
    summary = dict(
        config=cfg,
        machine=dict(platform=dev.platform, device=str(dev.device_kind),
                     cpu=platform.processor() or platform.machine(),
                     python=platform.python_version(), jax=jax.__version__),
        loss_first=float(loss[0]), loss_last=float(loss[-1]),
        native_kernels=bool(ctrl.config.native),  # of this call (a resumed run may differ)
        gradient_compile_s=compile_s,
        gradient_iteration_s_median=float(np.median(secs[secs > 0])) if np.any(secs > 0)
        else None,
        rollouts=dict(tuning_gradient=a.iters * a.batch, grid_forward=n_grid),
        held_out=held_out, held_out_eval_s=eval_s, figures=figs,
    )
    checkpoint.write_text(out / "summary.json", json.dumps(summary, indent=1))
    for n in names:
        h = held_out[n]
        print(f"{n:10s} kp={h['kp']:8.3f} kv={h['kv']:7.3f} kvj={h['kvj']:7.3f}  "
              f"held-out score {h['score_mm']:.4f} mm  (mean RMS {h['rms_mean_mm']:.4f}, "
              f"max {h['max_err_mm']:.3f} mm)")
    print(f"rollouts: tuning {a.iters * a.batch} (gradient), grid {n_grid} (forward)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
