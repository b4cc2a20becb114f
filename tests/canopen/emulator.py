"""An independent CiA 402 drive and IMU on python-canopen: nothing here comes from porter's code.
Each node is a python-canopen LocalNode whose object dictionary is a hand-written EDS
(tests/canopen/emulator/vendor-drive.eds, vendor-imu.eds) with another vendor's factory PDO
mapping; python-canopen's SDO server answers the SDOs (expedited and segmented). What
python-canopen's LocalNode does not do, this module does, after CiA 301 / CiA 402:

- NMT slave: boot-up on power-on and after reset node / reset communication (which restore the
  EDS values of the objects they cover: 0x1000-0x1FFF, or everything), heartbeat producer
  (0x1017), the states pre-operational / operational / stopped;
- PDOs from the object dictionary as configured over SDO, with the CiA 301 rules of a mapping
  change (the PDO invalid and sub 0 = 0 while entries are written, the entries existing,
  mappable and of the object's length, at most 64 bits, no COB-ID change of a valid PDO, a
  valid transmission type): TPDOs on SYNC (type 1-240) and synchronous RPDOs actuated at the
  next SYNC;
- the CiA 402 state machine on the controlword (a fault reset on a rising edge of bit 7), the
  quick stop option 0x605A, the CST mode (0x6060 = 10 shown in 0x6061), target torque applied
  in Operation enabled and limited by 0x6072, reported in 0x6077;
- heartbeat consumer (0x1016) and RPDO deadline monitoring (0x1400:05) with the abort
  connection option 0x6007 and the error behaviour 0x1029:01, each with its EMCY (0x8130,
  0x8250);
- an injected fault: EMCY with its code, 0x603F, 0x1001, the Fault state.

Every SDO request, NMT command, state change and PDO configuration is recorded (`Recorder`)
for the checks of tests/canopen/canio_vs_emulator.py; it can also run on its own:

    python3 tests/canopen/emulator.py --iface vcan0 --drives 1,2,3 --imu 4
"""

import argparse
import os
import struct
import threading
import time

import canopen
from canopen.sdo import SdoAbortedError

HERE = os.path.dirname(os.path.abspath(__file__))
DRIVE_EDS = os.path.join(HERE, "emulator", "vendor-drive.eds")
IMU_EDS = os.path.join(HERE, "emulator", "vendor-imu.eds")

# CiA 301 abort codes this device sends itself (the SDO server sends the others).
ABORT_DEVICE_STATE = 0x08000022  # data cannot be transferred: present device state
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_TOO_LONG = 0x06040042
ABORT_VALUE_RANGE = 0x06090030
ABORT_NO_OBJECT = 0x06020000

NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
COB_INVALID = 0x8000_0000

# CiA 402 states and their statusword bits (0-3, 5, 6); bit 4 voltage enabled, bit 9 remote.
NOT_READY, SWITCH_ON_DISABLED, READY, SWITCHED_ON, ENABLED, QUICK_STOP, FAULT_REACTION, FAULT = (
    "not-ready", "switch-on-disabled", "ready-to-switch-on", "switched-on", "operation-enabled",
    "quick-stop-active", "fault-reaction-active", "fault")
STATUS_BITS = {NOT_READY: 0x0000, SWITCH_ON_DISABLED: 0x0040, READY: 0x0031, SWITCHED_ON: 0x0033,
               ENABLED: 0x0037, QUICK_STOP: 0x0017, FAULT_REACTION: 0x001F, FAULT: 0x0008}
REMOTE = 0x0200
SUPPORTED_MODES = {8: "csp", 9: "csv", 10: "cst"}

EMCY_HEARTBEAT = 0x8130
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_PDO_LENGTH = 0x8210
REG_GENERIC, REG_CURRENT, REG_COMMUNICATION = 0x01, 0x02, 0x10


