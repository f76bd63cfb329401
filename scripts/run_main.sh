#!/usr/bin/env bash
# The main job on the embedded default: set up (if needed), then run it.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
source .venv/bin/activate
cueflow smoke "$@"
