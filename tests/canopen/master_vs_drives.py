#!/usr/bin/env python3
"""python-canopen as the CANopen master against `porter-sim drives` on vcan0: a master that
shares no code with porter (its SDO client, NMT, SYNC producer, heartbeat and EMCY consumers are
python-canopen's) checks what porter's emulated drives and IMU do on the bus.

    tests/canopen/master_vs_drives.py PORTER_SIM [CONFIG]

CONFIG (config/porter.toml by default) is run with ideal sensors (rig.py: the noise
and biases of [plant.sensors] set to 0), so the values compared below are exact.

Run it where vcan0 exists (tests/canopen/run brings up a guest for it). Python in the emulated
guest is slow, so the SYNC runs at 50 Hz instead of the shipped 500 Hz. Every check prints one
`canopen-check: ok: ...` line; the first that fails prints `canopen-check: FAIL: ...` with the
simulator's output and exits 1.

Checked, with the values from the configuration (config/porter.toml, read with tomllib):
  - a boot-up (heartbeat 0x00) from each of the four nodes;
  - SDO uploads: device type 0x1000 (CiA 402 servo drive / IMU), rated torque 0x6076 and
    encoder resolution 0x608F:01 per drive, and each node's PDO mapping (0x1600, 0x1A00,
    0x1A01) as docs/can-protocol.md documents it;
  - each node's EDS (config/eds) imported by python-canopen: objects read by name, and
    python-canopen's PDO API reading every mapping (the names from the EDS), transmission
    type and COB-ID;
  - remapping posture's TPDO1 by the CiA 301 procedure (statusword + mode display), the
    refusals with their abort codes (0x06010000 while valid or sub 0 not 0, 0x06040041 not
    mappable or wrong length, 0x06040042 over 64 bits, 0x06090030 validating an empty mapping),
    the mapping read back, and the TPDO carrying the new layout after NMT start;
  - an SDO upload of an object that does not exist aborts with 0x06020000, a download to a
    read-only one with 0x06010002;
  - segmented SDO through python-canopen's client: every node's device name 0x1008 (the EDS's
    DefaultValue) and software version 0x100A uploaded in segments, by index and by the EDS's
    name; a segmented download (force_segment) of max torque 0x6072 taken and read back, one
    of 5 bytes refused with 0x06070010; the CST objects 0x60C2, 0x6072, 0x6087 by name at
    their EDS defaults;
  - SDO download of the mode of operation 0x6060 = 10 (CST) and its display 0x6061 read back;
  - NMT start: each node's heartbeat says operational;
  - SYNC at 50 Hz: every SYNC answered by the 8 TPDOs, the IMU's z acceleration = g;
  - the CiA 402 walk of wheel_left by RPDO1 (shutdown, switch on, enable operation), each state
    read from the statusword in its TPDO1; in Operation enabled the torque actual equals the
    commanded torque to the LSB (per mille of 0x6076);
  - quick stop (controlword 0x0002): the drive leaves Operation enabled;
  - SDO download of the heartbeat producer time 0x1017 = 100 ms: 8 to 12 heartbeats a second;
  - an injected over-current EMCY on wheel_right reaches python-canopen's EMCY consumer with
    code 0x2310 and the drive reports Fault; a fault reset (a rising edge on controlword bit 7)
    leaves it in Fault while the cause persists, and after the cause is cleared brings it to
    Switch on disabled with an EMCY 0x0000 (error reset);
  - SIGTERM: the simulator exits 0.
"""

import configparser
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import tomllib

import canopen

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from rig import Checks, ideal_sensor_config, scratch_env  # noqa: E402

IFACE = "vcan0"
HERE = os.path.dirname(os.path.abspath(__file__))
EDS_DIR = os.path.normpath(os.path.join(HERE, "../../config/eds"))
SYNC_PERIOD_S = 0.02  # 50 Hz: python in the emulated guest (see the module doc)
EMCY_AT_S = 6.0       # the injected over-current on wheel_right, seconds after the start
CLEAR_AT_S = 12.0     # ... and its cause gone (clear-fault)
HEARTBEAT_MS = 100    # written to every node's 0x1017

