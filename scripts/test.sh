#!/usr/bin/env bash
# Set everything up and run the test suite (offline, CPU). Extra arguments go to pytest (the main run only).
# With no arguments, the LIBERO tests then run in their own environment (.venv-libero, `pip install ".[libero]"`):
# hf-libero pins MuJoCo 3.3.7, and the MetaWorld benchmarks are measured with the main environment's MuJoCo.
# CFVLA_SKIP_LIBERO=1 skips that part.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${CFVLA_VENV:-$ROOT/.venv}"
bash "$ROOT/scripts/setup_env.sh" "$VENV"
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled MUJOCO_GL="${MUJOCO_GL:-egl}"
cd "$ROOT"
# Two workers, each taking whole test files (module fixtures stay in one process): most of the suite's time is
# lerobot-* subprocesses importing and stepping single-threaded, which overlap on two cores.
# CFVLA_TEST_WORKERS=0 runs serially.
"$VENV/bin/python" -m pytest -ra --durations=15 -n "${CFVLA_TEST_WORKERS:-2}" --dist loadfile "$@"
if [ $# -eq 0 ] && [ "${CFVLA_SKIP_LIBERO:-0}" != 1 ]; then
    LIBERO_VENV="${CFVLA_LIBERO_VENV:-$ROOT/.venv-libero}"
    bash "$ROOT/scripts/setup_env.sh" "$LIBERO_VENV" libero
    "$LIBERO_VENV/bin/python" -m pytest -ra tests/test_libero.py
fi
