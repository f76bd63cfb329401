#!/usr/bin/env bash
# The adapter ablation grid (issue 5): one adapter per cell on the shipped frozen base, each the
# default recipe of scripts/train_defaults.sh with one switch changed, all at the same (shorter)
# step count as their own reference cell "full". Resumable: a finished cell is skipped, an
# interrupted one resumes from its last save. A cell's flags come after the defaults and win.
#
#   bash scripts/train_ablations.sh                 # the cells of ORDER, into runs/ablate
#   CELLS="full no_swap" bash scripts/train_ablations.sh
#   CELLS="cue_binary cue_bbox" bash scripts/train_ablations.sh   # the cue-format cells
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source .venv/bin/activate
OUT=${OUT:-runs/ablate}
DATA=${DATA:-runs/data3}
BASE=${BASE:-checkpoints/base}
STEPS=${STEPS:-3000}
THREADS=${THREADS:-2}
DS=cueflow_rt.sim.dataset
mkdir -p "$OUT"

declare -A FLAGS=(
    [full]=""
    [no_contrastive]="--lambda-sp 0 --lambda-res 0"
    [sp_only]="--lambda-res 0"
    [reg_0]="--lambda-reg 0"
    [reg_0.03]="--lambda-reg 0.03"
    [reg_0.1]="--lambda-reg 0.1"
    [no_generic_prompt]="--generic-prompt-prob 0"
    [no_swap]="--swap-prob 0"
    [no_visual_mask]="--visual-mask-prob 0"
    [per_dim]="--modulation per_dim"
    [no_counterfactuals]=""
    # The cue-format cells: not in ORDER; run them with CELLS="cue_binary cue_bbox". The reader
    # makes each episode's cue in that format from its stored mask (a second --dataset-arg: each
    # key counts), and the adapter's config.json records the format for evaluation.
    [cue_binary]="--dataset-arg cue_format=binary"
    [cue_bbox]="--dataset-arg cue_format=bbox"
)
ORDER="full no_generic_prompt no_contrastive sp_only no_counterfactuals no_swap no_visual_mask per_dim reg_0 reg_0.03 reg_0.1"

for cell in ${CELLS:-$ORDER}; do
    [[ -v FLAGS[$cell] ]] || { echo "unknown cell $cell" >&2; exit 2; }
    if [[ -f $OUT/$cell/model.safetensors && -f $OUT/$cell/.done ]]; then
        echo "$cell: done"; continue
    fi
    roots="$DATA/finetune,$DATA/counterfactual"
    [[ $cell == no_counterfactuals ]] && roots="$DATA/finetune"
    # shellcheck disable=SC2086  # FLAGS holds several words
    cueflow train adapter --base "$BASE" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$roots" --out "$OUT/$cell" --steps "$STEPS" --modulation per_position \
        --generic-prompt-prob 0.5 --swap-prob 0.2 --visual-mask-prob 0.1 \
        ${FLAGS[$cell]} --save-every 250 --threads "$THREADS" --seed 0 \
        > "$OUT/$cell.log" 2>&1
    touch "$OUT/$cell/.done"
    echo "$cell: trained"
done
