#!/usr/bin/env bash
# Run the whole test suite: the unit tests on the CPU OpenCL device (PoCL) or whatever
# XRAY_PROJECTOR_DEVICE names; the add-on tests with the other bpy modules of
# tools/bpy_versions.txt (tools/bpy_matrix.sh); then the tests in a real Blender binary
# (tools/real_blender.sh: Debian 13's Blender 4.3.2 in a chroot; builds its root the first
# time). Sets up .venv first; arguments go to the unit tests' pytest.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash tools/setup_env.sh
.venv/bin/python -m pytest -q -p no:cacheprovider tests --ignore=tests/real_blender "$@"
bash tools/test_pocl6.sh  # the engine tests on Debian 13's PoCL 6.0 (spec-strict OpenCL), Python 3.13, numpy 2
bash tools/bpy_matrix.sh
bash tools/real_blender.sh test
