#!/usr/bin/env bash
# Create/update .venv with the test extras and run the test suite (what CI runs).
set -euo pipefail
EXTRAS="test,dev,rl" source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
export XLA_FLAGS="${XLA_FLAGS:-} --xla_cpu_multi_thread_eigen=false"
ruff check hqp_jax scripts tests models
python -m pytest -q -m "not slow" --durations=40 "$@"
