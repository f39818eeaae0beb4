#!/usr/bin/env python
"""Gain sweep of the strict-priority controller on the paper's tracking task (batched MJX).

Every combination of ``(kp, kv, kvj)`` (level-1 pose gains, level-2 joint damping) runs the
paper's tracking loop (``scenarios.tracking`` from the home pose) from ``--reps`` randomized
initial poses (home + uniform noise of ±``--noise`` rad, seeded, the same poses for every
combination). One env per (combination, pose); one compiled function serves all chunks.

Outputs in ``--out``:

* ``chunk_00000.csv`` … — one file per finished chunk of combinations, written atomically
  (temp file + ``os.replace``) as it completes; a rerun after a kill skips them, so nothing is
  recomputed or lost (``config.json`` pins the sweep definition; a rerun with a different one
  is refused).
* ``results.csv`` — all chunks merged, one row per combination: gains, per-arm RMS / max
  position error [mm] (RMS over poses of the per-env RMS, max over poses of the max),
  saturation fraction, max primal residual, QP_NOT_SOLVED / NON_FINITE_INPUT step counts, a
  non-finite flag and the score (worst arm's RMS error; +inf when any env went non-finite).
* ``heatmap_kp_kv.png``, ``heatmap_kp_kvj.png``, ``heatmap_kv_kvj.png`` — best score (min over
  the third gain) per cell, log-spaced axes.
* the best gains on stdout; ``--json PATH`` writes a summary.

Examples::

    python scripts/gain_sweep.py --out out/sweep                # GPU: 4096 combos, grid
    python scripts/gain_sweep.py --quick --out /tmp/sweep       # CPU: a handful
    python scripts/gain_sweep.py --mode random --n 10000 --seed 1 --out out/rand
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

from hqp_jax import checkpoint

QUICK = dict(n=8, steps=40, chunk=4, reps=1)
FULL = dict(n=4096, steps=4000, chunk=1024, reps=2)
RANGES = dict(kp=(10.0, 1000.0), kv=(1.0, 60.0), kvj=(0.5, 50.0))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out/gain_sweep", help="output folder")
    p.add_argument("--quick", action="store_true", help="tiny CPU-sized sweep")
    p.add_argument("--mode", choices=("grid", "random"), default="grid",
                   help="log-spaced grid (n rounded to a cube) or log-uniform random samples")
    p.add_argument("--n", type=int, help="number of gain combinations")
    p.add_argument("--steps", type=int, help="control steps per env (dt = 1 ms)")
    p.add_argument("--chunk", type=int, help="combinations per chunk file")
    p.add_argument("--reps", type=int, help="randomized initial poses per combination")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=0.02, help="initial pose noise [rad | m]")
    for k, (lo, hi) in RANGES.items():
        p.add_argument(f"--{k}-range", type=float, nargs=2, default=(lo, hi),
                       metavar=("LO", "HI"), help=f"{k} range (default {lo} {hi})")
    p.add_argument("--formulation", default="rhqp", choices=("rhqp", "hqp", "osf"))
    p.add_argument("--duration", type=float, default=4.0, help="tracking loop duration [s]")
    p.add_argument("--amplitude", type=float, default=0.1, help="tracking loop size [m]")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--native", choices=("auto", "on", "off"), default="auto",
                   help="solve the levels' warm active-set steps and null spaces with the C++ "
                        "kernels (hqp_jax.native; CPU only): auto = on a CPU where they build, "
                        "for rhqp / hqp (not part of the pinned config: same results to "
                        "round-off)")
    p.add_argument("--json", help="write a JSON summary here")
    p.add_argument("--sleep-after-chunk", type=float, default=0.0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    for k, v in (QUICK if a.quick else FULL).items():
        if getattr(a, k) is None:
            setattr(a, k, v)
    if a.n < 1 or a.steps < 1 or a.chunk < 1 or a.reps < 1:
        p.error("--n, --steps, --chunk and --reps must be >= 1")
    for k in RANGES:
        lo, hi = getattr(a, f"{k}_range")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            p.error(f"--{k}-range needs finite 0 < LO <= HI (log-spaced), got {lo} {hi}")
    for name, positive in (("duration", True), ("noise", False), ("amplitude", False)):
        v = getattr(a, name)
        if not (math.isfinite(v) and (v > 0 if positive else v >= 0)):
            p.error(f"--{name} must be a finite number {'> 0' if positive else '>= 0'}, got {v}")
    if pathlib.Path(a.out).exists() and not pathlib.Path(a.out).is_dir():
        p.error(f"--out {a.out} exists and is not a folder")
    return a


def combinations(a) -> np.ndarray:
    """(n, 3) gains (kp, kv, kvj): log-spaced grid (per-axis count ⌈n^(1/3)⌉, the first n
    points of the cube in lexicographic order) or log-uniform random (seeded)."""
    lo = np.log([a.kp_range[0], a.kv_range[0], a.kvj_range[0]])
    hi = np.log([a.kp_range[1], a.kv_range[1], a.kvj_range[1]])
    if a.mode == "random":
        rng = np.random.default_rng([a.seed, 1])
        return np.exp(rng.uniform(lo, hi, size=(a.n, 3)))
    m = max(1, math.ceil(round(a.n ** (1 / 3), 9)))
    axes = [np.exp(np.linspace(lo[i], hi[i], m)) if m > 1 else np.exp([lo[i]]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return grid[: a.n]


def sweep_config(a) -> dict:
    keys = ("mode", "n", "steps", "chunk", "reps", "seed", "noise", "kp_range", "kv_range",
            "kvj_range", "formulation", "duration", "amplitude", "x64")
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(a).items() if k in keys}


def progress(done: int, total: int, t0: float, skipped: int = 0) -> None:
    width = 30
    frac = done / total if total else 1.0
    bar = "#" * int(width * frac) + "-" * (width - int(width * frac))
    el = time.time() - t0
    fresh = done - skipped
    eta = el / fresh * (total - done) if fresh > 0 else float("nan")
    sys.stderr.write(f"\r[{bar}] {done}/{total} chunks  {el:6.1f} s  eta {eta:6.1f} s")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def columns(frames) -> list[str]:
    cols = ["idx", "kp", "kv", "kvj"]
    cols += [f"rms_{f}_mm" for f in frames] + [f"max_{f}_mm" for f in frames]
    cols += ["sat_frac", "max_prim_res", "n_not_solved", "n_nonfinite_input", "nonfinite", "score"]
    return cols


def rows_csv(cols, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([repr(float(v)) if isinstance(v, float) else v for v in r])
    return buf.getvalue()


def chunk_matches(path, idx0: int, gains: np.ndarray) -> bool:
    """Whether the chunk file at ``path`` holds exactly the combinations ``idx0 …`` with these
    (kp, kv, kvj) (written with ``repr``, so compared exactly)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    try:
        idx = [int(r["idx"]) for r in rows]
        got = np.asarray([[float(r[k]) for k in ("kp", "kv", "kvj")] for r in rows])
    except (KeyError, ValueError):
        return False
    return (idx == list(range(idx0, idx0 + len(gains)))
            and got.shape == gains.shape and bool(np.all(got == gains)))


