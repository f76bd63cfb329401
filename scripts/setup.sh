#!/usr/bin/env bash
# Set up a fresh machine for cueflow_rt: a virtual environment in .venv with every dependency
# (workstation + robot + dev extras) and the Rust extension built in release mode.
# Safe to run again: pip and cargo skip what is already there.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

if ! command -v cargo >/dev/null; then
    echo "cueflow_rt needs a Rust toolchain (cargo, rustc >= 1.85): https://rustup.rs" >&2
    exit 1
fi
rustup component add clippy rustfmt >/dev/null 2>&1 || true

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
# shellcheck disable=SC1091
source .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet "maturin>=1.8,<2"
# Builds the extension (release) and installs the package editable with its extras.
maturin develop --release --quiet --extras dev,lerobot
# openpi's unmodified websocket client, for the interoperability tests. Without its
# dependencies: its numpy<2 pin is metadata only (the client runs on numpy 2), and dm-tree is
# not used by the websocket client.
python -m pip install --quiet --no-deps "openpi-client==0.1.2"
