#!/usr/bin/env python3
"""A live run's bus traffic, recorded by can-utils' `candump -L`, decoded with
config/porter.dbc under cantools (a DBC parser and decoder that shares no code with porter).

    tests/canopen/candump_vs_dbc.py PORTER_SIM OUT_DIR [CONFIG]
    tests/canopen/candump_vs_dbc.py --log OUT_DIR/candump.log [CONFIG]   (the checks only, on a
                                                                         log of an earlier run)

Run it where vcan0 exists (tests/canopen/run brings up a guest for it). With PORTER_SIM it
makes the live run of tests/canopen/live_run.py (candump -L on vcan0 while the whole stack and
the simulated robot stand: `porter-sim up` and `porter-sim scenario stand`, at the guest's rates
of porter-e2e's GUEST_RATES) and checks its log; tests/canopen/run makes that run once for
this and the other ecosystem checks and gives this script `--log`. It checks, with cantools:

  - candump dropped no frame (its -d drop count), every other line of the log is a frame, every frame's id is a message of the DBC and decodes
    with its length (none unknown, none that fails);
  - the frames of every kind the stack uses are there: NMT, SYNC, the TPDOs and heartbeats of
    the four nodes, the RPDOs of the three drives, canio's SDO requests and the answers;
  - canio's SDO requests to each node after its last boot-up are, in order, the boot sequence
    docs/can-protocol.md documents (the device name 0x1008 by segmented upload, the PDO mapping
    written by the CiA 301 procedure and read back, the mode, the CST objects the drive's table
    enables, the safety objects, the vendor writes), written out in this script, and none is
    aborted;
  - every SYNC while a node is operational (NMT start to any other NMT command) is answered
    by its TPDO1 and TPDO2, exactly;
  - every drive's statusword (TPDO1) reaches Operation enabled;
  - the decoded physical values make sense for a robot standing: the IMU's z acceleration is
    g plus its simulated bias on average, the wheels slower than 1 rad/s, the target torques
    within the drives' rating;
  - a drive's torque actual (TPDO1) is the target torque (RPDO1) it applied when it sampled,
    with the simulated sensor's noise: mean 0, the spread of [plant.sensors] torque_noise and
    the LSB's rounding (or, when the simulator ran late, the target of two SYNCs before: at most
    5 % of them).

Prints `candump-check: ok: ...` per check, `candump-check: FAIL: ...` and exits 1 on the first
that fails. The log and the stack's output stay in OUT_DIR.
"""

import configparser
import os
import re
import statistics
import sys
import tomllib

import cantools

sys.path.insert(0, HERE := os.path.dirname(os.path.abspath(__file__)))
import live_run  # noqa: E402
from rig import Checks  # noqa: E402

ROOT = os.path.normpath(os.path.join(HERE, "../.."))
STAND_WHEEL_MAX = 1.0  # rad/s: 0.1 m/s at r = 0.1 m, for a robot balancing on the spot
LATE_MAX = 0.05  # of the TPDO1s, carrying the target of two SYNCs before (the torque check)
# The chance that the torque check's noise bound is crossed by a correct run (any of its samples).
FAMILY_ALPHA = 1e-6
DROPS = re.compile(r"^DROPCOUNT: dropped (\d+) CAN frames? on '(\S+)' socket \(total drops (\d+)\)$")
LINE = re.compile(r"^\((\d+\.\d{6})\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]*)$")
DRIVES = ("WheelL", "WheelR", "Posture")
NODES = (*DRIVES, "Imu")


CHECK = Checks("candump-check")
fail, ok = CHECK.fail, CHECK.ok


# SDO command bytes: upload request, expedited download of 1, 2, 4 bytes, upload segment
# request with toggle 0 / 1 (its other bytes are reserved: 0).
UPLOAD, DL1, DL2, DL4, SEG0, SEG1 = 0x40, 0x2F, 0x2B, 0x23, 0x60, 0x70
DOWNLOAD = {"u8": DL1, "i8": DL1, "u16": DL2, "i16": DL2, "u32": DL4, "i32": DL4}
EDS_DIR = os.path.join(ROOT, "config/eds")


def device_name(node):
    """0x1008 of porter's emulated device, from its EDS (its DefaultValue)."""
    eds = configparser.ConfigParser(interpolation=None)
    eds.optionxform = str
    eds.read(os.path.join(EDS_DIR, "porter-imu.eds" if node == "Imu" else "porter-drive.eds"))
    return eds["1008"]["DefaultValue"]


