#!/usr/bin/env bash
# How many training steps the quickstart needs: scripts/quickstart.sh run for each of STEPS with a checkpoint every
# 100 steps (trained once), and its evaluation (QUICKSTART_EVAL_CHECKPOINT) of the final checkpoint and of each one
# from FROM steps on, on EPISODES episodes (seeds from 1000: the quickstart's own 10 episodes are the first 10);
# summary of these STEPS and FROM (each run's final checkpoint included) in <out>/quickstart_steps.json.
# Each step count records its own copy of the quickstart's dataset (deterministic) under <out>/steps<N>/dataset.
#   bash benchmarks/quickstart_steps.sh <out dir>
# Knobs: STEPS ("700"), FROM (500), EPISODES (50), QUICKSTART_TASK, CFVLA_VENV. Resumable: finished stages are kept.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="$(mkdir -p "${1:?output folder}" && cd "$1" && pwd)"
BIN="${CFVLA_VENV:-$ROOT/.venv}/bin"
TASK="${QUICKSTART_TASK:-button-press-topdown-v3}"
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled MUJOCO_GL="${MUJOCO_GL:-egl}"
evaluate() {  # evaluate <run steps> <checkpoint>: scripts/quickstart.sh trains the run (once), then evaluates it
    local run="$OUT/steps$1"
    [ -f "$run/eval_$2/eval_info.json" ] && return
    QUICKSTART_OUT="$run" QUICKSTART_STEPS="$1" QUICKSTART_SAVE_FREQ=100 QUICKSTART_TASK="$TASK" \
        QUICKSTART_EVAL_CHECKPOINT="$2" QUICKSTART_EVAL_EPISODES="${EPISODES:-50}" \
        bash "$ROOT/scripts/quickstart.sh" > "$run.$2.log" 2>&1 || { tail -20 "$run.$2.log"; exit 1; }
}
for S in ${STEPS:-700}; do
    evaluate "$S" "$(printf "%06d" "$S")"  # the final checkpoint (lerobot-train always writes it) trains the run
    for C in $(ls "$OUT/steps$S/train/checkpoints" | grep -v last); do
        [ $((10#$C)) -lt "${FROM:-500}" ] || evaluate "$S" "$C"
    done
done
"$BIN/python" - "$OUT" "$ROOT" "${STEPS:-700}" "${FROM:-500}" <<'PY'
import json, subprocess, sys
from pathlib import Path
out, root, steps, start = Path(sys.argv[1]), sys.argv[2], [int(s) for s in sys.argv[3].split()], int(sys.argv[4])
rows = []
for run_steps in steps:
    for info in sorted((out / f"steps{run_steps}").glob("eval_*/eval_info.json"), key=lambda p: int(p.parent.name[5:])):
        if int(info.parent.name[5:]) < start and int(info.parent.name[5:]) != run_steps:
            continue  # before FROM, unless it is the run's final checkpoint
        overall = json.loads(info.read_text())["overall"]
        successes = round(overall["pc_success"] * overall["n_episodes"] / 100)
        rows.append({"run_steps": run_steps, "checkpoint": int(info.parent.name[5:]),
                     "successes": successes, "episodes": overall["n_episodes"]})
commit = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
(out / "quickstart_steps.json").write_text(json.dumps({"git_commit": commit, "rows": rows}, indent=2) + "\n")
for r in rows:
    print(f"{r['run_steps']}-step run, checkpoint {r['checkpoint']}: {r['successes']}/{r['episodes']}")
PY
