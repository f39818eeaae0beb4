"""Subprocess runs that go on in the background while the in-process tests run.

CI has two cores; the in-process tests keep one busy (XLA:CPU compiles and runs single
threaded here) and the subprocess-heavy tests (scripts run end to end) would otherwise leave the
other idle while the first waits for them. So such a test puts its subprocess work in a *job*
(``job(folder) -> result``, registered with :func:`job`) and is marked
``@pytest.mark.background("name")``; ``tests/conftest.py`` starts the jobs of the selected tests
one after another in a worker thread when collection ends, moves those tests to the end of the
session, and the ``background`` fixture hands a test its job's result (or re-raises the job's
exception, with its traceback). Assertions stay in the test where they can; a kill-and-resume
job asserts on the way (plain Python, no JAX in the worker thread).

Every subprocess a job starts goes through :func:`run` / :func:`popen` with a timeout, and what
still runs at the end of the session is killed (by its own Popen object).
"""

from __future__ import annotations

import concurrent.futures
import pathlib
import subprocess
import threading
import time
from collections.abc import Callable

JOBS: dict[str, Callable[[pathlib.Path], object]] = {}
_futures: dict[str, concurrent.futures.Future] = {}
_procs: set[subprocess.Popen] = set()
_lock = threading.Lock()
_state: dict = {"executor": None, "base": None}
WALL: dict[str, tuple[float, float]] = {}  # name -> (start, end) [s, time.time()]


def job(name: str):
    """Register ``fn(folder) -> result`` as the background job ``name``."""

    def deco(fn):
        JOBS[name] = fn
        return fn

    return deco


def start(names, base: pathlib.Path) -> None:
    """Queue the named jobs (in this order) on the one worker thread."""
    if _state["executor"] is None:
        _state["executor"] = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="background-job")
        _state["base"] = base
    for name in names:
        if name not in _futures:
            folder = _state["base"] / name
            folder.mkdir(parents=True, exist_ok=True)
            _futures[name] = _state["executor"].submit(_timed, name, folder)


def _timed(name, folder):
    t0 = time.time()
    try:
        return JOBS[name](folder)
    finally:
        WALL[name] = (t0, time.time())


def result(name: str):
    """The job's return value; its exception is re-raised here."""
    if name not in _futures:
        raise RuntimeError(f"background job {name!r} was not started (is the test marked "
                           f"@pytest.mark.background({name!r})?)")
    return _futures[name].result()


def popen(cmd, **kw) -> subprocess.Popen:
    """``subprocess.Popen`` that the session kills at its end if it still runs."""
    p = subprocess.Popen(cmd, **kw)
    with _lock:
        _procs.add(p)
    return p


def run(cmd, *, timeout: float, check: bool = False, capture_output: bool = False,
        **kw) -> subprocess.CompletedProcess:
    """``subprocess.run`` through :func:`popen` (killed on timeout, as ``subprocess.run``)."""
    if capture_output:
        kw.update(stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p = popen(cmd, **kw)
    try:
        out, err = p.communicate(timeout=timeout)
    except BaseException:
        p.kill()
        p.communicate()
        raise
    finally:
        with _lock:
            _procs.discard(p)
    res = subprocess.CompletedProcess(cmd, p.returncode, out, err)
    if check:
        res.check_returncode()
    return res


def stop() -> None:
    """End of the session: cancel queued jobs, kill the subprocesses still running."""
    ex = _state["executor"]
    if ex is not None:
        ex.shutdown(wait=False, cancel_futures=True)
    with _lock:
        procs = list(_procs)
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()
