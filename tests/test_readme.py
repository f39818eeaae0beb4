"""The README's code is true: its library snippets run, and its script commands name real flags.

* The first three ``python`` blocks of "Use it as a library" (the controller, the real-time
  loop, the QP solvers) run as written, in order and in one namespace, with only what the
  README leaves to the reader supplied (an ``MjData`` is made by the first block itself; the
  QP block gets a small strictly convex QP ``P, q, A, l, u`` and a batch of three copies), and
  their results are checked: the real-time step's torque equals the jitted cascade's; every QP
  entry point (``qp.solve``, ``native.solve``, both ``RealtimeQP`` solvers, ``qp_kernel``)
  gives DAQP's exact solution to 1e-6.
* The batched-rollout and gain-tuning blocks compile for minutes on a CPU (their behaviour is
  ``tests/test_sim.py``'s and ``tests/test_tuning.py``'s): here every ``module.name`` they use
  from ``hqp_jax`` exists, and every call of one binds to its signature (argument count,
  keyword names, required arguments).
* Every ``python scripts/NAME.py --flag ...`` in the README names a script that exists and flags
  that its argument parser defines (the option strings of its ``add_argument`` calls).
"""

import ast
import importlib
import inspect
import pathlib
import re

import jax.numpy as jnp
import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, re.S)


def test_readme_has_the_library_blocks():
    assert len(BLOCKS) >= 5
    assert "paper_controller" in BLOCKS[0] and "RealtimeController" in BLOCKS[1]
    assert "RealtimeQP" in BLOCKS[2] and "batched_rollout" in BLOCKS[3]
    assert "batch_loss" in BLOCKS[4]


@pytest.mark.offload  # ~40 s of compiling: runs in the child pytest (conftest.py)
@pytest.mark.timeout(300)
def test_library_snippets_run(monkeypatch):
    from hqp_jax import qp, realtime, reference

    # The snippet pins its process to one core; the test session must keep both.
    pinned = []
    monkeypatch.setattr(realtime, "pin_to_cpu", lambda *a, **k: pinned.append(a))
    ns: dict = {}
    exec(compile(BLOCKS[0], "README.md:library", "exec"), ns)
    tau_jit, params = np.asarray(ns["tau"]), ns["params"]
    assert int(ns["info"].status) == 0
    assert np.all(np.isfinite(tau_jit))
    assert np.all(np.abs(tau_jit) <= np.asarray(params.bounds.tau_max) + 1e-9)

    exec(compile(BLOCKS[1], "README.md:realtime", "exec"), ns)
    assert pinned
    # The same MjData, params and a fresh state: the real-time path's τ is the cascade's.
    np.testing.assert_allclose(ns["tau"], tau_jit, rtol=0, atol=1e-8)

    rng = np.random.default_rng(0)
    n, m = 6, 10
    M = rng.normal(size=(n, n))
    P, q = M @ M.T + np.eye(n), rng.normal(size=n)
    A, l, u = rng.normal(size=(m, n)), -np.ones(m), np.ones(m)
    batch = qp.QP(*(jnp.stack([jnp.asarray(v)] * 3) for v in (P, q, A, l, u)))
    ns.update(P=P, q=q, A=A, l=l, u=u, n=n, m=m, batch=batch)
    # Statement by statement: the block assigns ``sol`` once per entry point.
    sols = []
    for stmt in ast.parse(BLOCKS[2]).body:
        exec(compile(ast.Module([stmt], []), "README.md:qp", "exec"), ns)
        if isinstance(stmt, ast.Assign) and [ast.unparse(t) for t in stmt.targets] == ["sol"]:
            sols.append((ast.unparse(stmt.value), ns["sol"]))
    assert len(sols) == 3, [c for c, _ in sols]  # qp.solve, native.solve, RealtimeQP direct
    sols.append(("RealtimeQP(solver='native')", ns["rtq"].solve(P, q, A, l, u)))
    assert ns["rtq"].solver == "native"
    x_ref, _, st = reference.solve_reference(P, q, A, l, u, solver="daqp")
    assert st == "solved"
    for call, sol in sols:  # the exact solution to 1e-6 (the ADMM's polished answer)
        assert int(sol.status) == qp.SOLVED, call
        np.testing.assert_allclose(np.asarray(sol.x), x_ref, atol=1e-6, err_msg=call)
    assert ns["sols"].x.shape == (3, n)
    np.testing.assert_allclose(np.asarray(ns["sols"].x), np.stack([x_ref] * 3), atol=1e-6)


