#!/usr/bin/env python
"""Train Brax's PPO on ``hqp_jax.env.ReachEnv``: the policy sets hand targets, the HQP runs below.

The policy acts every ``substeps`` physics steps (1 ms each); the strict-priority controller
runs at every physics step inside the env (``hqp_jax.env``). Training is Brax's own PPO
(``brax.training.agents.ppo.train``, the ``[rl]`` extra), run in ``--chunks`` equal chunks
(Brax's evaluation epochs, ``run_evals=False``); after each chunk the policy / value /
normaliser parameters and a progress row are written atomically, so a killed run continues
from its last finished chunk (the default when ``--out`` holds one; ``--fresh`` starts over).
A resumed run restores the parameters; Adam's moments and the env states restart (Brax's
``ppo.train`` takes no optimizer state), its keys are the seed plus 1000 × the chunk index, and
it compiles again (the training epoch holds Brax's metrics callback, which keeps it out of
JAX's persistent compilation cache).

Outputs in ``--out`` (each written atomically):

* ``config.json`` — the run's settings (a rerun with other settings is refused).
* ``ckpt/params_NNNN.npz`` — parameters after chunk NNNN (the last two kept).
* ``progress.json`` — finished chunks, their rows, the checkpoint to resume from.
* ``rewards.csv`` — one row per chunk: env steps, wall time, steps/s, mean training-episode
  return (Brax's logger: the last ≤ 100 finished episodes), per-step position / orientation
  error, success fraction, and the per-step max |τ|/τ̄ (max over joints and substeps),
  averaged over the episodes' steps.
* ``reward_curve.png``, ``params.npz`` (final parameters, ``hqp_jax.checkpoint.save_tree`` with
  the network / env settings in its meta), ``summary.json`` (env steps/s, physics steps/s,
  first / last return, wall time).

Presets::

    python scripts/train_rl.py --preset smoke --out out/rl_smoke   # CPU, < 2 min, CI
    python scripts/train_rl.py --preset gpu --out out/rl_gpu       # one H100 / H200

Needs only jax (jax[cuda] on a GPU), mujoco, mujoco-mjx, brax (its deps: flax, optax) and
matplotlib. Runs in float32.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from hqp_jax import checkpoint  # noqa: E402

# Env and PPO settings of each preset (command-line flags override single entries).
PRESETS = {
    # CPU smoke: 8 envs, 100 Hz policy, 8-step episodes, three chunks of two PPO iterations.
    "smoke": dict(
        num_envs=8, substeps=10, episode_length=8, chunks=3, iters_per_chunk=2,
        unroll_length=4, batch_size=8, num_minibatches=2, updates_per_batch=2,
        hidden=(32, 32), learning_rate=1e-3, entropy_cost=1e-3, discounting=0.95,
        cascade="compact",
    ),
    # One GPU: 4096 envs, 50 Hz policy, 1 s episodes (one per env and chunk), 15 chunks of 5
    # iterations (3.1 M policy steps = 61 M controlled physics steps). The env alone at 4096
    # envs on an H100 (docs/results/rl_gpu_probe.py): "compact" 2.8e4 policy steps/s, "fast"
    # (no warm active-set branch, 25 IPM iterations) 6.5e3, the same tracking; "fast" ran
    # 2.4e5 physics steps/s inside PPO on an H200 before the float32 fix, "compact" 3.3e5 now
    # (docs/results/rl_gpu_h200_summary.json, rl_gpu_h200_compact_s29_summary.json).
    "gpu": dict(
        num_envs=4096, substeps=20, episode_length=50, chunks=15, iters_per_chunk=5,
        unroll_length=10, batch_size=256, num_minibatches=16, updates_per_batch=4,
        hidden=(128, 128), learning_rate=1e-3, entropy_cost=1e-3, discounting=0.97,
        cascade="compact",
    ),
}
CASCADES = ("compact", "default", "nowarm", "fast")
COLUMNS = ("chunk", "env_steps", "wall_s", "sps", "episode_return", "episode_length",
           "pos_err_mm", "rot_err_deg", "success", "tau_ratio")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", choices=tuple(PRESETS), default="smoke")
    p.add_argument("--out", default=None, help="output folder (default out/rl_<preset>)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", action="store_true", help="discard a previous run in --out")
    for k, v in PRESETS["smoke"].items():
        if k == "hidden":
            p.add_argument("--hidden", type=int, nargs="+", help="policy / value layer sizes")
        elif k == "cascade":
            p.add_argument("--cascade", choices=CASCADES,
                           help="controller solver: compact (IPM + warm active set, the IPM "
                                "only for the envs whose warm step failed: batch_axis over "
                                "brax_wrap's named env axis), default (IPM + warm active set "
                                "without the named axis: under vmap both branches run for "
                                "every env), nowarm (IPM only), fast (nowarm, 25 IPM "
                                "iterations, float32 tolerances)")
        else:
            p.add_argument(f"--{k.replace('_', '-')}", type=type(v), help=f"{k} (preset value "
                           "unless given)")
    p.add_argument("--sleep-after-chunk", type=float, default=0.0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    a.out = a.out or f"out/rl_{a.preset}"
    for k, v in PRESETS[a.preset].items():
        if getattr(a, k) is None:
            setattr(a, k, v)
    a.hidden = tuple(a.hidden)
    for k in ("num_envs", "substeps", "episode_length", "chunks", "iters_per_chunk",
              "unroll_length", "batch_size", "num_minibatches", "updates_per_batch"):
        if getattr(a, k) < 1:
            p.error(f"--{k.replace('_', '-')} must be >= 1")
    if any(h < 1 for h in a.hidden):
        p.error(f"--hidden layer sizes must be >= 1, got {a.hidden}")
    for k, lo, hi in (("learning_rate", 0.0, math.inf), ("discounting", 0.0, 1.0)):
        v = getattr(a, k)
        if not (lo < v <= hi and math.isfinite(v)):
            p.error(f"--{k.replace('_', '-')} must be in ({lo}, {hi}], got {v}")
    if not (math.isfinite(a.entropy_cost) and a.entropy_cost >= 0):
        p.error(f"--entropy-cost must be a finite number >= 0, got {a.entropy_cost}")
    if pathlib.Path(a.out).exists() and not pathlib.Path(a.out).is_dir():
        p.error(f"--out {a.out} exists and is not a folder")
    if (a.batch_size * a.num_minibatches) % a.num_envs:
        p.error("batch_size * num_minibatches must be a multiple of num_envs (Brax's PPO)")
    return a


def run_config(a) -> dict:
    keys = ("preset", "seed", *PRESETS["smoke"].keys())
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(a).items() if k in keys}


def steps_per_iter(cfg: dict) -> int:
    """Policy (env) steps per PPO iteration: batch_size · unroll_length · num_minibatches."""
    return cfg["batch_size"] * cfg["unroll_length"] * cfg["num_minibatches"]


def make_env(cfg: dict):
    from hqp_jax import cascade, controller, env, ipm, robot, sim

    rob = robot.load()
    kw = {"batch_axis": sim.BATCH_AXIS} if cfg["cascade"] == "compact" else {}
    if cfg["cascade"] in ("nowarm", "fast"):
        kw["warm_active_set"] = False
    if cfg["cascade"] == "fast":
        kw["qp"] = ipm.IPMSettings(iters=25, eps_abs=1e-4, eps_rel=1e-4)
    ctrl = controller.Controller(rob, controller.paper_levels(rob, rob.dof_names),
                                 cascade.CascadeConfig(**kw))
    return env.ReachEnv(ctrl=ctrl, config=env.ReachConfig(substeps=cfg["substeps"],
                                                          episode_length=cfg["episode_length"]))


def network_factory(cfg: dict):
    import functools

    from brax.training.agents.ppo import networks as ppo_networks

    return functools.partial(ppo_networks.make_ppo_networks,
                             policy_hidden_layer_sizes=tuple(cfg["hidden"]),
                             value_hidden_layer_sizes=tuple(cfg["hidden"]))


def params_template(cfg: dict, obs_size: int, action_size: int):
    """A ``(normalizer, policy, value)`` pytree shaped as ``ppo.train`` returns it (no env)."""
    import jax
    import jax.numpy as jnp
    from brax.training.acme import running_statistics, specs

    net = network_factory(cfg)((obs_size,), action_size,
                               preprocess_observations_fn=running_statistics.normalize)
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    norm = running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32")))
    return (norm, net.policy_network.init(k1), net.value_network.init(k2))


def rows_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([repr(float(r[c])) if isinstance(r[c], float) else r[c] for c in COLUMNS])
    return buf.getvalue()


def plot_curve(path: pathlib.Path, rows: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.asarray([r["env_steps"] for r in rows], float)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.plot(x, [r["episode_return"] for r in rows], "o-")
    a1.set_xlabel("policy steps")
    a1.set_ylabel("mean training-episode return")
    a1.grid(alpha=0.3)
    a2.plot(x, [r["pos_err_mm"] for r in rows], "o-", label="position error [mm]")
    a2.set_xlabel("policy steps")
    a2.set_ylabel("mean per-step hand error [mm]")
    a2.grid(alpha=0.3)
    a3 = a2.twinx()
    a3.plot(x, [r["success"] for r in rows], "s--", color="C2", label="success fraction")
    a3.set_ylabel("success fraction")
    a3.set_ylim(-0.02, 1.02)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    checkpoint.write_bytes(path, buf.getvalue())


def log(msg: str) -> None:
    print(f"[train_rl] {msg}", file=sys.stderr, flush=True)


def write_outputs(out: pathlib.Path, cfg: dict, prog: dict, template, device: str) -> dict:
    """``rewards.csv``, ``reward_curve.png``, ``params.npz`` and ``summary.json`` from the
    progress record and the last checkpoint."""
    rows = prog["rows"]
    checkpoint.write_text(out / "rewards.csv", rows_csv(rows))
    plot_curve(out / "reward_curve.png", rows,
               f"PPO on hqp_jax.env.ReachEnv ({cfg['preset']}: {cfg['num_envs']} envs, "
               f"{cfg['substeps']} x 1 ms substeps, cascade {cfg['cascade']}; {device})")
    params, meta = checkpoint.load_tree(out / prog["ckpt"], template)
    checkpoint.save_tree(out / "params.npz", params, meta)
    sps = [r["sps"] for r in rows if math.isfinite(r["sps"])]
    finite = [r for r in rows if math.isfinite(r["episode_return"])]
    summary = {
        "preset": cfg["preset"],
        "device": device,
        "chunks": len(rows),
        "env_steps": rows[-1]["env_steps"],
        "physics_steps": rows[-1]["env_steps"] * cfg["substeps"],
        "train_wall_s": rows[-1]["wall_s"],
        "run_wall_s": prog.get("run_wall_s", float("nan")),
        "env_steps_per_s": float(np.median(sps)) if sps else float("nan"),
        "physics_steps_per_s": float(np.median(sps)) * cfg["substeps"] if sps else float("nan"),
        "first_return": finite[0]["episode_return"] if finite else float("nan"),
        "last_return": finite[-1]["episode_return"] if finite else float("nan"),
        "best_return": max(r["episode_return"] for r in finite) if finite else float("nan"),
        "first_pos_err_mm": finite[0]["pos_err_mm"] if finite else float("nan"),
        "last_pos_err_mm": finite[-1]["pos_err_mm"] if finite else float("nan"),
        "last_success": finite[-1]["success"] if finite else float("nan"),
        "max_row_tau_ratio": max((r["tau_ratio"] for r in finite), default=float("nan")),
        "resumed_runs": prog.get("runs", 1) - 1,
        "config": cfg,
    }
    checkpoint.write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def main(argv=None) -> int:
    a = parse_args(argv)
    cfg = run_config(a)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path, prog_path = out / "config.json", out / "progress.json"
    if a.fresh:  # the old checkpoints too: pruning keeps the two highest chunk numbers
        for p in (cfg_path, prog_path, *(out / "ckpt").glob("params_*.npz")):
            p.unlink(missing_ok=True)
    old = checkpoint.pin_config(cfg_path, cfg)
    if old is not None:
        log(f"error: {out} holds a run with other settings:\n  {old}\nvs\n  {cfg}\n"
            "use another --out or --fresh")
        return 2
    prog = json.loads(prog_path.read_text()) if prog_path.exists() else {
        "chunks_done": 0, "rows": [], "ckpt": None, "runs": 0, "wall_s": 0.0}
    t_start = time.time()
    import jax
    from brax.training.agents.ppo import train as ppo

    device = f"{jax.devices()[0].platform}: {jax.devices()[0].device_kind} x {jax.device_count()}"
    env = make_env(cfg)
    template = params_template(cfg, env.observation_size, env.action_size)
    per_chunk = cfg["iters_per_chunk"] * steps_per_iter(cfg)
    done = prog["chunks_done"]
    log(f"{cfg['preset']}: {cfg['num_envs']} envs, obs {env.observation_size}, action "
        f"{env.action_size}, policy dt {env.dt * 1e3:.0f} ms ({cfg['substeps']} substeps), "
        f"episodes of {cfg['episode_length']} steps, {cfg['chunks']} chunks x {per_chunk} "
        f"policy steps, cascade {cfg['cascade']}; {device}")
    if done >= cfg["chunks"]:
        log(f"all {cfg['chunks']} chunks already done in {out}; writing the outputs")
        s = write_outputs(out, cfg, prog, template, device)
        log(f"return {s['first_return']:.2f} -> {s['last_return']:.2f}")
        return 0
    restore = None
    if done:
        restore, meta = checkpoint.load_tree(out / prog["ckpt"], template)
        log(f"resuming after chunk {done} of {cfg['chunks']} ({prog['rows'][-1]['env_steps']} "
            f"policy steps) from {prog['ckpt']}")
    prog["runs"] = prog.get("runs", 0) + 1
    remaining = cfg["chunks"] - done
    wall0 = prog.get("wall_s", 0.0)
    state = {"episode": None, "params": None, "t0": time.time()}
    meta = {"obs_size": env.observation_size, "action_size": env.action_size,
            "hidden": list(cfg["hidden"]), "normalize_observations": True, "config": cfg}

    def policy_params_fn(step, make_policy, params):
        state["params"] = params

    def progress_fn(step, metrics):
        if any(k.startswith("episode/") for k in metrics):
            state["episode"] = dict(metrics)  # Brax's logger, from inside the training epoch
            return
        if "training/sps" not in metrics:
            return
        ep = state["episode"] or {}
        state["episode"] = None
        chunk = prog["chunks_done"]
        length = float(ep.get("episode/length", float("nan")))
        per_step = (lambda k: float(ep.get(f"episode/{k}", float("nan"))) / length)
        row = {
            "chunk": chunk,
            "env_steps": (chunk + 1) * per_chunk,
            "wall_s": wall0 + time.time() - state["t0"],
            "sps": float(metrics["training/sps"]),
            "episode_return": float(ep.get("episode/sum_reward", float("nan"))),
            "episode_length": length,
            "pos_err_mm": 1e3 * per_step("pos_err"),
            "rot_err_deg": math.degrees(per_step("rot_err")),
            "success": per_step("success"),
            "tau_ratio": per_step("tau_ratio"),
        }
        name = f"ckpt/params_{chunk:04d}.npz"
        checkpoint.save_tree(out / name, state["params"], {**meta, "chunk": chunk,
                                                           "env_steps": row["env_steps"]})
        old = prog["ckpt"]
        prog.update(chunks_done=chunk + 1, ckpt=name, wall_s=row["wall_s"])
        prog["rows"].append(row)
        checkpoint.write_text(prog_path, json.dumps(prog, indent=1))
        checkpoint.write_text(out / "rewards.csv", rows_csv(prog["rows"]))
        if old and old != name:  # keep the last two checkpoints
            prev = sorted((out / "ckpt").glob("params_*.npz"))[:-2]
            for p in prev:
                p.unlink(missing_ok=True)
        log(f"chunk {chunk + 1}/{cfg['chunks']}: {row['env_steps']} policy steps, "
            f"{row['sps']:.0f} steps/s ({row['sps'] * cfg['substeps']:.0f} physics steps/s), "
            f"return {row['episode_return']:.2f}, pos err {row['pos_err_mm']:.1f} mm, "
            f"success {row['success']:.2f}, max |tau|/limit {row['tau_ratio']:.3f}")
        if a.sleep_after_chunk:
            time.sleep(a.sleep_after_chunk)

    from hqp_jax import env as env_mod

    ppo.train(
        environment=env,
        num_timesteps=remaining * per_chunk,
        num_evals=remaining + 1,
        wrap_env_fn=lambda e, **kw: env_mod.brax_wrap(e, **kw),
        episode_length=cfg["episode_length"],
        num_envs=cfg["num_envs"],
        unroll_length=cfg["unroll_length"],
        batch_size=cfg["batch_size"],
        num_minibatches=cfg["num_minibatches"],
        num_updates_per_batch=cfg["updates_per_batch"],
        learning_rate=cfg["learning_rate"],
        entropy_cost=cfg["entropy_cost"],
        discounting=cfg["discounting"],
        normalize_observations=True,
        network_factory=network_factory(cfg),
        seed=cfg["seed"] + 1000 * done,
        num_eval_envs=cfg["num_envs"],
        run_evals=False,
        log_training_metrics=True,
        training_metrics_steps=per_chunk,
        progress_fn=progress_fn,
        policy_params_fn=policy_params_fn,
        restore_params=restore,
    )
    prog["run_wall_s"] = prog.get("run_wall_s", 0.0) + time.time() - t_start
    checkpoint.write_text(prog_path, json.dumps(prog, indent=1))
    s = write_outputs(out, cfg, prog, template, device)
    log(f"done: {s['env_steps']} policy steps, {s['env_steps_per_s']:.0f} steps/s "
        f"({s['physics_steps_per_s']:.0f} physics steps/s), return {s['first_return']:.2f} -> "
        f"{s['last_return']:.2f}, pos err {s['first_pos_err_mm']:.1f} -> "
        f"{s['last_pos_err_mm']:.1f} mm; {time.time() - t_start:.0f} s; outputs in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
