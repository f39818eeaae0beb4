"""scripts/tune_gains.py end to end on the CPU (tiny settings, the osf formulation, the cheapest
to compile — the cascade's gradients are tested in tests/test_tuning.py):
kill after the first iteration's checkpoint, resume, and get exactly what an uninterrupted run
gets.

The runs are a background job (tests/background.py). The interrupted run goes first: it pays
the compiles and the resumed and uninterrupted runs load them from the session's compilation
cache (tests/conftest.py)."""

import json
import pathlib
import signal
import subprocess
import sys
import time

import background
import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _cmd(out, *extra):
    return [sys.executable, str(ROOT / "scripts" / "tune_gains.py"), "--quick", "--out",
            str(out), "--iters", "2", "--steps", "20", "--grid", "1", "--eval", "2",
            "--formulation", "osf", *extra]


@background.job("tune_gains")
def _kill_resume_and_full_runs(tmp_path):
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    proc = background.popen(_cmd(resumed, "--sleep-after-iter", "60"), cwd=ROOT,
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
    res = background.run(_cmd(resumed), check=True, cwd=ROOT, capture_output=True, text=True,
                         timeout=400)
    background.run(_cmd(full), check=True, cwd=ROOT, capture_output=True, timeout=400)
    # A rerun with another definition is refused instead of mixing results.
    bad = background.run(_cmd(full, "--lr", "0.5"), cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    return full, resumed, res, bad


@pytest.mark.background("tune_gains")
@pytest.mark.timeout(1500)
def test_tune_gains_kill_resume_and_outputs(background_result):
    full, resumed, res, bad = background_result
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
    assert bad.returncode == 2 and "another config" in bad.stderr
