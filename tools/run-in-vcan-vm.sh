#!/usr/bin/env bash
# run-in-vcan-vm.sh - run one command inside a throw-away QEMU VM whose kernel
# (Debian's stock linux-image-amd64) has SocketCAN + vcan, for hosts whose own
# kernel has no CONFIG_CAN.  wamctl uses it for the tests marked `vcan`
# (tests/test_can_vcan.py): the CAN backend and `wamctl emulate` in separate
# processes over a real vcan0.  The guest sees this machine's whole filesystem
# (root read-only over 9p, the current directory read-write), so the project's
# own venv / Python is used as is.  Built on virtme-ng (PyPI) + Debian packages.
#
# Usage:  tools/run-in-vcan-vm.sh [CMD [ARG...]]
#         default CMD: ${PYTHON:-python3} -m pytest -m vcan tests/test_can_vcan.py -q
#         Run it from the project root, as root (QEMU's TCG needs no KVM, the
#         apt steps need root).  CMD runs there, as root, with this shell's
#         exported environment, after vcan0..vcanN-1 are up, e.g.
#           PYTHONPATH=$PWD tools/run-in-vcan-vm.sh .venv/bin/python -m pytest -m vcan -q
# Exit:   CMD's own exit status; 125 when the VM could not be set up or never
#         reported one (boot failure, timeout).
# Cost:   first use installs qemu-system-x86, busybox-static, kmod, udev via apt
#         (if missing), downloads the kernel package and virtme-ng (~1 min);
#         then ~12 s to boot; Python runs 15-30x slower in the guest (software
#         emulation), so keep the in-VM tests functional, not timed.
#
# Knobs (environment):
#   VCAN_VM_CACHE    cache dir for kernel + virtme-ng venv
#                    (default ${XDG_CACHE_HOME:-$HOME/.cache}/vcan-vm)
#   VCAN_VM_IFACES   how many vcan interfaces to create (default 1 -> vcan0)
#   VCAN_VM_MEM      guest RAM (default 1G)
#   VCAN_VM_CPUS     guest vCPUs (default 2)
#   VCAN_VM_ACCEL    tcg | kvm | auto (default auto = kvm only if the CPU shows
#                    vmx/svm and the host KVM is not PVM; else TCG emulation)
#   VCAN_VM_TIMEOUT  seconds before the VM is killed (default 1200)
#   VCAN_VM_RW       extra host dirs to make read-write in the guest (space sep.)
#   VCAN_VM_KERNEL_DEB  use this linux-image-*.deb instead of apt-get download
#   VCAN_VM_NO_APT=1 never call apt-get (host packages must already be there)
#   VCAN_VM_VERBOSE=1  show the guest's boot console (kernel + init messages)
set -uo pipefail

VNG_VERSION=1.42
CACHE=${VCAN_VM_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/vcan-vm}
IFACES=${VCAN_VM_IFACES:-1}
MEM=${VCAN_VM_MEM:-1G}
CPUS=${VCAN_VM_CPUS:-2}
ACCEL=${VCAN_VM_ACCEL:-auto}
TIMEOUT=${VCAN_VM_TIMEOUT:-1200}

log() { printf 'run-in-vcan-vm: %s\n' "$*" >&2; }
die() { log "ERROR: $*"; exit 125; }