def chunk_rows(idx0, gains, m, reps, nf):
    """Aggregate the per-env metrics (chunk · reps envs, combination-major) per combination."""
    c = gains.shape[0]

    def per(x):
        x = np.asarray(x)
        return x.reshape((c, reps) + x.shape[1:])

    rms = np.sqrt(np.mean(per(m.rms_err).astype(float) ** 2, axis=1))  # (c, nf)
    mx = np.max(per(m.max_err).astype(float), axis=1)
    sat = np.mean(per(m.sat_frac).astype(float), axis=1)
    prim = np.max(per(m.max_prim_res).astype(float), axis=1)
    nns = np.sum(per(m.n_not_solved), axis=1)
    nnf = np.sum(per(m.n_nonfinite_input), axis=1)
    bad = np.any(per(m.nonfinite), axis=1)
    rows = []
    for i in range(c):
        score = float(np.max(rms[i]))
        if bad[i] or nnf[i] > 0 or not np.isfinite(score):
            score = math.inf
        rows.append(
            [idx0 + i, *(float(g) for g in gains[i]), *(float(v) for v in rms[i]),
             *(float(v) for v in mx[i]), float(sat[i]), float(prim[i]), int(nns[i]),
             int(nnf[i]), int(bad[i]), score]
        )
    return rows


