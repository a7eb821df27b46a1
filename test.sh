#!/usr/bin/env bash
# Run the test suite (creates .venv on first use). Extra arguments go to pytest (`-n 0`: one process).
# Two pytest-xdist workers, a test file each at a time (`--dist loadfile`: a file's module fixtures are built
# once, and tests/test_fr3_wire.py's simulator, on fixed ports, runs in one worker only).
set -euo pipefail
cd "$(dirname "$0")"
python=$(bash scripts/ensure_venv.sh)
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled
# One intra-op thread per worker where the workers take every core (two workers, two cores here): torch's
# spinning OpenMP threads would otherwise oversubscribe the cores and slow the small models (measured on
# tests/test_fallback.py under load, one worker: 60.5 s with torch's default threads, 33.6 s with one).
cores=$(getconf _NPROCESSORS_ONLN 2>/dev/null || echo 2)
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$(( cores > 3 ? cores / 2 : 1 ))}
# MuJoCo's renderer, unless MUJOCO_GL is set: EGL where libEGL loads, else OSMesa on Linux; on macOS MuJoCo's
# default (lerobot_fdp/envs/mujoco_gl.py, run as a file: it imports nothing of the package).
gl=$("$python" -P lerobot_fdp/envs/mujoco_gl.py)
if [ -n "$gl" ]; then export MUJOCO_GL=$gl; fi
exec "$python" -m pytest -q -p no:cacheprovider -n 2 --dist loadfile "$@"
