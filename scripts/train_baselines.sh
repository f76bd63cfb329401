#!/usr/bin/env bash
# The baselines' checkpoints of Table 2 (issue 5): Base-L and the VP-VLA-style base. Each is the
# shipped base's fine-tuning recipe (scripts/train_defaults.sh, stage finetune: same pretrained
# checkpoint, corpus, steps, learning rate, warm-up and seed) with only what the paper varies
# changed. Resumable: a finished checkpoint is skipped, an interrupted one resumes from its last
# save.
#
#   bash scripts/train_baselines.sh                # both, into runs/train3
#   ONLY=base_vp bash scripts/train_baselines.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck disable=SC1091
source .venv/bin/activate
OUT=${OUT:-runs/train3}
DATA=${DATA:-runs/data3}
INIT=${INIT:-checkpoints/base_pretrain}
THREADS=${THREADS:-2}
DS=cueflow_rt.sim.dataset
mkdir -p "$OUT"

declare -A FLAGS=(
    # every trajectory with the paper's six setting-I prompts for its bag, one drawn per sample
    [base_l]="--dataset-arg instruction_mode=paraphrase --generic-prompt-prob 0.3"
    # the cue drawn into the third-person view, plus the auxiliary grounding loss; the generic
    # prompt for half the samples, so that the drawn cue is what names the bag
    [base_vp]="--visual-prompt --grounding-weight 0.1 --generic-prompt-prob 0.5"
)

for name in ${ONLY:-base_l base_vp}; do
    if [[ -f $OUT/$name/.done ]]; then echo "$name: done"; continue; fi
    # shellcheck disable=SC2086  # FLAGS holds several words
    cueflow train base --init "$INIT" --dataset $DS:load_demo_dataset \
        --dataset-arg root="$DATA/finetune" --out "$OUT/$name" --steps 3000 --lr 1e-4 \
        --warmup-steps 100 --save-every 250 --threads "$THREADS" --seed 0 ${FLAGS[$name]} \
        > "$OUT/$name.log" 2>&1
    touch "$OUT/$name/.done"
    echo "$name: trained"
done
