#!/usr/bin/env bash
# Run the test suite (creates .venv on first use). Extra arguments go to pytest (`-n 0`: one process).
# Two pytest-xdist workers, a test file each at a time (`--dist loadfile`: a file's module fixtures are built
# once, and tests/test_fr3_wire.py's simulator, on fixed ports, runs in one worker only).
set -euo pipefail
cd "$(dirname "$0")"
python=$(bash scripts/ensure_venv.sh)
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled
# MuJoCo's renderer, unless MUJOCO_GL is set: EGL where libEGL loads, else OSMesa on Linux; on macOS MuJoCo's
# default (lerobot_fdp/envs/mujoco_gl.py, run as a file: it imports nothing of the package).
gl=$("$python" -P lerobot_fdp/envs/mujoco_gl.py)
if [ -n "$gl" ]; then export MUJOCO_GL=$gl; fi
exec "$python" -m pytest -q -p no:cacheprovider -n 2 --dist loadfile "$@"
