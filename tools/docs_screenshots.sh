#!/usr/bin/env bash
# Remake the screenshots of docs/blender.md's walk-through in Debian's Blender 4.3.2 GUI under Xvfb
# (tools/real_blender.sh's root): builds the linux-x64 zip, installs it into a fresh Blender user
# folder, saves the walk-through scene (tools/docs_screenshots.py make) and shoots it (shoot), then
# copies the PNGs to docs/figures/blender/.
#
#   tools/docs_screenshots.sh          (needs root, like tools/real_blender.sh)
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
root="$(bash tools/real_blender.sh setup)"
work="$(mktemp -d "$root/tmp/docs-screenshots-XXXXXX")"
inside="/tmp/$(basename "$work")"
keep="${XRAY_SCREENSHOTS_KEEP:-}"  # a folder: the shots are copied there too, even when one failed
trap 'if [ -n "$keep" ]; then mkdir -p "$keep"; cp "$work"/out/*.png "$keep"/ 2>/dev/null || true; fi; rm -rf "$work"' EXIT
python3 tools/build_extension.py --platform linux-x64 --output-dir "$work/dist" \
  --blender-ext "$root/usr/share/blender/scripts/addons_core/bl_pkg/cli/blender_ext.py" >/dev/null
zip="$(basename "$(ls "$work"/dist/xray_projector-*-linux_x64.zip)")"
mkdir -p "$work/home" "$work/out"
home="HOME=$inside/home"
bash tools/real_blender.sh sh "export $home; blender -b -c extension install-file -r user_default -e $inside/dist/$zip" >/dev/null
bash tools/real_blender.sh sh "export $home; blender -b --python-exit-code 1 --python tools/docs_screenshots.py -- make $inside/out"
bash tools/real_blender.sh sh "export $home; timeout 300 xvfb-run -a -s '-screen 0 1100x900x24' blender $inside/out/walkthrough.blend \
  --python-exit-code 1 --python tools/docs_screenshots.py -- shoot $inside/out"
ls "$work"/out/ct_sweep.png >/dev/null  # the last shot: every one was taken
mkdir -p docs/figures/blender
for png in "$work"/out/*.png; do
  cp "$png" docs/figures/blender/
  echo "docs/figures/blender/$(basename "$png"): $(stat -c %s "$png") bytes"
done
