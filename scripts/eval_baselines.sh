#!/usr/bin/env bash
# Table 2's baseline rows (issue 5) on the same scenes as docs/results/random_training.md:
# Base-L and VP-VLA-style from scripts/train_baselines.sh, random protocol, EPISODES per setting
# (200 by default), training viewpoint. Resumable: a rerun with the same OUT skips what is done.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# shellcheck disable=SC1091
source .venv/bin/activate
CKPT=${CKPT:-runs/train3}
cueflow eval --base-l "$CKPT/base_l" --vp "$CKPT/base_vp" --protocol random \
    --episodes "${EPISODES:-200}" --settings I II III --viewpoints training \
    --workers "${WORKERS:-2}" --out "${OUT:-runs/eval5/baselines_random}"
