#!/usr/bin/env bash
# Set everything up and render the bundled sample scene headless into out/.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash tools/setup_env.sh
.venv/bin/python -m xray_projector devices
.venv/bin/python -m xray_projector render sample_scenes/organ_phantom.json --out out/organ_phantom \
  --outputs line_integral,intensity,path_length --overwrite
echo "quickstart: EXR files and PNG previews are in out/organ_phantom/" >&2
