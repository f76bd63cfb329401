#!/usr/bin/env bash
# Regenerate the locks under requirements/ from pyproject.toml and requirements/*.in, for
# CPython 3.11 on Linux x86-64. Review the diff like code before committing it.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
UV=${UV:-.venv/bin/uv}
compile() { "$UV" pip compile --quiet --generate-hashes --python-version 3.11 \
    --python-platform x86_64-manylinux_2_28 --no-header "$@"; }

# The workstation and developer set: every extra the project's own commands install.
compile pyproject.toml --extra dev --extra lerobot -o requirements/dev.lock
# The robot computer: no torch, plus the build backend to build the extension there.
compile pyproject.toml requirements/build.in --extra robot -o requirements/robot.lock
# openpi's client alone, without its dependencies (see the .in file).
compile requirements/openpi-client.in --no-deps -o requirements/openpi-client.lock
# The LeRobot venv (scripts/setup_lerobot.sh): LeRobot 0.4.4 and SmolVLA's dependencies with its
# own torch < 2.11 and transformers < 5, plus what the project's workstation side needs there.
compile pyproject.toml requirements/lerobot.in --extra workstation --extra lerobot \
    -o requirements/lerobot.lock
