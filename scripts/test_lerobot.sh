#!/usr/bin/env bash
# The tests against real LeRobot 0.4.4, a step of its own beside scripts/test.sh: it builds (or
# updates) .venv-lerobot from requirements/lerobot.lock and runs tests/lerobot_real there, then
# the main venv's export test with real LeRobotDataset in that venv. Run after scripts/setup.sh
# (or scripts/test.sh), which builds the extension both venvs load. Apart from test.sh because
# of its cost on a clean clone (docs/policy.md, "Tested against real LeRobot 0.4.4"): a fresh
# venv installs about 9 GB (torch's CUDA wheels) in about 6 minutes, the tests take 3 more.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

step() { printf '\n==> %s\n' "$*"; }

# A fresh LeRobot venv needs about 9 GB, and pip unpacks the wheels beside it: check the disk
# first, so a full disk reads as that and not as an OSError from the middle of pip.
NEED_GB=${LEROBOT_NEED_GB:-12}
if [ ! -x .venv-lerobot/bin/python ]; then
    free_gb=$(df -P -BG . | awk 'NR == 2 { sub("G", "", $4); print $4 }')
    if [ "$free_gb" -lt "$NEED_GB" ]; then
        echo "error: $free_gb GB free here; a fresh .venv-lerobot needs about $NEED_GB GB" >&2
        exit 1
    fi
fi

step "LeRobot 0.4.4 venv (requirements/lerobot.lock)"
bash scripts/setup_lerobot.sh
step "tests against the real package (tests/lerobot_real, in .venv-lerobot)"
.venv-lerobot/bin/python -m pytest tests/lerobot_real
step "the export opened by LeRobotDataset from the main venv's export test"
CUEFLOW_LEROBOT_PYTHON="$PWD/.venv-lerobot/bin/python" "${MAIN_PYTHON:-.venv/bin/python}" -m pytest \
    tests/test_lerobot_export.py -k lerobots_loader_opens_the_export
