#!/usr/bin/env bash
# A real Blender binary for tests: Debian 13 "trixie"'s Blender 4.3.2 (Python 3.13, numpy 2,
# PoCL 6.0) in a debootstrap root, run headless in a chroot.
#
#   tools/real_blender.sh setup            build the root once (about 85 s and 390 MB of packages)
#   tools/real_blender.sh run [ARGS...]    run `blender ARGS...` in the root (cwd /repo = this checkout)
#   tools/real_blender.sh sh COMMAND       run a shell command in the root
#   tools/real_blender.sh test [PYTEST ARGS...]   the real-Blender tests (tests/real_blender/, or the files named)
#
# The root lives outside the checkout (XRAY_REAL_BLENDER_ROOT, default
# /var/cache/xray-projector/trixie-blender) so that clean clones on one machine share it.
# Every run happens in a private mount namespace (unshare): /proc, /sys, /dev, /dev/pts and
# the checkout are bind-mounted only for that process and vanish with it, so no bind mount
# ever outlives a run and deleting the root can never reach the host's /dev.
# Needs root, debootstrap and Debian's archive; without them it fails loudly.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
root="${XRAY_REAL_BLENDER_ROOT:-/var/cache/xray-projector/trixie-blender}"
mirror="${XRAY_REAL_BLENDER_MIRROR:-http://deb.debian.org/debian}"
# xvfb, xauth and mesa's software OpenGL (llvmpipe) run Blender's GUI for the viewport test
# (tests/real_blender/test_viewport_gui.py); x11-apps gives it xwd, the screen grab.
packages="blender python3-numpy pocl-opencl-icd ocl-icd-libopencl1 xvfb xauth libgl1-mesa-dri libegl-mesa0 x11-apps"
stamp="$root/.xray-projector-ready"

die() { echo "real_blender: $*" >&2; exit 1; }

setup() {
  [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$packages" ] && return 0
  [ "$(id -u)" = 0 ] || die "building the Debian root needs root (chroot, debootstrap)"
  if ! command -v debootstrap >/dev/null 2>&1; then
    echo "real_blender: installing debootstrap" >&2
    (apt-get update -qq && apt-get install -y -qq debootstrap) >&2 || die "could not install debootstrap"
  fi
  if [ ! -x "$root/usr/bin/apt-get" ]; then
    [ -e "$root" ] && { findmnt -rn -o TARGET | grep -q "^$root" && die "$root has mounts; unmount them first"; \
                        rm -rf --one-file-system "$root"; }
    mkdir -p "$(dirname "$root")"
    echo "real_blender: debootstrap trixie into $root" >&2
    debootstrap --variant=minbase trixie "$root.partial" "$mirror" >&2 || die "debootstrap of trixie failed"
    mv "$root.partial" "$root"
  fi
  ln -sfn /proc/self/mounts "$root/etc/mtab"
  echo "real_blender: installing $packages" >&2
  in_root sh -c "apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $packages" >&2 \
    || die "installing $packages in the root failed"
  in_root blender --version >/dev/null 2>&1 || die "blender does not start in $root"
  echo "$packages" > "$stamp"
}

# in_root CMD...: run CMD inside the root, with the checkout at /repo, in a private mount namespace.
in_root() {
  [ "$(id -u)" = 0 ] || die "the chroot needs root"
  mkdir -p "$root/repo"
  # resolv.conf lets apt inside the root reach the archive during setup.
  cp -L /etc/resolv.conf "$root/etc/resolv.conf" 2>/dev/null || true
  unshare --mount --propagation private -- /bin/bash -c '
    set -e
    r="$1"; repo="$2"; shift 2
    mount --rbind /proc "$r/proc"; mount --rbind /sys "$r/sys"
    mount --rbind /dev "$r/dev"; mount --bind "$repo" "$r/repo"
    exec chroot "$r" /usr/bin/env -i HOME=/root PATH=/usr/bin:/bin:/usr/sbin:/sbin LANG=C.UTF-8 \
      ${XRAY_PROJECTOR_DEVICE:+XRAY_PROJECTOR_DEVICE=$XRAY_PROJECTOR_DEVICE} \
      /bin/sh -c "cd /repo && exec \"\$@\"" sh "$@"' bash "$root" "$repo" "$@"
}

cmd="${1:-}"; [ $# -gt 0 ] && shift
case "$cmd" in
  setup) setup; echo "$root" ;;
  run) setup; in_root blender "$@" ;;
  sh) setup; in_root /bin/sh -c "$*" ;;
  root) echo "$root" ;;
  test)
    setup
    cd "$repo"
    # the whole folder unless the arguments name test files or nodes themselves
    targets=(tests/real_blender)
    for arg in "$@"; do if [ -e "${arg%%::*}" ]; then targets=(); fi; done
    XRAY_REAL_BLENDER=1 exec .venv/bin/python -m pytest -q -p no:cacheprovider "${targets[@]}" "$@" ;;
  *) echo "usage: tools/real_blender.sh setup|run ARGS|sh COMMAND|root|test [PYTEST ARGS]" >&2; exit 2 ;;
esac
