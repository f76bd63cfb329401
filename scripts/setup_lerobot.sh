#!/usr/bin/env bash
# The LeRobot venv (.venv-lerobot): LeRobot 0.4.4 with its own torch and transformers, exactly the
# locked set (requirements/lerobot.lock, hashes checked), and this checkout on its path, for the
# tests against the real package (tests/lerobot_real/). Its pins (torch < 2.11, transformers < 5)
# cannot share .venv. Run after scripts/setup.sh, which builds the abi3 extension in place
# (cueflow_rt/_rust.abi3.so); both venvs load that one file. Safe to run again.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PYTHON=${PYTHON:-python3}
VENV=${LEROBOT_VENV:-.venv-lerobot}
if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --require-hashes \
    -r requirements/lerobot.lock
"$VENV/bin/python" scripts/prune_venv.py requirements/lerobot.lock
# This checkout, editable and without dependencies (the lock holds them): a .pth naming it, so
# the venv runs the code as it is here, with the extension scripts/setup.sh built.
site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
printf '%s\n' "$PWD" >"$site/cueflow_rt_checkout.pth"
"$VENV/bin/python" -c 'import cueflow_rt._rust, lerobot; print("lerobot venv: lerobot", lerobot.__version__)'
