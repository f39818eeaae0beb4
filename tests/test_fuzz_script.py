"""The long fuzz profile (scripts/fuzz.py) at a tiny size: its summary, its exit status, kill
and resume (the merged result of an interrupted run equals an uninterrupted one's), replay.

The osf configuration only (no QP: the cheapest compile) and a persistent compilation cache
shared by the runs keep the four subprocesses within a minute on the 2-core CPU; the QP
configurations are fuzzed by tests/test_reliability.py and by the long run itself. The runs are a
background job (tests/background.py).
"""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import background
import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
CASES, CHUNK, SEED = 24, 8, 3  # 3 chunks


def _cmd(out, *extra):
    return [sys.executable, str(ROOT / "scripts" / "fuzz.py"), "--cases", str(CASES), "--chunk",
            str(CHUNK), "--seed", str(SEED), "--configs", "osf", "--out", str(out), *extra]


def _env(tmp_path):
    env = dict(os.environ)
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path / "jax_cache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    env.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    return env


def _chunk_results(out):
    return [json.loads(p.read_text())["results"] for p in sorted(out.glob("chunk_*.json"))]


@background.job("fuzz_script")
def _fuzz_script_runs(tmp_path):
    """The whole check (runs and assertions; plain Python) as a background job."""
    env = _env(tmp_path)
    full, resumed = tmp_path / "full", tmp_path / "resumed"

    # 1. Uninterrupted run: summary.json and an exit status that says whether anything failed.
    res = background.run(_cmd(full), env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=200)
    assert res.returncode in (0, 1), res.stderr
    s = json.loads((full / "summary.json").read_text())
    r = s["results"]
    assert s["cases"] == r["cases"] == CASES
    assert res.returncode == (1 if s["violations_total"] else 0)
    assert s["violations_total"] == sum(r["violations"].values())
    for key in ("kinds", "configs", "status_hist"):
        assert sum(r[key].values()) == CASES, key
    assert set(r["configs"]) == {"osf"}
    assert r["solves"] >= CASES
    assert s["cases_per_s"] > 0 and s["compute_seconds"] > 0
    assert s["machine"]["cpu_count"] >= 1 and s["config"]["seed"] == SEED
    assert len(list(full.glob("chunk_*.json"))) == 3

    # 2. Interrupted run, killed (SIGKILL) after its first chunk file appears; it sleeps after
    # every chunk so that the kill lands before the second one.
    proc = background.popen(_cmd(resumed, "--sleep-after-chunk", "30"), env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 150
        while not list(resumed.glob("chunk_*.json")):
            assert proc.poll() is None, "fuzz exited before writing a chunk"
            assert time.time() < deadline, "no chunk file appeared"
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = sorted(p.name for p in resumed.glob("chunk_*.json"))
    assert 1 <= len(done) < 3 and not (resumed / "summary.json").exists()
    first = (resumed / done[0]).read_text()

    # 3. Rerun: finished chunks are kept (not recomputed), the rest computed, and the merged
    # result equals the uninterrupted run's, chunk by chunk.
    res2 = background.run(_cmd(resumed), env=env, cwd=ROOT, capture_output=True, text=True,
                          timeout=200)
    assert f"{len(done)} of 3 chunks already done" in res2.stderr, res2.stderr
    assert (resumed / done[0]).read_text() == first
    s2 = json.loads((resumed / "summary.json").read_text())
    assert s2["chunks_run_now"] == 3 - len(done)
    assert s2["results"] == s["results"]
    assert _chunk_results(resumed) == _chunk_results(full)
    assert res2.returncode == res.returncode

    # 4. Another definition in the same folder is refused.
    res3 = background.run(_cmd(resumed, "--kinds", "declared"), env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert res3.returncode == 2 and "another definition" in res3.stderr

    # 5. Replay: a case reruns alone from (seed, index) and reproduces what the run recorded
    # (the first failing case when there is one; otherwise case 0's kind and configuration).
    fails = [f for fl in r["failures"].values() for f in fl]
    target = fails[0] if fails else None
    idx = target["case"] if target else 0
    rep = background.run(_cmd(tmp_path / "unused", "--replay", str(idx)), env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    out = json.loads(rep.stdout[rep.stdout.index("{\n"):])  # mjx may print a line first
    assert out["case"] == idx and out["config"] == "osf"
    if target:
        inv = next(k for k, fl in r["failures"].items() if target in fl)
        assert rep.returncode == 1
        assert inv in {name for name, _ in out["violations"]}
        assert out["status"] == target["status"] and out["kind"] == target["kind"]
    else:
        assert rep.returncode == 0 and out["kind"] in r["kinds"]


@pytest.mark.background("fuzz_script")
@pytest.mark.timeout(900)
def test_fuzz_script_summary_kill_resume_and_replay(background_result):
    """Summary and exit status, kill after the first chunk and resume to the uninterrupted
    run's result, refusal of another definition, replay of one case (the job above)."""