class Recorder:
    """Thread-safe event log: dicts with `t` (time.monotonic()), `node` and `kind`."""

    def __init__(self):
        self.cond = threading.Condition()
        self.events = []

    def add(self, node, kind, **fields):
        with self.cond:
            self.events.append(dict(t=time.monotonic(), node=node, kind=kind, **fields))
            self.cond.notify_all()

    def select(self, node=None, kind=None, since=0.0):
        with self.cond:
            return [e for e in self.events if (node is None or e["node"] == node)
                    and (kind is None or e["kind"] == kind) and e["t"] >= since]

    def wait(self, pred, timeout, since=0.0):
        """The first event at or after `since` for which pred holds, or None after `timeout` s."""
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                for e in self.events:
                    if e["t"] >= since and pred(e):
                        return e
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)


def guarded(callback):
    """A bus or timer callback whose exception is recorded as an `emulator-error` event (the
    checks fail on any) instead of being lost in python-can's notifier thread."""
    def run(self, *args, **kwargs):
        try:
            return callback(self, *args, **kwargs)
        except SdoAbortedError:
            raise
        except Exception as e:  # noqa: BLE001 - recorded, and the checks fail on it
            self.rec.add(self.id, "emulator-error", where=callback.__name__, error=repr(e))
    return run


def u32(b):
    return struct.unpack_from("<I", b)[0]


