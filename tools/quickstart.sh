#!/usr/bin/env bash
# Set everything up and render the bundled sample scene headless into out/.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash tools/setup_env.sh
.venv/bin/python -m xray_projector devices
# The beating heart phantom (23 NURBS surfaces): every 15th of its 360 views, one heartbeat.
.venv/bin/python -m xray_projector render sample_scenes/heart_phantom.json --out out/heart_phantom \
  --views 0:360:15 --outputs line_integral,intensity,path_length --overwrite
echo "quickstart: EXR files, PNG previews and geometry.json are in out/heart_phantom/" >&2
