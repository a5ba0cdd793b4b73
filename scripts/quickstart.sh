#!/usr/bin/env bash
# One command, fresh machine: set up the venv, record MetaWorld scripted-expert demos as a LeRobotDataset,
# train CF-VLA (lite backbone) with lerobot-train, evaluate it with lerobot-eval, print the success rate.
# Demos and evaluation render with metaworld_fast (96x96, no shadows: ~10x cheaper on a CPU, identical frames
# for both); demos are stored as videos (LeRobot's default), because LeRobot 0.6.1 decodes every image column
# of the 20 action rows it reads per sample when frames are stored as PNG (2x the data-loading time here);
# --num_workers=0 because on 2 cores loader workers compete with the training step (measured: 0.39 s/step
# with 0 workers, 0.42 with 1, 0.8 with 2).
# 700 training steps: a 700-step run of this recipe succeeded in 50/50 evaluation episodes (seeds 1000-1049; its
# checkpoints at 500 and 600 steps: 48/50 and 49/50), 2026-12-25; 1000 steps took the run past 12 minutes on a slower
# 2-core machine.
# Knobs (environment variables): QUICKSTART_TASK, QUICKSTART_EPISODES, QUICKSTART_STEPS, QUICKSTART_EVAL_EPISODES,
# QUICKSTART_SAVE_FREQ (checkpoint every N steps; default: only the last), QUICKSTART_EVAL_CHECKPOINT (which of
# them to evaluate, e.g. 000500; default: last), QUICKSTART_OUT (output folder; a finished stage is skipped when its
# output exists and was made with the same settings; the evaluation goes to eval/, or eval_<checkpoint>/),
# CFVLA_VENV.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${CFVLA_VENV:-$ROOT/.venv}"
TASK="${QUICKSTART_TASK:-button-press-topdown-v3}"
EPISODES="${QUICKSTART_EPISODES:-20}"
STEPS="${QUICKSTART_STEPS:-700}"
EVAL_EPISODES="${QUICKSTART_EVAL_EPISODES:-10}"
SAVE_FREQ="${QUICKSTART_SAVE_FREQ:-$STEPS}"
EVAL_CHECKPOINT="${QUICKSTART_EVAL_CHECKPOINT:-last}"
OUT="${QUICKSTART_OUT:-$ROOT/outputs/quickstart}"
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled MUJOCO_GL="${MUJOCO_GL:-egl}"

bash "$ROOT/scripts/setup_env.sh" "$VENV"
BIN="$VENV/bin"
mkdir -p "$OUT"

# A finished stage is skipped only if it ran with the same settings (a stamp file next to its output).
DATA_STAMP="task=$TASK episodes=$EPISODES render=fast96 storage=video"
TRAIN_STAMP="$DATA_STAMP steps=$STEPS chunk=20 batch=32 seed=0 save_freq=$SAVE_FREQ"
stale() {  # stale <output file> <stamp file> <settings>: the output is missing or made with other settings
    [ ! -f "$1" ] || [ "$(cat "$2" 2>/dev/null)" != "$3" ]
}

if stale "$OUT/dataset/meta/info.json" "$OUT/dataset.stamp" "$DATA_STAMP"; then
    rm -rf "$OUT/dataset" "$OUT/train" "$OUT/train.stamp"
    echo "[quickstart] 1/3 recording $EPISODES scripted-expert episodes of $TASK"
    "$BIN/python" -m lerobot_policy_cfvla.data.metaworld_demos --tasks "$TASK" \
        --episodes-per-task "$EPISODES" --root "$OUT/dataset" --repo-id local/cfvla_quickstart --image-size 96 \
        --fast-render --use-videos
    echo "$DATA_STAMP" > "$OUT/dataset.stamp"
fi

CKPT="$OUT/train/checkpoints/last/pretrained_model"
if stale "$CKPT/model.safetensors" "$OUT/train.stamp" "$TRAIN_STAMP"; then
    rm -rf "$OUT/train"
    echo "[quickstart] 2/3 training cfvla (lite) for $STEPS steps"
    "$BIN/lerobot-train" --policy.type=cfvla --policy.backbone=lite --policy.device=cpu \
        --policy.push_to_hub=false --policy.chunk_size=20 --policy.n_action_steps=10 \
        --policy.phase1_steps=$((STEPS / 3)) \
        --dataset.repo_id=local/cfvla_quickstart --dataset.root="$OUT/dataset" \
        --output_dir="$OUT/train" --steps="$STEPS" --save_freq="$SAVE_FREQ" --log_freq=100 \
        --batch_size=32 --num_workers=0 --seed=0
    echo "$TRAIN_STAMP" > "$OUT/train.stamp"
fi

EVAL="$OUT/eval" EVAL_STEPS="$STEPS"
if [ "$EVAL_CHECKPOINT" != last ]; then
    [[ "$EVAL_CHECKPOINT" =~ ^[0-9]+$ ]] || {
        echo "[quickstart] QUICKSTART_EVAL_CHECKPOINT=$EVAL_CHECKPOINT: give last or a checkpoint's name (000500)" >&2
        exit 1
    }
    EVAL="$OUT/eval_$EVAL_CHECKPOINT" EVAL_STEPS=$((10#$EVAL_CHECKPOINT))
    CKPT="$OUT/train/checkpoints/$EVAL_CHECKPOINT/pretrained_model"
    [ -d "$CKPT" ] || { echo "[quickstart] no checkpoint $CKPT (QUICKSTART_SAVE_FREQ=$SAVE_FREQ)" >&2; exit 1; }
fi
echo "[quickstart] 3/3 evaluating the $EVAL_CHECKPOINT checkpoint on $EVAL_EPISODES MetaWorld episodes"
rm -rf "$EVAL"
"$BIN/lerobot-eval" --policy.path="$CKPT" --policy.device=cpu --env.type=metaworld_fast --env.task="$TASK" \
    --eval.n_episodes="$EVAL_EPISODES" --eval.batch_size=1 --eval.use_async_envs=false \
    --output_dir="$EVAL" --seed=1000

"$BIN/python" - "$EVAL/eval_info.json" "$TASK" "$EVAL_STEPS" <<'PY'
import json, sys
info = json.load(open(sys.argv[1]))["overall"]
print(f"\n[quickstart] cfvla (lite, NFE 2) on {sys.argv[2]} after {sys.argv[3]} steps: "
      f"{info['pc_success']:.0f}% success over {info['n_episodes']} episodes "
      f"(avg max reward {info['avg_max_reward']:.2f}); videos in {sys.argv[1].rsplit('/', 1)[0]}/videos")
PY
