#!/usr/bin/env bash
# Create (or update) the project's virtual environment in .venv with every
# dependency pinned in requirements.txt, and install the package `xray_projector`
# (the folder xray_projector/) into it in editable mode (`pip install -e .`). Safe to run again; it does nothing that
# is already done.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
python="${PYTHON:-}"
if [ -z "$python" ]; then
  for candidate in python3.11 python3; do
    if command -v "$candidate" >/dev/null 2>&1; then python="$candidate"; break; fi
  done
fi
[ -n "$python" ] || { echo "setup: Python 3.11 is needed (python3.11 not found)" >&2; exit 1; }
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$python" --version)" >&2
  "$python" -m venv .venv
fi
stamp=.venv/.requirements.sha256
want="$(sha256sum requirements.txt | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing pinned requirements" >&2
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -r requirements.txt
  echo "$want" > "$stamp"
fi
site="$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
[ -L "$site/xray_projector" ] && rm "$site/xray_projector"  # the symlink of older checkouts
# -I: not from the current folder (which holds xray_projector/ itself), from the venv only.
if ! .venv/bin/python -I -c 'import xray_projector, pathlib, sys; sys.exit(pathlib.Path(xray_projector.__file__).parent != pathlib.Path("xray_projector").resolve())' 2>/dev/null; then
  echo "setup: installing xray_projector in editable mode" >&2
  # No build isolation, no dependencies: setuptools comes with the venv, the rest is pinned above.
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
fi
# The Blender extension bundles unmodified PyPI wheels; fetch the missing ones
# into the wheel cache (.whl/) once, so building the zip needs no network.
# --with-cpu-runtime: the PoCL wheel of the CPU zip too, so its tests find it (tests/test_addon_zip.py,
# tests/real_blender/test_opencl_fallback.py).
.venv/bin/python tools/build_extension.py --download-only --with-cpu-runtime >&2
