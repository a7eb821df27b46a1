#!/usr/bin/env bash
# Run the test suite (creates .venv on first use). Extra arguments go to pytest (`-n 0`: one process).
# Two pytest-xdist workers, a test file each at a time (`--dist loadfile`: a file's module fixtures are built
# once, and tests/test_fr3_wire.py's simulator, on fixed ports, runs in one worker only).
set -euo pipefail
cd "$(dirname "$0")"
python=$(bash scripts/ensure_venv.sh)
export HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl} WANDB_MODE=disabled
exec "$python" -m pytest -q -p no:cacheprovider -n 2 --dist loadfile "$@"