DRIVES = ("wheel_left", "wheel_right", "posture")
DEVICE_TYPE_SERVO = 0x00020192
DEVICE_TYPE_IMU = 0x00000000


def entry(index, sub, bits):
    return index << 16 | sub << 8 | bits


# docs/can-protocol.md, "PDO mapping".
DRIVE_MAPS = {
    0x1A00: [entry(0x6041, 0, 16), entry(0x6077, 0, 16)],  # TPDO1: statusword, torque actual
    0x1A01: [entry(0x6064, 0, 32), entry(0x606C, 0, 32)],  # TPDO2: position, velocity actual
    0x1600: [entry(0x6040, 0, 16), entry(0x6071, 0, 16)],  # RPDO1: controlword, target torque
}
IMU_MAPS = {
    0x1A00: [entry(0x2100, s, 16) for s in (1, 2, 3)],  # TPDO1: angular rate x, y, z
    0x1A01: [entry(0x2101, s, 16) for s in (1, 2, 3)],  # TPDO2: acceleration x, y, z
}

# CiA 402 statusword: (mask, value) of each state.
STATES = {
    "switch-on-disabled": (0x4F, 0x40),
    "ready-to-switch-on": (0x6F, 0x21),
    "switched-on": (0x6F, 0x23),
    "operation-enabled": (0x6F, 0x27),
    "quick-stop-active": (0x6F, 0x07),
    "fault": (0x4F, 0x08),
}

CHECK = Checks("canopen-check")
fail, ok = CHECK.fail, CHECK.ok


class Bus:
    """The frames python-canopen's network hands us: the last payload and a count per COB-ID."""

    def __init__(self, network):
        self.lock = threading.Lock()
        self.last = {}
        self.count = {}
        self.network = network

    def watch(self, cob):
        self.network.subscribe(cob, self._on)

    def _on(self, cob, data, _timestamp):
        with self.lock:
            self.last[cob] = bytes(data)
            self.count[cob] = self.count.get(cob, 0) + 1

    def get(self, cob):
        with self.lock:
            return self.last.get(cob), self.count.get(cob, 0)


def upload_u32(node, index, sub):
    data = node.sdo.upload(index, sub)
    return int.from_bytes(data, "little")


def eds_default(name, section):
    """The DefaultValue of `section` in the EDS of node `name` (config/eds)."""
    eds = configparser.ConfigParser(interpolation=None)
    eds.optionxform = str
    eds.read(os.path.join(EDS_DIR, "porter-imu.eds" if name == "imu" else "porter-drive.eds"))
    return eds[section]["DefaultValue"]


def expect_abort(node, what, code, op):
    try:
        op()
    except canopen.SdoAbortedError as e:
        if e.code != code:
            fail(f"{what}: abort {e.code:#010x}, expected {code:#010x}")
        return
    fail(f"{what}: no abort (expected {code:#010x})")


def statusword(bus, node_id):
    data, _ = bus.get(0x180 + node_id)
    return None if data is None else struct.unpack_from("<H", data)[0]


def wait_state(bus, node_id, state, timeout_s=3.0):
    mask, value = STATES[state]
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        sw = statusword(bus, node_id)
        if sw is not None and sw & mask == value:
            return sw
        time.sleep(SYNC_PERIOD_S)
    fail(f"node {node_id}: statusword {statusword(bus, node_id)!r}, not {state} after {timeout_s} s")