def _hqp_modules(tree):
    """{local name: module} for the snippet's ``from hqp_jax import a, b`` imports."""
    mods = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "hqp_jax":
            for a in node.names:
                mods[a.asname or a.name] = importlib.import_module(f"hqp_jax.{a.name}")
    return mods


def _check_call(obj, call: ast.Call, where: str):
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):  # a builtin without a signature
        return
    if any(isinstance(a, ast.Starred) for a in call.args) or any(
            k.arg is None for k in call.keywords):
        return
    try:
        sig.bind(*range(len(call.args)), **{k.arg: None for k in call.keywords})
    except TypeError as e:
        raise AssertionError(f"{where}: {ast.unparse(call)[:80]}: {e}") from None


@pytest.mark.parametrize("index", [3, 4])
def test_rollout_and_tuning_snippets_use_real_api(index):
    tree = ast.parse(BLOCKS[index])
    mods = _hqp_modules(tree)
    assert mods
    seen = 0
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in mods):
            mod = mods[node.value.id]
            assert hasattr(mod, node.attr), f"README block {index}: no {mod.__name__}.{node.attr}"
            seen += 1
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name) and node.func.value.id in mods):
            obj = getattr(mods[node.func.value.id], node.func.attr)
            _check_call(obj, node, f"README block {index}")
    assert seen >= 5


def _readme_commands():
    """(script, arguments) of every ``python scripts/NAME.py ...`` in the README: inline code
    spans (which may wrap over lines; an ``ENV=value`` prefix allowed) and the lines of code
    blocks (up to a ``#`` comment)."""
    inline = re.findall(r"`(?:\w+=\S+\s+)*python3?\s+scripts/(\w+\.py)([^`]*)`", README)
    lines = re.findall(r"^[ \t]*(?:\w+=\S+\s+)*python3?\s+scripts/(\w+\.py)([^`#\n]*)",
                       README, re.M)
    return inline + lines


def _script_flags(path: pathlib.Path) -> set[str]:
    """The option strings of the script's ``add_argument`` calls (and ``--no-X`` for a
    ``BooleanOptionalAction``)."""
    flags = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr == "add_argument"):
            names = [a.value for a in node.args if isinstance(a, ast.Constant)
                     and isinstance(a.value, str) and a.value.startswith("--")]
            flags.update(names)
            if any(k.arg == "action" and "BooleanOptional" in ast.unparse(k.value)
                   for k in node.keywords):
                flags.update("--no-" + f[2:] for f in names)
    return flags


def test_script_commands_name_real_flags():
    commands = _readme_commands()
    assert len(commands) >= 30
    n_flags = 0
    for script, args in commands:
        path = ROOT / "scripts" / script
        assert path.exists(), f"README names scripts/{script}, which does not exist"
        flags = _script_flags(path)
        assert flags or not args.strip(), f"scripts/{script}: no add_argument found"
        for flag in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", args):
            assert flag in flags, f"README: scripts/{script} has no flag {flag}"
            n_flags += 1
    assert n_flags >= 60
    assert any(s == "render_robot.py" for s, _ in commands)  # the ENV=... prefixed one
    for sh in re.findall(r"bash (scripts/\w+\.sh)", README):
        assert (ROOT / sh).exists(), f"README names {sh}, which does not exist"
