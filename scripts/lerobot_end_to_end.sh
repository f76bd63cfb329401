#!/usr/bin/env bash
# A LeRobot policy end to end on our demonstrations (docs/policy.md, "Tested against real
# LeRobot 0.4.4"): export a corpus to LeRobot v3.0, train a tiny SmolVLA on it with
# `lerobot-train` (the offline VLM directory that tests/lerobot_real/tiny_smolvla.py writes),
# train an adapter on that policy, evaluate it in the simulator and answer one request through
# `cueflow serve`. Runs in .venv-lerobot (scripts/setup_lerobot.sh). Each step skips what is
# already there, so running it again continues: lerobot-train and the adapter resume from
# their output folders. Set STAGE to run one step (export, policy, adapter, eval, serve).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PY=${PY:-$PWD/.venv-lerobot/bin/python}
CORPUS=${CORPUS:-runs/data/finetune}
COUNTERFACTUAL=${COUNTERFACTUAL:-runs/data/counterfactual}
WORK=${WORK:-runs/lerobot_e2e}
POLICY_STEPS=${POLICY_STEPS:-1200}
POLICY_BATCH=${POLICY_BATCH:-8}
CHUNK=${CHUNK:-8}
ADAPTER_STEPS=${ADAPTER_STEPS:-3000}
ADAPTER_BATCH=${ADAPTER_BATCH:-8}
EPISODES=${EPISODES:-4}
PORT=${PORT:-8765}
THREADS=${THREADS:-1}
STAGE=${STAGE:-all}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 OMP_NUM_THREADS=$THREADS MKL_NUM_THREADS=$THREADS

want() { [[ $STAGE == all || $STAGE == "$1" ]]; }
step() { printf '\n==> %s\n' "$*"; }
cueflow() { "$PY" -m cueflow_rt.cli "$@"; }
mkdir -p "$WORK"
WORK=$(cd "$WORK" && pwd)  # absolute: lerobot-train resolves paths itself
POLICY=$WORK/policy/checkpoints/last/pretrained_model

if want export; then
    for corpus in "$CORPUS" "$COUNTERFACTUAL"; do
        out=$WORK/export/$(basename "$corpus")
        step "export $corpus -> $out"
        [[ -f $out/meta/info.json ]] || cueflow export-lerobot "$corpus" "$out"
    done
fi

if want policy; then
    step "tiny SmolVLA by lerobot-train on $WORK/export/$(basename "$CORPUS")"
    [[ -f $WORK/vlm/config.json ]] ||
        "$PY" -c 'import sys; sys.path.insert(0, "tests/lerobot_real"); import tiny_smolvla as t
from pathlib import Path; t.write_vlm(Path(sys.argv[1]))' "$WORK/vlm"
    # lerobot-train refuses an existing output folder unless told to resume from its last
    # checkpoint; a run that reached POLICY_STEPS is left as it is.
    resume=()
    [[ -f $POLICY/train_config.json ]] &&
        resume=(--resume=true "--config_path=$POLICY/train_config.json")
    [[ -d $WORK/policy/checkpoints/$(printf %06d "$POLICY_STEPS") ]] ||
        "$(dirname "$PY")/lerobot-train" \
        --dataset.repo_id=local/cueflow-finetune "--dataset.root=$WORK/export/$(basename "$CORPUS")" \
        --policy.type=smolvla "--policy.vlm_model_name=$WORK/vlm" \
        --policy.load_vlm_weights=false --policy.push_to_hub=false --policy.device=cpu \
        --policy.num_vlm_layers=2 "--policy.chunk_size=$CHUNK" "--policy.n_action_steps=$CHUNK" \
        --policy.max_state_dim=8 --policy.max_action_dim=8 \
        "--policy.resize_imgs_with_padding=[32, 32]" --policy.tokenizer_max_length=16 \
        "--steps=$POLICY_STEPS" "--batch_size=$POLICY_BATCH" --num_workers=0 \
        --save_freq=100 --log_freq=25 --eval_freq=0 --wandb.enable=false --seed=0 \
        "--output_dir=$WORK/policy" "${resume[@]}"
fi

if want adapter; then
    step "adapter on lerobot:$POLICY"
    cueflow train adapter --base "lerobot:$POLICY" \
        --dataset "lerobot:$WORK/export/$(basename "$CORPUS"),$WORK/export/$(basename "$COUNTERFACTUAL")" \
        --out "$WORK/adapter" --steps "$ADAPTER_STEPS" --batch-size "$ADAPTER_BATCH" \
        --warmup-steps 20 --generic-prompt-prob 0.5 --swap-prob 0.2 --visual-mask-prob 0.1 \
        --save-every 50 --threads "$THREADS" --seed 0
fi

if want eval; then
    step "eval lerobot:$POLICY with the adapter, $EPISODES episodes of setting I"
    cueflow eval --base "lerobot:$POLICY" --adapter "$WORK/adapter" --protocol random \
        --episodes "$EPISODES" --settings I --first-seed 20000 --workers 1 --threads "$THREADS" \
        --out "$WORK/eval"
fi

if want serve; then
    step "serve lerobot:$POLICY with the adapter on 127.0.0.1:$PORT, one request"
    # Started directly, not through the cueflow function: $! must be the server itself.
    "$PY" -m cueflow_rt.cli serve --base "lerobot:$POLICY" --adapter "$WORK/adapter" \
        --host 127.0.0.1 --port "$PORT" --threads "$THREADS" &
    server=$!
    trap 'kill "$server" 2>/dev/null || true' EXIT
    "$PY" scripts/lerobot_serve_once.py --port "$PORT"
fi
