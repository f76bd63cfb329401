#!/usr/bin/env bash
# Every check of the project: set-up, Rust tests, lints, import contracts, stubs, pytest. Fails on
# any failure.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
source .venv/bin/activate

step() { printf '\n==> %s\n' "$*"; }

step "cargo fmt --check"
cargo fmt --all -- --check
step "cargo clippy -D warnings"
cargo clippy --workspace --all-targets --quiet -- -D warnings
step "cargo test (pure Rust core, release: the property tests run 100k+ cases)"
cargo test --release -p cueflow_core
step "ruff"
ruff check .
ruff format --check .
step "mypy"
mypy
step "import-linter"
lint-imports
step "stubtest"
python -m mypy.stubtest cueflow_rt._rust --allowlist tests/stubtest_allowlist.txt
step "robot install (requirements/robot.lock alone, no torch)"
bash scripts/check_robot_install.sh
step "pytest"
python -m pytest
