"""The public API: every name in __all__ exists, and importing sets no JAX flags / rerun."""

import subprocess
import sys

import pytest

import hqp_jax


def test_all_names_exist():
    for name in hqp_jax.__all__:
        assert hasattr(hqp_jax, name), name
    assert len(set(hqp_jax.__all__)) == len(hqp_jax.__all__)


@pytest.mark.timeout(120)
def test_import_sets_no_flags_and_no_rerun():
    code = (
        "import sys, jax; import hqp_jax; "
        "assert not jax.config.jax_enable_x64; "
        "assert 'rerun' not in sys.modules; assert 'brax' not in sys.modules; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=110)
    assert out.returncode == 0, out.stderr
    assert "ok" in out.stdout


@pytest.mark.timeout(120)
def test_pin_to_cpu():
    """realtime.pin_to_cpu in a fresh interpreter: an unavailable CPU is refused, the chosen one
    is the whole affinity afterwards and JAX computes there; once a backend runs it raises."""
    code = (
        "import os, jax, jax.numpy as jnp\n"
        "from hqp_jax import realtime\n"
        "try:\n"
        "    realtime.pin_to_cpu(10**6)\n"
        "    raise SystemExit('no ValueError')\n"
        "except ValueError:\n"
        "    pass\n"
        "cpu = realtime.pin_to_cpu()\n"
        "assert os.sched_getaffinity(0) == {cpu}, os.sched_getaffinity(0)\n"
        "assert float(jnp.sum(jnp.arange(4.0))) == 6.0\n"
        "try:\n"
        "    realtime.pin_to_cpu(cpu)\n"
        "    raise SystemExit('no RuntimeError')\n"
        "except RuntimeError:\n"
        "    print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=110)
    assert out.returncode == 0, out.stderr + out.stdout
    assert "ok" in out.stdout
