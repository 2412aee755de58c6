#!/usr/bin/env bash
# The add-on API tests with the bpy modules of other Blender versions than .venv's:
# every version in tools/bpy_versions.txt except requirements.txt's bpy pin (tools/test.sh
# runs that one).
#
#   bash tools/bpy_matrix.sh                  the versions of tools/bpy_versions.txt
#   bash tools/bpy_matrix.sh 4.2.13 5.0.1     these versions only
#
# Each version gets its own virtualenv, $XRAY_BPY_CACHE/bpy-VERSION (default
# /var/cache/xray-projector/bpy-VERSION: outside the checkout, so clean clones on one
# machine share it), made with Python 3.11 ($PYTHON) from bpy==VERSION and the rest of
# requirements.txt, numpy and all at their pins. It is built once (a bpy wheel is 370 to
# 520 MB) and reused while requirements.txt says the same; a stamp written last marks a
# finished one. The tests run on PoCL like tools/test.sh, after the wheel cache (.whl/) is
# filled, so the installed-zip test installs the bundled wheels with that Blender's own
# extension code. Exits non-zero if a virtualenv cannot be built or a test fails; the
# summary at the end says which version and how long each took.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
cache="${XRAY_BPY_CACHE:-/var/cache/xray-projector}"
python="${PYTHON:-python3.11}"
tests=(tests/test_addon.py tests/test_addon_imaging.py tests/test_addon_zip.py
       tests/test_addon_manifest.py tests/test_nurbs_blender.py tests/test_addon_placement.py
       tests/test_addon_materials.py tests/test_addon_shapes.py tests/test_addon_presets.py)

die() { echo "bpy_matrix: $*" >&2; exit 1; }

venv_pin="$(sed -n 's/^bpy==//p' requirements.txt)"
[ -n "$venv_pin" ] || die "requirements.txt pins no bpy (bpy==VERSION)"
if [ $# -gt 0 ]; then
  versions=("$@")
else
  mapfile -t versions < <(sed -e 's/#.*//' -e 's/[[:space:]]//g' tools/bpy_versions.txt | grep -v '^$')
fi
[ "${#versions[@]}" -gt 0 ] || die "no bpy versions (tools/bpy_versions.txt is empty)"
command -v "$python" >/dev/null 2>&1 || die "$python not found (set PYTHON to a Python 3.11)"
mkdir -p "$cache" || die "cannot create the cache folder $cache (set XRAY_BPY_CACHE)"
others="$(grep -v -i '^bpy==' requirements.txt)"
others_hash="$(printf '%s\n' "$others" | sha256sum | cut -d' ' -f1)"

# make_venv VERSION DIR: reuse DIR if its stamp matches, else build it from scratch.
make_venv() {
  local version="$1" dir="$2" want="bpy==$1 requirements:$others_hash" got
  if [ -x "$dir/bin/python" ] && [ "$(cat "$dir/.xray-bpy-matrix" 2>/dev/null)" = "$want" ]; then
    echo "bpy_matrix: reusing $dir"
    return 0
  fi
  echo "bpy_matrix: building $dir (bpy==$version, $("$python" --version 2>&1))"
  rm -rf --one-file-system "$dir"
  "$python" -m venv "$dir" || return 1
  printf '%s\n' "bpy==$version" "$others" > "$dir/requirements.txt"
  "$dir/bin/python" -m pip install --quiet --disable-pip-version-check --no-input \
    -r "$dir/requirements.txt" || return 1
  got="$("$dir/bin/python" -c 'import bpy; print(".".join(map(str, bpy.app.version)))' 2>/dev/null | tail -n 1)" \
    || { echo "bpy_matrix: bpy $version does not import in $dir" >&2; return 1; }
  [ "$got" = "$version" ] || { echo "bpy_matrix: $dir has Blender $got, not $version" >&2; return 1; }
  echo "$want" > "$dir/.xray-bpy-matrix"
}

link_dir="$(mktemp -d)"
trap 'rm -f "$link_dir/xray_projector"; rmdir "$link_dir"' EXIT
ln -s "$root" "$link_dir/xray_projector"  # `import xray_projector` is this checkout

summary=()
failed=0
for version in "${versions[@]}"; do
  [[ "$version" =~ ^[0-9]+\.[0-9]+\.[0-9]+$ ]] || die "not a bpy version: '$version'"
  if [ "$version" = "$venv_pin" ]; then
    echo "bpy_matrix: skipping bpy $version: it is .venv's (tools/test.sh tests it)"
    continue
  fi
  dir="$cache/bpy-$version"
  start=$SECONDS
  status=passed
  exec {lock}>"$cache/bpy-$version.lock"
  flock "$lock"  # one builder per version on this machine
  if ! make_venv "$version" "$dir"; then
    status="FAILED: the virtualenv could not be built"
  fi
  flock -u "$lock"
  exec {lock}>&-
  built=$((SECONDS - start))
  if [ "$status" = passed ]; then
    echo "bpy_matrix: bpy $version: ${tests[*]}"
    if ! "$dir/bin/python" tools/build_extension.py --download-only >&2; then
      status="FAILED: the wheel cache could not be filled"
    elif ! PYTHONPATH="$link_dir${PYTHONPATH:+:$PYTHONPATH}" \
        "$dir/bin/python" -m pytest -q -p no:cacheprovider "${tests[@]}"; then
      status="FAILED: tests"
    fi
  fi
  [ "$status" = passed ] || failed=1
  summary+=("bpy $version: $status (venv ${built}s, tests $((SECONDS - start - built))s)")
done

echo "bpy_matrix: summary"
for line in "${summary[@]}"; do echo "  $line"; done
[ "${#summary[@]}" -gt 0 ] || echo "  (nothing run: every version given is .venv's)"
exit "$failed"
