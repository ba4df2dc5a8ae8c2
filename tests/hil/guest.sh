#!/usr/bin/env bash
# Build (or reuse) a small Linux guest with vcan, for the hardware-in-the-loop
# tests: this machine's kernel has no CAN (docs/environment.md), so the scenarios
# run inside qemu. Prints the folder holding `vmlinux` and `modules/`.
#
# Needs (apt, --no-install-recommends): qemu-system-x86 busybox-static
# can-utils cpio kmod xz-utils; `--install` installs them. The kernel is
# Debian's current linux-image-amd64, downloaded with `apt-get download` and
# unpacked (never installed). Cached in $STATEDRIVE_CACHE/hil-guest.
set -euo pipefail
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
out=$cache/hil-guest
need=(qemu-system-x86_64 busybox cpio modinfo xz candump)
missing=()
for t in "${need[@]}"; do command -v "$t" >/dev/null 2>&1 || missing+=("$t"); done
if [ "${#missing[@]}" -gt 0 ]; then
  if [ "${1:-}" = "--install" ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      qemu-system-x86 busybox-static can-utils cpio kmod xz-utils >&2
  else
    echo "hil: missing ${missing[*]}: run tests/hil/run.sh --install, or guest.sh --install (apt: qemu-system-x86 busybox-static can-utils cpio kmod xz-utils)" >&2
    exit 1
  fi
fi
# The modules the guest loads (with what they depend on): CAN, and vivid,
# the kernel's virtual camera, for the V4L2 scenario. The cache is keyed
# on this list.
modules="can can-raw can-dev vcan vivid"
if [ -f "$out/.complete" ] && [ "$(cat "$out/.complete")" = "$modules" ]; then echo "$out"; exit 0; fi
rm -rf "$out"; mkdir -p "$out/deb"
cd "$out/deb"
pkg=$(apt-cache depends linux-image-amd64 | awk '/Depends: linux-image-[0-9]/ {print $2; exit}')
[ -n "$pkg" ] || { echo "hil: cannot find the kernel package behind linux-image-amd64 (apt-get update?)" >&2; exit 1; }
apt-get download "$pkg" >&2
dpkg -x ./*.deb root
kver=$(ls root/lib/modules | head -1)
vmlinuz=$(ls root/boot/vmlinuz-*)
# The uncompressed vmlinux (PVH boot): the xz stream inside the bzImage.
off=$(LC_ALL=C grep -obUaP '\xfd\x37\x7a\x58\x5a\x00' "$vmlinuz" | head -1 | cut -d: -f1)
tail -c +$((off + 1)) "$vmlinuz" | xz -dc --single-stream > "$out/vmlinux" 2>/dev/null || true
[ -s "$out/vmlinux" ] || { echo "hil: could not extract vmlinux from $vmlinuz" >&2; exit 1; }
# The modules and their dependencies, in load order.
mkdir -p "$out/modules"
moddir=root/lib/modules/$kver
order=()
add() {
  local name=$1 path dep
  for m in "${order[@]:-}"; do [ "$m" = "$name" ] && return; done
  path=$(find "$moddir" -name "$name.ko*" | head -1)
  [ -n "$path" ] || { echo "hil: module $name not in $pkg" >&2; exit 1; }
  for dep in $(modinfo -F depends "$path" | tr ',' ' '); do add "$dep"; done
  case "$path" in *.xz) xz -dc "$path" > "$out/modules/$name.ko" ;; *.zst) zstd -dcq "$path" > "$out/modules/$name.ko" ;; *) cp "$path" "$out/modules/$name.ko" ;; esac
  order+=("$name")
}
for m in $modules; do add "$m"; done
printf '%s\n' "${order[@]}" > "$out/modules/order"
echo "$kver" > "$out/kernel-version"
rm -rf "$out/deb"
echo "$modules" > "$out/.complete"
echo "$out"