def main(exe, config_path):
    config_path = ideal_sensor_config(config_path)
    with open(config_path, "rb") as f:
        cfg = tomllib.load(f)
    can = cfg["can"]
    ids = {name: can[name]["node_id"] for name in (*DRIVES, "imu")}

    network = canopen.Network()
    network.connect(interface="socketcan", channel=IFACE)
    bus = Bus(network)
    for node_id in ids.values():
        for cob in (0x700, 0x180, 0x280, 0x080):
            bus.watch(cob + node_id)

    CHECK.sim = subprocess.Popen(
        [exe, "--config", config_path, "drives", "--iface", IFACE,
         "--inject", f"{EMCY_AT_S}:wheel_right:emcy=0x2310",
         "--inject", f"{CLEAR_AT_S}:wheel_right:clear-fault"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(scratch_env(), RUST_LOG="info"),
    )
    # Boot-up: a heartbeat with state 0x00 from every node. The first marks the simulator's
    # start, which the injection times count from (in the instruction-count guest the process
    # start can take seconds of guest time: smoke.py's START_TIMEOUT_S).
    end = time.monotonic() + 20.0
    t0 = None
    while time.monotonic() < end:
        boots = [n for n in ids.values() if bus.get(0x700 + n)[1] > 0]
        if boots and t0 is None:
            t0 = time.monotonic()
        if len(boots) == len(ids):
            break
        time.sleep(0.05)
    missing = [name for name, n in ids.items() if bus.get(0x700 + n)[1] == 0]
    if missing:
        fail(f"no boot-up from {missing}")
    ok(f"boot-up of nodes {sorted(ids.values())}")

    # Each node with its EDS (config/eds, generated from porter_canopen's object dictionary),
    # read by python-canopen's own EDS parser ($NODEID resolved to the node's id).
    nodes = {}
    for name, node_id in ids.items():
        eds = os.path.join(EDS_DIR, "porter-imu.eds" if name == "imu" else "porter-drive.eds")
        node = canopen.RemoteNode(node_id, eds)
        network.add_node(node)
        nodes[name] = node

    # Object dictionaries, by SDO.
    for name in DRIVES:
        node, d = nodes[name], can[name]
        dt = upload_u32(node, 0x1000, 0)
        if dt != DEVICE_TYPE_SERVO:
            fail(f"{name} 0x1000 = {dt:#010x}, expected {DEVICE_TYPE_SERVO:#010x}")
        rated = upload_u32(node, 0x6076, 0)
        if rated != round(d["rated_torque_nm"] * 1000):
            fail(f"{name} 0x6076 = {rated} mN·m, the configuration says {d['rated_torque_nm']} N·m")
        cpr = upload_u32(node, 0x608F, 1)
        if cpr != d["counts_per_rev"]:
            fail(f"{name} 0x608F:01 = {cpr}, the configuration says {d['counts_per_rev']}")
    dt = upload_u32(nodes["imu"], 0x1000, 0)
    if dt != DEVICE_TYPE_IMU:
        fail(f"imu 0x1000 = {dt:#010x}")
    ok("SDO upload: 0x1000 of the drives and the IMU, 0x6076 and 0x608F:01 as configured")

    for name in (*DRIVES, "imu"):
        maps = IMU_MAPS if name == "imu" else DRIVE_MAPS
        for index, want in maps.items():
            n = upload_u32(nodes[name], index, 0)
            got = [upload_u32(nodes[name], index, s) for s in range(1, n + 1)]
            if got != want:
                fail(f"{name} {index:#06x}: {[hex(e) for e in got]}, expected {[hex(e) for e in want]}")
    ok("SDO upload: the PDO mapping of every node is the documented one")

    # The EDS as python-canopen uses it: objects by name over SDO, and its PDO API reading
    # each node's communication and mapping parameters.
    for name in DRIVES:
        node, d = nodes[name], can[name]
        if node.sdo["Motor rated torque"].raw != round(d["rated_torque_nm"] * 1000):
            fail(f"{name}: 'Motor rated torque' by name: {node.sdo['Motor rated torque'].raw}")
        if node.sdo["Position encoder resolution"]["Encoder increments"].raw != d["counts_per_rev"]:
            fail(f"{name}: 'Encoder increments' by name")
    want_maps = {
        "tpdo": {1: ["Statusword", "Torque actual value"],
                 2: ["Position actual value", "Velocity actual value"]},
        "rpdo": {1: ["Controlword", "Target torque"]},
    }
    imu_maps = {1: [(0x2100, k) for k in (1, 2, 3)], 2: [(0x2101, k) for k in (1, 2, 3)]}
    for name, node in nodes.items():
        node.tpdo.read()
        if name != "imu":
            node.rpdo.read()
        for kind, maps in want_maps.items():
            for k, want in maps.items():
                if name == "imu":
                    if kind == "rpdo":
                        continue
                    got = [(v.od.index, v.od.subindex) for v in node.tpdo[k].map]
                    want = imu_maps[k]
                else:
                    pdo = getattr(node, kind)[k]
                    got = [v.od.name for v in pdo.map]
                pdo = getattr(node, kind)[k]
                base = {"tpdo": 0x100 + 0x80 + 0x100 * (k - 1), "rpdo": 0x200}[kind]
                if got != want or pdo.trans_type != 1 or pdo.cob_id != base + ids[name] or not pdo.enabled:
                    fail(f"{name} {kind}{k} through python-canopen's PDO API: {got}, transmission "
                         f"{pdo.trans_type}, COB-ID {pdo.cob_id:#x}, enabled {pdo.enabled}")
    ok("EDS (config/eds) imported by python-canopen: objects by name, and its PDO API reads every "
       "node's mapping as documented (names from the EDS), transmission type 1, valid, on the "
       "predefined COB-IDs")

    # Remapping by the CiA 301 procedure, through python-canopen's SDO client: posture's TPDO1
    # becomes statusword + mode display (3 bytes); the refusals carry CiA 301's abort codes.
    po = nodes["posture"]
    po_cob = 0x180 + ids["posture"]
    u8, u32 = (lambda v: struct.pack("<B", v)), (lambda v: struct.pack("<I", v))
    expect_abort(po, "0x1A00:00 while TPDO1 is valid", 0x06010000, lambda: po.sdo.download(0x1A00, 0, u8(0)))
    po.sdo.download(0x1800, 1, u32(0x8000_0000 | po_cob))
    expect_abort(po, "0x1A00:01 while sub 0 is not 0", 0x06010000,
                 lambda: po.sdo.download(0x1A00, 1, u32(entry(0x6041, 0, 16))))
    po.sdo.download(0x1A00, 0, u8(0))
    expect_abort(po, "the controlword into a TPDO", 0x06040041,
                 lambda: po.sdo.download(0x1A00, 1, u32(entry(0x6040, 0, 16))))
    expect_abort(po, "the statusword as 32 bits", 0x06040041,
                 lambda: po.sdo.download(0x1A00, 1, u32(entry(0x6041, 0, 32))))
    for k in (1, 2, 3):
        po.sdo.download(0x1A00, k, u32(entry(0x6064, 0, 32)))
    expect_abort(po, "96 bits in one PDO", 0x06040042, lambda: po.sdo.download(0x1A00, 0, u8(3)))
    expect_abort(po, "validating an empty mapping", 0x06090030, lambda: po.sdo.download(0x1800, 1, u32(po_cob)))
    po.sdo.download(0x1A00, 1, u32(entry(0x6041, 0, 16)))
    po.sdo.download(0x1A00, 2, u32(entry(0x6061, 0, 8)))
    po.sdo.download(0x1A00, 0, u8(2))
    po.sdo.download(0x1800, 2, u8(1))
    po.sdo.download(0x1800, 1, u32(po_cob))
    got = [upload_u32(po, 0x1A00, k) for k in (0, 1, 2)] + [upload_u32(po, 0x1800, 1)]
    if got != [2, entry(0x6041, 0, 16), entry(0x6061, 0, 8), po_cob]:
        fail(f"posture TPDO1 after remapping: {[hex(v) for v in got]}")
    ok("remapping by the CiA 301 procedure: posture TPDO1 = statusword + mode display; refused "
       "with 0x06010000 (PDO valid, sub 0 not 0), 0x06040041 (not mappable, wrong length), "
       "0x06040042 (96 bits), 0x06090030 (empty mapping validated)")

    expect_abort(nodes["wheel_left"], "upload of 0x5FFF", 0x06020000,
                 lambda: nodes["wheel_left"].sdo.upload(0x5FFF, 0))
    expect_abort(nodes["wheel_left"], "download to 0x6041 (read-only)", 0x06010002,
                 lambda: nodes["wheel_left"].sdo.download(0x6041, 0, b"\x00\x00"))
    ok("SDO aborts: 0x06020000 for a missing object, 0x06010002 for a read-only one")

    # Segmented SDO, python-canopen's client against porter's server: the names are longer than
    # the 4 bytes of an expedited transfer.
    for name, node in nodes.items():
        want = eds_default(name, "1008")
        got = node.sdo.upload(0x1008, 0).decode("ascii")
        by_name = node.sdo["Manufacturer device name"].raw
        if got != want or by_name != want or len(want) <= 4:
            fail(f"{name} 0x1008: {got!r}, by name {by_name!r}, the EDS says {want!r}")
        version = node.sdo.upload(0x100A, 0).decode("ascii")
        if not version.startswith("porter-canopen "):
            fail(f"{name} 0x100A: {version!r}")
    wl = nodes["wheel_left"]
    before = upload_u32(wl, 0x6072, 0)
    wl.sdo.download(0x6072, 0, struct.pack("<H", 900), force_segment=True)
    if upload_u32(wl, 0x6072, 0) != 900:
        fail(f"wheel_left 0x6072 after a segmented download of 900: {upload_u32(wl, 0x6072, 0)}")
    expect_abort(wl, "a segmented download of 5 bytes to 0x6072 (u16)", 0x06070010,
                 lambda: wl.sdo.download(0x6072, 0, b"\x01\x02\x03\x04\x05"))
    wl.sdo.download(0x6072, 0, struct.pack("<H", before))
    for name in DRIVES:
        node = nodes[name]
        ip = node.sdo["Interpolation time period"]
        got = (ip["Interpolation time period value"].raw, ip["Interpolation time index"].raw,
               node.sdo["Max torque"].raw, node.sdo["Torque slope"].raw)
        want = (int(eds_default(name, "60C2sub1"), 0), int(eds_default(name, "60C2sub2"), 0),
                int(eds_default(name, "6072"), 0), int(eds_default(name, "6087"), 0))
        if got != want:
            fail(f"{name}: 0x60C2:01/:02, 0x6072, 0x6087 by name {got}, the EDS's defaults {want}")
    ok(f"segmented SDO: every node's 0x1008 ({', '.join(repr(eds_default(n, '1008')) for n in ('wheel_left', 'imu'))}) "
       "and 0x100A uploaded by index and by name; 0x6072 downloaded segmented and read back, "
       "5 bytes refused with 0x06070010; 0x60C2, 0x6072, 0x6087 by name at the EDS's defaults")

    for name in DRIVES:
        nodes[name].sdo.download(0x6060, 0, struct.pack("<b", 10))
        mode = struct.unpack("<b", nodes[name].sdo.upload(0x6061, 0)[:1])[0]
        if mode != 10:
            fail(f"{name} 0x6061 = {mode} after 0x6060 = 10")
    ok("SDO download: 0x6060 = 10 (CST) on every drive, 0x6061 reads 10")

    for name, node in nodes.items():
        node.sdo.download(0x1017, 0, struct.pack("<H", HEARTBEAT_MS))
        if upload_u32(node, 0x1017, 0) != HEARTBEAT_MS:
            fail(f"{name} 0x1017 after writing {HEARTBEAT_MS}")
    before = {name: bus.get(0x700 + ids[name])[1] for name in nodes}
    time.sleep(1.0)
    beats = {name: bus.get(0x700 + ids[name])[1] - before[name] for name in nodes}
    if any(not (8 <= b <= 12) for b in beats.values()):
        fail(f"heartbeats in 1 s with 0x1017 = {HEARTBEAT_MS} ms: {beats}")
    ok(f"SDO download: 0x1017 = {HEARTBEAT_MS} ms on every node, heartbeats in 1 s: {beats}")

    # NMT start (broadcast), then each node's heartbeat says operational.
    network.nmt.send_command(0x01)
    for name, node in nodes.items():
        try:
            state = node.nmt.wait_for_heartbeat(timeout=2.0)
        except canopen.nmt.NmtError as e:
            fail(f"{name}: {e}")
        if state != "OPERATIONAL":
            # The first heartbeat seen may predate the start: wait for the next.
            state = node.nmt.wait_for_heartbeat(timeout=2.0)
        if state != "OPERATIONAL":
            fail(f"{name}: heartbeat says {state} after NMT start")
    ok("NMT start: every node's heartbeat says OPERATIONAL")

    # SYNC at 50 Hz; every SYNC answered by 8 TPDOs.
    tpdos = [c + n for n in ids.values() for c in (0x180, 0x280)]
    before = {c: bus.get(c)[1] for c in tpdos}
    network.sync.start(SYNC_PERIOD_S)
    time.sleep(1.0)
    after = {c: bus.get(c)[1] for c in tpdos}
    counts = {hex(c): after[c] - before[c] for c in tpdos}
    if min(counts.values()) < 0.5 / SYNC_PERIOD_S:
        fail(f"TPDOs in 1 s of SYNC at {1 / SYNC_PERIOD_S:.0f} Hz: {counts}")
    if max(counts.values()) - min(counts.values()) > 2:
        fail(f"TPDO counts differ between nodes: {counts}")
    tp1, _ = bus.get(po_cob)
    if tp1 is None or len(tp1) != 3 or tp1[2] != 10:
        fail(f"posture TPDO1 with the remapped layout: {tp1!r}, expected 3 bytes, mode display 10")
    accel, _ = bus.get(0x280 + ids["imu"])
    acc_z = struct.unpack("<3h", accel)[2] * cfg["can"]["imu"]["accel_lsb_m_s2"]
    if abs(acc_z - cfg["robot"]["g"]) > 2 * cfg["can"]["imu"]["accel_lsb_m_s2"] + 0.05:
        fail(f"IMU z acceleration {acc_z} m/s², expected about g = {cfg['robot']['g']}")
    ok(f"SYNC at {1 / SYNC_PERIOD_S:.0f} Hz: the 8 TPDOs answer each ({min(counts.values())}"
       f"-{max(counts.values())} in 1 s), the IMU reads {acc_z:.3f} m/s² on z, posture's remapped "
       f"TPDO1 is {tp1.hex()} (statusword, mode 10)")

    # CiA 402 walk of wheel_left by RPDO1 (controlword, target torque in per mille of 0x6076).
    wl = ids["wheel_left"]
    per_mille = 50
    rpdo = network.send_periodic(0x200 + wl, struct.pack("<Hh", 0x0006, 0), SYNC_PERIOD_S)
    wait_state(bus, wl, "ready-to-switch-on")
    rpdo.update(struct.pack("<Hh", 0x0007, 0))
    wait_state(bus, wl, "switched-on")
    rpdo.update(struct.pack("<Hh", 0x000F, per_mille))
    sw = wait_state(bus, wl, "operation-enabled")
    ok(f"CiA 402 walk by RPDO: wheel_left in Operation enabled (statusword {sw:#06x})")

    # The wheel's motion is smoke.py's check: without a balance controller the simulated robot
    # tips over about 3 s after power-on and its plant freezes (the drives keep answering).
    time.sleep(0.5)
    tp1, _ = bus.get(0x180 + wl)
    torque = struct.unpack("<Hh", tp1)[1]
    if torque != per_mille:
        fail(f"torque actual {torque} ‰, commanded {per_mille} ‰")
    ok(f"torque actual = command ({torque} ‰ of 0x6076)")

    rpdo.update(struct.pack("<Hh", 0x0002, 0))
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        sw = statusword(bus, wl)
        if sw & STATES["operation-enabled"][0] != STATES["operation-enabled"][1]:
            break
        time.sleep(SYNC_PERIOD_S)
    else:
        fail(f"quick stop: wheel_left still in Operation enabled ({sw:#06x})")
    ok(f"quick stop by controlword 0x0002: wheel_left left Operation enabled (statusword {sw:#06x})")
    rpdo.stop()

    # The injected EMCY on wheel_right, through python-canopen's EMCY consumer (its log, in case
    # it came while the checks above ran).
    wr = ids["wheel_right"]
    emcy = next((e for e in nodes["wheel_right"].emcy.log if e.code == 0x2310), None)
    if emcy is None:
        left = max(0.5, EMCY_AT_S + 3.0 - (time.monotonic() - t0))
        emcy = nodes["wheel_right"].emcy.wait(0x2310, timeout=left)
    if emcy is None:
        fail(f"no EMCY 0x2310 from wheel_right within {EMCY_AT_S + 3.0} s of the start")
    sw = wait_state(bus, wr, "fault")
    ok(f"EMCY {emcy.code:#06x} (register {emcy.register:#04x}) from wheel_right; statusword {sw:#06x} (Fault)")

    # A fault reset while the cause persists leaves the drive in Fault; after clear-fault it
    # brings it to Switch on disabled, and the drive says "error reset" (EMCY 0x0000).
    def fault_reset():
        task = network.send_periodic(0x200 + wr, struct.pack("<Hh", 0x0000, 0), SYNC_PERIOD_S)
        time.sleep(3 * SYNC_PERIOD_S)
        task.update(struct.pack("<Hh", 0x0080, 0))
        time.sleep(0.5)
        task.stop()

    if time.monotonic() - t0 > CLEAR_AT_S - 1.0:
        fail(f"the checks took {time.monotonic() - t0:.1f} s: no time left before clear-fault at {CLEAR_AT_S} s")
    fault_reset()
    sw = statusword(bus, wr)
    if sw & STATES["fault"][0] != STATES["fault"][1]:
        fail(f"fault reset with the cause present: statusword {sw:#06x}, expected Fault")
    ok(f"fault reset while the over-current persists: wheel_right stays in Fault ({sw:#06x})")
    time.sleep(max(0.0, CLEAR_AT_S + 0.5 - (time.monotonic() - t0)))
    fault_reset()
    sw = wait_state(bus, wr, "switch-on-disabled")
    if not any(e.code == 0x0000 for e in nodes["wheel_right"].emcy.log):
        fail(f"no EMCY 0x0000 (error reset) from wheel_right: {nodes['wheel_right'].emcy.log}")
    ok(f"fault reset (a rising edge on controlword bit 7) after clear-fault: wheel_right in Switch on "
       f"disabled ({sw:#06x}), EMCY 0x0000 (error reset)")

    network.sync.stop()
    CHECK.sim.send_signal(signal.SIGTERM)
    out, err = CHECK.sim.communicate(timeout=20)
    if CHECK.sim.returncode != 0 or "exit=SIGTERM" not in out:
        fail(f"SIGTERM: exit {CHECK.sim.returncode}: {out!r}")
    ok(f"SIGTERM: exit 0, {out.strip()}")
    CHECK.sim = None
    network.disconnect()
    print("canopen-check: all checks passed", flush=True)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else os.path.join(HERE, "../../config/porter.toml"))
