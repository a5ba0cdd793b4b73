#!/usr/bin/env bash
# Create (or reuse) a Python >= 3.12 virtual environment and install the plugin with its test/sim extras.
# Usage: bash scripts/setup_env.sh [VENV_DIR] [EXTRAS]   (defaults: .venv in the repository root, test)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${1:-${CFVLA_VENV:-$ROOT/.venv}}"
EXTRAS="${2:-test}"

runs_py312_plus() {
    [ -n "$1" ] && [ "$("$1" -c 'import sys; print(sys.version_info >= (3, 12))' 2>/dev/null)" = "True" ]
}

find_python() {
    # Prefer 3.12 (what LeRobot 0.6 is tested on), then any newer 3.x; PATH first, then pyenv's installs
    # (pyenv shims on PATH fail unless a version is selected, so call the interpreters directly).
    local minor candidate version
    if runs_py312_plus "${PYTHON:-}"; then command -v "$PYTHON"; return 0; fi
    for minor in 12 13 14; do
        if runs_py312_plus "python3.$minor"; then command -v "python3.$minor"; return 0; fi
        if command -v pyenv >/dev/null 2>&1; then
            for version in $(pyenv versions --bare 2>/dev/null | grep -E "^3\.$minor(\.|$)" | sort -rV); do
                candidate="$(pyenv root)/versions/$version/bin/python"
                if runs_py312_plus "$candidate"; then echo "$candidate"; return 0; fi
            done
        fi
    done
    if runs_py312_plus python3; then command -v python3; return 0; fi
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
# venvs made by uv have no pip: bootstrap it from the standard library first
"$VENV/bin/python" -m pip --version >/dev/null 2>&1 || "$VENV/bin/python" -m ensurepip --upgrade >/dev/null
"$VENV/bin/python" -m pip install --quiet --upgrade pip uv
# uv resolves and installs LeRobot + torch in seconds; never let it download a Python. --compile-bytecode writes
# the .pyc files of the whole site-packages now (once; compileall took 75 s for the same tree here): where
# PYTHONDONTWRITEBYTECODE is set, as on this project's machines, nothing else ever writes them, and every
# `import lerobot` (each lerobot-train / lerobot-eval) would compile its ~2k modules from source again:
# 35 s against 16 s per import, measured on a 2-core machine.
UV_PYTHON_DOWNLOADS=never "$VENV/bin/uv" pip install --quiet --compile-bytecode -p "$VENV/bin/python" \
    -e "$ROOT[$EXTRAS]"
"$VENV/bin/python" -c "import lerobot, lerobot_policy_cfvla; print('[setup] lerobot', lerobot.__version__, '| lerobot_policy_cfvla', lerobot_policy_cfvla.__version__)"
