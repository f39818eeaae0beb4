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
