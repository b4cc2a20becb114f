#!/usr/bin/env python3
"""canio against drives that are not porter's: the independent CiA 402 drives and IMU of
tests/canopen/emulator.py (python-canopen, hand-written EDS files with another vendor's factory
PDO mapping) on vcan0, with canio's real binary as the master and tests/e2e's drive_commander
standing in for control and the watchdog (it publishes the actuator commands and the safety
state, and prints porter/drive_status).

    tests/canopen/canio_vs_emulator.py PORTER_CANIO DRIVE_COMMANDER [ARTIFACTS_DIR]

ARTIFACTS_DIR (tests/canopen/run: target/e2e-artifacts/canio-vs-emulator) receives, when the
script ends, canio's logs and the emulator's event log (events.jsonl: every SDO request, NMT
command, state change, PDO configuration); while it runs they stay in a temporary directory of
the guest (writing to the host's shared filesystem stalls the instruction-count guest's clock).

Python in the emulated guest is slow: the SYNC runs at 50 Hz instead of the shipped 500 Hz, and
the deadlines that scale with it are set here (CONFIG below); everything else is the shipped
config/porter.toml. What the independent side sees is asserted (`canio-vs-emulator: ok: ...`;
the first failure prints `FAIL`, canio's log, and exits 1):

  1. `can.configure = "verify"`: canio refuses every node, naming the first object of the
     factory mapping that differs (drives 0x1a00:02, the IMU 0x1a00:01) with both values, and
     writes no PDO parameter;
  2. `"write"`, each node's EDS named in its [can.*] (canio checks its boot against it): every
     SDO request canio sends is well-formed (8 bytes, the command byte's size bits equal to the
     object's length in the EDS, reserved bits 0, segment toggles alternating) and the
     sequence is the documented one (candump_vs_dbc.boot_sdos, docs/can-protocol.md "Boot");
     the mapping at NMT start is porter's layout (docs/can-protocol.md "PDO mapping");
  3. the CiA 402 walk of each drive: Switch on disabled, Ready to switch on, Switched on,
     Operation enabled, in that order, in CST (0x6061 = 10);
  4. torque: three sets of commands; in each, every RPDO's target torque equals the command in
     per mille of the drive's rated torque to one LSB, and one RPDO came per SYNC;
  5. an over-current EMCY (0x2310) from wheel_right reaches porter/drive_status with its code
     and the Fault state, canio quick-stops the other drives (they see the quick stop
     controlword), and a fault reset (drive_commander's `reset`) clears it with a rising edge
     on bit 7 (bit 7 low, then high), after which the drives are enabled again;
  6. canio killed (SIGKILL): each drive's RPDO deadline monitoring (0x1400:05) fires no earlier
     than the configured time after its last RPDO and quick-stops the drive on its own (abort
     connection option 0x6007 = 3), and its heartbeat consumer (0x1016:01) declares the master
     lost, each within two SYNC periods plus the emulator's tick of its deadline;
  7. canio restarted with the heartbeat consumer shorter than the RPDO deadline: it boots the
     nodes again (the reset communication restored their factory mapping), and when it is
     killed the heartbeat consumer alone quick-stops the drives.
"""

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import emulator as emu  # noqa: E402
from candump_vs_dbc import boot_sdos, device_name, SEG0, SEG1, UPLOAD  # noqa: E402
from rig import Checks, config_with, scratch_env  # noqa: E402

IFACE = "vcan0"
NODES = ("wheel_left", "wheel_right", "posture", "imu")
# 50 Hz SYNC (20 ms): the RPDO deadline five cycles, the heartbeat consumer seven master
# heartbeats, the SDO timeout and the boot waits for a python SDO server in the guest.
CAN = {
    "control_rate_hz": "50.0",
    "drive_status_rate_hz": "25.0",
    "drive_rpdo_timeout_ms": "100",
    "drive_heartbeat_consumer_ms": "150",
    "node_heartbeat_ms": "100",
    "node_heartbeat_timeout_ms": "400",
    "sdo_timeout_ms": "300",
    "bootup_wait_ms": "3000",
    "boot_timeout_ms": "60000",
}
# The estimator's filters must stay below the Nyquist rate of the 50 Hz SYNC (the config is
# validated whole, though only canio runs here).
ESTIMATOR = {"odometry_cutoff_hz": "20.0"}
# Part 7: the heartbeat consumer first.
CAN_HEARTBEAT_FIRST = dict(CAN, drive_rpdo_timeout_ms="400", drive_heartbeat_consumer_ms="100")
BOOT_TIMEOUT_S = 120
check = Checks("canio-vs-emulator")
ok = check.ok
CIA402_FAULT = 8  # porter_topics::Cia402State::Fault
QS_DRIVE_FAULT = 3  # porter_topics::QuickStopReason::DriveFault
# The canio whose log a failure prints (the one running, or the last).
current_canio = None


