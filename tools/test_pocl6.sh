#!/usr/bin/env bash
# The engine tests on a spec-strict OpenCL runtime: Debian 13's PoCL 6.0 (it rejects what
# PoCL 3.0 lets pass, such as zero-byte transfers), with Debian's Python 3.13 and numpy 2,
# in the trixie root of tools/real_blender.sh (built there on first use).
#
#   tools/test_pocl6.sh [PYTEST ARGS...]     (every engine test module unless test paths are given)
#
# Installs inside the root only, nothing on this machine: Debian's pytest, scipy, hypothesis,
# xraylib and pip (apt, so the root's Python stays as Debian maintains it), and the project's
# pinned pyopencl and OpenEXR with their dependencies from the wheel cache .whl/ (filled by
# tools/setup_env.sh) into their own folder, /opt/xray-projector-pocl6 in the root
# (pip --target, put on PYTHONPATH only for these runs). Tests that need Blender (bpy) are
# left out by module; optional packages the root lacks (dask, itk-rtk, spekpy) skip with
# their own importorskip reasons.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
site=/opt/xray-projector-pocl6/site
apt_packages="python3-pytest python3-scipy python3-hypothesis python3-xraylib python3-pip"

die() { echo "test_pocl6: $*" >&2; exit 1; }

# The pinned wheels for CPython 3.13 on Linux x86-64, from requirements.txt's versions.
wheels=()
for name in pyopencl pytools platformdirs typing_extensions siphash24 OpenEXR; do
  version="$(sed -n "s/^$name==//p" requirements.txt)"
  [ -n "$version" ] || die "$name is not pinned in requirements.txt"
  file="$(cd .whl 2>/dev/null && ls -1 | grep -iE "^${name}-${version}-(py3-none-any|cp313-cp313-manylinux.*x86_64)\.whl$" | head -n1 || true)"
  [ -n "$file" ] || die "no wheel of $name $version for cp313 in .whl/ (run bash tools/setup_env.sh)"
  wheels+=(".whl/$file")
done
stamp="${wheels[*]}"

bash tools/real_blender.sh setup >/dev/null
bash tools/real_blender.sh sh "
set -e
if ! dpkg -s $apt_packages >/dev/null 2>&1; then
  echo 'test_pocl6: installing $apt_packages in the root' >&2
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y -qq --no-install-recommends $apt_packages >/dev/null 2>&1 \
    || { apt-get update -qq && apt-get install -y -qq --no-install-recommends $apt_packages >/dev/null; }
fi
if [ \"\$(cat $site/.stamp 2>/dev/null)\" != '$stamp' ]; then
  echo 'test_pocl6: installing the pinned wheels into $site in the root' >&2
  rm -rf $site.new
  python3 -m pip install --quiet --no-index --no-deps --disable-pip-version-check --root-user-action=ignore \
    --target $site.new ${wheels[*]}
  rm -rf $site && mv $site.new $site
  echo '$stamp' > $site/.stamp
fi
ln -sfn /repo/xray_projector $site/xray_projector
" || die "installing the test dependencies in the root failed"

# Every engine module unless test paths are given; the Blender ones are always left out.
selection=(tests)
for a in "$@"; do case "$a" in tests*) selection=() ;; esac; done
set -- "${selection[@]}" --ignore-glob='tests/test_addon*.py' --ignore=tests/test_nurbs_blender.py \
  --ignore=tests/real_blender "$@"
args=""
for a in "$@"; do args="$args '${a//\'/\'\\\'\'}'"; done
# The root has one OpenCL platform, Debian's PoCL; the check below fails loudly otherwise.
exec bash tools/real_blender.sh sh "
export PYTHONPATH=$site PYTHONDONTWRITEBYTECODE=1 XRAY_PROJECTOR_DEVICE='Portable Computing Language'
export XRAY_PROJECTOR_CACHE_DIR=/tmp/xray-projector-pocl6-cache
python3 -c 'import sys, numpy, pyopencl as cl
from xray_projector.compute.opencl.device import choose_device
d = choose_device()
print(\"test_pocl6:\", d.platform.version, \"|\", d.name.strip(), \"| Python\", sys.version.split()[0], \"| numpy\", numpy.__version__)
sys.exit(0 if \"PoCL 6\" in d.platform.version else \"test_pocl6: the device is not PoCL 6\")'
exec python3 -m pytest -q -p no:cacheprovider $args
"
