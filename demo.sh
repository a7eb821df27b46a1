#!/usr/bin/env bash
# The main demo: record Metaworld push-v3 demos (narrow placement, one camera), train FDP prop>vision and
# DP-DiT, evaluate with lerobot-eval on the default scene and under occlusion (creates .venv on first use).
set -euo pipefail
cd "$(dirname "$0")"
python=$(bash scripts/ensure_venv.sh)
export HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl} WANDB_MODE=disabled
exec "$python" -m examples.demo "$@"  # from the root, so that it imports the benchmarks package