def fail(msg):
    if current_canio is not None:
        msg += f"\n--- {current_canio.log_path} (tail) ---\n{current_canio.text()[-8000:]}"
    check.fail(msg)


class Canio:
    """canio's process; its log (stderr) goes to a file that fail() prints."""

    def __init__(self, exe, config, env, log_dir, name):
        self.log_path = os.path.join(log_dir, f"{name}.log")
        self.log = open(self.log_path, "w")
        global current_canio
        current_canio = self
        self.proc = subprocess.Popen([exe, "--config", config, "--iface", IFACE], env=env,
                                     stdin=subprocess.DEVNULL, stdout=self.log, stderr=self.log)

    def text(self):
        self.log.flush()
        with open(self.log_path) as f:
            return f.read()

    def wait_log(self, needle, count, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            lines = [line for line in self.text().splitlines() if needle in line]
            if len(lines) >= count:
                return lines
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        return None

    def stop(self, sig=signal.SIGTERM):
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


class Commander:
    """tests/e2e's drive_commander: commands in, DriveStatus lines out (a reader thread)."""

    def __init__(self, exe, config, env):
        self.proc = subprocess.Popen([exe, "--config", config], env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     bufsize=1)
        self.lines = queue.Queue()
        self.statuses = []
        self.cond = threading.Condition()
        threading.Thread(target=self.read, daemon=True).start()

    def read(self):
        for line in self.proc.stdout:
            msg = json.loads(line)
            if "status" in msg:
                with self.cond:
                    self.statuses.append((msg["t_ns"] / 1e9, msg["status"]))
                    self.cond.notify_all()
            else:
                self.lines.put(msg)

    def expect(self, key, timeout=30):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                msg = self.lines.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                break
            if "error" in msg:
                fail(f"drive_commander: {msg['error']}")
            if key in msg:
                return msg
        fail(f"drive_commander: no {key!r} within {timeout} s; stderr: {self.proc.stderr.read()}")

    def send(self, line):
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return self.expect("ack")["t_ns"] / 1e9

    def wait_status(self, pred, timeout, since=0.0):
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                for t, s in self.statuses:
                    if t >= since and pred(s):
                        return t, s
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def close(self):
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
        return self.proc.wait(timeout=30)


def hexaddr(index, sub):
    return f"{index:#06x}:{sub:02x}"


def boot_window(e, node, since):
    """The node's SDO requests from its last boot-up after `since` to its NMT start (or now)."""
    boots = e.rec.select(node, "boot-up", since)
    start = boots[-1]["t"] if boots else since
    started = e.rec.select(node, "started", start)
    end = started[0]["t"] if started else float("inf")
    return [x for x in e.rec.select(node, None, start) if x["kind"] in ("sdo", "sdo-segment")
            and x["t"] <= end]


# candump_vs_dbc's node names for boot_sdos.
BOOT_NAME = {"wheel_left": "WheelL", "wheel_right": "WheelR", "posture": "Posture", "imu": "Imu"}
# canio keeps 32 bytes of 0x1008 and stops a longer upload (docs/can-protocol.md, "Segmented
# SDO"): abort 0x05040005 once they are in.
NAME_CAPACITY, ABORT_REQUEST, OUT_OF_MEMORY = 32, 0x80, 0x05040005


def name_sdos(n):
    """canio's requests for a 0x1008 of n bytes: the initiate, a segment request per 7 bytes
    until all are in or 32 are (then its abort)."""
    segments = -(-n // 7)
    kept = min(segments, -(-NAME_CAPACITY // 7))
    seq = [(UPLOAD, 0x1008, 0, None)] + [(SEG1 if k % 2 else SEG0, 0, 0, 0) for k in range(kept)]
    if kept < segments:
        seq.append((ABORT_REQUEST, 0x1008, 0, OUT_OF_MEMORY))
    return seq


def documented(name, nid, cfg_can, sync_period_us, emulated_name):
    """The documented boot of porter's layout (candump_vs_dbc.boot_sdos, written out from
    docs/can-protocol.md), its 0x1008 part for this emulator's name instead of porter's."""
    want = boot_sdos(BOOT_NAME[name], nid, cfg_can, sync_period_us)
    porter_part = len(name_sdos(len(device_name(BOOT_NAME[name]).encode())))
    return name_sdos(len(emulated_name.encode())) + want[porter_part:]


def no_emulator_errors(e):
    errors = e.rec.select(None, "emulator-error")
    if errors:
        fail(f"the emulator's own callbacks raised: {errors[:3]}")


def check_requests(e, ids, since, cfg_can, mode, sync_period_us):
    """Part 2: every request well-formed, the sequence the documented one."""
    no_emulator_errors(e)
    for name, nid in ids.items():
        reqs = boot_window(e, nid, since)
        bad = [r for r in reqs if r["problems"]]
        if bad:
            fail(f"{name}: malformed SDO requests: {bad[:3]}")
        got = [(r["command"], r["index"], r["sub"], r.get("value")) if r["kind"] == "sdo"
               else (int(r["raw"][:2], 16), 0, 0, 0) for r in reqs]
        emulated = e.by_id[nid].get(0x1008)
        want = documented(name, nid, cfg_can, sync_period_us, emulated)
        if mode == "write" and got != want:
            first = next((i for i, (g, w) in enumerate(zip(got, want)) if g != w), min(len(got), len(want)))
            fail(f"{name}: canio's SDO sequence differs from the documented one at request {first}: "
                 f"got {got[first:first + 3]}, documented {want[first:first + 3]} "
                 f"({len(got)} requests, {len(want)} documented)")
        segments = sum(1 for r in reqs if r["kind"] == "sdo-segment")
        ok(f"{name}: {len(got)} SDO requests ({segments} of them upload segments), each well-formed"
           + (", in the documented order" if mode == "write" else ""))


def check_names(canio, e, ids):
    """canio logged each node's 0x1008: the emulator's name, cut to 32 bytes and flagged."""
    for name, nid in ids.items():
        full = e.by_id[nid].get(0x1008)
        lines = [ln for ln in canio.text().splitlines() if "device name (0x1008)" in ln and f"node={nid} " in ln]
        line = lines[-1].rstrip() if lines else ""
        kept, cut = full[:NAME_CAPACITY], len(full) > NAME_CAPACITY
        named = f"name={kept} " in line or line.endswith(f"name={kept}")
        if not named or f"truncated={str(cut).lower()}" not in line:
            fail(f"{name}: canio's device name line {line!r}: expected name={kept!r}, truncated={cut}")
    lengths = sorted({len(e.by_id[nid].get(0x1008)) for nid in ids.values()})
    ok(f"canio logged every node's 0x1008 from the emulator ({lengths} bytes: over {NAME_CAPACITY} cut "
       "and flagged truncated, the others whole)")


def porter_layout(name, nid):
    """docs/can-protocol.md "PDO mapping", written out here rather than taken from porter."""
    def entry(index, sub, bits):
        return index << 16 | sub << 8 | bits
    if name == "imu":
        return {"0x1800": dict(cob_id=0x180 + nid, valid=True, type=1,
                               entries=[entry(0x2100, k, 16) for k in (1, 2, 3)]),
                "0x1801": dict(cob_id=0x280 + nid, valid=True, type=1,
                               entries=[entry(0x2101, k, 16) for k in (1, 2, 3)])}
    return {"0x1400": dict(cob_id=0x200 + nid, valid=True, type=1,
                           entries=[entry(0x6040, 0, 16), entry(0x6071, 0, 16)]),
            "0x1800": dict(cob_id=0x180 + nid, valid=True, type=1,
                           entries=[entry(0x6041, 0, 16), entry(0x6077, 0, 16)]),
            "0x1801": dict(cob_id=0x280 + nid, valid=True, type=1,
                           entries=[entry(0x6064, 0, 32), entry(0x606C, 0, 32)])}


def wait_started(e, ids, since, canio):
    for name, nid in ids.items():
        s = e.rec.wait(lambda x, n=nid: x["node"] == n and x["kind"] == "started", BOOT_TIMEOUT_S, since)
        if s is None:
            fail(f"{name} (node {nid}) not started by canio within {BOOT_TIMEOUT_S} s\n"
                       f"--- canio ---\n{canio.text()[-6000:]}")
        if s["pdos"] != porter_layout(name, nid):
            fail(f"{name}: PDOs at NMT start {s['pdos']}, porter's layout {porter_layout(name, nid)}")
    ok(f"all {len(ids)} nodes started with porter's PDO layout "
       f"({time.monotonic() - since:.1f} s after canio's start)")


def wait_enabled(e, drives, since, what):
    walk = [emu.SWITCH_ON_DISABLED, emu.READY, emu.SWITCHED_ON, emu.ENABLED]
    for name, nid in drives.items():
        hit = e.rec.wait(lambda x, n=nid: x["node"] == n and x["kind"] == "state"
                         and x["new"] == emu.ENABLED, BOOT_TIMEOUT_S, since)
        if hit is None:
            states = [(x["old"], x["new"], x["why"]) for x in e.rec.select(nid, "state", since)]
            fail(f"{name}: not in Operation enabled {what}; its states: {states}")
        seen = [x["new"] for x in e.rec.select(nid, "state", since) if x["t"] <= hit["t"]]
        tail = [s for s in seen if s in walk]
        if tail[-3:] != walk[1:] or e.drives[nid].get(0x6061) != 10:
            fail(f"{name}: walk {seen}, mode {e.drives[nid].get(0x6061)}; expected {walk} in CST (10)")
    ok(f"CiA 402 walk of {', '.join(drives)} {what}: ready to switch on, switched on, operation enabled, CST")
    return time.monotonic()


def check_torque(e, cmd, drives, rated, sets, sync_s):
    for torques in sets:
        t_ack = cmd.send("torque " + " ".join(f"{t:.6f}" for t in torques))
        time.sleep(20 * sync_s)
        t_end = time.monotonic()
        for (name, nid), t_nm in zip(drives.items(), torques):
            want = t_nm / rated[name] * 1000
            # From the third SYNC after the command was published: canio's cycle and the bus.
            window = [r for r in e.drives[nid].rpdos if t_ack + 3 * sync_s <= r[0] <= t_end]
            if len(window) < 5:
                fail(f"{name}: {len(window)} RPDOs in {t_end - t_ack:.2f} s after the command")
            off = [r[3] for r in window if abs(r[3] - want) > 1]
            if off:
                fail(f"{name}: target torque {off[:5]} per mille, command {t_nm} N·m = {want:.2f}")
            syncs = [r[1] for r in window]
            if syncs != list(range(syncs[0], syncs[0] + len(syncs))):
                fail(f"{name}: RPDOs by SYNC count {syncs[:20]}...: not one per SYNC")
        ok(f"torque {torques} N·m: every RPDO's target torque within 1 LSB of the command, "
           f"one per SYNC ({len(window)} per drive)")


def status_node(s, name):
    return s["nodes"][NODES.index(name)]


def main(canio_exe, commander_exe, artifacts=None):
    out_dir = tempfile.mkdtemp(prefix="canio-vs-emulator-")
    env = scratch_env()
    eds = {"can.wheel_left": emu.DRIVE_EDS, "can.wheel_right": emu.DRIVE_EDS, "can.posture": emu.DRIVE_EDS,
           "can.imu": emu.IMU_EDS}
    over = {k: {"eds": json.dumps(v)} for k, v in eds.items()}
    over["estimator"] = ESTIMATOR
    cfg_verify = config_with({"can": dict(CAN, configure='"verify"'), **over})
    cfg_write = config_with({"can": dict(CAN, configure='"write"'), **over})
    cfg_hb = config_with({"can": dict(CAN_HEARTBEAT_FIRST, configure='"write"'), **over})
    with open(cfg_write, "rb") as f:
        c = tomllib.load(f)["can"]
    ids = {n: c[n]["node_id"] for n in NODES}
    drives = {n: ids[n] for n in NODES[:3]}
    rated = {n: c[n]["rated_torque_nm"] for n in NODES[:3]}
    sync_s = 1 / c["control_rate_hz"]
    sync_us = round(1e6 / c["control_rate_hz"])
    imu = c["imu"]
    rates = [round(r / imu["rate_lsb_rad_s"]) for r in (0.012, -0.034, 0.005)]
    accel = [round(a / imu["accel_lsb_m_s2"]) for a in (0.0, 0.0, 9.80665)]
    e = emu.Emulator(IFACE, {drives[n]: round(rated[n] * 1000) for n in drives}, (ids["imu"], rates, accel))
    procs = []

    try:
        e.power_on()
        ok(f"emulator: drives {list(drives.values())} and IMU {ids['imu']} powered on from "
           f"{os.path.relpath(emu.DRIVE_EDS, HERE)} / {os.path.relpath(emu.IMU_EDS, HERE)}")

        # 1. verify mode: refused, the object named.
        t0 = time.monotonic()
        canio = Canio(canio_exe, cfg_verify, env, out_dir, "canio-verify")
        procs.append(canio)
        lines = canio.wait_log("node configuration failed", 4, BOOT_TIMEOUT_S)
        if lines is None:
            fail(f"verify: canio did not refuse the 4 nodes within {BOOT_TIMEOUT_S} s")
        for name, nid in ids.items():
            first = "0x1a00:01" if name == "imu" else "0x1a00:02"
            mine = [ln for ln in lines if f"node={nid} " in ln or f"node={nid}\x1b" in ln]
            if not any(first in ln and "expected" in ln for ln in mine):
                fail(f"verify: {name}'s refusal does not name {first} with both values: {mine}")
        pdo_writes = [r for r in e.rec.select(None, "sdo", t0) if r.get("op") == "download"
                      and (0x1400 <= r["index"] <= 0x1BFF)]
        if pdo_writes:
            fail(f"verify: canio wrote PDO parameters: {pdo_writes[:3]}")
        check_requests(e, ids, t0, c, "verify", sync_us)
        ok(f"configure = \"verify\": every node refused, naming the differing mapping entry: {lines[0].strip()[-120:]}")
        if canio.stop() != 0:
            fail(f"verify: canio exit {canio.proc.returncode} on SIGTERM")

        # 2-4. write mode: configured, walked, driven.
        e.power_on()
        cmd = Commander(commander_exe, cfg_write, env)
        procs.append(cmd)
        cmd.expect("ready")
        t0 = time.monotonic()
        canio = Canio(canio_exe, cfg_write, env, out_dir, "canio-write")
        procs.append(canio)
        if canio.wait_log("EDS", 1, 30) is None:
            fail("canio did not log its EDS check of the configured files")
        wait_started(e, ids, t0, canio)
        check_requests(e, ids, t0, c, "write", sync_us)
        check_names(canio, e, ids)
        wait_enabled(e, drives, t0, "after the boot")
        check_torque(e, cmd, drives, rated, [(1.234, -2.5, 7.77), (-9.99, 9.99, -19.99), (0.0, 0.005, -0.004)],
                     sync_s)

        # 5. EMCY and fault reset.
        right = drives["wheel_right"]
        t_fault = time.monotonic()
        e.drives[right].inject_fault(0x2310)
        hit = cmd.wait_status(lambda s: status_node(s, "wheel_right")["last_emcy_code"] == 0x2310
                              and status_node(s, "wheel_right")["cia402_state"] == CIA402_FAULT, 10, t_fault)
        if hit is None:
            last = cmd.statuses[-1][1] if cmd.statuses else None
            fail(f"no porter/drive_status with wheel_right's EMCY 0x2310 and Fault; last: {last}")
        ok(f"EMCY 0x2310 of wheel_right in porter/drive_status after {hit[0] - t_fault:.3f} s: "
           f"code {status_node(hit[1], 'wheel_right')['last_emcy_code']:#06x}, "
           f"register {status_node(hit[1], 'wheel_right')['emcy_error_register']:#04x}, "
           f"quick stop reason {hit[1]['quick_stop_reason']}")
        if cmd.wait_status(lambda s: s["quick_stop_reason"] == QS_DRIVE_FAULT, 10, t_fault) is None:
            fail(f"porter/drive_status never gave the quick stop reason drive-fault; last: {cmd.statuses[-1]}")
        for name in ("wheel_left", "posture"):
            nid = drives[name]
            qs = e.rec.wait(lambda x, n=nid: x["node"] == n and x["kind"] == "state"
                            and x["new"] == emu.QUICK_STOP, 10, t_fault)
            if qs is None or qs["cw"] & 0x86 != 0x02:
                fail(f"{name}: no quick stop by controlword after wheel_right's fault: {qs}")
        ok("the other drives got the quick-stop controlword (0x0002) and stopped")
        t_reset = cmd.send("reset")
        hit = e.rec.wait(lambda x: x["node"] == right and x["kind"] == "state" and x["old"] == emu.FAULT,
                         20, t_reset)
        if hit is None or "rising edge" not in hit["why"]:
            fail(f"wheel_right did not leave Fault by a fault reset: {hit}")
        cws = [r[2] for r in e.drives[right].rpdos if t_reset <= r[0] <= hit["t"]]
        if 0x0080 not in cws or cws.index(0x0080) == 0 or cws[cws.index(0x0080) - 1] & 0x80:
            fail(f"wheel_right: controlwords around the reset {cws}: no rising edge of bit 7")
        ok(f"fault reset: controlwords {sorted(set(cws))} (bit 7 low, then high), wheel_right in Switch on disabled")
        wait_enabled(e, drives, t_reset, "after the fault reset")
        check_torque(e, cmd, drives, rated, [(2.0, -2.0, 4.0)], sync_s)

        # 6. canio killed: the drives stop on their own.
        check_kill(e, canio, drives, c, sync_s, "rpdo-timeout")

        # 7. canio again, the heartbeat consumer first.
        with open(cfg_hb, "rb") as f:
            c_hb = tomllib.load(f)["can"]
        t0 = time.monotonic()
        canio = Canio(canio_exe, cfg_hb, env, out_dir, "canio-heartbeat-first")
        procs.append(canio)
        wait_started(e, ids, t0, canio)
        resets = e.rec.select(None, "boot-up", t0)
        if {x["node"] for x in resets} != set(ids.values()):
            fail(f"restart: boot-ups {resets}: canio did not reset every node")
        check_requests(e, ids, t0, c_hb, "write", sync_us)
        wait_enabled(e, drives, t0, "after canio's restart")
        check_kill(e, canio, drives, c_hb, sync_s, "heartbeat-lost")
        if cmd.close() != 0:
            fail(f"drive_commander exit {cmd.proc.returncode}")
        no_emulator_errors(e)
    finally:
        for p in procs:
            if isinstance(p, Canio):
                p.stop(signal.SIGKILL)
            elif p.proc.poll() is None:
                p.proc.kill()
        e.close()
        if artifacts is not None:
            with open(os.path.join(out_dir, "events.jsonl"), "w") as f:
                for ev in e.rec.events:
                    f.write(json.dumps(ev) + "\n")
            shutil.rmtree(artifacts, ignore_errors=True)
            shutil.copytree(out_dir, artifacts)
            print(f"canio-vs-emulator: logs and events in {artifacts}", flush=True)
    ok("done")


def check_kill(e, canio, drives, c, sync_s, first):
    """canio SIGKILLed: both monitors fire on every drive, `first` quick-stops it."""
    t_kill = time.monotonic()
    canio.proc.kill()
    canio.proc.wait()
    limits = {"rpdo-timeout-at": c["drive_rpdo_timeout_ms"] / 1000,
              "heartbeat-lost-at": c["drive_heartbeat_consumer_ms"] / 1000}
    bound = 2 * sync_s + emu.Emulator.TICK_S
    for name, nid in drives.items():
        measured = {}
        for kind, deadline in limits.items():
            hit = e.rec.wait(lambda x, n=nid, k=kind: x["node"] == n and x["kind"] == k, 10, t_kill)
            if hit is None:
                fail(f"{name}: no {kind[:-3]} within 10 s of canio's kill")
            late = hit["since_last"] - deadline
            if not 0 <= late <= bound:
                fail(f"{name}: {kind[:-3]} {hit['since_last'] * 1000:.1f} ms after the last frame, "
                           f"deadline {deadline * 1000:.0f} ms (+{bound * 1000:.0f} allowed)")
            measured[kind[:-3]] = hit["since_last"] * 1000
        qs = e.rec.select(nid, "state", t_kill)
        stop = next((x for x in qs if x["new"] == emu.QUICK_STOP), None)
        if stop is None or stop["why"] != first or qs[-1]["new"] != emu.SWITCH_ON_DISABLED:
            fail(f"{name}: states after canio's kill {[(x['new'], x['why']) for x in qs]}: "
                       f"expected a quick stop by {first}, then Switch on disabled")
        ok(f"{name}: canio killed, quick stop by its own {first}; "
           + ", ".join(f"{k} {v:.1f} ms after the last frame" for k, v in measured.items()))


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    main(*sys.argv[1:])
