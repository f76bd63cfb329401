#!/usr/bin/env bash
# Set up a fresh machine for cueflow_rt: a virtual environment in .venv holding exactly the
# locked set (requirements/dev.lock: workstation + robot + dev tools, hashes checked) and the
# Rust extension built in release mode. Safe to run again: pip skips what is already there and
# removes what the lock does not list.
#
#   scripts/setup.sh             the project's venv (.venv)
#   scripts/setup.sh --lerobot   that, then the LeRobot 0.4.4 venv (.venv-lerobot) for the tests
#                                against the real package (scripts/setup_lerobot.sh)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

LEROBOT=0
for arg in "$@"; do
    case "$arg" in
        --lerobot) LEROBOT=1 ;;
        *) echo "usage: scripts/setup.sh [--lerobot]" >&2; exit 2 ;;
    esac
done

if ! command -v cargo >/dev/null; then
    echo "cueflow_rt needs a Rust toolchain (cargo, rustc >= 1.88): https://rustup.rs" >&2
    exit 1
fi
rustup component add clippy rustfmt >/dev/null 2>&1 || true

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
# shellcheck disable=SC1091
source .venv/bin/activate
# --no-deps: the lock is complete, so pip installs it as written and resolves nothing.
pip_locked() { python -m pip install --quiet --disable-pip-version-check --no-deps --require-hashes "$@"; }
pip_locked -r requirements/dev.lock
pip_locked -r requirements/openpi-client.lock
python scripts/prune_venv.py requirements/dev.lock requirements/openpi-client.lock
# Builds the extension (release) and installs the package editable; its dependencies are in.
maturin develop --release --quiet

if [ "$LEROBOT" = 1 ]; then
    bash scripts/setup_lerobot.sh
fi
