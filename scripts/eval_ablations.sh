#!/usr/bin/env bash
# Evaluate the adapter ablation grid of scripts/train_ablations.sh: one "Ours [cell]" row per
# trained cell on the shipped frozen base, random protocol, settings I and III, training
# viewpoint, EPISODES per cell (48 by default), plus the phase-strength row of the "full" cell.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source .venv/bin/activate
RUNS=${RUNS:-runs/ablate}
OUT=${OUT:-runs/eval_ablation}
args=()
for dir in "$RUNS"/*/; do
    cell=$(basename "$dir")
    [[ -f $dir/.done ]] || { echo "skipping $cell: not trained to the end" >&2; continue; }
    args+=(--ablation "$cell=$dir")
done
[[ -f $RUNS/full/.done ]] && args+=(--ablation "full_phase=$RUNS/full:phase")
cueflow eval --base "${BASE:-checkpoints/base}" "${args[@]}" --episodes "${EPISODES:-48}" \
    --settings ${SETTINGS:-I III} --viewpoints training --workers "${WORKERS:-2}" --out "$OUT"
