#!/usr/bin/env bash
# How many training steps the quickstart needs: its recipe (scripts/quickstart.sh) trained for each of STEPS
# (Phase I for a third), checkpoints every 100 steps, those from FROM steps on each evaluated with lerobot-eval on
# EPISODES episodes (seeds from 1000, so the quickstart's own 10 are the first 10), summary as JSON.
#   bash benchmarks/quickstart_steps.sh <dataset root> <out dir>   (the dataset: scripts/quickstart.sh stage 1)
# Knobs: STEPS ("700"), FROM (500), EPISODES (50), TASK (button-press-topdown-v3), CFVLA_VENV.
# Resumable: a finished training or evaluation is kept.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DATA="${1:?dataset root (recorded by scripts/quickstart.sh stage 1)}"
OUT="${2:?output folder}"
BIN="${CFVLA_VENV:-$ROOT/.venv}/bin"
TASK="${TASK:-button-press-topdown-v3}"
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled MUJOCO_GL="${MUJOCO_GL:-egl}"
for S in ${STEPS:-700}; do
    RUN="$OUT/steps$S"
    if [ ! -f "$RUN/train/checkpoints/last/pretrained_model/model.safetensors" ]; then
        rm -rf "$RUN" && mkdir -p "$RUN"
        "$BIN/lerobot-train" --policy.type=cfvla --policy.backbone=lite --policy.device=cpu \
            --policy.push_to_hub=false --policy.chunk_size=20 --policy.n_action_steps=10 \
            --policy.phase1_steps=$((S / 3)) --dataset.repo_id=local/cfvla_quickstart --dataset.root="$DATA" \
            --output_dir="$RUN/train" --steps="$S" --save_freq=100 --log_freq=100 \
            --batch_size=32 --num_workers=0 --seed=0 > "$RUN/train.log" 2>&1
    fi
    for C in $(ls "$RUN/train/checkpoints" | grep -v last); do
        [ $((10#$C)) -lt "${FROM:-500}" ] && continue
        [ -f "$RUN/eval_$C/eval_info.json" ] && continue
        rm -rf "$RUN/eval_$C"
        "$BIN/lerobot-eval" --policy.path="$RUN/train/checkpoints/$C/pretrained_model" --policy.device=cpu \
            --env.type=metaworld_fast --env.task="$TASK" --eval.n_episodes="${EPISODES:-50}" --eval.batch_size=1 \
            --eval.use_async_envs=false --output_dir="$RUN/eval_$C" --seed=1000 > "$RUN/eval_$C.log" 2>&1
    done
done
"$BIN/python" - "$OUT" <<'PY'
import json, subprocess, sys
from pathlib import Path
out = Path(sys.argv[1])
rows = []
for info in sorted(out.glob("steps*/eval_*/eval_info.json")):
    overall = json.loads(info.read_text())["overall"]
    rows.append({"run_steps": int(info.parts[-3][5:]), "checkpoint": int(info.parts[-2][5:]),
                 "successes": round(overall["pc_success"] * overall["n_episodes"] / 100), "episodes": overall["n_episodes"]})
commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
(out / "quickstart_steps.json").write_text(json.dumps({"git_commit": commit, "rows": rows}, indent=2) + "\n")
for r in rows:
    print(f"{r['run_steps']}-step run, checkpoint {r['checkpoint']}: {r['successes']}/{r['episodes']}")
PY
