#!/usr/bin/env bash
# Real GIMP 3 for the plug-in's headless tests. Idempotent and fast when already done.
#
# - Debian 13 (trixie) or later: GIMP 3 comes straight from apt.
# - Debian 12 (bookworm) ships GIMP 2.10 only, so we build a minimal trixie chroot with
#   GIMP 3 inside, cached at $DHI_GIMP_CHROOT (default /var/cache/dhi/trixie-gimp).
#   The tests run gimp-console-3.0 in it through `unshare --mount` + chroot; the chroot
#   shares the network namespace, so the plug-in reaches a daemon on 127.0.0.1 outside.
#
# Set DHI_SKIP_GIMP=1 to skip (the slow GIMP test then skips with a message saying why).
set -euo pipefail

# python3-zmq lets the benchmark compare the plug-in's pyzmq and pure-ZMTP transports in GIMP.
PKGS=(gimp python3-gi gir1.2-gimp-3.0 python3-zmq)
CHROOT="${DHI_GIMP_CHROOT:-/var/cache/dhi/trixie-gimp}"
MIRROR="${DHI_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
STAMP="$CHROOT/.dhi-gimp-ready"

if [ "${DHI_SKIP_GIMP:-0}" = "1" ]; then
  echo "setup-gimp: skipped (DHI_SKIP_GIMP=1)"
  exit 0
fi

SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"

# Another apt run (a parallel setup script) may hold the locks: wait for it, bounded.
apt_install() {
  local i
  for i in 1 2 3 4 5 6 7 8 9 10; do
    if $SUDO apt-get -o DPkg::Lock::Timeout=120 update -qq &&
      DEBIAN_FRONTEND=noninteractive $SUDO apt-get -o DPkg::Lock::Timeout=120 install -y -qq \
        --no-install-recommends "$@" >/dev/null; then
      return 0
    fi
    echo "setup-gimp: apt busy or failed (try $i), retrying in 15 s" >&2
    sleep 15
  done
  echo "setup-gimp: could not install $*" >&2
  return 1
}

have() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }

major="$(cut -d. -f1 /etc/debian_version 2>/dev/null || echo 0)"
case "$major" in ''|*[!0-9]*) major=0 ;; esac # "trixie/sid" on testing counts as new

if [ "$major" -ge 13 ] || { [ "$major" -eq 0 ] && grep -qs 'trixie\|forky\|sid' /etc/debian_version; }; then
  missing=()
  for p in "${PKGS[@]}"; do have "$p" || missing+=("$p"); done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "setup-gimp: installing ${missing[*]}"
    apt_install "${missing[@]}"
  fi
  echo "setup-gimp: native $(gimp-console-3.0 --version 2>/dev/null | head -1)"
  exit 0
fi

# Run a shell command inside a chroot with /proc and /dev, in a private mount namespace
# (the mounts vanish with it, so nothing is left mounted whatever happens).
in_chroot() {
  local root="$1"; shift
  $SUDO unshare --mount --propagation private /bin/sh -ec '
    mount -t proc proc "$0/proc"
    mount --rbind /dev "$0/dev"
    exec chroot "$0" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin \
      DEBIAN_FRONTEND=noninteractive /bin/sh -ec "$1"
  ' "$root" "$*"
}

if [ -e "$STAMP" ] && [ -x "$CHROOT/usr/bin/gimp-console-3.0" ]; then
  missing=()
  for p in "${PKGS[@]}"; do
    $SUDO chroot "$CHROOT" dpkg-query -W -f='${Status}' "$p" 2>/dev/null |
      grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "setup-gimp: adding ${missing[*]} to the cached chroot"
    in_chroot "$CHROOT" "apt-get update -qq && apt-get install -y -qq --no-install-recommends ${missing[*]} && apt-get clean" \
      >>"$CHROOT.log" 2>&1 || { tail -n 20 "$CHROOT.log" >&2; exit 1; }
  fi
  echo "setup-gimp: cached chroot $CHROOT ($(cat "$STAMP"))"
  exit 0
fi

for tool in debootstrap unshare; do
  if ! command -v "$tool" >/dev/null; then
    pkg="$tool"; [ "$tool" = unshare ] && pkg=util-linux
    echo "setup-gimp: installing $pkg"
    apt_install "$pkg"
  fi
done

# Build next to the final place and rename at the end, so an interrupted build never
# looks finished. Mounts live in a private mount namespace and vanish with it.
WORK="$CHROOT.partial"
$SUDO rm -rf "$WORK"
$SUDO mkdir -p "$WORK"
t0=$(date +%s)
echo "setup-gimp: debootstrap trixie into $WORK (a few minutes, once)"
if ! $SUDO debootstrap --variant=minbase trixie "$WORK" "$MIRROR" >"$WORK.log" 2>&1; then
  tail -n 30 "$WORK.log" >&2
  echo "setup-gimp: debootstrap failed; the log is $WORK.log" >&2
  exit 1
fi
echo "setup-gimp: installing ${PKGS[*]} in the chroot"
# policy-rc.d stops package scripts from starting services inside the chroot.
printf '#!/bin/sh\nexit 101\n' | $SUDO tee "$WORK/usr/sbin/policy-rc.d" >/dev/null
$SUDO chmod +x "$WORK/usr/sbin/policy-rc.d"
if ! in_chroot "$WORK" "apt-get update -qq && apt-get install -y -qq --no-install-recommends ${PKGS[*]} && apt-get clean" \
  >>"$WORK.log" 2>&1; then
  tail -n 30 "$WORK.log" >&2
  echo "setup-gimp: installing GIMP in the chroot failed; the log is $WORK.log" >&2
  exit 1
fi
version="$($SUDO chroot "$WORK" /usr/bin/gimp-console-3.0 --version 2>/dev/null | head -1 || true)"
echo "${version:-GIMP 3} built $(date -u +%Y-%m-%dT%H:%M:%SZ)" | $SUDO tee "$WORK/.dhi-gimp-ready" >/dev/null
$SUDO rm -rf "$CHROOT"
$SUDO mv "$WORK" "$CHROOT"
$SUDO mv "$WORK.log" "$CHROOT.log"
echo "setup-gimp: chroot ready at $CHROOT in $(( $(date +%s) - t0 )) s: $(cat "$STAMP")"
