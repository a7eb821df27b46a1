#!/usr/bin/env bash
# Create .venv (Python >= 3.12) and install the project with the extras EXTRAS (default: test) at the tested
# versions of constraints.txt, when missing or when pyproject.toml or constraints.txt changed since the last
# install. Prints the venv's python path on stdout.
#   bash scripts/ensure_venv.sh        # ./test.sh: '.[test]' (franky-control: Linux x86_64 only)
#   bash scripts/ensure_venv.sh sim    # ./demo.sh: '.[sim]', which installs on Linux x86_64/ARM and macOS
# A venv installed with the test extras holds the sim ones too, so it serves the demo as it is.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
extras=${1:-test}
case "$extras" in
    test | sim) ;;
    *) echo "scripts/ensure_venv.sh: EXTRAS is 'test' or 'sim', not '$extras'" >&2; exit 2 ;;
esac

find_python() {
    local candidate
    for candidate in "${PYTHON:-}" python3.12 python3.13 "$HOME"/.pyenv/versions/3.12*/bin/python3.12 python3; do
        [ -n "$candidate" ] || continue
        if "$candidate" -c 'import sys; sys.exit(sys.version_info < (3, 12))' >/dev/null 2>&1; then
            echo "$candidate"
            return 0
        fi
    done
    echo "No Python >= 3.12 found; set PYTHON=/path/to/python3.12" >&2
    return 1
}

sha1() { if command -v sha1sum >/dev/null; then sha1sum; else shasum -a 1; fi; }  # macOS has shasum
hash=$(cat pyproject.toml constraints.txt | sha1 | cut -c1-12)
stamp=.venv/.installed-$hash-$extras
if [ ! -f "$stamp" ] && [ -f ".venv/.installed-$hash-test" ]; then
    stamp=.venv/.installed-$hash-test  # the test extras include sim
fi
if [ ! -x .venv/bin/python ]; then
    python=$(find_python)
    echo "Creating .venv with $python" >&2
    "$python" -m venv .venv
fi
if [ ! -f "$stamp" ]; then
    echo "Installing lerobot_policy_fdp[$extras] (constraints.txt) into .venv (first run downloads torch, a few minutes)" >&2
    .venv/bin/python -m pip install -q --upgrade pip >&2
    .venv/bin/python -m pip install -q -e ".[$extras]" -c constraints.txt >&2
    rm -f .venv/.installed-*
    touch "$stamp"
fi
# Video decoding. LeRobot decodes dataset videos with torchcodec when it imports, else with PyAV
# (FFmpeg bundled in its wheel: works everywhere). torchcodec needs FFmpeg's shared libraries (4-8)
# from the system, which pip cannot provide; where they are missing its import fails and LeRobot
# logs the whole loading traceback each time it picks a backend. Then uninstall it, so LeRobot
# picks PyAV (`--dataset.video_backend=pyav`) with a one-line notice. Checked after each install;
# after installing FFmpeg, `pip install torchcodec` brings it back.
codec_stamp=.venv/.video-backend-checked
if [ ! -f "$codec_stamp" ] || [ "$codec_stamp" -ot "$stamp" ]; then
    if .venv/bin/python -c 'import importlib.util, sys; sys.exit(importlib.util.find_spec("torchcodec") is None)' \
        && ! .venv/bin/python -c 'import torchcodec' >/dev/null 2>&1; then
        echo "torchcodec cannot load FFmpeg's shared libraries here: uninstalling it; LeRobot decodes video with PyAV" >&2
        .venv/bin/python -m pip uninstall -q -y torchcodec >&2
    fi
    touch "$codec_stamp"
fi
echo "$PWD/.venv/bin/python"
