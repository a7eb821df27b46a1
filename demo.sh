#!/usr/bin/env bash
# The main demo: record Metaworld push-v3 demos (narrow placement, one camera), train FDP prop>vision and
# DP-DiT, evaluate with lerobot-eval on the default scene and under occlusion (creates .venv on first use).
set -euo pipefail
cd "$(dirname "$0")"
python=$(bash scripts/ensure_venv.sh sim)  # the simulators only: no FR3 or test packages
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled
# MuJoCo's renderer, unless MUJOCO_GL is set: EGL where libEGL loads, else OSMesa on Linux; on macOS MuJoCo's
# default (lerobot_fdp/envs/mujoco_gl.py, run as a file: it imports nothing of the package).
gl=$("$python" -P lerobot_fdp/envs/mujoco_gl.py)
if [ -n "$gl" ]; then export MUJOCO_GL=$gl; fi
exec "$python" -m examples.demo "$@"  # from the root, so that it imports the benchmarks package