[ $# -gt 0 ] || set -- "${PYTHON:-python3}" -m pytest -m vcan tests/test_can_vcan.py -q

# ---- 1. host packages (Debian) -----------------------------------------
# qemu-system-x86: the emulator; busybox-static: virtme-ng's initramfs;
# kmod: depmod here, modprobe in the guest; udev: creates the guest's
# /dev/virtio-ports/* links that carry stdout/stderr/exit code to the host.
need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
[ -x /bin/busybox ] || command -v busybox >/dev/null || need+=(busybox-static)
command -v depmod >/dev/null || [ -x /sbin/depmod ] || need+=(kmod)
[ -x /lib/systemd/systemd-udevd ] || [ -x /usr/lib/systemd/systemd-udevd ] || need+=(udev)
command -v ip >/dev/null || [ -x /sbin/ip ] || need+=(iproute2)
command -v file >/dev/null || need+=(file)
if [ ${#need[@]} -gt 0 ]; then
  [ "${VCAN_VM_NO_APT:-0}" = 1 ] && die "missing host packages: ${need[*]}"
  log "installing ${need[*]} (apt)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >&2 || die "apt-get update failed"
  apt-get install -y -qq --no-install-recommends "${need[@]}" >&2 \
    || die "apt-get install ${need[*]} failed"
fi
export PATH="$PATH:/usr/sbin:/sbin"

# ---- 2. kernel: Debian's generic image (the -cloud flavour has no CAN) ---
# Only vmlinuz + the 24 modules needed are kept (a trimmed module tree also
# keeps the guest's udev from loading dozens of modules: ~15 s saved).
mkdir -p "$CACHE" || die "cannot create $CACHE"
if [ -n "${VCAN_VM_KERNEL_DEB:-}" ]; then
  KDEB=$(readlink -f "$VCAN_VM_KERNEL_DEB")
  KPKG=$(dpkg-deb -f "$KDEB" Package)
else
  kpkg() { apt-cache depends linux-image-amd64 2>/dev/null \
             | awk '$1 == "Depends:" && $2 ~ /^linux-image-[0-9]/ {print $2; exit}'; }
  KPKG=$(kpkg)
  if [ -z "$KPKG" ] && [ "${VCAN_VM_NO_APT:-0}" != 1 ]; then
    apt-get update -qq >&2; KPKG=$(kpkg)
  fi
  if [ -z "$KPKG" ]; then   # offline: fall back to the newest cached kernel
    KPKG=$(ls -d "$CACHE"/linux-image-*/.ok 2>/dev/null | sort -V | tail -1 \
             | sed 's#.*/\(linux-image-[^/]*\)/.ok#\1#')
  fi
  [ -n "$KPKG" ] || die "cannot resolve linux-image-amd64 (apt lists missing?)"
fi
KVER=${KPKG#linux-image-}
KROOT=$CACHE/$KPKG
KIMG=$KROOT/boot/vmlinuz-$KVER
if [ ! -e "$KROOT/.ok" ]; then
  log "preparing kernel $KVER in $KROOT"
  tmp=$(mktemp -d "$CACHE/.k.XXXXXX") || die "mktemp failed"
  if [ -z "${KDEB:-}" ]; then
    [ "${VCAN_VM_NO_APT:-0}" = 1 ] && die "no cached kernel and VCAN_VM_NO_APT=1"
    if ! (cd "$tmp" && apt-get download -q -o APT::Sandbox::User=root "$KPKG" >&2); then
      # stale apt lists name an ABI the mirror no longer has: refresh, re-resolve
      apt-get update -qq >&2; NEW=$(kpkg)
      [ -n "$NEW" ] && [ "$NEW" != "$KPKG" ] && { rm -rf "$tmp"; log "kernel is now $NEW, re-run"; exec bash "$0" "$@"; }
      (cd "$tmp" && apt-get download -q -o APT::Sandbox::User=root "$KPKG" >&2) \
        || die "apt-get download $KPKG failed"
    fi
    KDEB=$(ls "$tmp"/"$KPKG"_*.deb)
  fi
  mkdir -p "$tmp/x" && dpkg-deb -x "$KDEB" "$tmp/x" || die "dpkg-deb -x failed"
  M=$tmp/x/lib/modules/$KVER
  [ -e "$M/kernel/drivers/net/can/vcan.ko" ] || die "$KPKG has no vcan.ko"
  rm -rf "$KROOT"; mkdir -p "$KROOT/boot" "$KROOT/lib/modules/$KVER"
  cp "$tmp/x/boot/vmlinuz-$KVER" "$tmp/x/boot/config-$KVER" "$KROOT/boot/"
  cp "$M"/modules.builtin "$M"/modules.builtin.modinfo "$M"/modules.order \
     "$KROOT/lib/modules/$KVER/"
  depmod -b "$tmp/x" "$KVER" || die "depmod failed"
  for m in 9p 9pnet_virtio virtio_pci virtio_mmio virtio_console virtiofs overlay \
           vcan vxcan can-raw can-bcm can-gw can-isotp can-j1939; do
    modprobe -d "$tmp/x" -S "$KVER" --show-depends "$m" 2>/dev/null \
      | awk '$1 == "insmod" {print $2}'
  done | sort -u | while read -r ko; do
    rel=${ko#"$tmp"/x/}; mkdir -p "$KROOT/$(dirname "$rel")"; cp "$ko" "$KROOT/$rel"
  done
  depmod -b "$KROOT" "$KVER" || die "depmod (trimmed) failed"
  modprobe -d "$KROOT" -S "$KVER" --show-depends vcan >/dev/null || die "trimmed tree lacks vcan"
  rm -rf "$tmp"; touch "$KROOT/.ok"
fi

# ---- 3. virtme-ng (PyPI) in its own venv ----------------------------------
VENV=$CACHE/virtme-ng-$VNG_VERSION
if [ ! -x "$VENV/bin/vng" ]; then
  log "installing virtme-ng $VNG_VERSION into $VENV"
  rm -rf "$VENV"
  # prefer a python whose venv module works (Debian's needs python3-venv)
  for py in python3 /usr/bin/python3; do
    "$py" -m venv "$VENV" >/dev/null 2>&1 && break; rm -rf "$VENV"
  done
  [ -x "$VENV/bin/pip" ] || die "cannot create a venv (apt-get install python3-venv?)"
  "$VENV/bin/pip" install -q "virtme-ng==$VNG_VERSION" >&2 || die "pip install virtme-ng failed"
fi
# Speed-up (~30% under TCG): mount the guest's read-only root 9p share with
# cache=loose, so Python's many stat()/open() calls don't all go to the host.
# Guarded: a virtme-ng whose initramfs text differs is left as it is.
f=$("$VENV/bin/python" -c 'import virtme.mkinitramfs as m; print(m.__file__)' 2>/dev/null)
if [ -n "$f" ] && grep -q 'msize=524288 /dev/root' "$f"; then
  sed -i 's|msize=524288 /dev/root|msize=524288,cache=loose /dev/root|' "$f"
fi

# ---- 4. guest script -------------------------------------------------------
RUN=$(mktemp -d "${TMPDIR:-/tmp}/vcan-vm.XXXXXX") || die "mktemp failed"
trap 'rm -rf "$RUN"' EXIT
{
  echo '#!/bin/bash'
  # the guest starts with a clean environment: replay this shell's exports
  # (TMPDIR -> the guest's writable /tmp: the rest of / is read-only there)
  for v in $(compgen -e); do
    case $v in PWD|OLDPWD|SHLVL|HOSTNAME|_|TMPDIR|DISPLAY|XDG_RUNTIME_DIR|SSH_*|\
               BASH*|SHELLOPTS|UID|EUID|PPID) continue;; esac
    printf 'export %s=%q\n' "$v" "${!v}"
  done
  echo 'export PATH="$PATH:/usr/sbin:/sbin" TMPDIR=/tmp'
  printf 'cd %q || exit 125\n' "$PWD"
  echo 'modprobe -a vcan can-raw can-bcm can-gw can-isotp can-j1939 vxcan || exit 125'
  printf 'for i in $(seq 0 %d); do ip link add dev vcan$i type vcan && ip link set up vcan$i || exit 125; done\n' "$((IFACES - 1))"
  printf '%q ' "$@"; echo
  echo 'rc=$?'
  printf 'echo $rc > %q/rc\n' "$RUN"
  echo 'exit $rc'
} > "$RUN/guest.sh"

# ---- 5. accelerator ----------------------------------------------------------
if [ "$ACCEL" = auto ]; then
  ACCEL=tcg
  if [ -r /dev/kvm ] && [ -w /dev/kvm ] && [ ! -d /sys/module/kvm_pvm ] \
     && grep -qwE 'vmx|svm' /proc/cpuinfo; then ACCEL=kvm; fi
fi
accel_opts=()
[ "$ACCEL" = kvm ] || accel_opts=(--disable-kvm)

rw_opts=(--rwdir="$PWD" --rwdir="$RUN")
for d in ${VCAN_VM_RW:-}; do rw_opts+=(--rwdir="$(readlink -f "$d")"); done
verb=(); [ "${VCAN_VM_VERBOSE:-0}" = 1 ] && verb=(--verbose)

# ---- 6. boot, run, power off --------------------------------------------------
# QEMU reopens /proc/self/fd/1 and /2 with O_TRUNC: if stdout/stderr are plain
# files (CI logs) they get truncated and overwritten, so hand it pipes instead.
log "booting $KVER ($ACCEL, $CPUS vCPU, $MEM) for: $*"
t0=$(date +%s)
exec 4> >(cat); p4=$!
exec 5> >(cat >&2); p5=$!
PATH="$VENV/bin:$PATH" timeout -k 10 "$TIMEOUT" \
  vng --run "$KIMG" "${accel_opts[@]}" --force-9p --memory "$MEM" --cpus "$CPUS" \
      "${rw_opts[@]}" "${verb[@]}" --exec "bash $RUN/guest.sh" \
  < /dev/null >&4 2>&5
vng_rc=$?
exec 4>&- 5>&-
wait "$p4" "$p5" 2>/dev/null   # let the pipes drain
if [ -s "$RUN/rc" ]; then rc=$(cat "$RUN/rc"); else
  rc=125; log "the VM reported no exit status (vng exit $vng_rc; VCAN_VM_VERBOSE=1 shows the boot log)"
fi
log "done in $(( $(date +%s) - t0 )) s, exit status $rc"
exit "$rc"
