#!/usr/bin/env bash
# setup-can.sh - bring up a CAN interface for wamctl on a Linux box (as root).
#
#   tools/setup-can.sh vcan0           a virtual bus for `wamctl emulate` + the CAN backend
#   tools/setup-can.sh can0            the WAM's bus: 1 Mbit/s, automatic restart after
#                                      bus-off (restart-ms 100), a deeper transmit queue
#   tools/setup-can.sh can0 500000     another bitrate (the WAM's pucks use 1000000)
#   tools/setup-can.sh --down vcan0    take it down again (a vcan is deleted)
#
# Then, for example:
#   wamctl emulate -i socketcan -c vcan0 --activate &
#   wamctl status --backend can -i socketcan -c vcan0
#
# vcan needs the kernel module `vcan` (CONFIG_CAN_VCAN); a real adapter needs its
# driver (peak_usb, peak_pci, esd_usb, ...) already loaded. If this kernel has no
# CAN at all (AF_CAN errno 97), run the vcan tests in a VM: tools/run-in-vcan-vm.sh.
set -euo pipefail

WAM_BITRATE=1000000
RESTART_MS=100
TXQUEUELEN=1000

usage() { sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-2}"; }
die() { printf 'setup-can: %s\n' "$*" >&2; exit 1; }

down=0
if [ "${1:-}" = "--down" ]; then down=1; shift; fi
[ $# -ge 1 ] && [ $# -le 2 ] || usage
iface=$1
bitrate=${2:-$WAM_BITRATE}
case $iface in -h|--help) usage 0;; esac
[[ $iface =~ ^[A-Za-z0-9_.-]{1,15}$ ]] || die "not an interface name: '$iface'"
[[ $bitrate =~ ^[0-9]+$ ]] && [ "$bitrate" -gt 0 ] && [ "$bitrate" -le 1000000 ] \
  || die "bitrate must be an integer in 1..1000000 bit/s (classic CAN), got '$bitrate'"
[ "$(id -u)" = 0 ] || die "needs root (try: sudo $0 $*)"
command -v ip >/dev/null || die "needs iproute2 ('ip')"

exists() { ip link show dev "$iface" >/dev/null 2>&1; }

if [ "$down" = 1 ]; then
  exists || { echo "setup-can: $iface does not exist"; exit 0; }
  ip link set dev "$iface" down
  case $iface in vcan*) ip link delete dev "$iface";; esac
  echo "setup-can: $iface down"
  exit 0
fi

case $iface in
  vcan*)
    modprobe vcan 2>/dev/null || [ -d /sys/module/vcan ] \
      || die "cannot load the vcan module: this kernel has no CAN (use tools/run-in-vcan-vm.sh)"
    exists || ip link add dev "$iface" type vcan
    ip link set dev "$iface" up
    ;;
  *)
    exists || die "no interface $iface: is the adapter plugged in and its driver loaded? (ip link)"
    # the bitrate can only be changed while the interface is down
    ip link set dev "$iface" down
    ip link set dev "$iface" type can bitrate "$bitrate" restart-ms "$RESTART_MS"
    ip link set dev "$iface" txqueuelen "$TXQUEUELEN"
    ip link set dev "$iface" up
    ;;
esac
ip -details link show dev "$iface"
case $iface in
  vcan*) echo "setup-can: $iface is up (virtual: no bitrate)";;
  *) echo "setup-can: $iface is up at $bitrate bit/s, restart-ms $RESTART_MS";;
esac
