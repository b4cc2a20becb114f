#!/usr/bin/env python3
"""`porter-sim drives` on a real vcan against a minimal CANopen master on python's AF_CAN
socket, its frames packed by hand (no porter code). tests/canopen/run runs it (a step of
tests/run-all); by hand, where vcan0 exists:

    tests/vcan/with-vcan -- /usr/bin/python3 tests/canopen/smoke.py target/release/porter-sim

It checks: boot-ups, SDO upload/download, NMT start, TPDOs on SYNC, the CiA 402 walk by RPDO
with a wheel torque that spins the plant's wheel, a malformed frame counted, an injected EMCY
fault (drive in Fault), the heartbeat producer, `ip link set vcan0 down/up` ridden through,
SIGTERM → exit 0 with the summary line, and a missing interface → exit 1. The simulator runs
the shipped configuration with ideal sensors (rig.py), so the values are exact.
"""

import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time

IFACE = "vcan0"
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from rig import Checks, ideal_sensor_config, scratch_env  # noqa: E402

# The shipped configuration with ideal sensors: the checks below are exact.
CONFIG = ideal_sensor_config()
ENV = scratch_env()
FMT = "=IB3x8s"
LOG = []  # every frame received: (monotonic time, cob, data)


CHECK = Checks("smoke")
fail, ok = CHECK.fail, CHECK.ok


def open_sock():
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.bind((IFACE,))
    s.settimeout(0.5)
    return s


def send(s, cob, data=b""):
    s.send(struct.pack(FMT, cob, len(data), bytes(data).ljust(8, b"\0")))


def recv(s, until, want=None):
    """Frames until `until` (monotonic) or the first matching `want(cob, data)`."""
    got = []
    while time.monotonic() < until:
        try:
            raw = s.recv(16)
        except socket.timeout:
            continue
        cob, dlc, data = struct.unpack(FMT, raw)
        f = (cob & 0x7FF, data[:dlc])
        got.append(f)
        LOG.append((time.monotonic(), *f))
        if want and want(*f):
            return f, got
    return None, got


def sdo(s, node, cmd, index, sub, value=0):
    send(s, 0x600 + node, struct.pack("<BHBI", cmd, index, sub, value))
    f, _ = recv(s, time.monotonic() + 1.0, lambda c, d: c == 0x580 + node)
    if f is None:
        fail(f"no SDO response from node {node} for {index:#06x}:{sub}")
    return struct.unpack("<BHBI", f[1])


def sync_tpdos(s, timeout=1.0):
    send(s, 0x080)
    seen = {}
    end = time.monotonic() + timeout
    while time.monotonic() < end and len(seen) < 8:
        f, _ = recv(s, end, lambda c, d: (c & 0x780) in (0x180, 0x280))
        if f:
            seen[f[0]] = f[1]
    return seen


# How long a started simulator may take to send its boot-ups: in the instruction-count guest
# the process start reads its binary through the host share, and the guest's clock runs on
# while it waits (seen: more than 1.5 s of guest time on a cold page cache).
START_TIMEOUT_S = 20.0


def wait_bootups(s):
    """The four boot-ups of a simulator just started; returns the time of the first (its
    power-on, which the injection times count from)."""
    boots, first = set(), None
    end = time.monotonic() + START_TIMEOUT_S
    while len(boots) < 4:
        f, _ = recv(s, end, lambda c, d: 0x701 <= c <= 0x704 and d == b"\0")
        if f is None:
            fail(f"boot-ups after {START_TIMEOUT_S} s: {sorted(hex(c) for c in boots)}")
        first = first or LOG[-1][0]
        boots.add(f[0])
    return first


