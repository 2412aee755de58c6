#!/usr/bin/env bash
# Run the whole test suite on the CPU OpenCL device (PoCL) or whatever
# XRAY_PROJECTOR_DEVICE names. Sets up .venv first if needed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash tools/setup_env.sh
exec .venv/bin/python -m pytest -q -p no:cacheprovider tests "$@"
