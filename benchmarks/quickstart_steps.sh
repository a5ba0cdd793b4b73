#!/usr/bin/env bash
# How many training steps the quickstart needs: scripts/quickstart.sh run for each of STEPS with a checkpoint every
# 100 steps (trained once), and its evaluation of each checkpoint from FROM steps on (QUICKSTART_EVAL_CHECKPOINT) on
# EPISODES episodes (seeds from 1000, so the quickstart's own 10 come first); summary of these STEPS and FROM in
# <out>/quickstart_steps.json.
# Each step count records its own copy of the quickstart's dataset (deterministic) under <out>/steps<N>/dataset.
#   bash benchmarks/quickstart_steps.sh <out dir>
# Knobs: STEPS ("700"), FROM (500), EPISODES (50), QUICKSTART_TASK, CFVLA_VENV. Resumable: finished stages are kept.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="$(mkdir -p "${1:?output folder}" && cd "$1" && pwd)"
BIN="${CFVLA_VENV:-$ROOT/.venv}/bin"
TASK="${QUICKSTART_TASK:-button-press-topdown-v3}"
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled MUJOCO_GL="${MUJOCO_GL:-egl}"
for S in ${STEPS:-700}; do
    RUN="$OUT/steps$S"
    for N in $(seq "${FROM:-500}" 100 "$S"); do
        C=$(printf "%06d" "$N")  # lerobot-train's checkpoint names
        [ -f "$RUN/eval_$C/eval_info.json" ] && continue
        QUICKSTART_OUT="$RUN" QUICKSTART_STEPS="$S" QUICKSTART_SAVE_FREQ=100 QUICKSTART_TASK="$TASK" \
            QUICKSTART_EVAL_CHECKPOINT="$C" QUICKSTART_EVAL_EPISODES="${EPISODES:-50}" \
            bash "$ROOT/scripts/quickstart.sh" > "$RUN.$C.log" 2>&1 || { tail -20 "$RUN.$C.log"; exit 1; }
    done
done
"$BIN/python" - "$OUT" "$ROOT" "${STEPS:-700}" "${FROM:-500}" <<'PY'
import json, subprocess, sys
from pathlib import Path
out, root, steps, start = Path(sys.argv[1]), sys.argv[2], [int(s) for s in sys.argv[3].split()], int(sys.argv[4])
rows = []
for run_steps in steps:
    for info in sorted((out / f"steps{run_steps}").glob("eval_*/eval_info.json"), key=lambda p: int(p.parent.name[5:])):
        if int(info.parent.name[5:]) < start:
            continue
        overall = json.loads(info.read_text())["overall"]
        successes = round(overall["pc_success"] * overall["n_episodes"] / 100)
        rows.append({"run_steps": run_steps, "checkpoint": int(info.parent.name[5:]),
                     "successes": successes, "episodes": overall["n_episodes"]})
commit = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
(out / "quickstart_steps.json").write_text(json.dumps({"git_commit": commit, "rows": rows}, indent=2) + "\n")
for r in rows:
    print(f"{r['run_steps']}-step run, checkpoint {r['checkpoint']}: {r['successes']}/{r['episodes']}")
PY
