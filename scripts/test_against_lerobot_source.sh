#!/usr/bin/env bash
# Run the test suite against a LeRobot source tree (a clone of github.com/huggingface/lerobot, e.g. its main
# branch before a release) instead of the LeRobot installed in .venv, which stays as it is.
#
#   scripts/test_against_lerobot_source.sh DIR [pytest args]
#   scripts/test_against_lerobot_source.sh ~/src/lerobot -m "not slow" tests/test_checkpoint.py
#
# DIR's LeRobot is installed without its dependencies (`pip install --no-deps --no-build-isolation
# --target`, with .venv's pip) into an overlay folder under build/lerobot-overlay/ (ignored by git), one per
# content of DIR's src/ and pyproject.toml, built once and reused; pytest then runs with PYTHONPATH=<overlay>,
# which the tests' subprocesses (lerobot-train, lerobot-eval, torchrun, ...) inherit. LeRobot's own
# dependency ranges must be met by .venv (they are for main at 0.6.2: docs/lerobot-versions.md).
# Without pytest arguments: the fast tests (-m "not slow"). Not part of ./test.sh or CI's default run.
set -euo pipefail
if [ $# -lt 1 ] || [ ! -f "$1/pyproject.toml" ] || [ ! -d "$1/src/lerobot" ]; then
    echo "usage: $0 LEROBOT_SOURCE_DIR [pytest args]  (a LeRobot checkout: pyproject.toml and src/lerobot/)" >&2
    exit 2
fi
src=$(cd "$1" && pwd)
shift
cd "$(dirname "$0")/.."
# .venv as it is (./test.sh creates and refreshes it); created by scripts/ensure_venv.sh only when missing
python=$PWD/.venv/bin/python
if [ ! -x "$python" ]; then python=$(bash scripts/ensure_venv.sh); fi
key=$(cd "$src" && { find src -type f -name '*.py' -print0 | sort -z | xargs -0 sha256sum; sha256sum pyproject.toml; } \
      | sha256sum | cut -c1-16)
overlay="$PWD/build/lerobot-overlay/$key"
if [ ! -f "$overlay/.complete" ]; then
    echo "building the LeRobot overlay from $src into $overlay" >&2
    rm -rf "$overlay"
    mkdir -p "$overlay"
    if ! "$python" -m pip install --no-deps --no-build-isolation --no-compile --target "$overlay" "$src" \
        > "$overlay.log" 2>&1; then
        tail -n 30 "$overlay.log" >&2
        echo "building the overlay failed: $overlay.log" >&2
        exit 1
    fi
    echo "$src" > "$overlay/.complete"
fi
version=$(PYTHONPATH="$overlay" "$python" -c "import lerobot; print(lerobot.__version__, lerobot.__file__)")
case "$version" in
    *"$overlay"*) echo "LeRobot $version" >&2 ;;
    *) echo "the overlay does not shadow .venv's LeRobot: $version" >&2; exit 1 ;;
esac
export PYTHONPATH="$overlay${PYTHONPATH:+:$PYTHONPATH}" HF_HUB_OFFLINE=1 WANDB_MODE=disabled
gl=$("$python" -P lerobot_fdp/envs/mujoco_gl.py)
if [ -n "$gl" ]; then export MUJOCO_GL=$gl; fi
if [ $# -eq 0 ]; then set -- -m "not slow"; fi
exec "$python" -m pytest -q -p no:cacheprovider -n 2 --dist loadfile "$@"
