#!/usr/bin/env bash
# The main job on the embedded default: set up (if needed), then run the delivery demo
# (emulated PiPER on python-can's virtual bus, the simulated scene, the policy server and the
# robot bridge on loopback). Extra arguments go to `cueflow demo` (an instruction, --seed, ...).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
source .venv/bin/activate
cueflow demo "$@"
