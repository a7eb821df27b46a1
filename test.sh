#!/usr/bin/env bash
# Run the test suite (creates .venv on first use). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")"
python=$(bash scripts/ensure_venv.sh)
export HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl} WANDB_MODE=disabled
exec "$python" -m pytest -q -p no:cacheprovider "$@"
