"""Test configuration: float64 and strict dtype promotion for every test (never at import).

Also, for the suite's wall time on a 2-core CPU (CI):

* XLA:CPU's LLVM backend at optimization level 0 and its classic (not MLIR) fusion emitters
  (``XLA_FLAGS``; a choice made there is kept);
* the native C++ kernels built into a per-session temporary folder (``HQP_JAX_NATIVE_CACHE``);
* a persistent JAX compilation cache in a per-session temporary folder (``JAX_*`` variables,
  so the subprocesses the tests start share it too): a computation compiled again — the same
  cascade jitted by another test, a script run twice — is loaded instead of recompiled
  (XLA:CPU compiles of one cascade step take ~5 s, of a differentiated rollout ~1 min). It
  starts empty every session; a folder already set in ``JAX_COMPILATION_CACHE_DIR`` is used
  as it is.
* the background jobs of ``tests/background.py``: the subprocess work of the tests marked
  ``@pytest.mark.background(name)`` starts when collection ends and runs beside the
  in-process tests; those tests run last and check the jobs' results.
* the tests marked ``@pytest.mark.offload``: heavy in-process tests (a minute or more of
  compiling each) that run in one child pytest, itself the first background job, so that they
  use the second core too. In their place the session runs, last, a stand-in per test that
  reports the child's outcome of that test (its failure text, or its skip reason). The child
  runs them as ordinary tests (``HQP_JAX_OFFLOADED=1``), as does a session run with that
  variable set (``HQP_JAX_OFFLOADED=1 pytest tests/test_x.py::test_y`` to debug one).
"""

import os
import pathlib
import shutil
import sys
import tempfile
import xml.etree.ElementTree as ET

import pytest

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
if "xla_backend_optimization_level" not in os.environ["XLA_FLAGS"]:
    # LLVM at -O0 for the suite (and its subprocesses), unless XLA_FLAGS sets a level: the
    # suite is compile-bound, and this halves XLA:CPU compile times (a cascade step ~5 → ~2.5
    # s); the whole CI suite went from 1144 to 856 s on the 2-core box. Results differ from
    # the optimized build by round-off only, which every tolerance here allows for; timings
    # come from the benchmark scripts, which keep XLA's default level.
    os.environ["XLA_FLAGS"] += " --xla_backend_optimization_level=0"
if "xla_cpu_use_fusion_emitters" not in os.environ["XLA_FLAGS"]:
    # The classic elemental emitters instead of XLA:CPU's MLIR fusion emitters, unless
    # XLA_FLAGS chooses: a cascade step compiles in ~2.7 instead of ~3.9 s, its gradient in
    # ~3.5 instead of ~5.2 s (-O0, 2-core box), and three of the heaviest tests ran in 94
    # instead of 111 s. Round-off only, as for the level above.
    os.environ["XLA_FLAGS"] += " --xla_cpu_use_fusion_emitters=false"
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="hqp_jax_test_cache_")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# The native kernels (hqp_jax.native) are compiled once per session into a fresh folder, so
# the suite always exercises the build a fresh machine does (not a kernel cached earlier).
_OWN_NATIVE = "HQP_JAX_NATIVE_CACHE" not in os.environ
if _OWN_NATIVE:
    os.environ["HQP_JAX_NATIVE_CACHE"] = tempfile.mkdtemp(prefix="hqp_jax_test_native_")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import background  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "standard")

_BG_DIR = tempfile.mkdtemp(prefix="hqp_jax_test_background_")
_CHILD = os.environ.get("HQP_JAX_OFFLOADED") == "1"  # run offload-marked tests in-process
_ROOT = pathlib.Path(__file__).resolve().parent.parent
_OFFLOAD_TIMES: dict[str, float] = {}  # nodeid -> the child pytest's time for it [s]


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "background(name): the test checks the background job `name` "
        "(tests/background.py); it runs at the end of the session")
    config.addinivalue_line(
        "markers", "offload: run in the child pytest of the background job 'offload' "
        "(see tests/conftest.py); a stand-in reports its outcome at the end of the session")