class Node:
    """The NMT slave, the SDO request log, the PDOs and the heartbeat producer of one node."""

    def __init__(self, network, node_id, eds, rec):
        self.id = node_id
        self.rec = rec
        self.network = network
        self.lock = threading.RLock()
        self.local = canopen.LocalNode(node_id, canopen.import_od(eds, node_id))
        network.add_node(self.local)
        # python-canopen's NmtSlave neither sends a boot-up on a reset command nor restores the
        # objects: this class is the NMT slave.
        network.unsubscribe(0, self.local.nmt.on_command)
        # ... nor the heartbeat producer: its own (started by a write of 0x1017) would send its
        # state, which stays "initialising" (0x00, a boot-up) without its NMT handler.
        self.local._write_callbacks.remove(self.local.nmt.on_write)
        network.subscribe(0, self.on_nmt)
        network.subscribe(0x600 + node_id, self.on_sdo_request)
        network.subscribe(0x80, self.on_sync)
        self.local.add_write_callback(self.on_write)
        self.nmt = NMT_INITIALISING
        self.rpdo_subscribed = {}
        self.rpdo_pending = {}
        self.sync_count = 0
        self.hb_next = None
        self.sdo_segmented = None

    # -- object dictionary access (the device's own reads, not SDO) --
    def get(self, index, sub=0):
        obj = self.local.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        return obj.decode_raw(self.local.get_data(index, sub))

    def set(self, index, sub, value):
        obj = self.local.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[sub]
        self.local.data_store.setdefault(index, {})[sub] = obj.encode_raw(value)

    def variable(self, index, sub):
        od = self.local.object_dictionary
        if index not in od:
            return None
        obj = od[index]
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            return obj if sub == 0 else None
        return obj[sub] if sub in obj else None

    # -- power and NMT --
    def power_on(self):
        with self.lock:
            self.local.data_store.clear()
            self.reset_application()
            self.boot_up("power-on")

    def boot_up(self, why):
        self.nmt = NMT_PRE_OPERATIONAL
        self.sync_count = 0
        self.rpdo_pending.clear()
        for cob in list(self.rpdo_subscribed):
            self.network.unsubscribe(cob, self.rpdo_subscribed.pop(cob))
        self.reset_communication()
        self.network.send_message(0x700 + self.id, bytes([0]))
        period = self.get(0x1017)
        self.hb_next = time.monotonic() + period / 1000 if period else None
        self.rec.add(self.id, "boot-up", why=why)

    def reset_application(self):
        pass

    def reset_communication(self):
        pass

    @guarded
    def on_nmt(self, can_id, data, timestamp):
        if len(data) != 2:
            self.rec.add(self.id, "nmt-malformed", data=bytes(data).hex())
            return
        cmd, target = data[0], data[1]
        if target not in (0, self.id):
            return
        with self.lock:
            self.rec.add(self.id, "nmt", cmd=cmd, broadcast=target == 0)
            if cmd == 0x01 and self.nmt in (NMT_PRE_OPERATIONAL, NMT_STOPPED):
                self.start_pdos()
                self.nmt = NMT_OPERATIONAL
                self.rec.add(self.id, "started", pdos=self.pdo_config())
            elif cmd == 0x02:
                self.nmt = NMT_STOPPED
            elif cmd == 0x80:
                self.nmt = NMT_PRE_OPERATIONAL
            elif cmd == 0x81:
                self.local.data_store.clear()
                self.reset_application()
                self.boot_up("reset node")
            elif cmd == 0x82:
                for index in [i for i in self.local.data_store if 0x1000 <= i <= 0x1FFF]:
                    del self.local.data_store[index]
                self.boot_up("reset communication")

    @guarded
    def tick(self, now):
        """Timers, from the emulator's ticker thread."""
        with self.lock:
            if self.hb_next is not None and now >= self.hb_next:
                self.network.send_message(0x700 + self.id, bytes([self.nmt]))
                period = self.get(0x1017) / 1000
                self.hb_next = max(self.hb_next + period, now) if period else None

    # -- the SDO requests, as seen on the bus (python-canopen's server answers them) --
    @guarded
    def on_sdo_request(self, can_id, data, timestamp):
        data = bytes(data)
        entry = dict(dlc=len(data), raw=data.hex())
        problems = []
        if len(data) != 8:
            problems.append(f"DLC {len(data)}, an SDO request has 8 bytes")
        else:
            ccs = data[0] >> 5
            if self.sdo_segmented is not None and ccs in (0, 3):
                # A segment request of the transfer in progress.
                kind, toggle = self.sdo_segmented
                if data[0] & 0x10 != toggle:
                    problems.append("toggle bit not alternated")
                if kind == "upload" and (data[0] & 0x0F or data[1:] != bytes(7)):
                    problems.append("upload segment request: bits 0-3 and bytes 1-7 are reserved (0)")
                self.sdo_segmented = (kind, toggle ^ 0x10)
                if (ccs == 3) != (kind == "upload"):
                    problems.append(f"segment command {data[0]:#04x} in a segmented {kind}")
                entry.update(command="segment", transfer=kind)
                if kind == "download" and data[0] & 0x01:
                    self.sdo_segmented = None
                self.rec.add(self.id, "sdo-segment", problems=problems, **entry)
                return
            index, sub = struct.unpack_from("<HB", data, 1)
            entry.update(index=index, sub=sub, command=data[0])
            var = self.variable(index, sub)
            if ccs == 2:
                entry["op"] = "upload"
                if data[0] & 0x1F:
                    problems.append(f"upload initiate {data[0]:#04x}: bits 0-4 are reserved (0)")
                if data[4:] != bytes(4):
                    problems.append("upload initiate: bytes 4-7 are reserved (0)")
                if var is not None and len(self.local.get_data(index, sub)) > 4:
                    self.sdo_segmented = ("upload", 0x00)
            elif ccs == 1:
                entry["op"] = "download"
                expedited, sized = data[0] & 0x02, data[0] & 0x01
                if expedited:
                    n = 4 - ((data[0] >> 2) & 0x3) if sized else 4
                    entry["value"] = int.from_bytes(data[4:4 + n], "little")
                    entry["bytes"] = n
                    if not sized:
                        problems.append("expedited download without the size indicated")
                    elif var is not None and var.data_type in canopen.objectdictionary.NUMBER_TYPES \
                            and n * 8 != len(var):
                        problems.append(f"{n} bytes for a {len(var)}-bit object")
                else:
                    self.sdo_segmented = ("download", 0x00)
                    entry["bytes"] = u32(data[4:]) if sized else None
            elif ccs == 4:
                entry["op"] = "abort"
                entry["value"] = u32(data[4:])
                self.sdo_segmented = None
            else:
                problems.append(f"command specifier {ccs} is not a request this node answers")
        self.rec.add(self.id, "sdo", problems=problems, **entry)

    # -- writes over SDO: the CiA 301 rules and the side effects --
    def on_write(self, index, subindex, od, data, **_):
        if 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF:
            self.check_mapping_write(index, subindex, data)
        elif 0x1400 <= index <= 0x15FF or 0x1800 <= index <= 0x19FF:
            self.check_comm_write(index, subindex, data)
        elif index == 0x1017:
            with self.lock:
                period = struct.unpack_from("<H", data)[0]
                self.hb_next = time.monotonic() + period / 1000 if period else None

    def check_mapping_write(self, index, sub, data):
        comm = index - 0x200
        if not u32(self.local.get_data(comm, 1)) & COB_INVALID:
            raise SdoAbortedError(ABORT_DEVICE_STATE)
        rpdo = index < 0x1A00
        if sub == 0:
            n = data[0]
            if n > 8:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            bits = 0
            for k in range(1, n + 1):
                bits += self.check_entry(u32(self.local.get_data(index, k)), rpdo)
            if bits > 64:
                raise SdoAbortedError(ABORT_PDO_TOO_LONG)
        else:
            if self.get(index, 0) != 0:
                raise SdoAbortedError(ABORT_DEVICE_STATE)
            self.check_entry(u32(data), rpdo)

    def check_entry(self, entry, rpdo):
        """The length in bits of a mapping entry, or the abort that refuses it."""
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        var = self.variable(index, sub)
        if var is None:
            raise SdoAbortedError(ABORT_NO_OBJECT)
        if not var.pdo_mappable or bits != len(var) or (var.writable if rpdo else var.readable) is False:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        return bits

    def check_comm_write(self, index, sub, data):
        rpdo = index < 0x1800
        if sub == 1:
            new, old = u32(data), self.get(index, 1)
            if new & 0x2000_0000:  # 29-bit frames: not on this device
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if not old & COB_INVALID and not new & COB_INVALID and (new ^ old) & 0x7FF:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if not new & COB_INVALID and self.get(index + 0x200, 0) == 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif sub == 2:
            t = data[0]
            ok = t <= 240 or t in ((254, 255) if rpdo else (252, 253, 254, 255))
            if not ok:
                raise SdoAbortedError(ABORT_VALUE_RANGE)

    # -- PDOs --
    def pdo_list(self):
        od = self.local.object_dictionary
        return [(c, c + 0x200) for c in sorted(od)
                if 0x1400 <= c <= 0x15FF or 0x1800 <= c <= 0x19FF]

    def pdo_config(self):
        """Every PDO as configured now: {comm index: {cob, valid, type, entries}}."""
        out = {}
        for comm, mp in self.pdo_list():
            cob = self.get(comm, 1)
            out[f"{comm:#06x}"] = dict(
                cob_id=cob & 0x7FF, valid=not cob & COB_INVALID, type=self.get(comm, 2),
                entries=[self.get(mp, k) for k in range(1, self.get(mp, 0) + 1)])
        return out

    def entries(self, mp):
        return [(e >> 16, (e >> 8) & 0xFF, e & 0xFF) for e in
                (self.get(mp, k) for k in range(1, self.get(mp, 0) + 1))]

    def start_pdos(self):
        for comm, mp in self.pdo_list():
            cob = self.get(comm, 1)
            if comm < 0x1800 and not cob & COB_INVALID:
                cb = (lambda c: lambda can_id, data, ts: self.on_rpdo(c, data))(comm)
                self.network.subscribe(cob & 0x7FF, cb)
                self.rpdo_subscribed[cob & 0x7FF] = cb

    def pack(self, mp):
        bits, value = 0, 0
        for index, sub, n in self.entries(mp):
            raw = int.from_bytes(self.local.get_data(index, sub), "little")
            value |= (raw & ((1 << n) - 1)) << bits
            bits += n
        return value.to_bytes((bits + 7) // 8, "little")

    @guarded
    def on_rpdo(self, comm, data):
        data = bytes(data)
        with self.lock:
            if self.nmt != NMT_OPERATIONAL:
                return
            mp = comm + 0x200
            need = sum(n for _, _, n in self.entries(mp)) // 8
            if len(data) < need:
                self.rec.add(self.id, "rpdo-short", comm=comm, dlc=len(data), need=need)
                self.local.emcy.send(EMCY_PDO_LENGTH, REG_COMMUNICATION | REG_GENERIC)
                return
            self.on_rpdo_received(comm, data)
            if self.get(comm, 2) <= 240:
                self.rpdo_pending[comm] = data
            else:
                self.actuate(comm, data)

    def on_rpdo_received(self, comm, data):
        pass

    def actuate(self, comm, data):
        """Writes an RPDO's entries into the object dictionary (the application sees them)."""
        bits = 0
        value = int.from_bytes(data, "little")
        for index, sub, n in self.entries(comm + 0x200):
            raw = (value >> bits) & ((1 << n) - 1)
            self.local.data_store.setdefault(index, {})[sub] = raw.to_bytes(n // 8, "little")
            bits += n
        self.on_actuated(comm)

    def on_actuated(self, comm):
        pass

    @guarded
    def on_sync(self, can_id, data, timestamp):
        with self.lock:
            if self.nmt != NMT_OPERATIONAL:
                return
            self.sync_count += 1
            for comm, payload in list(self.rpdo_pending.items()):
                self.actuate(comm, payload)
            self.rpdo_pending.clear()
            self.on_sync_application()
            for comm, mp in self.pdo_list():
                if comm < 0x1800:
                    continue
                cob, t = self.get(comm, 1), self.get(comm, 2)
                if not cob & COB_INVALID and 1 <= t <= 240 and self.sync_count % t == 0:
                    self.network.send_message(cob & 0x7FF, self.pack(mp))

    def on_sync_application(self):
        pass


class Drive(Node):
    """A CiA 402 servo drive in cyclic synchronous torque mode, without a motor: the torque it
    applies is the target torque in Operation enabled (0 otherwise), limited by 0x6072."""

    def __init__(self, network, node_id, rec, rated_torque_mnm, eds=DRIVE_EDS):
        self.rated_torque_mnm = rated_torque_mnm
        self.state = NOT_READY
        self.last_cw = 0
        self.fault_cause = None
        self.rpdo_last = None
        self.hb_last = None
        self.hb_lost = False
        self.rpdo_lost = False
        self.rpdos = []
        self.hb_sub = None
        super().__init__(network, node_id, eds, rec)

    def reset_application(self):
        self.set(0x6076, 0, self.rated_torque_mnm)
        self.last_cw = 0
        self.fault_cause = None
        self.enter(SWITCH_ON_DISABLED, "power-on / reset node")
        self.set(0x6061, 0, self.get(0x6060))

    def reset_communication(self):
        self.rpdo_last = None
        self.hb_last = None
        self.hb_lost = self.rpdo_lost = False
        if self.hb_sub is not None:
            self.network.unsubscribe(*self.hb_sub)
            self.hb_sub = None

    def enter(self, state, why):
        if state != self.state:
            self.rec.add(self.id, "state", old=self.state, new=state, why=why, cw=self.last_cw)
        self.state = state
        self.set(0x6041, 0, STATUS_BITS[state] | REMOTE)

    def on_write(self, index, subindex, od, data, **kw):
        super().on_write(index, subindex, od, data, **kw)
        if index == 0x6060:
            mode = struct.unpack("<b", data)[0]
            if mode not in SUPPORTED_MODES and mode != 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self.set(0x6061, 0, mode)
        elif index == 0x1016 and subindex == 1:
            with self.lock:
                if self.hb_sub is not None:
                    self.network.unsubscribe(*self.hb_sub)
                producer = (u32(data) >> 16) & 0x7F
                cb = self.on_heartbeat
                self.hb_sub = (0x700 + producer, cb)
                self.hb_last, self.hb_lost = None, False
                if producer:
                    self.network.subscribe(0x700 + producer, cb)

    @guarded
    def on_heartbeat(self, can_id, data, timestamp):
        with self.lock:
            self.hb_last = time.monotonic()
            if self.hb_lost:
                self.hb_lost = False
                self.rec.add(self.id, "heartbeat-resumed")

    def on_rpdo_received(self, comm, data):
        now = time.monotonic()
        self.rpdo_last = now
        if self.rpdo_lost:
            self.rpdo_lost = False
            self.rec.add(self.id, "rpdo-resumed")
        cw_torque = {}
        value, bits = int.from_bytes(data, "little"), 0
        for index, sub, n in self.entries(comm + 0x200):
            raw = (value >> bits) & ((1 << n) - 1)
            if index in (0x6040, 0x6071):
                cw_torque[index] = raw - (1 << n) if index == 0x6071 and raw >> (n - 1) else raw
            bits += n
        self.rpdos.append((now, self.sync_count, cw_torque.get(0x6040), cw_torque.get(0x6071)))

    def on_actuated(self, comm):
        cw = self.get(0x6040)
        self.controlword(cw)

    def controlword(self, cw):
        s, prev = self.state, self.last_cw
        self.last_cw = cw
        if s == FAULT:
            if cw & 0x80 and not prev & 0x80:
                if self.fault_cause is None:
                    self.set(0x603F, 0, 0)
                    self.set(0x1001, 0, 0)
                    self.local.emcy.send(0x0000, 0)
                    self.enter(SWITCH_ON_DISABLED, "fault reset (rising edge of bit 7)")
                else:
                    self.rec.add(self.id, "fault-reset-refused", cause=self.fault_cause)
            return
        if s in (FAULT_REACTION, NOT_READY):
            return
        if cw & 0x02 == 0:  # disable voltage
            if s != SWITCH_ON_DISABLED:
                self.enter(SWITCH_ON_DISABLED, "disable voltage")
        elif cw & 0x04 == 0:  # quick stop
            if s == ENABLED:
                self.quick_stop("quick stop command")
            elif s in (READY, SWITCHED_ON):
                self.enter(SWITCH_ON_DISABLED, "quick stop command")
        elif cw & 0x8F == 0x06:  # shutdown
            if s in (SWITCH_ON_DISABLED, SWITCHED_ON, ENABLED):
                self.enter(READY, "shutdown")
        elif cw & 0x8F == 0x07:  # switch on / disable operation
            if s in (READY, ENABLED):
                self.enter(SWITCHED_ON, "switch on" if s == READY else "disable operation")
        elif cw & 0x8F == 0x0F:  # enable operation
            if s in (SWITCHED_ON, QUICK_STOP):
                if s == SWITCHED_ON and self.get(0x6061) not in SUPPORTED_MODES:
                    self.rec.add(self.id, "enable-refused", mode=self.get(0x6061))
                    return
                self.enter(ENABLED, "enable operation")

    def quick_stop(self, why):
        self.enter(QUICK_STOP, why)
        # Torque mode: the stop is immediate; options 1-4 then disable the drive.
        if self.get(0x605A) in (1, 2, 3, 4):
            self.enter(SWITCH_ON_DISABLED, f"quick stop option {self.get(0x605A)}: stopped")

    def on_sync_application(self):
        torque = 0
        if self.state == ENABLED and self.get(0x6061) == 10:
            limit = self.get(0x6072)
            torque = max(-limit, min(limit, self.get(0x6071)))
        self.set(0x6077, 0, torque)

    def communication_error(self, emcy, why):
        self.local.emcy.send(emcy, REG_COMMUNICATION | REG_GENERIC)
        option = self.get(0x6007)
        self.rec.add(self.id, why, option=option, state=self.state)
        enabled = self.state in (READY, SWITCHED_ON, ENABLED)
        if option == 1:
            self.fault(emcy, why)
        elif option == 2 and enabled:
            self.enter(SWITCH_ON_DISABLED, why)
        elif option == 3 and enabled:
            if self.state == ENABLED:
                self.quick_stop(why)
            else:
                self.enter(SWITCH_ON_DISABLED, why)
        behaviour = self.get(0x1029, 1)
        if behaviour == 0 and self.nmt == NMT_OPERATIONAL:
            self.nmt = NMT_PRE_OPERATIONAL
        elif behaviour == 2:
            self.nmt = NMT_STOPPED

    def fault(self, code, why, persists=False):
        register = REG_GENERIC | (REG_CURRENT if code & 0xF000 == 0x2000 else 0)
        if code & 0xF000 == 0x8000:
            register |= REG_COMMUNICATION
        self.set(0x603F, 0, code)
        self.set(0x1001, 0, register)
        self.fault_cause = why if persists else None
        self.enter(FAULT_REACTION, why)
        self.local.emcy.send(code, register)
        self.enter(FAULT, why)

    def inject_fault(self, code, persists=False):
        with self.lock:
            self.fault(code, f"injected {code:#06x}", persists)

    def clear_fault_cause(self):
        with self.lock:
            self.fault_cause = None

    @guarded
    def tick(self, now):
        super().tick(now)
        with self.lock:
            if self.nmt != NMT_OPERATIONAL:
                return
            consumer = self.get(0x1016, 1)
            hb_ms = consumer & 0xFFFF
            if hb_ms and self.hb_last is not None and not self.hb_lost and now - self.hb_last > hb_ms / 1000:
                self.hb_lost = True
                self.communication_error(EMCY_HEARTBEAT, "heartbeat-lost")
                self.rec.add(self.id, "heartbeat-lost-at", since_last=now - self.hb_last)
            deadline = self.get(0x1400, 5)
            if deadline and self.rpdo_last is not None and not self.rpdo_lost \
                    and now - self.rpdo_last > deadline / 1000:
                self.rpdo_lost = True
                self.communication_error(EMCY_RPDO_TIMEOUT, "rpdo-timeout")
                self.rec.add(self.id, "rpdo-timeout-at", since_last=now - self.rpdo_last)


class Imu(Node):
    """The IMU: fixed angular rates and accelerations (LSBs of 0x2100 / 0x2101)."""

    def __init__(self, network, node_id, rec, rates_lsb, accel_lsb, eds=IMU_EDS):
        self.rates_lsb, self.accel_lsb = rates_lsb, accel_lsb
        super().__init__(network, node_id, eds, rec)

    def reset_application(self):
        for k in range(3):
            self.set(0x2100, k + 1, self.rates_lsb[k])
            self.set(0x2101, k + 1, self.accel_lsb[k])


class Emulator:
    """The nodes on one python-canopen network, and the ticker thread of their timers."""

    TICK_S = 0.002

    def __init__(self, iface, drives, imu):
        """drives: {node id: rated torque [mN·m]}; imu: (node id, rates LSB, accel LSB) or None."""
        self.rec = Recorder()
        self.network = canopen.Network()
        self.network.connect(interface="socketcan", channel=iface)
        self.drives = {n: Drive(self.network, n, self.rec, t) for n, t in drives.items()}
        self.imu = Imu(self.network, imu[0], self.rec, imu[1], imu[2]) if imu else None
        self.nodes = list(self.drives.values()) + ([self.imu] if self.imu else [])
        self.by_id = {n.id: n for n in self.nodes}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def power_on(self):
        for n in self.nodes:
            n.power_on()
        if not self.thread.is_alive():
            self.thread.start()

    def run(self):
        while not self.stop.wait(self.TICK_S):
            now = time.monotonic()
            for n in self.nodes:
                n.tick(now)

    def close(self):
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join()
        self.network.disconnect()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iface", default="vcan0")
    ap.add_argument("--drives", default="1,2,3", help="drive node ids")
    ap.add_argument("--rated-torque-mnm", type=int, default=10000)
    ap.add_argument("--imu", type=int, default=4, help="IMU node id (0: none)")
    a = ap.parse_args()
    emu = Emulator(a.iface, {int(n): a.rated_torque_mnm for n in a.drives.split(",")},
                   (a.imu, (0, 0, 0), (0, 0, 4903)) if a.imu else None)
    emu.power_on()
    print(f"emulating drives {a.drives} and IMU {a.imu} on {a.iface} (Ctrl-C ends)", flush=True)
    seen = 0
    try:
        while True:
            time.sleep(0.5)
            for e in emu.rec.select()[seen:]:
                if e["kind"] not in ("sdo", "sdo-segment", "nmt"):
                    print(e, flush=True)
            seen = len(emu.rec.events)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()


if __name__ == "__main__":
    main()
