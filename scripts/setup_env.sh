#!/usr/bin/env bash
# Create (or reuse) a Python >= 3.12 virtual environment and install the plugin with its test/sim extras.
# Usage: bash scripts/setup_env.sh [VENV_DIR]   (default: .venv in the repository root)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${1:-${CFVLA_VENV:-$ROOT/.venv}}"

find_python() {
    local candidate version
    for candidate in "${PYTHON:-}" python3.12 python3.13 python3; do
        [ -n "$candidate" ] || continue
        if version=$("$candidate" -c 'import sys; print(sys.version_info >= (3, 12))' 2>/dev/null) \
            && [ "$version" = "True" ]; then
            command -v "$candidate"
            return 0
        fi
    done
    # pyenv installs whose shims fail unless a version is selected
    if command -v pyenv >/dev/null 2>&1; then
        for version in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.(1[2-9])(\.|$)' | sort -rV); do
            candidate="$(pyenv root)/versions/$version/bin/python"
            if [ -x "$candidate" ]; then
                echo "$candidate"
                return 0
            fi
        done
    fi
    return 1
}

if [ ! -x "$VENV/bin/python" ]; then
    if ! PY="$(find_python)"; then
        echo "error: LeRobot 0.6 needs Python >= 3.12 and none was found (tried \$PYTHON, python3.12, python3.13," \
             "python3, pyenv). Install one, or point PYTHON=/path/to/python3.12 at it." >&2
        exit 1
    fi
    echo "[setup] creating $VENV with $PY ($("$PY" --version))"
    "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --quiet --upgrade pip uv
# uv resolves and installs LeRobot + torch in seconds; never let it download a Python.
UV_PYTHON_DOWNLOADS=never "$VENV/bin/uv" pip install --quiet -p "$VENV/bin/python" -e "$ROOT[test]"
"$VENV/bin/python" -c "import lerobot, lerobot_policy_cfvla; print('[setup] lerobot', lerobot.__version__, '| lerobot_policy_cfvla', lerobot_policy_cfvla.__version__)"
