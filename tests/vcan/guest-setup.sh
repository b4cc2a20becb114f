# shellcheck shell=sh
# Sourced inside the vcan guest (tests/vcan/with-vcan) by tests/vcan/run-tests and
# tests/canopen/run before they start porter's processes there; does nothing on a host with vcan.
#
#   porter_guest_setup DIR
#
# - DIR gets a tmpfs of the guest's own: in the VM the host's /tmp is a virtiofs share, and the
#   iceoryx2 roots put there make every node file access (creation, the watchdog's node scan,
#   cleanup) a round trip to the host that stalls the stack;
# - the ksoftirqd threads go to SCHED_FIFO 95, above the stack, as systemd/porter-can-up sets
#   them on the robot PC: at SCHED_OTHER the stack's real-time processes starved them, and
#   vcan's frames stopped in both directions at start-up (~50 ms: TPDOs, RPDOs, heartbeats lost).
porter_guest_setup() {
    [ "${PORTER_IN_VM:-0}" = 1 ] || return 0
    mkdir -p "$1" && mount -t tmpfs -o mode=1777,nosuid,nodev porter-guest-tmp "$1" || return 1
    for p in $(pgrep "^ksoftirqd/"); do chrt -f -p 95 "$p" || return 1; done
}