def main(exe):
    s = open_sock()
    sim = subprocess.Popen(
        [exe, "--config", CONFIG, "drives", "--iface", IFACE, "--duration", "8",
         "--inject", "4.0:wheel_right:emcy=0x2310", "--inject", "0.2:imu:heartbeat-stop"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(ENV, RUST_LOG="info"),
    )
    CHECK.sim = sim
    t0 = wait_bootups(s)
    recv(s, t0 + 1.5, lambda c, d: False)
    ok("boot-up of nodes 1..4")

    cmd, index, sub, value = sdo(s, 1, 0x40, 0x1000, 0)
    if (cmd, index, value) != (0x43, 0x1000, 0x00020192):
        fail(f"0x1000 upload: {cmd:#x} {index:#x} {value:#x}")
    cmd, index, sub, value = sdo(s, 3, 0x40, 0x6076, 0)
    if value != 20000:
        fail(f"posture rated torque {value}")
    ok("SDO upload 0x1000 = 0x00020192, posture 0x6076 = 20000 mN·m")
    for node in (1, 2):
        if sdo(s, node, 0x2F, 0x6060, 0, 10)[0] != 0x60:
            fail("0x6060 download")
    for node in (1, 2, 4):
        if sdo(s, node, 0x2B, 0x1017, 0, 100)[0] != 0x60:
            fail("0x1017 download")
    ok("SDO download 0x6060 = 10 (CST) on nodes 1, 2; 0x1017 = 100 ms on nodes 1, 2, 4")

    send(s, 0x000, [0x01, 0])
    tp = sync_tpdos(s)
    if sorted(tp) != [0x181, 0x182, 0x183, 0x184, 0x281, 0x282, 0x283, 0x284]:
        fail(f"TPDOs on SYNC: {[hex(c) for c in sorted(tp)]}")
    acc_z = struct.unpack("<3h", tp[0x284])[2] * 0.002
    if abs(acc_z - 9.81) > 0.002:
        fail(f"IMU accel z {acc_z}")
    ok(f"8 TPDOs answer a SYNC; IMU reads {acc_z:.3f} m/s² on z")

    # Walk drive 1 to Operation enabled with 0.5 N·m (50 ‰): RPDO then SYNC.
    for cw in (0x06, 0x07, 0x0F):
        send(s, 0x201, struct.pack("<Hh", cw, 50))
        tp = sync_tpdos(s)
    sw = struct.unpack("<Hh", tp[0x181])[0]
    if sw & 0x6F != 0x27:
        fail(f"statusword {sw:#06x}, not Operation enabled")
    ok(f"drive 1 Operation enabled (statusword {sw:#06x})")
    t_on = time.monotonic()
    for _ in range(100):
        send(s, 0x201, struct.pack("<Hh", 0x0F, 50))
        tp = sync_tpdos(s)
        time.sleep(0.005)
    elapsed = time.monotonic() - t_on
    pos, vel = struct.unpack("<ii", tp[0x281])
    vel = vel * 2 * math.pi / 65536
    want = 10 * (1 - math.exp(-elapsed))
    torque = struct.unpack("<Hh", tp[0x181])[1] * 0.01
    if not (0.5 * want < vel <= want * 1.05) or abs(torque - 0.5) > 1e-9:
        fail(f"wheel at {vel:.3f} rad/s after {elapsed:.2f} s (expected about {want:.3f}), torque {torque}")
    ok(f"0.5 N·m spun wheel 1 to {vel:.3f} rad/s in {elapsed:.2f} s (τ/b·(1−e^−t) = {want:.3f})")

    send(s, 0x601, [0x40, 0x00])  # SDO with DLC 2: malformed
    send(s, 0x000, [0x01])  # NMT with DLC 1: malformed
    # Heartbeats: nodes 1 and 2 at 100 ms, the IMU stopped by the injection at 0.2 s.
    _, frames = recv(s, time.monotonic() + 1.0, lambda c, d: False)
    hb1 = sum(1 for c, d in frames if c == 0x701)
    hb4 = sum(1 for c, d in frames if c == 0x704)
    if not (9 <= hb1 <= 11) or hb4 != 0:
        fail(f"heartbeats in 1 s: node 1 {hb1}, imu {hb4}")
    ok(f"heartbeat node 1: {hb1} in 1 s (0x1017 = 100 ms); imu: {hb4} (heartbeat-stop at 0.2 s)")

    # The EMCY fault injected at 4.0 s on drive 2 (maybe already read above).
    f = next(((c, d) for _, c, d in LOG if c == 0x082), None)
    if f is None:
        f, _ = recv(s, t0 + 6.0, lambda c, d: c == 0x082)
    if f is None or f[1][:3] != bytes([0x10, 0x23, 0x03]):
        fail(f"EMCY of drive 2: {f}")
    tp = sync_tpdos(s)
    sw = struct.unpack("<Hh", tp[0x182])[0]
    if sw & 0x4F != 0x08:
        fail(f"drive 2 statusword {sw:#06x}, not Fault")
    ok(f"injected emcy=0x2310: EMCY {f[1].hex()}, drive 2 statusword {sw:#06x} (Fault)")

    out, err = sim.communicate(timeout=10)
    if sim.returncode != 0:
        fail(f"exit {sim.returncode}: {err}")
    if "exit=duration" not in out or "malformed=2" not in out:
        fail(f"summary: {out!r}")
    if "injected fault" not in err or "role=wheel_right" not in err:
        fail(f"no injection logged: {err}")
    ok(f"--duration: exit 0, {out.strip()}")
    CHECK.sim = None
    s.close()

    # Interface down and up, then SIGTERM.
    sim = subprocess.Popen([exe, "--config", CONFIG, "drives", "--iface", IFACE], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env=dict(ENV, RUST_LOG="info"))
    CHECK.sim = sim
    s = open_sock()
    wait_bootups(s)
    s.close()
    subprocess.run(["ip", "link", "set", IFACE, "down"], check=True)
    time.sleep(0.5)
    subprocess.run(["ip", "link", "set", IFACE, "up"], check=True)
    time.sleep(1.5)
    s = open_sock()
    cmd, index, _, value = sdo(s, 4, 0x40, 0x1000, 0)
    ok(f"after down/up the simulator answers SDO again (IMU 0x1000 = {value:#x})")
    sim.send_signal(signal.SIGTERM)
    out, err = sim.communicate(timeout=10)
    if sim.returncode != 0 or "exit=SIGTERM" not in out:
        fail(f"SIGTERM: exit {sim.returncode}, {out!r}, {err}")
    if "bus_down=1" not in out or "reopened=1" not in out:
        fail(f"down/up not counted: {out!r}\n{err}")
    if err.count("WARN") < 2:
        fail(f"down/up not logged at WARN: {err}")
    ok(f"SIGTERM: exit 0, {out.strip()}")
    CHECK.sim = None

    r = subprocess.run([exe, "--config", CONFIG, "drives", "--iface", "vcan9", "--duration", "1"],
                       capture_output=True, text=True, env=ENV)
    if r.returncode != 1 or '"vcan9"' not in r.stderr:
        fail(f"missing iface: exit {r.returncode}: {r.stderr}")
    ok(f"missing interface: exit 1: {r.stderr.strip().splitlines()[-1]}")
    print("smoke: all checks passed", flush=True)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "target/release/porter-sim")