def interpolation_period(period_us):
    """0x60C2 (value, index) of a SYNC period, as docs/can-protocol.md describes it: in ms when
    the period is whole milliseconds, else the finest unit down to µs, else coarser."""
    for index in (-3, -4, -5, -6, -2, -1, 0):
        unit = 10 ** (index + 6)
        if period_us % unit == 0 and period_us // unit <= 255:
            return period_us // unit, index
    raise ValueError(f"no 0x60C2 form for {period_us} µs")


def boot_sdos(node, nid, c, sync_period_us):
    """The SDO requests of canio's boot of `node` (docs/can-protocol.md, "Boot", "write"):
    (command, index, sub, value or None for an upload); a segment request's bytes are 0."""
    def entry(index, sub, bits):
        return index << 16 | sub << 8 | bits

    def checked(cmd, index, sub, value):
        return [(cmd, index, sub, value), (UPLOAD, index, sub, None)]

    if node == "Imu":
        pdos = [(0x1800, 0x1A00, 0x180, [entry(0x2100, k, 16) for k in (1, 2, 3)]),
                (0x1801, 0x1A01, 0x280, [entry(0x2101, k, 16) for k in (1, 2, 3)])]
    else:
        pdos = [(0x1800, 0x1A00, 0x180, [entry(0x6041, 0, 16), entry(0x6077, 0, 16)]),
                (0x1801, 0x1A01, 0x280, [entry(0x6064, 0, 32), entry(0x606C, 0, 32)]),
                (0x1400, 0x1600, 0x200, [entry(0x6040, 0, 16), entry(0x6071, 0, 16)])]
    # The device name by segmented upload: 7 bytes a segment, the toggle alternating.
    segments = -(-len(device_name(node)) // 7)
    seq = [(UPLOAD, 0x1008, 0, None)] + [(SEG1 if k % 2 else SEG0, 0, 0, 0) for k in range(segments)]
    if node != "Imu":
        seq += [(UPLOAD, 0x1000, 0, None), (UPLOAD, 0x6076, 0, None),
                (UPLOAD, 0x608F, 1, None), (UPLOAD, 0x608F, 2, None)]
    for comm, mp, base, entries in pdos:
        seq += [(DL4, comm, 1, 0x8000_0000 | base + nid), (DL1, mp, 0, 0)]
        seq += [(DL4, mp, i + 1, e) for i, e in enumerate(entries)]
        seq += [(DL1, mp, 0, len(entries)), (DL1, comm, 2, 1), (DL4, comm, 1, base + nid)]
    for comm, mp, _, entries in pdos:
        seq += [(UPLOAD, mp, k, None) for k in range(len(entries) + 1)]
        seq += [(UPLOAD, comm, 2, None), (UPLOAD, comm, 1, None)]
    d = c.get({"WheelL": "wheel_left", "WheelR": "wheel_right", "Posture": "posture"}.get(node), {})
    if node != "Imu":
        seq += [(DL1, 0x6060, 0, 10), (UPLOAD, 0x6061, 0, None)]
        # The optional CST objects its table enables, each read back.
        if d.get("interpolation_period", False):
            value, index = interpolation_period(sync_period_us)
            seq += checked(DL1, 0x60C2, 1, value) + checked(DL1, 0x60C2, 2, index & 0xFF)
        permille = lambda x: round(x / d["rated_torque_nm"] * 1000)
        if "max_torque_nm" in d:
            seq += checked(DL2, 0x6072, 0, permille(d["max_torque_nm"]))
        if "torque_slope_nm_s" in d:
            seq += checked(DL4, 0x6087, 0, permille(d["torque_slope_nm_s"]))
        seq += [(DL2, 0x605A, 0, 2),
                (DL2, 0x6007, 0, 3), (DL1, 0x1029, 1, 1), (DL2, 0x1400, 5, c["drive_rpdo_timeout_ms"]),
                (DL4, 0x1016, 1, c["master_node_id"] << 16 | c["drive_heartbeat_consumer_ms"])]
    seq += [(DL2, 0x1017, 0, c["node_heartbeat_ms"])]
    # The vendor's objects last, each read back ([[can.<drive>.sdo]]).
    for w in d.get("sdo", []):
        bits = {DL1: 8, DL2: 16, DL4: 32}[DOWNLOAD[w["type"]]]
        seq += checked(DOWNLOAD[w["type"]], w["index"], w["sub"], w["value"] & ((1 << bits) - 1))
    return seq


def main(exe, out_dir, config_path, log_path=None):
    with open(config_path, "rb") as f:
        cfg = tomllib.load(f)
    db = cantools.database.load_file(os.path.join(ROOT, "config/porter.dbc"))
    node_ids = {n: cfg["can"][k]["node_id"] for n, k in
                zip(NODES, ("wheel_left", "wheel_right", "posture", "imu"))}
    if log_path is None:
        log_path = live_run.run(exe, config_path, out_dir)["candump"]

    frames = []  # (t, name, decoded)
    bad_lines, unknown, undecodable, drops = [], {}, [], 0
    with open(log_path) as f:
        for n, line in enumerate(f, 1):
            m = LINE.match(line.rstrip("\n"))
            d = DROPS.match(line.rstrip("\n")) if m is None else None
            if d is not None:
                drops = int(d[3])
                continue
            if m is None:
                bad_lines.append((n, line))
                continue
            t, _iface, cob, data = float(m[1]), m[2], int(m[3], 16), bytes.fromhex(m[4])
            try:
                msg = db.get_message_by_frame_id(cob)
            except KeyError:
                unknown[cob] = unknown.get(cob, 0) + 1
                continue
            try:
                frames.append((t, msg.name, msg.decode(data, decode_choices=False)))
            except Exception as e:  # cantools raises several types for a bad payload
                undecodable.append((n, msg.name, line.strip(), e))
    if drops:
        fail(f"candump dropped {drops} frames (its socket's receive buffer, {live_run.RCVBUF_BYTES} bytes "
             "asked): the log is not the whole run")
    if bad_lines:
        fail(f"{len(bad_lines)} lines that are not frames, first {bad_lines[0]!r}")
    if unknown:
        fail(f"frames whose id is no message of the DBC: { {hex(k): v for k, v in unknown.items()} }")
    if undecodable:
        fail(f"{len(undecodable)} frames that do not decode, first {undecodable[0]!r}")
    # candump writes the frames in the order its socket received them. On vcan with two CPUs that
    # is not always the bus order: the loopback delivers a frame to each socket in turn, and the
    # answers of a node that got it first can reach candump before it does (seen: a SYNC logged
    # after the TPDOs answering it). The kernel's time stamps, taken once per frame when it enters
    # the interface, are the bus order.
    late = sum(1 for a, b in zip(frames, frames[1:]) if b[0] < a[0])
    frames.sort(key=lambda f: f[0])
    counts = {}
    for _, name, _ in frames:
        counts[name] = counts.get(name, 0) + 1
    ok(f"{len(frames)} frames, every one a message of config/porter.dbc that decodes ({len(counts)} kinds; "
       f"{late} logged after a later one, put in time-stamp order)")

    need = ["NMT", "SYNC"]
    need += [f"{k}_{n}" for n in NODES for k in ("TPDO1", "TPDO2", "HB", "SDO_Req", "SDO_Resp")]
    need += [f"RPDO1_{n}" for n in DRIVES]
    missing = [k for k in need if k not in counts]
    if missing:
        fail(f"no frames of {missing}; seen {counts}")
    ok("NMT, SYNC, TPDO1/2, heartbeat and SDO of every node and RPDO1 of every drive seen")

    # canio's boot, as the SDO frames on the bus show it (decoded by the DBC), against the
    # sequence docs/can-protocol.md ("Boot") documents for can.configure = "write", written out
    # here from that page, not from porter's code.
    c = cfg["can"]
    # The SYNC period of the run's configuration (live_run.py's, at the guest's rates).
    sync_period_us = round(1e6 / float(cfg["can"]["control_rate_hz"]))
    for n in NODES:
        nid = node_ids[n]
        want = boot_sdos(n, nid, c, sync_period_us)
        got, aborts = [], []
        for _, name, s in frames:
            if name == f"HB_{n}" and s["NMT_State"] == 0:
                got = []  # a boot-up: the boot starts over
            elif name == f"SDO_Req_{n}":
                req = (s["SDO_Command"], s["SDO_Index"], s["SDO_SubIndex"],
                       None if s["SDO_Command"] == 0x40 else s["SDO_Data"])
                if not got or got[-1] != req:  # a retry repeats the request
                    got.append(req)
            elif name == f"SDO_Resp_{n}" and s["SDO_Command"] == 0x80:
                aborts.append((hex(s["SDO_Index"]), s["SDO_SubIndex"], hex(s["SDO_Data"])))
        if aborts:
            fail(f"{n}: SDO aborts {aborts}")
        if got != want:
            first = next((i for i, (a, b) in enumerate(zip(got, want)) if a != b), min(len(got), len(want)))
            fmt = lambda r: None if r is None else f"{r[0]:#04x} {r[1]:#06x}:{r[2]:02x} {r[3] if r[3] is None else hex(r[3])}"
            fail(f"{n}: canio's SDO #{first + 1} after the last boot-up is "
                 f"{fmt(got[first]) if first < len(got) else 'missing'}, the documented one "
                 f"{fmt(want[first]) if first < len(want) else 'none'} ({len(got)} sent, {len(want)} documented)")
    ok("canio's SDO requests to each node after its boot-up are the documented boot sequence, "
       f"in order, none aborted ({', '.join(f'{n} {len(boot_sdos(n, node_ids[n], c, sync_period_us))}' for n in NODES)} "
       "requests: the name's segments included)")

    # Every SYNC while a node is operational (from an NMT start addressed to it or to all, to
    # any other NMT command) is answered by its two TPDOs: the log is lossless and in bus order.
    operational = {n: False for n in NODES}
    syncs = {n: 0 for n in NODES}
    for _, name, s in frames:
        if name == "NMT":
            for n, nid in node_ids.items():
                if s["NMT_NodeId"] in (0, nid):
                    operational[n] = s["NMT_Command"] == 0x01
        elif name == "SYNC":
            for n in NODES:
                syncs[n] += operational[n]
    off = {f"{k}_{n}": (counts[f"{k}_{n}"], syncs[n]) for n in NODES for k in ("TPDO1", "TPDO2")
           if counts[f"{k}_{n}"] != syncs[n]}
    if off:
        fail(f"TPDOs against the SYNCs their node saw operational (TPDOs, SYNCs): {off}")
    ok(f"{counts['SYNC']} SYNC; each answered by the TPDO1 and TPDO2 of every operational node "
       f"(SYNCs seen operational: {syncs})")

    for d in DRIVES:
        sws = [s["Statusword"] for _, name, s in frames if name == f"TPDO1_{d}"]
        if not any(sw & 0x6F == 0x27 for sw in sws):
            fail(f"{d}: statusword never Operation enabled: {sorted({hex(s) for s in sws})}")
    ok("every drive's statusword reaches Operation enabled")

    # Standing: the IMU's z axis reads g plus its simulated bias (the noise averages out; the
    # robot's small pitch and roll change it by well under 0.01 m/s²), and the wheels (relative
    # to the base) turn slower than STAND_WHEEL_MAX.
    g = cfg["robot"]["g"]
    want_z = g + cfg["plant"]["sensors"]["imu_accel_bias"][2]
    acc_z = [s["AccelZ"] for _, name, s in frames if name == "TPDO2_Imu"]
    mean_z = statistics.fmean(acc_z)
    if abs(mean_z - want_z) > 0.02:
        fail(f"IMU AccelZ mean {mean_z:.4f} m/s², expected g + bias = {want_z:.4f} m/s²")
    wheel_v = [abs(s["VelocityActual"]) for _, name, s in frames if name in ("TPDO2_WheelL", "TPDO2_WheelR")]
    if max(wheel_v) > STAND_WHEEL_MAX:
        fail(f"a wheel turned at {max(wheel_v):.2f} rad/s standing (at most {STAND_WHEEL_MAX} rad/s)")
    rated = {"WheelL": cfg["can"]["wheel_left"]["rated_torque_nm"],
             "WheelR": cfg["can"]["wheel_right"]["rated_torque_nm"],
             "Posture": cfg["can"]["posture"]["rated_torque_nm"]}
    for d in DRIVES:
        tq = [abs(s["TargetTorque"]) for _, name, s in frames if name == f"RPDO1_{d}"]
        if max(tq) > rated[d] + 1e-9:
            fail(f"{d}: target torque {max(tq)} N·m above its rating {rated[d]} N·m")
    ok(f"IMU AccelZ mean {mean_z:.4f} m/s² (g + bias = {want_z:.4f}), wheels ≤ {max(wheel_v):.3f} "
       f"rad/s (at most {STAND_WHEEL_MAX}), target torques within the ratings")

    # Torque actual against the target: the emulated drive latches the last RPDO1 before a SYNC
    # at that SYNC and applies it until the next; the TPDO1 sent at a SYNC carries the torque
    # sampled at the plant's last step, plus the simulated sensor's noise ([plant.sensors]
    # torque_noise) and the LSB's rounding. When a plant step lies between two SYNCs, the sample
    # is the target latched one SYNC before. When the simulator ran late and handled two SYNCs
    # in one plant step, it is the target latched two SYNCs before (seen in the guest: 0.2-0.3 %
    # of the TPDO1s, after a stall). Every TPDO1 must be one of the two within the noise's
    # bound for that many samples, at most LATE_MAX of them the second; the first give the
    # statistics. The bound: the sensor's Gaussian noise (sd torque_noise) beyond z·sd for any
    # of the n samples with probability FAMILY_ALPHA (z from n: 6.1 sd for ~1400 TPDO1), plus
    # half an LSB of rounding. A fixed 4 sd was crossed by chance in ~6 % of runs (4.45 sd seen
    # once in ~1400 samples: P(any of 1400 beyond 4 sd) = 8.5 %).
    noise = cfg["plant"]["sensors"]["torque_noise"]
    for d in DRIVES:
        lsb = db.get_message_by_name(f"RPDO1_{d}").get_signal_by_name("TargetTorque").scale
        want_sd = (noise**2 + lsb**2 / 12) ** 0.5
        pending, latched, enabled, pairs = None, [], False, []
        for t, name, s in frames:
            if name == f"RPDO1_{d}":
                pending = s["TargetTorque"]
            elif name == "SYNC":
                latched.append(pending)
            elif name == f"TPDO1_{d}":
                was, enabled = enabled, s["Statusword"] & 0x6F == 0x27
                if not (was and enabled) or len(latched) < 3 or None in latched[-3:-1]:
                    continue
                pairs.append((t, s["TorqueActual"], latched[-2], latched[-3]))
        z = statistics.NormalDist().inv_cdf(1 - FAMILY_ALPHA / (2 * max(len(pairs), 1)))
        bound = z * noise + lsb / 2
        err, late, bad = [], 0, []
        for t, actual, one, two in pairs:
            if abs(actual - one) <= bound:
                err.append(actual - one)
            elif abs(actual - two) <= bound:
                late += 1
            else:
                bad.append((t, actual, one, two))
        n = len(err) + late + len(bad)
        if bad:
            fail(f"{d}: {len(bad)} of {n} TPDO1 carry neither the target latched one nor two SYNCs "
                 f"before within {bound:.4f} N·m ({z:.2f} sd + half an LSB) (time, actual, one "
                 f"before, two before): {bad[:5]}")
        if n < 100 or late > LATE_MAX * n:
            fail(f"{d}: of {n} TPDO1 in Operation enabled, {late} carry the target of two SYNCs "
                 f"before (at most {LATE_MAX:.0%})")
        mean, sd = statistics.fmean(err), statistics.pstdev(err)
        # The mean of n samples of that spread: within 4 standard errors of 0.
        if abs(mean) > 4 * want_sd / len(err) ** 0.5 or not (0.8 * want_sd <= sd <= 1.2 * want_sd):
            fail(f"{d}: torque actual - target latched one SYNC before, over {len(err)} TPDO1: "
                 f"mean {mean:+.4f} N·m, sd {sd:.4f} N·m; the sensor model gives mean 0, sd {want_sd:.4f}")
        ok(f"{d}: torque actual - target latched one SYNC before, over {len(err)} TPDO1: mean "
           f"{mean:+.4f} N·m, sd {sd:.4f} N·m (noise {noise} N·m and the {lsb} N·m LSB: "
           f"{want_sd:.4f}); {late} ({late / n:.1%}) the target of two SYNCs before")
    print("candump-check: all checks passed", flush=True)


if __name__ == "__main__":
    default_config = os.path.join(ROOT, "config/porter.toml")
    if len(sys.argv) >= 3 and sys.argv[1] == "--log":
        main(None, None, sys.argv[3] if len(sys.argv) > 3 else default_config, log_path=sys.argv[2])
    elif len(sys.argv) >= 3:
        main(sys.argv[1], sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else default_config)
    else:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
