"""scripts/tune_gains.py end to end on the CPU (tiny settings, the osf formulation so that the
three runs compile in seconds — the cascade's gradients are tested in tests/test_tuning.py):
kill after the first iteration's checkpoint, resume, and get exactly what an uninterrupted run
gets."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _cmd(out, *extra):
    return [sys.executable, str(ROOT / "scripts" / "tune_gains.py"), "--quick", "--out",
            str(out), "--iters", "2", "--steps", "20", "--grid", "1", "--eval", "2",
            "--formulation", "osf", *extra]


@pytest.mark.timeout(900)
def test_tune_gains_kill_resume_and_outputs(tmp_path):
    env = dict(os.environ)
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path / "jax_cache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    subprocess.run(_cmd(full), env=env, check=True, cwd=ROOT, capture_output=True, timeout=400)
    proc = subprocess.Popen(_cmd(resumed, "--sleep-after-iter", "60"), env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while not (resumed / "state.npz").exists():
            assert proc.poll() is None, "tune_gains exited before its first checkpoint"
            assert time.time() < deadline, "no checkpoint appeared"
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not (resumed / "summary.json").exists()
    res = subprocess.run(_cmd(resumed), env=env, check=True, cwd=ROOT, capture_output=True,
                         text=True, timeout=400)
    assert "resuming at iteration 1" in res.stderr
    a = json.loads((full / "summary.json").read_text())
    b = json.loads((resumed / "summary.json").read_text())
    assert a["loss_first"] == b["loss_first"] and a["loss_last"] == b["loss_last"]
    assert a["held_out"] == b["held_out"]
    assert set(a["held_out"]) == {"paper", "tuned", "grid_best"}
    assert (full / "grid.csv").read_text() == (resumed / "grid.csv").read_text()
    tuned = a["held_out"]["tuned"]
    assert np.isfinite(tuned["score_mm"]) and tuned["nonfinite_envs"] == 0
    assert (tuned["kp"], tuned["kv"], tuned["kvj"]) != (100.0, 5.0, 10.0)  # θ moved
    assert (full / "loss_curve.png").exists() and (full / "tuned_gains.json").exists()
    # A rerun with another definition is refused instead of mixing results.
    bad = subprocess.run(_cmd(full, "--lr", "0.5"), env=env, cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2 and "another config" in bad.stderr
