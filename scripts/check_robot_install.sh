#!/usr/bin/env bash
# The robot computer's install, checked: a clean venv (.venv-robot) with only the locked robot set
# (requirements/robot.lock: no torch) and the wheel built from this checkout, then the bridge,
# the emulator and the client import and their commands start. With torch not installed at all,
# any import of it on the robot side fails these imports. Run by scripts/test.sh.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PYTHON=${PYTHON:-python3}
VENV=.venv-robot
rm -rf "$VENV" target/robot-wheel
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --require-hashes \
    -r requirements/robot.lock
"$VENV/bin/maturin" build --release --quiet --interpreter "$VENV/bin/python" -o target/robot-wheel
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps target/robot-wheel/*.whl

cd "$VENV"  # import the installed wheel, not the checkout
bin/python - <<'PY'
import importlib.util

for forbidden in ("torch", "transformers", "matplotlib"):
    assert importlib.util.find_spec(forbidden) is None, f"{forbidden} is installed on the robot side"
import cueflow_rt.arm.bridge
import cueflow_rt.arm.emulator
import cueflow_rt.bridge.cli
import cueflow_rt.runtime.client
from cueflow_rt.config import load_arm_profile

load_arm_profile("piper")  # the profiles ship in the wheel
print("robot install: bridge, emulator and client import without torch")
PY
bin/cueflow emulate-arm --help >/dev/null
bin/cueflow bridge --help >/dev/null
echo "robot install: cueflow emulate-arm --help and cueflow bridge --help run"