class Offloaded(pytest.Item):
    """Stand-in for an offload-marked test: its outcome in the child pytest."""

    def __init__(self, *, timeout: float, **kw):
        super().__init__(**kw)
        self.add_marker(pytest.mark.timeout(timeout))
        self.add_marker(pytest.mark.background("offload"))

    def runtest(self):
        outcomes = background.result("offload")
        if self.nodeid not in outcomes:
            raise AssertionError(f"the child pytest did not report {self.nodeid} "
                                 f"(log: {_BG_DIR}/offload/log.txt)\n{outcomes['']}")
        kind, text = outcomes[self.nodeid]
        if kind == "skipped":
            pytest.skip(text)
        if kind != "passed":
            raise AssertionError(f"{kind} in the child pytest:\n{text}")

    def repr_failure(self, excinfo):
        return str(excinfo.value)

    def reportinfo(self):
        return self.path, None, f"{self.name} (offloaded)"


def _timeout(item) -> float:
    m = item.get_closest_marker("timeout")
    return float(m.args[0]) if m is not None and m.args else float(item.config.getini("timeout"))


def _offload_job(nodeids, timeout):
    def run(folder):
        xml = folder / "junit.xml"
        log = folder / "log.txt"
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o",
               "addopts=", f"--junitxml={xml}", *nodeids]
        with open(log, "w") as f:
            res = background.run(cmd, timeout=timeout, cwd=_ROOT, stdout=f, stderr=f,
                                 env={**os.environ, "HQP_JAX_OFFLOADED": "1"})
        outcomes = {"": f"child pytest rc {res.returncode}; log tail:\n"
                        f"{log.read_text()[-3000:]}"}
        if xml.exists():
            for case in ET.parse(xml).getroot().iter("testcase"):
                path = case.get("classname", "").replace(".", "/")
                nodeid = f"{path}.py::{case.get('name')}"
                kind, text = "passed", ""
                for tag in ("failure", "error", "skipped"):
                    el = case.find(tag)
                    if el is not None:
                        kind = "failed" if tag == "failure" else tag
                        text = (el.get("message") or "") + "\n" + (el.text or "")
                        break
                if kind == "passed" or nodeid not in outcomes:  # call over teardown error
                    outcomes[nodeid] = (kind, text)
                _OFFLOAD_TIMES[nodeid] = float(case.get("time") or 0.0)
        return outcomes

    return run


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(session, config, items):
    # After deselection and pytest's own fixture-scope ordering: the offload-marked tests are
    # replaced by stand-ins, and the tests that wait for a background job go last (stable
    # order), so the jobs overlap the in-process tests.
    if not _CHILD:
        off = [it for it in items if it.get_closest_marker("offload")]
        if off:
            budget = sum(_timeout(it) for it in off)
            background.JOBS["offload"] = _offload_job([it.nodeid for it in off], budget)
            stand = {id(it): Offloaded.from_parent(it.parent, name=it.name, timeout=budget)
                     for it in off}
            items[:] = [stand.get(id(it), it) for it in items]
    waiting = [it for it in items if it.get_closest_marker("background")]
    if waiting:
        rest = [it for it in items if not it.get_closest_marker("background")]
        items[:] = rest + waiting


def pytest_collection_finish(session):
    names = []
    for it in session.items:
        m = it.get_closest_marker("background")
        if m is not None and m.args[0] not in names:
            names.append(m.args[0])
    if "offload" in names:  # the longest job, and its stand-ins wait on it first
        names.insert(0, names.pop(names.index("offload")))
    if names and not session.config.option.collectonly:
        background.start(names, pathlib.Path(_BG_DIR))


def pytest_terminal_summary(terminalreporter):
    if background.WALL:
        t_first = min(t0 for t0, _ in background.WALL.values())
        terminalreporter.write_sep("=", "background jobs (wall time; start after the first)")
        for name, (t0, t1) in background.WALL.items():
            terminalreporter.write_line(f"{t1 - t0:8.2f}s  {name}  (+{t0 - t_first:.0f} s)")
    if _OFFLOAD_TIMES:  # the stand-ins' own durations are only their wait for the child
        terminalreporter.write_sep("=", "offloaded tests (the child pytest's time per test)")
        for nodeid, t in sorted(_OFFLOAD_TIMES.items(), key=lambda kv: -kv[1]):
            terminalreporter.write_line(f"{t:8.2f}s  {nodeid}")


def pytest_sessionfinish(session, exitstatus):
    background.stop()
    shutil.rmtree(_BG_DIR, ignore_errors=True)
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
    if _OWN_NATIVE:
        shutil.rmtree(os.environ["HQP_JAX_NATIVE_CACHE"], ignore_errors=True)


@pytest.fixture
def background_result(request):
    """The result of the background job named by the test's ``background`` marker."""
    return background.result(request.node.get_closest_marker("background").args[0])
