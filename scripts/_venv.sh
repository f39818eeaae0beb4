# Sourced by demo.sh / test.sh: create .venv if missing and install the package with extras.
# Usage: EXTRAS="test,dev" source scripts/_venv.sh
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "[hqp_jax] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
STAMP=".venv/.hqp_jax_installed_${EXTRAS:-base}"
if [ ! -f "$STAMP" ] || [ pyproject.toml -nt "$STAMP" ]; then
  echo "[hqp_jax] installing hqp_jax[${EXTRAS:-}] into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  if [ -n "${EXTRAS:-}" ]; then
    .venv/bin/python -m pip install -q -e ".[${EXTRAS}]"
  else
    .venv/bin/python -m pip install -q -e .
  fi
  touch "$STAMP"
fi
export PATH="$ROOT/.venv/bin:$PATH"