def heatmaps(out: pathlib.Path, table: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    score = table["score"]
    files = []
    names = ("kp", "kv", "kvj")
    for i, j in ((0, 1), (0, 2), (1, 2)):
        x, y = table[names[i]], table[names[j]]
        ex, ey = _edges(x), _edges(y)
        ix = np.clip(np.searchsorted(ex, x, side="right") - 1, 0, len(ex) - 2)
        iy = np.clip(np.searchsorted(ey, y, side="right") - 1, 0, len(ey) - 2)
        grid = np.full((len(ey) - 1, len(ex) - 1), np.nan)
        for a, b, s in zip(ix, iy, score, strict=True):
            s = s if np.isfinite(s) else np.nan
            if not np.isnan(s):
                grid[b, a] = s if np.isnan(grid[b, a]) else min(grid[b, a], s)
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        pc = ax.pcolormesh(ex, ey, grid, shading="flat", cmap="viridis")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        ax.set_title(f"worst-arm RMS error [mm], best over {names[3 - i - j]}")
        fig.colorbar(pc, ax=ax)
        fig.tight_layout()
        path = out / f"heatmap_{names[i]}_{names[j]}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        files.append(path.name)
    return files


def _edges(v: np.ndarray) -> np.ndarray:
    """Log-spaced cell edges: around the distinct values for a grid, else 12 bins."""
    u = np.unique(v)
    lv = np.log(u)
    if len(u) == 1:
        return np.exp([lv[0] - 0.5, lv[0] + 0.5])
    if len(u) <= 24:
        mid = 0.5 * (lv[1:] + lv[:-1])
        return np.exp(np.concatenate([[2 * lv[0] - mid[0]], mid, [2 * lv[-1] - mid[-1]]]))
    return np.exp(np.linspace(lv[0], lv[-1] + 1e-9, 13))


def read_table(path: pathlib.Path) -> dict:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    cols, data = rows[0], rows[1:]
    return {c: np.asarray([float(r[k]) for r in data]) for k, c in enumerate(cols)}


def main(argv=None) -> int:
    a = parse_args(argv)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = sweep_config(a)
    old = checkpoint.pin_config(out / "config.json", cfg)
    if old is not None:
        print(f"error: {out} holds a sweep with a different config:\n  {old}\nvs\n  {cfg}\n"
              "use another --out", file=sys.stderr)
        return 2

    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from hqp_jax import dynamics, sim
    from hqp_jax import robot as robot_mod

    gains = combinations(a)
    n_chunks = -(-len(gains) // a.chunk)
    path = [out / f"chunk_{c:05d}.csv" for c in range(n_chunks)]
    done = [p.exists() for p in path]
    for c in np.flatnonzero(done):  # a chunk is reused only if it holds these combinations
        if not chunk_matches(path[c], c * a.chunk, gains[c * a.chunk : (c + 1) * a.chunk]):
            print(f"error: {path[c]} holds other combinations than this sweep's chunk {c} "
                  "(files of another sweep?); use another --out", file=sys.stderr)
            return 2
    robot = robot_mod.load()
    cols = columns(robot.frame_names)
    print(f"[gain_sweep] {len(gains)} combinations x {a.reps} poses, {a.steps} steps, "
          f"{n_chunks} chunks of {a.chunk}; {a.formulation}, "
          f"{'float64' if a.x64 else 'float32'}, {jax.devices()[0].platform}", file=sys.stderr)
    if any(done):
        print(f"[gain_sweep] {sum(done)} of {n_chunks} chunks already done in {out}",
              file=sys.stderr)
    t0 = time.time()
    n_run = 0
    if not all(done):
        mx = dynamics.put_model(robot)
        try:
            ctrl = sim.batched_paper_controller(robot, a.formulation, a.native)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        print(f"[gain_sweep] native kernels: {'on' if ctrl.config.native else 'off'}",
              file=sys.stderr)
        ref = sim.home_tracking(ctrl, mx, duration=a.duration, amplitude=a.amplitude)
        poses = sim.random_inputs(robot, a.reps, seed=a.seed, qpos_noise=a.noise)
        nf = robot.nf
        skipped = sum(done)
        progress(skipped, n_chunks, t0, skipped)
        for c in range(n_chunks):
            if done[c]:
                continue
            g = gains[c * a.chunk : (c + 1) * a.chunk]
            real = g.shape[0]
            # Pad the last chunk to the full size so every chunk reuses one compiled function.
            gp = np.concatenate([g, np.repeat(g[-1:], a.chunk - real, axis=0)])
            env_g = np.repeat(gp, a.reps, axis=0)  # combination-major, reps poses each
            dtype = poses.qpos0.dtype
            inputs = sim.EnvInputs(
                qpos0=jnp.tile(poses.qpos0, (a.chunk, 1)),
                qvel0=jnp.tile(poses.qvel0, (a.chunk, 1)),
                kp=jnp.asarray(env_g[:, 0], dtype),
                kv=jnp.asarray(env_g[:, 1], dtype),
                kvj=jnp.asarray(env_g[:, 2], dtype),
            )
            res = sim.batched_rollout(ctrl, mx, inputs, a.steps, ref=ref)
            m = jax.tree.map(np.asarray, res.metrics)
            rows = chunk_rows(c * a.chunk, g, m, a.reps, nf)[:real]
            checkpoint.write_text(path[c], rows_csv(cols, rows))
            done[c] = True
            n_run += 1
            progress(sum(done), n_chunks, t0, skipped)
            if a.sleep_after_chunk and not all(done):
                time.sleep(a.sleep_after_chunk)
    elapsed = time.time() - t0

    # Merge (chunk order = combination order) and summarize.
    rows = []
    for p in path:
        with open(p, newline="") as f:
            rows += list(csv.reader(f))[1:]
    merged = rows_csv(cols, [])
    merged += "".join(",".join(r) + "\n" for r in rows)
    checkpoint.write_text(out / "results.csv", merged)
    table = read_table(out / "results.csv")
    figs = heatmaps(out, table)
    score = table["score"]
    finite = np.isfinite(score)
    summary = dict(config=cfg, n_combinations=len(rows), chunks_run=n_run, seconds=elapsed,
                   results=str(out / "results.csv"), heatmaps=figs)
    if n_run:
        summary["env_steps_per_s_incl_compile"] = n_run * a.chunk * a.reps * a.steps / elapsed
        summary["native_kernels"] = bool(ctrl.config.native)  # of this call's chunks
    if finite.any():
        b = int(np.argmin(np.where(finite, score, np.inf)))
        best = {c: float(table[c][b]) for c in cols}
        summary["best"] = best
        arms = ", ".join(f"{f} {best[f'rms_{f}_mm']:.3f}" for f in robot.frame_names)
        print(f"best gains: kp={best['kp']:.4g} kv={best['kv']:.4g} kvj={best['kvj']:.4g}  "
              f"RMS error [mm]: {arms}  sat_frac={best['sat_frac']:.3g}")
    else:
        summary["best"] = None
        print("no combination finished with a finite state")
    print(f"{int(finite.sum())} of {len(rows)} combinations finite; table {out / 'results.csv'}")
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
