#!/usr/bin/env bash
# Create .venv if missing, install hqp_jax, and run the main job on the bundled dual-arm model.
set -euo pipefail
EXTRAS="bench" source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
OUT="${OUT_DIR:-out/demo}"
python scripts/paper_experiments.py --out "$OUT" "$@"
echo "[hqp_jax] results in $OUT (summary.json + PNG figures)"
